"""Secondary rays — rays that start on a surface or inside leaf boxes, as a path tracer's bounces do — through the
neural runtime against Embree on the original triangles.

Three families of rays, all from orbit-camera hits of the asset:

* **surface**: origins on the true surface (Embree's hit, 1e-4 of the asset radius above it along the geometric
  normal), cosine-distributed about that normal; the truth is Embree from the same origins. This is the runtime's
  own secondary-ray behaviour: reversed chords in the leaf boxes the ray starts in, with the self-hit guard.
* **inside**: origins uniform in random leaf boxes, directions uniform; the truth is Embree from the same origins.
* **bounce**: what nbvh-trace does: origins at the *neural* hit (offset as the tracer offsets them),
  cosine-distributed about the predicted normal; the truth is Embree from the true hit of the same camera ray in the
  same direction (directions below the true tangent plane are left out: there the truth is a self-hit by
  definition). Traced with tnear = 0 (nbvh-trace before the fix) and with tnear = 3 x the bundle's held-out depth
  error (nbvh-trace's `neural_tnear` rule, docs/runtime.md "Secondary rays").

The speckle of nbvh-trace renders came from the bounce family: a neural hit point lies up to a few held-out depth
errors off the surface, so bounces start under the surface the next ray sees; in the leaf boxes the bounce starts
in, the runtime's reversed chord and self-hit guard reject that surface, but a box entered just after the origin is
a forward chord with no guard and re-hits it at once. The last test renders with nbvh-trace and measures it.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from nbvh.client.query import NeuralBVH, native
from tests.support.secondary_rays import cosine_directions, held_out_depth_error

REPO = Path(__file__).resolve().parents[3]

pytestmark = pytest.mark.slow

TNEAR_ERRORS = 3.0
"""nbvh-trace's default `neural_tnear`: bounces off a bundle ignore hits closer than this many held-out depth
errors."""
SURFACE_OFFSET = 1e-4
"""Origin offset of the surface family and of the tracer's bounces, as a fraction of the radius."""


def facing(normals: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Unit normals flipped to face against ``directions`` (the side the ray came from)."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    return np.where((np.sum(n * directions, axis=1) > 0)[:, None], -n, n)


class Case:
    """A bundle, its source asset, the oracle and the three ray families."""

    def __init__(self, name: str, bundle: Path, asset: Path, seed: int = 0, width: int = 96, bounces_per_hit: int = 4):
        from nbvh.worker.assets import load_asset
        from nbvh.worker.fidelity.render import orbit_cameras
        from nbvh.worker.oracle import EmbreeOracle

        self.name, self.bundle, self.asset = name, bundle, asset
        self.scene = load_asset(asset).scene
        lo, hi = self.scene.bounds()
        self.radius = 0.5 * float(np.linalg.norm(hi - lo))
        self.oracle = EmbreeOracle(self.scene, threads=2)
        self.runtime = NeuralBVH.open(bundle, backend="native", threads=2)
        self.error = held_out_depth_error(bundle)
        rng = np.random.default_rng(seed)
        rays = [cam.rays() for cam in orbit_cameras(self.scene.bounds(), "Y", 4, width, width)]
        o = np.concatenate([r[0] for r in rays]).astype(np.float32)
        d = np.concatenate([r[1] for r in rays]).astype(np.float32)
        ref, neu = self.oracle.closest_hit(o, d), self.runtime.closest_hit(o, d)
        eps = SURFACE_OFFSET * self.radius

        # surface: the true hit points.
        i = np.repeat(np.nonzero(ref.hit)[0], bounces_per_hit)
        d64 = d[i].astype(np.float64)
        ng = facing(ref.geometric_normal[i].astype(np.float64), d64)
        true_points = o[i] + ref.t[i, None] * d64
        self.surface = ((true_points + eps * ng).astype(np.float32), cosine_directions(rng, ng).astype(np.float32))

        # inside: uniform in random leaf boxes of the finest cut.
        tree = self.runtime.tree
        leaves = tree.leaves(self.runtime.lod_count - 1)
        pick = rng.choice(leaves, len(i))
        origins = tree.bmin[pick] + rng.random((len(i), 3)) * (tree.bmax[pick] - tree.bmin[pick])
        dirs = rng.normal(size=(len(i), 3))
        self.inside = (
            origins.astype(np.float32),
            (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).astype(np.float32),
        )

        # bounce: the neural hit points of camera rays that hit in both.
        j = np.repeat(np.nonzero(ref.hit & neu.hit)[0], bounces_per_hit)
        d64 = d[j].astype(np.float64)
        nn = facing(neu.normal[j].astype(np.float64), d64)
        ng = facing(ref.geometric_normal[j].astype(np.float64), d64)
        dirs = cosine_directions(rng, nn)
        keep = np.sum(dirs * ng, axis=1) > 0
        j, nn, ng, dirs = j[keep], nn[keep], ng[keep], dirs[keep]
        neural_points = o[j] + neu.t[j, None] * d[j].astype(np.float64)
        true_points = o[j] + ref.t[j, None] * d[j].astype(np.float64)
        self.bounce = ((neural_points + eps * nn).astype(np.float32), dirs.astype(np.float32))
        self.bounce_truth = self.oracle.closest_hit((true_points + eps * ng).astype(np.float32), self.bounce[1]).hit

    def truth(self, family: str) -> np.ndarray:
        if family == "bounce":
            return self.bounce_truth
        o, d = getattr(self, family)
        return self.oracle.closest_hit(o, d).hit

    def disagreement(self, family: str, tmin: float = 0.0) -> dict[str, float]:
        o, d = getattr(self, family)
        hit = self.runtime.closest_hit(o, d, tmin=np.float32(tmin)).hit
        truth = self.truth(family)
        return {
            "rays": len(hit),
            "disagree": float(np.mean(hit != truth)),
            "neural_only": float(np.mean(hit & ~truth)),
            "embree_only": float(np.mean(~hit & truth)),
        }


def _train_shapes(folder: Path) -> tuple[Path, Path]:
    """A torus (a hole: rays leaving its inner side hit it again), a box and a sphere inside the torus's hole."""
    import trimesh

    from nbvh.worker.engine.config import preset
    from nbvh.worker.engine.pipeline import compress_asset

    mesh = trimesh.util.concatenate(
        [
            trimesh.creation.torus(1.0, 0.35),
            trimesh.creation.box((0.8, 0.8, 0.8)).apply_translation((1.9, 0.0, 0.0)),
            trimesh.creation.icosphere(2, 0.45),
        ]
    )
    asset = folder / "shapes.ply"
    mesh.export(asset)
    mesh.export(folder / "shapes.obj")
    config = preset("tiny")
    config.train.threads = 2
    # The same bundle on every CPU: bf16 autocast is on only where the CPU has native bf16 (AMX), and it trains a
    # slightly different network (excess speckle over the floor 7.6 -> 4.4 points fp32, 6.8 -> 4.2 bf16).
    config.train.mixed_precision = False
    bundle = folder / "shapes.nbvh"
    compress_asset(asset, bundle, config)
    return bundle, asset


@pytest.fixture(scope="module", params=["shapes", "armadillo"])
def case(request, tmp_path_factory) -> Case:
    if not native.available():
        pytest.skip("the native runtime is not built (scripts/build_runtime.sh)")
    pytest.importorskip("embreex")
    if request.param == "shapes":
        bundle, asset = _train_shapes(tmp_path_factory.mktemp("shapes"))
    else:
        # The fast-preset armadillo of bench/ (README: nbvh-worker compress ... --preset fast), when it exists.
        assets = Path(os.environ.get("NBVH_TEST_ASSETS", REPO.parent / "shared" / "assets"))
        asset = assets / "medium" / "armadillo_100k.obj"
        bundle = REPO / "bench" / "results" / "armadillo_100k.nbvh"
        if not asset.is_file() or not bundle.is_file():
            pytest.skip(
                f"needs {asset} ($NBVH_TEST_ASSETS) and {bundle} (nbvh-worker compress {asset.name} -o "
                f"{bundle} --preset fast)"
            )
    return Case(request.param, bundle, asset)


# Measured (docs/runtime.md "Secondary rays"); the bounds leave about 1.5x room.
SURFACE_BOUND = {"shapes": 0.03, "armadillo": 0.03}
INSIDE_BOUND = {"shapes": 0.11, "armadillo": 0.08}


def test_secondary_rays_native_equals_the_python_reference(case):
    """The traversal's choices for rays from surfaces and inside boxes (reversed chords, the guard, tmin > 0) are
    the same in the C++ runtime and in the onnxruntime reference."""
    reference = NeuralBVH.open(case.bundle, backend="onnxruntime", threads=2)
    for family, tmin in (("surface", 0.0), ("inside", 0.0), ("bounce", 0.0), ("bounce", TNEAR_ERRORS * case.error)):
        o, d = getattr(case, family)
        o, d = o[:4000], d[:4000]
        a = case.runtime.closest_hit(o, d, tmin=np.float32(tmin))
        b = reference.closest_hit(o, d, tmin=np.float32(tmin))
        assert np.mean(a.hit == b.hit) >= 0.999, family
        both = a.hit & b.hit
        assert np.mean(np.abs(a.t[both] - b.t[both]) <= 1e-3 * (1 + np.abs(b.t[both]))) >= 0.999, family


def test_rays_from_the_true_surface_agree_with_embree(case):
    got = case.disagreement("surface")
    assert got["rays"] > 10000
    assert got["disagree"] <= SURFACE_BOUND[case.name], got


def guard_band(case: Case, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Per ray, the largest self_hit_guard x chord length of the leaf boxes that contain its origin: reversed-chord
    hits closer than that to the origin are rejected by design (docs/bundle-format.md §8.4)."""
    from nbvh.client.query.traversal import safe_inverse, slab

    tree, guard = case.runtime.tree, case.runtime.model.self_hit_guard
    o, inv = origins.astype(np.float64), safe_inverse(directions.astype(np.float64))
    band = np.zeros(len(o))
    for leaf in tree.leaves(case.runtime.lod_count - 1):
        inside = np.all((o >= tree.bmin[leaf]) & (o <= tree.bmax[leaf]), axis=1)
        if inside.any():
            ta, tb = slab(o[inside], inv[inside], tree.bmin[leaf][None], tree.bmax[leaf][None])
            band[inside] = np.maximum(band[inside], guard * (tb - ta))
    return band


def test_rays_from_inside_leaf_boxes_agree_with_embree(case):
    """Uniform origins in leaf boxes are often inside the solid with the surface close ahead: those true hits fall in
    the self-hit guard's band and are missed on purpose. Outside that band the answers agree."""
    o, d = case.inside
    hit = case.runtime.closest_hit(o, d).hit
    truth = case.oracle.closest_hit(o, d)
    got = case.disagreement("inside")
    assert got["rays"] > 10000
    assert got["disagree"] <= INSIDE_BOUND[case.name], got
    in_band = truth.hit & (truth.t < guard_band(case, o, d))
    missed = truth.hit & ~hit
    assert np.mean(in_band[missed]) >= 0.7, got
    assert np.mean((hit != truth.hit) & ~in_band) <= 0.03, got


def test_bounce_tnear_from_the_held_out_error_removes_self_hits(case):
    before = case.disagreement("bounce")
    after = case.disagreement("bounce", TNEAR_ERRORS * case.error)
    assert before["rays"] > 10000
    # False hits (the neural bounce hits, the true one escapes) are what darkens pixels: at least halved.
    assert after["neural_only"] <= 0.5 * before["neural_only"], (before, after)
    assert after["disagree"] < 0.75 * before["disagree"], (before, after)
    # What tnear costs: true occluders closer than it are skipped (light leaks), a small price.
    assert after["embree_only"] <= before["embree_only"] + 0.002, (before, after)


# ---- nbvh-trace end to end ------------------------------------------------------------------------------------

ENVIRONMENT = (0.9, 0.95, 1.0)


def _luminance(img: np.ndarray) -> np.ndarray:
    return img @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def _read_rgb(path: Path) -> np.ndarray:
    from nbvh.worker.fidelity.exr_io import read_exr

    channels = read_exr(path, group=False)
    return np.stack([channels["R"], channels["G"], channels["B"]], axis=-1)


def _object_mask(images: list[np.ndarray]) -> np.ndarray:
    """Pixels no sample of which saw the environment in any of the renders, shrunk by one pixel (silhouettes out)."""
    env = np.array(ENVIRONMENT, np.float32)
    covered = np.ones(images[0].shape[:2], bool)
    for img in images:
        covered &= ~np.all(np.abs(img - env) <= 1e-6, axis=-1)
    inner = covered.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inner &= np.roll(np.roll(covered, dy, 0), dx, 1)
    return inner


def speckle(img: np.ndarray, mask: np.ndarray, fraction: float = 0.8) -> float:
    """Fraction of mask pixels darker than ``fraction`` x the median luminance of their 5 x 5 neighbourhood: Monte
    Carlo noise gives a floor (measured on the triangle render); self-hits add dark pixels above it."""
    lum = _luminance(img)
    h, w = lum.shape
    pad = np.pad(lum, 2, mode="edge")
    median = np.median(np.stack([pad[y : y + h, x : x + w] for y in range(5) for x in range(5)], axis=-1), axis=-1)
    return float(np.mean((lum < fraction * median)[mask]))


def render(exe: Path, folder: Path, name: str, obj: dict, camera, size: int, spp: int, extra=()) -> np.ndarray:
    scene = {
        "image": {"width": size, "height": size, "spp": spp, "bounces": 3, "seed": 7},
        "camera": {
            "position": list(map(float, camera.eye)),
            "look_at": list(map(float, camera.target)),
            "up": list(map(float, camera.up)),
            "fov_deg": float(camera.fov_deg),
        },
        "environment": list(ENVIRONMENT),
        "objects": [obj],
    }
    path = folder / f"{name}.json"
    path.write_text(json.dumps(scene))
    proc = subprocess.run(
        [str(exe), str(path), str(folder / name), *extra], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return _read_rgb(folder / f"{name}.exr")


def test_nbvh_trace_bounces_leave_no_speckle(case, trace_exe, tmp_path):
    """The bundle rendered by nbvh-trace next to a render of its source triangles (same albedo, camera, seed):
    with tnear = 0 on bounces (--neural-tnear 0, the tracer before the fix) the neural surface has dark pixels well
    above the triangle render's Monte Carlo floor and is darker on average; the default rule removes most of both."""
    import trimesh

    from nbvh.worker.fidelity.render import orbit_cameras

    camera = orbit_cameras(case.scene.bounds(), "Y", 1, 1, 1)[0]
    mesh = case.asset.with_suffix(".obj")
    if not mesh.is_file():
        trimesh.load(case.asset, process=False).export(tmp_path / "mesh.obj")
        mesh = tmp_path / "mesh.obj"
    albedo = [float(c) for c in case.scene.materials[0].base_color] if case.scene.materials else [0.8, 0.8, 0.8]
    size, spp = 112, 16
    triangles = render(trace_exe, tmp_path, "triangles", {"obj": str(mesh), "albedo": albedo}, camera, size, spp)
    bundle = {"bundle": str(case.bundle)}
    before = render(trace_exe, tmp_path, "before", bundle, camera, size, spp, ("--neural-tnear", "0"))
    after = render(trace_exe, tmp_path, "after", bundle, camera, size, spp)
    mask = _object_mask([triangles, before, after])
    assert mask.sum() > 0.1 * size * size
    floor = speckle(triangles, mask)
    s_before, s_after = speckle(before, mask), speckle(after, mask)
    ref = _luminance(triangles)[mask].mean()
    bias_before = _luminance(before)[mask].mean() / ref - 1
    bias_after = _luminance(after)[mask].mean() / ref - 1
    report = dict(floor=floor, before=s_before, after=s_after, bias_before=bias_before, bias_after=bias_after)
    # Measured: excess over the floor 7.3 -> 3.7 points (shapes, tiny preset), 3.4 -> 1.0 (armadillo, fast preset);
    # what remains comes from the network's normals (bounces sampled about a tilted normal enter the surface).
    # On the shapes the ratio is a property of one tiny training run, not of the rule: equivalent engines (the same
    # ray distribution from a shifted stream, a fused optimiser) gave 0.585, 0.602 and 0.696. The old rule is 1.
    assert s_before - floor > 0.02, report
    assert s_after - floor <= 0.75 * (s_before - floor), report
    assert abs(bias_after) <= 0.6 * abs(bias_before), report


if __name__ == "__main__":
    # The figures of docs/runtime.md "Secondary rays": python tests/client/runtime/test_secondary_rays.py BUNDLE ASSET
    import sys

    measured = Case(Path(sys.argv[1]).stem, Path(sys.argv[1]), Path(sys.argv[2]))
    print(f"held-out depth error {measured.error:.4g} (world units), radius {measured.radius:.4g}")
    print("family | tnear | rays | hit/miss disagreement | neural hit, Embree miss | Embree hit, neural miss")
    print("--- | --- | --- | --- | --- | ---")
    for fam, k in (("surface", 0), ("surface", TNEAR_ERRORS), ("inside", 0), ("bounce", 0), ("bounce", TNEAR_ERRORS)):
        r = measured.disagreement(fam, k * measured.error)
        print(
            f"{fam} | {k:g} x error | {r['rays']} | {r['disagree']:.2%} | {r['neural_only']:.2%} | "
            f"{r['embree_only']:.2%}"
        )
