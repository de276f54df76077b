"""The .nbvh codec: round trip, the byte layout of docs/bundle-format.md, and every rejection read_bundle makes.

Structural tampering goes through :class:`Blob`, which edits header / section-table / section fields at the offsets
the specification gives (not through nbvh.client.bundle.format, so these tests also check the document) and then
rebuilds the CRCs, so each case reaches the check it is aimed at instead of stopping at a checksum."""

from __future__ import annotations

import json
import math
import struct
import zlib

import numpy as np
import pytest
from google.protobuf import json_format

from nbvh.client.bundle import BundleError, ModelHeader, decode_bundle, read_bundle, weight_layout, write_bundle
from nbvh.client.bundle import format as fmt
from nbvh.proto.manifest import BundleManifest

# --- offsets from docs/bundle-format.md -------------------------------------------------------------------------

HEADER_FIELDS = {
    "magic": (0, "8s"),
    "major": (8, "<H"),
    "minor": (10, "<H"),
    "header_size": (12, "<I"),
    "file_size": (16, "<Q"),
    "section_count": (24, "<I"),
    "table_offset": (28, "<I"),
    "entry_size": (32, "<I"),
    "header_crc": (36, "<I"),
}
ENTRY_FIELDS = {
    "tag": (0, "4s"),
    "flags": (4, "<I"),
    "offset": (8, "<Q"),
    "size": (16, "<Q"),
    "crc": (24, "<I"),
    "reserved": (28, "<I"),
}
MODL_U32 = [
    "levels",
    "features_per_level",
    "log2_table_size",
    "base_resolution",
    "points_per_segment",
    "mlp_width",
    "mlp_hidden_layers",
    "output_count",
    "lod_count",
    "node_count",
    "grid_entries",
    "tensor_count",
    "flags",
]
MODL_FIELDS = {name: (4 * i, "<I") for i, name in enumerate(MODL_U32)}
MODL_FIELDS.update(
    {
        "per_level_scale": (64, "<f"),
        "norm_min": (68, "<3f"),
        "norm_max": (80, "<3f"),
        "depth_epsilon": (92, "<f"),
        "normal_scale": (96, "<f"),
        "self_hit_guard": (100, "<f"),
    }
)
LEVEL_TABLE, TENSOR_TABLE, MODL_SIZE = 112, 368, 624
NODE_FIELDS = {
    "bmin": (0, "<3f"),
    "bmax": (12, "<3f"),
    "child": (24, "<I"),
    "lod": (28, "B"),
    "flags": (29, "B"),
    "reserved": (30, "<H"),
}
REQUIRED = ("MANI", "MODL", "NODE", "WGHT", "ONNX")


class Blob:
    """A mutable bundle image with field accessors; :meth:`fix` recomputes section CRCs and the header CRC."""

    def __init__(self, data: bytes) -> None:
        self.b = bytearray(data)

    def _get(self, base: int, spec: tuple[int, str]):
        off, f = spec
        v = struct.unpack_from(f, self.b, base + off)
        return v[0] if len(v) == 1 else v

    def _set(self, base: int, spec: tuple[int, str], value) -> None:
        off, f = spec
        struct.pack_into(f, self.b, base + off, *(value if isinstance(value, (tuple, list)) else (value,)))

    def header(self, name: str):
        return self._get(0, HEADER_FIELDS[name])

    def set_header(self, **fields) -> Blob:
        for k, v in fields.items():
            self._set(0, HEADER_FIELDS[k], v)
        return self

    @property
    def count(self) -> int:
        return self.header("section_count")

    def entry_offset(self, i: int) -> int:
        return self.header("table_offset") + 32 * i

    def index(self, tag: str) -> int:
        for i in range(5):
            if self._get(64 + 32 * i, ENTRY_FIELDS["tag"]) == tag.encode():
                return i
        raise KeyError(tag)

    def entry(self, tag: str, name: str):
        return self._get(64 + 32 * self.index(tag), ENTRY_FIELDS[name])

    def set_entry(self, which: str, /, **fields) -> Blob:
        base = 64 + 32 * self.index(which)
        for k, v in fields.items():
            self._set(base, ENTRY_FIELDS[k], v)
        return self

    def span(self, tag: str) -> tuple[int, int]:
        return self.entry(tag, "offset"), self.entry(tag, "size")

    def data(self, tag: str) -> bytes:
        off, size = self.span(tag)
        return bytes(self.b[off : off + size])

    def put(self, tag: str, data: bytes) -> Blob:
        """Replace a section's bytes in place (no longer than the space up to the next section)."""
        off, _ = self.span(tag)
        self.b[off : off + len(data)] = data
        return self.set_entry(tag, size=len(data))

    def modl(self, name: str):
        return self._get(self.entry("MODL", "offset"), MODL_FIELDS[name])

    def set_modl(self, **fields) -> Blob:
        base = self.entry("MODL", "offset")
        for k, v in fields.items():
            self._set(base, MODL_FIELDS[k], v)
        return self

    def set_tensor(self, i: int, offset=None, rows=None, cols=None, dtype=None) -> Blob:
        at = self.entry("MODL", "offset") + TENSOR_TABLE + 16 * i
        old = struct.unpack_from("<4I", self.b, at)
        new = [old[k] if v is None else v for k, v in enumerate((offset, rows, cols, dtype))]
        struct.pack_into("<4I", self.b, at, *new)
        return self

    def set_node(self, i: int, **fields) -> Blob:
        base = self.entry("NODE", "offset") + 32 * i
        for k, v in fields.items():
            self._set(base, NODE_FIELDS[k], v)
        return self

    def fix(self, sections: bool = True) -> Blob:
        if sections:
            for i in range(min(self.count, 5)):
                base = 64 + 32 * i
                off, size = self._get(base, ENTRY_FIELDS["offset"]), self._get(base, ENTRY_FIELDS["size"])
                if off + size <= len(self.b):
                    self._set(base, ENTRY_FIELDS["crc"], zlib.crc32(self.b[off : off + size]))
        self.set_header(header_crc=0)
        self.set_header(header_crc=zlib.crc32(self.b[:64]))
        return self

    def bytes(self) -> bytes:
        return bytes(self.b)


def rejects(data: bytes, code: str, match: str, **kwargs) -> BundleError:
    with pytest.raises(BundleError, match=match) as info:
        decode_bundle(data, **kwargs)
    assert info.value.code == code, (info.value.code, str(info.value))
    return info.value


def assert_same_bundle(a, b) -> None:
    assert json_format.MessageToDict(a.manifest) == json_format.MessageToDict(b.manifest)
    assert _same_header(a.model, b.model)
    np.testing.assert_array_equal(a.nodes, b.nodes)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.onnx == b.onnx


def _same_header(a: ModelHeader, b: ModelHeader) -> bool:
    for k, v in vars(a).items():
        w = getattr(b, k)
        if isinstance(v, np.ndarray):
            if not np.array_equal(v, w):
                return False
        elif v != w:
            return False
    return True


# --- round trip -------------------------------------------------------------------------------------------------


def test_round_trip_from_file(bundle_path, parts):
    b = read_bundle(bundle_path)
    size = bundle_path.stat().st_size
    assert b.path == bundle_path and b.file_size == size

    assert parts.manifest.schema == ""  # write_bundle leaves the caller's message alone
    written = BundleManifest()
    written.CopyFrom(parts.manifest)  # and stamps schema and format version into the stored copy
    written.schema = "nbvh.v1.BundleManifest"
    written.format_major, written.format_minor = fmt.FORMAT_MAJOR, 0  # no 1.1 feature: written as 1.0
    assert b.manifest.schema == "nbvh.v1.BundleManifest"
    assert b.manifest.bundle_bytes == size  # filled by the reader
    got = BundleManifest()
    got.CopyFrom(b.manifest)
    got.bundle_bytes = 0
    assert got == written
    assert b.manifest.model.parameter_count == 2**40 + 3
    assert dict(b.manifest.training.final_losses) == {"vis": 0.125, "depth": 0.125}
    assert list(b.manifest.source.import_warnings) == ["one", "two"]

    h, w = b.model, parts.header
    for name in (
        "levels",
        "features_per_level",
        "log2_table_size",
        "base_resolution",
        "points_per_segment",
        "mlp_width",
        "mlp_hidden_layers",
        "output_count",
        "lod_count",
        "node_count",
    ):
        assert getattr(h, name) == getattr(w, name), name
    for name in ("per_level_scale", "depth_epsilon", "normal_scale", "self_hit_guard"):
        assert getattr(h, name) == np.float32(getattr(w, name)), name  # stored as float32
    np.testing.assert_array_equal(h.norm_min, w.norm_min)
    np.testing.assert_array_equal(h.norm_max, w.norm_max)
    assert h.tensors == w.tensors
    assert h.grid == w.grid

    np.testing.assert_array_equal(b.nodes, parts.nodes)
    assert b.nodes.dtype == fmt.NODE_DTYPE
    for i, t in enumerate(parts.tensors):
        assert b.tensor(i).dtype == np.float16
        np.testing.assert_array_equal(b.tensor(i), t)
    np.testing.assert_array_equal(b.grid_table, parts.tensors[0])
    assert len(b.layers) == 2
    assert b.onnx == parts.onnx
    assert set(b.sections) == set(REQUIRED)
    assert (b.sections["MODL"], b.sections["NODE"], b.sections["WGHT"]) == (MODL_SIZE, 5 * 32, 832)
    assert b.sections["ONNX"] == len(parts.onnx)
    assert not bundle_path.with_name(bundle_path.name + ".tmp").exists()  # written through a renamed temporary


def test_decoded_arrays_are_read_only_views(bundle_path):
    b = read_bundle(bundle_path)
    assert not b.nodes.flags.writeable and not b.weights.flags.writeable
    with pytest.raises(ValueError):
        b.nodes["child"][0] = 3


@pytest.mark.parametrize("wrap", [bytes, bytearray, memoryview])
def test_decode_bundle_from_memory_equals_read_bundle(bundle_path, bundle_bytes, wrap):
    from_file = read_bundle(bundle_path)
    from_memory = decode_bundle(wrap(bundle_bytes))
    assert from_memory.path is None and from_memory.file_size == len(bundle_bytes)
    assert_same_bundle(from_file, from_memory)


def test_write_bundle_returns_size_and_rewrites_in_place(tmp_path, parts, bundle_path, bundle_bytes):
    size = write_bundle(bundle_path, parts.manifest, parts.header, parts.nodes, parts.tensors, parts.onnx)
    assert size == len(bundle_bytes) == bundle_path.stat().st_size
    assert bundle_path.read_bytes() == bundle_bytes  # deterministic for the same inputs


def test_write_bundle_refuses_inconsistent_inputs(tmp_path, parts):
    path = tmp_path / "x.nbvh"
    with pytest.raises(ValueError, match="NODE_DTYPE"):
        write_bundle(path, parts.manifest, parts.header, np.zeros(5, [("a", "<f8", 4)]), parts.tensors, b"")
    with pytest.raises(ValueError, match="tensors given"):
        write_bundle(path, parts.manifest, parts.header, parts.nodes, parts.tensors[:2], b"")
    bad = list(parts.tensors)
    bad[1] = bad[1][:, :-1]
    with pytest.raises(ValueError, match="tensor shape"):
        write_bundle(path, parts.manifest, parts.header, parts.nodes, bad, b"")
    assert not path.exists()


@pytest.mark.parametrize(
    "base,scale,levels",
    [
        (10, 1.4, 2),  # 10 * 1.4 = 14 in float64, 13.9999998 in float32
        (16, math.exp(math.log(2048 / 16) / 15), 16),  # the Instant-NGP grid 16..2048: level 15 is 2048 vs 2047
    ],
)
def test_round_trip_with_a_scale_float32_cannot_represent(tmp_path, parts, base, scale, levels):
    """The MODL stores per_level_scale as float32 and the reader re-derives the level table from it; the writer
    must therefore derive the table from the same float32 value, or it writes bundles nobody can open."""
    h = parts.header
    h.base_resolution, h.per_level_scale, h.levels = base, scale, levels
    h.tensors, _ = weight_layout(h.expected_tensor_shapes())
    tensors = [np.zeros((t.rows, t.cols), np.float16) for t in h.tensors]
    write_bundle(tmp_path / "s.nbvh", parts.manifest, h, parts.nodes, tensors, parts.onnx)
    b = read_bundle(tmp_path / "s.nbvh")
    assert [g.resolution for g in b.model.grid] == [g.resolution for g in h.grid]


# --- the byte layout the specification describes ----------------------------------------------------------------


def test_file_layout(bundle_bytes, parts):
    blob = Blob(bundle_bytes)
    assert bundle_bytes[:8] == b"\x89NBVH\r\n\x1a"
    assert (blob.header("major"), blob.header("minor")) == (1, 0)
    assert blob.header("header_size") == 64 and blob.header("entry_size") == 32
    assert blob.header("file_size") == len(bundle_bytes) and len(bundle_bytes) % 64 == 0
    assert blob.header("section_count") == 5 and blob.header("table_offset") == 64
    assert bundle_bytes[40:64] == bytes(24)  # reserved
    tags = [struct.unpack_from("4s", bundle_bytes, 64 + 32 * i)[0].decode() for i in range(5)]
    assert tags == list(REQUIRED)  # the writer's order
    expected_offset = 256  # table 64..224, first section on the next 64-byte boundary
    covered = np.zeros(len(bundle_bytes), bool)
    covered[:224] = True
    for tag in REQUIRED:
        off, size = blob.span(tag)
        assert off == expected_offset and off % 64 == 0
        assert blob.entry(tag, "flags") == 0 and blob.entry(tag, "reserved") == 0
        assert blob.entry(tag, "crc") == zlib.crc32(bundle_bytes[off : off + size])
        covered[off : off + size] = True
        expected_offset = (off + size + 63) // 64 * 64
    assert expected_offset == len(bundle_bytes)
    assert not np.frombuffer(bundle_bytes, np.uint8)[~covered].any()  # padding is zero
    assert blob.data("ONNX") == parts.onnx


def test_header_crc_is_zlib_crc32_with_its_field_zeroed(bundle_bytes):
    assert zlib.crc32(b"123456789") == 0xCBF43926  # CRC-32/ISO-HDLC check value, as the spec defines it
    head = bytearray(bundle_bytes[:64])
    stored = struct.unpack_from("<I", head, 36)[0]
    head[36:40] = bytes(4)
    assert zlib.crc32(head) == stored


def test_modl_fields_at_the_documented_offsets(bundle_bytes, parts):
    blob, h = Blob(bundle_bytes), parts.header
    assert blob.span("MODL")[1] == MODL_SIZE
    for name in (
        "levels",
        "features_per_level",
        "log2_table_size",
        "base_resolution",
        "points_per_segment",
        "mlp_width",
        "mlp_hidden_layers",
        "output_count",
        "lod_count",
        "node_count",
    ):
        assert blob.modl(name) == getattr(h, name), name
    assert blob.modl("grid_entries") == 128 and blob.modl("tensor_count") == 3 and blob.modl("flags") == 0
    assert blob.modl("per_level_scale") == 2.0
    np.testing.assert_array_equal(blob.modl("norm_min"), h.norm_min)
    np.testing.assert_array_equal(blob.modl("norm_max"), h.norm_max)
    assert blob.modl("depth_epsilon") == np.float32(0.01)
    assert blob.modl("normal_scale") == 10.0 and blob.modl("self_hit_guard") == np.float32(0.2)
    modl = blob.data("MODL")
    assert modl[52:64] == bytes(12) and modl[104:112] == bytes(8)  # reserved
    # Level table: level 0 is 4^3 = 64 entries, dense; level 1 is 8^3 > 64, hashed into 64 entries.
    levels = [struct.unpack_from("<4I", modl, LEVEL_TABLE + 16 * i) for i in range(16)]
    assert levels[:2] == [(4, 64, 0, 1), (8, 64, 64, 0)] and set(levels[2:]) == {(0, 0, 0, 0)}
    # Tensor table: grid 128x2 at 0, layer0 8x12 at 512, layer1 8x8 at 704 (each 64-byte aligned), fp16.
    tensors = [struct.unpack_from("<4I", modl, TENSOR_TABLE + 16 * i) for i in range(16)]
    assert tensors[:3] == [(0, 128, 2, 1), (512, 8, 12, 1), (704, 8, 8, 1)] and set(tensors[3:]) == {(0, 0, 0, 0)}
    wght = blob.data("WGHT")
    assert len(wght) == 832
    for (off, rows, cols, _), t in zip(tensors, parts.tensors):
        np.testing.assert_array_equal(np.frombuffer(wght, "<f2", rows * cols, off).reshape(rows, cols), t)


def test_node_records_at_the_documented_offsets(bundle_bytes, parts):
    blob = Blob(bundle_bytes)
    base = blob.entry("NODE", "offset")
    for i, rec in enumerate(parts.nodes):
        got = {k: blob._get(base + 32 * i, spec) for k, spec in NODE_FIELDS.items()}
        assert got["bmin"] == tuple(rec["bmin"]) and got["bmax"] == tuple(rec["bmax"])
        assert (got["child"], got["lod"], got["flags"], got["reserved"]) == (rec["child"], rec["lod"], 0, 0)


def test_manifest_is_proto3_json_with_proto_field_names(bundle_bytes):
    doc = json.loads(Blob(bundle_bytes).data("MANI").decode("utf-8"))
    assert doc["schema"] == "nbvh.v1.BundleManifest" and doc["format_major"] == 1
    assert "format_minor" not in doc  # proto3 JSON leaves default values out
    assert doc["model"]["grid"]["log2_table_size"] == 6 and doc["node_count"] == 5
    assert doc["model"]["parameter_count"] == str(2**40 + 3)  # 64-bit integers are JSON strings
    assert "bundle_bytes" not in doc
    assert list(doc) == sorted(doc)


# --- versioning -------------------------------------------------------------------------------------------------


def test_newer_minor_version_is_read(bundle_bytes):
    b = decode_bundle(Blob(bundle_bytes).set_header(minor=9).fix().bytes())
    assert b.model.levels == 2


def test_unknown_section_is_ignored(bundle_bytes):
    """A minor version may add sections: the table has room for a sixth entry before the first section."""
    blob = Blob(bundle_bytes + bytes(64))
    extra_off = len(bundle_bytes)
    blob.b[extra_off : extra_off + 5] = b"extra"
    struct.pack_into("<4sIQQII", blob.b, 64 + 5 * 32, b"XTRA", 0, extra_off, 5, zlib.crc32(b"extra"), 0)
    b = decode_bundle(blob.set_header(section_count=6, file_size=len(blob.b)).fix().bytes())
    assert b.sections["XTRA"] == 5 and b.model.levels == 2


def test_section_flags_and_reserved_fields_are_ignored(bundle_bytes):
    blob = Blob(bundle_bytes).set_entry("WGHT", flags=0xFFFFFFFF, reserved=7)
    assert_same_bundle(decode_bundle(blob.bytes()), decode_bundle(bundle_bytes))


# --- rejections: whole file and header --------------------------------------------------------------------------


def test_empty_file(tmp_path):
    rejects(b"", "truncated", "shorter than the 64-byte header")
    path = tmp_path / "empty.nbvh"
    path.write_bytes(b"")
    with pytest.raises(BundleError, match="is empty") as info:
        read_bundle(path)
    assert info.value.code == "truncated"


def test_shorter_than_the_header(bundle_bytes, tmp_path):
    rejects(bundle_bytes[:63], "truncated", "63 bytes, shorter than the 64-byte header")
    path = tmp_path / "short.nbvh"
    path.write_bytes(bundle_bytes[:10])
    with pytest.raises(BundleError, match="shorter than the 64-byte header") as info:
        read_bundle(path)
    assert info.value.code == "truncated"


@pytest.mark.parametrize("magic", [b"\x89PNG\r\n\x1a\n", b"\x09NBVH\r\n\x1a", b"\x89NBVH\n\x1a\x00", bytes(8)])
def test_bad_magic(bundle_bytes, magic):
    data = Blob(bundle_bytes).set_header(magic=magic).fix().bytes()
    rejects(data, "not_a_bundle", "bad magic .*not an .nbvh bundle")


def test_text_mode_transfer_is_not_a_bundle(bundle_bytes):
    rejects(bundle_bytes.replace(b"\r\n", b"\n"), "not_a_bundle", "bad magic")


@pytest.mark.parametrize("fix_crc", [True, False])
def test_future_major_version(bundle_bytes, fix_crc):
    blob = Blob(bundle_bytes).set_header(major=2, minor=0)
    if fix_crc:
        blob.fix()
    rejects(
        blob.bytes(),
        "future_version",
        rf"bundle format 2\.0 is newer than this reader \(1\.{fmt.FORMAT_MINOR}\); "
        "upgrade",
    )


def test_major_version_zero_is_unsupported(bundle_bytes):
    rejects(Blob(bundle_bytes).set_header(major=0).fix().bytes(), "unsupported", r"format 0\.0 is not supported")


@pytest.mark.parametrize("offset", [10, 12, 16, 24, 28, 32, 36, 40, 63])
def test_header_crc_mismatch(bundle_bytes, offset):
    data = bytearray(bundle_bytes)
    data[offset] ^= 0x40
    rejects(bytes(data), "corrupt", "header checksum mismatch")


@pytest.mark.parametrize(
    "fields,match",
    [
        ({"header_size": 80}, "header size 80"),
        ({"entry_size": 40}, "section entry size 40"),
        ({"section_count": 0}, "section count 0 out of range"),
        ({"section_count": 65}, "section count 65 out of range"),
        ({"table_offset": 0}, "section table lies outside the file"),
        ({"table_offset": 3776 - 100}, "section table lies outside the file"),
        ({"section_count": 6}, "section .* misaligned or outside the file"),  # a zero entry in the padding
    ],
)
def test_bad_header_fields(bundle_bytes, fields, match):
    rejects(Blob(bundle_bytes).set_header(**fields).fix().bytes(), "corrupt", match)


@pytest.mark.parametrize(
    "where",
    [
        "inside header",
        "after header",
        "inside section table",
        "after table",
        "inside MANI",
        "inside MODL",
        "inside NODE",
        "inside WGHT",
        "inside ONNX",
        "in final padding",
        "last byte",
    ],
)
def test_truncated(bundle_bytes, tmp_path, where):
    blob = Blob(bundle_bytes)
    cut = {
        "inside header": 40,
        "after header": 64,
        "inside section table": 100,
        "after table": 224,
        "last byte": len(bundle_bytes) - 1,
    }.get(where)
    if cut is None and where.startswith("inside "):
        off, size = blob.span(where.split()[1])
        cut = off + size // 2
    if cut is None:
        off, size = blob.span("ONNX")
        cut = off + size + 1
    data = bundle_bytes[:cut]
    err = rejects(
        data,
        "truncated",
        "shorter than the 64-byte header"
        if cut < 64
        else f"file is {cut} bytes but its header records {len(bundle_bytes)}",
    )
    path = tmp_path / "cut.nbvh"
    path.write_bytes(data)
    with pytest.raises(BundleError) as info:
        read_bundle(path)
    assert info.value.code == "truncated" and str(info.value) == str(err)


@pytest.mark.parametrize("extra", [b"\0", b"garbage", bytes(64)])
def test_trailing_garbage(bundle_bytes, extra):
    rejects(
        bundle_bytes + extra,
        "corrupt",
        f"file is {len(bundle_bytes) + len(extra)} bytes but its header records {len(bundle_bytes)}",
    )


def test_file_size_field_disagrees(bundle_bytes):
    n = len(bundle_bytes)
    rejects(Blob(bundle_bytes).set_header(file_size=n + 64).fix().bytes(), "truncated", "header records")
    rejects(Blob(bundle_bytes).set_header(file_size=n - 64).fix().bytes(), "corrupt", "header records")


def test_too_large(bundle_path, bundle_bytes):
    n = len(bundle_bytes)
    for call in (lambda m: read_bundle(bundle_path, max_bytes=m), lambda m: decode_bundle(bundle_bytes, max_bytes=m)):
        with pytest.raises(BundleError, match=f"bundle is {n} bytes, over the limit of {n - 1}") as info:
            call(n - 1)
        assert info.value.code == "too_large"
        assert call(n).file_size == n  # the limit is inclusive


def test_unreadable_paths(tmp_path):
    for path in (tmp_path, tmp_path / "missing.nbvh"):
        with pytest.raises(BundleError, match="cannot read") as info:
            read_bundle(path)
        assert info.value.code == "unreadable"
        assert str(path) in str(info.value)


# --- rejections: section table ----------------------------------------------------------------------------------


@pytest.mark.parametrize("tag", REQUIRED)
def test_section_misaligned(bundle_bytes, tag):
    blob = Blob(bundle_bytes)
    blob.set_entry(tag, offset=blob.entry(tag, "offset") + 8)
    rejects(blob.fix().bytes(), "corrupt", f"section {tag} .*misaligned or outside the file")


@pytest.mark.parametrize(
    "change", ["offset past end", "size past end", "huge offset", "over the table", "over the header"]
)
def test_section_outside_file(bundle_bytes, change):
    blob = Blob(bundle_bytes)
    n = len(bundle_bytes)
    fields = {
        "offset past end": {"offset": n},
        "size past end": {"size": n},
        "huge offset": {"offset": 1 << 62},
        "over the table": {"offset": 192},
        "over the header": {"offset": 0},
    }[change]
    blob.set_entry("WGHT", **fields)
    rejects(blob.fix().bytes(), "corrupt", "section WGHT .*misaligned or outside the file")


def test_sections_overlap(bundle_bytes):
    blob = Blob(bundle_bytes)
    modl_off, _ = blob.span("MODL")
    node_off, _ = blob.span("NODE")
    blob.set_entry("MODL", size=node_off - modl_off + 1)  # runs one byte into NODE
    rejects(blob.fix().bytes(), "corrupt", "sections MODL and NODE overlap")
    blob = Blob(bundle_bytes)
    blob.set_entry("ONNX", offset=blob.entry("WGHT", "offset"))  # two sections at the same place
    rejects(blob.fix().bytes(), "corrupt", "sections (WGHT and ONNX|ONNX and WGHT) overlap")


def test_duplicate_section(bundle_bytes):
    blob = Blob(bundle_bytes)
    blob.set_entry("ONNX", tag=b"MANI")
    rejects(blob.fix().bytes(), "corrupt", "section MANI appears twice")


@pytest.mark.parametrize("tag", REQUIRED)
def test_missing_required_section(bundle_bytes, tag):
    blob = Blob(bundle_bytes).set_entry(tag, tag=b"XTRA")
    rejects(blob.fix().bytes(), "corrupt", f"required section {tag} is missing")


def test_missing_last_section_by_count(bundle_bytes):
    rejects(Blob(bundle_bytes).set_header(section_count=4).fix().bytes(), "corrupt", "required section ONNX")


@pytest.mark.parametrize("tag", REQUIRED)
@pytest.mark.parametrize("where", ["first byte", "middle", "last byte", "stored crc"])
def test_section_crc_mismatch(bundle_bytes, tag, where):
    blob = Blob(bundle_bytes)
    off, size = blob.span(tag)
    if where == "stored crc":
        blob.set_entry(tag, crc=blob.entry(tag, "crc") ^ 1)
    else:
        blob.b[off + {"first byte": 0, "middle": size // 2, "last byte": size - 1}[where]] ^= 0x01
    rejects(blob.fix(sections=False).bytes(), "corrupt", f"section {tag} checksum mismatch")


# --- rejections: MODL -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "fields,match",
    [
        ({"levels": 0}, "levels = 0"),
        ({"levels": 17}, "levels = 17"),
        ({"features_per_level": 0}, "features_per_level = 0"),
        ({"features_per_level": 17}, "features_per_level = 17"),
        ({"log2_table_size": 3}, "log2_table_size = 3"),
        ({"log2_table_size": 27}, "log2_table_size = 27"),
        ({"base_resolution": 1}, "base_resolution = 1"),
        ({"base_resolution": (1 << 16) + 1}, "base_resolution = 65537"),
        ({"per_level_scale": 0.5}, "per_level_scale = 0.5"),
        ({"per_level_scale": 4.5}, "per_level_scale = 4.5"),
        ({"per_level_scale": float("nan")}, "per_level_scale = nan"),
        ({"points_per_segment": 1}, "points_per_segment = 1"),
        ({"points_per_segment": 65}, "points_per_segment = 65"),
        ({"mlp_width": 0}, "MLP 1 x 0"),
        ({"mlp_width": 1025}, "MLP 1 x 1025"),
        ({"mlp_hidden_layers": 0}, "MLP 0 x 8"),
        ({"mlp_hidden_layers": 17}, "MLP 17 x 8"),
        ({"output_count": 7}, "output_count = 7"),
        ({"lod_count": 0}, "lod_count = 0"),
        ({"lod_count": 17}, "lod_count = 17"),
        ({"node_count": 0}, "node_count = 0"),
        ({"tensor_count": 2}, "tensor_count = 2, expected at least 3"),
        ({"norm_max": (1.1, -0.1, 1.1)}, "normalisation box is empty or not finite"),
        ({"norm_min": (float("nan"), 0, 0)}, "normalisation box is empty or not finite"),
        ({"norm_max": (float("inf"), 1, 1)}, "normalisation box is empty or not finite"),
        ({"depth_epsilon": 0.0}, "depth epsilon / normal scale invalid"),
        ({"normal_scale": -1.0}, "depth epsilon / normal scale invalid"),
        ({"self_hit_guard": float("nan")}, "depth epsilon / normal scale invalid"),
        ({"grid_entries": 129}, "grid has 129 entries, its configuration implies 128"),
        ({"base_resolution": 3}, "grid has 128 entries, its configuration implies 91"),  # 27 dense + 64 hashed
    ],
)
def test_modl_bad_values(bundle_bytes, fields, match):
    rejects(Blob(bundle_bytes).set_modl(**fields).fix().bytes(), "corrupt", "MODL: .*" + match)


def test_modl_level_table_disagrees(bundle_bytes):
    blob = Blob(bundle_bytes)
    struct.pack_into("<I", blob.b, blob.entry("MODL", "offset") + LEVEL_TABLE + 16 + 8, 65)  # level 1 offset
    rejects(blob.fix().bytes(), "corrupt", r"MODL: level 1 table \(8, 64, 65, 0\) disagrees")


@pytest.mark.parametrize(
    "index,shape,match",
    [
        (0, (129, 2), "tensor 0 is 129x2 fp16, expected 128x2 fp16"),
        (1, (9, 12), "tensor 1 is 9x12 fp16, expected 8x12 fp16"),
        (1, (8, 11), "tensor 1 is 8x11 fp16, expected 8x12 fp16"),
        (2, (8, 12), "tensor 2 is 8x12 fp16, expected 8x8 fp16"),
    ],
)
def test_modl_tensor_shape_mismatch(bundle_bytes, index, shape, match):
    blob = Blob(bundle_bytes).set_tensor(index, rows=shape[0], cols=shape[1])
    rejects(blob.fix().bytes(), "corrupt", "MODL: " + match)


@pytest.mark.parametrize("index,offset", [(2, 832), (2, 832 - 64), (0, 1 << 31), (1, 513)])
def test_modl_tensor_outside_weights(bundle_bytes, index, offset):
    blob = Blob(bundle_bytes).set_tensor(index, offset=offset)
    rejects(blob.fix().bytes(), "corrupt", f"MODL: tensor {index} \\[{offset}, .*lies outside WGHT \\(832 bytes\\)")


def test_modl_tensor_outside_a_shrunken_weights_section(bundle_bytes):
    blob = Blob(bundle_bytes)
    blob.set_entry("WGHT", size=704)  # layer1 at 704 no longer fits
    rejects(blob.fix().bytes(), "corrupt", r"MODL: tensor 2 \[704, \+128\) lies outside WGHT \(704 bytes\)")


def test_modl_tensor_count_must_match_the_dtypes(bundle_bytes):
    blob = Blob(bundle_bytes).set_modl(tensor_count=4).set_tensor(3, offset=0, rows=1, cols=1, dtype=1)
    rejects(blob.fix().bytes(), "corrupt", "MODL: tensor_count = 4, expected 3 for grid fp16 and layers fp16")


@pytest.mark.parametrize("dtype", [0, 4, 10])
def test_modl_unknown_dtype(bundle_bytes, dtype):
    rejects(
        Blob(bundle_bytes).set_tensor(1, dtype=dtype).fix().bytes(),
        "unsupported",
        f"MODL: tensor 1 has dtype code {dtype}; this reader knows fp16 \\(1\\), int8 \\(2\\), fp32 \\(3\\)",
    )


@pytest.mark.parametrize("index,dtype", [(1, 2), (2, 2), (1, 3), (0, 3)])
def test_modl_network_dtypes_must_be_fp16_or_int8_and_layers_alike(bundle_bytes, index, dtype):
    rejects(
        Blob(bundle_bytes).set_tensor(index, dtype=dtype).fix().bytes(),
        "unsupported",
        "MODL: the grid table and the layers must each be fp16 or int8",
    )


def test_modl_wrong_size(bundle_bytes):
    blob = Blob(bundle_bytes)
    blob.set_entry("MODL", size=MODL_SIZE - 1)
    rejects(blob.fix().bytes(), "corrupt", "MODL section is 623 bytes, expected 624")


@pytest.mark.parametrize("hidden", [15, 16])
def test_modl_more_tensors_than_the_table_holds(bundle_bytes, hidden):
    """hidden_layers 15/16 pass the range check but need 17/18 tensors; the tensor table has 16 entries."""
    blob = Blob(bundle_bytes).set_modl(mlp_hidden_layers=hidden, tensor_count=hidden + 2)
    for i in range(3, 16):
        blob.set_tensor(i, offset=0, rows=1, cols=1, dtype=1)
    with pytest.raises(BundleError) as info:
        decode_bundle(blob.fix().bytes())
    assert info.value.code in ("corrupt", "unsupported")


# --- rejections: NODE -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "node,fields,match",
    [
        (2, {"child": 4}, "a child index points outside the node array"),  # children 4 and 5, only 0..4 exist
        (2, {"child": 5}, "a child index points outside the node array"),
        (0, {"child": 0xFFFFFFFF}, "a child index points outside the node array"),
        (2, {"child": 1}, "a child precedes its parent"),
        (2, {"child": 2}, "a child precedes its parent"),
        (3, {"child": 1}, "a child precedes its parent"),
        (3, {"lod": 2}, "a node's LoD is beyond lod_count 2"),
        (0, {"lod": 255}, "a node's LoD is beyond lod_count 2"),
        (1, {"bmin": (float("nan"), 0, 0)}, "non-finite box"),
        (4, {"bmax": (1, float("inf"), 1)}, "non-finite box"),
        (1, {"bmin": (0.6, 0, 0)}, r"a box has min > max"),
        (3, {"bmax": (1, 0.5, -1)}, r"a box has min > max"),
    ],
)
def test_node_bad_records(bundle_bytes, node, fields, match):
    rejects(Blob(bundle_bytes).set_node(node, **fields).fix().bytes(), "corrupt", "NODE: " + match)


def test_node_count_disagrees_with_modl(bundle_bytes):
    rejects(
        Blob(bundle_bytes).set_entry("NODE", size=4 * 32).fix().bytes(), "corrupt", "NODE holds 4 nodes, MODL says 5"
    )
    rejects(Blob(bundle_bytes).set_modl(node_count=6).fix().bytes(), "corrupt", "NODE holds 5 nodes, MODL says 6")


def test_node_section_not_whole_records(bundle_bytes):
    rejects(
        Blob(bundle_bytes).set_entry("NODE", size=5 * 32 - 4).fix().bytes(),
        "corrupt",
        "NODE section is 156 bytes, not a multiple of 32",
    )


def test_node_degenerate_box_is_accepted(bundle_bytes):
    b = decode_bundle(Blob(bundle_bytes).set_node(1, bmin=(0, 0, 0), bmax=(0, 1, 1)).fix().bytes())
    assert b.nodes["bmax"][1][0] == 0  # min == max is a flat box, not an error


# --- rejections: MANI -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        b"{not json",
        b"",
        b'{"node_count": "many"}',
        b'{"lods": 3}',
        b"\xff\xfe{}",
        b'{"schema": "\xc3"}',
        b"null",
        b"123",
    ],
)
def test_manifest_not_valid(bundle_bytes, text):
    rejects(Blob(bundle_bytes).put("MANI", text).fix().bytes(), "corrupt", "MANI: manifest is not valid nbvh.v1 JSON")


@pytest.mark.parametrize("text", [b"[]", b'"text"'])
def test_manifest_top_level_must_be_an_object(bundle_bytes, text):
    """proto3 JSON of a message is a JSON object; protobuf's parser happens to accept [] and strings."""
    rejects(Blob(bundle_bytes).put("MANI", text).fix().bytes(), "corrupt", "MANI")


def test_manifest_unknown_fields_are_ignored(bundle_bytes):
    text = b'{"schema": "nbvh.v1.BundleManifest", "format_major": 1, "added_in_1_1": {"x": [1, 2]}}'
    b = decode_bundle(Blob(bundle_bytes).put("MANI", text).fix().bytes())
    assert b.manifest.schema == "nbvh.v1.BundleManifest" and b.manifest.node_count == 0


def test_manifest_accepts_lower_camel_case_names(bundle_bytes):
    b = decode_bundle(Blob(bundle_bytes).put("MANI", b'{"nodeCount": 5, "onnxOpset": "18"}').fix().bytes())
    assert b.manifest.node_count == 5 and b.manifest.onnx_opset == "18"


# --- fuzzing ----------------------------------------------------------------------------------------------------


def _unchecked_bytes(data: bytes) -> np.ndarray:
    """Bytes no check covers: padding between / after sections and the section entries' flags and reserved."""
    blob = Blob(data)
    free = np.ones(len(data), bool)
    free[:64] = False
    for i in range(5):
        base = 64 + 32 * i
        free[base : base + 32] = False
        free[base + 4 : base + 8] = True
        free[base + 28 : base + 32] = True
    for tag in REQUIRED:
        off, size = blob.span(tag)
        free[off : off + size] = False
    return free


def test_fuzz_single_byte_flips(bundle_bytes):
    rng = np.random.default_rng(1234)
    free = _unchecked_bytes(bundle_bytes)
    reference = decode_bundle(bundle_bytes)
    outcomes = {"rejected": 0, "ignored": 0}
    for _ in range(300):
        pos = int(rng.integers(len(bundle_bytes)))
        data = bytearray(bundle_bytes)
        data[pos] ^= int(rng.integers(1, 256))
        try:
            b = decode_bundle(bytes(data))
        except BundleError as exc:
            assert not free[pos], f"flip at {pos} (unchecked byte) rejected: {exc}"
            outcomes["rejected"] += 1
            continue
        assert free[pos], f"flip at byte {pos} was accepted"
        assert_same_bundle(b, reference)
        outcomes["ignored"] += 1
    assert outcomes["rejected"] > 200 and outcomes["ignored"] > 0


def test_fuzz_truncations(bundle_bytes):
    rng = np.random.default_rng(99)
    for cut in rng.integers(0, len(bundle_bytes), 100):
        with pytest.raises(BundleError) as info:
            decode_bundle(bundle_bytes[: int(cut)])
        assert info.value.code == "truncated"


def test_fuzz_tampered_fields_with_valid_crcs(bundle_bytes):
    """Random values in every MODL and NODE field, CRCs rebuilt: the only outcomes are a bundle or BundleError."""
    rng = np.random.default_rng(7)
    blob = Blob(bundle_bytes)
    targets = [("MODL", o) for o in range(0, 112, 4)] + [("MODL", LEVEL_TABLE + o) for o in range(0, 64, 4)]
    targets += [("MODL", TENSOR_TABLE + o) for o in range(0, 64, 4)]
    targets += [("NODE", o) for o in range(0, 160, 4)]
    for _ in range(150):
        tag, rel = targets[int(rng.integers(len(targets)))]
        t = Blob(bundle_bytes)
        value = int(rng.choice([0, 1, 2, 3, 7, 255, 0xFFFFFFFF, 0x7FC00000, 0x3F800000, int(rng.integers(1 << 32))]))
        struct.pack_into("<I", t.b, blob.entry(tag, "offset") + rel, value)
        try:
            decode_bundle(t.fix().bytes())
        except BundleError:
            pass


# --- the specification's worked example -------------------------------------------------------------------------


def _dump(doc: str, first_line: str) -> bytes:
    """The bytes of the xxd block in the document whose first line starts with ``first_line``."""
    lines = doc.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(first_line))
    out = b""
    for line in lines[start:]:
        if not line[:8].strip() or line.startswith("```"):
            break
        out += bytes.fromhex(line[10:49].replace(" ", ""))
    return out


def test_worked_example_in_the_specification_is_consistent():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[3] / "docs" / "bundle-format.md").read_text()
    head = _dump(doc, "00000000: ")
    table = _dump(doc, "00000040: ")
    assert len(head) == 64 and len(table) == 160
    blob = Blob(head + table)
    assert head[:8] == fmt.MAGIC and blob.header("major") == 1 and blob.header("section_count") == 5
    assert zlib.crc32(head[:36] + bytes(4) + head[40:]) == blob.header("header_crc")
    end = 224
    for i, tag in enumerate(REQUIRED):
        got_tag, _, off, size, _, _ = struct.unpack_from("<4sIQQII", table, 32 * i)
        assert got_tag.decode() == tag and off == (end + 63) // 64 * 64
        end = off + size
    assert blob.header("file_size") == (end + 63) // 64 * 64 == 6016
    modl = _dump(doc, "000001c0: ")
    assert struct.unpack_from("<12I", modl) == (2, 2, 6, 4, 3, 8, 1, 8, 2, 5, 128, 3)


# --- format 1.1: a constant albedo in MODL ----------------------------------------------------------------------


def test_constant_albedo_round_trips_at_its_documented_offsets(tmp_path, parts):
    h = parts.header
    h.constant_albedo = np.array([0.8, 0.25, 0.5], np.float32)
    write_bundle(tmp_path / "c.nbvh", parts.manifest, h, parts.nodes, parts.tensors, parts.onnx)
    data = (tmp_path / "c.nbvh").read_bytes()
    b = read_bundle(tmp_path / "c.nbvh")
    np.testing.assert_array_equal(b.model.constant_albedo, h.constant_albedo)
    assert b.manifest.format_minor == 1 and struct.unpack_from("<H", data, 10)[0] == 1  # the lowest that fits
    modl = Blob(data).data("MODL")
    assert struct.unpack_from("<I", modl, 48)[0] == fmt.MODEL_FLAG_CONSTANT_ALBEDO
    np.testing.assert_array_equal(np.frombuffer(modl, "<f4", 3, 52), h.constant_albedo)
    plain = tmp_path / "p.nbvh"
    h.constant_albedo = None
    write_bundle(plain, parts.manifest, h, parts.nodes, parts.tensors, parts.onnx)
    assert read_bundle(plain).model.constant_albedo is None
    assert struct.unpack_from("<H", plain.read_bytes(), 10)[0] == 0  # without 1.1 features: written as 1.0


@pytest.mark.parametrize("value", [1.5, -0.1, float("nan")])
def test_constant_albedo_outside_the_unit_range_is_corrupt(tmp_path, parts, value):
    h = parts.header
    h.constant_albedo = np.array([0.5, value, 0.5], np.float32)
    write_bundle(tmp_path / "c.nbvh", parts.manifest, h, parts.nodes, parts.tensors, parts.onnx)
    with pytest.raises(BundleError, match="constant albedo") as err:
        read_bundle(tmp_path / "c.nbvh")
    assert err.value.code == "corrupt"


# --- format 1.2: int8 weights with float32 scales ---------------------------------------------------------------


def _int8_parts(parts, grid: bool = True, mlp: bool = True):
    """parts' header with an int8 grid and/or layers, and tensors to match: integers and positive scales."""
    h = parts.header
    h.grid_dtype = fmt.DTYPE_INT8 if grid else fmt.DTYPE_FP16
    h.mlp_dtype = fmt.DTYPE_INT8 if mlp else fmt.DTYPE_FP16
    h.tensors, _ = weight_layout(h.expected_tensor_specs())
    rng = np.random.default_rng(3)
    tensors = [
        rng.integers(-127, 128, (t.rows, t.cols)).astype(np.int8)
        if t.dtype == fmt.DTYPE_INT8
        else rng.uniform(0.001, 0.1, (t.rows, t.cols)).astype(np.float32)
        if t.dtype == fmt.DTYPE_FP32
        else rng.uniform(-1, 1, (t.rows, t.cols)).astype(np.float16)
        for t in h.tensors
    ]
    return h, tensors


@pytest.mark.parametrize("grid,mlp", [(True, True), (True, False), (False, True)])
def test_int8_round_trip(tmp_path, parts, grid, mlp):
    h, tensors = _int8_parts(parts, grid, mlp)
    write_bundle(tmp_path / "q.nbvh", parts.manifest, h, parts.nodes, tensors, parts.onnx)
    data = (tmp_path / "q.nbvh").read_bytes()
    b = read_bundle(tmp_path / "q.nbvh")
    assert struct.unpack_from("<H", data, 10)[0] == b.manifest.format_minor == 2
    assert (b.model.grid_dtype, b.model.mlp_dtype) == (h.grid_dtype, h.mlp_dtype)
    # H = 1: grid + 2 layers, then a (levels x F) grid scale and one (8 + 8) x 1 scale column for int8 layers.
    expected = 3 + (1 if grid else 0) + (1 if mlp else 0)
    assert len(b.model.tensors) == expected == struct.unpack_from("<I", Blob(data).data("MODL"), 44)[0]
    for i, t in enumerate(tensors):
        assert b.tensor(i).dtype == t.dtype
        np.testing.assert_array_equal(b.tensor(i), t)
    levels = np.repeat(np.arange(h.levels), [g.entries for g in h.grid])
    grid_value = tensors[0].astype(np.float32) * (tensors[3][levels] if grid else 1)
    np.testing.assert_array_equal(b.dequantized(0), grid_value)
    column = tensors[-1] if mlp else np.ones((16, 1), np.float32)
    assert column.shape == (16, 1)
    for layer, rows in ((1, slice(0, 8)), (2, slice(8, 16))):
        np.testing.assert_array_equal(b.dequantized(layer), tensors[layer].astype(np.float32) * column[rows])
    names = b.model.tensor_names()
    assert names[:3] == ["grid_table", "layer0", "layer1"] and names[3:] == (
        (["grid_table_scale"] if grid else []) + (["layer_scales"] if mlp else [])
    )


def test_int8_tensors_must_be_given_as_int8(tmp_path, parts):
    h, tensors = _int8_parts(parts)
    tensors[0] = tensors[0].astype(np.float32) + 0.4  # would be truncated silently
    with pytest.raises(ValueError, match="int8 tensor was given as float32"):
        write_bundle(tmp_path / "q.nbvh", parts.manifest, h, parts.nodes, tensors, parts.onnx)


@pytest.mark.parametrize("value", [0.0, -0.5, float("nan"), float("inf")])
def test_int8_scales_must_be_finite_and_positive(tmp_path, parts, value):
    h, tensors = _int8_parts(parts)
    tensors[4][11, 0] = value  # layer1's scale of row 3
    write_bundle(tmp_path / "q.nbvh", parts.manifest, h, parts.nodes, tensors, parts.onnx)
    with pytest.raises(BundleError, match="scale tensor 4 holds a value that is not finite and positive") as err:
        read_bundle(tmp_path / "q.nbvh")
    assert err.value.code == "corrupt"


def test_int8_scale_tensor_with_the_wrong_shape_or_dtype(tmp_path, parts):
    h, tensors = _int8_parts(parts)
    write_bundle(tmp_path / "q.nbvh", parts.manifest, h, parts.nodes, tensors, parts.onnx)
    data = (tmp_path / "q.nbvh").read_bytes()
    rejects(Blob(data).set_tensor(3, rows=3).fix().bytes(), "corrupt", "MODL: tensor 3 is 3x2 fp32, expected 2x2 fp32")
    rejects(
        Blob(data).set_tensor(4, dtype=1).fix().bytes(), "corrupt", "MODL: tensor 4 is 16x1 fp16, expected 16x1 fp32"
    )
    rejects(
        Blob(data).set_modl(tensor_count=4).fix().bytes(),
        "corrupt",
        "MODL: tensor_count = 4, expected 5 for grid int8 and layers int8",
    )


# --- format 1.2: the point-normal MLP ---------------------------------------------------------------------------


@pytest.mark.parametrize("int8", [False, True])
def test_point_normal_mlp_round_trips_at_its_documented_offsets(tmp_path, parts, int8):
    h = parts.header
    h.point_normal_width, h.point_normal_layers = 6, 2
    h, tensors = _int8_parts(parts, grid=int8, mlp=int8) if int8 else (h, None)
    if tensors is None:
        h.tensors, _ = weight_layout(h.expected_tensor_specs())
        rng = np.random.default_rng(5)
        tensors = [rng.uniform(-1, 1, (t.rows, t.cols)).astype(np.float16) for t in h.tensors]
    # grid, layer0 (8 x 12), layer1 (8 x 8); then normal layers 6 x 4 (L*F = 4), 6 x 6, 3 x 6; then scales.
    assert [(t.rows, t.cols) for t in h.tensors[:6]] == [(128, 2), (8, 12), (8, 8), (6, 4), (6, 6), (3, 6)]
    write_bundle(tmp_path / "p.nbvh", parts.manifest, h, parts.nodes, tensors, parts.onnx)
    data = (tmp_path / "p.nbvh").read_bytes()
    b = read_bundle(tmp_path / "p.nbvh")
    assert b.manifest.format_minor == 2 and b.model.point_normals
    assert (b.model.point_normal_width, b.model.point_normal_layers) == (6, 2)
    modl = Blob(data).data("MODL")
    assert struct.unpack_from("<I", modl, 48)[0] & fmt.MODEL_FLAG_POINT_NORMALS
    assert struct.unpack_from("<II", modl, 104) == (6, 2)
    names = b.model.tensor_names()
    assert names[3:6] == ["normal_layer0", "normal_layer1", "normal_layer2"]
    if int8:  # one scale column for all five layers: 8 + 8 + 6 + 6 + 3 rows
        assert names[6:] == ["grid_table_scale", "layer_scales"] and b.tensor(7).shape == (31, 1)
        np.testing.assert_array_equal(b.dequantized(5), tensors[5].astype(np.float32) * tensors[7][28:31])
    for i, t in enumerate(tensors):
        np.testing.assert_array_equal(b.tensor(i), t)


@pytest.mark.parametrize(
    "width,layers,match",
    [(0, 2, "point-normal MLP 2 x 0"), (8, 0, "point-normal MLP 0 x 8"), (2000, 1, "point-normal MLP 1 x 2000")],
)
def test_point_normal_mlp_shape_out_of_range(bundle_bytes, width, layers, match):
    blob = Blob(bundle_bytes).set_modl(flags=fmt.MODEL_FLAG_POINT_NORMALS)
    struct.pack_into("<II", blob.b, blob.entry("MODL", "offset") + 104, width, layers)
    rejects(blob.fix().bytes(), "corrupt", "MODL: invalid " + match)


def test_point_normal_flag_without_its_tensors(bundle_bytes):
    blob = Blob(bundle_bytes).set_modl(flags=fmt.MODEL_FLAG_POINT_NORMALS)
    struct.pack_into("<II", blob.b, blob.entry("MODL", "offset") + 104, 4, 1)
    rejects(blob.fix().bytes(), "corrupt", "MODL: invalid tensor_count = 3, expected at least 5")
