"""EmbreeOracle albedo: base colour x bilinear texture x vertex colour, and the texture sampler itself."""

from __future__ import annotations

import numpy as np
import pytest

from nbvh.worker.oracle import EmbreeOracle, sample_bilinear

RED, GREEN, BLUE, WHITE = (np.array(c, np.float32) for c in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]))
# Row 0 is the top of the image: red top-left, green top-right, blue bottom-left, white bottom-right.
PIXELS = np.array([[RED, GREEN], [BLUE, WHITE]], np.float32)


def _textured_quad(build, wrap="repeat", base=(1.0, 1.0, 1.0), uv_scale=1.0):
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    t = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    tex = build.Texture("checker", PIXELS.copy(), wrap=wrap)
    mat = build.Material("textured", base_color=np.array(base, np.float32), texture=0)
    return build.scene(p, t, [[0, 0, 1]] * 4, materials=[mat], uvs=p[:, :2] * uv_scale, textures=[tex])


def _shoot_down(oracle, xy):
    xy = np.asarray(xy, np.float64)
    o = np.column_stack([xy, np.ones(len(xy))])
    return oracle.closest_hit(o, np.tile([0, 0, -1.0], (len(xy), 1)))


def test_texture_quadrants_and_bilinear_midpoints(build):
    oracle = EmbreeOracle(_textured_quad(build))
    centres = [[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25]]
    hits = _shoot_down(oracle, centres)
    assert hits.hit.all()
    assert np.allclose(hits.albedo, [RED, GREEN, BLUE, WHITE], atol=1e-5)
    mids = _shoot_down(oracle, [[0.5, 0.5], [0.5, 0.75], [0.25, 0.5], [0.5, 0.25]])
    expected = [(RED + GREEN + BLUE + WHITE) / 4, (RED + GREEN) / 2, (RED + BLUE) / 2, (BLUE + WHITE) / 2]
    assert np.allclose(mids.albedo, expected, atol=1e-5)
    # A quarter of the way between texel centres.
    q = _shoot_down(oracle, [[0.375, 0.75]])
    assert np.allclose(q.albedo[0], 0.75 * RED + 0.25 * GREEN, atol=1e-5)


def test_base_colour_multiplies_texture(build):
    oracle = EmbreeOracle(_textured_quad(build, base=(0.5, 0.25, 2.0)))
    hits = _shoot_down(oracle, [[0.75, 0.25], [0.75, 0.75]])
    assert np.allclose(hits.albedo, [[0.5, 0.25, 2.0], [0.0, 0.25, 0.0]], atol=1e-6)


def test_wrap_modes_at_the_edge(build):
    # u = 0.1 lies left of the first texel centre: repeat blends in the right column, clamp does not.
    rep = _shoot_down(EmbreeOracle(_textured_quad(build, "repeat")), [[0.1, 0.75]]).albedo[0]
    clamp = _shoot_down(EmbreeOracle(_textured_quad(build, "clamp")), [[0.1, 0.75]]).albedo[0]
    assert np.allclose(rep, 0.7 * RED + 0.3 * GREEN, atol=1e-5)
    assert np.allclose(clamp, RED, atol=1e-6)
    # uvs in [0, 2]: repeat tiles the texture twice across the quad; clamp stretches the edge texels.
    tiled = EmbreeOracle(_textured_quad(build, "repeat", uv_scale=2.0))
    assert np.allclose(_shoot_down(tiled, [[0.875, 0.375]]).albedo[0], GREEN, atol=1e-5)  # uv (1.75, 0.75)
    assert np.allclose(_shoot_down(tiled, [[0.125, 0.375]]).albedo[0], RED, atol=1e-5)
    clamped = EmbreeOracle(_textured_quad(build, "clamp", uv_scale=2.0))
    assert np.allclose(_shoot_down(clamped, [[0.9, 0.9]]).albedo[0], GREEN, atol=1e-6)


def test_sampler_directly():
    uv = np.array([[0.25, 0.75], [1.25, -0.25], [0.5, 0.5], [-3.0, 7.0], [np.nan, np.inf]])
    rep = sample_bilinear(PIXELS, uv, "repeat")
    assert rep.dtype == np.float32 and rep.shape == (5, 3)
    assert np.allclose(rep[0], RED) and np.allclose(rep[1], RED)  # repeat: 1.25 -> 0.25, -0.25 -> 0.75
    assert np.allclose(rep[2], (RED + GREEN + BLUE + WHITE) / 4)
    assert np.allclose(rep[3], rep[4])  # integers and non-finite (read as 0) both land on the corner
    clamp = sample_bilinear(PIXELS, uv, "clamp")
    assert np.allclose(clamp[1], WHITE)  # u > 1 clamps to the right column, v < 0 to the bottom row
    assert np.allclose(clamp[0], RED)
    mirror = sample_bilinear(PIXELS, [[-0.25, 0.75], [1.25, 0.75]], "mirror")
    assert np.allclose(mirror, [RED, GREEN])
    with pytest.raises(ValueError):
        sample_bilinear(PIXELS, uv, "wobble")
    assert sample_bilinear(PIXELS, np.zeros((0, 2))).shape == (0, 3)


def test_material_base_colour_times_vertex_colour(build):
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0], [2, 1, 0]], np.float32)
    t = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    vc = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5]])
    mats = [
        build.Material("a", base_color=np.array([1.0, 0.5, 0.25], np.float32)),
        build.Material("b", base_color=np.array([0.2, 0.4, 0.6], np.float32)),
    ]
    scene = build.scene(p, t, [[0, 0, 1]] * 6, material_ids=[0, 1], materials=mats, vertex_colors=vc)
    oracle = EmbreeOracle(scene)
    hits = _shoot_down(oracle, [[0.25, 0.25], [2.25, 0.25], [0.01, 0.01]])
    assert hits.hit.all()
    w = np.array([0.5, 0.25, 0.25])
    assert np.allclose(hits.albedo[0], np.array([1.0, 0.5, 0.25]) * (w @ vc[:3]), atol=1e-6)
    assert np.allclose(hits.albedo[1], [0.1, 0.2, 0.3], atol=1e-6)
    assert np.allclose(hits.albedo[2], [0.98, 0.005, 0.0025], atol=1e-6)
    again = oracle.albedo_at(hits.triangle, hits.barycentric)
    assert np.array_equal(again, hits.albedo)
    assert np.array_equal(oracle.albedo_at([-1], [[0.3, 0.3]]), np.zeros((1, 3), np.float32))


def test_texture_ignored_without_uvs(build):
    tex = build.Texture("checker", PIXELS.copy())
    mat = build.Material("m", base_color=np.array([0.3, 0.6, 0.9], np.float32), texture=0)
    scene = build.scene(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], [[0, 0, 1]] * 3, materials=[mat], textures=[tex]
    )
    hits = _shoot_down(EmbreeOracle(scene), [[0.2, 0.2]])
    assert np.allclose(hits.albedo[0], [0.3, 0.6, 0.9])


def test_multiple_textures_and_untextured_material(build):
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]] * 3, np.float32) + np.repeat(
        [[0, 0, 0], [2, 0, 0], [4, 0, 0]], 3, axis=0
    )
    t = np.arange(9, dtype=np.int32).reshape(3, 3)
    uvs = np.tile([[0.25, 0.75], [0.25, 0.75], [0.25, 0.75]], (3, 1))  # every point samples texel (0, 0)
    t0 = build.Texture("a", PIXELS.copy())
    t1 = build.Texture("b", PIXELS[::-1].copy())  # flipped: texel (0, 0) is blue
    mats = [
        build.Material("a", np.ones(3, np.float32), 0),
        build.Material("b", np.ones(3, np.float32), 1),
        build.Material("c", np.full(3, 0.5, np.float32)),
    ]
    scene = build.scene(p, t, [[0, 0, 1]] * 9, material_ids=[0, 1, 2], materials=mats, uvs=uvs, textures=[t0, t1])
    hits = _shoot_down(EmbreeOracle(scene), [[0.2, 0.2], [2.2, 0.2], [4.2, 0.2]])
    assert np.allclose(hits.albedo, [RED, BLUE, [0.5, 0.5, 0.5]], atol=1e-6)


def test_rgba_texture_uses_rgb(build):
    rgba = np.concatenate([PIXELS, np.full((2, 2, 1), 0.5, np.float32)], axis=2)
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    scene = build.scene(
        p,
        [[0, 1, 2], [0, 2, 3]],
        [[0, 0, 1]] * 4,
        materials=[build.Material("m", np.ones(3, np.float32), 0)],
        uvs=p[:, :2],
        textures=[build.Texture("rgba", rgba)],
    )
    hits = _shoot_down(EmbreeOracle(scene), [[0.75, 0.75]])
    assert np.allclose(hits.albedo[0], GREEN, atol=1e-6)  # Embree barycentrics are float32: ~1e-7 off the texel centre
