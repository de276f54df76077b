"""Vectorised bilinear texture lookup in linear space (numpy only).

Conventions follow :class:`nbvh.worker.assets.scene.Texture`: pixels are (H, W, 3) float32 LINEAR RGB with
row 0 at the top of the image, and a texture coordinate (u, v) (glTF convention, v up) samples the continuous
pixel position ``x = u * W - 0.5``, ``y = (1 - v) * H - 0.5``, so texel centres sit at half-integers of uv*size
and a coordinate exactly at a texel centre returns that texel unchanged.

Filtering is bilinear between the four surrounding texels (no mipmapping: the oracle answers point queries).
Neighbour indices outside the image are resolved by the wrap mode:

* ``"repeat"``: indices taken modulo the size (the texture tiles; u = 1.25 samples like u = 0.25),
* ``"clamp"``: indices clipped to the edge (clamp-to-edge: outside [0, 1] the edge texels extend),
* ``"mirror"``: mirrored repeat (glTF MIRRORED_REPEAT), accepted for importers that keep it.

Non-finite coordinates are sampled as (0, 0) rather than raising.
"""

from __future__ import annotations

import numpy as np

WRAP_MODES = ("repeat", "clamp", "mirror")


def as_rgb_texels(pixels: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 view/copy of a texture's pixels (grey and RGBA inputs are accepted defensively)."""
    p = np.asarray(pixels)
    if p.ndim == 2:
        p = np.repeat(p[:, :, None], 3, axis=2)
    elif p.ndim == 3 and p.shape[2] == 1:
        p = np.repeat(p, 3, axis=2)
    elif p.ndim == 3 and p.shape[2] >= 3:
        p = p[:, :, :3]
    else:
        raise ValueError(f"texture pixels must be (H, W, 3), got {p.shape}")
    if p.shape[0] == 0 or p.shape[1] == 0:
        raise ValueError("texture has no pixels")
    return np.ascontiguousarray(p, dtype=np.float32)


def _wrap_index(i: np.ndarray, size: int, wrap: str) -> np.ndarray:
    if wrap == "repeat":
        return np.mod(i, size)
    if wrap == "clamp":
        return np.clip(i, 0, size - 1)
    if wrap == "mirror":
        m = np.mod(i, 2 * size)
        return np.where(m >= size, 2 * size - 1 - m, m)
    raise ValueError(f"unknown wrap mode {wrap!r}; expected one of {WRAP_MODES}")


def sample_bilinear(pixels: np.ndarray, uv: np.ndarray, wrap: str = "repeat") -> np.ndarray:
    """Bilinearly sample ``pixels`` at texture coordinates ``uv``.

    Args:
        pixels: (H, W, 3) float linear RGB, row 0 = top.
        uv: (N, 2) texture coordinates (v up).
        wrap: "repeat", "clamp" or "mirror".

    Returns:
        (N, 3) float32 linear RGB.
    """
    px = as_rgb_texels(pixels)
    h, w = px.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    n = uv.shape[0]
    if n == 0:
        return np.zeros((0, 3), np.float32)
    if wrap not in WRAP_MODES:
        raise ValueError(f"unknown wrap mode {wrap!r}; expected one of {WRAP_MODES}")
    uv = np.where(np.isfinite(uv), uv, 0.0)
    if wrap in ("repeat", "mirror"):
        # Reduce huge coordinates first so floor() stays exact; the period of mirror is 2.
        period = 1.0 if wrap == "repeat" else 2.0
        uv = np.mod(uv, period)
    else:
        # Clamp-to-edge: anything beyond [0, 1] reads the edge texels; clipping keeps the int cast in range.
        uv = np.clip(uv, -1.0, 2.0)
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0f = np.floor(x)
    y0f = np.floor(y)
    fx = (x - x0f).astype(np.float32)[:, None]
    fy = (y - y0f).astype(np.float32)[:, None]
    x0 = x0f.astype(np.int64)
    y0 = y0f.astype(np.int64)
    xa = _wrap_index(x0, w, wrap)
    xb = _wrap_index(x0 + 1, w, wrap)
    ya = _wrap_index(y0, h, wrap)
    yb = _wrap_index(y0 + 1, h, wrap)
    c00 = px[ya, xa]
    c01 = px[ya, xb]
    c10 = px[yb, xa]
    c11 = px[yb, xb]
    top = c00 + (c01 - c00) * fx
    bottom = c10 + (c11 - c10) * fx
    return (top + (bottom - top) * fy).astype(np.float32, copy=False)
