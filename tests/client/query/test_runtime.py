"""The Python runtime's traversal and hit logic, through the public API.

The bundles here carry a hand-written ONNX graph whose answers are known in closed form (it honours the graph
contract of docs/bundle-format.md: inputs entry/exit, outputs visibility/depth/normal/albedo, the weight
initializers external): visibility = [entry.x > threshold], depth = a constant, normal = exit - entry (the chord
itself, unnormalised, so a result tells which chord was accepted) and albedo = entry. The closest hit is then a
brute-force minimum over leaves, which these tests compute independently. The real network is covered by
tests/worker/engine/test_runtime_graph.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper

from nbvh.client.bundle import ModelHeader, read_bundle, write_bundle
from nbvh.client.bundle import format as fmt
from nbvh.client.query import CutTree, NeuralBVH
from nbvh.proto.manifest import BundleManifest
from tests.support.bundles import tiny_model_header

EPS, GUARD = 0.01, 0.2


def analytic_graph(header: ModelHeader, threshold: float, depth: float) -> bytes:
    n = helper.make_node
    f32 = TensorProto.FLOAT
    weights = ["grid_table"] + [f"layer{i}" for i in range(len(header.tensors) - 1)]
    inits = []
    for name, t in zip(weights, header.tensors):
        w = TensorProto(
            name=name, data_type=TensorProto.FLOAT16, dims=[t.rows, t.cols], data_location=TensorProto.EXTERNAL
        )
        for key, value in (("location", "nbvh:WGHT"), ("offset", str(t.offset)), ("length", str(t.nbytes))):
            e = w.external_data.add()
            e.key, e.value = key, value
        inits.append(w)
    consts = {
        "a0": np.array([0], np.int64),
        "a1": np.array([1], np.int64),
        "zero": np.float32(0),
        "thr": np.float32(threshold),
        "c": np.float32(depth),
    }
    inits += [numpy_helper.from_array(np.asarray(v), k) for k, v in consts.items()]
    nodes = [
        n("Slice", ["entry", "a0", "a1", "a1"], ["ex"]),  # (N, 1) entry x
        n("Mul", ["ex", "zero"], ["z0"]),
    ]
    for i, name in enumerate(weights):  # the weights must be used, or onnxruntime drops them
        nodes += [
            n("Cast", [name], [name + "_f"], to=f32),
            n("ReduceSum", [name + "_f"], [name + "_s"], keepdims=0),
            n("Mul", [name + "_s", "zero"], [name + "_z"]),
            n("Add", [f"z{i}", name + "_z"], [f"z{i + 1}"]),
        ]
    z = f"z{len(weights)}"
    nodes += [
        n("Greater", ["ex", "thr"], ["vis_b"]),
        n("Cast", ["vis_b"], ["vis_f"], to=f32),
        n("Add", ["vis_f", z], ["visibility"]),
        n("Add", [z, "c"], ["depth"]),
        n("Sub", ["exit", "entry"], ["normal"]),
        n("Identity", ["entry"], ["albedo"]),
    ]
    graph = helper.make_graph(
        nodes,
        "analytic",
        [helper.make_tensor_value_info(x, f32, ["N", 3]) for x in ("entry", "exit")],
        [
            helper.make_tensor_value_info(name, f32, ["N", c])
            for name, c in (("visibility", 1), ("depth", 1), ("normal", 3), ("albedo", 3))
        ],
        initializer=inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()


def records(tree: CutTree) -> np.ndarray:
    rec = np.zeros(tree.node_count, fmt.NODE_DTYPE)
    rec["bmin"], rec["bmax"], rec["child"], rec["lod"] = tree.bmin, tree.bmax, tree.child, tree.lod
    return rec


def make_runtime(
    tmp_path, tree: CutTree, *, threshold=-math.inf, depth=0.25, eps=EPS, guard=GUARD, chunk=1 << 15, name="a.nbvh"
) -> NeuralBVH:
    header = tiny_model_header(
        lod_count=tree.lod_count,
        node_count=tree.node_count,
        norm_min=np.full(3, -2, np.float32),
        norm_max=np.full(3, 2, np.float32),
        depth_epsilon=eps,
        self_hit_guard=guard,
    )
    rng = np.random.default_rng(0)
    tensors = [rng.uniform(-1, 1, (t.rows, t.cols)).astype(np.float16) for t in header.tensors]
    path = tmp_path / name
    write_bundle(
        path, BundleManifest(producer="test"), header, records(tree), tensors, analytic_graph(header, threshold, depth)
    )
    return NeuralBVH(path, chunk=chunk, threads=1, backend="onnxruntime")


def unit_box() -> CutTree:
    return CutTree(
        np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), np.zeros(1, np.int64), np.zeros(1, np.int64)
    )


def chord(o, d, lo, hi):
    t0, t1 = -math.inf, math.inf
    for k in range(3):
        if d[k] == 0:
            if not lo[k] <= o[k] <= hi[k]:
                return math.inf, -math.inf
            continue
        a, b = (lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return t0, t1


def expected_hits(tree: CutTree, o, d, tmin, tmax, lods, threshold, depth, eps=EPS, guard=GUARD):
    """Brute force over every leaf of the ray's cut, following the specification's per-leaf rule."""
    n = len(o)
    hit, t = np.zeros(n, bool), np.full(n, np.inf)
    normal, albedo = np.zeros((n, 3)), np.zeros((n, 3))
    for r in range(n):
        if not (np.isfinite(o[r]).all() and np.isfinite(d[r]).all() and np.abs(d[r]).sum() > 0):
            continue
        scale = float(np.linalg.norm(d[r]))
        best = tmax[r]
        for leaf in tree.leaves(int(lods[r])):
            ta, tb = chord(o[r], d[r], tree.bmin[leaf].astype(float), tree.bmax[leaf].astype(float))
            if not (ta <= tb and tb >= tmin[r] and ta <= tmax[r]):
                continue
            inside = ta < tmin[r]
            t_from, t_to = (tb, ta) if inside else (ta, tb)
            entry = o[r] + t_from * d[r]
            length = tb - ta
            step = depth * (length * scale + eps) / scale  # world-space depth rule, back to ray units
            th = tb - step if inside else ta + step
            ok = entry[0] > threshold and tmin[r] <= th <= best
            ok &= not inside or th - tmin[r] >= guard * length
            if ok:
                best, hit[r], t[r] = th, True, th
                normal[r], albedo[r] = (t_to - t_from) * d[r], entry
    return hit, t, normal, albedo


def assert_matches(res, hit, t, normal, albedo):
    np.testing.assert_array_equal(res.hit, hit)
    np.testing.assert_allclose(res.t[hit], t[hit], rtol=1e-6, atol=1e-6)
    assert np.isinf(res.t[~hit]).all()
    np.testing.assert_allclose(res.normal, normal, atol=1e-5)
    np.testing.assert_allclose(res.albedo, albedo, atol=1e-5)


def rays(rng, n):
    o = rng.uniform(-1.5, 1.5, (n, 3))
    d = rng.normal(size=(n, 3))
    d[: n // 5, rng.integers(3)] = 0.0  # some axis-parallel to a face
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


@pytest.fixture(scope="module")
def scene(tmp_path_factory, random_cut_tree):
    rng = np.random.default_rng(3)
    tree = random_cut_tree(rng, 30, lod_starts=(10,))
    return tree, make_runtime(tmp_path_factory.mktemp("rt"), tree, threshold=-0.2, depth=0.25)


# --- closest hit against brute force ----------------------------------------------------------------------------


@pytest.mark.parametrize("lod", [0, 1])
def test_closest_hit_matches_brute_force(scene, lod):
    tree, rt = scene
    rng = np.random.default_rng(10 + lod)
    o, d = rays(rng, 300)
    n = len(o)
    res = rt.closest_hit(o, d, lod=lod)
    exp = expected_hits(tree, o, d, np.zeros(n), np.full(n, np.inf), np.full(n, lod), -0.2, 0.25)
    assert 0.2 < exp[0].mean() < 0.9
    assert_matches(res, *exp)
    assert res.segments_evaluated >= exp[0].sum()


def test_closest_hit_with_per_ray_interval_and_lod(scene):
    tree, rt = scene
    rng = np.random.default_rng(20)
    o, d = rays(rng, 300)
    n = len(o)
    tmin = np.where(rng.random(n) < 0.5, rng.uniform(0, 1, n), 0.0)
    tmax = np.where(rng.random(n) < 0.5, tmin + rng.uniform(0, 2, n), np.inf)
    lods = rng.integers(0, 2, n)
    res = rt.closest_hit(o, d, tmin=tmin, tmax=tmax, lod=lods)
    exp = expected_hits(tree, o, d, tmin, tmax, lods, -0.2, 0.25)
    assert_matches(res, *exp)
    assert (res.t[res.hit] >= tmin[res.hit]).all() and (res.t[res.hit] <= tmax[res.hit]).all()
    by_lod = [rt.closest_hit(o, d, tmin=tmin, tmax=tmax, lod=k) for k in (0, 1)]
    for k in (0, 1):
        sel = lods == k
        np.testing.assert_array_equal(res.hit[sel], by_lod[k].hit[sel])
        np.testing.assert_array_equal(res.t[sel], by_lod[k].t[sel])


def test_default_lod_is_the_finest(scene):
    _tree, rt = scene
    o, d = rays(np.random.default_rng(21), 100)
    default, finest = rt.closest_hit(o, d), rt.closest_hit(o, d, lod=rt.lod_count - 1)
    assert rt.lod_count == 2
    np.testing.assert_array_equal(default.t, finest.t)


def test_occluded_equals_closest_hit(scene):
    _, rt = scene
    o, d = rays(np.random.default_rng(22), 300)
    for lod in (0, 1):
        np.testing.assert_array_equal(rt.occluded(o, d, lod=lod), rt.closest_hit(o, d, lod=lod).hit)
    np.testing.assert_array_equal(rt.occluded(o, d, tmax=0.5), rt.closest_hit(o, d, tmax=0.5).hit)


def test_chunking_gives_identical_results(scene, tmp_path):
    tree, rt = scene
    small = make_runtime(tmp_path, tree, threshold=-0.2, depth=0.25, chunk=7)
    o, d = rays(np.random.default_rng(23), 250)
    o[5], d[17] = np.nan, 0.0
    for lod in (0, 1):
        a, b = rt.closest_hit(o, d, lod=lod), small.closest_hit(o, d, lod=lod)
        for field in ("hit", "t", "normal", "albedo"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), field)
        assert a.segments_evaluated == b.segments_evaluated
        np.testing.assert_array_equal(rt.occluded(o, d, lod=lod), small.occluded(o, d, lod=lod))


# --- the per-leaf rule on one box -------------------------------------------------------------------------------


def test_forward_chord_depth_decoding(tmp_path):
    rt = make_runtime(tmp_path, unit_box(), depth=0.25)
    res = rt.closest_hit(np.array([[-1.0, 0.5, 0.5]]), np.array([[1.0, 0.0, 0.0]]))
    assert res.hit[0] and res.t[0] == pytest.approx(1 + 0.25 * (1 + EPS), rel=1e-6)
    np.testing.assert_allclose(res.normal[0], [1, 0, 0], atol=1e-6)  # chord entry -> exit
    np.testing.assert_allclose(res.albedo[0], [0, 0.5, 0.5], atol=1e-6)  # network saw the box entry first
    assert res.segments_evaluated == 1


@pytest.mark.parametrize(
    "depth,tmin,accepted",
    [
        (0.25, 0.0, True),  # t = 0.5 - 0.2525 = 0.2475; 0.2475 >= 0.2 * 1
        (0.3, 0.0, False),  # t = 0.197 < guard
        (0.6, 0.0, False),  # t < tmin (behind the origin)
        (0.15, 0.1, True),  # t - tmin = 0.2485 >= 0.2
        (0.2, 0.1, False),  # t - tmin = 0.198 < 0.2
    ],
)
def test_reversed_chord_and_self_hit_guard(tmp_path, depth, tmin, accepted):
    """From inside the box the network sees the chord from the exit back to the entry."""
    rt = make_runtime(tmp_path, unit_box(), depth=depth)
    res = rt.closest_hit(np.array([[0.5, 0.5, 0.5]]), np.array([[1.0, 0.0, 0.0]]), tmin=tmin)
    assert res.hit[0] == accepted
    if accepted:
        assert res.t[0] == pytest.approx(0.5 - depth * (1 + EPS), rel=1e-6)
        np.testing.assert_allclose(res.normal[0], [-1, 0, 0], atol=1e-6)  # exit -> entry
        np.testing.assert_allclose(res.albedo[0], [1, 0.5, 0.5], atol=1e-6)  # starts at the exit point
    else:
        assert np.isinf(res.t[0]) and not res.normal.any()


def test_tmax_bounds_the_hit(tmp_path):
    rt = make_runtime(tmp_path, unit_box(), depth=0.5)
    o, d = np.array([[-1.0, 0.5, 0.5]] * 3), np.array([[1.0, 0.0, 0.0]] * 3)
    t = 1 + 0.5 * (1 + EPS)
    res = rt.closest_hit(o, d, tmax=np.array([t + 1e-6, t - 1e-6, 0.99]))
    assert res.hit.tolist() == [True, False, False]
    assert res.segments_evaluated == 2  # the third ray never reaches the box


def test_invisible_chords_miss(tmp_path):
    rt = make_runtime(tmp_path, unit_box(), threshold=10.0)
    res = rt.closest_hit(np.array([[-1.0, 0.5, 0.5]]), np.array([[1.0, 0.0, 0.0]]))
    assert not res.hit[0] and res.segments_evaluated == 1


def test_hit_is_independent_of_the_direction_length(tmp_path):
    """t is in units of |d|: the hit point o + t d must not depend on how long d is. depth_epsilon is a world-space
    length, so it has to be divided by |d| like the rest of the decoded depth."""
    rt = make_runtime(tmp_path, unit_box(), depth=0.5, eps=0.5)
    o = np.array([[-1.0, 0.5, 0.5]] * 3)
    d = np.array([[1.0, 0, 0], [2.0, 0, 0], [0.25, 0, 0]])
    res = rt.closest_hit(o, d)
    assert res.hit.all()
    points = o + res.t[:, None].astype(np.float64) * d
    np.testing.assert_allclose(points[:, 0], -1 + 1 + 0.5 * (1 + 0.5), rtol=1e-6)


# --- invalid and degenerate input -------------------------------------------------------------------------------


def test_invalid_rays_miss(scene):
    tree, rt = scene
    o, d = rays(np.random.default_rng(30), 40)
    o[0] = [np.nan, 0, 0]
    d[1] = [0, np.nan, 1]
    o[2] = [np.inf, 0, 0]
    d[3] = [0, 0, 0]
    d[4] = [-np.inf, 0, 0]
    res = rt.closest_hit(o, d)
    assert not res.hit[:5].any() and np.isinf(res.t[:5]).all()
    assert not res.normal[:5].any() and not res.albedo[:5].any()
    assert not rt.occluded(o, d)[:5].any()
    exp = expected_hits(tree, o[5:], d[5:], np.zeros(35), np.full(35, np.inf), np.ones(35), -0.2, 0.25)
    assert_matches(type(res)(res.hit[5:], res.t[5:], res.normal[5:], res.albedo[5:]), *exp)


def test_nan_interval_misses(scene):
    _, rt = scene
    o, d = np.zeros((2, 3)), np.array([[1.0, 0, 0]] * 2)
    assert not rt.closest_hit(o, d, tmin=np.array([np.nan, 0.0]), tmax=np.array([1e9, np.nan])).hit.any()


def test_empty_batch(scene):
    _, rt = scene
    res = rt.closest_hit(np.zeros((0, 3)), np.zeros((0, 3)))
    assert res.hit.shape == (0,) and res.t.shape == (0,) and res.normal.shape == (0, 3) and res.albedo.shape == (0, 3)
    assert res.segments_evaluated == 0
    assert rt.occluded(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0,)


@pytest.mark.parametrize(
    "o_shape,d_shape", [((4, 3), (5, 3)), ((4, 3), (4, 2)), ((5,), (5,)), ((2, 3), (3, 2)), ((3, 4), (3, 4))]
)
def test_shape_mismatch(scene, o_shape, d_shape):
    """Rays are (N, 3) arrays; anything else, even with a multiple of 3 elements, is refused."""
    _, rt = scene
    with pytest.raises(ValueError):
        rt.closest_hit(np.zeros(o_shape), np.ones(d_shape))


@pytest.mark.parametrize("lod", [-1, 2, 99, np.array([0, 1, 2]), np.array([-1, 0, 0])])
def test_lod_out_of_range(scene, lod):
    _, rt = scene
    o, d = np.zeros((3, 3)), np.ones((3, 3))
    with pytest.raises(ValueError, match=r"lod must be in 0\.\.1"):
        rt.closest_hit(o, d, lod=lod)
    with pytest.raises(ValueError, match=r"lod must be in 0\.\.1"):
        rt.occluded(o, d, lod=lod)


def test_open_and_construct_from_bundle(scene, tmp_path):
    tree, _ = scene
    rt = make_runtime(tmp_path, tree, threshold=-0.2)
    path = tmp_path / "a.nbvh"
    o, d = rays(np.random.default_rng(40), 50)
    for other in (
        NeuralBVH.open(path, backend="onnxruntime"),
        NeuralBVH(read_bundle(path), backend="onnxruntime"),
        NeuralBVH(str(path), backend="onnxruntime"),
    ):
        np.testing.assert_array_equal(other.closest_hit(o, d).t, rt.closest_hit(o, d).t)
    out = rt.segment_query(np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 2.0, 3.0]]))
    assert set(out) == {"visibility", "depth", "normal", "albedo"}
    assert out["visibility"].shape == (1,) and out["depth"].shape == (1,) and out["normal"].shape == (1, 3)
    assert out["depth"][0] == 0.25 and out["normal"].tolist() == [[1, 2, 3]]
