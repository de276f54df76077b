"""Frame-filling cameras (the paper's full-screen views): the asset spans the requested fraction of the limiting
image axis, is centred, and stays inside the frame from every direction."""

import numpy as np
import pytest
import trimesh

from nbvh.worker.assets.scene import Material, TriangleScene
from nbvh.worker.fidelity.render import TriangleTracer, framed_cameras, framing_points, orbit_cameras, render
from nbvh.worker.fidelity.report import EvalConfig, eval_cameras
from nbvh.worker.oracle import EmbreeOracle


def project(camera, points):
    """Normalised image coordinates in [-1, 1] (x right, y up) and camera depth of each point."""
    forward = camera.target - camera.eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, camera.up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = points - camera.eye
    z = rel @ forward
    tan_v = np.tan(np.radians(camera.fov_deg) / 2)
    tan_h = tan_v * camera.width / camera.height
    return (rel @ right) / z / tan_h, (rel @ up) / z / tan_v, z


@pytest.mark.parametrize("extent", [(1.0, 1.0, 1.0), (4.0, 0.5, 0.5), (0.3, 3.0, 0.3), (2.0, 0.01, 2.0)])
@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_the_asset_fills_the_limiting_axis_and_is_centred(extent, up_axis):
    rng = np.random.default_rng(7)
    points = rng.uniform(-0.5, 0.5, size=(2000, 3)) * extent + np.array([10.0, -3.0, 2.0])
    for cam in framed_cameras(points, up_axis, views=5, width=1920, height=1080, fill=0.9):
        x, y, z = project(cam, points)
        assert (z > 0).all()
        limiting, other = sorted([x, y], key=lambda v: v.max() - v.min(), reverse=True)
        # Touches the fill fraction on both sides of the limiting axis...
        assert limiting.max() == pytest.approx(0.9, abs=1e-6) and limiting.min() == pytest.approx(-0.9, abs=1e-6)
        # ...and stays inside, centred, in the other.
        assert np.abs(other).max() <= 0.9 + 1e-6
        assert (other.max() + other.min()) / 2 == pytest.approx(0.0, abs=1e-6)


def test_rendered_silhouette_spans_the_frame_where_an_orbit_leaves_it_small():
    mesh = trimesh.creation.box((3.0, 0.6, 0.6))  # long and low: an orbit's bounding sphere wastes the width
    scene = TriangleScene(
        positions=mesh.vertices.astype(np.float32),
        triangles=mesh.faces.astype(np.int32),
        normals=mesh.vertex_normals.astype(np.float32),
        material_ids=np.zeros(len(mesh.faces), np.int32),
        materials=[Material("grey")],
    )
    tracer = TriangleTracer(EmbreeOracle(scene))
    fill = framed_cameras(framing_points(scene.positions), "Z", views=2, width=160, height=90, fill=0.95)
    orbit = orbit_cameras(scene.bounds(), "Z", views=2, width=160, height=90)
    for f, o in zip(fill, orbit):
        hit_f, hit_o = render(tracer, f).hit, render(tracer, o).hit
        ys, xs = np.nonzero(hit_f)
        span = max((xs.max() - xs.min() + 1) / 160, (ys.max() - ys.min() + 1) / 90)
        assert 0.9 <= span <= 0.97
        assert hit_f.mean() > 1.8 * hit_o.mean()


def test_eval_config_chooses_the_framing():
    points = np.array([[0, 0, 0], [1, 2, 3]], float)
    assert len(eval_cameras(EvalConfig(views=3), points, "Y")) == 3
    assert eval_cameras(EvalConfig(views=1, framing="orbit"), points, "Y")[0].width == EvalConfig.width
    with pytest.raises(ValueError, match="framing"):
        eval_cameras(EvalConfig(framing="zoom"), points, "Y")
    with pytest.raises(ValueError, match="fill"):
        framed_cameras(points, fill=1.5)
    with pytest.raises(ValueError, match="finite"):
        framed_cameras(np.array([[0, 0, np.nan]]))
