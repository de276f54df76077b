"""Side-by-side preview renders: the original through Embree and the bundle through the runtime, same camera and
the same simple shading (albedo x (ambient + directional light)), plus a map of where they disagree."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from nbvh.client.query import NeuralBVH
from nbvh.worker.oracle import EmbreeOracle

LIGHT = np.array([0.45, -0.55, 0.7]) / np.linalg.norm([0.45, -0.55, 0.7])
BACKGROUND = 0.08


def orbit_camera(bounds: tuple[np.ndarray, np.ndarray], width: int, height: int, azimuth_deg: float = 35.0,
                 elevation_deg: float = 25.0, up_axis: str = "Z", fov_deg: float = 40.0):
    """Rays of a pinhole camera that frames the bounding sphere of ``bounds``."""
    lo, hi = (np.asarray(b, np.float64) for b in bounds)
    centre, radius = (lo + hi) / 2, max(np.linalg.norm(hi - lo) / 2, 1e-9)
    up = np.array([0.0, 0.0, 1.0]) if up_axis.upper() == "Z" else np.array([0.0, 1.0, 0.0])
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    if up_axis.upper() == "Z":
        offset = np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
    else:
        offset = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    distance = radius / np.sin(np.radians(fov_deg) / 2)
    eye = centre + offset * distance
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    half = np.tan(np.radians(fov_deg) / 2)
    xs, ys = np.meshgrid(((np.arange(width) + 0.5) / width * 2 - 1) * half,
                         (1 - (np.arange(height) + 0.5) / height * 2) * half * height / width)
    dirs = forward + xs[..., None] * right + ys[..., None] * true_up
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return np.broadcast_to(eye, dirs.shape).reshape(-1, 3).copy(), dirs.reshape(-1, 3)


def shade(hit: np.ndarray, normal: np.ndarray, albedo: np.ndarray, directions: np.ndarray) -> np.ndarray:
    # Two-sided lighting: normals of open meshes may face away from the camera.
    n = np.where((np.sum(normal * directions, axis=1) > 0)[:, None], -normal, normal)
    lit = albedo * (0.25 + 0.75 * np.clip(n @ LIGHT, 0, 1))[:, None]
    return np.where(hit[:, None], lit, BACKGROUND)


def to_png(linear: np.ndarray, width: int, height: int) -> Image.Image:
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(np.clip(linear, 0, None), 1 / 2.4) - 0.055)
    return Image.fromarray((np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(height, width, 3))


def render_comparison(runtime: NeuralBVH, oracle: EmbreeOracle, bounds, path: str | Path, width: int = 256,
                      height: int = 192, up_axis: str = "Z") -> dict[str, float]:
    """Write reference | neural | difference as one PNG (linear values shown as sRGB); returns the image-space
    hit agreement and mean absolute shading error."""
    origins, dirs = orbit_camera(bounds, width, height, up_axis=up_axis)
    ref = oracle.closest_hit(origins.astype(np.float32), dirs.astype(np.float32))
    got = runtime.closest_hit(origins, dirs)
    a = shade(ref.hit, ref.normal, ref.albedo, dirs)
    b = shade(got.hit, got.normal, got.albedo, dirs)
    err = np.abs(a - b).mean(axis=1)
    # Red: shading error (x4); blue: pixels where exactly one of the two hits.
    heat = np.stack([np.clip(err * 4, 0, 1), np.zeros_like(err), (ref.hit != got.hit).astype(np.float64)], axis=1)
    canvas = Image.new("RGB", (width * 3, height))
    for i, img in enumerate((a, b, heat)):
        canvas.paste(to_png(img, width, height), (i * width, 0))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return {"pixel_hit_agreement": float((ref.hit == got.hit).mean()), "pixel_mean_abs_error": float(err.mean())}
