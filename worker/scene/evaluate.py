"""A scene package scored against its asset: renders of the package (bundles and kept meshes, every instance
placed) and, optionally, of one bundle trained over the flattened scene, against the flattened import's triangles
through Embree, from the same cameras; FLIP and the other view metrics, and the memory figures side by side.

    python -m nbvh.worker.scene.evaluate PACKAGE ASSET --out DIR [--asset-root DIR] [--flattened-bundle B.nbvh]
    python -m nbvh.worker.scene.evaluate PACKAGE/scene.nbvh.usda --out DIR   (the stage places; its triangles score)
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from nbvh.client.query import NeuralBVH
from nbvh.client.query.scene import ScenePackage, TriangleTracer
from nbvh.worker.assets import ImportOptions, load_asset
from nbvh.worker.fidelity.baselines import runtime_bytes
from nbvh.worker.fidelity.metrics import aggregate
from nbvh.worker.fidelity.render import Hits, NeuralTracer, Tracer, framing_points
from nbvh.worker.fidelity.render import TriangleTracer as EmbreeTracer
from nbvh.worker.fidelity.report import EvalConfig, eval_cameras, framing_record, render_views
from nbvh.worker.oracle import EmbreeOracle

from .trace import triangle_tracer
from .usd_scene import is_usd_layer, open_usd_layer


class PackageTracer:
    """A scene package as a renderer's tracer (``worker/fidelity/render.py``'s protocol)."""

    def __init__(self, package: ScenePackage, triangles: TriangleTracer) -> None:
        self.package, self.triangles = package, triangles

    def trace(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        r = self.package.closest_hit(origins, directions, triangles=self.triangles)
        return Hits(r.hit, r.t.astype(np.float64), r.normal, r.albedo)


def evaluate_package(
    package_path: str | os.PathLike,
    asset: str | os.PathLike | None,
    out_dir: str | os.PathLike,
    config: EvalConfig = EvalConfig(views=3, width=480, height=270, baseline=False),
    *,
    asset_root: str | os.PathLike | None = None,
    options: ImportOptions | None = None,
    flattened_bundle: str | os.PathLike | None = None,
    log: Callable[[str], None] = lambda _m: None,
) -> dict:
    """Render and score (see the module docstring); writes EXRs, PNGs and metrics.json into ``out_dir``.
    ``package_path`` may be the package's USD layer (or a stage composed over it): its stage then places the
    instances, and without ``asset`` its ``triangles`` representation is the reference."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if is_usd_layer(package_path):  # the stage places the instances (usd_scene.py), its triangles are the reference
        layer = open_usd_layer(package_path, asset_root=asset_root, options=options)
        package, triangles, package_memory = layer.package, layer.triangles, layer.memory()
        if asset is None:  # the stage's own triangles, imported as the layer scene was
            asset, options, asset_root = package_path, layer.options, layer.asset_root
    else:
        package = ScenePackage.open(package_path)
        triangles, b = triangle_tracer(package), package.manifest.budget
        package_memory = {
            "instanced_triangles_bytes": b.all_triangles_bytes,
            "hybrid_bytes": b.total_bytes,
            "hybrid_neural_bytes": b.neural_bytes,
            "hybrid_triangle_bytes": b.triangle_bytes,
        }
    if asset is None:
        raise ValueError(f"{package_path}: a scene package is scored against its ASSET")
    flat = load_asset(asset, asset_root=asset_root, options=options)
    tracers: dict[str, Tracer] = {
        "reference": EmbreeTracer(EmbreeOracle(flat.scene)),
        "hybrid": PackageTracer(package, triangles),
    }
    if flattened_bundle:
        tracers["flattened_bundle"] = NeuralTracer(NeuralBVH.open(flattened_bundle))
    lo, hi = flat.scene.bounds()
    cameras = eval_cameras(config, framing_points(flat.scene.referenced_positions()), flat.report.up_axis)
    per_view, coverage = render_views(out, cameras, tracers, float(np.linalg.norm(hi - lo)), log)
    memory = {"flattened_triangles_bytes": runtime_bytes(flat.scene), **package_memory}
    if flattened_bundle:
        memory["flattened_bundle_bytes"] = Path(flattened_bundle).stat().st_size
    report = {
        "package": str(package_path),
        "asset": str(asset),
        "prototypes": len(package.manifest.prototypes),
        "instances": package.instance_count,
        "memory": memory,
        "train_seconds": sum(p.train_seconds for p in package.manifest.prototypes),
        "framing": framing_record(config, cameras, coverage),
        "views": {k: [m.to_dict() for m in v] for k, v in per_view.items()},
        "mean": {k: aggregate(v).to_dict() for k, v in per_view.items()},
    }
    (out / "metrics.json").write_text(json.dumps(report, indent=2, default=float))
    return report


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nbvh.worker.scene.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("package", type=Path)
    p.add_argument("asset", type=Path, nargs="?", help="the asset (optional when PACKAGE is a USD layer)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--asset-root", type=Path)
    p.add_argument("--flattened-bundle", type=Path, help="also score one bundle trained over the flattened asset")
    p.add_argument("--views", type=int, default=3)
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=270)
    args = p.parse_args(argv)
    config = EvalConfig(views=args.views, width=args.width, height=args.height, baseline=False)
    report = evaluate_package(
        args.package,
        args.asset,
        args.out,
        config,
        asset_root=args.asset_root,
        flattened_bundle=args.flattened_bundle,
        log=print,
    )
    print(json.dumps({"memory": report["memory"], "mean_flip": {k: v["flip"] for k, v in report["mean"].items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
