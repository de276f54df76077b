"""The N-BVH network in PyTorch: one multiresolution hash grid shared by the segment points, their features
concatenated in chord order, a bias-free ReLU MLP and four sigmoid heads (visibility, depth, normal, albedo)."""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from nbvh.client.bundle import format as fmt
from nbvh.worker.engine.config import HashGridConfig, ModelConfig

OUTPUTS = 8
VIS, DEPTH, NORMAL, ALBEDO = slice(0, 1), slice(1, 2), slice(2, 5), slice(5, 8)
NORMAL_SCALE = 10.0
"""Normals are predicted in the near-linear middle of the sigmoid: n01 = (sigmoid(x) - 0.5) * 10 + 0.5."""


try:  # fused CPU kernels (built by `pip install -e .`); the pure PyTorch path serves CUDA and is the reference
    from nbvh.worker.engine import _hashgrid_cpu
except ImportError:  # pragma: no cover - only on a tree whose native part was not built
    _hashgrid_cpu = None


class _FusedEncoding(torch.autograd.Function):
    """Hash encoding on the CPU through the fused native kernels; gradient w.r.t. the table only."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, table: torch.Tensor, levels: torch.Tensor, log2_table: int,
                threads: int) -> torch.Tensor:
        x = x.detach().contiguous().float()
        out = torch.empty(x.shape[0], levels.shape[0] * table.shape[1], dtype=torch.float32)
        _hashgrid_cpu.encode_forward(x.numpy(), table.detach().contiguous().numpy(), levels.numpy(), log2_table,
                                     threads, out.numpy())
        ctx.save_for_backward(x, levels)
        ctx.table_shape = table.shape
        ctx.log2_table, ctx.threads = log2_table, threads
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, levels = ctx.saved_tensors
        grad_table = torch.zeros(ctx.table_shape, dtype=torch.float32)
        _hashgrid_cpu.encode_backward(x.numpy(), grad.contiguous().float().numpy(), levels.numpy(),
                                      ctx.log2_table, ctx.threads, grad_table.numpy())
        return None, grad_table, None, None, None


class HashGrid(nn.Module):
    """Trilinearly interpolated multiresolution grid; coarse levels that fit the table are dense, the others use
    the spatial hash of :data:`format.HASH_PRIMES`. Input: points in [0, 1]^3."""

    def __init__(self, config: HashGridConfig) -> None:
        super().__init__()
        self.config = config
        levels = fmt.grid_levels(config.levels, config.log2_table_size, config.base_resolution,
                                 config.per_level_scale)
        self.levels = levels
        entries = sum(level.entries for level in levels)
        self.table = nn.Parameter(torch.empty(entries, config.features_per_level).uniform_(-1e-4, 1e-4))
        self.register_buffer("res", torch.tensor([lv.resolution for lv in levels], dtype=torch.int64))
        self.register_buffer("offset", torch.tensor([lv.entry_offset for lv in levels], dtype=torch.int64))
        self.register_buffer("dense", torch.tensor([lv.dense for lv in levels], dtype=torch.bool))
        self.register_buffer("primes", torch.tensor(fmt.HASH_PRIMES, dtype=torch.int64))
        self.mask = (1 << config.log2_table_size) - 1
        self.level_table = torch.tensor([[lv.resolution, lv.entry_offset, int(lv.dense)] for lv in levels],
                                        dtype=torch.int64)
        self.use_fused = _hashgrid_cpu is not None
        """Use the native kernels when the table lives on the CPU (switch off to run the reference path)."""
        self.threads = torch.get_num_threads()

    @property
    def output_width(self) -> int:
        return self.config.levels * self.config.features_per_level

    def corner_indices(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows (M, L, 8) and trilinear weights (M, L, 8) of the 8 cell corners at every level.

        Corner c = bx + 2 by + 4 bz. Built per axis and combined by broadcasting, which is several times faster
        than materialising (M, L, 8, 3) corner coordinates."""
        res = self.res.to(x.dtype)
        pos = x.clamp(0.0, 1.0)[:, None, :] * (res - 1)[None, :, None]          # (M, L, 3)
        cell = torch.minimum(pos.floor(), (res - 2)[None, :, None]).clamp_min(0)
        frac = pos - cell
        base = cell.to(torch.int64)
        axis = torch.stack([base, base + 1], dim=-1)                             # (M, L, 3, 2)
        ax, ay, az = axis[:, :, 0], axis[:, :, 1], axis[:, :, 2]                 # (M, L, 2)
        r = self.res[None, :, None]
        dense = (az * r * r)[..., :, None, None] + (ay * r)[..., None, :, None] + ax[..., None, None, :]
        hashed = ((az * self.primes[2])[..., :, None, None] ^ (ay * self.primes[1])[..., None, :, None]
                  ^ (ax * self.primes[0])[..., None, None, :]) & self.mask
        m, levels = x.shape[0], self.res.shape[0]
        index = torch.where(self.dense[None, :, None, None, None], dense, hashed).reshape(m, levels, 8)
        index = index + self.offset[None, :, None]
        w = torch.stack([1.0 - frac, frac], dim=-1)                              # (M, L, 3, 2)
        weights = (w[:, :, 2, :, None, None] * w[:, :, 1, None, :, None] * w[:, :, 0, None, None, :])
        return index, weights.reshape(m, levels, 8)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.use_fused and self.table.device.type == "cpu" and self.table.dtype == torch.float32:
            return _FusedEncoding.apply(x, self.table, self.level_table, self.config.log2_table_size, self.threads)
        index, weights = self.corner_indices(x)
        rows = self.table[index]                                                 # (M, L, 8, F)
        features = (rows * weights[..., None].to(rows.dtype)).sum(dim=2)         # (M, L, F)
        return features.reshape(x.shape[0], -1)


class NeuralBVHModel(nn.Module):
    """Maps a leaf chord (world-space entry and exit points) to the eight raw outputs (logits)."""

    def __init__(self, config: ModelConfig, norm_min: np.ndarray, norm_max: np.ndarray) -> None:
        super().__init__()
        self.config = config
        self.grid = HashGrid(config.grid)
        self.register_buffer("norm_min", torch.tensor(norm_min, dtype=torch.float32))
        self.register_buffer("norm_extent", torch.tensor(np.asarray(norm_max) - np.asarray(norm_min),
                                                         dtype=torch.float32))
        p = config.points_per_segment
        self.register_buffer("along", torch.linspace(0.0, 1.0, p))
        dims = [p * self.grid.output_width] + [config.mlp.width] * config.mlp.hidden_layers + [OUTPUTS]
        self.layers = nn.ModuleList(nn.Linear(dims[i], dims[i + 1], bias=False) for i in range(len(dims) - 1))
        for layer in self.layers:
            nn.init.kaiming_uniform_(layer.weight, nonlinearity="relu")

    def encode(self, entry: torch.Tensor, exit_: torch.Tensor) -> torch.Tensor:
        points = entry[:, None, :] + (exit_ - entry)[:, None, :] * self.along[None, :, None]   # (B, P, 3)
        x = (points - self.norm_min) / self.norm_extent
        return self.grid(x.reshape(-1, 3)).reshape(entry.shape[0], -1)

    def mlp(self, h: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[:-1]:
            h = torch.relu(layer(h))
        return self.layers[-1](h)

    def forward(self, entry: torch.Tensor, exit_: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.encode(entry, exit_))

    @staticmethod
    def decode(logits: torch.Tensor) -> dict[str, torch.Tensor]:
        """Readable outputs: visibility probability, depth fraction, unit normal, linear albedo."""
        s = torch.sigmoid(logits.float())
        n01 = ((s[:, NORMAL] - 0.5) * NORMAL_SCALE + 0.5).clamp(0.0, 1.0)
        normal = torch.nn.functional.normalize(n01 * 2.0 - 1.0, dim=1, eps=1e-12)
        return {"visibility": s[:, VIS], "depth": s[:, DEPTH], "normal": normal, "albedo": s[:, ALBEDO]}

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def fp16_tensors(self) -> list[np.ndarray]:
        """The weights as stored in a bundle: grid table (entries, F), then each layer (out, in), fp16."""
        return [self.grid.table.detach().cpu().numpy().astype(np.float16)] + [
            layer.weight.detach().cpu().numpy().astype(np.float16) for layer in self.layers]

    def load_fp16(self, tensors: list[np.ndarray]) -> None:
        """Load bundle weights (used for round-trip tests and to evaluate exactly what was exported)."""
        with torch.no_grad():
            self.grid.table.copy_(torch.from_numpy(tensors[0].astype(np.float32)))
            for layer, w in zip(self.layers, tensors[1:]):
                layer.weight.copy_(torch.from_numpy(w.astype(np.float32)))
