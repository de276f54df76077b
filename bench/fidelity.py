"""Fidelity benchmark: N-BVH bundles against the original, against quadric decimation at equal runtime bytes,
and beside Draco's on-disk size; with the paper's published points for reference.

    python bench/fidelity.py                                  # default suite and grid (CPU: tens of minutes)
    python bench/fidelity.py --assets gltf/Duck.glb --grid 14:1243:1500
    python bench/fidelity.py --assets medium/armadillo_100k.obj --grid @1300000:1500 @4000000:1500

Grid entries are LOG2TABLE:NODES:STEPS (explicit sizes) or @BYTES:STEPS (``--max-bytes BYTES``: the budget search
picks table and nodes), optionally followed by ablation overrides of the configuration, comma-separated dotted
paths: ``@1300000:1500,train.lr_decay_start=0.7,train.batch_size=32768``. Views are frame-filling 1920x1080
renders (the paper's), 4 per asset by default; the framing and resolution are recorded in the JSON. Assets come
from $NBVH_BENCH_ASSETS (default ../shared/assets).
Prints a table, writes bench/results/fidelity.json and bench/results/fidelity_<asset>.png (FLIP against bytes, with
the decimation curve and the crossover where the bundle starts to win).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nbvh.worker.assets import load_asset
from nbvh.worker.engine.config import preset
from nbvh.worker.engine.pipeline import compress_asset
from nbvh.worker.fidelity.baselines import draco_bytes
from nbvh.worker.fidelity.metrics import aggregate, compare_views
from nbvh.worker.fidelity.render import TriangleTracer, framing_points, render
from nbvh.worker.fidelity.report import EvalConfig, decimation_baseline, eval_cameras, evaluate_bundle
from nbvh.worker.oracle import EmbreeOracle

RESULTS = Path(__file__).resolve().parent / "results"
# (asset, asset root relative to the assets folder, or None for the entry file's folder)
SUITE = [
    ("medium/armadillo_100k.obj", None),
    ("medium/stanford_dragon_vrip_res2.ply", None),
    ("gltf/Duck.glb", None),
    ("usd/USD_Mini_Car_Kit/assets/vehicles/vehicleVariants.usda", "usd/USD_Mini_Car_Kit"),
]
GRID = ["14:1243:1500", "14:10903:1500"]
PAPER_STATUETTE = [
    (1.21e6, 0.0122, "2^14, 10,903 nodes"),
    (11.17e6, 0.0065, "2^18, 10,903"),
    (37.04e6, 0.0046, "2^20, 32,940"),
]
"""The recipe's published XYZ statuette points (bytes, mean LDR FLIP)."""
DECIMATION_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)
"""Decimation curve: runtime-byte targets as multiples of the smallest bundle of the grid (and at every bundle)."""


def apply_override(config, override: str) -> None:
    """``train.lr_decay_start=0.7``: set one field of the configuration (value parsed as JSON, else a string)."""
    path, _, raw = override.partition("=")
    *parents, name = path.strip().split(".")
    target = config
    for part in parents:
        target = getattr(target, part)
    if not hasattr(target, name):
        raise SystemExit(f"unknown configuration field {path!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    setattr(target, name, value)


def crossover(rows: list[dict], curve: list[tuple[int, float]]) -> dict:
    """Where the bundle's FLIP-vs-bytes curve crosses decimation's (log-log interpolation of both): the bytes
    from which the bundle wins, or which side it is on across the whole measured range."""
    if not rows or len(curve) < 2:
        return {"verdict": "unmeasured"}
    cb, cf = (np.log(np.array(v, float)) for v in zip(*sorted(curve)))
    pts = sorted((r["bundle_bytes"], r["flip"]) for r in rows)
    # margin > 0: the bundle is better (lower FLIP) than decimation at the same bytes.
    margin = [(b, float(np.interp(np.log(b), cb, cf) - np.log(f))) for b, f in pts]
    wins = [m > 0 for _, m in margin]
    if all(wins):
        return {"verdict": "bundle wins everywhere measured", "from_bytes": pts[0][0], "margin_log": margin}
    if not any(wins):
        return {"verdict": "decimation wins everywhere measured", "from_bytes": None, "margin_log": margin}
    for (b0, m0), (b1, m1) in itertools.pairwise(margin):
        if (m0 > 0) != (m1 > 0):
            x = np.log(b0) + (np.log(b1) - np.log(b0)) * m0 / (m0 - m1)
            side = "above" if m1 > 0 else "below"
            return {
                "verdict": f"bundle wins {side} the crossover",
                "crossover_bytes": float(np.exp(x)),
                "margin_log": margin,
            }
    return {"verdict": "mixed", "margin_log": margin}


def decimation_flip(scene, oracle, cameras, target_bytes: int, diagonal: float) -> tuple[int, float]:
    dec, _, _ = decimation_baseline(scene, target_bytes, cameras, oracle, diagonal)  # best texture split too
    tracer = TriangleTracer(EmbreeOracle(dec.scene))
    ref_tracer = TriangleTracer(oracle)
    views = [compare_views(render(ref_tracer, c), render(tracer, c), diagonal)[0] for c in cameras]
    return dec.runtime_bytes, aggregate(views).flip


def plot(asset: str, rows: list[dict], curve: list[tuple[int, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=120)
    variants: dict[str, list[dict]] = {}
    for r in rows:
        variants.setdefault(r.get("variant", ""), []).append(r)
    for variant, group in variants.items():
        group = sorted(group, key=lambda r: r["bundle_bytes"])
        ax.plot(
            [r["bundle_bytes"] / 1e6 for r in group],
            [r["flip"] for r in group],
            "o-",
            label=f"nbvh {variant}" if variant else "nbvh (this run)",
        )
    for r in rows:
        ax.annotate(f"2^{r['table_log2']}, {r['nodes']} n", (r["bundle_bytes"] / 1e6, r["flip"]), fontsize=7)
    if curve:
        xs, ys = zip(*sorted(curve))
        ax.plot(np.array(xs) / 1e6, ys, "s--", label="quadric decimation")
    ax.plot(
        [p[0] / 1e6 for p in PAPER_STATUETTE],
        [p[1] for p in PAPER_STATUETTE],
        "^:",
        color="gray",
        label="paper: XYZ statuette (GPU)",
    )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("runtime memory (MB)")
    ax.set_ylabel("mean LDR FLIP (lower is better)")
    ax.set_title(asset)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--assets", nargs="*", help="asset paths relative to the assets folder (default: suite)")
    parser.add_argument("--asset-root", help="asset root for --assets (relative to the assets folder)")
    parser.add_argument("--grid", nargs="*", default=GRID, help="LOG2TABLE:NODES:STEPS or @BYTES:STEPS configurations")
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--framing", choices=["fill", "orbit"], default="fill")
    parser.add_argument("--preset", default="fast", help="preset the grid entries start from")
    parser.add_argument("--no-curve", action="store_true", help="skip the decimation curve (keep equal-bytes)")
    parser.add_argument("--out", type=Path, default=RESULTS / "fidelity.json")
    args = parser.parse_args()
    root = Path(os.environ.get("NBVH_BENCH_ASSETS", Path(__file__).resolve().parents[1] / "../shared/assets"))
    suite = [(a, args.asset_root) for a in args.assets] if args.assets else SUITE
    RESULTS.mkdir(parents=True, exist_ok=True)
    results, table = [], []
    for rel, rel_root in suite:
        path, asset_root = root / rel, (root / rel_root if rel_root else None)
        imported = load_asset(path, asset_root=asset_root)
        scene = imported.scene
        oracle = EmbreeOracle(scene)
        lo, hi = scene.bounds()
        diagonal = float(np.linalg.norm(hi - lo))
        eval_config = EvalConfig(views=args.views, width=args.width, height=args.height, framing=args.framing)
        cameras = eval_cameras(eval_config, framing_points(scene.referenced_positions()), imported.report.up_axis)
        draco = draco_bytes(scene)
        rows = []
        for spec in args.grid:
            config = preset(args.preset)
            size_spec, *overrides = spec.split(",")
            for override in overrides:
                apply_override(config, override)
            if size_spec.startswith("@"):
                budget, steps = (int(x) for x in size_spec[1:].split(":"))
                config.targets.max_bytes, config.train.steps = budget, steps
            else:
                log2, nodes, steps = (int(x) for x in size_spec.split(":"))
                config.model.grid.log2_table_size, config.cut.target_nodes, config.train.steps = log2, nodes, steps
            with tempfile.TemporaryDirectory() as tmp:
                bundle = Path(tmp) / "b.nbvh"
                t0 = time.perf_counter()
                result = compress_asset(path, bundle, config, asset_root=asset_root)
                train_s = time.perf_counter() - t0
                chosen = result.config or config
                log2, nodes = chosen.model.grid.log2_table_size, result.cut_nodes
                tag = "".join(ch if ch.isalnum() else "_" for ch in spec)
                report = evaluate_bundle(
                    bundle, path, RESULTS / f"fidelity_{path.stem}_{tag}", eval_config, asset_root=asset_root
                )
            m, d = report["mean"]["nbvh"], report["mean"]["decimated"]
            row = {
                "asset": path.name,
                "triangles": scene.triangle_count,
                "table_log2": log2,
                "nodes": result.cut_nodes,
                "steps": steps,
                "original_bytes": result.original_bytes,
                "bundle_bytes": result.bundle_bytes,
                "ratio": result.ratio,
                "train_s": result.timings["train"],
                "job_s": train_s,
                "flip": m["flip"],
                "depth_err_rel_diag": m["depth_error_rel_diag"],
                "normal_err_deg": m["normal_error_deg"],
                "hit_mismatch": m["hit_mismatch"],
                "decimation_flip": d["flip"],
                "decimation_normal_err_deg": d["normal_error_deg"],
                "decimation_bytes": report["decimation"]["runtime_bytes"],
                "decimation_triangles": report["decimation"]["triangles"],
                "draco_bytes": draco,
                "held_out": report["held_out"]["nbvh"],
                "spec": spec,
                "variant": ",".join(overrides),
                "budget": result.quality.budget if result.quality else "",
                "framing": report["framing"],
            }
            rows.append(row)
            print(f"done {rel} {spec}: FLIP {m['flip']:.4f} vs decimation {d['flip']:.4f}", file=sys.stderr, flush=True)
        curve = [(r["decimation_bytes"], r["decimation_flip"]) for r in rows]
        if not args.no_curve:
            smallest = min(r["bundle_bytes"] for r in rows)
            curve += [decimation_flip(scene, oracle, cameras, int(smallest * f), diagonal) for f in DECIMATION_FACTORS]
        curve = sorted(set(curve))
        cross = crossover(rows, curve)
        print(
            f"{rel}: {cross['verdict']}"
            + (f" at {cross['crossover_bytes'] / 1e6:.2f} MB" if "crossover_bytes" in cross else ""),
            file=sys.stderr,
        )
        plot(path.name, rows, curve, RESULTS / f"fidelity_{path.stem}.png")
        results.append(
            {
                "asset": rel,
                "rows": rows,
                "decimation_curve": curve,
                "crossover": cross,
                "views": {"width": args.width, "height": args.height, "count": args.views, "framing": args.framing},
            }
        )
        table += rows
    header = [
        "asset",
        "tris",
        "original MB",
        "bundle MB",
        "ratio",
        "train s",
        "FLIP",
        "depth err",
        "normal err",
        "decim. FLIP (equal bytes)",
        "decim. normal err",
        "Draco MB",
    ]
    lines = [" | ".join(header), " | ".join("---" for _ in header)]
    for r in table:
        lines.append(
            " | ".join(
                [
                    f"{r['asset']} (2^{r['table_log2']}, {r['nodes']} n{', ' + r['variant'] if r['variant'] else ''})",
                    f"{r['triangles']:,}",
                    f"{r['original_bytes'] / 1e6:.2f}",
                    f"{r['bundle_bytes'] / 1e6:.3f}",
                    f"{r['ratio']:.1f}x",
                    f"{r['train_s']:.0f}",
                    f"{r['flip']:.4f}",
                    f"{r['depth_err_rel_diag']:.4f}",
                    f"{r['normal_err_deg']:.1f}",
                    f"{r['decimation_flip']:.4f}",
                    f"{r['decimation_normal_err_deg']:.1f}",
                    f"{r['draco_bytes'] / 1e6:.3f}",
                ]
            )
        )
    print("\n".join(lines))
    args.out.write_text(
        json.dumps(
            {"cpus": os.cpu_count(), "paper_statuette": PAPER_STATUETTE, "assets": results}, indent=2, default=float
        )
    )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
