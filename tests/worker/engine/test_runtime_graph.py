"""The exported ONNX graph against the model math of docs/bundle-format.md, and the runtime on a real graph.

The key check is that a reader written from the specification alone (struct offsets, the hash-grid and MLP rules,
the decoding) reproduces what the bundle's ONNX graph computes: :func:`parse_bundle` and :func:`evaluate` below use
no nbvh code at all. No training: the weights are random."""

from __future__ import annotations

import math
import struct
import zlib
from types import SimpleNamespace

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto

from nbvh.client.bundle import format as fmt
from nbvh.client.bundle import write_bundle
from nbvh.client.query import CutTree, NeuralBVH
from nbvh.proto.manifest import BundleManifest
from nbvh.worker.engine.export_onnx import build_graph, check_graph
from tests.support.bundles import tiny_model_header

# --- a reader and evaluator written from the specification ------------------------------------------------------

SPEC_NODE = np.dtype(
    {
        "names": ["bmin", "bmax", "child", "lod"],
        "formats": [("<f4", 3), ("<f4", 3), "<u4", "u1"],
        "offsets": [0, 12, 24, 28],
        "itemsize": 32,
    }
)


def parse_bundle(data: bytes) -> SimpleNamespace:
    magic, major, _minor, header_size, file_size, count, table, entry_size, crc = struct.unpack_from(
        "<8sHHIQIIII", data, 0
    )
    assert magic == b"\x89NBVH\r\n\x1a" and major == 1 and header_size == 64 and file_size == len(data)
    assert zlib.crc32(data[:36] + bytes(4) + data[40:64]) == crc
    sections = {}
    for i in range(count):
        tag, _flags, off, size, s_crc, _ = struct.unpack_from("<4sIQQII", data, table + i * entry_size)
        assert off % 64 == 0 and zlib.crc32(data[off : off + size]) == s_crc
        sections[tag.decode()] = data[off : off + size]
    m = sections["MODL"]
    u = struct.unpack_from("<16I", m, 0)
    f = struct.unpack_from("<12f", m, 64)
    levels = [struct.unpack_from("<4I", m, 112 + 16 * i) for i in range(u[0])]
    tensors = [struct.unpack_from("<4I", m, 368 + 16 * i) for i in range(u[11])]
    w = sections["WGHT"]
    arrays = [
        np.frombuffer(w, "<f2", rows * cols, off).reshape(rows, cols).astype(np.float64)
        for off, rows, cols, dtype in tensors
        if dtype == 1
    ]
    return SimpleNamespace(
        levels=levels,
        features=u[1],
        table_size=1 << u[2],
        points=u[4],
        lod_count=u[8],
        node_count=u[9],
        norm_min=np.array(f[1:4], np.float64),
        norm_max=np.array(f[4:7], np.float64),
        depth_epsilon=f[7],
        normal_scale=f[8],
        self_hit_guard=f[9],
        grid=arrays[0],
        layers=arrays[1:],
        tensors=tensors,
        nodes=np.frombuffer(sections["NODE"], SPEC_NODE),
        sections=sections,
    )


def evaluate(spec: SimpleNamespace, entry: np.ndarray, exit_: np.ndarray) -> dict[str, np.ndarray]:
    """The per-segment network, step by step as the specification states it, in float64."""
    s = 1 / (1 + np.exp(-(last_hidden(spec, entry, exit_) @ spec.layers[-1].T)))
    n01 = np.clip((s[:, 2:5] - 0.5) * spec.normal_scale + 0.5, 0, 1)
    v = 2 * n01 - 1
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return {
        "visibility": s[:, 0],
        "depth": s[:, 1],
        "normal": v / np.maximum(length, 1e-12),
        "albedo": s[:, 5:8],
        "normal_length": length[:, 0],
    }


def last_hidden(spec: SimpleNamespace, entry: np.ndarray, exit_: np.ndarray) -> np.ndarray:
    """Encoding and every MLP layer but the output layer."""
    n, p = len(entry), spec.points
    along = np.arange(p) / (p - 1)
    points = entry[:, None, :] + (exit_ - entry)[:, None, :] * along[None, :, None]  # (N, P, 3)
    x = np.clip((points - spec.norm_min) / (spec.norm_max - spec.norm_min), 0, 1).reshape(-1, 3)
    per_level = []
    for res, entries, offset, dense in spec.levels:
        pos = x * (res - 1)
        cell = np.clip(np.floor(pos), 0, res - 2)
        frac = pos - cell
        cell = cell.astype(np.int64)
        acc = np.zeros((len(x), spec.features))
        for c in range(8):
            bit = np.array([c & 1, (c >> 1) & 1, (c >> 2) & 1])
            v = cell + bit
            if dense:
                assert entries == res**3
                local = v[:, 0] + v[:, 1] * res + v[:, 2] * res * res
            else:  # 32-bit wrapping arithmetic, as a C++ reader would do it
                u = v.astype(np.uint32)
                h = (u[:, 0] * np.uint32(1)) ^ (u[:, 1] * np.uint32(2654435761)) ^ (u[:, 2] * np.uint32(805459861))
                local = (h & np.uint32(spec.table_size - 1)).astype(np.int64)
            weight = np.prod(np.where(bit == 1, frac, 1 - frac), axis=1)
            acc += weight[:, None] * spec.grid[offset + local]
        per_level.append(acc)
    h = np.stack(per_level, axis=1).reshape(n, -1)  # point-major, then level, then feature
    for w in spec.layers[:-1]:
        h = np.maximum(h @ w.T, 0)
    return h


# --- bundles ----------------------------------------------------------------------------------------------------

CONFIGS = {
    # the codec tests' shape: level 0 dense (4^3 = 64 entries), level 1 hashed
    "small": dict(
        levels=2,
        features_per_level=2,
        log2_table_size=6,
        base_resolution=4,
        per_level_scale=2.0,
        points_per_segment=3,
        mlp_width=8,
        mlp_hidden_layers=1,
    ),
    # resolutions 3, 5, 8, 14: two dense levels, two hashed, a fractional scale, two hidden layers
    "mixed": dict(
        levels=4,
        features_per_level=2,
        log2_table_size=8,
        base_resolution=3,
        per_level_scale=1.7,
        points_per_segment=4,
        mlp_width=16,
        mlp_hidden_layers=2,
    ),
}


def build(tmp_path, name: str, tree: CutTree, seed: int = 0, chunk: int = 1 << 15):
    header = tiny_model_header(
        **CONFIGS[name],
        lod_count=tree.lod_count,
        node_count=tree.node_count,
        norm_min=np.full(3, -1.2, np.float32),
        norm_max=np.array([1.2, 1.3, 1.1], np.float32),
    )
    rng = np.random.default_rng(seed)
    tensors = [rng.uniform(-1, 1, (header.tensors[0].rows, header.tensors[0].cols))]
    tensors += [rng.normal(0, 1.5 / math.sqrt(t.cols), (t.rows, t.cols)) for t in header.tensors[1:]]
    tensors = [t.astype(np.float16) for t in tensors]
    graph = build_graph(header)
    rec = np.zeros(tree.node_count, fmt.NODE_DTYPE)
    rec["bmin"], rec["bmax"], rec["child"], rec["lod"] = tree.bmin, tree.bmax, tree.child, tree.lod
    path = tmp_path / f"{name}.nbvh"
    write_bundle(path, BundleManifest(producer="test"), header, rec, tensors, graph.SerializeToString())
    # ReLU features are >= 0 and there are no biases, so a random visibility row is biased to one answer; make it
    # orthogonal to the mean last hidden activation so chords split between hit and miss.
    entry, exit_ = chords(np.random.default_rng(seed + 100), 400)
    mean = last_hidden(parse_bundle(path.read_bytes()), entry, exit_).mean(0)
    row = tensors[-1][0].astype(np.float64)
    tensors[-1][0] = (row - row @ mean / (mean @ mean) * mean).astype(np.float16)
    check_graph(graph, tensors)
    write_bundle(path, BundleManifest(producer="test"), header, rec, tensors, graph.SerializeToString())
    return path, tensors


@pytest.fixture(scope="module", params=list(CONFIGS))
def setup(request, tmp_path_factory, random_cut_tree):
    tree = random_cut_tree(np.random.default_rng(4), 30, lod_starts=(10,))
    path, tensors = build(tmp_path_factory.mktemp(request.param), request.param, tree)
    return SimpleNamespace(
        name=request.param,
        tree=tree,
        path=path,
        tensors=tensors,
        rt=NeuralBVH(path, threads=1, backend="onnxruntime"),
        spec=parse_bundle(path.read_bytes()),
    )


def chords(rng, n):
    entry = rng.uniform(-1.5, 1.5, (n, 3))
    exit_ = entry + rng.normal(0, 0.6, (n, 3))
    # The normalisation box's corners and faces: clamped positions and the last cell (frac = 1).
    entry[:4] = [[-1.2, -1.2, -1.2], [1.2, 1.3, 1.1], [1.2, -1.2, 0.0], [-5, 5, 0]]
    exit_[:4] = [[1.2, 1.3, 1.1], [-1.2, -1.2, -1.2], [1.2, 1.3, 1.1], [5, -5, 0]]
    return entry, exit_


# --- the graph is the specification's math ----------------------------------------------------------------------


def test_reader_from_the_spec_sees_the_writer_values(setup):
    spec, tensors = setup.spec, setup.tensors
    assert spec.node_count == setup.tree.node_count and spec.lod_count == 2
    for got, want in zip([spec.grid, *spec.layers], tensors):
        np.testing.assert_array_equal(got, want.astype(np.float64))
    np.testing.assert_array_equal(spec.nodes["child"], setup.tree.child)
    np.testing.assert_array_equal(spec.nodes["bmin"], setup.tree.bmin)
    cfg = CONFIGS[setup.name]
    res = [
        max(2, math.floor(cfg["base_resolution"] * float(np.float32(cfg["per_level_scale"])) ** level + 1e-9))
        for level in range(cfg["levels"])
    ]
    assert [lv[0] for lv in spec.levels] == res
    offsets = np.cumsum([0] + [lv[1] for lv in spec.levels])[:-1]
    assert [lv[2] for lv in spec.levels] == offsets.tolist()
    assert [bool(lv[3]) for lv in spec.levels] == [r**3 <= spec.table_size for r in res]


def test_segment_query_equals_the_spec_math(setup):
    entry, exit_ = chords(np.random.default_rng(1), 500)
    got = setup.rt.segment_query(entry, exit_)
    as_fed = [a.astype(np.float32).astype(np.float64) for a in (entry, exit_)]  # what the graph receives
    want = evaluate(setup.spec, *as_fed)
    assert 0.1 < (want["visibility"] > 0.5).mean() < 0.9  # the random weights give both answers
    for key in ("visibility", "depth", "albedo"):
        np.testing.assert_allclose(got[key], want[key], atol=1e-4, err_msg=key)
    stable = want["normal_length"] > 1e-2  # normalising a near-zero vector amplifies rounding
    assert stable.mean() > 0.9
    np.testing.assert_allclose(got["normal"][stable], want["normal"][stable], atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(got["normal"][stable], axis=1), 1, atol=1e-5)


def test_graph_interface_and_external_weights(setup):
    """Inputs entry/exit (N, 3), four outputs, weight initializers external at their WGHT offsets."""
    model = onnx.load_from_string(setup.rt.bundle.onnx)
    graph = model.graph
    assert [i.name for i in graph.input] == ["entry", "exit"]
    assert [o.name for o in graph.output] == ["visibility", "depth", "normal", "albedo"]
    dims = {o.name: [d.dim_value or d.dim_param for d in o.type.tensor_type.shape.dim] for o in graph.output}
    assert dims == {"visibility": ["N", 1], "depth": ["N", 1], "normal": ["N", 3], "albedo": ["N", 3]}
    external = [t for t in graph.initializer if t.data_location == TensorProto.EXTERNAL]
    names = setup.rt.bundle.model.tensor_names()
    assert [t.name for t in external] == names
    for t, (off, rows, cols, _) in zip(external, setup.spec.tensors):
        info = {e.key: e.value for e in t.external_data}
        assert info == {"location": "nbvh:WGHT", "offset": str(off), "length": str(rows * cols * 2)}
        assert t.data_type == TensorProto.FLOAT16 and list(t.dims) == [rows, cols]
    assert {o.domain for o in model.opset_import} == {""}
    # A reader that resolves the external data itself (inlining from WGHT) gets the same answers.
    wght = setup.spec.sections["WGHT"]
    for t in external:
        info = {e.key: e.value for e in t.external_data}
        off, length = int(info["offset"]), int(info["length"])
        del t.external_data[:]
        t.data_location = TensorProto.DEFAULT
        t.raw_data = wght[off : off + length]
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    entry, exit_ = chords(np.random.default_rng(2), 50)
    inlined = session.run(None, {"entry": entry.astype(np.float32), "exit": exit_.astype(np.float32)})
    got = setup.rt.segment_query(entry, exit_)
    np.testing.assert_array_equal(inlined[0][:, 0], got["visibility"])
    np.testing.assert_array_equal(inlined[2], got["normal"])


# --- the runtime on a real graph --------------------------------------------------------------------------------


def slab(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - o) / d, (hi - o) / d
    return np.nanmax(np.minimum(a, b), axis=-1), np.nanmin(np.maximum(a, b), axis=-1)


def brute_force(setup, o, d, lod, tmin=0.0):
    """Every (ray, leaf) pair evaluated with :func:`evaluate`; closest accepted candidate per ray."""
    spec, tree = setup.spec, setup.tree
    leaves = tree.leaves(lod)
    n = len(o)
    ta, tb = slab(
        o[:, None, :], d[:, None, :], tree.bmin[leaves][None].astype(float), tree.bmax[leaves][None].astype(float)
    )
    ray, k = np.nonzero((ta <= tb) & (tb >= tmin))
    ta, tb = ta[ray, k], tb[ray, k]
    inside = ta < tmin
    t_from, t_to = np.where(inside, tb, ta), np.where(inside, ta, tb)
    entry = (o[ray] + t_from[:, None] * d[ray]).astype(np.float32).astype(np.float64)
    exit_ = (o[ray] + t_to[:, None] * d[ray]).astype(np.float32).astype(np.float64)
    out = evaluate(spec, entry, exit_)
    length = tb - ta
    step = out["depth"] * (length + spec.depth_epsilon)
    t = np.where(inside, tb - step, ta + step)
    ok = (out["visibility"] > 0.5) & (t >= tmin) & (~inside | (t - tmin >= spec.self_hit_guard * length))
    best = np.full(n, np.inf)
    np.minimum.at(best, ray[ok], t[ok])
    margin = np.full(n, np.inf)  # how close each ray's decisions came to the visibility threshold
    np.minimum.at(margin, ray, np.abs(out["visibility"] - 0.5))
    return np.isfinite(best), best, margin


@pytest.mark.parametrize("lod", [0, 1])
def test_closest_hit_equals_brute_force_over_leaves(setup, lod):
    rng = np.random.default_rng(5 + lod)
    o = rng.uniform(-1.5, 1.5, (300, 3))
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    res = setup.rt.closest_hit(o, d, lod=lod)
    hit, t, margin = brute_force(setup, o, d, lod)
    assert 0.1 < hit.mean() < 0.9
    differ = res.hit != hit
    assert (margin[differ] < 1e-4).all()  # only a visibility within rounding of 0.5 may decide otherwise
    same = ~differ & hit
    np.testing.assert_allclose(res.t[same], t[same], rtol=1e-4, atol=1e-4)


def test_chunk_sizes_give_identical_results(setup):
    small = NeuralBVH(setup.path, chunk=7, threads=1, backend="onnxruntime")
    rng = np.random.default_rng(8)
    o = rng.uniform(-1.5, 1.5, (400, 3))
    d = rng.normal(size=(400, 3))
    lods = rng.integers(0, 2, 400)
    a, b = setup.rt.closest_hit(o, d, lod=lods), small.closest_hit(o, d, lod=lods)
    for field in ("hit", "t", "normal", "albedo"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), field)
    assert a.segments_evaluated == b.segments_evaluated
    np.testing.assert_array_equal(setup.rt.occluded(o, d, lod=lods), small.occluded(o, d, lod=lods))


def test_occluded_equals_closest_hit(setup):
    rng = np.random.default_rng(9)
    o = rng.uniform(-1.5, 1.5, (400, 3))
    d = rng.normal(size=(400, 3))
    for kwargs in ({}, {"lod": 0}, {"tmin": 0.3, "tmax": 1.5}):
        np.testing.assert_array_equal(setup.rt.occluded(o, d, **kwargs), setup.rt.closest_hit(o, d, **kwargs).hit)


def test_per_ray_lod_array(setup):
    rng = np.random.default_rng(10)
    o = rng.uniform(-1.5, 1.5, (300, 3))
    d = rng.normal(size=(300, 3))
    lods = rng.integers(0, 2, 300)
    mixed = setup.rt.closest_hit(o, d, lod=lods)
    for k in (0, 1):
        single = setup.rt.closest_hit(o, d, lod=k)
        sel = lods == k
        np.testing.assert_array_equal(mixed.hit[sel], single.hit[sel])
        np.testing.assert_array_equal(mixed.t[sel], single.t[sel])
        np.testing.assert_array_equal(mixed.normal[sel], single.normal[sel])
    coarse, fine = setup.rt.closest_hit(o, d, lod=0), setup.rt.closest_hit(o, d, lod=1)
    assert (coarse.t != fine.t).any()  # the two cuts really differ


def test_native_backend_agrees_with_onnxruntime(setup):
    from nbvh.client.query import native

    if not native.available():
        pytest.skip("the C++ runtime is not built (scripts/build_runtime.sh)")
    fast = NeuralBVH(setup.path, backend="native")
    assert fast.backend == "native"
    rng = np.random.default_rng(11)
    lo, hi = setup.rt.tree.bmin[0], setup.rt.tree.bmax[0]
    o = rng.uniform(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo), (3000, 3))
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a, b = setup.rt.closest_hit(o, d), fast.closest_hit(o, d)
    assert np.mean(a.hit == b.hit) >= 0.999
    both = a.hit & b.hit
    np.testing.assert_allclose(a.t[both], b.t[both], rtol=1e-3, atol=1e-4)
    np.testing.assert_array_equal(fast.occluded(o, d), b.hit)
    # Misses read as the reference writes them (the native path passes the runtime's records through).
    assert np.isinf(b.t[~b.hit]).all() and not b.normal[~b.hit].any() and not b.albedo[~b.hit].any()
    # Per-ray windows and LoDs (arrays passed to the C API) against the same calls on the reference.
    tmin = rng.uniform(0, 0.5, len(o))
    tmax = tmin + rng.uniform(0.5, 4, len(o))
    lods = rng.integers(0, setup.rt.lod_count, len(o))
    a, b = setup.rt.closest_hit(o, d, tmin, tmax, lods), fast.closest_hit(o.astype(np.float32), d, tmin, tmax, lods)
    assert np.mean(a.hit == b.hit) >= 0.999
    both = a.hit & b.hit
    np.testing.assert_allclose(a.t[both], b.t[both], rtol=1e-3, atol=1e-4)
    assert ((b.t[b.hit] >= tmin[b.hit] - 1e-6) & (b.t[b.hit] <= tmax[b.hit] + 1e-6)).all()
    np.testing.assert_array_equal(fast.occluded(o, d, tmin, tmax, lods), b.hit)
