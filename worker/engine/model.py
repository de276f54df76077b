"""The N-BVH network in PyTorch: one multiresolution hash grid shared by the segment points, their features
concatenated in chord order, a bias-free ReLU MLP and four sigmoid heads (visibility, depth, normal, albedo)."""

from __future__ import annotations

from typing import cast

import numpy as np
import torch
from torch import nn

from nbvh.client.bundle import format as fmt
from nbvh.worker.engine import quantize as qz
from nbvh.worker.engine.config import PRECISIONS, HashGridConfig, ModelConfig

OUTPUTS = 8
VIS, DEPTH, NORMAL, ALBEDO = slice(0, 1), slice(1, 2), slice(2, 5), slice(5, 8)
NORMAL_SCALE = 10.0
"""Normals are predicted in the near-linear middle of the sigmoid: n01 = (sigmoid(x) - 0.5) * 10 + 0.5."""


try:  # fused CPU kernels (built by `pip install -e .`); the pure PyTorch path serves CUDA and is the reference
    from nbvh.worker.engine import _hashgrid_cpu  # type: ignore[attr-defined]  # native, untyped
except ImportError:  # pragma: no cover - only on a tree whose native part was not built
    _hashgrid_cpu = None


class _FusedEncoding(torch.autograd.Function):
    """Hash encoding of one or more point sets on the CPU through the fused native kernels, one output per set;
    gradient w.r.t. the table only. Several sets share one pass over the table (and one fake quantization)
    without concatenating their points or splitting their features and gradients (16 MB of copies and zero
    fills a step at the fast preset's batch).

    With ``quant_entries`` (the rows of each level), the forward pass reads the table as the bundle's int8
    would store it (the native twin of :func:`quantize.fake_quantize_grid`, bit for bit) and the gradient
    passes straight through to the float table, as the straight-through estimator of ``fake_quantize`` does."""

    @staticmethod
    def forward(
        ctx,
        table: torch.Tensor,
        levels: torch.Tensor,
        log2_table: int,
        threads: int,
        quant_entries: torch.Tensor | None,
        *points: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        table = table.detach().contiguous()
        if quant_entries is not None:
            quantized = torch.empty_like(table)
            _hashgrid_cpu.fake_quantize_grid(table.numpy(), quant_entries.numpy(), threads, quantized.numpy())
            table = quantized
        xs = [x.detach().contiguous().float() for x in points]
        outs = []
        for x in xs:
            out = torch.empty(x.shape[0], levels.shape[0] * table.shape[1], dtype=torch.float32)
            _hashgrid_cpu.encode_forward(x.numpy(), table.numpy(), levels.numpy(), log2_table, threads, out.numpy())
            outs.append(out)
        ctx.save_for_backward(levels, *xs)
        ctx.table_shape = table.shape
        ctx.log2_table, ctx.threads = log2_table, threads
        return tuple(outs)

    @staticmethod
    def backward(ctx, *grads: torch.Tensor):
        levels, *xs = ctx.saved_tensors
        grad_table = torch.zeros(ctx.table_shape, dtype=torch.float32)
        # A set whose output took no part in the loss has no gradient (None): it adds nothing to the table.
        parts = [(x, g) for x, g in zip(xs, grads) if g is not None]
        _hashgrid_cpu.encode_backward(
            [x.numpy() for x, _ in parts],
            [g.contiguous().float().numpy() for _, g in parts],
            levels.numpy(),
            ctx.log2_table,
            ctx.threads,
            grad_table.numpy(),
        )
        return (grad_table, None, None, None, None, *(None for _ in xs))


class _FakeQuantizeRows(torch.autograd.Function):
    """:func:`quantize.fake_quantize_rows` through the native table kernel, bit for bit: a layer's rows are the
    columns of its transpose, which the kernel scales one by one as one level. One call instead of about ten
    small tensor operations (and their autograd records) per layer and step; the gradient passes straight
    through, as the straight-through estimator's."""

    @staticmethod
    def forward(ctx, weight: torch.Tensor) -> torch.Tensor:
        columns = weight.detach().t().contiguous()
        out = torch.empty_like(columns)
        rows = np.array([columns.shape[0]], np.int64)
        _hashgrid_cpu.fake_quantize_grid(columns.numpy(), rows, 1, out.numpy())
        return out.t()

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return grad


def fake_quantize_rows(weight: torch.Tensor) -> torch.Tensor:
    """The int8 rows a bundle stores, in the forward pass (straight-through gradient); native on the CPU."""
    if _hashgrid_cpu is not None and weight.device.type == "cpu" and weight.dtype == torch.float32:
        return _FakeQuantizeRows.apply(weight)
    return qz.fake_quantize_rows(weight)


class HashGrid(nn.Module):
    """Trilinearly interpolated multiresolution grid; coarse levels that fit the table are dense, the others use
    the spatial hash of :data:`format.HASH_PRIMES`. Input: points in [0, 1]^3."""

    # Buffers (register_buffer), declared for the type checker: per level resolution, first table row, dense or
    # hashed; the hash primes.
    res: torch.Tensor
    offset: torch.Tensor
    dense: torch.Tensor
    primes: torch.Tensor

    def __init__(self, config: HashGridConfig) -> None:
        super().__init__()
        self.config = config
        levels = fmt.grid_levels(config.levels, config.log2_table_size, config.base_resolution, config.per_level_scale)
        self.levels = levels
        entries = sum(level.entries for level in levels)
        self.table = nn.Parameter(torch.empty(entries, config.features_per_level).uniform_(-1e-4, 1e-4))
        self.register_buffer("res", torch.tensor([lv.resolution for lv in levels], dtype=torch.int64))
        self.register_buffer("offset", torch.tensor([lv.entry_offset for lv in levels], dtype=torch.int64))
        self.register_buffer("dense", torch.tensor([lv.dense for lv in levels], dtype=torch.bool))
        self.register_buffer("primes", torch.tensor(fmt.HASH_PRIMES, dtype=torch.int64))
        self.mask = (1 << config.log2_table_size) - 1
        self.level_table = torch.tensor(
            [[lv.resolution, lv.entry_offset, int(lv.dense)] for lv in levels], dtype=torch.int64
        )
        self.use_fused = _hashgrid_cpu is not None
        """Use the native kernels when the table lives on the CPU (switch off to run the reference path)."""
        self.threads = torch.get_num_threads()
        self.entries = [lv.entries for lv in levels]
        self.fake_quantize = False
        """Forward through the int8 values the bundle will store (quantization-aware training)."""
        self._entries_arr = torch.tensor(self.entries, dtype=torch.int64)

    def effective_table(self) -> torch.Tensor:
        return qz.fake_quantize_grid(self.table, self.entries) if self.fake_quantize else self.table

    @property
    def output_width(self) -> int:
        return self.config.levels * self.config.features_per_level

    def corner_indices(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows (M, L, 8) and trilinear weights (M, L, 8) of the 8 cell corners at every level.

        Corner c = bx + 2 by + 4 bz. Built per axis and combined by broadcasting, which is several times faster
        than materialising (M, L, 8, 3) corner coordinates."""
        res = self.res.to(x.dtype)
        pos = x.clamp(0.0, 1.0)[:, None, :] * (res - 1)[None, :, None]  # (M, L, 3)
        cell = torch.minimum(pos.floor(), (res - 2)[None, :, None]).clamp_min(0)
        frac = pos - cell
        base = cell.to(torch.int64)
        axis = torch.stack([base, base + 1], dim=-1)  # (M, L, 3, 2)
        ax, ay, az = axis[:, :, 0], axis[:, :, 1], axis[:, :, 2]  # (M, L, 2)
        r = self.res[None, :, None]
        dense = (az * r * r)[..., :, None, None] + (ay * r)[..., None, :, None] + ax[..., None, None, :]
        hashed = (
            (az * self.primes[2])[..., :, None, None]
            ^ (ay * self.primes[1])[..., None, :, None]
            ^ (ax * self.primes[0])[..., None, None, :]
        ) & self.mask
        m, levels = x.shape[0], self.res.shape[0]
        index = torch.where(self.dense[None, :, None, None, None], dense, hashed).reshape(m, levels, 8)
        index = index + self.offset[None, :, None]
        w = torch.stack([1.0 - frac, frac], dim=-1)  # (M, L, 3, 2)
        weights = w[:, :, 2, :, None, None] * w[:, :, 1, None, :, None] * w[:, :, 0, None, None, :]
        return index, weights.reshape(m, levels, 8)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.encode_sets(x)[0]

    def encode_sets(self, *xs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Features (M_k, L*F) of each point set, through one grid evaluation (one fake quantization, and on the
        native path one gradient pass over the table for all sets)."""
        if self.use_fused and self.table.device.type == "cpu" and self.table.dtype == torch.float32:
            quant = self._entries_arr if self.fake_quantize else None
            return _FusedEncoding.apply(
                self.table, self.level_table, self.config.log2_table_size, self.threads, quant, *xs
            )
        table = self.effective_table()
        x = xs[0] if len(xs) == 1 else torch.cat(xs)
        index, weights = self.corner_indices(x)
        rows = table[index]  # (M, L, 8, F)
        features = (rows * weights[..., None].to(rows.dtype)).sum(dim=2).reshape(x.shape[0], -1)  # (M, L*F)
        return tuple(features.split([len(p) for p in xs]))


class NeuralBVHModel(nn.Module):
    """Maps a leaf chord (world-space entry and exit points) to the eight raw outputs (logits)."""

    norm_min: torch.Tensor  # buffers: the asset box the points are normalised by, and the chord's sample
    norm_extent: torch.Tensor  # positions in [0, 1]
    along: torch.Tensor

    def __init__(self, config: ModelConfig, norm_min: np.ndarray, norm_max: np.ndarray) -> None:
        super().__init__()
        for name in ("grid_precision", "mlp_precision"):
            if getattr(config, name) not in PRECISIONS:
                raise ValueError(f"model.{name} must be one of {', '.join(PRECISIONS)}, not {getattr(config, name)!r}")
        self.config = config
        self.grid = HashGrid(config.grid)
        self.fake_quantize_mlp = False
        """Forward through the int8 layer weights the bundle will store (quantization-aware training)."""
        self.register_buffer("norm_min", torch.tensor(norm_min, dtype=torch.float32))
        self.register_buffer(
            "norm_extent", torch.tensor(np.asarray(norm_max) - np.asarray(norm_min), dtype=torch.float32)
        )
        p = config.points_per_segment
        self.register_buffer("along", torch.linspace(0.0, 1.0, p))
        dims = [p * self.grid.output_width] + [config.mlp.width] * config.mlp.hidden_layers + [OUTPUTS]
        self.layers = nn.ModuleList(nn.Linear(dims[i], dims[i + 1], bias=False) for i in range(len(dims) - 1))
        # Each group is initialised right after it is built: the order of random draws is the bundles' seed contract.
        self._init_layers(self.layers)
        self.normal_layers = nn.ModuleList()
        if config.point_normals:
            nd = [self.grid.output_width] + [config.point_normal_width] * config.point_normal_layers + [3]
            self.normal_layers.extend(nn.Linear(nd[i], nd[i + 1], bias=False) for i in range(len(nd) - 1))
            self._init_layers(self.normal_layers)

    @staticmethod
    def _init_layers(layers: nn.ModuleList) -> None:
        for layer in layers:
            nn.init.kaiming_uniform_(cast(nn.Linear, layer).weight, nonlinearity="relu")

    def encode(self, entry: torch.Tensor, exit_: torch.Tensor) -> torch.Tensor:
        points = entry[:, None, :] + (exit_ - entry)[:, None, :] * self.along[None, :, None]  # (B, P, 3)
        x = (points - self.norm_min) / self.norm_extent
        return self.grid(x.reshape(-1, 3)).reshape(entry.shape[0], -1)

    def all_layers(self) -> list[nn.Linear]:
        """The layers in bundle order: the chord network's, then the point-normal MLP's."""
        return cast(list[nn.Linear], list(self.layers) + list(self.normal_layers))

    def layer_weight(self, i: int, layers: nn.ModuleList | None = None) -> torch.Tensor:
        w = cast(nn.Linear, (self.layers if layers is None else layers)[i]).weight
        return fake_quantize_rows(w) if self.fake_quantize_mlp else w

    def mlp(self, h: torch.Tensor) -> torch.Tensor:
        last = len(self.layers) - 1
        for i in range(last):
            h = torch.relu(torch.nn.functional.linear(h, self.layer_weight(i)))
        return torch.nn.functional.linear(h, self.layer_weight(last))

    def point_normal_logits(self, points: torch.Tensor) -> torch.Tensor:
        """(B, 3) normal logits of the point-normal MLP at world-space points (``ModelConfig.point_normals``)."""
        return self.normal_mlp(self.grid(self._normalised_points(points)))

    def forward_with_point_normals(
        self, entry: torch.Tensor, exit_: torch.Tensor, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``forward(entry, exit_)`` and ``point_normal_logits(points)`` through one grid evaluation: one pass
        over the table (and its fake quantization) and one gradient scatter per step instead of two."""
        b = entry.shape[0]
        chord = entry[:, None, :] + (exit_ - entry)[:, None, :] * self.along[None, :, None]  # (B, P, 3)
        chord_features, point_features = self.grid.encode_sets(
            ((chord - self.norm_min) / self.norm_extent).reshape(-1, 3), self._normalised_points(points)
        )
        return self.mlp(chord_features.reshape(b, -1)), self.normal_mlp(point_features)

    def _normalised_points(self, points: torch.Tensor) -> torch.Tensor:
        return ((points - self.norm_min) / self.norm_extent).clamp(0.0, 1.0)

    def normal_mlp(self, h: torch.Tensor) -> torch.Tensor:
        """The point-normal MLP on grid features (B, L*F) -> 3 logits."""
        last = len(self.normal_layers) - 1
        for i in range(last):
            h = torch.relu(torch.nn.functional.linear(h, self.layer_weight(i, self.normal_layers)))
        return torch.nn.functional.linear(h, self.layer_weight(last, self.normal_layers))

    def set_quantization_aware(self, on: bool) -> None:
        """Switch fake quantization on for the parts the configuration stores as int8."""
        self.grid.fake_quantize = on and self.config.grid_precision == "int8"
        self.fake_quantize_mlp = on and self.config.mlp_precision == "int8"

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

    def stored_tensors(self) -> list[np.ndarray]:
        """The weights as a bundle stores them, in its tensor-table order: grid table (entries, F), each layer
        (out, in), the chord network's then the point-normal MLP's, each fp16 or int8 per the configuration; then
        the float32 scales of the int8 ones (grid (levels, F), then one (sum of the layers' rows, 1) column)."""
        table = self.grid.table.detach().cpu()
        layers = [layer.weight.detach().cpu() for layer in self.all_layers()]
        scales: list[np.ndarray] = []
        if self.config.grid_precision == "int8":
            grid, grid_scale = qz.int8_grid(table, self.grid.entries)
            scales.append(grid_scale)
        else:
            grid = table.numpy().astype(np.float16)
        out = [grid]
        row_scales = []
        for w in layers:
            if self.config.mlp_precision == "int8":
                q, scale = qz.int8_rows(w)
                out.append(q)
                row_scales.append(scale)
            else:
                out.append(w.numpy().astype(np.float16))
        if row_scales:  # one column for every layer's rows
            scales.append(np.concatenate(row_scales, axis=0))
        return out + scales

    def load_stored(self, tensors: list[np.ndarray]) -> None:
        """Load weights in :meth:`stored_tensors`'s layout, dequantized (round-trip tests; evaluating exactly
        what was exported)."""
        count = len(self.all_layers()) + 1
        scales = iter(tensors[count:])
        with torch.no_grad():
            grid = tensors[0].astype(np.float32)
            if tensors[0].dtype == np.int8:
                grid = grid * np.repeat(next(scales), self.grid.entries, axis=0)
            self.grid.table.copy_(torch.from_numpy(grid))
            row_scales = next(scales) if tensors[1].dtype == np.int8 else None
            start = 0
            for layer, w in zip(self.all_layers(), tensors[1:count]):
                value = w.astype(np.float32)
                if row_scales is not None:
                    value = value * row_scales[start : start + len(w)]
                    start += len(w)
                layer.weight.copy_(torch.from_numpy(value))
