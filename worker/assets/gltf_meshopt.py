"""EXT_meshopt_compression buffer views decoded with the ``meshopt`` package (meshoptimizer's own decoder).

A compressed view names its source bytes, its element count and stride, a mode (ATTRIBUTES for vertex data,
TRIANGLES or INDICES for index data) and an optional filter (OCTAHEDRAL, QUATERNION, EXPONENTIAL) that the decoder
undoes; the result is the plain bytes the view would hold uncompressed.
"""

from __future__ import annotations

from typing import Any

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .limits import ImportLimits

EXTENSION = "EXT_meshopt_compression"
_MODES = ("ATTRIBUTES", "TRIANGLES", "INDICES")
_FILTERS = ("NONE", "OCTAHEDRAL", "QUATERNION", "EXPONENTIAL")


def available() -> bool:
    """Whether the decoder is installed (its wheels need Python 3.11 or newer)."""
    try:
        import meshopt  # noqa: F401
    except ImportError:
        return False
    return True


def decode_view(ext: dict[str, Any], buffer: bytes, limits: ImportLimits, source: str, index: int) -> bytes:
    """The uncompressed bytes of ``bufferViews[index]``, whose extension object is ``ext`` and whose compressed
    data lives in ``buffer``. The decoded size (count x byteStride) counts as a file for ``max_file_bytes``."""
    where = f"bufferViews[{index}]"

    def fail(message: str, code: str = errors.UNREADABLE) -> AssetError:
        return AssetError(code, f"{source}: {where} ({EXTENSION}): {message}", source=source, where=where)

    try:
        import meshopt
    except ImportError as exc:
        raise fail("the meshopt decoder is not installed (it needs Python 3.11+)", errors.UNSUPPORTED_FEATURE) from exc
    count, stride = ext.get("count"), ext.get("byteStride")
    offset, length = ext.get("byteOffset", 0), ext.get("byteLength")
    mode, flt = ext.get("mode"), ext.get("filter", "NONE")
    if not (
        isinstance(count, int)
        and isinstance(stride, int)
        and isinstance(offset, int)
        and isinstance(length, int)
        and min(count, stride, offset, length) >= 0
        and mode in _MODES
        and flt in _FILTERS
    ):
        raise fail("invalid count, byteStride, byteOffset, byteLength, mode or filter")
    if count * stride > limits.max_file_bytes:
        raise fail(
            f"decompresses to {count * stride} bytes, over the limit of {limits.max_file_bytes} bytes", errors.TOO_LARGE
        )
    if offset + length > len(buffer):
        raise fail(f"reads bytes {offset}..{offset + length} of a {len(buffer)}-byte buffer")
    if count == 0:
        return b""
    try:
        decoded = meshopt.decode_gltf_buffer(buffer[offset : offset + length], count, stride, mode, flt)
    except ValueError as exc:  # the decoder's answer to malformed data and to invalid size/filter combinations
        raise fail(str(exc)) from exc
    return decoded.tobytes()
