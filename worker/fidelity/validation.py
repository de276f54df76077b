"""The trainer's own validation renders: a few frame-filling views of the original (Embree) and of the bundle
(runtime), scored with the paper's metric. Used for ``--target-flip`` and for the quality report in every manifest."""

from __future__ import annotations

import numpy as np

from nbvh.client.query import NeuralBVH
from nbvh.proto.manifest import Quality
from nbvh.worker.engine.config import TargetConfig
from nbvh.worker.fidelity.metrics import ViewMetrics, aggregate, compare_views
from nbvh.worker.fidelity.render import NeuralTracer, TriangleTracer, framed_cameras, render
from nbvh.worker.oracle import EmbreeOracle


class ValidationRenders:
    """Reference renders are made once; each check renders only the bundle."""

    def __init__(self, oracle: EmbreeOracle, points: np.ndarray, up_axis: str, targets: TargetConfig) -> None:
        """``points``: the asset's vertices (or a subset) the views are framed on."""
        self.diagonal = float(np.linalg.norm(np.ptp(points, axis=0)))
        # Frame-filling like `eval`, but from other directions so validation views are not the reported views.
        self.cameras = framed_cameras(
            points,
            up_axis,
            targets.validation_views,
            targets.validation_width,
            targets.validation_height,
            elevation_deg=35.0,
            azimuth0_deg=75.0,
        )
        self.references = [render(TriangleTracer(oracle), cam) for cam in self.cameras]
        self.targets = targets

    def score(self, runtime: NeuralBVH) -> ViewMetrics:
        tracer = NeuralTracer(runtime)
        views = [
            compare_views(ref, render(tracer, cam), self.diagonal)[0] for ref, cam in zip(self.references, self.cameras)
        ]
        return aggregate(views)

    def quality(self, metrics: ViewMetrics, stopped_by: str, budget: str = "") -> Quality:
        return Quality(
            flip=metrics.flip,
            hit_mismatch=metrics.hit_mismatch,
            depth_error_rel_diag=_finite(metrics.depth_error_rel_diag),
            normal_error_deg=_finite(metrics.normal_error_deg),
            albedo_psnr_db=_finite(metrics.albedo_psnr_db),
            views=len(self.cameras),
            width=self.targets.validation_width,
            height=self.targets.validation_height,
            stopped_by=stopped_by,
            target_flip=self.targets.target_flip,
            max_bytes=self.targets.max_bytes,
            budget=budget,
        )


def _finite(x: float) -> float:
    return float(x) if np.isfinite(x) else -1.0
