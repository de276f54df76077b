"""Runtime benchmark: closest-hit rays per second on one bundle and one set of rays, for the native C++ runtime
(1 and 2 threads), the onnxruntime reference path, and Embree on the original triangles; plus the achieved MLP
GFLOP/s of the native path against this machine's FMA peak.

    python bench/runtime.py BUNDLE ASSET [--rays 65536] [--repeat 3] [--out bench/results/runtime.json]

Prints a table and writes the JSON file. Exits 1 when the native runtime's hits disagree with the reference on more
than 0.1 % of the rays (so the short run in scripts/test.sh is a check, not only a timing).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from nbvh.client.query import NeuralBVH
from nbvh.worker.assets import load_asset
from nbvh.worker.fidelity.render import orbit_cameras
from nbvh.worker.oracle import EmbreeOracle

RESULTS = Path(__file__).resolve().parent / "results"


def cpu_peak_gflops(threads: int) -> tuple[float, str]:
    """FMA peak: threads x GHz x 2 FMA ports x 8 fp32 lanes (AVX2) x 2 flops; clock from /proc/cpuinfo."""
    mhz = 0.0
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                mhz = max(mhz, float(line.split(":")[1]))
    except OSError:
        pass
    ghz = mhz / 1000 if mhz else 2.0
    return threads * ghz * 2 * 8 * 2, f"{threads} x {ghz:.2f} GHz x 2 FMA x 8 lanes x 2"


MIN_AGREEMENT = 0.999


def timed(fn, repeat: int, min_seconds: float = 0.25) -> float:
    """Best seconds per call over ``repeat`` rounds. A round calls ``fn`` until ``min_seconds`` have passed: a few
    thousand rays take about a millisecond, far below the timer's and the scheduler's noise."""
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeat):
        calls, start = 0, time.perf_counter()
        while True:
            fn()
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds:
                break
        best = min(best, elapsed / calls)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bundle", type=Path)
    parser.add_argument("asset", type=Path)
    parser.add_argument("--rays", type=int, default=1 << 16)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS / "runtime.json")
    args = parser.parse_args()
    scene = load_asset(args.asset).scene
    side = int(np.sqrt(args.rays))
    cam = orbit_cameras(scene.bounds(), "Y", 1, side, side)[0]
    origins, dirs = cam.rays()
    rows = []
    reference = NeuralBVH.open(args.bundle, backend="onnxruntime")
    ref_hits = reference.closest_hit(origins, dirs)
    segments = ref_hits.segments_evaluated
    m = reference.model
    dims = [m.input_width] + [m.mlp_width] * m.mlp_hidden_layers + [m.output_count]
    mlp_flops = 2 * sum(dims[i] * dims[i + 1] for i in range(len(dims) - 1)) * segments
    t = timed(lambda: reference.closest_hit(origins, dirs), max(1, args.repeat // 2))
    rows.append({"path": "onnxruntime (reference)", "threads": os.cpu_count(), "seconds": t})
    for threads in (1, 2):
        native = NeuralBVH.open(args.bundle, backend="native", threads=threads)
        hits = native.closest_hit(origins, dirs)
        agree = float(np.mean(hits.hit == ref_hits.hit))
        t = timed(functools.partial(native.closest_hit, origins, dirs), args.repeat)
        peak, how = cpu_peak_gflops(threads)
        rows.append(
            {
                "path": "native C++",
                "threads": threads,
                "seconds": t,
                "hit_agreement_vs_reference": agree,
                "mlp_gflops": mlp_flops / t / 1e9,
                "fma_peak_gflops": peak,
                "peak_formula": how,
            }
        )
    for threads in (1, 2):
        oracle = EmbreeOracle(scene, threads=threads)
        o32, d32 = origins.astype(np.float32), dirs.astype(np.float32)
        t = timed(functools.partial(oracle.closest_hit, o32, d32), args.repeat)
        rows.append({"path": "Embree on the original triangles", "threads": threads, "seconds": t})
    for r in rows:
        r["rays_per_s"] = len(origins) / r["seconds"]
    native_1 = next(r for r in rows if r["path"] == "native C++" and r["threads"] == 1)
    onnx = rows[0]
    embree_1 = next(r for r in rows if r["path"].startswith("Embree") and r["threads"] == 1)
    print(
        f"{len(origins)} camera rays, {segments} leaf segments evaluated ({segments / len(origins):.2f} per ray), "
        f"{scene.triangle_count:,} triangles in the original"
    )
    print("path | threads | rays/s | MLP GFLOP/s (of FMA peak)")
    print("--- | --- | --- | ---")
    for r in rows:
        extra = (
            f"{r['mlp_gflops']:.1f} ({r['mlp_gflops'] / r['fma_peak_gflops']:.1%} of {r['fma_peak_gflops']:.0f})"
            if "mlp_gflops" in r
            else ""
        )
        print(f"{r['path']} | {r['threads']} | {r['rays_per_s']:,.0f} | {extra}")
    print(
        f"native / onnxruntime: {native_1['rays_per_s'] / onnx['rays_per_s']:.1f}x; "
        f"Embree / native (1 thread): {embree_1['rays_per_s'] / native_1['rays_per_s']:.1f}x"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "bundle": str(args.bundle),
                "asset": str(args.asset),
                "rays": len(origins),
                "segments": segments,
                "rows": rows,
            },
            indent=2,
        )
    )
    worst = min(r["hit_agreement_vs_reference"] for r in rows if "hit_agreement_vs_reference" in r)
    if worst < MIN_AGREEMENT:
        print(f"native vs reference hit agreement {worst:.4%} < {MIN_AGREEMENT:.1%}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
