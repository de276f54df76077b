"""Training of one N-BVH: sampling, the four losses, Adam, and the error-driven tree-cut schedule."""

from __future__ import annotations

import functools
import operator
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from nbvh.worker.assets.scene import TriangleScene
from nbvh.worker.bvh import FullBVH
from nbvh.worker.engine.config import CompressConfig, TrainConfig
from nbvh.worker.engine.cpu_features import cpu_has_native_bfloat16
from nbvh.worker.engine.cut import CutState, split_schedule
from nbvh.worker.engine.losses import point_normal_loss, segment_losses
from nbvh.worker.engine.model import NeuralBVHModel
from nbvh.worker.engine.sampling import SegmentSampler
from nbvh.worker.oracle import EmbreeOracle

NORMALIZATION_DILATION = 1e-4
"""The network's input box is the asset box dilated by this fraction of its diagonal (recipe: ~1e-4)."""
DEPTH_EPSILON = 1e-3
"""Depth is (t_hit - t_enter) / (length + eps) with eps = this fraction of the asset diagonal: the recipe's 1e-3
for unit-sized scenes, made scale-invariant."""


@dataclass
class TrainProgress:
    """What the progress callback receives (the CLI shows it as a bar; the service will stream it)."""

    step: int
    steps: int
    losses: dict[str, float]
    nodes: int
    lod: int
    elapsed_s: float
    eta_s: float


ProgressCallback = Callable[[TrainProgress], None]
CheckpointCallback = Callable[[int, "TrainedModel"], bool]
"""Called every ``checkpoint_every`` steps once the cut is frozen, with the step and the model so far; returning
True stops training there (used by ``--target-flip``)."""


@dataclass
class TrainedModel:
    model: NeuralBVHModel
    cut: CutState
    norm_min: np.ndarray
    norm_max: np.ndarray
    depth_epsilon: float
    device: str
    seconds: float
    final_losses: dict[str, float] = field(default_factory=dict)
    steps_done: int = 0
    stopped_by: str = "steps"
    """"steps" (the configured step count) or "checkpoint" (the checkpoint callback asked to stop)."""
    constant_albedo: np.ndarray | None = None
    """The asset's one albedo when it has one (see TriangleScene.constant_albedo); the bundle stores it."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but no CUDA device is available")
    return device


def uses_mixed_precision(device: torch.device, tc: TrainConfig) -> bool:
    """Whether the MLPs run under bfloat16 autocast: asked for, and native on the device (see TrainConfig)."""
    return tc.mixed_precision and (device.type == "cuda" or (device.type == "cpu" and cpu_has_native_bfloat16()))


def make_optimizer(model: NeuralBVHModel, tc: TrainConfig, device: torch.device) -> torch.optim.Adam:
    """The recipe's Adam, PyTorch's per-tensor loop. The fused kernel (``fused=True``) takes 2 ms a step instead
    of 4-20 at the fast preset on 2 cores, but its last-bit differences move every bundle's training, and the
    slow speckle test of tests/client/runtime/test_secondary_rays.py rests on one tiny bundle's draw (its ratio
    went 0.585 -> 0.602 with the fused kernel, against a bound of 0.6 then, 0.75 since 705aabb; across seeds it
    spans 0.6-0.85). Kept unfused until that test measures over seeds."""
    return torch.optim.Adam(model.parameters(), lr=tc.learning_rate, betas=tc.adam_betas, eps=tc.adam_eps)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def normalization_box(scene: TriangleScene) -> tuple[np.ndarray, np.ndarray, float]:
    lo, hi = scene.bounds()
    diag = float(np.linalg.norm(hi - lo))
    if not np.isfinite(diag) or diag <= 0:
        raise ValueError("the asset has an empty bounding box")
    pad = NORMALIZATION_DILATION * diag
    return lo - pad, hi + pad, diag


def survival_probabilities(err: np.ndarray, tc: TrainConfig) -> np.ndarray:
    """Keep probability of a sample per cut node: clip(e / e_ref, min_survival, 1), e_ref the configured
    quantile of the finite errors; never-sampled nodes (infinite error) are always kept."""
    finite = err[np.isfinite(err)]
    e_ref = float(np.quantile(finite, tc.survival_quantile)) if len(finite) else 1.0
    e_ref = e_ref if e_ref > 0 else 1.0
    return np.where(np.isfinite(err), np.clip(err / e_ref, tc.min_survival, 1.0), 1.0)


def learning_rate_at(step: int, steps: int, split_end: int, tc: TrainConfig) -> float:
    """The schedule of :class:`TrainConfig`: constant, then an exponential decay over the last steps."""
    start = max(split_end, int(round(tc.lr_decay_start * steps)))
    if tc.lr_decay_start >= 1.0 or step < start or steps - 1 <= start:
        return tc.learning_rate
    return tc.learning_rate * tc.lr_final_factor ** ((step - start) / (steps - 1 - start))


def quantize_start_step(steps: int, split_end: int, tc: TrainConfig) -> int:
    """First step whose forward pass sees the int8 weights (``steps`` when quantization waits for the export)."""
    if tc.quantize_start >= 1.0:
        return steps
    return max(split_end, int(round(tc.quantize_start * steps)))


def step_losses(
    model: NeuralBVHModel, t: dict[str, torch.Tensor], config: CompressConfig, depth_eps: float, use_amp: bool = False
) -> dict[str, torch.Tensor]:
    """Per-sample losses (B,) of one batch: the recipe's four, the normal's from the point MLP at the true hit
    point when ``config.model.point_normals`` (the chord head's normal is then not trained: it is not used)."""
    device_type = t["entry"].device.type
    if not config.model.point_normals:
        with torch.autocast(device_type=device_type, dtype=torch.bfloat16, enabled=use_amp):
            logits = model(t["entry"], t["exit"])
        return segment_losses(logits, t["visibility"], t["depth"], t["normal01"], t["albedo"])
    # The true hit point: (t_hit - t_enter) = depth * (length + eps).
    chord = t["exit"] - t["entry"]
    length = chord.norm(dim=1, keepdim=True).clamp_min(1e-12)
    hit = t["entry"] + chord * (t["depth"][:, None] * (length + depth_eps) / length)
    with torch.autocast(device_type=device_type, dtype=torch.bfloat16, enabled=use_amp):
        logits, normal_logits = model.forward_with_point_normals(t["entry"], t["exit"], hit)
    losses = segment_losses(logits, t["visibility"], t["depth"], t["normal01"], t["albedo"])
    losses["normal"] = point_normal_loss(normal_logits, t["normal01"], t["visibility"])
    return losses


def train_nbvh(
    scene: TriangleScene,
    bvh: FullBVH,
    oracle: EmbreeOracle,
    config: CompressConfig,
    progress: ProgressCallback | None = None,
    progress_every: int = 10,
    checkpoint: CheckpointCallback | None = None,
    checkpoint_every: int = 250,
) -> TrainedModel:
    """Train the model and optimise the cut; deterministic for a given seed and device."""
    tc = config.train
    seed_everything(tc.seed)
    if tc.threads:
        torch.set_num_threads(tc.threads)
    device = resolve_device(tc.device)
    norm_min, norm_max, diag = normalization_box(scene)
    depth_eps = DEPTH_EPSILON * diag
    model = NeuralBVHModel(config.model, norm_min, norm_max).to(device)
    optimizer = make_optimizer(model, tc, device)
    cut = CutState(bvh, config.cut)
    schedule = {event.step: event.splits for event in split_schedule(tc.steps, config.cut)}
    model.grid.use_fused = model.grid.use_fused and tc.native_kernels
    sampler = SegmentSampler(
        oracle,
        scene.bounds(),
        tc.ray_box_scale,
        depth_eps,
        tc.seed + 1,
        native=tc.native_kernels,
        threads=tc.threads,
        outside_fraction=tc.outside_rays,
        outside_distance=tc.outside_ray_distance,
    )
    use_amp = uses_mixed_precision(device, tc)
    start = time.perf_counter()
    losses_mean: dict[str, float] = {}
    split_end = max([0, *list(schedule)])
    quantize_from = quantize_start_step(tc.steps, split_end, tc)
    result = TrainedModel(
        model, cut, norm_min, norm_max, depth_eps, str(device), 0.0, constant_albedo=scene.constant_albedo()
    )
    for step in range(tc.steps):
        if step in schedule:
            cut.split(schedule[step], step)
        model.set_quantization_aware(step >= quantize_from)
        lr = learning_rate_at(step, tc.steps, split_end, tc)
        for group in optimizer.param_groups:
            group["lr"] = lr
        tree, compact_to_full = cut.tree()
        err = cut.error(compact_to_full, step)
        survival = survival_probabilities(err, tc)
        batch = sampler.sample(tree, cut.current_lod, survival, tc.batch_size)
        t = {
            name: torch.from_numpy(getattr(batch, name)).to(device, non_blocking=True)
            for name in ("entry", "exit", "visibility", "depth", "normal01", "albedo")
        }
        losses = step_losses(model, t, config, depth_eps, use_amp)
        per_sample = functools.reduce(operator.add, losses.values())
        total = per_sample.mean()
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        cut.record(compact_to_full[batch.nodes], per_sample.detach().float().cpu().numpy())
        if progress is not None and (step % progress_every == 0 or step == tc.steps - 1):
            losses_mean = {k: float(v.detach().mean()) for k, v in losses.items()}
            elapsed = time.perf_counter() - start
            eta = elapsed / (step + 1) * (tc.steps - step - 1)
            progress(TrainProgress(step + 1, tc.steps, losses_mean, cut.node_count, cut.current_lod, elapsed, eta))
        result.steps_done = step + 1
        if (
            checkpoint is not None
            and step + 1 > split_end
            and (step + 1) % checkpoint_every == 0
            and step + 1 < tc.steps
        ):
            cut.finish()
            result.seconds = time.perf_counter() - start
            if checkpoint(step + 1, result):
                result.stopped_by = "checkpoint"
                break
    cut.finish()
    result.final_losses = {k: float(v.detach().mean()) for k, v in losses.items()}
    result.seconds = time.perf_counter() - start
    result.model = model.cpu()
    return result
