"""Asset-root confinement: every file an import reads must live inside one folder.

Uploaded assets are untrusted. A glTF buffer URI, an MTL texture, a USD sublayer or a UsdUVTexture path can name
any file on the worker (``../../etc/passwd``, an absolute path, a symlink planted in the upload); this module is
the single place that decides whether such a path may be read.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .limits import ImportLimits

PathLike = Union[str, "os.PathLike[str]"]

ENTRY = "load_asset"
"""The referrer named for the entry file itself."""


def package_file(path: str) -> str:
    """The file on disk behind a USD package-relative path: ``/a/pkg.usdz[tex/b.png]`` -> ``/a/pkg.usdz``.

    Files *inside* a package cannot escape it (they are zip members), so only the outer file is confined.
    """
    bracket = path.find("[")
    return path[:bracket] if bracket > 0 and path.endswith("]") else path


class AssetRoot:
    """The folder an asset may read from. Paths are compared after resolving symlinks (``os.path.realpath``), so a
    symlink inside the root that points outside counts as outside."""

    def __init__(self, root: PathLike, limits: ImportLimits):
        self.path = Path(os.path.realpath(os.fspath(root)))
        self.limits = limits
        if not self.path.is_dir():
            raise AssetError(errors.NOT_FOUND, f"asset root {os.fspath(root)!r} is not a folder", source=str(root))

    def contains(self, path: PathLike) -> bool:
        """True when ``path`` (after symlink resolution; package paths by their outer file) is inside the root."""
        real = Path(os.path.realpath(package_file(os.fspath(path))))
        return real == self.path or self.path in real.parents

    def check(self, path: PathLike, *, referrer: str, what: str = "file") -> Path:
        """Return ``path`` as an absolute Path, or raise ``outside_reference`` naming it and who referenced it."""
        p = os.fspath(path)
        if not self.contains(p) and referrer == ENTRY:
            raise AssetError(
                errors.OUTSIDE_REFERENCE,
                f"entry file {p!r} is outside the asset root {str(self.path)!r}",
                source=p,
                where=p,
            )
        if not self.contains(p):
            raise AssetError(
                errors.OUTSIDE_REFERENCE,
                f"{referrer} references {what} {p!r}, which resolves to "
                f"{os.path.realpath(package_file(p))!r}, outside the asset root {str(self.path)!r}",
                source=referrer,
                where=p,
            )
        return Path(os.path.abspath(p))

    def read_bytes(self, path: PathLike, *, referrer: str, what: str = "file") -> bytes:
        """Confine, size-check and read a plain file (not a package member)."""
        p = self.check(path, referrer=referrer, what=what)
        check_file_size(p, self.limits)
        return p.read_bytes()


def check_file_size(path: PathLike, limits: ImportLimits) -> None:
    """Raise ``too_large`` before reading a file bigger than ``limits.max_file_bytes``."""
    size = os.path.getsize(path)
    if size > limits.max_file_bytes:
        raise AssetError(
            errors.TOO_LARGE,
            f"{os.fspath(path)!r} is {size} bytes, over the limit of {limits.max_file_bytes} bytes",
            source=os.fspath(path),
        )
