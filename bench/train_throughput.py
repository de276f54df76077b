"""Training throughput, side by side: samples per second of the trainer's step (sampling, forward, backward,
optimiser) with the native kernels against the previous and the reference paths, on one asset and one preset.

    python bench/train_throughput.py                                   # armadillo, fast preset
    python bench/train_throughput.py medium/stanford_dragon_vrip_res2.ply --preset balanced --steps 20

Variants (each in its own process, since OpenMP's wait policy is fixed when torch starts):
  reference      PyTorch hash encoding, numpy sampler, OpenMP spinning
  before         fused hash encoding, numpy sampler, OpenMP spinning (the engine before the native sampler)
  native-spin    fused hash encoding, native sampler, OpenMP spinning
  native         fused hash encoding, native sampler, OpenMP passive (the default kernels)
  int8-qat       native, with int8 weights in their quantization-aware phase (fake quantization each step)
  int8-qat-points  int8-qat with the point-normal MLP (the fast preset's model in its last steps), fp32 MLPs
  int8-qat-points-bf16  the same under bfloat16 autocast (the trainer's default on CPUs with AMX or
                 AVX512_BF16, see nbvh.worker.engine.cpu_features; emulated, hence slow, elsewhere)
The first four train fp16 weights with the chord network's normals (the model before format 1.2), so their
figures compare with earlier runs.
With ``--baseline REV`` each variant also runs as ``NAME@REV``: the worker package as committed at REV (git
archive, its native engine kernels compiled from REV's sources), in the same rounds, so a change is measured
against the code before it side by side on the same busy cores:

    python bench/train_throughput.py --variants int8-qat-points-bf16 --baseline HEAD~1

The cut is grown to the preset's node count first (the frozen-cut phase, where most steps are spent). Prints a
table (ms per phase of the best round, samples/s, the median over rounds, speed-up over "before"), writes
bench/results/train_throughput.json and a stacked bar chart of the phases, bench/results/train_throughput.png.
Assets come from $NBVH_BENCH_ASSETS (default ../shared/assets).
"""

from __future__ import annotations

import argparse
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import shutil
import statistics
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]
TREE_ENV = "NBVH_BENCH_WORKER_TREE"
"""A worker run with this set imports ``nbvh.worker`` from that folder (a baseline snapshot) instead of the repo."""
ENGINE_KERNELS = ("hashgrid", "first_leaf")
"""worker/engine/native/<name>_cpu.cpp, built as nbvh.worker.engine._<name>_cpu."""
FP16_CHORD = {"grid_precision": "fp16", "mlp_precision": "fp16", "point_normals": False}
INT8 = {"grid_precision": "int8", "mlp_precision": "int8", "point_normals": False}
VARIANTS = {
    "reference": {"fused_grid": False, "native_sampler": False, "omp": "ACTIVE", "model": FP16_CHORD},
    "before": {"fused_grid": True, "native_sampler": False, "omp": "ACTIVE", "model": FP16_CHORD},
    "native-spin": {"fused_grid": True, "native_sampler": True, "omp": "ACTIVE", "model": FP16_CHORD},
    "native": {"fused_grid": True, "native_sampler": True, "omp": "PASSIVE", "model": FP16_CHORD},
    "int8-qat": {"fused_grid": True, "native_sampler": True, "omp": "PASSIVE", "model": INT8, "qat": True},
    "int8-qat-points": {
        "fused_grid": True,
        "native_sampler": True,
        "omp": "PASSIVE",
        "model": {**INT8, "point_normals": True},
        "qat": True,
    },
    "int8-qat-points-bf16": {
        "fused_grid": True,
        "native_sampler": True,
        "omp": "PASSIVE",
        "model": {**INT8, "point_normals": True},
        "qat": True,
        "amp": True,
    },
}


class _WorkerTree(importlib.abc.MetaPathFinder):
    """Resolves ``nbvh.worker`` and its submodules inside another checkout's worker folder."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def find_spec(self, fullname, path=None, target=None):  # type: ignore[no-untyped-def]
        if fullname == "nbvh.worker":
            init = self.root / "__init__.py"
            return importlib.util.spec_from_file_location(fullname, init, submodule_search_locations=[str(self.root)])
        if fullname.startswith("nbvh.worker."):
            return importlib.machinery.PathFinder.find_spec(fullname, path)
        return None


def snapshot(rev: str, into: Path) -> Path:
    """The worker package as committed at ``rev``, with its engine kernels compiled from that revision's sources
    (the same flags as setup.py) and the other native modules copied from this checkout; returns its folder."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "worker"], check=True, capture_output=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    root = into / "worker"
    suffix = sysconfig.get_config_var("EXT_SUFFIX")
    for built in (REPO / "worker").rglob(f"*{suffix}"):
        shutil.copy2(built, root / built.relative_to(REPO / "worker"))
    includes = subprocess.run(
        [sys.executable, "-m", "pybind11", "--includes"], check=True, capture_output=True, text=True
    ).stdout.split()
    for name in ENGINE_KERNELS:
        source = root / "engine" / "native" / f"{name}_cpu.cpp"
        cmd = ["c++", "-O3", "-std=c++17", "-shared", "-fPIC", "-fvisibility=hidden", "-pthread", *includes]
        cmd += [f"-I{REPO / 'client' / 'native'}", str(source), "-o", str(root / "engine" / f"_{name}_cpu{suffix}")]
        subprocess.run(cmd, check=True)
    return root


def measure(asset: Path, preset_name: str, steps: int, variant: dict, threads: int = 0) -> dict:
    """Time ``steps`` training steps (after 3 warm-up steps) of the trainer's loop, phase by phase, on ``threads``
    threads (0: all cores), as ``TrainConfig.threads`` would set them."""
    import torch

    if threads:
        torch.set_num_threads(threads)

    from nbvh.worker.assets import load_asset
    from nbvh.worker.bvh import build_bvh
    from nbvh.worker.engine.config import preset
    from nbvh.worker.engine.cut import CutState
    from nbvh.worker.engine.model import NeuralBVHModel
    from nbvh.worker.engine.sampling import SegmentSampler
    from nbvh.worker.engine.trainer import DEPTH_EPSILON, normalization_box, step_losses, survival_probabilities

    try:
        from nbvh.worker.engine.trainer import make_optimizer
    except ImportError:  # a baseline snapshot from before the trainer chose its optimiser in one place

        def make_optimizer(model, tc, device):  # type: ignore[no-untyped-def]
            return torch.optim.Adam(model.parameters(), lr=tc.learning_rate, betas=tc.adam_betas, eps=tc.adam_eps)

    from nbvh.worker.oracle import EmbreeOracle

    config = preset(preset_name)
    for name, value in variant["model"].items():
        setattr(config.model, name, value)
    tc = config.train
    scene = load_asset(asset).scene
    bvh = build_bvh(scene.positions, scene.triangles)
    oracle = EmbreeOracle(scene, threads=threads)
    cut = CutState(bvh, config.cut)
    step = 0
    while cut.node_count < config.cut.target_nodes:
        step += 1
        if cut.split(max(1, min(256, (config.cut.target_nodes - cut.node_count) // 2)), step) == 0:
            break
    norm_min, norm_max, diag = normalization_box(scene)
    model = NeuralBVHModel(config.model, norm_min, norm_max)
    model.grid.use_fused = model.grid.use_fused and variant["fused_grid"]
    model.set_quantization_aware(variant.get("qat", False))
    optimizer = make_optimizer(model, tc, torch.device("cpu"))
    # The preset's ray distribution, camera-like rays included (runs before 2026-12-18 drew the recipe's only).
    sampler = SegmentSampler(
        oracle,
        scene.bounds(),
        tc.ray_box_scale,
        DEPTH_EPSILON * diag,
        1,
        native=variant["native_sampler"],
        threads=threads,
        outside_fraction=tc.outside_rays,
        outside_distance=tc.outside_ray_distance,
    )
    phases = {"sample": 0.0, "forward": 0.0, "backward": 0.0, "optimizer": 0.0, "cut": 0.0}
    drawn = 0
    cpu_seconds = 0.0
    for i in range(steps + 3):
        c0 = time.process_time()
        t0 = time.perf_counter()
        tree, compact_to_full = cut.tree()
        err = cut.error(compact_to_full, step + i)
        survival = survival_probabilities(err, tc)
        t1 = time.perf_counter()
        batch = sampler.sample(tree, cut.current_lod, survival, tc.batch_size)
        t2 = time.perf_counter()
        t = {
            k: torch.from_numpy(getattr(batch, k))
            for k in ("entry", "exit", "visibility", "depth", "normal01", "albedo")
        }
        losses = step_losses(model, t, config, DEPTH_EPSILON * diag, variant.get("amp", False))
        per_sample = sum(losses.values())
        t3 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        per_sample.mean().backward()
        t4 = time.perf_counter()
        optimizer.step()
        t5 = time.perf_counter()
        cut.record(compact_to_full[batch.nodes], per_sample.detach().numpy())
        t6 = time.perf_counter()
        if i >= 3:
            cpu_seconds += time.process_time() - c0
            drawn += batch.rays_drawn
            for name, a, b in (
                ("cut", t0, t1),
                ("sample", t1, t2),
                ("forward", t2, t3),
                ("backward", t3, t4),
                ("optimizer", t4, t5),
                ("cut", t5, t6),
            ):
                phases[name] += b - a
    total = sum(phases.values())
    return {
        "ms_per_step": 1000 * total / steps,
        # CPU time of all the process's threads: what a step costs when other work shares the cores, which wall
        # time hides (on an idle machine it is about threads x the wall time of the parallel phases).
        "cpu_ms_per_step": 1000 * cpu_seconds / steps,
        "samples_per_s": tc.batch_size * steps / total,
        "phases_ms": {k: 1000 * v / steps for k, v in phases.items()},
        "rays_per_sample": drawn / (tc.batch_size * steps),
        "nodes": cut.node_count,
        "batch_size": tc.batch_size,
        "threads": torch.get_num_threads(),
    }


def plot(best: dict[str, dict], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(best)
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=120)
    left = [0.0] * len(names)
    for phase in ("sample", "forward", "backward", "optimizer", "cut"):
        widths = [best[n]["phases_ms"][phase] for n in names]
        ax.barh(names, widths, left=left, label=phase)
        left = [a + b for a, b in zip(left, widths)]
    for i, n in enumerate(names):
        ax.text(left[i] + 2, i, f"{best[n]['samples_per_s']:,.0f} samples/s", va="center", fontsize=8)
    ax.set_xlabel("ms per training step")
    ax.set_xlim(0, max(left) * 1.35)
    ax.invert_yaxis()
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=5, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("asset", nargs="?", default="medium/armadillo_100k.obj")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--steps", type=int, default=30, help="timed steps per variant and round")
    parser.add_argument("--rounds", type=int, default=2, help="variants alternate; the best round is kept")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument(
        "--baseline", metavar="REV", help="also run each variant from the worker package at this git revision"
    )
    parser.add_argument("--threads", type=int, default=0, help="threads of every phase (0: all cores)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=RESULTS / "train_throughput.json")
    args = parser.parse_args()
    root = Path(os.environ.get("NBVH_BENCH_ASSETS", Path(__file__).resolve().parents[1] / "../shared/assets"))
    asset = Path(args.asset) if Path(args.asset).exists() else root / args.asset
    if args.worker:
        if os.environ.get(TREE_ENV):
            sys.meta_path.insert(0, _WorkerTree(Path(os.environ[TREE_ENV])))
        print(json.dumps(measure(asset, args.preset, args.steps, VARIANTS[args.worker], args.threads)))
        return 0
    runs = [(name, name, None) for name in args.variants]
    scratch = tempfile.TemporaryDirectory(prefix="nbvh-baseline-")
    if args.baseline:
        tree = snapshot(args.baseline, Path(scratch.name))
        runs = [run for name in args.variants for run in ((f"{name}@{args.baseline}", name, tree), (name, name, None))]
    best: dict[str, dict] = {}
    per_round: dict[str, list[float]] = {}
    for _ in range(args.rounds):
        for label, name, tree in runs:
            env = dict(os.environ, OMP_WAIT_POLICY=VARIANTS[name]["omp"])
            if tree is not None:
                env[TREE_ENV] = str(tree)
            out = (
                subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        str(asset),
                        "--preset",
                        args.preset,
                        "--steps",
                        str(args.steps),
                        "--threads",
                        str(args.threads),
                        "--worker",
                        name,
                    ],
                    env=env,
                    check=True,
                    capture_output=True,
                    text=True,
                )
                .stdout.strip()
                .splitlines()[-1]
            )
            row = json.loads(out)
            per_round.setdefault(label, []).append(row["samples_per_s"])
            if label not in best or row["samples_per_s"] > best[label]["samples_per_s"]:
                best[label] = row
            print(f"{label}: {row['samples_per_s']:,.0f} samples/s", file=sys.stderr, flush=True)
    scratch.cleanup()
    for label, rates in per_round.items():
        best[label]["median_samples_per_s"] = statistics.median(rates)
    ref = best.get("before") or (best.get(runs[0][0]) if args.baseline else None)
    header = [
        "variant",
        "ms/step",
        "CPU ms/step",
        "sample",
        "forward",
        "backward",
        "optimizer",
        "cut",
        "samples/s",
        "samples/CPU s",
        "median samples/s",
        "vs before" if "before" in best or not args.baseline else f"vs {runs[0][0]}",
    ]
    lines = [" | ".join(header), " | ".join("---" for _ in header)]
    for name, r in best.items():
        p = r["phases_ms"]
        lines.append(
            " | ".join(
                [
                    name,
                    f"{r['ms_per_step']:.1f}",
                    f"{r['cpu_ms_per_step']:.1f}",
                    *(f"{p[k]:.1f}" for k in ("sample", "forward", "backward", "optimizer", "cut")),
                    f"{r['samples_per_s']:,.0f}",
                    f"{1000 * r['batch_size'] / r['cpu_ms_per_step']:,.0f}",
                    f"{r['median_samples_per_s']:,.0f}",
                    f"{r['samples_per_s'] / ref['samples_per_s']:.2f}x" if ref else "-",
                ]
            )
        )
    title = (
        f"{asset.name}, preset {args.preset}, {next(iter(best.values()))['nodes']} nodes, "
        f"batch {next(iter(best.values()))['batch_size']}, {os.cpu_count()} CPUs"
    )
    print(title)
    print("\n".join(lines))
    RESULTS.mkdir(parents=True, exist_ok=True)
    plot(best, title, args.out.with_suffix(".png"))
    args.out.write_text(
        json.dumps(
            {"asset": str(args.asset), "preset": args.preset, "cpus": os.cpu_count(), "variants": best}, indent=2
        )
    )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
