"""Multi-channel float32 OpenEXR files (single-part scanline) via the OpenEXR 3.x Python bindings.

Channel-naming convention
-------------------------
:func:`write_exr` takes ``{name: array}``. Every array has the same ``(H, W)`` leading shape and is stored as
32-bit ``FLOAT`` (converted from any real / bool dtype; no ``HALF``, so values round-trip exactly):

* ``(H, W)`` or ``(H, W, 1)`` -> one channel ``name``.
* ``(H, W, k)`` -> ``k`` channels ``name.<suffix>``:

  - *vector* data (the last dot-separated part of ``name`` is one of :data:`VECTOR_KEYS`, e.g. ``"ref.normal"``,
    or ``name`` is listed in ``vectors=``): ``k = 2, 3, 4`` -> ``.X .Y [.Z [.W]]``
    (``"ref.normal"`` -> ``ref.normal.X``, ``ref.normal.Y``, ``ref.normal.Z``);
  - otherwise colour: ``k = 3, 4`` -> ``.R .G .B [.A]`` (``"ref.albedo"`` -> ``ref.albedo.R`` ...).

:func:`read_exr` inverts this: with ``group=True`` (default) a complete suffix set ``p.R p.G p.B [p.A]`` or
``p.X p.Y [p.Z [p.W]]`` is stacked back into one ``(H, W, k)`` array ``p``; everything else is returned as
``(H, W)`` arrays under the file's channel names. (So separately written ``(H, W)`` channels ``a.R a.G a.B`` also
come back as one ``a``.)

Special values: EXR ``FLOAT`` is IEEE-754 binary32, so ``inf`` (the depth of a pixel that misses) and ``nan``
are stored and read back unchanged; only lossless compressions are offered, so this holds for all of them.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import OpenEXR

__all__ = ["COMPRESSIONS", "VECTOR_KEYS", "read_exr", "read_exr_header", "write_exr"]

VECTOR_KEYS = frozenset(
    {
        "normal",
        "normals",
        "position",
        "positions",
        "direction",
        "directions",
        "velocity",
        "motion",
        "tangent",
        "bitangent",
    }
)
"""Last name component (case-insensitive) that marks an ``(H, W, k)`` array as a vector (``.X .Y .Z .W``)."""

_COLOUR = {3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}
_VECTOR = {2: ("X", "Y"), 3: ("X", "Y", "Z"), 4: ("X", "Y", "Z", "W")}

COMPRESSIONS: dict[str, Any] = {
    "none": OpenEXR.NO_COMPRESSION,
    "rle": OpenEXR.RLE_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION,
    "zip": OpenEXR.ZIP_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION,
}
"""Accepted ``compression=`` names; all lossless for 32-bit float (PXR24 / B44 / DWA are lossy and not offered)."""
if hasattr(OpenEXR, "ZSTD_COMPRESSION"):  # OpenEXR >= 3.4
    COMPRESSIONS["zstd"] = OpenEXR.ZSTD_COMPRESSION


def _is_vector(name: str, vectors: frozenset[str]) -> bool:
    return name in vectors or name.rsplit(".", 1)[-1].lower() in VECTOR_KEYS


def _expand(channels: Mapping[str, np.ndarray], vectors: frozenset[str]) -> dict[str, np.ndarray]:
    if not channels:
        raise ValueError("write_exr needs at least one channel")
    out: dict[str, np.ndarray] = {}
    hw: tuple[int, int] | None = None
    for name, value in channels.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"channel names must be non-empty strings, got {name!r}")
        a = np.asarray(value)
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_) or np.iscomplexobj(a):
            raise TypeError(f"channel {name!r}: unsupported dtype {a.dtype}")
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
        if a.ndim not in (2, 3):
            raise ValueError(f"channel {name!r}: expected (H, W) or (H, W, k), got shape {a.shape}")
        if hw is None:
            hw = a.shape[:2]
            if hw[0] == 0 or hw[1] == 0:
                raise ValueError(f"channel {name!r}: empty image {a.shape}")
        elif a.shape[:2] != hw:
            raise ValueError(f"channel {name!r}: shape {a.shape[:2]} differs from {hw}")
        a = a.astype(np.float32, copy=False)
        if a.ndim == 2:
            parts = {name: a}
        else:
            k = a.shape[2]
            table = _VECTOR if _is_vector(name, vectors) else _COLOUR
            if k not in table:
                kind = "vector" if table is _VECTOR else "colour"
                raise ValueError(
                    f"channel {name!r}: {kind} data needs k in {sorted(table)}, got {k} "
                    f"(split it into (H, W) channels or list it in vectors=)"
                )
            parts = {f"{name}.{s}": a[..., i] for i, s in enumerate(table[k])}
        for full, plane in parts.items():
            if full in out:
                raise ValueError(f"channel name {full!r} occurs twice after expansion")
            out[full] = np.ascontiguousarray(plane)
    return out


def write_exr(
    path: str | os.PathLike,
    channels: Mapping[str, np.ndarray],
    *,
    compression: str = "zip",
    vectors: Iterable[str] = (),
    attributes: Mapping[str, Any] | None = None,
) -> None:
    """Write ``channels`` as one single-part scanline EXR, every channel 32-bit FLOAT (see the module docstring for
    how ``(H, W, k)`` arrays are named).

    ``compression`` is one of :data:`COMPRESSIONS` (lossless). ``vectors`` names extra ``(H, W, k)`` entries to store
    as ``.X .Y .Z .W`` instead of colour. ``attributes`` adds header attributes (e.g. ``{"comment": "..."}``; str,
    int, float values). The file is written beside ``path`` and renamed into place, so readers never see a partial
    file.
    """
    try:
        comp = COMPRESSIONS[compression.lower()]
    except KeyError:
        raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}") from None
    planes = _expand(channels, frozenset(vectors))
    header: dict[str, Any] = dict(attributes or {})
    for reserved in ("compression", "type", "channels", "dataWindow", "displayWindow"):
        if reserved in header:
            raise ValueError(f"attribute {reserved!r} is set by write_exr")
    header.update(compression=comp, type=OpenEXR.scanlineimage)

    path = Path(os.fspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with OpenEXR.File(header, planes) as f:
            f.write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _group(flat: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    used: set[str] = set()
    for name in flat:
        if name in used:
            continue
        prefix, dot, _suffix = name.rpartition(".")
        if dot and prefix:
            for table in (_COLOUR, _VECTOR):
                for k in sorted(table, reverse=True):  # longest complete set wins (RGBA over RGB)
                    names = [f"{prefix}.{s}" for s in table[k]]
                    if (
                        name in names
                        and all(n in flat and n not in used for n in names)
                        and len({flat[n].shape for n in names}) == 1
                        and prefix not in flat
                        and prefix not in out
                    ):
                        out[prefix] = np.stack([flat[n] for n in names], axis=-1)
                        used.update(names)
                        break
                if name in used:
                    break
        if name not in used:
            out[name] = flat[name]
            used.add(name)
    return out


def read_exr(path: str | os.PathLike, *, group: bool = True) -> dict[str, np.ndarray]:
    """Read the first part of an EXR into ``{channel name: array}`` (arrays keep the stored dtype: float32 for files
    from :func:`write_exr`).

    With ``group=True`` complete ``.R .G .B [.A]`` / ``.X .Y [.Z [.W]]`` sets are stacked back into ``(H, W, k)``
    arrays (the inverse of :func:`write_exr`); with ``group=False`` every channel is its own ``(H, W)`` array.
    """
    with OpenEXR.File(os.fspath(path), separate_channels=True) as f:
        flat = {name: np.array(ch.pixels, copy=True) for name, ch in sorted(f.channels().items())}
    return _group(flat) if group else flat


def read_exr_header(path: str | os.PathLike) -> dict[str, Any]:
    """The header attributes of the first part (no pixel data is read)."""
    with OpenEXR.File(os.fspath(path), header_only=True) as f:
        return dict(f.header())
