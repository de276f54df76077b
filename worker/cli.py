"""``nbvh-worker``: the engine's command line (compress an asset, write the sample asset, run the demo)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from nbvh.client.api.upload import make_spec
from nbvh.client.bundle import BundleError
from nbvh.client.command_line import CommandLine
from nbvh.client.import_report_view import report_rows
from nbvh.client.spec_flags import add_import_flags, add_knob_flags, import_values, knob_values
from nbvh.proto.nbvh.v1 import scene_pb2 as scene_pb
from nbvh.worker import settings
from nbvh.worker.assets import AssetError, ImportedAsset, ImportOptions
from nbvh.worker.assets.instancing import InstancedAsset
from nbvh.worker.engine.config import CompressConfig, TrainConfig
from nbvh.worker.engine.pipeline import CompressResult, compress_asset
from nbvh.worker.engine.trainer import TrainProgress
from nbvh.worker.jobs.spec import spec_to_config, spec_to_import_options
from nbvh.worker.jobs.worker_settings import ENV_PREFIX as WORKER_ENV_PREFIX
from nbvh.worker.jobs.worker_settings import WorkerSettings
from nbvh.worker.scene.job import SCENE_MODES, SceneResult
from nbvh.worker.settings import field_docs

console = Console(stderr=True)


def add_compress_options(p: argparse.ArgumentParser) -> None:
    # The job knobs, as `nbvh submit` takes them (declared once, in service.proto); ranges are checked here as
    # the service checks them. --device is the engine's own: an exact torch device ("cuda:1"), where a job's
    # spec says only cpu or gpu.
    add_knob_flags(p, check_ranges=True, skip=("device",))
    add_import_flags(p)
    train = field_docs(TrainConfig)
    p.add_argument("--device", dest="torch_device", help=train["device"])
    p.add_argument("--threads", type=int, help=train["threads"])
    p.add_argument("--json", type=Path, help="also write the summary as JSON to this file")
    p.add_argument(
        "--asset-root",
        type=Path,
        help="folder the asset's references must stay inside (default: the entry file's folder)",
    )


def config_from_args(args: argparse.Namespace) -> CompressConfig:
    """The preset, then the knobs given, exactly as a service job with the same spec would train."""
    config = spec_to_config(make_spec(**knob_values(args)), threads=args.threads or 0)
    if args.torch_device:
        config.train.device = args.torch_device
    return config


def import_options_from_args(args: argparse.Namespace) -> ImportOptions:
    """What the import reads (variants, subdivision), exactly as a service job with the same spec would read it."""
    return spec_to_import_options(make_spec(**import_values(args)))


def run_compress(
    asset: Path,
    out: Path,
    config: CompressConfig,
    quiet: bool = False,
    asset_root: Path | None = None,
    options: ImportOptions | None = None,
    imported: ImportedAsset | None = None,
) -> CompressResult:
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, console=console, disable=quiet, transient=False) as bar:
        task = bar.add_task("import", total=config.train.steps, info="")

        def on_stage(name: str) -> None:
            bar.update(task, description=name)

        def on_progress(p: TrainProgress) -> None:
            loss = sum(p.losses.values())
            bar.update(task, completed=p.step, info=f"loss {loss:.4f}  nodes {p.nodes}  lod {p.lod}")

        return compress_asset(asset, out, config, on_progress, on_stage, asset_root, options, imported)


def run_compress_scene(
    asset: Path, out: Path, config: CompressConfig, instanced: InstancedAsset, quiet: bool = False, **kwargs
) -> SceneResult:
    """A scene job with two bars: the prototypes, and the training of the current one."""
    from nbvh.worker.scene.job import compress_scene

    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
    ]
    with Progress(*columns, console=console, disable=quiet, transient=False) as bar:
        protos = bar.add_task("prototypes", total=len(instanced.prototypes), info="")
        steps = bar.add_task("import", total=config.train.steps, info="")

        def on_prototype(k: int, total: int, name: str, neural: bool) -> None:
            bar.update(protos, completed=k, info=f"{name} ({'bundle' if neural else 'kept as triangles'})")
            bar.reset(steps, total=config.train.steps if neural else 1, description="training" if neural else "mesh")

        def on_progress(p: TrainProgress) -> None:
            loss = sum(p.losses.values())
            bar.update(steps, completed=p.step, info=f"loss {loss:.4f}  nodes {p.nodes}  lod {p.lod}")

        result = compress_scene(
            asset,
            out,
            config,
            instanced=instanced,
            progress=on_progress,
            stage=lambda name: bar.update(steps, description=name),
            on_prototype=on_prototype,
            **kwargs,
        )
        bar.update(protos, completed=len(instanced.prototypes), info="")
        return result


def print_scene_summary(result: SceneResult) -> None:
    m = result.manifest
    b = m.budget
    table = Table(title=f"nbvh scene: {result.import_report.source}")
    for column in ("prototype", "as", "instances", "triangles", "bytes", "mesh bytes", "FLIP", "train s"):
        table.add_column(column)
    for p in m.prototypes:
        neural = p.representation == scene_pb.PROTOTYPE_REPRESENTATION_NEURAL
        table.add_row(
            p.name,
            "bundle" if neural else "triangles",
            f"{p.instance_count:,}",
            f"{p.triangles:,}",
            f"{p.memory_bytes:,}",
            f"{p.mesh_bytes:,}",
            f"{p.quality.flip:.4f}" if neural and p.HasField("quality") else "",
            f"{p.train_seconds:.1f}" if neural else "",
        )
    Console().print(table)
    mb = 1e6
    Console().print(
        f"package {result.package}: {len(m.prototypes)} prototypes, {len(m.instances):,} instances; "
        f"{b.total_bytes / mb:.3f} MB (bundles {b.neural_bytes / mb:.3f} + kept meshes {b.triangle_bytes / mb:.3f})"
        + (f" of --max-bytes {b.max_bytes / mb:.3f}" if b.max_bytes else "")
        + f"; all triangles {b.all_triangles_bytes / mb:.3f} MB, flattened {b.flattened_triangle_bytes / mb:.3f} MB"
    )


def print_summary(result: CompressResult) -> None:
    table = Table(title=f"nbvh: {result.import_report.source}", show_header=False)
    mb = 1e6
    rows = [
        ("triangles", f"{result.triangles:,}"),
        ("original (in memory)", f"{result.original_bytes / mb:.3f} MB"),
        ("bundle", f"{result.bundle_bytes / mb:.3f} MB  ({result.bundle_path})"),
        ("compression", f"{result.ratio:.1f}x"),
        ("cut nodes / full BVH nodes", f"{result.cut_nodes:,} / {result.full_bvh_nodes:,}"),
    ]
    rows += [(f"time {k}", f"{v:.1f} s") for k, v in result.timings.items()]
    if result.quality is not None:
        q = result.quality
        rows.append(
            (
                "validation renders",
                f"FLIP {q.flip:.4f}, hit mismatch {q.hit_mismatch:.2%}, normal err "
                f"{q.normal_error_deg:.1f} deg ({q.views} views {q.width}x{q.height}); "
                f"stopped by {q.stopped_by}" + (f"; {q.budget}" if q.budget else ""),
            )
        )
    for a in result.accuracy:
        rows.append(
            (
                f"held-out LoD {a.lod}",
                f"hit agreement {a.hit_agreement:.2%}, depth err "
                f"{a.depth_error_rel_diag:.4f} diag, normal err {a.normal_error_deg:.1f} deg, "
                f"albedo MAE {a.albedo_mae:.3f} ({a.rays} rays)",
            )
        )
    for w in result.import_report.warnings:
        rows.append(("import warning", w))
    for k, v in rows:
        table.add_row(k, v)
    Console().print(table)


def cmd_compress(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    options = import_options_from_args(args)
    imported = None
    if args.scene_mode != "flatten":  # the instancing decides (auto) or is needed (per-prototype)
        from nbvh.worker.assets.instancing import load_instanced
        from nbvh.worker.scene.job import choose_mode

        instanced = load_instanced(args.asset, asset_root=args.asset_root, options=options)
        mode, why = choose_mode(args.scene_mode, instanced, args.output)
        if not args.quiet:
            console.print(f"scene mode {mode}: {why}")
        if mode == "per-prototype":
            scene = run_compress_scene(
                args.asset, args.output, config, instanced, args.quiet, asset_root=args.asset_root, options=options
            )
            print_scene_summary(scene)
            if args.json:
                args.json.write_text(json.dumps(scene.summary(), indent=2))
            return 0
        imported = instanced.flatten()  # not imported twice
    result = run_compress(args.asset, args.output, config, args.quiet, args.asset_root, options, imported)
    print_summary(result)
    if args.json:
        args.json.write_text(json.dumps(result.summary(), indent=2))
    return 0


def cmd_inspect_asset(args: argparse.Namespace) -> int:
    """The import report of an asset, without training: what a job would train on, and every warning."""
    from nbvh.worker.assets import load_asset

    asset = load_asset(args.asset, asset_root=args.asset_root, options=import_options_from_args(args))
    if args.json:
        print(json.dumps(asset.summary()))
        return 0
    table = Table(title=f"nbvh: {asset.report.source}", show_header=False)
    for label, text in report_rows(asset.summary()):  # the same rows as `nbvh submit --dry-run`
        table.add_row(label, text)
    Console().print(table)
    return 0


def cmd_sample_asset(args: argparse.Namespace) -> int:
    from nbvh.worker.sample_asset import write_sample_asset

    files = write_sample_asset(args.folder)
    Console().print(f"wrote {files.glb}, {files.usd} and {files.texture}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job on the embedded default: sample asset -> bundle -> ray queries -> summary."""
    from nbvh.client.query import NeuralBVH
    from nbvh.worker.assets import load_asset
    from nbvh.worker.fidelity.preview import render_comparison
    from nbvh.worker.oracle import EmbreeOracle
    from nbvh.worker.sample_asset import write_sample_asset

    out = Path(args.out)
    files = write_sample_asset(out / "sample")
    asset = files.usd if args.usd else files.glb
    config = config_from_args(args)
    bundle = out / "sample_scene.nbvh"
    result = run_compress(asset, bundle, config, args.quiet, options=import_options_from_args(args))
    print_summary(result)
    # Query the bundle as a renderer would: camera rays through the Python runtime, next to Embree's answer.
    scene = load_asset(asset).scene
    png = out / "sample_scene_preview.png"
    pixels = render_comparison(
        NeuralBVH.open(bundle), EmbreeOracle(scene), scene.bounds(), png, up_axis=result.import_report.up_axis
    )
    Console().print(
        f"camera rays: {pixels['pixel_hit_agreement']:.2%} of pixels agree with Embree on hit/miss, "
        f"mean shading error {pixels['pixel_mean_abs_error']:.4f}; "
        f"reference | neural | error written to {png}"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    """Renders and metrics of a bundle against its original (or of a hybrid scene against all-triangles)."""
    from nbvh.worker.fidelity.report import EvalConfig, evaluate_bundle, evaluate_scene

    config = EvalConfig(
        views=args.views,
        width=args.width,
        height=args.height,
        framing=args.framing,
        fill=args.fill,
        cameras=args.cameras,
        baseline=not args.no_baseline,
        lod=args.lod,
    )
    log = (lambda m: None) if args.quiet else (lambda m: console.print(m))
    if args.scene and is_scene_package(args.scene):
        return eval_scene_package(args, config, log)
    if args.scene:
        if args.bundle or args.asset:
            raise ValueError("give either --scene SCENE.json or BUNDLE ASSET, not both")
        report = evaluate_scene(args.scene, args.out, config, log)
        memory = report["memory"]
        table = Table(title=f"hybrid scene {args.scene}", show_header=False)
        table.add_row("mean FLIP (hybrid vs all triangles)", f"{report['mean']['hybrid']['flip']:.4f}")
        for key in ("neural_bytes", "classical_bytes", "total_bytes", "all_triangles_bytes"):
            table.add_row(key.replace("_", " "), f"{memory[key] / 1e6:.3f} MB")
    else:
        if not (args.bundle and args.asset):
            raise ValueError("eval needs BUNDLE and ASSET (or --scene SCENE.json)")
        chosen = args.variants or args.subdivision or args.subdivision_tolerance
        options = import_options_from_args(args) if chosen else None  # None: as the bundle's manifest says
        report = evaluate_bundle(args.bundle, args.asset, args.out, config, args.asset_root, log, options)
        table = Table(title=f"{args.bundle} vs {args.asset}")
        table.add_column("")
        columns = list(report["mean"])
        for name in columns:
            table.add_column(name)
        for metric in ("flip", "hit_mismatch", "depth_error_rel_diag", "normal_error_deg", "albedo_psnr_db"):
            table.add_row(metric, *[f"{report['mean'][n][metric]:.4f}" for n in columns])
        sizes = report["sizes"]
        table.add_row(
            "runtime MB",
            f"{sizes['bundle_bytes'] / 1e6:.3f}",
            *([f"{report['decimation']['runtime_bytes'] / 1e6:.3f}"] if "decimation" in report else []),
        )
        table.add_row("original MB / ratio", f"{sizes['original_bytes'] / 1e6:.3f} / {sizes['ratio']:.1f}x")
        table.add_row("Draco on disk MB", f"{sizes['draco_bytes'] / 1e6:.3f}")
    Console().print(table)
    Console().print(f"renders, EXRs and metrics.json in {args.out}")
    return 0


def is_scene_package(path: Path) -> bool:
    """A scene package (a folder or .zip holding scene.nbvh.json, from ``compress --scene-mode per-prototype``) or
    its USD layer (``scene.nbvh.usda``, or a stage composed over it), as opposed to the older hybrid-scene JSON
    that ``eval --scene`` also reads."""
    return path.is_dir() or path.suffix.lower() in {".zip", ".usd", ".usda", ".usdc"}


def eval_scene_package(args: argparse.Namespace, config: Any, log: Callable[[str], None]) -> int:
    """``eval --scene PACKAGE ASSET``: the package's every instance against the flattened asset's triangles."""
    from nbvh.worker.scene.evaluate import evaluate_package

    asset = args.asset or args.bundle  # the one positional lands in the first slot
    layer = args.scene.suffix.lower() in {".usd", ".usda", ".usdc"}  # its own triangles variant is the reference
    if (asset is None and not layer) or (args.asset and args.bundle):
        raise ValueError("eval --scene PACKAGE needs the package's ASSET (one positional argument)")
    options = import_options_from_args(args) if (args.variants or args.subdivision) else None
    report = evaluate_package(
        args.scene,
        asset,
        args.out,
        replace(config, baseline=False),
        asset_root=args.asset_root,
        options=options,
        log=log,
    )
    memory, mean = report["memory"], report["mean"]
    table = Table(title=f"scene package {args.scene} vs {asset or 'its triangles'}", show_header=False)
    table.add_row("prototypes / instances", f"{report['prototypes']} / {report['instances']}")
    table.add_row("mean FLIP (package vs triangles)", f"{mean['hybrid']['flip']:.4f}")
    for key, value in memory.items():
        table.add_row(key.replace("_", " "), f"{value / 1e6:.3f} MB")
    Console().print(table)
    Console().print(f"renders, EXRs and metrics.json in {args.out}")
    return 0


def cmd_run_job(args: argparse.Namespace) -> int:
    from nbvh.worker.jobs.runner import main as run_job_main

    return run_job_main(args.job_dir, args.events_fd)


def cmd_serve(args: argparse.Namespace) -> int:
    from nbvh.worker.jobs.celery_app import serve

    serve(WorkerSettings.from_env(**settings.flag_values(args, WorkerSettings)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = CommandLine(prog="nbvh-worker", description="nbvh engine: compress assets into N-BVH bundles")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("compress", help="train an N-BVH bundle from a USD/glTF/OBJ/PLY/STL asset")
    p.add_argument("asset", type=Path)
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        required=True,
        help="bundle to write (.nbvh); for a scene package (--scene-mode per-prototype) a folder or a .zip",
    )
    p.add_argument(
        "--scene-mode",
        choices=SCENE_MODES,
        default="auto",
        help="per-prototype: one bundle per repeated object (or its triangles kept where a bundle would not be "
        "smaller), written as a scene package; flatten: one bundle over every triangle; auto (default): "
        "per-prototype when -o is a .zip or a folder, or the asset's instancing repeats triangles and -o is not a "
        ".nbvh file; else flatten (docs/engine.md, Scenes)",
    )
    add_compress_options(p)
    p.set_defaults(func=cmd_compress)
    p = sub.add_parser("eval", help="render a bundle and its original from the same cameras and score it")
    p.add_argument("bundle", type=Path, nargs="?")
    p.add_argument("asset", type=Path, nargs="?")
    p.add_argument(
        "--scene",
        type=Path,
        help="a scene package (folder or .zip from compress --scene-mode per-prototype; give its ASSET too), its USD "
        "layer scene.nbvh.usda or a stage over it (the stage places the instances; ASSET optional: its triangles "
        "variant is the reference), or a hybrid scene JSON (bundles + triangle assets) instead of BUNDLE ASSET",
    )
    p.add_argument("--out", type=Path, required=True, help="folder for EXRs, PNGs and metrics.json")
    p.add_argument("--cameras", type=Path, help="JSON list of cameras (default: --views cameras framing the asset)")
    from nbvh.worker.fidelity.report import EvalConfig  # the renderer's imports only when the CLI is built

    eval_docs = field_docs(EvalConfig)
    p.add_argument("--views", type=int, default=EvalConfig.views, help=eval_docs["views"])
    p.add_argument("--width", type=int, default=EvalConfig.width, help=eval_docs["width"])
    p.add_argument("--height", type=int, default=EvalConfig.height, help=eval_docs["height"])
    p.add_argument("--framing", choices=["fill", "orbit"], default=EvalConfig.framing, help=eval_docs["framing"])
    p.add_argument("--fill", type=float, default=EvalConfig.fill, help=eval_docs["fill"])
    p.add_argument("--lod", type=int, help="level of detail (default finest)")
    p.add_argument("--no-baseline", action="store_true", help="skip the decimation baseline")
    p.add_argument("--asset-root", type=Path, help="folder the asset's references must stay inside")
    add_import_flags(p)  # given none, the asset is read as the bundle's manifest says it was trained on
    p.set_defaults(func=cmd_eval)
    p = sub.add_parser("inspect-asset", help="import an asset and print its report (counts, units, warnings)")
    p.add_argument("asset", type=Path)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--asset-root", type=Path, help="folder the asset's references must stay inside")
    add_import_flags(p)
    p.set_defaults(func=cmd_inspect_asset)
    p = sub.add_parser("sample-asset", help="write the project's sample scene (GLB + USD + texture)")
    p.add_argument("folder", type=Path)
    p.set_defaults(func=cmd_sample_asset)
    p = sub.add_parser("demo", help="main job: sample asset -> bundle -> queries -> summary")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--usd", action="store_true", help="compress the USD version of the sample instead of the GLB")
    add_compress_options(p)
    p.set_defaults(func=cmd_demo)
    p = sub.add_parser("run-job", help="run one service job (started by the server's dispatcher, one per process)")
    p.add_argument("job_dir", type=Path, help="folder holding job.json; results go to its out/")
    p.add_argument("--events-fd", type=int, required=True, help="file descriptor for JSON-line job events")
    p.set_defaults(func=cmd_run_job)
    p = sub.add_parser("serve", help="distributed worker: consume jobs from the service's queues (Celery/Redis)")
    settings.add_flags(p, WorkerSettings, WORKER_ENV_PREFIX)
    p.set_defaults(func=cmd_serve)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (AssetError, BundleError, ValueError) as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
