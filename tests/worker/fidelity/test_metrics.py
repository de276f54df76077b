"""nbvh.worker.fidelity.metrics on synthetic image pairs with known answers."""

from __future__ import annotations

import math

import flip_evaluator
import numpy as np
import pytest
from matplotlib import colormaps

from nbvh.worker.fidelity.metrics import (
    Channels,
    ViewMetrics,
    aggregate,
    compare_views,
    error_map_png,
    flip_ldr,
    linear_to_srgb,
    psnr,
)

H, W = 24, 32


def _texture(seed: int = 0, h: int = H, w: int = W) -> np.ndarray:
    """A smooth-ish sRGB test image in [0.2, 0.8] (room to perturb both ways)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    base = np.stack([0.5 + 0.3 * np.sin(7 * x + 3 * y), 0.5 + 0.3 * np.cos(5 * y), 0.5 + 0.3 * np.sin(4 * x * y)], -1)
    return np.clip(base + rng.uniform(-0.02, 0.02, base.shape), 0.2, 0.8).astype(np.float32)


# ---------------------------------------------------------------------------------------------- linear_to_srgb
@pytest.mark.parametrize(
    "linear, srgb", [(0.0, 0.0), (1.0, 1.0), (0.0031308, 0.04045), (0.5, 0.735357), (0.18, 0.461356), (0.001, 0.01292)]
)
def test_linear_to_srgb_known_values(linear: float, srgb: float) -> None:
    assert float(linear_to_srgb(np.float64(linear))) == pytest.approx(srgb, abs=2e-5)


def test_linear_to_srgb_clamps_keeps_dtype_and_is_monotone() -> None:
    x = np.array([-1.0, -np.inf, 2.0, np.inf], np.float32)
    np.testing.assert_array_equal(linear_to_srgb(x), [0, 0, 1, 1])
    assert linear_to_srgb(x).dtype == np.float32
    assert linear_to_srgb(np.zeros(2, np.float64)).dtype == np.float64
    assert linear_to_srgb(np.array([0, 1])).dtype == np.float64  # integers -> float64
    ramp = linear_to_srgb(np.linspace(0, 1, 10001))
    assert np.all(np.diff(ramp) > 0)
    assert np.isnan(linear_to_srgb(np.array([np.nan]))[0])


# ---------------------------------------------------------------------------------------------------- FLIP
def test_flip_identical_is_zero() -> None:
    img = _texture()
    mean, emap = flip_ldr(img, img.copy())
    assert mean < 1e-6
    assert emap.shape == (H, W) and emap.dtype == np.float32
    assert float(emap.max()) < 1e-6


def test_flip_black_vs_white_is_large() -> None:
    mean, emap = flip_ldr(np.zeros((H, W, 3), np.float32), np.ones((H, W, 3), np.float32))
    assert mean > 0.5
    assert emap.shape == (H, W)
    assert 0.0 <= float(emap.min()) and float(emap.max()) <= 1.0


def test_flip_grows_with_perturbation() -> None:
    ref = _texture()
    noise = np.random.default_rng(1).standard_normal(ref.shape).astype(np.float32)
    means = []
    for amp in (0.005, 0.02, 0.05, 0.15):
        mean, emap = flip_ldr(ref, np.clip(ref + amp * noise, 0, 1))
        assert emap.shape == (H, W) and 0.0 <= float(emap.min()) and float(emap.max()) <= 1.0
        assert mean == pytest.approx(float(emap.mean(dtype=np.float64)), rel=1e-4, abs=1e-6)
        means.append(mean)
    assert 0.0 < means[0] < 0.05
    assert means == sorted(means) and len(set(means)) == len(means), means


def test_flip_matches_direct_call_and_honours_ppd() -> None:
    ref, test = _texture(0), _texture(1)
    for ppd in (20.0, 67.0):
        mean, emap = flip_ldr(ref, test, pixels_per_degree=ppd)
        direct, direct_mean, params = flip_evaluator.evaluate(
            ref, test, "LDR", inputsRGB=True, applyMagma=False, parameters={"ppd": ppd}
        )
        assert params["ppd"] == ppd
        assert mean == pytest.approx(direct_mean)
        np.testing.assert_array_equal(emap, direct[..., 0])
    assert flip_ldr(ref, test, 20.0)[0] != flip_ldr(ref, test, 67.0)[0]


def test_flip_converts_dtype_and_layout_and_clamps() -> None:
    ref, test = _texture(0), _texture(1)
    mean, _ = flip_ldr(ref, test)
    assert flip_ldr(ref.astype(np.float64), np.asfortranarray(test))[0] == pytest.approx(mean)
    # Out-of-range values are clamped to [0, 1] (as a display would).
    assert flip_ldr(ref, test * 0 + 1.5)[0] == pytest.approx(flip_ldr(ref, np.ones_like(test))[0])


def test_flip_prints_nothing(capfd: pytest.CaptureFixture[str]) -> None:
    flip_ldr(_texture(0), _texture(1))
    out, err = capfd.readouterr()
    assert out == "" and err == ""


@pytest.mark.parametrize(
    "ref, test, ppd",
    [
        (np.zeros((4, 4)), np.zeros((4, 4)), 67.0),  # no colour axis
        (np.zeros((4, 4, 4)), np.zeros((4, 4, 4)), 67.0),  # RGBA
        (np.zeros((4, 4, 3)), np.zeros((4, 5, 3)), 67.0),  # shapes differ
        (np.zeros((0, 4, 3)), np.zeros((0, 4, 3)), 67.0),  # empty
        (np.full((4, 4, 3), np.nan), np.zeros((4, 4, 3)), 67.0),  # nan
        (np.zeros((4, 4, 3)), np.zeros((4, 4, 3)), 0.0),  # ppd (FLIP itself would sys.exit)
        (np.zeros((4, 4, 3)), np.zeros((4, 4, 3)), float("nan")),
    ],
)
def test_flip_rejects_bad_input(ref: np.ndarray, test: np.ndarray, ppd: float) -> None:
    with pytest.raises(ValueError):
        flip_ldr(ref, test, ppd)


# ---------------------------------------------------------------------------------------------------- PSNR
def test_psnr_constant_offset() -> None:
    ref = np.random.default_rng(0).uniform(0, 0.9, (8, 8, 3))
    assert psnr(ref, ref + 0.1) == pytest.approx(20.0, abs=1e-9)
    assert psnr(ref, ref - 0.01) == pytest.approx(40.0, abs=1e-7)
    assert psnr(ref * 255, ref * 255 + 25.5, peak=255.0) == pytest.approx(20.0, abs=1e-9)


def test_psnr_identical_is_inf() -> None:
    ref = np.random.default_rng(0).random((5, 6))
    assert psnr(ref, ref.copy()) == math.inf


def test_psnr_mask() -> None:
    ref = np.zeros((4, 6, 3))
    test = ref + 0.1
    mask = np.zeros((4, 6), bool)
    mask[:, :3] = True
    test[~mask] = 0.9  # huge error outside the mask must not count
    assert psnr(ref, test, mask=mask) == pytest.approx(20.0)
    assert psnr(ref, test) < 5.0
    assert psnr(ref, test, mask=np.ones((4, 6, 3), bool) & mask[..., None]) == pytest.approx(20.0)  # full-shape mask
    assert math.isnan(psnr(ref, test, mask=np.zeros((4, 6), bool)))
    with pytest.raises(ValueError):
        psnr(ref, test, mask=np.ones((6, 4), bool))
    with pytest.raises(ValueError):
        psnr(ref, test[:2])


# ------------------------------------------------------------------------------------------- compare_views
def _unit_normals(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    v = rng.standard_normal((*shape, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rotate_by(n: np.ndarray, degrees: float, rng: np.random.Generator) -> np.ndarray:
    """Rotate each unit vector by exactly ``degrees`` about a random axis perpendicular to it."""
    axis = np.cross(n, _unit_normals(rng, n.shape[:-1]))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    a = math.radians(degrees)
    return n * math.cos(a) + np.cross(axis, n) * math.sin(a)  # Rodrigues with axis . n = 0


def _view(
    hit: np.ndarray, depth: np.ndarray, normal: np.ndarray, albedo: np.ndarray, shaded: np.ndarray | None = None
) -> Channels:
    bg = np.array([0.1, 0.1, 0.1])
    if shaded is None:
        shaded = np.where(hit[..., None], albedo * 0.8, bg)
    return Channels(
        hit=hit,
        depth=np.where(hit, depth, np.inf),
        normal=np.where(hit[..., None], normal, 0),
        albedo=np.where(hit[..., None], albedo, 0),
        shaded=shaded,
    )


def _pair(rng: np.random.Generator) -> tuple[Channels, Channels, np.ndarray]:
    """Reference hits everywhere but a 4-pixel-wide left strip; test also misses the top 3 rows."""
    hit_ref = np.ones((H, W), bool)
    hit_ref[:, :4] = False
    hit_test = hit_ref.copy()
    hit_test[:3, :] = False
    depth = rng.uniform(1, 5, (H, W))
    normal = _unit_normals(rng, (H, W))
    albedo = rng.uniform(0.2, 0.8, (H, W, 3))
    ref = _view(hit_ref, depth, normal, albedo)
    test = _view(
        hit_test, depth + np.where(np.arange(W) % 2, 0.3, -0.1)[None, :], _rotate_by(normal, 10.0, rng), albedo + 0.05
    )
    return ref, test, hit_ref & hit_test


def test_compare_views_known_answers() -> None:
    rng = np.random.default_rng(0)
    ref, test, both = _pair(rng)
    m, emap = compare_views(ref, test, diagonal=2.0)
    assert isinstance(m, ViewMetrics)
    assert m.pixels_both_hit == int(both.sum()) == (H - 3) * (W - 4)
    assert m.hit_mismatch == pytest.approx(3 * (W - 4) / (H * W), abs=1e-12)
    # Depth: columns alternate |-0.1| and |0.3| offsets; W - 4 is even so both occur equally often.
    assert m.depth_error_rel_diag == pytest.approx(0.2 / 2.0, rel=1e-6)
    assert m.normal_error_deg == pytest.approx(10.0, abs=1e-3)
    assert m.albedo_psnr_db == pytest.approx(20 * math.log10(1 / 0.05), abs=1e-3)  # 26.02 dB
    assert 0.0 < m.flip < 0.5
    assert emap.shape == (H, W) and 0 <= emap.min() and emap.max() <= 1
    assert m.flip == pytest.approx(float(emap.mean(dtype=np.float64)), rel=1e-4)


def test_compare_views_ignores_buffers_outside_both_hit() -> None:
    rng = np.random.default_rng(1)
    ref, test, _both = _pair(rng)
    m0, _ = compare_views(ref, test, diagonal=1.0)
    # Garbage where the test does hit but the reference does not (and vice versa) must not move the
    # depth / normal / albedo scores.
    only_test = test.hit & ~ref.hit
    assert not only_test.any()
    test.hit[:, 0] = True
    test.depth[:, 0] = 1e9
    test.normal[:, 0] = (0, 0, -1)
    test.albedo[:, 0] = 7.0
    m1, _ = compare_views(ref, test, diagonal=1.0)
    assert m1.pixels_both_hit == m0.pixels_both_hit
    assert (m1.depth_error_rel_diag, m1.normal_error_deg, m1.albedo_psnr_db) == (
        m0.depth_error_rel_diag,
        m0.normal_error_deg,
        m0.albedo_psnr_db,
    )
    assert m1.hit_mismatch == pytest.approx(m0.hit_mismatch + H / (H * W))


def test_compare_views_identical() -> None:
    ref, _, _ = _pair(np.random.default_rng(2))
    m, emap = compare_views(ref, ref, diagonal=3.0)
    assert m.flip < 1e-6 and float(emap.max()) < 1e-6
    assert m.hit_mismatch == 0.0 and m.depth_error_rel_diag == 0.0
    assert m.normal_error_deg == pytest.approx(0.0, abs=1e-5)
    assert m.albedo_psnr_db == math.inf


def test_compare_views_normals_renormalised_and_opposite() -> None:
    hit = np.ones((H, W), bool)
    n = np.zeros((H, W, 3))
    n[..., 2] = 1.0
    base = dict(hit=hit, depth=np.ones((H, W)), albedo=np.full((H, W, 3), 0.5), shaded=np.full((H, W, 3), 0.5))
    ref = Channels(normal=n, **base)
    assert compare_views(ref, Channels(normal=n * 0.5, **base), 1.0)[0].normal_error_deg == pytest.approx(0, abs=1e-6)
    assert compare_views(ref, Channels(normal=-n, **base), 1.0)[0].normal_error_deg == pytest.approx(180.0)
    # A (slightly) over-long dot product must not produce nan: it is clipped.
    assert compare_views(ref, Channels(normal=n * 1.0001, **base), 1.0)[0].normal_error_deg == pytest.approx(
        0, abs=1e-6
    )


def test_compare_views_no_common_hits_gives_nan() -> None:
    rng = np.random.default_rng(3)
    hit_ref = np.zeros((H, W), bool)
    hit_ref[:, : W // 2] = True
    depth, normal, albedo = rng.uniform(1, 2, (H, W)), _unit_normals(rng, (H, W)), rng.uniform(0, 1, (H, W, 3))
    m, _ = compare_views(_view(hit_ref, depth, normal, albedo), _view(~hit_ref, depth, normal, albedo), 1.0)
    assert m.pixels_both_hit == 0
    assert m.hit_mismatch == 1.0
    assert math.isnan(m.depth_error_rel_diag) and math.isnan(m.normal_error_deg) and math.isnan(m.albedo_psnr_db)
    assert m.flip > 0


def test_compare_views_validates() -> None:
    ref, test, _ = _pair(np.random.default_rng(4))
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError):
            compare_views(ref, test, bad)
    small = Channels(
        hit=ref.hit[:4], depth=ref.depth[:4], normal=ref.normal[:4], albedo=ref.albedo[:4], shaded=ref.shaded[:4]
    )
    with pytest.raises(ValueError):
        compare_views(ref, small, 1.0)


def test_channels_converts_and_validates() -> None:
    c = Channels(
        hit=np.ones((2, 3), np.uint8),
        depth=np.ones((2, 3)),
        normal=np.zeros((2, 3, 3)),
        albedo=np.zeros((2, 3, 3)).tolist(),
        shaded=np.zeros((2, 3, 3), np.float16),
    )
    assert c.hit.dtype == bool and c.shape == (2, 3)
    assert all(getattr(c, k).dtype == np.float32 for k in ("depth", "normal", "albedo", "shaded"))
    good = dict(
        hit=np.ones((2, 3), bool),
        depth=np.ones((2, 3)),
        normal=np.zeros((2, 3, 3)),
        albedo=np.zeros((2, 3, 3)),
        shaded=np.zeros((2, 3, 3)),
    )
    for key, bad in (
        ("hit", np.ones(6, bool)),
        ("depth", np.ones((3, 2))),
        ("normal", np.zeros((2, 3))),
        ("albedo", np.zeros((2, 3, 4))),
        ("shaded", np.zeros((3, 2, 3))),
    ):
        with pytest.raises(ValueError, match=key):
            Channels(**{**good, key: bad})


# ----------------------------------------------------------------------------------------------- aggregate
def test_aggregate_weighting() -> None:
    v1 = ViewMetrics(
        flip=0.1,
        hit_mismatch=0.0,
        depth_error_rel_diag=0.01,
        normal_error_deg=2.0,
        albedo_psnr_db=20.0,
        pixels_both_hit=100,
    )
    v2 = ViewMetrics(
        flip=0.3,
        hit_mismatch=0.2,
        depth_error_rel_diag=0.04,
        normal_error_deg=8.0,
        albedo_psnr_db=30.0,
        pixels_both_hit=300,
    )
    empty = ViewMetrics(
        flip=0.5,
        hit_mismatch=1.0,
        depth_error_rel_diag=math.nan,
        normal_error_deg=math.nan,
        albedo_psnr_db=math.nan,
        pixels_both_hit=0,
    )
    a = aggregate([v1, v2, empty])
    assert a.flip == pytest.approx(0.3)  # plain mean over views
    assert a.hit_mismatch == pytest.approx(0.4)
    assert a.depth_error_rel_diag == pytest.approx((100 * 0.01 + 300 * 0.04) / 400)
    assert a.normal_error_deg == pytest.approx((100 * 2.0 + 300 * 8.0) / 400)
    # Albedo pooled in the MSE domain: (100 * 1e-2 + 300 * 1e-3) / 400 = 3.25e-3.
    assert a.albedo_psnr_db == pytest.approx(-10 * math.log10(3.25e-3))
    assert a.pixels_both_hit == 400
    assert aggregate([v1]) == v1


def test_aggregate_albedo_inf_and_all_nan() -> None:
    same = ViewMetrics(0.0, 0.0, 0.0, 0.0, math.inf, 100)
    off = ViewMetrics(0.1, 0.0, 0.1, 1.0, 20.0, 100)
    assert aggregate([same, off]).albedo_psnr_db == pytest.approx(-10 * math.log10(0.5e-2))  # not inf
    assert aggregate([same, same]).albedo_psnr_db == math.inf
    none = ViewMetrics(0.2, 1.0, math.nan, math.nan, math.nan, 0)
    a = aggregate([none, none])
    assert math.isnan(a.depth_error_rel_diag) and math.isnan(a.normal_error_deg) and math.isnan(a.albedo_psnr_db)
    assert a.pixels_both_hit == 0 and a.flip == pytest.approx(0.2)
    with pytest.raises(ValueError):
        aggregate([])


def test_aggregate_equals_pooled_pixels() -> None:
    """Aggregating two views equals computing depth / normal / albedo over their both-hit pixels together."""
    rng = np.random.default_rng(5)
    (r1, t1, b1), (r2, t2, b2) = _pair(rng), _pair(rng)
    t2.albedo += 0.05 * (t2.hit[..., None])  # a different albedo error in view 2
    t2.depth += 0.5
    m1, _ = compare_views(r1, t1, 2.0)
    m2, _ = compare_views(r2, t2, 2.0)
    a = aggregate([m1, m2])
    dt = np.concatenate([np.abs(r1.depth[b1] - t1.depth[b1]), np.abs(r2.depth[b2] - t2.depth[b2])])
    assert a.depth_error_rel_diag == pytest.approx(dt.astype(np.float64).mean() / 2.0, rel=1e-6)
    ref_alb = np.concatenate([r1.albedo[b1], r2.albedo[b2]])
    test_alb = np.concatenate([t1.albedo[b1], t2.albedo[b2]])
    assert a.albedo_psnr_db == pytest.approx(psnr(ref_alb, test_alb), rel=1e-9)


def test_view_metrics_to_dict() -> None:
    d = ViewMetrics(0.1, 0.2, math.nan, 3.0, math.inf, np.int64(7)).to_dict()
    assert list(d) == [
        "flip",
        "hit_mismatch",
        "depth_error_rel_diag",
        "normal_error_deg",
        "albedo_psnr_db",
        "pixels_both_hit",
    ]
    assert type(d["pixels_both_hit"]) is int and d["pixels_both_hit"] == 7
    assert all(type(d[k]) is float for k in list(d)[:-1])
    assert math.isnan(d["depth_error_rel_diag"]) and d["albedo_psnr_db"] == math.inf


# ------------------------------------------------------------------------------------------- error_map_png
def test_error_map_png_colours() -> None:
    e = np.tile(np.linspace(0, 1, 32, dtype=np.float32), (4, 1))
    img = error_map_png(e)
    assert img.mode == "RGB" and img.size == (32, 4)
    px = np.asarray(img)
    magma = colormaps["magma"]
    np.testing.assert_allclose(px[0, 0], np.asarray(magma(0.0)[:3]) * 255, atol=0.5)
    np.testing.assert_allclose(px[0, -1], np.asarray(magma(1.0)[:3]) * 255, atol=0.5)
    lum = px.astype(float) @ [0.2126, 0.7152, 0.0722]
    assert np.all(np.diff(lum[0]) > 0)  # magma brightens monotonically
    # Out-of-range and nan are clamped (nan -> 0).
    np.testing.assert_array_equal(np.asarray(error_map_png(np.array([[-1.0, 2.0, np.nan]]))), px[:1, [0, -1, 0]])
    with pytest.raises(ValueError):
        error_map_png(np.zeros((2, 2, 3)))


def test_error_map_png_matches_flip_magma() -> None:
    ref, test = _texture(0), np.clip(_texture(0) + 0.2 * np.random.default_rng(0).standard_normal((H, W, 3)), 0, 1)
    _, emap = flip_ldr(ref, test)
    theirs, _, _ = flip_evaluator.evaluate(
        ref, test.astype(np.float32), "LDR", applyMagma=True, parameters={"ppd": 67.0}
    )
    ours = np.asarray(error_map_png(emap)).astype(int)
    assert np.abs(ours - np.rint(theirs * 255).astype(int)).max() <= 1
