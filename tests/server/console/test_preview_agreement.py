"""The in-page preview agrees with the Python runtime: the bundle's ONNX graph run by onnxruntime-web (WASM) in
headless Chromium and the TypeScript traversal give the hit mask and depth that ``NeuralBVH`` gives on the same
camera, with its onnxruntime backend and with the native one. Issue 18's bar: at least 99 % of hit/miss pixels
agree. The preview's image and a difference image are written beside the console screenshots
(out/console-screenshots/, or $NBVH_CONSOLE_SCREENSHOTS).

The quick cases use random weights (no training: the network's answers are arbitrary but exactly defined); the
trained cases train tiny bundles on procedural meshes, one fp16 with two levels of detail, one format 1.2 with int8
weights and point normals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nbvh.client.bundle import read_bundle
from nbvh.client.query import NeuralBVH
from nbvh.client.query import native as native_runtime
from nbvh.client.query.traversal import CutTree
from tests.server.console.preview_page import (
    RESULTS,
    View,
    camera_rays,
    open_preview,
    orbit_view,
    random_bundle,
    write_png,
)

pytestmark = pytest.mark.slow  # a browser and a console build (and, for some, training): seconds to a minute

MIN_HIT_AGREEMENT = 0.99
"""Issue 18: the preview agrees with the Python runtime on at least 99 % of hit/miss pixels."""
DEPTH_TOLERANCE = 1e-4
"""Of the root box's diagonal: pixels both hit must (nearly all) agree on the depth this closely. The two sides run
the same float32 graph and the same float64 traversal; they differ by the engines' rounding only."""


def _backends(path: Path) -> dict[str, NeuralBVH]:
    """The Python runtime's backends this machine has: onnxruntime always, native when the C++ runtime is built."""
    out = {"onnxruntime": NeuralBVH(read_bundle(path), threads=2, backend="onnxruntime")}
    if native_runtime.available():
        out["native"] = NeuralBVH(read_bundle(path), threads=2, backend="native")
    return out


def _shaded(hit: np.ndarray, normal: np.ndarray, directions: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A headlit grey image of the preview's frame (misses dark), as the page's shaded mode draws it."""
    lambert = np.abs((normal * directions).sum(1))
    grey = np.where(hit, 40 + 215 * (0.15 + 0.85 * lambert), 24)
    return np.repeat(grey.reshape(*shape, 1), 3, axis=2).astype(np.uint8)


def _difference(ours: np.ndarray, theirs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Both hit: grey; both miss: black; only the preview hit: red; only the Python runtime hit: cyan."""
    rgb = np.zeros((*ours.shape, 3), np.uint8)
    rgb[ours & theirs] = (128, 128, 128)
    rgb[ours & ~theirs] = (255, 40, 40)
    rgb[~ours & theirs] = (40, 220, 255)
    return rgb.reshape(*shape, 3)


def compare(preview, path: Path, view: View, width: int, height: int, lod: int, name: str) -> dict:
    """Render ``view`` in the page and with every Python backend; assert the bar; write the images; return figures."""
    got = preview.call("render", view.js(), width, height, lod)
    origins, directions = camera_rays(view, width, height)
    # The page builds its rays itself (camera.ts): the same rays, to float32 rounding.
    np.testing.assert_allclose(np.array(got["directions"]).reshape(-1, 3), directions, atol=2e-7)
    np.testing.assert_allclose(got["eye"], origins[0], rtol=1e-7)
    ours = np.array(got["hit"], bool)
    depth = np.array([np.inf if d is None else d for d in got["depth"]])
    diagonal = float(np.linalg.norm(read_bundle(path).nodes["bmax"][0] - read_bundle(path).nodes["bmin"][0]))
    figures: dict = {"pixels": width * height, "preview_hits": int(ours.sum()), "preview_seconds": got["seconds"]}
    assert 0.05 < ours.mean() < 0.95, f"{name}: the view should show both the asset and background"
    for backend, runtime in _backends(path).items():
        ref = runtime.closest_hit(origins, directions, lod=lod)
        agreement = float((ours == ref.hit).mean())
        both = ours & ref.hit
        error = np.abs(depth[both] - ref.t[both].astype(np.float64)) / diagonal
        within = float((error <= DEPTH_TOLERANCE).mean()) if both.any() else 1.0
        figures[backend] = {
            "hit_agreement": agreement,
            "depth_within_tolerance": within,
            "depth_error_median_rel_diag": float(np.median(error)) if both.any() else 0.0,
        }
        write_png(RESULTS / f"preview-{name}-diff-{backend}.png", _difference(ours, ref.hit, (height, width)))
        assert agreement >= MIN_HIT_AGREEMENT, f"{name}/{backend}: {json.dumps(figures)}"
        assert within >= MIN_HIT_AGREEMENT, f"{name}/{backend}: {json.dumps(figures)}"
    normals = np.array(got["normal"]).reshape(-1, 3)
    write_png(RESULTS / f"preview-{name}.png", _shaded(ours, normals, directions, (height, width)))
    (RESULTS / f"preview-{name}.json").write_text(json.dumps(figures, indent=1))
    return figures


@pytest.fixture(scope="module")
def random_bundles(preview_site, random_cut_tree) -> dict[str, Path]:
    rng = np.random.default_rng(11)
    folder = preview_site.bundles
    return {
        "random-fp16": random_bundle(folder / "random-fp16.nbvh", random_cut_tree(rng, 60, lod_starts=(20,))),
        "random-int8": random_bundle(
            folder / "random-int8.nbvh", random_cut_tree(rng, 60), seed=1, int8=True, point_normals=True
        ),
    }


@pytest.mark.parametrize("name", ["random-fp16", "random-int8"])
def test_network_answers_equal_onnxruntime_in_python(chromium_browser, preview_site, random_bundles, name):
    """The same graph in onnxruntime-web and in onnxruntime: the raw chord answers agree to 1e-4, the tolerance
    docs/bundle-format.md §7 sets for evaluations of the network (normals, scaled by normal_scale before their
    sigmoid is decoded, differ most: 2e-5 measured)."""
    path = random_bundles[name]
    bundle = read_bundle(path)
    rng = np.random.default_rng(5)
    lo, hi = bundle.nodes["bmin"][0], bundle.nodes["bmax"][0]
    entry = rng.uniform(lo, hi, (500, 3)).astype(np.float32)
    exit_ = rng.uniform(lo, hi, (500, 3)).astype(np.float32)
    preview = open_preview(chromium_browser, preview_site, path.name)
    got = preview.call("segments", entry.reshape(-1).tolist(), exit_.reshape(-1).tolist())
    preview.page.close()
    ref = NeuralBVH(bundle, threads=2, backend="onnxruntime").segment_query(entry, exit_)
    for key in ("visibility", "depth", "normal", "albedo"):
        np.testing.assert_allclose(np.array(got[key]).reshape(ref[key].shape), ref[key], atol=1e-4, err_msg=key)


@pytest.mark.parametrize("name", ["random-fp16", "random-int8"])
def test_preview_agrees_with_the_python_runtime_on_random_weights(chromium_browser, preview_site, random_bundles, name):
    path = random_bundles[name]
    tree = CutTree.from_records(read_bundle(path).nodes)
    preview = open_preview(chromium_browser, preview_site, path.name)
    for lod in range(tree.lod_count):
        view = orbit_view(tree.bmin[0], tree.bmax[0], yaw=0.6 + lod, pitch=0.3)
        compare(preview, path, view, 64, 48, lod, f"{name}-lod{lod}")
    preview.page.close()


def _rays(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, lod_count: int, n: int):
    """Rays beyond a camera's: from outside and from inside the tree's box (the reversed chords and their guard),
    non-unit and axis-parallel directions, clipped intervals, mixed LoDs, and a few invalid rays (§8.1)."""
    centre, extent = (lo + hi) / 2, hi - lo
    radius = float(np.linalg.norm(extent))
    half = n // 2
    o = np.concatenate([centre + radius * _unit(rng.normal(size=(half, 3))), rng.uniform(lo, hi, (n - half, 3))])
    d = rng.uniform(lo + 0.2 * extent, hi - 0.2 * extent, (n, 3)) - o
    d[half:] = rng.normal(size=(n - half, 3))
    d = _unit(d) * rng.uniform(0.25, 4.0, (n, 1))
    axis = rng.random(n) < 0.05
    d[axis, rng.integers(0, 3, axis.sum())] = 0.0
    tmin = np.where(rng.random(n) < 0.2, rng.uniform(0, 0.3, n) * radius, 0.0)
    tmax = np.where(rng.random(n) < 0.2, tmin + rng.uniform(0.2, 2.0, n) * radius, np.inf)
    o[0], d[1], d[2], tmin[3] = (np.nan, 0, 0), 0.0, (np.inf, 0, 0), np.nan
    f32 = np.float32
    return o.astype(f32), d.astype(f32), tmin.astype(f32), tmax.astype(f32), rng.integers(0, lod_count, n)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("name", ["random-fp16", "random-int8"])
def test_arbitrary_ray_queries_agree_with_the_python_runtime(chromium_browser, preview_site, random_bundles, name):
    """Closest-hit and any-hit queries of rays no camera makes (inside starts, intervals, LoDs, invalid rays)."""
    path = random_bundles[name]
    bundle = read_bundle(path)
    lo, hi = bundle.nodes["bmin"][0].astype(float), bundle.nodes["bmax"][0].astype(float)
    o, d, tmin, tmax, lods = _rays(np.random.default_rng(7), lo, hi, bundle.model.lod_count, 3000)
    flat = [o.reshape(-1).tolist(), d.reshape(-1).tolist(), tmin.tolist(), tmax.tolist(), lods.tolist()]
    preview = open_preview(chromium_browser, preview_site, path.name)
    closest = preview.call("query", *flat, False)
    occluded = np.array(preview.call("query", *flat, True)["hit"])
    preview.page.close()
    hit = np.array(closest["hit"])
    t = np.array([np.inf if v is None else v for v in closest["t"]])
    normal = np.array(closest["normal"]).reshape(-1, 3)
    scale = np.linalg.norm(d.astype(float), axis=1) / np.linalg.norm(hi - lo)  # ray units -> of the diagonal
    assert 0.1 < hit.mean() < 0.9 and not hit[:4].any()  # the invalid rays miss
    for backend, runtime in _backends(path).items():
        ref = runtime.closest_hit(o, d, tmin, tmax, lods)
        both = hit & ref.hit
        close = np.abs(t[both] - ref.t[both]) * scale[both] <= DEPTH_TOLERANCE
        same_normal = np.abs(normal[both] - ref.normal[both]).max(axis=1) <= 1e-4
        figures = {
            "hit_agreement": float((hit == ref.hit).mean()),
            "depth_within_tolerance": float(close.mean()),
            "normal_within_1e-4": float(same_normal.mean()),
            "occluded_agreement": float((occluded == runtime.occluded(o, d, tmin, tmax, lods)).mean()),
        }
        print(name, backend, json.dumps(figures))
        assert min(figures.values()) >= 0.999, f"{name}/{backend}: {figures}"


def _train(asset: Path, out: Path, *, lods: int = 1, int8: bool = False, point_normals: bool = False) -> Path:
    from nbvh.worker.engine.config import preset
    from nbvh.worker.engine.pipeline import compress_asset

    config = preset("tiny")
    config.train.steps = 100
    config.train.threads = 2
    config.cut.lods = lods
    config.model.grid_precision = config.model.mlp_precision = "int8" if int8 else "fp16"
    config.model.point_normals = point_normals
    compress_asset(asset, out, config)
    return out


@pytest.fixture(scope="module")
def trained_bundles(preview_site, test_glb, tmp_path_factory) -> dict[str, Path]:
    """parts: the sphere + box test scene, fp16, two LoDs; torus: format 1.2, int8 weights and point normals."""
    import trimesh

    folder = preview_site.bundles
    torus = tmp_path_factory.mktemp("meshes") / "torus.ply"
    trimesh.creation.torus(1.0, 0.35).export(torus)
    return {
        "parts": _train(test_glb, folder / "parts.nbvh", lods=2),
        "torus-int8": _train(torus, folder / "torus-int8.nbvh", int8=True, point_normals=True),
    }


@pytest.mark.parametrize("name", ["parts", "torus-int8"])
def test_preview_agrees_with_the_python_runtime_on_a_trained_bundle(
    chromium_browser, preview_site, trained_bundles, name
):
    path = trained_bundles[name]
    tree = CutTree.from_records(read_bundle(path).nodes)
    preview = open_preview(chromium_browser, preview_site, path.name)
    for lod in range(tree.lod_count):
        view = orbit_view(tree.bmin[0], tree.bmax[0])
        figures = compare(preview, path, view, 128, 96, lod, f"{name}-lod{lod}")
        print(name, lod, json.dumps(figures))
    # The canvas itself: the progressive renderer's orbit view, every pixel traced after its last pass.
    state = preview.call("progressive")
    assert state["done"] and all(state["traced"])
    RESULTS.mkdir(parents=True, exist_ok=True)
    preview.page.screenshot(path=str(RESULTS / f"preview-{name}-page.png"), full_page=True)
    preview.page.close()
