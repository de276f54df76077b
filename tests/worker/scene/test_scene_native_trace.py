"""The C++ scene query (nbvh_scene_*) on packages the scene job writes, against the SDK's numpy scene tracer (the
reference): hit/miss identical, t equal to float32 rounding, the same instance hit. Kept meshes go through the
engine's Embree triangle tracer in both, called back from the runtime in the native one."""

from __future__ import annotations

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from scene_builders import write_scene  # noqa: E402

from nbvh.client.query import native  # noqa: E402
from nbvh.client.query.scene import ScenePackage  # noqa: E402
from nbvh.worker.engine.config import preset  # noqa: E402
from nbvh.worker.scene.job import compress_scene  # noqa: E402
from nbvh.worker.scene.trace import triangle_tracer  # noqa: E402

pytestmark = pytest.mark.skipif(not native.scene_available(), reason="the C++ runtime (with scenes) is not built")


def camera_rays(package: ScenePackage, n: int, seed: int = 0):
    b = package.manifest.bounds
    lo, hi = np.array([b.min.x, b.min.y, b.min.z]), np.array([b.max.x, b.max.y, b.max.z])
    rng = np.random.default_rng(seed)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    d = rng.normal(size=(n, 3))
    origins = centre + 1.5 * radius * d / np.linalg.norm(d, axis=1, keepdims=True)
    return origins.astype(np.float32), (rng.uniform(lo, hi, (n, 3)) - origins).astype(np.float32)


def assert_same(got, want) -> None:
    np.testing.assert_array_equal(got.hit, want.hit)
    np.testing.assert_allclose(got.t[got.hit], want.t[got.hit], rtol=1e-5)
    same = got.t == want.t
    assert same[got.hit].mean() > 0.99
    np.testing.assert_array_equal(got.instance[same], want.instance[same])
    np.testing.assert_allclose(got.normal[same], want.normal[same], atol=1e-5)
    np.testing.assert_array_equal(got.prototype[got.hit], want.prototype[got.hit])


def compare(folder) -> None:
    fast = ScenePackage.open(folder, threads=2)
    ref = ScenePackage.open(folder, threads=2, native=False)
    assert fast.native is not None and ref.native is None
    o, d = camera_rays(fast, 3000)
    want = ref.closest_hit(o, d, triangles=triangle_tracer(ref))
    got = fast.closest_hit(o, d, triangles=triangle_tracer(fast))
    assert 0.2 < want.hit.mean() < 0.95
    assert_same(got, want)
    np.testing.assert_array_equal(fast.occluded(o, d, triangles=triangle_tracer(fast)), want.hit)


@pytest.mark.slow
def test_all_triangle_package(tmp_path):
    """Without a budget the small meshes stay triangles: every hit comes back through the callback."""
    asset = write_scene(tmp_path / "scene.usda", ball_subdivisions=2)
    compress_scene(asset, tmp_path / "pkg", preset("tiny"))
    compare(tmp_path / "pkg")


@pytest.mark.slow
def test_neural_and_triangle_package(tmp_path):
    """A neural ball (5 instances, one mirrored) and a kept box (2 instances)."""
    asset = write_scene(tmp_path / "scene.usda", ball_subdivisions=4)
    config = preset("tiny")
    config.train.steps = 30
    config.targets.max_bytes = 250_000
    compress_scene(asset, tmp_path / "pkg", config)
    package = ScenePackage.open(tmp_path / "pkg", native=False)
    assert sum(package.is_neural(p) for p in range(len(package.manifest.prototypes))) == 1
    compare(tmp_path / "pkg")
