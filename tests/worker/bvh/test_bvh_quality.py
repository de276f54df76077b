"""Tree quality (SAH against reference splitters), determinism across thread counts, native threading/GIL."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import trimesh

from nbvh.worker.bvh import BVHConfig, FullBVH, build_bvh, hardware_threads

FIELDS = ("bounds_min", "bounds_max", "left", "right", "first", "count", "tri_order", "depth", "parent")


def _noisy_sphere(subdivisions: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices) * (1.0 + 0.05 * np.random.default_rng(seed).standard_normal((len(m.vertices), 1)))
    return v.astype(np.float32), np.asarray(m.faces, np.int32)


def _scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A few spheres of very different sizes plus a sparse soup of large triangles: non-uniform, like a scene."""
    rng = np.random.default_rng(seed)
    verts, faces, base = [], [], 0
    for sub, scale, center in [(3, 1.0, (0, 0, 0)), (3, 0.05, (4, 0, 0)), (2, 0.3, (-3, 2, 1)), (3, 0.01, (0, 5, -2))]:
        m = trimesh.creation.icosphere(subdivisions=sub)
        verts.append(np.asarray(m.vertices) * scale + center)
        faces.append(np.asarray(m.faces) + base)
        base += len(m.vertices)
    soup = rng.uniform(-6, 6, (200, 1, 3)) + rng.normal(0, 0.8, (200, 3, 3))
    verts.append(soup.reshape(-1, 3))
    faces.append(np.arange(600).reshape(200, 3) + base)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32)


def _soup(t: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    v = rng.uniform(-10, 10, (t, 1, 3)) + rng.normal(0, 0.3, (t, 3, 3))
    return v.reshape(-1, 3).astype(np.float32), np.arange(3 * t, dtype=np.int32).reshape(t, 3)


def _half_area(lo: np.ndarray, hi: np.ndarray) -> float:
    d = hi.astype(np.float64) - lo.astype(np.float64)
    return float(d[0] * d[1] + d[1] * d[2] + d[2] * d[0])


def reference_sah(pos: np.ndarray, tri: np.ndarray, split, max_leaf: int = 2) -> float:
    """SAH (traversal 1, intersection 1, relative to the root box) of a tree built in Python with ``split``."""
    verts = pos[tri]
    tmin, tmax = verts.min(axis=1), verts.max(axis=1)
    cent = 0.5 * tmin.astype(np.float64) + 0.5 * tmax.astype(np.float64)
    root = _half_area(tmin.min(0), tmax.max(0))
    total = 0.0
    stack = [np.arange(len(tri))]
    while stack:
        ids = stack.pop()
        area = _half_area(tmin[ids].min(0), tmax[ids].max(0))
        if len(ids) <= max_leaf:
            total += len(ids) * area
            continue
        total += area
        left, right = split(ids, cent)
        stack += [left, right]
    return total / root


def median_split(ids: np.ndarray, cent: np.ndarray):
    """Object median on the longest centroid axis (the classic non-SAH builder)."""
    c = cent[ids]
    axis = int(np.argmax(c.max(0) - c.min(0)))
    order = ids[np.argsort(c[:, axis], kind="stable")]
    return order[: len(ids) // 2], order[len(ids) // 2 :]


def random_split_factory(seed: int):
    rng = np.random.default_rng(seed)

    def split(ids: np.ndarray, cent: np.ndarray):
        axis = int(rng.integers(3))
        order = ids[np.argsort(cent[ids, axis], kind="stable")]
        k = int(rng.integers(1, len(ids)))
        return order[:k], order[k:]

    return split


@pytest.mark.parametrize("mesh", ["noisy_sphere", "scene", "soup"])
def test_sah_beats_median_and_random_splits(mesh: str) -> None:
    pos, tri = {
        "noisy_sphere": lambda: _noisy_sphere(4, 0),
        "scene": lambda: _scene(1),
        "soup": lambda: _soup(3000, 2),
    }[mesh]()
    ours = build_bvh(pos, tri).sah_cost()
    median = reference_sah(pos, tri, median_split)
    rand = reference_sah(pos, tri, random_split_factory(3))
    # measured ours/median: sphere 0.85, scene 0.61, soup 0.86; ours/random: 0.39, 0.57, 0.49
    assert ours < 0.9 * median, (ours, median)
    assert ours < 0.7 * rand, (ours, rand)


def test_sah_cost_formula() -> None:
    # two unit-separated triangles: root box area A, two leaves; cost = (A_root + A_l * 1 + A_r * 1) / A_root
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [6, 0, 0], [5, 1, 0]], np.float32)
    tri = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    bvh = build_bvh(pos, tri, BVHConfig(max_leaf_triangles=1))
    a_root, a_leaf = 2 * (6 * 1), 2 * (1 * 1)
    assert bvh.node_count == 3
    assert bvh.sah_cost() == pytest.approx((a_root + 2 * a_leaf) / a_root)
    assert bvh.sah_cost(traversal_cost=0.0, intersection_cost=2.0) == pytest.approx(4 * a_leaf / a_root)
    one = build_bvh(pos, tri, BVHConfig(max_leaf_triangles=2))
    assert one.node_count == 1 and one.sah_cost() == pytest.approx(2.0)


def _assert_identical(a: FullBVH, b: FullBVH) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name


@pytest.mark.parametrize("mesh", ["sphere", "soup"])
def test_deterministic_across_thread_counts(mesh: str) -> None:
    # big enough (> 8k triangles) that the work is really split into several parallel chunks
    pos, tri = _noisy_sphere(5, 4) if mesh == "sphere" else _soup(60000, 5)
    ref = build_bvh(pos, tri, BVHConfig(threads=1))
    for threads in (2, 3, 8, 0):
        _assert_identical(ref, build_bvh(pos, tri, BVHConfig(threads=threads)))
    _assert_identical(ref, build_bvh(pos, tri, BVHConfig(threads=1)))  # and repeatable


def test_hardware_threads() -> None:
    assert hardware_threads() >= 1


def test_build_releases_the_gil() -> None:
    # while the native build runs on a worker thread, the main thread must keep executing Python bytecode
    from nbvh.worker.bvh import _sah

    pos, tri = _soup(150000, 6)
    window: dict[str, float] = {}

    def work() -> None:
        window["start"] = time.perf_counter()
        _sah.build(pos, tri, 2, 32, 1)
        window["end"] = time.perf_counter()

    stamps = []
    worker = threading.Thread(target=work)
    worker.start()
    while worker.is_alive():
        stamps.append(time.perf_counter())
    worker.join()
    start, end = window["start"], window["end"]
    assert end - start > 0.02, "build too fast to observe"
    lo, hi = start + 0.25 * (end - start), end - 0.25 * (end - start)
    stamps = np.asarray(stamps)
    inside = np.count_nonzero((stamps > lo) & (stamps < hi))
    assert inside > 100, f"main thread ran only {inside} iterations during the build: GIL held?"
