"""The C++ scene query (nbvh_scene_*, through client/query/native.py) against the SDK's numpy scene tracer (the
reference): the same package, the same float32 rays, hit/miss identical and t equal to float32 rounding. The
package is written here with the Python writer (every manifest field set, so the C++ reader reads all of them) over
the suite's trained bundle, or the codec tests' small bundle where none was built."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from nbvh.client.bundle import read_bundle
from nbvh.client.query import native
from nbvh.client.query.runtime import QueryResult
from nbvh.client.query.scene import ScenePackage
from nbvh.proto.manifest import Bounds, Quality, SourceAsset, Vec3
from nbvh.proto.scene import (
    MANIFEST_NAME,
    PACKAGE_VERSION,
    PROTOTYPE_REPRESENTATION_NEURAL,
    PROTOTYPE_REPRESENTATION_TRIANGLES,
    SCENE_SCHEMA,
    SceneBudget,
    SceneInstance,
    SceneManifest,
    SceneManifestError,
    ScenePrototype,
    manifest_json,
)
from tests.client.runtime.conftest import REPO
from tests.support.bundles import small_bundle_bytes

pytestmark = pytest.mark.skipif(not native.scene_available(), reason="the C++ runtime (with scenes) is not built")


def bundle_file(folder: Path) -> Path:
    path = folder / "bundles" / "p000_thing.nbvh"
    path.parent.mkdir(parents=True, exist_ok=True)
    trained = Path(os.environ.get("NBVH_TEST_BUNDLE", REPO / "build" / "test-bundles" / "sample_scene.nbvh"))
    if trained.is_file():
        shutil.copyfile(trained, path)
    else:
        path.write_bytes(small_bundle_bytes(3))
    return path


def bounds(lo, hi) -> Bounds:
    return Bounds(min=Vec3(x=lo[0], y=lo[1], z=lo[2]), max=Vec3(x=hi[0], y=hi[1], z=hi[2]))


def similarity(rng, scale: float, shift, mirror: bool = False) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if mirror == (np.linalg.det(q) > 0):
        q[:, 0] = -q[:, 0]
    m = np.eye(4)
    m[:3, :3] = scale * q
    m[:3, 3] = shift
    return m


def write_package(folder: Path, instances: int, seed: int = 0, sphere: bool = False) -> Path:
    """One neural prototype placed `instances` times (one mirrored, one at LoD 0), and optionally a kept "mesh"
    that the tests trace as the unit sphere."""
    rng = np.random.default_rng(seed)
    path = bundle_file(folder)
    b = read_bundle(path)
    lo, hi = b.nodes["bmin"][0].astype(float), b.nodes["bmax"][0].astype(float)
    data = path.read_bytes()
    manifest = SceneManifest(
        schema=SCENE_SCHEMA,
        package_version=PACKAGE_VERSION,
        producer="test",
        created_utc="2026-12-17T00:00:00Z",
        source=SourceAsset(name="made.usda", triangles=12, meters_per_unit=1.0, up_axis="Y", import_warnings=["w"]),
        scene_mode="per-prototype",
        budget=SceneBudget(max_bytes=10**6, rule="rule", neural_bytes=len(data), total_bytes=len(data)),
        usd_layer="",
    )
    manifest.prototypes.append(
        ScenePrototype(
            name="/thing",
            representation=PROTOTYPE_REPRESENTATION_NEURAL,
            file="bundles/p000_thing.nbvh",
            file_bytes=len(data),
            file_sha256=hashlib.sha256(data).hexdigest(),
            triangles=1000,
            bounds=bounds(lo, hi),
            lod_count=b.model.lod_count,
            mesh_bytes=2**40,  # a uint64 beyond 2^32: proto3 JSON writes it as a string
            memory_bytes=len(data),
            budget_bytes=len(data),
            budget_weight=0.5,
            instance_count=instances,
            found_by=["content_hash", "usd_instance"],
            decision="smaller",
            train_seconds=1.5,
            quality=Quality(flip=0.03, views=3, width=64, height=32, stopped_by="steps"),
        )
    )
    diag = float(np.linalg.norm(hi - lo))
    for k in range(instances):
        m = similarity(rng, 0.5 + 0.05 * (k % 20), rng.uniform(-1.5, 1.5, 3) * diag * np.sqrt(instances) / 4, k == 3)
        inst = SceneInstance(prototype=0, transform=m.ravel().tolist(), path=f"/i{k}")
        if k == 5:
            inst.lod = 0
        manifest.instances.append(inst)
    if sphere:
        (folder / "meshes").mkdir()
        (folder / "meshes" / "p001_sphere.glb").write_bytes(b"glTF")
        manifest.prototypes.append(
            ScenePrototype(
                name="/sphere",
                representation=PROTOTYPE_REPRESENTATION_TRIANGLES,
                file="meshes/p001_sphere.glb",
                bounds=bounds([-1, -1, -1], [1, 1, 1]),
                instance_count=2,
            )
        )
        for shift in ([0.6 * diag, 0, 0], [-0.6 * diag, 0.2 * diag, 0]):
            m = similarity(rng, 0.3 * diag, shift)
            manifest.instances.append(SceneInstance(prototype=1, transform=m.ravel().tolist()))
    manifest.bounds.CopyFrom(bounds(lo - diag * np.sqrt(instances), hi + diag * np.sqrt(instances)))
    (folder / MANIFEST_NAME).write_text(manifest_json(manifest))
    return folder


def unit_sphere(prototype: int, o, d, tmin, tmax) -> QueryResult:
    """The tests' "triangle tracer": prototype 1 is the unit sphere."""
    assert prototype == 1
    o, d = o.astype(np.float64), d.astype(np.float64)
    a, b, c = (d * d).sum(1), 2 * (o * d).sum(1), (o * o).sum(1) - 1
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    hit = (disc >= 0) & (t >= tmin) & (t <= tmax)
    normal = np.where(hit[:, None], o + t[:, None] * d, 0).astype(np.float32)
    albedo = np.tile(np.float32([0.2, 0.4, 0.6]), (len(o), 1))
    return QueryResult(hit, np.where(hit, t, np.inf).astype(np.float32), normal, albedo)


def camera_rays(package: ScenePackage, n: int, seed: int = 0):
    b = package.manifest.bounds
    lo, hi = np.array([b.min.x, b.min.y, b.min.z]), np.array([b.max.x, b.max.y, b.max.z])
    rng = np.random.default_rng(seed)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    d = rng.normal(size=(n, 3))
    origins = centre + 1.2 * radius * d / np.linalg.norm(d, axis=1, keepdims=True)
    targets = rng.uniform(lo, hi, (n, 3)) * 0.5 + centre * 0.5
    return origins.astype(np.float32), (targets - origins).astype(np.float32)


def assert_same(got, ref) -> None:
    np.testing.assert_array_equal(got.hit, ref.hit)
    both = got.hit
    np.testing.assert_allclose(got.t[both], ref.t[both], rtol=1e-5)
    same = got.t == ref.t
    np.testing.assert_allclose(got.normal[same], ref.normal[same], atol=1e-5)
    np.testing.assert_array_equal(got.albedo[same], ref.albedo[same])
    np.testing.assert_array_equal(got.instance[same], ref.instance[same])
    np.testing.assert_array_equal(got.prototype, ref.prototype)
    np.testing.assert_array_equal(got.instance[~got.hit], -1)


def test_native_scene_equals_the_numpy_tracer(tmp_path):
    folder = write_package(tmp_path / "pkg", instances=40, sphere=True)
    fast = ScenePackage.open(folder, threads=2)
    ref = ScenePackage.open(folder, threads=2, native=False)
    assert fast.native is not None and ref.native is None
    o, d = camera_rays(fast, 4000)
    got = fast.closest_hit(o, d, triangles=unit_sphere)
    want = ref.closest_hit(o, d, triangles=unit_sphere)
    assert 0.1 < want.hit.mean() < 0.95
    assert (want.prototype == 1).sum() > 20 and (want.prototype == 0).sum() > 100
    assert_same(got, want)
    # Per-ray intervals, and the any-hit query.
    tmax = np.where(np.arange(len(o)) % 2 == 0, np.inf, 0.5).astype(np.float32)
    assert_same(
        fast.closest_hit(o, d, 0.01, tmax, triangles=unit_sphere),
        ref.closest_hit(o, d, 0.01, tmax, triangles=unit_sphere),
    )
    np.testing.assert_array_equal(fast.occluded(o, d, triangles=unit_sphere), want.hit)
    with pytest.raises(ValueError, match="triangles="):
        fast.closest_hit(o, d)


def test_a_triangle_tracer_exception_comes_back(tmp_path):
    folder = write_package(tmp_path / "pkg", instances=3, sphere=True)
    package = ScenePackage.open(folder)
    o, d = camera_rays(package, 500)

    def broken(*args):
        raise KeyError("mesh not loaded")

    with pytest.raises(KeyError, match="mesh not loaded"):
        package.closest_hit(o, d, triangles=broken)
    assert package.closest_hit(o, d, triangles=unit_sphere).hit.any()  # the handle still works


def test_native_reader_refuses_what_the_python_reader_refuses(tmp_path):
    folder = write_package(tmp_path / "pkg", instances=2)
    text = (folder / MANIFEST_NAME).read_text()
    for bad, match, python_refuses in (
        (text.replace('"transform":[', '"transform":[1,', 1), "16 finite numbers", True),
        (text.replace('"path":"/i1"', '"prototype":7,"path":"/i1"', 1), "prototype 7 does not exist", True),
        (text.replace('"producer"', '"colour":1,"producer"', 1), "colour", True),
        (text.replace('"producer"', '"producer":"a","producer"', 1), "duplicate key", True),
        # Stricter than json_format, which takes one of the two: a field under both its names.
        (text.replace('"scene_mode"', '"sceneMode":"x","scene_mode"', 1), "multiple", False),
    ):
        assert bad != text
        (folder / MANIFEST_NAME).write_text(bad)
        with pytest.raises(native.NativeSceneError, match=match) as err:
            native.NativeScene(folder)
        assert err.value.status == 4  # NBVH_ERROR_CORRUPT
        if python_refuses:
            with pytest.raises(SceneManifestError):
                ScenePackage.open(folder, native=False)
