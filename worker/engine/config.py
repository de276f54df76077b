"""Typed configuration of the model and its training. Every option is documented where it is declared; the
command line, the presets and the bundle manifest all read these dataclasses."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nbvh.client.bundle import ModelHeader, weight_layout
from nbvh.client.bundle import format as fmt


@dataclass
class HashGridConfig:
    """The multiresolution hash grid (Instant-NGP style) shared by all points of a segment."""

    levels: int = 8
    """Number of resolution levels."""
    features_per_level: int = 4
    """Feature channels stored per grid vertex and level."""
    log2_table_size: int = 18
    """log2 of the hash table entries per level (14..22 in the paper); sets most of the bundle's size."""
    base_resolution: int = 8
    """Vertices per axis at the coarsest level."""
    per_level_scale: float = 2.0
    """Resolution growth factor between levels (8 levels from 8 reach 1024)."""


@dataclass
class MLPConfig:
    """The small fully connected network behind the encoding (no biases, as tiny-cuda-nn's)."""

    width: int = 64
    """Neurons per hidden layer."""
    hidden_layers: int = 4
    """Number of hidden layers (ReLU)."""


@dataclass
class ModelConfig:
    """The whole neural ray-query model."""

    grid: HashGridConfig = field(default_factory=HashGridConfig)
    """Encoding of the segment points."""
    mlp: MLPConfig = field(default_factory=MLPConfig)
    """Network on the concatenated point features."""
    points_per_segment: int = 3
    """Points encoded along each leaf chord (entry ... exit, evenly spaced); their order is the direction cue."""
    grid_precision: str = "fp16"
    """How the bundle stores the hash table: "fp16", or "int8" (symmetric, one float32 scale per level and
    feature; format 1.2). int8 halves the table's bytes, so a byte budget buys twice the entries; trained
    quantization-aware from ``TrainConfig.quantize_start``."""
    mlp_precision: str = "fp16"
    """How the bundle stores the MLP layers: "fp16", or "int8" (symmetric, one float32 scale per output row;
    format 1.2)."""
    point_normals: bool = False
    """Answer the normal with a second small MLP from the grid features at the hit point alone (format 1.2):
    continuous across leaf boxes, where the chord network's normal head jumps at box faces. At inference the
    point is the one the predicted depth gives; in training, the true hit point."""
    point_normal_width: int = 32
    """Neurons per hidden layer of the point-normal MLP (``point_normals``)."""
    point_normal_layers: int = 2
    """Hidden layers of the point-normal MLP (``point_normals``)."""


DTYPE_OF_PRECISION = {"fp16": fmt.DTYPE_FP16, "int8": fmt.DTYPE_INT8}
"""Bundle dtype code of every storage precision of :attr:`ModelConfig.grid_precision` / ``mlp_precision``."""
PRECISIONS = tuple(DTYPE_OF_PRECISION)


def bundle_model_header(model: ModelConfig, **constants: Any) -> ModelHeader:
    """The MODL section ``model`` implies (shapes, dtypes, point normals) with its tensor table laid out;
    ``constants`` give the trained values (lod_count, node_count, norm_min/max, depth_epsilon, normal_scale,
    self_hit_guard, constant_albedo), placeholders otherwise (enough for sizes: the budget's use)."""
    g, m = model.grid, model.mlp
    fields: dict[str, Any] = dict(
        output_count=8,
        lod_count=1,
        node_count=1,
        norm_min=np.zeros(3, np.float32),
        norm_max=np.ones(3, np.float32),
        depth_epsilon=1.0,
        normal_scale=1.0,
        self_hit_guard=0.0,
    )
    fields.update(constants)
    header = ModelHeader(
        levels=g.levels,
        features_per_level=g.features_per_level,
        log2_table_size=g.log2_table_size,
        base_resolution=g.base_resolution,
        per_level_scale=g.per_level_scale,
        points_per_segment=model.points_per_segment,
        mlp_width=m.width,
        mlp_hidden_layers=m.hidden_layers,
        grid_dtype=DTYPE_OF_PRECISION[model.grid_precision],
        mlp_dtype=DTYPE_OF_PRECISION[model.mlp_precision],
        point_normal_width=model.point_normal_width if model.point_normals else 0,
        point_normal_layers=model.point_normal_layers if model.point_normals else 0,
        **fields,
    )
    header.tensors, _ = weight_layout(header.expected_tensor_specs())
    return header


@dataclass
class CutConfig:
    """Error-driven tree-cut optimisation (coarse to fine) and levels of detail."""

    target_nodes: int = 10903
    """Node count (inner + leaves) of the finest cut; each split adds two nodes."""
    split_end_fraction: float = 0.3
    """Fraction of the training steps after which the cut is frozen (3,000 of 10,000 in the paper)."""
    min_interval: int = 8
    """Smallest number of steps between two split events; intervals double after each event."""
    growth: float = 3.0
    """Initial guess of the geometric growth of splits per event (solved so the target is met exactly)."""
    lods: int = 1
    """Number of nested cuts (levels of detail) trained jointly, 1..7."""
    lod_ratio: float = 4.0
    """Node count ratio between consecutive levels of detail."""
    box_dilation: float = 5e-4
    """Every cut box grows by this fraction of the asset diagonal on each side. Leaves around axis-aligned faces
    are otherwise flat (zero-length chords, which no network can learn); parents still contain their children."""


@dataclass
class TrainConfig:
    """Optimisation and sampling."""

    steps: int = 10000
    """Optimiser steps."""
    batch_size: int = 1 << 18
    """Segments per step."""
    learning_rate: float = 1e-2
    """Adam learning rate (constant until ``lr_decay_start``)."""
    lr_decay_start: float = 1.0
    """Fraction of the steps after which the learning rate decays exponentially, reaching ``learning_rate *
    lr_final_factor`` at the last step; 1.0 keeps it constant (the recipe). Decay starts no earlier than the
    freezing of the cut, so every split is still learnt at the full rate."""
    lr_final_factor: float = 0.1
    """Learning rate at the last step, as a fraction of ``learning_rate`` (used when ``lr_decay_start`` < 1)."""
    quantize_start: float = 0.5
    """With an int8 grid or MLP: fraction of the steps after which the forward pass sees the weights as the
    bundle will store them (fake quantization, straight-through gradients), so the optimiser learns around the
    rounding; never before the cut is frozen. 1.0 quantizes only at export."""
    adam_betas: tuple[float, float] = (0.9, 0.999)
    """Adam beta1, beta2."""
    adam_eps: float = 1e-8
    """Adam epsilon."""
    ray_box_scale: float = 1.5
    """Ray origins are uniform in the asset box scaled by this factor about its centre."""
    outside_rays: float = 0.0
    """Fraction of the training rays that come from outside like a camera's (origin uniform on a sphere around
    the asset, aimed at a point uniform in its box) instead of the recipe's distribution; 0 is the recipe.
    Outside-in rays see the surfaces a camera sees, the recipe's rays also the inside-out chords of bounces."""
    outside_ray_distance: float = 2.0
    """Radius of the outside rays' origin sphere, in multiples of the asset's bounding-sphere radius (> 1)."""
    min_survival: float = 0.005
    """Floor of the importance-sampling survival probability max(min_survival, e(node) / e_ref)."""
    survival_quantile: float = 1.0
    """e_ref is this quantile of the per-node errors: 1.0 is the recipe's e_max. Lower values keep every node
    above that quantile and raise the acceptance rate (fewer rays traced per kept sample), which is what bounds
    training speed on a CPU."""
    seed: int = 0
    """Seed of every random choice (rays, initialisation); equal seeds give equal bundles on one device."""
    device: str = "auto"
    """"auto" (CUDA when available), "cpu" or "cuda[:N]"."""
    mixed_precision: bool = True
    """Run the MLPs under bfloat16 autocast (fp32 weights, optimiser and losses) on CUDA, and on CPUs that multiply
    bf16 matrices natively (AMX or AVX512_BF16, see ``cpu_features``); ignored on other CPUs, where bf16 is emulated
    and slower. On an AMX CPU the matrix products of a step take 14 ms instead of 35 (docs/engine.md)."""
    threads: int = 0
    """CPU threads for PyTorch, the sampler and the oracle (0 = all cores)."""
    native_kernels: bool = True
    """Use the native CPU kernels (hash encoding, segment sampler) where built; off runs the PyTorch and numpy
    reference paths (for benchmarks side by side, and tests). The two draw different random rays."""
    held_out_rays: int = 1 << 15
    """Rays from the training distribution kept aside to measure accuracy at the end."""


@dataclass
class TargetConfig:
    """What a pipeline asks for instead of (or on top of) explicit sizes: a byte budget and a quality target."""

    max_bytes: int = 0
    """Largest bundle in bytes (0: no limit). Table size, then node count, are chosen to fit; always honoured."""
    target_flip: float = 0.0
    """Stop training once the mean LDR FLIP of the validation renders is at most this (0: train all steps)."""
    check_every: int = 250
    """Steps between two validation checks of ``target_flip`` (after the cut is frozen)."""
    validation_views: int = 3
    """Frame-filling cameras of the validation renders (also the quality report in the manifest)."""
    validation_width: int = 256
    """Width of the validation renders."""
    validation_height: int = 144
    """Height of the validation renders."""


@dataclass
class CompressConfig:
    """Everything that defines a compression job."""

    model: ModelConfig = field(default_factory=ModelConfig)
    cut: CutConfig = field(default_factory=CutConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)
    preset: str = "custom"
    """Name of the preset this configuration started from."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CompressConfig:
        model = dict(data.get("model", {}))
        grid, mlp = HashGridConfig(**model.pop("grid", {})), MLPConfig(**model.pop("mlp", {}))
        return cls(
            model=ModelConfig(grid=grid, mlp=mlp, **model),
            cut=CutConfig(**data.get("cut", {})),
            train=TrainConfig(**{k: tuple(v) if k == "adam_betas" else v for k, v in data.get("train", {}).items()}),  # type: ignore[arg-type]
            targets=TargetConfig(**data.get("targets", {})),
            preset=data.get("preset", "custom"),
        )


def _preset_fast() -> CompressConfig:
    # Sized for 2 CPU cores: a 100k-triangle asset trains in a few minutes; the paper's smallest table (2^14).
    # 2,100 steps take the time 1,500 took before the native sampler (1.43x samples/s); the decay and the
    # camera-like rays each lowered FLIP on the armadillo at 1.3 MB, and int8 weights at equal bytes lowered it
    # from 0.0189 to 0.0153 at 1.3 MB and from 0.0325 to 0.0287 at 124 kB; point normals then to 0.0240 at 124 kB
    # (docs/fidelity.md, "Results").
    return CompressConfig(
        model=ModelConfig(
            grid=HashGridConfig(log2_table_size=14), grid_precision="int8", mlp_precision="int8", point_normals=True
        ),
        cut=CutConfig(target_nodes=1243),
        train=TrainConfig(steps=2100, batch_size=1 << 14, survival_quantile=0.5, lr_decay_start=0.6, outside_rays=0.5),
        preset="fast",
    )


def _preset_balanced() -> CompressConfig:
    return CompressConfig(
        model=ModelConfig(
            grid=HashGridConfig(log2_table_size=18), grid_precision="int8", mlp_precision="int8", point_normals=True
        ),
        cut=CutConfig(target_nodes=10903),
        train=TrainConfig(steps=5000, batch_size=1 << 16, survival_quantile=0.5, lr_decay_start=0.6, outside_rays=0.5),
        preset="balanced",
    )


def _preset_paper() -> CompressConfig:
    # The recipe's exact configuration; meant for a GPU.
    return CompressConfig(preset="paper")


def _preset_tiny() -> CompressConfig:
    # For tests and smoke runs: seconds on a CPU, still a real (if coarse) model.
    return CompressConfig(
        model=ModelConfig(grid=HashGridConfig(levels=6, log2_table_size=12), mlp=MLPConfig(width=32, hidden_layers=2)),
        cut=CutConfig(target_nodes=63, min_interval=4),
        train=TrainConfig(steps=150, batch_size=1 << 12, held_out_rays=1 << 12, survival_quantile=0.5),
        preset="tiny",
    )


PRESETS = {"tiny": _preset_tiny, "fast": _preset_fast, "balanced": _preset_balanced, "paper": _preset_paper}


def preset(name: str) -> CompressConfig:
    """A fresh configuration for the named preset."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
