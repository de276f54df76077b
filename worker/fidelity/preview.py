"""One-image preview of a bundle: reference | neural | difference from a single orbit camera, rendered with the
same cameras, tracers and shading as ``eval`` (worker/fidelity/render.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from nbvh.client.query import NeuralBVH
from nbvh.worker.fidelity.metrics import linear_to_srgb
from nbvh.worker.fidelity.render import NeuralTracer, TriangleTracer, orbit_cameras, render
from nbvh.worker.oracle import EmbreeOracle


def render_comparison(
    runtime: NeuralBVH,
    oracle: EmbreeOracle,
    bounds,
    path: str | Path,
    width: int = 256,
    height: int = 192,
    up_axis: str = "Z",
) -> dict[str, float]:
    """Write reference | neural | difference as one PNG; returns the image-space hit agreement and mean absolute
    shading error. Red in the difference: shading error (x4); blue: pixels where exactly one of the two hits."""
    camera = orbit_cameras(bounds, up_axis, views=1, width=width, height=height)[0]
    ref, got = render(TriangleTracer(oracle), camera), render(NeuralTracer(runtime), camera)
    err = np.abs(ref.shaded - got.shaded).mean(axis=2)
    heat = np.stack([np.clip(err * 4, 0, 1), np.zeros_like(err), (ref.hit != got.hit).astype(np.float32)], axis=2)
    canvas = Image.new("RGB", (width * 3, height))
    for i, img in enumerate((linear_to_srgb(ref.shaded), linear_to_srgb(got.shaded), heat)):
        canvas.paste(Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)), (i * width, 0))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return {"pixel_hit_agreement": float((ref.hit == got.hit).mean()), "pixel_mean_abs_error": float(err.mean())}
