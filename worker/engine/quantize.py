"""Symmetric int8 storage of the bundle's weights (format 1.2) and the fake quantization that trains for it.

One rule serves training and export, so what the optimiser saw is exactly what the bundle stores:
``scale = max|w| / 127`` over a group (one grid level and feature; one MLP output row), ``q = round(w / scale)``,
value ``q * scale``. Symmetric, so the many hash-table entries near zero stay exactly zero; a group that is all
zero gets scale 1. In training the forward pass uses the dequantized values and the gradient passes straight
through the rounding to the float weights (the straight-through estimator)."""

from __future__ import annotations

import numpy as np
import torch

from nbvh.client.bundle import format as fmt

QMAX = fmt.INT8_MAX


def _safe(amax: torch.Tensor) -> torch.Tensor:
    return torch.where(amax > 0, amax / QMAX, torch.ones_like(amax))


def grid_scales(table: torch.Tensor, entries: list[int]) -> torch.Tensor:
    """(levels, features) float32 scales of a grid table whose level l holds ``entries[l]`` consecutive rows."""
    parts = torch.split(table.detach().float().abs(), entries, dim=0)
    return _safe(torch.stack([p.amax(dim=0) for p in parts]))


def row_scales(weight: torch.Tensor) -> torch.Tensor:
    """(out, 1) float32 scales of a layer, one per output row."""
    return _safe(weight.detach().float().abs().amax(dim=1, keepdim=True))


def expand_grid_scales(scales: torch.Tensor, entries: list[int]) -> torch.Tensor:
    """Per-row scales (rows, features) of the grid table."""
    return torch.repeat_interleave(scales, torch.tensor(entries, device=scales.device), dim=0)


def quantize(values: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """The stored integers (as float) of ``values`` at ``scale`` (broadcast)."""
    return torch.clamp(torch.round(values / scale), -QMAX, QMAX)


def fake_quantize(values: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``quantize(values) * scale`` in the forward pass, the identity in the backward pass."""
    return values + (quantize(values, scale) * scale - values).detach()


def fake_quantize_grid(table: torch.Tensor, entries: list[int]) -> torch.Tensor:
    return fake_quantize(table, expand_grid_scales(grid_scales(table, entries), entries))


def fake_quantize_rows(weight: torch.Tensor) -> torch.Tensor:
    return fake_quantize(weight, row_scales(weight))


def int8_grid(table: torch.Tensor, entries: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(int8 table, float32 (levels, features) scales) as a bundle stores them."""
    scales = grid_scales(table, entries)
    q = quantize(table.detach().float(), expand_grid_scales(scales, entries))
    return q.cpu().numpy().astype(np.int8), scales.cpu().numpy().astype(np.float32)


def int8_rows(weight: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(int8 layer, float32 (out, 1) scales) as a bundle stores them."""
    scales = row_scales(weight)
    q = quantize(weight.detach().float(), scales)
    return q.cpu().numpy().astype(np.int8), scales.cpu().numpy().astype(np.float32)
