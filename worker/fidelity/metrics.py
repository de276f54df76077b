"""Image-space fidelity metrics between a reference render (the original asset) and a test render (a bundle).

One render of one view is a :class:`Channels` bundle of per-pixel buffers (hit mask, ray distance, shading normal,
albedo, shaded colour). :func:`compare_views` scores a test view against its reference; :func:`aggregate` pools the
per-view scores of one tracer over all views.

Metrics (all per view, see :class:`ViewMetrics`):

* ``flip`` -- mean LDR-FLIP (Andersson et al. 2020, NVIDIA's ``flip-evaluator``) between the sRGB-encoded shaded
  images, at 67 pixels per degree. 0 = identical, 1 = maximal perceived difference.
* ``hit_mismatch`` -- fraction of all pixels where exactly one of the two renders hits geometry (silhouette error).
* ``depth_error_rel_diag`` -- mean ``|t_ref - t_test|`` over pixels hit in both, divided by the scene's bounding-box
  diagonal (scale-free).
* ``normal_error_deg`` -- mean angle between the shading normals over pixels hit in both, in degrees.
* ``albedo_psnr_db`` -- PSNR (peak 1) of the linear albedo over pixels hit in both.

Metrics over "pixels hit in both" are ``nan`` when no pixel is hit in both renders.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only
    from PIL import Image

__all__ = [
    "DEFAULT_PIXELS_PER_DEGREE",
    "Channels",
    "ViewMetrics",
    "aggregate",
    "compare_views",
    "error_map_png",
    "flip_ldr",
    "linear_to_srgb",
    "psnr",
]

DEFAULT_PIXELS_PER_DEGREE = 67.0
"""FLIP's default viewing condition: 0.7 m from a 0.7 m wide, 3840 pixel wide monitor (67.02 ppd, rounded)."""


@dataclass
class Channels:
    """One render of one view, all buffers ``H x W``.

    The constructor converts the buffers to the documented dtypes (``hit`` to bool, the rest to float32) and checks
    that all shapes agree; it does not copy arrays that already have the right dtype.
    """

    hit: np.ndarray
    """(H, W) bool: the primary ray hit geometry."""
    depth: np.ndarray
    """(H, W) float32: ray distance ``t`` to the hit (``inf`` where no hit)."""
    normal: np.ndarray
    """(H, W, 3) float32: unit shading normal (0 where no hit)."""
    albedo: np.ndarray
    """(H, W, 3) float32: linear-RGB albedo (0 where no hit)."""
    shaded: np.ndarray
    """(H, W, 3) float32: linear-RGB shaded image (background colour where no hit)."""

    def __post_init__(self) -> None:
        self.hit = np.asarray(self.hit, dtype=bool)
        self.depth = np.asarray(self.depth, dtype=np.float32)
        self.normal = np.asarray(self.normal, dtype=np.float32)
        self.albedo = np.asarray(self.albedo, dtype=np.float32)
        self.shaded = np.asarray(self.shaded, dtype=np.float32)
        if self.hit.ndim != 2:
            raise ValueError(f"Channels.hit must be (H, W), got shape {self.hit.shape}")
        hw = self.hit.shape
        if self.depth.shape != hw:
            raise ValueError(f"Channels.depth must be {hw}, got {self.depth.shape}")
        for name in ("normal", "albedo", "shaded"):
            shape = getattr(self, name).shape
            if shape != (*hw, 3):
                raise ValueError(f"Channels.{name} must be {(*hw, 3)}, got {shape}")

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return self.hit.shape


@dataclass
class ViewMetrics:
    """Fidelity of one test view against its reference (or, from :func:`aggregate`, of a set of views)."""

    flip: float
    """Mean LDR-FLIP of the shaded images (0 = identical)."""
    hit_mismatch: float
    """Fraction of pixels where exactly one render hits."""
    depth_error_rel_diag: float
    """Mean absolute ray-distance error over both-hit pixels / scene diagonal (nan if none)."""
    normal_error_deg: float
    """Mean shading-normal angle error over both-hit pixels, degrees (nan if none)."""
    albedo_psnr_db: float
    """PSNR of linear albedo over both-hit pixels, dB, peak 1 (inf if identical, nan if none)."""
    pixels_both_hit: int
    """Number of pixels hit in both renders (summed over views for an aggregate)."""

    def to_dict(self) -> dict[str, float | int]:
        """Plain-Python dict (floats and an int; ``nan`` / ``inf`` stay floats, which ``json`` writes as
        ``NaN`` / ``Infinity``)."""
        d = asdict(self)
        return {k: (int(v) if k == "pixels_both_hit" else float(v)) for k, v in d.items()}


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Encode linear RGB as sRGB (IEC 61966-2-1 piecewise transfer function), clamping to [0, 1] first.

    ``12.92 x`` for ``x <= 0.0031308``, else ``1.055 x^(1/2.4) - 0.055``. ``+inf`` maps to 1, ``-inf`` to 0, ``nan``
    stays ``nan``. Floating inputs keep their precision (float32 stays float32); others become float64.
    """
    x = np.asarray(x)
    out_dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.dtype(np.float64)
    c = np.clip(x.astype(np.float64, copy=False), 0.0, 1.0)
    with np.errstate(invalid="ignore"):  # nan ** (1 / 2.4) is nan; nothing to warn about
        y = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)
    return np.clip(y, 0.0, 1.0).astype(out_dtype, copy=False)


def _srgb_image(name: str, img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name} must be an (H, W, 3) sRGB image, got shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name} is empty: shape {a.shape}")
    a = a.astype(np.float32, copy=False)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    return np.ascontiguousarray(np.clip(a, 0.0, 1.0))


def flip_ldr(
    reference_srgb: np.ndarray, test_srgb: np.ndarray, pixels_per_degree: float = DEFAULT_PIXELS_PER_DEGREE
) -> tuple[float, np.ndarray]:
    """Mean LDR-FLIP error and the per-pixel ``(H, W)`` float32 error map (values in [0, 1]).

    Both images are ``(H, W, 3)`` **sRGB-encoded** values in [0, 1] (e.g. ``linear_to_srgb(shaded)``); values are
    clamped to [0, 1], non-finite values raise ``ValueError``. ``pixels_per_degree`` is the viewing condition (67 is
    FLIP's default monitor setup). Not symmetric in general: the first argument is the reference.

    Calls ``flip_evaluator.evaluate(ref, test, "LDR", inputsRGB=True, applyMagma=False, computeMeanError=True,
    parameters={"ppd": ppd})`` on in-memory float32 C-contiguous arrays: no file I/O, nothing printed.
    """
    import flip_evaluator  # local: keeps `import nbvh.worker.fidelity.metrics` cheap

    ref = _srgb_image("reference_srgb", reference_srgb)
    test = _srgb_image("test_srgb", test_srgb)
    if ref.shape != test.shape:
        raise ValueError(f"reference and test shapes differ: {ref.shape} vs {test.shape}")
    ppd = float(pixels_per_degree)
    # Validate here: flip_evaluator.evaluate prints and calls sys.exit() on a bad ppd.
    if not math.isfinite(ppd) or ppd <= 0:
        raise ValueError(f"pixels_per_degree must be finite and > 0, got {pixels_per_degree!r}")
    error_map, mean, _params = flip_evaluator.evaluate(
        ref, test, "LDR", inputsRGB=True, applyMagma=False, computeMeanError=True, parameters={"ppd": ppd}
    )
    error_map = np.asarray(error_map, dtype=np.float32).reshape(ref.shape[:2])  # (H, W, 1) -> (H, W)
    return float(mean), error_map


def psnr(reference: np.ndarray, test: np.ndarray, mask: np.ndarray | None = None, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio ``10 log10(peak^2 / MSE)`` in dB.

    ``mask`` (bool) selects pixels; its shape must be the leading dimensions of the images (e.g. ``(H, W)`` for
    ``(H, W, 3)`` images) and the MSE averages every element (all channels) of the selected pixels. Returns ``inf``
    when the selected values are identical and ``nan`` when the mask selects nothing. Values are not clamped.
    """
    ref = np.asarray(reference, dtype=np.float64)
    tst = np.asarray(test, dtype=np.float64)
    if ref.shape != tst.shape:
        raise ValueError(f"reference and test shapes differ: {ref.shape} vs {tst.shape}")
    if not peak > 0:
        raise ValueError(f"peak must be > 0, got {peak!r}")
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != ref.shape[: m.ndim]:
            raise ValueError(f"mask shape {m.shape} is not the leading shape of the images {ref.shape}")
        ref, tst = ref[m], tst[m]
    if ref.size == 0:
        return math.nan
    mse = float(np.mean(np.square(ref - tst)))
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(float(peak) ** 2 / mse)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def compare_views(
    reference: Channels, test: Channels, diagonal: float, pixels_per_degree: float = DEFAULT_PIXELS_PER_DEGREE
) -> tuple[ViewMetrics, np.ndarray]:
    """Score ``test`` against ``reference`` (same camera); returns the metrics and the ``(H, W)`` FLIP error map.

    * FLIP: :func:`flip_ldr` of ``linear_to_srgb(shaded)`` (reference first).
    * Hit mismatch: fraction of all ``H * W`` pixels where exactly one render hits.
    * Over pixels hit in both (``nan`` if there are none):
      depth error = mean ``|t_ref - t_test|`` / ``diagonal``;
      normal error = mean ``degrees(arccos(clip(n_ref . n_test, -1, 1)))`` -- normals are renormalised first, so
      only direction counts, and a zero-length normal at a hit pixel counts as 90 degrees;
      albedo PSNR = :func:`psnr` of the linear albedo (peak 1).

    Non-finite depth at a hit pixel propagates into the depth error (it is a renderer bug, not hidden here).
    """
    if reference.shape != test.shape:
        raise ValueError(f"reference and test views differ in size: {reference.shape} vs {test.shape}")
    diagonal = float(diagonal)
    if not math.isfinite(diagonal) or diagonal <= 0:
        raise ValueError(f"diagonal must be finite and > 0, got {diagonal!r}")

    flip, error_map = flip_ldr(linear_to_srgb(reference.shaded), linear_to_srgb(test.shaded), pixels_per_degree)
    hit_mismatch = float(np.mean(reference.hit != test.hit))
    both = reference.hit & test.hit
    n = int(np.count_nonzero(both))
    if n == 0:
        depth_err = normal_err = albedo_db = math.nan
    else:
        dt = np.abs(reference.depth[both].astype(np.float64) - test.depth[both].astype(np.float64))
        depth_err = float(np.mean(dt)) / diagonal
        n_ref = _unit(reference.normal[both].astype(np.float64))
        n_test = _unit(test.normal[both].astype(np.float64))
        cos = np.clip(np.sum(n_ref * n_test, axis=-1), -1.0, 1.0)
        normal_err = float(np.mean(np.degrees(np.arccos(cos))))
        albedo_db = psnr(reference.albedo, test.albedo, mask=both, peak=1.0)
    metrics = ViewMetrics(
        flip=flip,
        hit_mismatch=hit_mismatch,
        depth_error_rel_diag=depth_err,
        normal_error_deg=normal_err,
        albedo_psnr_db=albedo_db,
        pixels_both_hit=n,
    )
    return metrics, error_map


def _nanmean(values: np.ndarray, weights: np.ndarray | None = None) -> float:
    """(Weighted) mean over the finite-or-inf entries, skipping nan values and zero weights; nan if none remain."""
    keep = ~np.isnan(values)
    if weights is not None:
        keep &= weights > 0
    if not np.any(keep):
        return math.nan
    if weights is None:
        return float(np.mean(values[keep]))
    return float(np.average(values[keep], weights=weights[keep]))


def aggregate(views: Sequence[ViewMetrics]) -> ViewMetrics:
    """Pool per-view metrics of one tracer over several views.

    * ``flip``, ``hit_mismatch``: plain mean over views (views are normally the same size), ignoring nan.
    * ``depth_error_rel_diag``, ``normal_error_deg``: mean weighted by ``pixels_both_hit``, ignoring nan -- i.e. the
      mean over all both-hit pixels of all views.
    * ``albedo_psnr_db``: pooled the same way in the MSE domain (``mse_i = 10^(-psnr_i / 10)``, pixel-weighted mean,
      back to dB), which equals the PSNR over all both-hit pixels of all views and keeps one identical view
      (``inf`` dB) from turning the mean into ``inf``. ``inf`` only if every counted view is identical.
    * ``pixels_both_hit``: sum.
    """
    if len(views) == 0:
        raise ValueError("aggregate() needs at least one view")
    col = {
        name: np.array([getattr(v, name) for v in views], dtype=np.float64)
        for name in ("flip", "hit_mismatch", "depth_error_rel_diag", "normal_error_deg", "albedo_psnr_db")
    }
    w = np.array([v.pixels_both_hit for v in views], dtype=np.float64)
    with np.errstate(over="ignore"):
        mse = np.power(10.0, -col["albedo_psnr_db"] / 10.0)  # inf dB -> 0, nan -> nan
    pooled_mse = _nanmean(mse, w)
    if math.isnan(pooled_mse):
        albedo_db = math.nan
    elif pooled_mse == 0.0:
        albedo_db = math.inf
    else:
        albedo_db = -10.0 * math.log10(pooled_mse)
    return ViewMetrics(
        flip=_nanmean(col["flip"]),
        hit_mismatch=_nanmean(col["hit_mismatch"]),
        depth_error_rel_diag=_nanmean(col["depth_error_rel_diag"], w),
        normal_error_deg=_nanmean(col["normal_error_deg"], w),
        albedo_psnr_db=albedo_db,
        pixels_both_hit=int(w.sum()),
    )


def error_map_png(error: np.ndarray) -> Image.Image:
    """Colour an ``(H, W)`` error map in [0, 1] with the magma colour map, as FLIP's own tools do; RGB ``PIL`` image.

    Matches ``flip_evaluator``'s ``applyMagma`` output: the value is clamped to [0, 1] and indexes matplotlib's
    256-entry 'magma' table at ``round(255 * e)``. ``nan`` is drawn as 0 (black).
    """
    from matplotlib import colormaps
    from PIL import Image

    e = np.asarray(error, dtype=np.float64)
    if e.ndim == 3 and e.shape[2] == 1:
        e = e[..., 0]
    if e.ndim != 2:
        raise ValueError(f"error map must be (H, W), got shape {e.shape}")
    e = np.clip(np.nan_to_num(e, nan=0.0), 0.0, 1.0)
    lut = colormaps["magma"].resampled(256)(np.arange(256))[:, :3]
    lut8 = np.rint(lut * 255.0).astype(np.uint8)
    return Image.fromarray(lut8[np.rint(e * 255.0).astype(np.intp)])
