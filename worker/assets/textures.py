"""Image decoding: bytes or PIL image -> (H, W, 3) float32 linear RGB, row 0 = top (see scene.Texture)."""

from __future__ import annotations

import io
import warnings as _pywarnings

import numpy as np
from PIL import Image

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .limits import ImportLimits

ImageSource = bytes | Image.Image


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The standard piecewise sRGB EOTF (IEC 61966-2-1), element-wise on values in [0, 1]."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


# 8-bit images are decoded through a table: one lookup per texel instead of a pow() per texel.
_SRGB_LUT_8 = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)
_LINEAR_LUT_8 = (np.arange(256) / 255.0).astype(np.float32)


def decode_image(source: ImageSource, *, name: str, color_space: str, limits: ImportLimits) -> np.ndarray:
    """Decode an image to linear float RGB.

    ``color_space`` is "srgb" (colour textures: glTF baseColor, MTL map_Kd), "raw" (already linear) or "auto"
    (USD's rule: 8-bit images are sRGB, 16-bit and float images are linear). Alpha is dropped: the scene
    contract is RGB albedo. Raises AssetError("too_large") before decoding an oversized image and
    AssetError("unreadable") for undecodable bytes.
    """
    try:
        img = source if isinstance(source, Image.Image) else Image.open(io.BytesIO(source))
    except Image.DecompressionBombError as exc:  # PIL refuses absurd sizes before we can look at them
        raise AssetError(errors.TOO_LARGE, f"texture {name!r} is too large to decode: {exc}", source=name) from exc
    except Exception as exc:  # PIL raises several unrelated types for bad data
        raise AssetError(errors.UNREADABLE, f"texture {name!r} cannot be decoded: {exc}", source=name) from exc
    w, h = img.size
    if w * h > limits.max_texture_pixels:
        raise AssetError(
            errors.TOO_LARGE,
            f"texture {name!r} is {w}x{h} pixels, over the limit of {limits.max_texture_pixels} pixels",
            source=name,
        )
    try:
        with _pywarnings.catch_warnings():
            # Our own pixel limit replaces PIL's decompression-bomb heuristic.
            _pywarnings.simplefilter("ignore", Image.DecompressionBombWarning)
            pixels, eight_bit = _to_rgb_array(img)
    except AssetError:
        raise
    except Exception as exc:
        raise AssetError(errors.UNREADABLE, f"texture {name!r} cannot be decoded: {exc}", source=name) from exc

    srgb = color_space == "srgb" or (color_space == "auto" and eight_bit)
    if eight_bit:
        return (_SRGB_LUT_8 if srgb else _LINEAR_LUT_8)[pixels]
    out = np.clip(pixels, 0.0, None).astype(np.float32)
    return srgb_to_linear(np.clip(out, 0.0, 1.0)).astype(np.float32) if srgb else out


def _to_rgb_array(img: Image.Image) -> tuple[np.ndarray, bool]:
    """(H, W, 3) array and whether it is 8-bit (uint8 indices for the LUT) or float in [0, 1]."""
    mode = img.mode
    if mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        a = np.asarray(img, dtype=np.float32) / 65535.0
        return np.repeat(a[..., None], 3, axis=2), False
    if mode == "I":
        a = np.asarray(img, dtype=np.float64)
        scale = 65535.0 if a.max(initial=0) > 255 else 255.0  # PIL widens 16-bit PNGs to "I"
        return np.repeat((a / scale).astype(np.float32)[..., None], 3, axis=2), False
    if mode == "F":
        a = np.asarray(img, dtype=np.float32)
        return np.repeat(a[..., None], 3, axis=2), False
    if mode != "RGB":
        img = img.convert("RGB")  # palette, grey, grey+alpha, RGBA, CMYK, YCbCr ... -> 8-bit RGB
    return np.asarray(img, dtype=np.uint8), True
