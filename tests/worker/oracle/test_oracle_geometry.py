"""EmbreeOracle geometry: t, triangles, barycentrics, normals, windows, occlusion, robustness."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from nbvh.worker.oracle import EmbreeOracle, RayHits


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _ray_sphere(o, d, c, r):
    """Nearest positive analytic intersection parameter (d need not be unit)."""
    oc = o - c
    a = np.einsum("ij,ij->i", d, d)
    b = np.einsum("ij,ij->i", oc, d)
    cc = np.einsum("ij,ij->i", oc, oc) - r * r
    disc = b * b - a * cc
    return (-b - np.sqrt(disc)) / a


# ---------------------------------------------------------------------------------------------------- sphere


def test_sphere_t_and_normals_match_analytic(build):
    c, r = np.array([0.3, -0.2, 0.5]), 2.0
    scene = build.sphere(center=c, radius=r, subdivisions=5)
    oracle = EmbreeOracle(scene)
    rng = np.random.default_rng(1)
    n = 4000
    origins = c + _unit(rng.normal(size=(n, 3))) * 3.0 * r
    targets = c + _unit(rng.normal(size=(n, 3))) * rng.uniform(0, 0.6 * r, (n, 1))
    dirs = _unit(targets - origins)
    hits = oracle.closest_hit(origins, dirs)
    assert hits.hit.all()
    t_exact = _ray_sphere(origins, dirs, c, r)
    # Tessellation error bound: each flat face lies at most (r - distance from c to its plane) inside the
    # sphere, and a ray passing within 0.6 r of the centre meets the surface at most asin(0.6) off the normal.
    v = scene.positions[scene.triangles].astype(np.float64)
    face_n = _unit(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]))
    gap = r - np.abs(np.einsum("ij,ij->i", v[:, 0] - c, face_n)).min()
    bound = gap / np.sqrt(1 - 0.6**2) + 1e-5 * r
    err = hits.t - t_exact
    assert 0 < gap < 5e-4 * r
    assert err.max() < bound and err.max() > 0.2 * gap  # the error is the tessellation, not something else
    assert (hits.t >= t_exact - 1e-5).all()  # the polyhedron is inscribed: hits are never before the sphere
    p = origins + hits.t[:, None] * dirs
    n_exact = _unit(p - c)
    assert np.allclose(np.linalg.norm(hits.normal, axis=1), 1.0, atol=1e-5)
    assert (np.einsum("ij,ij->i", hits.normal, n_exact) > np.cos(np.radians(0.5))).all()
    assert (np.einsum("ij,ij->i", hits.geometric_normal, n_exact) > np.cos(np.radians(2.5))).all()
    # Outside rays hit front faces.
    assert (np.einsum("ij,ij->i", hits.geometric_normal, dirs) < 0).all()
    # The reported barycentrics reproduce the hit point.
    assert np.allclose(oracle.position_at(hits.triangle, hits.barycentric), p, atol=1e-5 * r * 10)


def test_sphere_misses_and_hit_tangent_region(unit_sphere):
    oracle = EmbreeOracle(unit_sphere)
    o = np.array([[0, 1.5, -3], [0, -1.2, -3], [0, 0, 3], [0, 0, -3]], np.float32)
    d = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, -1]], np.float32)
    hits = oracle.closest_hit(o, d)
    assert not hits.hit.any()
    assert np.isinf(hits.t).all() and (hits.triangle == -1).all()
    assert not hits.normal.any() and not hits.albedo.any() and not hits.barycentric.any()


# ---------------------------------------------------------------------------------------------------- plane


def test_triangle_t_barycentrics_and_interpolated_normals(build):
    positions = [[0, 0, 0], [2, 0, 0], [0, 2, 0]]
    normals = _unit([[0, 0, 1], [0.6, 0, 0.8], [0, -0.6, 0.8]])
    scene = build.scene(positions, [[0, 1, 2]], normals)
    oracle = EmbreeOracle(scene)
    xy = np.array([[0.5, 0.5], [1.0, 0.2], [0.1, 1.5], [0.2, 0.2], [1.5, 1.5], [-0.1, 0.5]])
    o = np.column_stack([xy, np.full(len(xy), 3.0)])
    d = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
    hits = oracle.closest_hit(o, d)
    inside = np.array([True, True, True, True, False, False])
    assert (hits.hit == inside).all()
    assert np.allclose(hits.t[inside], 3.0, atol=1e-6)
    uv = xy[inside] / 2.0  # p = (1-u-v) v0 + u v1 + v v2
    assert np.allclose(hits.barycentric[inside], uv, atol=1e-6)
    w = np.column_stack([1 - uv.sum(1), uv])
    expected = _unit(w @ normals)
    assert np.allclose(hits.normal[inside], expected, atol=1e-5)
    assert np.allclose(hits.geometric_normal[inside], [0, 0, 1], atol=1e-7)
    assert np.allclose(oracle.shading_normal_at(hits.triangle, hits.barycentric), hits.normal)
    assert np.allclose(oracle.geometric_normal_at(hits.triangle), hits.geometric_normal)
    assert np.allclose(oracle.position_at(hits.triangle, hits.barycentric)[inside], o[inside] - [0, 0, 3], atol=1e-6)


def test_shading_normal_that_cancels_falls_back_to_geometric(build):
    normals = [[1, 0, 0], [-1, 0, 0], [0, 0, 1]]
    oracle = EmbreeOracle(build.scene([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], normals))
    n = oracle.shading_normal_at([0, -1], [[0.5, 0.0], [0.3, 0.3]])
    assert np.allclose(n, [[0, 0, 1], [0, 0, 0]])


def test_geometric_normal_follows_winding(build):
    positions = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    oracle = EmbreeOracle(build.scene(positions, [[0, 2, 1]], [[0, 0, 1]] * 3))  # clockwise seen from +z
    hits = oracle.closest_hit([[0.2, 0.2, 1.0]], [[0, 0, -1]])
    assert hits.hit[0]
    assert np.allclose(hits.geometric_normal[0], [0, 0, -1])
    assert np.allclose(hits.normal[0], [0, 0, 1])  # shading normals are taken as given, never flipped


# ---------------------------------------------------------------------------------------------------- windows


@pytest.fixture(scope="module")
def two_planes(build):
    p1, t1 = build.quad(1.0)
    p2, t2 = build.quad(2.0)
    scene = build.scene(np.vstack([p1, p2]), np.vstack([t1, t2 + 4]), [[0, 0, 1]] * 8)
    return EmbreeOracle(scene)


def test_tnear_tfar_windows(two_planes):
    o = np.tile([0.1, 0.2, 0.0], (7, 1))
    d = np.tile([0.0, 0.0, 1.0], (7, 1))
    tnear = np.array([0.0, 0.0, 0.0, 1.5, 2.5, -5.0, 1.0 - 1e-4])
    tfar = np.array([np.inf, 0.5, 1.0 + 1e-4, np.inf, np.inf, 1.5, 2.5])
    hits = two_planes.closest_hit(o, d, tnear, tfar)
    assert hits.hit.tolist() == [True, False, True, True, False, True, True]
    assert np.allclose(hits.t[hits.hit], [1.0, 1.0, 2.0, 1.0, 1.0], atol=1e-6)
    assert (hits.triangle[[0, 2, 5, 6]] < 2).all()  # first plane
    assert hits.triangle[3] >= 2  # tnear skipped the first plane: second plane found
    occ = two_planes.occluded(o, d, tnear, tfar)
    assert (occ == hits.hit).all()


def test_negative_tnear_reaches_behind_origin(two_planes):
    o = [[0.0, 0.0, 1.5]]
    d = [[0.0, 0.0, 1.0]]
    assert np.allclose(two_planes.closest_hit(o, d).t, 0.5)
    hits = two_planes.closest_hit(o, d, tnear=-1.0)
    assert np.allclose(hits.t, -0.5, atol=1e-6) and hits.triangle[0] < 2


def test_window_is_relative_to_the_original_origin(two_planes):
    """t stays relative to the caller's origin when tnear shifts the traced origin, for a far-away origin."""
    o = [[0.25, -0.25, -1000.0]]
    d = [[0.0, 0.0, 1.0]]
    hits = two_planes.closest_hit(o, d, tnear=1000.5)
    assert hits.triangle[0] < 2 and abs(hits.t[0] - 1001.0) < 1e-3
    hits = two_planes.closest_hit(o, d, tnear=1001.5)
    assert hits.triangle[0] >= 2 and abs(hits.t[0] - 1002.0) < 1e-3


def test_scalar_and_array_windows_agree(unit_sphere):
    oracle = EmbreeOracle(unit_sphere)
    rng = np.random.default_rng(3)
    o = rng.uniform(-2, 2, (500, 3))
    d = rng.normal(size=(500, 3))
    a = oracle.closest_hit(o, d, 0.1, 2.0)
    b = oracle.closest_hit(o, d, np.full(500, 0.1), np.full(500, 2.0))
    assert (a.triangle == b.triangle).all() and np.array_equal(a.t, b.t)
    assert ((a.t[a.hit] >= 0.1) & (a.t[a.hit] <= 2.0)).all()


def test_non_unit_directions_scale_t(unit_sphere):
    oracle = EmbreeOracle(unit_sphere)
    rng = np.random.default_rng(4)
    o = _unit(rng.normal(size=(300, 3))) * 4.0
    d = _unit(-o + rng.normal(scale=0.3, size=(300, 3)))
    unit_hits = oracle.closest_hit(o, d)
    scaled = oracle.closest_hit(o, d * 3.0)
    assert unit_hits.hit.mean() > 0.9
    assert (scaled.hit == unit_hits.hit).all()
    assert (scaled.triangle == unit_hits.triangle).all()
    assert np.allclose(scaled.t[scaled.hit] * 3.0, unit_hits.t[unit_hits.hit], rtol=1e-5)
    # A window in units of the scaled direction: tfar = 1 reaches 3 units, which is before the sphere.
    assert not oracle.occluded(o, d * 3.0, tfar=0.9).any()


# ---------------------------------------------------------------------------------------------------- box, inside


def test_box_hit_from_inside(build):
    box = trimesh.creation.box(extents=(2.0, 4.0, 6.0))
    scene = build.scene(box.vertices, box.faces, box.vertex_normals)
    oracle = EmbreeOracle(scene)
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)
    o = np.tile([0.1, 0.2, 0.3], (6, 1))
    hits = oracle.closest_hit(o, axes)
    assert hits.hit.all()
    assert np.allclose(hits.t, [0.9, 1.1, 1.8, 2.2, 2.7, 3.3], atol=1e-6)
    assert np.allclose(hits.geometric_normal, axes, atol=1e-6)  # outward, i.e. back faces seen from inside
    rng = np.random.default_rng(5)
    d = rng.normal(size=(2000, 3))
    hits = oracle.closest_hit(np.zeros((2000, 3)), d)
    assert hits.hit.all()
    p = hits.t[:, None] * d
    half = np.array([1.0, 2.0, 3.0])
    on_face = np.abs(np.abs(p) - half).min(axis=1)
    assert on_face.max() < 1e-5 and (np.abs(p) <= half + 1e-5).all()
    assert (np.einsum("ij,ij->i", hits.geometric_normal, d) > 0).all()


# ---------------------------------------------------------------------------------------------------- occlusion


def test_occluded_agrees_with_closest_hit(unit_sphere):
    oracle = EmbreeOracle(unit_sphere)
    rng = np.random.default_rng(6)
    n = 5000
    o = rng.uniform(-3, 3, (n, 3))
    d = rng.uniform(-1, 1, (n, 3)) - o  # towards the sphere's neighbourhood, most hits before t = 1
    tfar = rng.uniform(0.0, 1.2, n)
    tfar[::7] = np.inf
    hits = oracle.closest_hit(o, d, tfar=tfar)
    occ = oracle.occluded(o, d, tfar=tfar)
    assert 0.1 < hits.hit.mean() < 0.9
    assert (occ == hits.hit).all()


# ---------------------------------------------------------------------------------------------------- robustness


def test_degenerate_rays_are_misses(unit_sphere):
    oracle = EmbreeOracle(unit_sphere)
    nan = np.nan
    o = np.array([[0, 0, -3], [nan, 0, -3], [0, 0, -3], [0, 0, -3], [np.inf, 0, 0], [0, 0, -3], [0, 0, -3], [0, 0, -3]])
    d = np.array([[0, 0, 1], [0, 0, 1], [0, nan, 1], [0, 0, 0], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1]])
    tnear = np.array([0, 0, 0, 0, 0, nan, 0, 3.0])
    tfar = np.array([np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, nan, 2.0])  # last: empty window
    hits = oracle.closest_hit(o, d, tnear, tfar)
    assert hits.hit.tolist() == [True] + [False] * 7
    assert np.isinf(hits.t[1:]).all() and (hits.triangle[1:] == -1).all()
    assert np.isfinite(hits.normal).all() and np.isfinite(hits.albedo).all()
    assert oracle.occluded(o, d, tnear, tfar).tolist() == [True] + [False] * 7


def test_empty_input(unit_sphere):
    oracle = EmbreeOracle(unit_sphere)
    hits = oracle.closest_hit(np.zeros((0, 3)), np.zeros((0, 3)))
    assert isinstance(hits, RayHits) and len(hits) == 0
    assert hits.t.dtype == np.float32 and hits.triangle.dtype == np.int32 and hits.barycentric.shape == (0, 2)
    assert oracle.occluded(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0,)
    assert oracle.albedo_at(np.zeros(0, np.int32), np.zeros((0, 2))).shape == (0, 3)
    assert oracle.shading_normal_at(np.zeros(0, np.int32), np.zeros((0, 2))).shape == (0, 3)


def test_scene_without_triangles(build):
    scene = build.scene(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    oracle = EmbreeOracle(scene)
    assert not oracle.closest_hit([[0, 0, 0]], [[1, 0, 0]]).hit.any()
    assert not oracle.occluded([[0, 0, 0]], [[1, 0, 0]]).any()


def test_bad_shapes_raise(unit_sphere):
    oracle = EmbreeOracle(unit_sphere)
    with pytest.raises(ValueError):
        oracle.closest_hit(np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        oracle.closest_hit(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError):
        oracle.occluded(np.zeros((4, 3)), np.ones((4, 3)), tfar=np.ones(3))


def test_threads_and_chunking_do_not_change_results(build):
    scene = build.sphere(subdivisions=4)
    rng = np.random.default_rng(7)
    n = 20000
    o = rng.uniform(-2, 2, (n, 3))
    d = rng.normal(size=(n, 3))
    tnear = rng.uniform(0, 0.5, n)
    one = EmbreeOracle(scene, threads=1).closest_hit(o, d, tnear)
    two = EmbreeOracle(scene, threads=2, chunk_size=1000).closest_hit(o, d, tnear)
    for field in ("hit", "t", "triangle", "barycentric", "normal", "geometric_normal", "albedo"):
        assert np.array_equal(getattr(one, field), getattr(two, field)), field
    occ1 = EmbreeOracle(scene, threads=1).occluded(o, d, tnear)
    occ2 = EmbreeOracle(scene, threads=2, chunk_size=999).occluded(o, d, tnear)
    assert np.array_equal(occ1, occ2) and np.array_equal(occ1, one.hit)
    assert 0.1 < one.hit.mean() < 0.95


def test_rays_from_the_centre_never_leak(build):
    """Watertightness: every ray from inside a closed sphere hits it (robust Embree scene)."""
    scene = build.sphere(subdivisions=4)
    oracle = EmbreeOracle(scene)
    d = np.random.default_rng(8).normal(size=(50000, 3))
    assert oracle.occluded(np.zeros_like(d), d).all()


def test_origin_shifted_out_of_range_is_a_miss_not_occluded(two_planes):
    """embreex flags occlusion as tfar < 0: untraceable rays must never reach it with a negative span."""
    o = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    d = [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]
    tnear = [1e39, 0.0, 0.5]
    tfar = [np.inf, -1.0, 0.25]
    assert not two_planes.occluded(o, d, tnear, tfar).any()
    assert not two_planes.closest_hit(o, d, tnear, tfar).hit.any()


def test_float64_and_float32_inputs_agree(unit_sphere):
    oracle = EmbreeOracle(unit_sphere)
    rng = np.random.default_rng(9)
    o = rng.uniform(-2, 2, (1000, 3)).astype(np.float32)
    d = rng.normal(size=(1000, 3)).astype(np.float32)
    a = oracle.closest_hit(o, d)
    b = oracle.closest_hit(o.astype(np.float64), d.astype(np.float64))
    assert np.array_equal(a.triangle, b.triangle) and np.array_equal(a.t, b.t)
    assert a.hit.any()
