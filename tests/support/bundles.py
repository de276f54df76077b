"""The tiny model the bundle, runtime and parity tests build their bundles around: 2 grid levels x 2 features,
a 2^6 table, an 8-wide MLP; every test overrides what it is about (LoDs, nodes, dtypes, the normalisation box)."""

from __future__ import annotations

from typing import Any

import numpy as np

from nbvh.client.bundle import ModelHeader, weight_layout


def tiny_model_header(**overrides: Any) -> ModelHeader:
    """A :class:`ModelHeader` with its tensor table laid out; keyword arguments replace the defaults."""
    fields: dict[str, Any] = dict(
        levels=2,
        features_per_level=2,
        log2_table_size=6,
        base_resolution=4,
        per_level_scale=2.0,
        points_per_segment=3,
        mlp_width=8,
        mlp_hidden_layers=1,
        output_count=8,
        lod_count=1,
        node_count=5,
        norm_min=np.full(3, -0.1, np.float32),
        norm_max=np.full(3, 1.1, np.float32),
        depth_epsilon=0.01,
        normal_scale=10.0,
        self_hit_guard=0.2,
    )
    fields.update(overrides)
    header = ModelHeader(**fields)
    header.tensors, _ = weight_layout(header.expected_tensor_specs())
    return header
