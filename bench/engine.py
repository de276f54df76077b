"""Engine benchmark: compress real assets with a preset and report sizes, times and accuracy.

    python bench/engine.py                      # the three medium assets, fast preset
    python bench/engine.py --preset tiny ASSET  # any assets
    python bench/engine.py --synthetic-triangles 1000000 --steps 200   # memory of a 1M-triangle job

Prints a table, writes bench/results/engine.json and a reference | neural | error preview PNG per asset.
Assets come from $NBVH_BENCH_ASSETS (default ../shared/assets).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

from nbvh.client.query import NeuralBVH
from nbvh.worker.assets import load_asset
from nbvh.worker.cli import add_compress_options, config_from_args
from nbvh.worker.engine.pipeline import compress_asset
from nbvh.worker.fidelity.preview import render_comparison
from nbvh.worker.oracle import EmbreeOracle

DEFAULT_ASSETS = ["medium/stanford-bunny.obj", "medium/armadillo_100k.obj", "medium/stanford_dragon_vrip_res2.ply"]
RESULTS = Path(__file__).resolve().parent / "results"


def synthetic_asset(triangles: int, folder: Path) -> Path:
    """A noisy sphere with about ``triangles`` faces, written as PLY."""
    import trimesh

    sub = max(1, int(np.ceil(np.log(triangles / 20) / np.log(4))))
    mesh = trimesh.creation.icosphere(subdivisions=sub)
    rng = np.random.default_rng(0)
    mesh.vertices *= (1 + 0.03 * rng.standard_normal(len(mesh.vertices)))[:, None]
    path = folder / f"synthetic_{len(mesh.faces)}.ply"
    mesh.export(path)
    return path


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("assets", nargs="*", help="asset paths (relative ones are looked up in the assets folder)")
    parser.add_argument("--synthetic-triangles", type=int, help="benchmark a generated mesh of this size instead")
    parser.add_argument("--out", type=Path, default=RESULTS / "engine.json")
    add_compress_options(parser)
    args = parser.parse_args()
    root = Path(os.environ.get("NBVH_BENCH_ASSETS", Path(__file__).resolve().parents[1] / "../shared/assets"))
    RESULTS.mkdir(parents=True, exist_ok=True)
    if args.synthetic_triangles:
        paths = [synthetic_asset(args.synthetic_triangles, RESULTS)]
    else:
        paths = [
            Path(a) if Path(a).is_absolute() or Path(a).exists() else root / a for a in (args.assets or DEFAULT_ASSETS)
        ]
    rows = []
    for path in paths:
        config = config_from_args(args)
        bundle = RESULTS / (path.stem + ".nbvh")
        t0 = time.perf_counter()
        result = compress_asset(path, bundle, config, asset_root=args.asset_root)
        wall = time.perf_counter() - t0
        scene = load_asset(path, asset_root=args.asset_root).scene
        preview = RESULTS / (path.stem + "_preview.png")
        pixels = render_comparison(
            NeuralBVH.open(bundle), EmbreeOracle(scene), scene.bounds(), preview, up_axis=result.import_report.up_axis
        )
        acc = result.accuracy[-1]
        rows.append(
            {
                "asset": path.name,
                "triangles": result.triangles,
                "preset": config.preset,
                "steps": config.train.steps,
                "nodes": result.cut_nodes,
                "table_log2": config.model.grid.log2_table_size,
                "import_s": result.timings["import"],
                "bvh_s": result.timings["bvh"],
                "train_s": result.timings["train"],
                "wall_s": wall,
                "bundle_bytes": result.bundle_bytes,
                "original_bytes": result.original_bytes,
                "ratio": result.ratio,
                "hit_agreement": acc.hit_agreement,
                "depth_err_rel_diag": acc.depth_error_rel_diag,
                "normal_err_deg": acc.normal_error_deg,
                "albedo_mae": acc.albedo_mae,
                "peak_rss_mb": peak_rss_mb(),
                "preview": str(preview),
                **pixels,
            }
        )
        print(f"done {path.name}: {rows[-1]}", file=sys.stderr, flush=True)
    header = [
        "asset",
        "tris",
        "import s",
        "BVH s",
        "train s",
        "bundle MB",
        "original MB",
        "ratio",
        "hit agr.",
        "depth err/diag",
        "normal err deg",
        "peak RSS MB",
    ]
    lines = [" | ".join(header), " | ".join("---" for _ in header)]
    for r in rows:
        lines.append(
            " | ".join(
                [
                    r["asset"],
                    f"{r['triangles']:,}",
                    f"{r['import_s']:.2f}",
                    f"{r['bvh_s']:.2f}",
                    f"{r['train_s']:.1f}",
                    f"{r['bundle_bytes'] / 1e6:.3f}",
                    f"{r['original_bytes'] / 1e6:.2f}",
                    f"{r['ratio']:.1f}x",
                    f"{r['hit_agreement']:.2%}",
                    f"{r['depth_err_rel_diag']:.4f}",
                    f"{r['normal_err_deg']:.1f}",
                    f"{r['peak_rss_mb']:.0f}",
                ]
            )
        )
    print("\n".join(lines))
    args.out.write_text(
        json.dumps(
            {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "rows": rows}, indent=2
        )
    )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
