"""Fidelity evaluation of a bundle against its original: renders from the same cameras (EXR + PNG previews),
the paper's metric (mean LDR FLIP of the shaded images), geometric metrics on renders and on held-out rays, the
paper's size accounting, and the quadric-decimation baseline at the same runtime bytes."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from nbvh.client.bundle import read_bundle
from nbvh.client.query import NeuralBVH
from nbvh.worker.assets import ImportOptions, TriangleScene, load_asset
from nbvh.worker.bvh import build_bvh
from nbvh.worker.engine.evaluate import compare, compare_hits, held_out_rays
from nbvh.worker.fidelity.baselines import (
    Decimated,
    decimate_to_bytes,
    downsample_textures,
    draco_bytes,
    texture_levels,
)
from nbvh.worker.fidelity.exr_io import write_exr
from nbvh.worker.fidelity.hybrid import HybridScene
from nbvh.worker.fidelity.metrics import Channels, aggregate, compare_views, error_map_png, linear_to_srgb
from nbvh.worker.fidelity.render import (
    Camera,
    NeuralTracer,
    Tracer,
    TriangleTracer,
    framed_cameras,
    framing_points,
    load_cameras,
    orbit_cameras,
    render,
)
from nbvh.worker.oracle import EmbreeOracle


@dataclass
class EvalConfig:
    """What ``nbvh-worker eval`` renders and compares."""

    views: int = 4
    """Cameras around the asset (ignored when ``cameras`` is given)."""
    width: int = 960
    """Image width in pixels. The default is half the paper's 1920x1080 in each axis (a quarter of the rays), so
    a routine ``eval`` takes seconds; ``bench/fidelity.py`` scores at the full 1920x1080."""
    height: int = 540
    """Image height in pixels."""
    framing: str = "fill"
    """"fill": each camera is placed so the asset fills ``fill`` of the frame (the paper's full-screen views);
    "orbit": the camera frames the asset's bounding sphere (the asset covers about a third of the image)."""
    fill: float = 0.95
    """Fraction of the limiting image axis the asset spans under ``framing="fill"``."""
    cameras: Path | None = None
    """JSON file of cameras (see render.load_cameras) instead of the framed ``views``."""
    baseline: bool = True
    """Also decimate the original to the bundle's runtime bytes and score it the same way."""
    held_out_rays: int = 1 << 15
    """Rays from the training distribution for the geometric metrics."""
    lod: int | None = None
    """Level of detail to render (default: finest)."""


def _json_safe(value):
    """metrics.json is strict JSON: NaN and inf (e.g. no pixel hit in both renders) become null."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _png(linear: np.ndarray) -> Image.Image:
    return Image.fromarray((linear_to_srgb(linear) * 255 + 0.5).astype(np.uint8))


def _exr_channels(prefix: str, c: Channels) -> dict[str, np.ndarray]:
    return {
        f"{prefix}.shaded": c.shaded,
        f"{prefix}.albedo": c.albedo,
        f"{prefix}.normal": c.normal,
        f"{prefix}.depth": c.depth,
        f"{prefix}.hit": c.hit.astype(np.float32),
    }


def eval_cameras(config: EvalConfig, points: np.ndarray, up_axis: str) -> list[Camera]:
    """The cameras ``config`` asks for: its JSON file, or ``views`` cameras framing ``points``."""
    if config.cameras:
        return load_cameras(config.cameras)
    if config.framing == "fill":
        return framed_cameras(points, up_axis, config.views, config.width, config.height, config.fill)
    if config.framing == "orbit":
        pts = np.asarray(points, float)
        return orbit_cameras((pts.min(axis=0), pts.max(axis=0)), up_axis, config.views, config.width, config.height)
    raise ValueError(f"unknown framing {config.framing!r}; choose 'fill' or 'orbit'")


def framing_record(config: EvalConfig, cameras: list[Camera], coverage: list[float]) -> dict:
    """What metrics.json says about the views: how they were framed, their size, how much of each the asset
    covers (fraction of the reference's pixels that hit it)."""
    return {
        "mode": "cameras_file" if config.cameras else config.framing,
        "fill": config.fill if (config.framing == "fill" and not config.cameras) else None,
        "resolutions": sorted({f"{c.width}x{c.height}" for c in cameras}),
        "views": len(cameras),
        "coverage": coverage,
        "mean_coverage": float(np.mean(coverage)) if coverage else None,
    }


def render_views(
    out: Path, cameras: list[Camera], tracers: dict[str, Tracer], diagonal: float, log: Callable[[str], None]
) -> tuple[dict[str, list], list[float]]:
    """Render every camera with every tracer ("reference" first), write EXR + PNGs; return per-view metrics and
    the fraction of each view's pixels that hit the reference."""
    per_view: dict[str, list] = {name: [] for name in tracers if name != "reference"}
    coverage: list[float] = []
    for i, cam in enumerate(cameras):
        renders = {name: render(tracer, cam) for name, tracer in tracers.items()}
        ref = renders["reference"]
        coverage.append(float(ref.hit.mean()))
        channels: dict[str, np.ndarray] = {}
        row = [_png(ref.shaded)]
        for name, c in renders.items():
            channels.update(_exr_channels(name, c))
            _png(c.shaded).save(out / f"view{i:02d}_{name}.png")
            if name == "reference":
                continue
            metrics, flip_map = compare_views(ref, c, diagonal)
            per_view[name].append(metrics)
            channels[f"{name}.flip"] = flip_map.astype(np.float32)
            error_map_png(flip_map).save(out / f"view{i:02d}_{name}_flip.png")
            row += [_png(c.shaded), error_map_png(flip_map).convert("RGB")]
            log(f"view {i}: {name} FLIP {metrics.flip:.4f}")
        write_exr(out / f"view{i:02d}.exr", channels)
        strip = Image.new("RGB", (cam.width * len(row), cam.height))
        for k, img in enumerate(row):
            strip.paste(img, (k * cam.width, 0))
        strip.save(out / f"view{i:02d}_side_by_side.png")
    return per_view, coverage


def evaluate_bundle(
    bundle_path: str | os.PathLike,
    asset_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: EvalConfig = EvalConfig(),
    asset_root: str | os.PathLike | None = None,
    log: Callable[[str], None] = lambda _m: None,
    options: ImportOptions | None = None,
) -> dict:
    """Score a bundle against its original; writes view EXRs, PNGs and metrics.json into ``out_dir``.
    ``options`` (default: the variant selections the bundle's manifest records) choose what is imported."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bundle = read_bundle(bundle_path)
    runtime = NeuralBVH(bundle)
    if options is None:  # the asset as the bundle was trained on it
        options = ImportOptions.from_manifest(bundle.manifest.source)
    imported = load_asset(asset_path, asset_root=asset_root, options=options)
    scene = imported.scene
    bvh_nodes = build_bvh(scene.positions, scene.triangles).node_count
    oracle = EmbreeOracle(scene)
    lo, hi = scene.bounds()
    diagonal = float(np.linalg.norm(hi - lo))
    cameras = eval_cameras(config, framing_points(scene.referenced_positions()), imported.report.up_axis)
    tracers: dict[str, Tracer] = {"reference": TriangleTracer(oracle), "nbvh": NeuralTracer(runtime, config.lod)}
    sizes: dict[str, float] = {
        "original_bytes": scene.in_memory_bytes(bvh_nodes),
        "bundle_bytes": bundle.file_size,
        "draco_bytes": draco_bytes(scene),
    }
    sizes["ratio"] = sizes["original_bytes"] / sizes["bundle_bytes"]
    report: dict = {
        "bundle": str(bundle_path),
        "asset": str(asset_path),
        "triangles": scene.triangle_count,
        "sizes": sizes,
        "cameras": [c.to_dict() for c in cameras],
    }
    decimated_oracle = None
    if config.baseline:
        t = time.perf_counter()
        dec, halvings, candidates = decimation_baseline(scene, bundle.file_size, cameras, oracle, diagonal)
        decimated_oracle = EmbreeOracle(dec.scene)
        tracers["decimated"] = TriangleTracer(decimated_oracle)
        report["decimation"] = {
            "triangles": dec.triangles,
            "runtime_bytes": dec.runtime_bytes,
            "target_bytes": dec.target_bytes,
            "texture_halvings": halvings,
            "texture_bytes": sum(tex.nbytes_decoded for tex in dec.scene.textures),
            "candidates": candidates,
            "seconds": time.perf_counter() - t,
        }
        log(
            f"decimated to {dec.triangles:,} triangles ({dec.runtime_bytes:,} B) for {bundle.file_size:,} B"
            + (f", textures {halvings} mip levels down" if halvings else "")
        )
    per_view, coverage = render_views(out, cameras, tracers, diagonal, log)
    report["framing"] = framing_record(config, cameras, coverage)
    report["views"] = {name: [m.to_dict() for m in views] for name, views in per_view.items()}
    report["mean"] = {name: aggregate(views).to_dict() for name, views in per_view.items()}
    # Geometric metrics on held-out rays from the training distribution.
    origins, dirs = held_out_rays((lo, hi), config.held_out_rays, 1.5, seed=int(bundle.manifest.training.seed))
    acc = compare(runtime, oracle, origins, dirs, diagonal, config.lod)
    report["held_out"] = {"nbvh": acc.__dict__}
    if decimated_oracle is not None:
        report["held_out"]["decimated"] = _held_out_triangles(decimated_oracle, oracle, origins, dirs, diagonal)
    (out / "metrics.json").write_text(json.dumps(_json_safe(report), indent=2))
    return report


SPLIT_PREVIEW_WIDTH = 320
"""Width of the renders that choose a textured baseline's split of the bytes between geometry and textures."""


def decimation_baseline(
    scene: TriangleScene, target_bytes: int, cameras: list[Camera], oracle: EmbreeOracle, diagonal: float
) -> tuple[Decimated, int, list[dict]]:
    """The decimated mesh at ``target_bytes``, with its textures as many mip levels down as renders best: a
    textured asset's bytes can go to triangles or to texels, and a studio's decimator would pick the split that
    looks best, so every level of :func:`texture_levels` is decimated to the budget and scored (mean FLIP over
    the eval cameras at :data:`SPLIT_PREVIEW_WIDTH` pixels wide); the lowest wins. Untextured: one candidate.
    Returns the winner, its level and every candidate's record."""
    levels = texture_levels(scene, target_bytes)
    if len(levels) == 1:
        dec = decimate_to_bytes(downsample_textures(scene, levels[0]), target_bytes)
        return dec, levels[0], [_candidate(levels[0], dec, None)]
    previews = [_preview_camera(c) for c in cameras]
    references = [render(TriangleTracer(oracle), c) for c in previews]
    best: tuple[float, int, Decimated] | None = None
    candidates = []
    for level in levels:
        dec = decimate_to_bytes(downsample_textures(scene, level), target_bytes)
        tracer = TriangleTracer(EmbreeOracle(dec.scene))
        flip = aggregate(
            [compare_views(ref, render(tracer, c), diagonal)[0] for ref, c in zip(references, previews)]
        ).flip
        candidates.append(_candidate(level, dec, flip))
        if dec.runtime_bytes <= target_bytes and (best is None or flip < best[0]):
            best = (flip, level, dec)
    if best is None:  # nothing fits, not even the minimum mesh: the last level's (the smallest textures)
        return dec, levels[-1], candidates
    return best[2], best[1], candidates


def _preview_camera(camera: Camera) -> Camera:
    scale = min(1.0, SPLIT_PREVIEW_WIDTH / camera.width)
    return dataclasses.replace(
        camera, width=max(1, round(camera.width * scale)), height=max(1, round(camera.height * scale))
    )


def _candidate(level: int, dec: Decimated, flip: float | None) -> dict:
    return {
        "texture_halvings": level,
        "triangles": dec.triangles,
        "runtime_bytes": dec.runtime_bytes,
        "texture_bytes": sum(t.nbytes_decoded for t in dec.scene.textures),
        "preview_flip": flip,
        "warning": dec.warning,
    }


def _held_out_triangles(test: EmbreeOracle, ref: EmbreeOracle, origins, dirs, diagonal: float) -> dict:
    o32, d32 = origins.astype(np.float32), dirs.astype(np.float32)
    return compare_hits(ref.closest_hit(o32, d32), test.closest_hit(o32, d32), diagonal).__dict__


def evaluate_scene(
    scene_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: EvalConfig = EvalConfig(),
    log: Callable[[str], None] = lambda _m: None,
) -> dict:
    """Render a hybrid scene (bundles + triangle assets, closest hit wins) against its all-triangle reference."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hybrid = HybridScene.load(scene_path)
    lo, hi = hybrid.bounds()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cameras = eval_cameras(config, corners, "Y")
    per_view, coverage = render_views(
        out,
        cameras,
        {"reference": hybrid.tracer(neural=False), "hybrid": hybrid.tracer()},
        float(np.linalg.norm(hi - lo)),
        log,
    )
    report = {
        "scene": str(scene_path),
        "memory": hybrid.memory(),
        "cameras": [c.to_dict() for c in cameras],
        "framing": framing_record(config, cameras, coverage),
        "views": {k: [m.to_dict() for m in v] for k, v in per_view.items()},
        "mean": {k: aggregate(v).to_dict() for k, v in per_view.items()},
    }
    (out / "metrics.json").write_text(json.dumps(_json_safe(report), indent=2))
    return report
