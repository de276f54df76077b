"""Write and read .nbvh bundles (layout: docs/bundle-format.md)."""

from __future__ import annotations

import itertools
import json
import mmap
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from google.protobuf import json_format

from nbvh.client.bundle import format as fmt
from nbvh.client.bundle.errors import BundleError
from nbvh.client.bundle.model_header import ModelHeader
from nbvh.proto.manifest import MANIFEST_SCHEMA, BundleManifest

DEFAULT_MAX_BYTES = 8 << 30
"""Bundles larger than this are refused unless the caller raises the limit (the largest paper configuration,
2^22 entries with 141k nodes, is about 125 MB)."""


@dataclass
class Bundle:
    """A decoded bundle. Arrays are read-only views of the (memory-mapped) file where possible."""

    manifest: BundleManifest
    model: ModelHeader
    nodes: np.ndarray
    """(node_count,) structured array of :data:`format.NODE_DTYPE`."""
    weights: np.ndarray
    """The WGHT section as raw bytes (uint8)."""
    onnx: bytes
    """The ONNX graph; its initializers are external and point into WGHT (see :meth:`tensor`)."""
    path: Path | None = None
    file_size: int = 0
    sections: dict[str, int] = field(default_factory=dict)
    """Byte size of every section, by tag."""

    def tensor(self, index: int) -> np.ndarray:
        """Matrix ``index`` of the tensor table as stored (0 = hash grid table, then the MLP layers, then the
        scales of int8 ones), a view into WGHT."""
        t = self.model.tensors[index]
        return self.weights[t.offset : t.offset + t.nbytes].view(fmt.DTYPES[t.dtype]).reshape(t.rows, t.cols)

    def dequantized(self, index: int) -> np.ndarray:
        """Network tensor ``index`` (0 = grid table, 1.. layers) as float32 values, scales applied."""
        stored = self.tensor(index).astype(np.float32)
        scale_index = self.model.scale_index(index)
        if scale_index is None:
            return stored
        scale = self.tensor(scale_index)
        if index == 0:
            rows = np.repeat(np.arange(self.model.levels), [g.entries for g in self.model.grid])
            return stored * scale[rows]
        return stored * scale[self.model.scale_rows(index)]

    @property
    def grid_table(self) -> np.ndarray:
        return self.tensor(0)

    @property
    def layers(self) -> list[np.ndarray]:
        return [self.tensor(i) for i in range(1, self.model.network_tensor_count)]


def manifest_to_json(manifest: BundleManifest) -> bytes:
    return json_format.MessageToJson(manifest, preserving_proto_field_name=True, indent=1, sort_keys=True).encode()


def write_bundle(
    path: str | os.PathLike,
    manifest: BundleManifest,
    model: ModelHeader,
    nodes: np.ndarray,
    tensors: list[np.ndarray],
    onnx_bytes: bytes,
) -> int:
    """Write a bundle atomically (temporary file, fsync, rename). Returns the file size.

    ``tensors`` are the matrices in the order, layout and dtype of ``model.tensors`` (fp16 tensors are cast;
    int8 and fp32 ones must already have their dtype, so nothing is silently rounded)."""
    if nodes.dtype != fmt.NODE_DTYPE:
        raise ValueError("nodes must use format.NODE_DTYPE")
    if len(tensors) != len(model.tensors):
        raise ValueError(f"{len(tensors)} tensors given, the model header lists {len(model.tensors)}")
    weights_size = fmt.align(max((t.offset + t.nbytes for t in model.tensors), default=0))
    weights = bytearray(weights_size)
    for entry, array in zip(model.tensors, tensors):
        dtype = fmt.DTYPES[entry.dtype]
        if entry.dtype != fmt.DTYPE_FP16 and np.asarray(array).dtype != dtype:
            raise ValueError(f"a {fmt.DTYPE_NAMES[entry.dtype]} tensor was given as {np.asarray(array).dtype}")
        array = np.ascontiguousarray(array, dtype=dtype)
        if array.shape != (entry.rows, entry.cols):
            raise ValueError(f"tensor shape {array.shape} != header {(entry.rows, entry.cols)}")
        weights[entry.offset : entry.offset + entry.nbytes] = array.tobytes()
    stored = BundleManifest()
    stored.CopyFrom(manifest)  # the caller's message stays as it was
    manifest = stored
    manifest.schema = MANIFEST_SCHEMA
    # The lowest version that describes the file: a bundle without 1.1 features stays readable as 1.0 everywhere.
    minor = model.minimum_minor
    manifest.format_major, manifest.format_minor = fmt.FORMAT_MAJOR, minor
    sections = [
        (fmt.TAG_MANIFEST, manifest_to_json(manifest)),
        (fmt.TAG_MODEL, model.pack()),
        (fmt.TAG_NODES, nodes.tobytes()),
        (fmt.TAG_WEIGHTS, bytes(weights)),
        (fmt.TAG_ONNX, onnx_bytes),
    ]
    table_offset = fmt.HEADER.size
    offset = fmt.align(table_offset + fmt.SECTION_ENTRY.size * len(sections))
    entries, layout = [], []
    for tag, data in sections:
        entries.append(fmt.SECTION_ENTRY.pack(tag, 0, offset, len(data), zlib.crc32(data), 0))
        layout.append((offset, data))
        offset = fmt.align(offset + len(data))
    file_size = offset
    header = bytearray(
        fmt.HEADER.pack(
            fmt.MAGIC,
            fmt.FORMAT_MAJOR,
            minor,
            fmt.HEADER.size,
            file_size,
            len(sections),
            table_offset,
            fmt.SECTION_ENTRY.size,
            0,
        )
    )
    header[36:40] = zlib.crc32(bytes(header)).to_bytes(4, "little")
    blob = bytearray(file_size)
    blob[:64] = header
    blob[table_offset : table_offset + len(entries) * fmt.SECTION_ENTRY.size] = b"".join(entries)
    for off, data in layout:
        blob[off : off + len(data)] = data
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(blob)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return file_size


def _parse_sections(buf: memoryview, max_bytes: int) -> dict[bytes, tuple[int, int]]:
    size = len(buf)
    if size > max_bytes:
        raise BundleError("too_large", f"bundle is {size} bytes, over the limit of {max_bytes}")
    if size < fmt.HEADER.size:
        raise BundleError("truncated", f"file is {size} bytes, shorter than the 64-byte header")
    magic, major, minor, header_size, file_size, count, table_offset, entry_size, crc = fmt.HEADER.unpack_from(buf)
    if magic != fmt.MAGIC:
        raise BundleError("not_a_bundle", f"bad magic {bytes(magic)!r}: not an .nbvh bundle")
    if major > fmt.FORMAT_MAJOR:
        raise BundleError(
            "future_version",
            f"bundle format {major}.{minor} is newer than this reader "
            f"({fmt.FORMAT_MAJOR}.{fmt.FORMAT_MINOR}); upgrade nbvh",
        )
    if major < 1:
        raise BundleError("unsupported", f"bundle format {major}.{minor} is not supported")
    header = bytearray(buf[:64])
    header[36:40] = b"\0\0\0\0"
    if zlib.crc32(bytes(header)) != crc:
        raise BundleError("corrupt", "header checksum mismatch")
    if header_size != fmt.HEADER.size or entry_size != fmt.SECTION_ENTRY.size:
        raise BundleError("corrupt", f"header size {header_size} / section entry size {entry_size} unexpected")
    if file_size != size:
        kind = "truncated" if size < file_size else "corrupt"
        raise BundleError(kind, f"file is {size} bytes but its header records {file_size}")
    if not 1 <= count <= fmt.MAX_SECTIONS:
        raise BundleError("corrupt", f"section count {count} out of range")
    if table_offset < fmt.HEADER.size or table_offset + count * entry_size > size:
        raise BundleError("corrupt", "section table lies outside the file")
    sections: dict[bytes, tuple[int, int]] = {}
    spans = []
    for i in range(count):
        tag, _flags, off, length, s_crc, _ = fmt.SECTION_ENTRY.unpack_from(buf, table_offset + i * entry_size)
        name = tag.decode("ascii", "replace")
        if tag in sections:
            raise BundleError("corrupt", f"section {name} appears twice")
        if off % fmt.ALIGNMENT or off < table_offset + count * entry_size or off + length > size:
            raise BundleError("corrupt", f"section {name} [{off}, +{length}) is misaligned or outside the file")
        if zlib.crc32(buf[off : off + length]) != s_crc:
            raise BundleError("corrupt", f"section {name} checksum mismatch")
        sections[bytes(tag)] = (off, length)
        spans.append((off, off + length, name))
    spans.sort()
    for (_a0, a1, an), (b0, _b1, bn) in itertools.pairwise(spans):
        if b0 < a1:
            raise BundleError("corrupt", f"sections {an} and {bn} overlap")
    for tag in fmt.REQUIRED_SECTIONS:
        if tag not in sections:
            raise BundleError("corrupt", f"required section {tag.decode()} is missing")
    return sections


def _validate_nodes(nodes: np.ndarray, model: ModelHeader) -> None:
    n = len(nodes)
    if n != model.node_count:
        raise BundleError("corrupt", f"NODE holds {n} nodes, MODL says {model.node_count}")
    child = nodes["child"].astype(np.int64)
    inner = child != 0
    if (child[inner] < 1).any() or (child[inner] + 1 >= n).any():
        raise BundleError("corrupt", "NODE: a child index points outside the node array")
    if inner.any() and (child[inner] <= np.nonzero(inner)[0]).any():
        raise BundleError("corrupt", "NODE: a child precedes its parent (the tree must be stored top-down)")
    if (nodes["lod"] >= model.lod_count).any():
        raise BundleError("corrupt", f"NODE: a node's LoD is beyond lod_count {model.lod_count}")
    if not (np.isfinite(nodes["bmin"]).all() and np.isfinite(nodes["bmax"]).all()):
        raise BundleError("corrupt", "NODE: non-finite box")
    if (nodes["bmin"] > nodes["bmax"]).any():
        raise BundleError("corrupt", "NODE: a box has min > max")


def _validate_scales(model: ModelHeader, weights: np.ndarray) -> None:
    for index in range(model.network_tensor_count, len(model.tensors)):
        t = model.tensors[index]
        scale = weights[t.offset : t.offset + t.nbytes].view(fmt.DTYPES[t.dtype])
        if not (np.isfinite(scale).all() and (scale > 0).all()):
            raise BundleError("corrupt", f"MODL: scale tensor {index} holds a value that is not finite and positive")


def read_bundle(path: str | os.PathLike, *, max_bytes: int = DEFAULT_MAX_BYTES) -> Bundle:
    """Open and fully validate a bundle (memory-mapped). Raises :class:`BundleError` saying what is wrong."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise BundleError("truncated", f"{path} is empty")
            if size > max_bytes:
                raise BundleError("too_large", f"bundle is {size} bytes, over the limit of {max_bytes}")
            mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except OSError as exc:
        raise BundleError("unreadable", f"cannot read {path}: {exc.strerror or exc}") from exc
    bundle = decode_bundle(memoryview(mapped), max_bytes=max_bytes)
    bundle.path = path
    return bundle


def decode_bundle(buf: memoryview | bytes, *, max_bytes: int = DEFAULT_MAX_BYTES) -> Bundle:
    """Validate and decode a bundle held in memory."""
    buf = memoryview(buf)
    sections = _parse_sections(buf, max_bytes)

    def section(tag: bytes) -> memoryview:
        off, length = sections[tag]
        return buf[off : off + length]

    weights = np.frombuffer(section(fmt.TAG_WEIGHTS), dtype=np.uint8)
    model = ModelHeader.unpack(bytes(section(fmt.TAG_MODEL)), len(weights))
    node_bytes = section(fmt.TAG_NODES)
    if len(node_bytes) % fmt.NODE_DTYPE.itemsize:
        raise BundleError("corrupt", f"NODE section is {len(node_bytes)} bytes, not a multiple of 32")
    nodes = np.frombuffer(node_bytes, dtype=fmt.NODE_DTYPE)
    _validate_nodes(nodes, model)
    _validate_scales(model, weights)
    manifest = BundleManifest()
    try:
        document = json.loads(bytes(section(fmt.TAG_MANIFEST)).decode("utf-8"))
        if not isinstance(document, dict):
            raise ValueError(f"the top level is a JSON {type(document).__name__}, not an object")
        json_format.ParseDict(document, manifest, ignore_unknown_fields=True)
    except (json_format.ParseError, UnicodeDecodeError, ValueError) as exc:
        raise BundleError("corrupt", f"MANI: manifest is not valid nbvh.v1 JSON: {exc}") from exc
    manifest.bundle_bytes = len(buf)
    return Bundle(
        manifest,
        model,
        nodes,
        weights,
        bytes(section(fmt.TAG_ONNX)),
        file_size=len(buf),
        sections={tag.decode(): length for tag, (_, length) in sections.items()},
    )
