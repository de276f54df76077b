"""glTF buffers, buffer views and accessors read into numpy arrays, for the extension normaliser.

trimesh reads accessors too, but ignores ``normalized`` and ``sparse`` and cannot read a compressed buffer view;
this reader does all three, so :mod:`.gltf_extensions` can hand trimesh plain float data instead. Every file it
reads goes through the :class:`~.paths.AssetRoot` (confinement and ``max_file_bytes``), and every array it
allocates is sized by the file's declared counts, which are checked against the :class:`~.limits.ImportLimits`
first.
"""

from __future__ import annotations

import base64
import binascii
import struct
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from . import gltf_meshopt
from .limits import ImportLimits
from .paths import AssetRoot

COMPONENT_DTYPES: dict[int, np.dtype] = {
    5120: np.dtype(np.int8),
    5121: np.dtype(np.uint8),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# Divisors of normalized integers (glTF 2.0 section 3.11): signed values clamp at -1.
_NORMALIZE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_GLB_BIN = 0x004E4942


class GltfBuffers:
    """The binary side of one glTF document: its buffers (read on first use) and accessor decoding."""

    def __init__(self, doc: dict[str, Any], path: Path, is_glb: bool, root: AssetRoot):
        self.doc = doc
        self.path = path
        self.source = str(path)
        self.is_glb = is_glb
        self.root = root
        self.limits: ImportLimits = root.limits
        self._buffers: dict[int, bytes] = {}
        self._views: dict[int, bytes] = {}

    def fail(self, message: str, code: str = errors.UNREADABLE) -> AssetError:
        """An AssetError about this file (``unreadable`` unless told otherwise)."""
        return AssetError(code, f"{self.source}: {message}", source=self.source)

    def _entry(self, kind: str, index: Any) -> dict[str, Any]:
        items = self.doc.get(kind)
        if not isinstance(index, int) or not isinstance(items, list) or not 0 <= index < len(items):
            raise self.fail(f"{kind}[{index}] does not exist")
        item = items[index]
        if not isinstance(item, dict):
            raise self.fail(f"{kind}[{index}] is not an object")
        return item

    def buffer(self, index: int) -> bytes:
        """The bytes of ``buffers[index]``: the GLB's BIN chunk, a data URI, or a file inside the asset root."""
        if index in self._buffers:
            return self._buffers[index]
        entry = self._entry("buffers", index)
        uri = entry.get("uri")
        if uri is None:
            if self.is_glb and index == 0:
                data = self._glb_bin()
            elif (entry.get("extensions") or {}).get(gltf_meshopt.EXTENSION, {}).get("fallback"):
                # A meshopt fallback buffer holds no data; only compressed views may point into it.
                raise self.fail(f"buffers[{index}] is a meshopt fallback without data, read by an uncompressed view")
            else:
                raise self.fail(f"buffers[{index}] has no uri")
        elif not isinstance(uri, str):
            raise self.fail(f"buffers[{index}].uri is not a string")
        elif uri.startswith("data:"):
            data = _data_uri(uri, self)
        else:
            data = self._read_file(uri)
        if len(data) < int(entry.get("byteLength", 0)):
            raise self.fail(f"buffers[{index}] has {len(data)} bytes, fewer than its byteLength {entry['byteLength']}")
        self._buffers[index] = data
        return data

    def _read_file(self, uri: str) -> bytes:
        base = self.path.parent
        # URIs are percent-encoded ("my%20mesh.bin"); the literal name is tried first, as the image resolver does.
        for name in dict.fromkeys([uri, urllib.parse.unquote(uri)]):
            candidate = base / name
            self.root.check(candidate, referrer=self.source, what="buffer")
            if candidate.is_file():
                return self.root.read_bytes(candidate, referrer=self.source, what="buffer")
        raise AssetError(
            errors.NOT_FOUND, f"{self.source}: referenced file {uri!r} not found", source=self.source, where=uri
        )

    def _glb_bin(self) -> bytes:
        with open(self.path, "rb") as f:
            _, _, length = struct.unpack("<4sII", f.read(12))
            json_len, _ = struct.unpack("<II", f.read(8))
            f.seek(20 + json_len)
            head = f.read(8)
            if len(head) < 8:
                raise self.fail("GLB has no BIN chunk but buffers[0] needs one")
            bin_len, bin_type = struct.unpack("<II", head)
            if bin_type != _GLB_BIN or 28 + json_len + bin_len > length:
                raise self.fail("GLB's second chunk is not an in-bounds BIN chunk")
            return f.read(bin_len)

    def view(self, index: int) -> bytes:
        """The bytes of ``bufferViews[index]``, decompressed when it is an EXT_meshopt_compression view."""
        if index in self._views:
            return self._views[index]
        view = self._entry("bufferViews", index)
        compressed = (view.get("extensions") or {}).get(gltf_meshopt.EXTENSION)
        # Without the decoder an optional meshopt view is read from its fallback (the view's own bytes); a file
        # that requires the extension was refused before any view was read.
        if isinstance(compressed, dict) and gltf_meshopt.available():
            src = self.buffer(_int(compressed.get("buffer"), self, "meshopt buffer"))
            data = gltf_meshopt.decode_view(compressed, src, self.limits, self.source, index)
        else:
            src = self.buffer(_int(view.get("buffer"), self, f"bufferViews[{index}].buffer"))
            data = _slice(src, view.get("byteOffset", 0), view.get("byteLength"), self, f"bufferViews[{index}]")
        self._views[index] = data
        return data

    def accessor(self, index: int, max_count: int) -> np.ndarray:
        """``accessors[index]`` as a (count, components) array of its component type: strided, sparse
        substitution applied, not yet normalised (see :func:`as_float`). ``max_count`` bounds the allocation."""
        a = self._entry("accessors", index)
        dtype, width, count = self._layout(a, index, max_count)
        if "bufferView" in a:
            out = self._strided(a, index, dtype, width, count)
        else:
            out = np.zeros((count, width), dtype)  # glTF: a bufferless accessor starts as zeros
        sparse = a.get("sparse")
        if isinstance(sparse, dict):
            self._apply_sparse(sparse, out, index, dtype, width)
        return out

    def _layout(self, a: dict[str, Any], index: int, max_count: int) -> tuple[np.dtype, int, int]:
        dtype = COMPONENT_DTYPES.get(a.get("componentType"))  # type: ignore[arg-type]
        width = TYPE_SIZES.get(a.get("type"))  # type: ignore[arg-type]
        count = a.get("count")
        if dtype is None or width is None or not isinstance(count, int) or count < 0:
            raise self.fail(f"accessors[{index}] has an invalid componentType, type or count")
        if count > max_count:
            raise self.fail(
                f"accessors[{index}] declares {count} elements, over the limit of {max_count}", errors.TOO_LARGE
            )
        return dtype, width, count

    def _strided(self, a: dict[str, Any], index: int, dtype: np.dtype, width: int, count: int) -> np.ndarray:
        view_index = _int(a.get("bufferView"), self, f"accessors[{index}].bufferView")
        data = self.view(view_index)
        element = dtype.itemsize * width
        stride = self._entry("bufferViews", view_index).get("byteStride") or element
        start = a.get("byteOffset", 0)
        if not isinstance(stride, int) or not isinstance(start, int) or stride < element or start < 0:
            raise self.fail(f"accessors[{index}] has an invalid byteOffset or byteStride")
        if count == 0:
            return np.zeros((0, width), dtype)
        end = start + (count - 1) * stride + element
        if end > len(data):
            raise self.fail(f"accessors[{index}] reads bytes {start}..{end} of a {len(data)}-byte buffer view")
        raw = np.frombuffer(data, np.uint8, count=end - start, offset=start)
        rows = np.lib.stride_tricks.as_strided(raw, (count, element), (stride, 1))
        return rows.copy().view(dtype).reshape(count, width)  # a copy: frombuffer views are read-only

    def _apply_sparse(self, sparse: dict[str, Any], out: np.ndarray, index: int, dtype: np.dtype, width: int) -> None:
        n = sparse.get("count")
        where, values = sparse.get("indices"), sparse.get("values")
        if (
            not isinstance(n, int)
            or not 0 < n <= len(out)
            or not isinstance(where, dict)
            or not isinstance(values, dict)
        ):
            raise self.fail(f"accessors[{index}].sparse is malformed")
        index_dtype = COMPONENT_DTYPES.get(where.get("componentType"))  # type: ignore[arg-type]
        if index_dtype is None or index_dtype.kind != "u":
            raise self.fail(f"accessors[{index}].sparse.indices has an invalid componentType")
        ids = self._packed(where, index_dtype, n, f"accessors[{index}].sparse.indices").astype(np.int64)
        if ids.size and ids.max() >= len(out):
            raise self.fail(
                f"accessors[{index}].sparse substitutes element {int(ids.max())} of {len(out)}",
                errors.INDEX_OUT_OF_RANGE,
            )
        out[ids] = self._packed(values, dtype, n * width, f"accessors[{index}].sparse.values").reshape(n, width)

    def _packed(self, ref: dict[str, Any], dtype: np.dtype, n: int, what: str) -> np.ndarray:
        """``n`` tightly packed values at ``ref``'s bufferView + byteOffset (sparse data is never strided)."""
        data = self.view(_int(ref.get("bufferView"), self, f"{what}.bufferView"))
        start = ref.get("byteOffset", 0)
        if not isinstance(start, int) or start < 0 or start + n * dtype.itemsize > len(data):
            raise self.fail(f"{what} reads past the end of its buffer view")
        return np.frombuffer(data, dtype, count=n, offset=start)


def as_float(values: np.ndarray, accessor: dict[str, Any]) -> np.ndarray:
    """Accessor values as float32: normalized integers mapped to [0, 1] / [-1, 1] as glTF defines, other integers
    (KHR_mesh_quantization's unnormalized positions and UVs) taken at face value for the node transform to scale."""
    if values.dtype.kind == "f":
        return values.astype(np.float32, copy=False)
    ct = accessor.get("componentType")
    if accessor.get("normalized") and ct in _NORMALIZE:
        return np.maximum(values.astype(np.float64) / _NORMALIZE[ct], -1.0).astype(np.float32)
    return values.astype(np.float32)


def _int(value: Any, buffers: GltfBuffers, what: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise buffers.fail(f"{what} is missing or not an integer")
    return value


def _slice(data: bytes, offset: Any, length: Any, buffers: GltfBuffers, what: str) -> bytes:
    if not isinstance(offset, int) or not isinstance(length, int) or offset < 0 or length < 0:
        raise buffers.fail(f"{what} has an invalid byteOffset or byteLength")
    if offset + length > len(data):
        raise buffers.fail(f"{what} reads bytes {offset}..{offset + length} of a {len(data)}-byte buffer")
    return data[offset : offset + length]


def _data_uri(uri: str, buffers: GltfBuffers) -> bytes:
    head, _, payload = uri.partition(",")
    try:
        if head.endswith(";base64"):
            return base64.b64decode(payload, validate=False)
        return urllib.parse.unquote_to_bytes(payload)
    except (binascii.Error, ValueError) as exc:
        raise buffers.fail(f"a buffer's data URI cannot be decoded: {exc}") from exc
