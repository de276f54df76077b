"""Reading a file a USD layer names, which may be a member of a .usdz package: the one way textures and
MaterialX documents are read, so both get the same confinement and size limit."""

from __future__ import annotations

import os

from pxr import Ar

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .paths import AssetRoot, package_file


def read_usd_file(root: AssetRoot, resolved: str, *, label: str, referrer: str, what: str) -> bytes:
    """The bytes of ``resolved`` (an absolute path, or ``pkg.usdz[member]``). Raises ``FileNotFoundError`` (named
    ``label``) when it does not exist, ``too_large`` past ``max_file_bytes`` and ``outside_reference`` for a plain
    file outside ``root``. A package member is read through Ar: it cannot escape its package, whose outer file the
    layer walk has confined already."""
    limit = root.limits.max_file_bytes
    if package_file(resolved) != resolved:
        asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(resolved))
        if asset is None:
            raise FileNotFoundError(label)
        if asset.GetSize() > limit:
            raise AssetError(
                errors.TOO_LARGE,
                f"{what} {label!r} is {asset.GetSize()} bytes, over the limit of {limit} bytes",
                source=resolved,
            )
        return bytes(asset.GetBuffer())
    if not os.path.isfile(resolved):
        raise FileNotFoundError(label)
    return root.read_bytes(resolved, referrer=referrer, what=what)
