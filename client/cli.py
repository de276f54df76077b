"""``nbvh``: the SDK's command line (inspect a bundle, query it with rays, submit and follow jobs)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from google.protobuf import json_format
from rich.console import Console
from rich.table import Table

from nbvh.client.api.errors import ApiError
from nbvh.client.bundle import BundleError, read_bundle
from nbvh.client.bundle import format as fmt
from nbvh.client.command_line import CommandLine
from nbvh.client.jobs_cli import add_commands as add_job_commands

HIT_DTYPE = np.dtype([("hit", "?"), ("t", "<f4"), ("normal", "<f4", 3), ("albedo", "<f4", 3)])
"""Record of ``nbvh query``'s output .npy (one per input ray)."""


def cmd_inspect(args: argparse.Namespace) -> int:
    bundle = read_bundle(args.bundle)
    manifest = json_format.MessageToDict(bundle.manifest, preserving_proto_field_name=True)
    if args.json:
        print(json.dumps({"manifest": manifest, "sections": bundle.sections}, indent=2))
        return 0
    console = Console()
    m = bundle.model
    table = Table(title=f"{args.bundle} ({bundle.file_size:,} bytes): all checks passed", show_header=False)
    src = bundle.manifest.source
    table.add_row(
        "format", f"{bundle.manifest.format_major}.{bundle.manifest.format_minor} ({bundle.manifest.producer})"
    )
    table.add_row("source", f"{src.name} ({src.format}, {src.triangles:,} triangles, sha256 {src.sha256[:12]}...)")
    if src.in_memory_bytes:
        table.add_row(
            "compression",
            f"{src.in_memory_bytes / bundle.file_size:.1f}x ({src.in_memory_bytes:,} B original in memory)",
        )
    table.add_row(
        "hash grid",
        f"{m.levels} levels x {m.features_per_level} features, table 2^{m.log2_table_size}, "
        f"base {m.base_resolution}, scale {m.per_level_scale:g}, "
        f"{fmt.DTYPE_NAMES[m.grid_dtype]}",
    )
    table.add_row(
        "MLP",
        f"{m.input_width} -> {m.mlp_hidden_layers} x {m.mlp_width} -> {m.output_count}, "
        f"{m.points_per_segment} points per segment, {fmt.DTYPE_NAMES[m.mlp_dtype]}",
    )
    table.add_row(
        "normals",
        f"point MLP {m.levels * m.features_per_level} -> {m.point_normal_layers} x "
        f"{m.point_normal_width} -> 3 at the hit point"
        if m.point_normals
        else "the chord network's normal head",
    )
    table.add_row(
        "cut",
        f"{m.node_count:,} nodes, {m.lod_count} LoD(s): "
        + ", ".join(f"LoD {c.lod}: {c.node_count} nodes / {c.leaf_count} leaves" for c in bundle.manifest.lods),
    )
    for tag, size in bundle.sections.items():
        table.add_row(f"section {tag}", f"{size:,} B")
    t = bundle.manifest.training
    table.add_row("training", f"{t.steps} steps x {t.batch_size} on {t.device}, {t.seconds:.1f} s, preset {t.preset}")
    if bundle.manifest.HasField("quality"):
        q = bundle.manifest.quality
        table.add_row(
            "quality",
            f"FLIP {q.flip:.4f} (mean LDR-FLIP, {q.views} validation views {q.width}x{q.height}), "
            f"hit mismatch {q.hit_mismatch:.2%}, depth err {q.depth_error_rel_diag:.4f} diag, "
            f"normal err {q.normal_error_deg:.1f} deg, albedo PSNR {q.albedo_psnr_db:.1f} dB",
        )
        limits = [f"stopped by {q.stopped_by}"]
        if q.target_flip:
            limits.append(f"target FLIP {q.target_flip:g}")
        if q.max_bytes:
            limits.append(f"max bytes {q.max_bytes:,}" + (f" ({q.budget})" if q.budget else ""))
        table.add_row("limits", ", ".join(limits))
    for a in bundle.manifest.accuracy:
        table.add_row(
            f"accuracy LoD {a.lod}",
            f"hit agreement {a.hit_agreement:.2%}, depth err "
            f"{a.depth_error_rel_diag:.4f} diag, normal err "
            f"{a.normal_error_deg:.1f} deg ({a.rays} held-out rays)",
        )
    console.print(table)
    return 0


def load_rays(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(N, 6) origin+direction, or (N, 8) with tmin, tmax."""
    rays = np.load(path, allow_pickle=False)
    if rays.ndim != 2 or rays.shape[1] not in (6, 8):
        raise ValueError(f"{path}: rays must be an (N, 6) or (N, 8) array, got {rays.shape}")
    rays = rays.astype(np.float64)
    tmin = rays[:, 6] if rays.shape[1] == 8 else np.zeros(len(rays))
    tmax = rays[:, 7] if rays.shape[1] == 8 else np.full(len(rays), np.inf)
    return rays[:, :3], rays[:, 3:6], tmin, tmax


def cmd_query(args: argparse.Namespace) -> int:
    from nbvh.client.query import NeuralBVH

    runtime = NeuralBVH.open(args.bundle, threads=args.threads, backend=args.backend)
    o, d, tmin, tmax = load_rays(args.rays)
    out = np.zeros(len(o), HIT_DTYPE)
    if args.any_hit:
        out["hit"] = runtime.occluded(o, d, tmin, tmax, lod=args.lod)
    else:
        r = runtime.closest_hit(o, d, tmin, tmax, lod=args.lod)
        out["hit"], out["t"], out["normal"], out["albedo"] = r.hit, r.t, r.normal, r.albedo
    np.save(args.output, out)
    Console(stderr=True).print(f"{len(o)} rays, {out['hit'].mean():.1%} hit ({runtime.backend}) -> {args.output}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = CommandLine(
        prog="nbvh", description="nbvh SDK: inspect and query N-BVH bundles; submit assets to the compression service"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("inspect", help="validate a bundle and print its manifest, sections and quality")
    p.add_argument("bundle", type=Path)
    p.add_argument("--json", action="store_true", help="print the manifest and section sizes as JSON")
    p.set_defaults(func=cmd_inspect)
    p = sub.add_parser("query", help="trace rays (.npy, (N,6) or (N,8)) and write hits (.npy records)")
    p.add_argument("bundle", type=Path)
    p.add_argument("--rays", type=Path, required=True, help="origin xyz, direction xyz [, tmin, tmax] per row")
    p.add_argument("-o", "--output", type=Path, required=True, help="hits .npy (fields hit, t, normal, albedo)")
    p.add_argument("--lod", type=int, default=None, help="level of detail (0 = coarsest; default finest)")
    p.add_argument("--any-hit", action="store_true", help="occlusion only (shadow rays)")
    p.add_argument("--threads", type=int, default=0, help="query threads (0 = all cores)")
    p.add_argument(
        "--backend",
        choices=["auto", "native", "onnxruntime"],
        default="auto",
        help="native C++ runtime (fast path, used when built) or the onnxruntime reference path",
    )
    p.set_defaults(func=cmd_query)
    add_job_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (BundleError, ApiError, ValueError, OSError) as exc:
        Console(stderr=True).print(f"[red]error:[/red] {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
