"""Scene benchmark: a many-instance scene package traced by the SDK's numpy scene tracer (the reference) and by the
C++ runtime's scene query (``nbvh_scene_closest_hit``: a top-level BVH over the instances), on the same camera
rays, side by side in one run.

    python bench/scene.py PACKAGE [--rays 16384] [--reference-rays 4096] [--threads 1,2] [--repeat 2]
                          [--out bench/results/scene.json]
    python bench/scene.py --make-from BUNDLE --instances 1000 [...]   # a teapot-style ring layout of one bundle

PACKAGE is a scene package folder (``nbvh-worker compress --scene-mode per-prototype``) whose prototypes are all
neural. ``--make-from`` writes one instead: BUNDLE placed ``--instances`` times on concentric rings on the ground,
each turned and scaled a little, as the suite's teapot layout places its 1,000 teapots.

Rays: a pinhole camera above the scene looking at its centre (the rays cover the scene's bounds). The reference runs
on the first ``--reference-rays`` of them (it takes minutes on a full frame); the native rows on all, and on the
reference's rays for the agreement check. Prints a table and writes JSON; exits 1 when hit/miss differs on any of
the shared rays.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"


def make_package(bundle: Path, instances: int, folder: Path) -> Path:
    """A ring layout of one bundle (the teapot scene's shape): rings of growing radius on the ground plane."""
    from nbvh.client.bundle import read_bundle
    from nbvh.proto.manifest import Bounds, Vec3
    from nbvh.proto.scene import (
        MANIFEST_NAME,
        PACKAGE_VERSION,
        PROTOTYPE_REPRESENTATION_NEURAL,
        SCENE_SCHEMA,
        SceneInstance,
        SceneManifest,
        ScenePrototype,
        manifest_json,
    )

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bundles").mkdir(exist_ok=True)
    shutil.copyfile(bundle, folder / "bundles" / "p000.nbvh")
    b = read_bundle(bundle)
    lo, hi = b.nodes["bmin"][0].astype(float), b.nodes["bmax"][0].astype(float)
    size = float(np.max(hi - lo))
    rng = np.random.default_rng(0)
    manifest = SceneManifest(schema=SCENE_SCHEMA, package_version=PACKAGE_VERSION, scene_mode="per-prototype")
    manifest.prototypes.append(
        ScenePrototype(
            name="/bundle",
            representation=PROTOTYPE_REPRESENTATION_NEURAL,
            file="bundles/p000.nbvh",
            bounds=Bounds(min=Vec3(x=lo[0], y=lo[1], z=lo[2]), max=Vec3(x=hi[0], y=hi[1], z=hi[2])),
            lod_count=b.model.lod_count,
            instance_count=instances,
        )
    )
    placed, ring = 0, 1
    world_lo, world_hi = np.full(3, np.inf), np.full(3, -np.inf)
    while placed < instances:
        radius = 1.6 * size * ring
        count = min(instances - placed, int(2 * math.pi * radius / (1.6 * size)))
        for k in range(count):
            angle = 2 * math.pi * k / count
            scale = rng.uniform(0.8, 1.2)
            c, s = math.cos(angle + rng.uniform(-1, 1)), math.sin(angle + rng.uniform(-1, 1))
            m = np.eye(4)
            m[:3, :3] = scale * np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
            m[:3, 3] = [radius * math.cos(angle), 0.0, radius * math.sin(angle)]
            manifest.instances.append(SceneInstance(prototype=0, transform=m.ravel().tolist(), path=f"/i{placed}"))
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            world = corners @ m[:3, :3].T + m[:3, 3]
            world_lo, world_hi = np.minimum(world_lo, world.min(0)), np.maximum(world_hi, world.max(0))
            placed += 1
        ring += 1
    manifest.bounds.CopyFrom(
        Bounds(
            min=Vec3(x=world_lo[0], y=world_lo[1], z=world_lo[2]), max=Vec3(x=world_hi[0], y=world_hi[1], z=world_hi[2])
        )
    )
    (folder / MANIFEST_NAME).write_text(manifest_json(manifest))
    return folder


def camera_rays(package, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A pinhole camera above and in front of the scene, looking down at its centre; rays row by row."""
    b = package.manifest.bounds
    lo, hi = np.array([b.min.x, b.min.y, b.min.z]), np.array([b.max.x, b.max.y, b.max.z])
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    eye = centre + radius * np.array([0.0, 1.2, 0.9])
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    width = int(round(math.sqrt(n * 4 / 3)))
    height = max(1, n // width)
    u = (np.arange(width) + 0.5) / width * 2 - 1
    v = (np.arange(height) + 0.5) / height * 2 - 1
    uu, vv = np.meshgrid(u, v)
    tan = math.tan(math.radians(25))
    d = forward + tan * (uu.reshape(-1, 1) * right * 4 / 3 - vv.reshape(-1, 1) * up)
    o = np.broadcast_to(eye, d.shape)
    return np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)


def timed(fn, repeat: int) -> tuple[float, object]:
    best, out = math.inf, None
    for _ in range(max(1, repeat)):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("package", type=Path, nargs="?")
    parser.add_argument("--make-from", type=Path, help="a bundle to lay out as a ring scene (instead of PACKAGE)")
    parser.add_argument("--instances", type=int, default=1000)
    parser.add_argument("--rays", type=int, default=1 << 14)
    parser.add_argument("--reference-rays", type=int, default=4096)
    parser.add_argument("--threads", default="1,2", help="native thread counts, comma-separated")
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS / "scene.json")
    args = parser.parse_args()

    from nbvh.client.query import native
    from nbvh.client.query.scene import ScenePackage

    if not native.scene_available():
        print("the C++ runtime (with scenes) is not built: scripts/build_runtime.sh", file=sys.stderr)
        return 2
    tmp = None
    if args.make_from:
        tmp = tempfile.TemporaryDirectory(prefix="nbvh-scene-bench-")
        folder = make_package(args.make_from, args.instances, Path(tmp.name) / "pkg")
    elif args.package:
        folder = args.package
    else:
        parser.error("give PACKAGE or --make-from BUNDLE")
    threads = [int(t) for t in args.threads.split(",")]

    ref = ScenePackage.open(folder, threads=max(threads), native=False)
    o, d = camera_rays(ref, args.rays)
    k = min(args.reference_rays, len(o))
    ro, rd = o[:: max(1, len(o) // k)][:k], d[:: max(1, len(o) // k)][:k]  # spread over the frame
    rows = []
    t_ref, want = timed(lambda: ref.closest_hit(ro, rd), 1)
    rows.append({"path": "numpy scene tracer (reference)", "threads": max(threads), "rays": k, "seconds": t_ref})
    mismatches = 0
    for n_threads in threads:
        fast = ScenePackage.open(folder, threads=n_threads)
        got = fast.closest_hit(ro, rd)
        mismatches = max(mismatches, int((got.hit != want.hit).sum()))  # type: ignore[attr-defined]
        seconds, full = timed(functools.partial(fast.closest_hit, o, d), args.repeat)
        rows.append(
            {"path": "native scene (nbvh_scene_closest_hit)", "threads": n_threads, "rays": len(o), "seconds": seconds}
        )
        hit_fraction = float(full.hit.mean())  # type: ignore[attr-defined]
    for row in rows:
        row["rays_per_second"] = row["rays"] / row["seconds"]
    base = rows[0]["rays_per_second"]
    info = {
        "package": str(args.make_from or folder),
        "instances": ref.instance_count,
        "prototypes": len(ref.manifest.prototypes),
        "camera_rays": len(o),
        "hit_fraction": hit_fraction,
        "hit_mismatches_on_reference_rays": mismatches,
        "library": native.library_path(),
        "cpus": os.cpu_count(),
        "load": os.getloadavg()[0],
        "rows": rows,
    }
    print(
        f"{info['instances']} instances of {info['prototypes']} prototype(s), {len(o)} camera rays "
        f"({hit_fraction:.1%} hit), load {info['load']:.1f}"
    )
    print("| path | threads | rays | rays/s | x reference |\n|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['path']} | {row['threads']} | {row['rays']:,} | {row['rays_per_second']:,.0f} | "
            f"{row['rays_per_second'] / base:,.1f} |"
        )
    print(f"hit/miss mismatches on the reference's {k} rays: {mismatches}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(info, indent=2) + "\n")
    if tmp is not None:
        tmp.cleanup()
    return 1 if mismatches else 0


if __name__ == "__main__":
    sys.exit(main())
