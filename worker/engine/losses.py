"""The four N-BVH losses, per sample, with depth/normal/albedo masked where the chord truly misses."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from nbvh.worker.engine.model import ALBEDO, DEPTH, NORMAL, NORMAL_SCALE, VIS


def segment_losses(
    logits: torch.Tensor, vis: torch.Tensor, depth: torch.Tensor, normal01: torch.Tensor, albedo: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Per-sample losses (B,) for each head; all weights 1 (recipe).

    - visibility: binary cross-entropy (on logits, for stability);
    - depth: L1 on the sigmoid output;
    - normal: L1 on the linearised sigmoid (sigmoid - 0.5) * 10 + 0.5, unclamped so gradients never vanish;
    - albedo: relative L2 (p - y)^2 / (p^2 + 0.01), p detached in the denominator."""
    logits = logits.float()
    mask = vis
    s = torch.sigmoid(logits)
    l_vis = F.binary_cross_entropy_with_logits(logits[:, VIS].squeeze(1), vis, reduction="none")
    l_depth = (s[:, DEPTH].squeeze(1) - depth).abs() * mask
    n_pred = (s[:, NORMAL] - 0.5) * NORMAL_SCALE + 0.5
    l_normal = (n_pred - normal01).abs().mean(dim=1) * mask
    a = s[:, ALBEDO]
    l_albedo = ((a - albedo) ** 2 / (a.detach() ** 2 + 0.01)).mean(dim=1) * mask
    return {"visibility": l_vis, "depth": l_depth, "normal": l_normal, "albedo": l_albedo}


def point_normal_loss(normal_logits: torch.Tensor, normal01: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
    """Per-sample L1 of the point-normal head on the linearised sigmoid, masked where the chord misses: the
    chord head's normal loss, on the head that sees only the hit point."""
    n_pred = (torch.sigmoid(normal_logits.float()) - 0.5) * NORMAL_SCALE + 0.5
    return (n_pred - normal01).abs().mean(dim=1) * vis
