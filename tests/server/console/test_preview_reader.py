"""The preview's TypeScript bundle reader and traversal (server/console/src/preview/bundle.ts, traversal.ts) in
headless Chromium against the reference: what it decodes from 1.0, 1.1 and 1.2 bundles (int8 weights, point
normals, constant albedo) equals ``read_bundle``'s; it refuses damaged files with the reference reader's error
code; and the first leaf of every camera ray and its chord equal ``first_leaf``'s."""

from __future__ import annotations

import base64
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import json_format

from nbvh.client.bundle import BundleError, decode_bundle, read_bundle, write_bundle
from nbvh.client.bundle import format as fmt
from nbvh.client.query.traversal import CutTree, first_leaf
from nbvh.worker.engine.export_onnx import build_graph
from tests.server.console.preview_page import (
    camera_rays,
    open_preview,
    orbit_view,
    random_bundle,
)
from tests.support.bundles import small_header, small_manifest, small_nodes, small_tensors

pytestmark = pytest.mark.slow  # a browser and a console build: seconds


@pytest.fixture(scope="module")
def bundles(preview_site, random_cut_tree) -> dict[str, Path]:
    """small: the five-node 1.0 bundle of the codec tests; albedo: 1.1; int8: 1.2 with int8 weights, point normals
    and a constant albedo over a random tree with two LoDs."""
    folder = preview_site.bundles
    header = small_header()
    small = folder / "small.nbvh"
    onnx = build_graph(header).SerializeToString()
    write_bundle(small, small_manifest(header), header, small_nodes(), small_tensors(header), onnx)
    rng = np.random.default_rng(3)
    return {
        "small": small,
        "albedo": random_bundle(folder / "albedo.nbvh", random_cut_tree(rng, 12), constant_albedo=(0.8, 0.5, 0.25)),
        "int8": random_bundle(
            folder / "int8.nbvh",
            random_cut_tree(rng, 40, lod_starts=(15,)),
            int8=True,
            point_normals=True,
            constant_albedo=(0.2, 0.4, 0.6),
        ),
    }


def _same_json(reference, ours, where: str = "manifest") -> None:
    """proto3 JSON (64-bit integers as strings) against the preview's decoded manifest (numbers)."""
    if isinstance(reference, dict):
        assert isinstance(ours, dict), where
        assert set(reference) <= set(ours), f"{where}: missing {set(reference) - set(ours)}"
        for key, value in reference.items():
            _same_json(value, ours[key], f"{where}.{key}")
    elif isinstance(reference, list):
        assert len(reference) == len(ours), where
        for i, (a, b) in enumerate(zip(reference, ours)):
            _same_json(a, b, f"{where}[{i}]")
    elif isinstance(reference, str) and isinstance(ours, int | float):
        assert int(reference) == ours, where
    else:
        assert reference == ours, where


@pytest.mark.parametrize("name", ["small", "albedo", "int8"])
def test_reader_decodes_what_the_reference_reader_decodes(chromium_browser, preview_site, bundles, name):
    ref = read_bundle(bundles[name])
    page = open_preview(chromium_browser, preview_site, bundles[name].name)
    got = page.call("inspect")
    page.page.close()
    m = ref.model
    assert (got["formatMajor"], got["formatMinor"]) == (fmt.FORMAT_MAJOR, m.minimum_minor)
    assert got["fileSize"] == ref.file_size
    assert got["sections"] == ref.sections
    gm = got["model"]
    scalars = {
        "levels": m.levels,
        "featuresPerLevel": m.features_per_level,
        "log2TableSize": m.log2_table_size,
        "baseResolution": m.base_resolution,
        "pointsPerSegment": m.points_per_segment,
        "mlpWidth": m.mlp_width,
        "mlpHiddenLayers": m.mlp_hidden_layers,
        "lodCount": m.lod_count,
        "nodeCount": m.node_count,
        "gridEntries": m.grid_entries,
        "gridDtype": m.grid_dtype,
        "mlpDtype": m.mlp_dtype,
        "pointNormalWidth": m.point_normal_width,
        "pointNormalLayers": m.point_normal_layers,
    }
    assert {k: gm[k] for k in scalars} == scalars
    for ours, theirs in (
        ("perLevelScale", m.per_level_scale),
        ("depthEpsilon", m.depth_epsilon),
        ("normalScale", m.normal_scale),
        ("selfHitGuard", m.self_hit_guard),
    ):
        assert gm[ours] == pytest.approx(theirs, rel=0, abs=0), ours
    assert gm["normMin"] == m.norm_min.tolist() and gm["normMax"] == m.norm_max.tolist()
    albedo = None if m.constant_albedo is None else m.constant_albedo.tolist()
    assert gm["constantAlbedo"] == albedo
    assert [(g["resolution"], g["entries"], g["entryOffset"], g["dense"]) for g in gm["grid"]] == [
        (g.resolution, g.entries, g.entry_offset, g.dense) for g in m.grid
    ]
    assert [(t["offset"], t["rows"], t["cols"], t["dtype"]) for t in gm["tensors"]] == [
        (t.offset, t.rows, t.cols, t.dtype) for t in m.tensors
    ]
    nodes = got["nodes"]
    assert nodes["count"] == m.node_count
    np.testing.assert_array_equal(np.array(nodes["bmin"]).reshape(-1, 3), ref.nodes["bmin"])
    np.testing.assert_array_equal(np.array(nodes["bmax"]).reshape(-1, 3), ref.nodes["bmax"])
    assert nodes["child"] == ref.nodes["child"].tolist() and nodes["lod"] == ref.nodes["lod"].tolist()
    names = m.tensor_names()
    for i, t in enumerate(got["tensors"]):
        values = ref.dequantized(i) if i < m.network_tensor_count else ref.tensor(i).astype(np.float32)
        assert t["name"] == names[i]
        np.testing.assert_array_equal(np.array(t["first"], np.float32), values.reshape(-1)[:8])
        assert t["sum"] == pytest.approx(float(values.astype(np.float64).sum()), rel=1e-9, abs=1e-9)
        assert t["sumAbs"] == pytest.approx(float(np.abs(values.astype(np.float64)).sum()), rel=1e-9)
    _same_json(json_format.MessageToDict(ref.manifest, preserving_proto_field_name=True), got["manifest"])


def _sections(data: bytes) -> dict[bytes, tuple[int, int, int]]:
    """tag -> (table entry offset, section offset, size)."""
    out = {}
    count = struct.unpack_from("<I", data, 24)[0]
    for i in range(count):
        at = 64 + 32 * i
        tag, _, off, size, _, _ = fmt.SECTION_ENTRY.unpack_from(data, at)
        out[tag] = (at, off, size)
    return out


def _with_section(data: bytes, tag: bytes, edit, new_size: int | None = None) -> bytes:
    """``data`` with section ``tag`` edited in place (``edit(bytearray)``) and its CRC recomputed, so only the
    structural check under test can refuse it."""
    out = bytearray(data)
    at, off, size = _sections(data)[tag]
    section = bytearray(out[off : off + size])
    edit(section)
    if new_size is not None:  # a shorter section (e.g. a new manifest) in the same slot
        size = new_size
        out[off : off + len(section)] = section + bytes(max(0, new_size - len(section)))
        section = section[:size]
    else:
        out[off : off + size] = section
    struct.pack_into("<QI", out, at + 16, size, zlib.crc32(bytes(section)))
    return bytes(out)


def _with_header(data: bytes, offset: int, value: bytes) -> bytes:
    out = bytearray(data)
    out[offset : offset + len(value)] = value
    out[36:40] = b"\0\0\0\0"
    out[36:40] = zlib.crc32(bytes(out[:64])).to_bytes(4, "little")
    return bytes(out)


def _manifest(data: bytes, text: bytes) -> bytes:
    _, _, size = _sections(data)[b"MANI"]
    assert len(text) <= size + 63  # the slot runs to the next 64-byte boundary

    def put(section: bytearray) -> None:
        section[:] = text

    return _with_section(data, b"MANI", put, new_size=len(text))


def _damaged(good: bytes) -> dict[str, bytes]:
    def u32(offset: int, value: int):
        return lambda s: struct.pack_into("<I", s, offset, value)

    node_child = lambda s: struct.pack_into("<I", s, 32 * 2 + 24, 1)  # noqa: E731 (node 2's child before it)
    return {
        "empty": b"",
        "short": good[:40],
        "magic": b"\x89NBVH\n\x1a" + good[7:],
        "future major": _with_header(good, 8, struct.pack("<H", 2)),
        "major 0": _with_header(good, 8, struct.pack("<H", 0)),
        "header crc": good[:40] + bytes([good[40] ^ 1]) + good[41:],
        "truncated": good[:-64],
        "trailing": good + bytes(64),
        "section crc": (lambda b: bytes(b[:1100]) + bytes([b[1100] ^ 0xFF]) + bytes(b[1101:]))(good),
        "section count": _with_header(good, 24, struct.pack("<I", 0)),
        "levels 0": _with_section(good, b"MODL", u32(0, 0)),
        "dtype 9": _with_section(good, b"MODL", u32(368 + 12, 9)),
        "int8 grid": _with_section(good, b"MODL", u32(368 + 12, 2)),
        "grid entries": _with_section(good, b"MODL", u32(40, 129)),
        "child order": _with_section(good, b"NODE", node_child),
        "node lod": _with_section(good, b"NODE", lambda s: s.__setitem__(32 * 3 + 28, 7)),
        "not json": _manifest(good, b"{not json"),
        "not an object": _manifest(good, b"[]"),
        "bad member": _manifest(good, b'{"node_count": "five"}'),
        "bad nested member": _manifest(good, b'{"model": {"grid": {"levels": -1}}}'),
        "not utf-8": _manifest(good, b'{"producer": "\xff"}'),
        "unknown member": _manifest(good, b'{"producer": "x", "something_new": [1, 2]}'),
        "camel case": _manifest(good, b'{"formatMajor": 1, "nodeCount": "5", "source": {"upAxis": "Z"}}'),
    }


def test_reader_refuses_what_the_reference_refuses_with_its_code(chromium_browser, preview_site, bundles):
    good = bundles["small"].read_bytes()
    page = open_preview(chromium_browser, preview_site, bundles["small"].name)
    codes = {}
    for what, data in _damaged(good).items():
        try:
            decode_bundle(data)
            reference = None
        except BundleError as exc:
            reference = exc.code
        ours = page.call("decodeError", base64.b64encode(data).decode())
        codes[what] = (reference, ours)
    page.page.close()
    assert {k: v for k, v in codes.items() if v[0] != v[1]} == {}, json.dumps(codes, indent=1)
    # The cases cover every code a reader of bytes gives, and acceptance.
    assert {v[0] for v in codes.values()} == {
        None,
        "truncated",
        "not_a_bundle",
        "future_version",
        "unsupported",
        "corrupt",
    }


@pytest.mark.parametrize("name", ["small", "int8"])
def test_first_leaf_of_every_camera_ray_equals_the_reference(chromium_browser, preview_site, bundles, name):
    ref = read_bundle(bundles[name])
    tree = CutTree.from_records(ref.nodes)
    page = open_preview(chromium_browser, preview_site, bundles[name].name)
    width, height = 48, 36
    for lod in range(ref.model.lod_count):
        for yaw in (0.6, 2.5):
            view = orbit_view(tree.bmin[0], tree.bmax[0], yaw=yaw, pitch=0.35 * (1 - lod))
            o, d = camera_rays(view, width, height)
            got = page.call("firstLeaves", o.reshape(-1).tolist(), d.reshape(-1).tolist(), lod)
            leaf, t0, t1 = first_leaf(tree, o, d, np.full(len(o), lod))
            assert got["leaf"] == leaf.tolist(), f"LoD {lod}, yaw {yaw}"
            reached = leaf >= 0
            assert reached.mean() > 0.2  # the view sees the tree
            np.testing.assert_allclose(np.array(got["ta"], float)[reached], t0[reached], rtol=1e-12)
            np.testing.assert_allclose(np.array(got["tb"], float)[reached], t1[reached], rtol=1e-12)
    page.page.close()
