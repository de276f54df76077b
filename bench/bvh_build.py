"""Benchmark nbvh.worker.bvh.build_bvh on procedural meshes (and real assets) with several thread counts.

    python bench/bvh_build.py                       # 100k / 1M procedural + the Stanford dragon if present
    python bench/bvh_build.py --large               # adds 2M (and the 1.31M single sphere) cases
    python bench/bvh_build.py --asset a.ply --asset b.obj --threads 1 2 --repeat 3

Times are wall-clock seconds of the whole ``build_bvh`` call (input validation + native build + wrapping),
the best of ``--repeat`` runs (the median is in the JSON). Results go to bench/results/bvh_build.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

from nbvh.worker.bvh import BVHConfig, FullBVH, build_bvh, hardware_threads

ROOT = Path(__file__).resolve().parent
DEFAULT_ASSETS = [Path("/work/shared/assets/medium/stanford_dragon_vrip_res2.ply")]
FIELDS = ("bounds_min", "bounds_max", "left", "right", "first", "count", "tri_order", "depth", "parent")


def noisy_sphere(subdivisions: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One finely subdivided unit icosphere (20 * 4^k faces) with radial noise of a quarter of its edge length."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(seed)
    edge = float(np.asarray(m.edges_unique_length).mean())
    v = np.asarray(m.vertices) * (1.0 + 0.25 * edge * rng.standard_normal((len(m.vertices), 1)))
    return v.astype(np.float32), np.asarray(m.faces, np.int32)


def sphere_scene(target_triangles: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Noisy icospheres (20480 faces each) of log-uniform sizes scattered in a box: a scene-like layout."""
    base_v, base_f = noisy_sphere(5, seed)
    copies = max(1, round(target_triangles / len(base_f)))
    rng = np.random.default_rng(seed + 1)
    scales = np.exp(rng.uniform(np.log(0.05), np.log(2.0), copies))
    centers = rng.uniform(-10.0, 10.0, (copies, 3))
    v = (base_v[None].astype(np.float64) * scales[:, None, None] + centers[:, None, :]).reshape(-1, 3)
    f = (base_f[None] + (np.arange(copies) * len(base_v))[:, None, None]).reshape(-1, 3)
    return v.astype(np.float32), f.astype(np.int32)


def load_asset(path: Path) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.load(str(path), force="mesh", process=False)
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)


def run_case(name: str, pos: np.ndarray, tri: np.ndarray, threads: list[int], repeat: int) -> list[dict]:
    rows, ref = [], None
    for th in threads:
        times = []
        bvh: FullBVH | None = None
        for _ in range(repeat):
            t0 = time.perf_counter()
            bvh = build_bvh(pos, tri, BVHConfig(threads=th))
            times.append(time.perf_counter() - t0)
        assert bvh is not None
        if ref is None:
            ref = bvh
        identical = all(getattr(ref, f).tobytes() == getattr(bvh, f).tobytes() for f in FIELDS)
        rows.append(
            {
                "mesh": name,
                "triangles": len(tri),
                "threads": th if th else hardware_threads(),
                "seconds": min(times),
                "seconds_median": statistics.median(times),
                "repeat": repeat,
                "mtris_per_s": len(tri) / min(times) / 1e6,
                "nodes": bvh.node_count,
                "leaves": bvh.leaf_count,
                "max_depth": bvh.max_depth,
                "sah_cost": bvh.sah_cost(),
                "identical_to_first_thread_count": identical,
            }
        )
        print(f"  {name}: {len(tri):,} tris, {rows[-1]['threads']} threads: {min(times):.3f}s", file=sys.stderr)
    return rows


def print_table(rows: list[dict]) -> None:
    headers = ["mesh", "triangles", "threads", "seconds", "Mtri/s", "nodes", "leaves", "depth", "SAH cost", "same"]
    cells = [
        [
            r["mesh"],
            f"{r['triangles']:,}",
            str(r["threads"]),
            f"{r['seconds']:.3f}",
            f"{r['mtris_per_s']:.2f}",
            f"{r['nodes']:,}",
            f"{r['leaves']:,}",
            str(r["max_depth"]),
            f"{r['sah_cost']:.2f}",
            "yes" if r["identical_to_first_thread_count"] else "NO",
        ]
        for r in rows
    ]
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(headers)]
        print("  ".join(h.rjust(w) for h, w in zip(headers, widths)))
        for c in cells:
            print("  ".join(x.rjust(w) for x, w in zip(c, widths)))
        return
    table = Table(title="nbvh.worker.bvh.build_bvh (best of repeats; 'same' = bit-identical to the 1st thread count)")
    for h in headers:
        table.add_column(h, justify="left" if h == "mesh" else "right")
    for c in cells:
        table.add_row(*c)
    import shutil

    Console(width=max(130, shutil.get_terminal_size().columns)).print(table)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts (0 = all cores)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per case (best is reported)")
    ap.add_argument("--large", action="store_true", help="also 2M-triangle scene and the 1.31M single sphere")
    ap.add_argument(
        "--asset",
        type=Path,
        action="append",
        default=None,
        help="real asset(s) to time (trimesh.load(force='mesh')); default: the Stanford dragon if present",
    )
    ap.add_argument("--no-procedural", action="store_true", help="only time the assets")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bvh_build.json")
    args = ap.parse_args(argv)

    cases: list[tuple[str, callable]] = []
    if not args.no_procedural:
        cases.append(("spheres-100k", lambda: sphere_scene(100_000)))
        cases.append(("sphere-k7", lambda: noisy_sphere(7)))
        cases.append(("spheres-1M", lambda: sphere_scene(1_000_000)))
        if args.large:
            cases.append(("sphere-k8", lambda: noisy_sphere(8)))
            cases.append(("spheres-2M", lambda: sphere_scene(2_000_000)))
    assets = args.asset if args.asset is not None else [p for p in DEFAULT_ASSETS if p.exists()]
    for path in assets:
        cases.append((path.name, lambda p=path: load_asset(p)))

    load_before = os.getloadavg()
    rows: list[dict] = []
    for name, make in cases:
        pos, tri = make()
        rows.extend(run_case(name, pos, tri, args.threads, args.repeat))
    print_table(rows)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "hardware_threads": hardware_threads(),
        "processor": platform.processor(),
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
    }
    args.out.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    print(f"wrote {args.out}")
    return 0 if all(r["identical_to_first_thread_count"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
