"""The tiny model the bundle, runtime and parity tests build their bundles around: 2 grid levels x 2 features,
a 2^6 table, an 8-wide MLP; every test overrides what it is about (LoDs, nodes, dtypes, the normalisation box).
Also the small five-node bundle the codec tests and the fuzzing seeds start from (built without training)."""

from __future__ import annotations

from typing import Any

import numpy as np

from nbvh.client.bundle import ModelHeader, weight_layout, write_bundle
from nbvh.client.bundle import format as fmt
from nbvh.proto.manifest import Accuracy, BundleManifest, LodCut, OutputHead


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


ONNX_STANDIN = b"not really ONNX: the codec stores these bytes verbatim" * 3
"""The codec treats the ONNX section as opaque bytes, so its tests need no graph (and no nbvh.worker)."""


def small_header() -> ModelHeader:
    return tiny_model_header(lod_count=2)


def small_nodes() -> np.ndarray:
    """Root 0 -> (1, 2) at LoD 0; node 2 -> (3, 4) at LoD 1 (so node 2 is a leaf at LoD 0 only)."""
    nodes = np.zeros(5, fmt.NODE_DTYPE)
    boxes = [
        ((0, 0, 0), (1, 1, 1)),
        ((0, 0, 0), (0.5, 1, 1)),
        ((0.5, 0, 0), (1, 1, 1)),
        ((0.5, 0, 0), (1, 0.5, 1)),
        ((0.5, 0.5, 0), (1, 1, 1)),
    ]
    for i, (lo, hi) in enumerate(boxes):
        nodes[i]["bmin"], nodes[i]["bmax"] = lo, hi
    nodes["child"] = [1, 0, 3, 0, 0]
    nodes["lod"] = [0, 0, 0, 1, 1]
    return nodes


def small_manifest(header: ModelHeader) -> BundleManifest:
    man = BundleManifest(producer="nbvh tests", created_utc="2024-01-02T03:04:05Z", onnx_opset="18", node_count=5)
    man.source.name, man.source.sha256, man.source.format = "box.obj", "ab" * 32, "obj"
    man.source.triangles, man.source.vertices = 12, 8
    man.source.import_warnings.extend(["one", "two"])
    for box, (lo, hi) in (
        (man.asset_bounds, ((0, 0, 0), (1, 1, 1))),
        (man.normalization_bounds, (header.norm_min, header.norm_max)),
    ):
        box.min.x, box.min.y, box.min.z = map(float, lo)
        box.max.x, box.max.y, box.max.z = map(float, hi)
    g = man.model.grid
    g.levels, g.features_per_level, g.log2_table_size = header.levels, header.features_per_level, header.log2_table_size
    g.base_resolution, g.per_level_scale = header.base_resolution, header.per_level_scale
    man.model.mlp.width, man.model.mlp.hidden_layers = header.mlp_width, header.mlp_hidden_layers
    man.model.points_per_segment = header.points_per_segment
    man.model.parameter_count = 2**40 + 3  # a uint64 beyond 2^32: proto3 JSON writes it as a string
    man.outputs.extend(
        [
            OutputHead(name="visibility", channels=1, meaning="p(hit)"),
            OutputHead(name="depth", channels=1, meaning="fraction"),
            OutputHead(name="normal", channels=3, meaning="unit"),
            OutputHead(name="albedo", channels=3, meaning="linear rgb"),
        ]
    )
    man.lods.extend([LodCut(lod=0, node_count=3, leaf_count=2), LodCut(lod=1, node_count=5, leaf_count=3)])
    man.training.steps, man.training.seed, man.training.final_loss = 10, 7, 0.25
    man.training.final_losses.update({"vis": 0.125, "depth": 0.125})
    man.accuracy.append(Accuracy(rays=1000, hit_agreement=0.99, lod=1))
    return man


def small_tensors(header: ModelHeader, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, (t.rows, t.cols)).astype(np.float16) for t in header.tensors]


def small_bundle_bytes(seed: int = 0) -> bytes:
    """The small bundle of the codec tests as bytes (fuzzing seeds): 2 LoDs, 5 nodes, fp16 weights."""
    import tempfile
    from pathlib import Path

    header = small_header()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "small.nbvh"
        write_bundle(path, small_manifest(header), header, small_nodes(), small_tensors(header, seed), ONNX_STANDIN)
        return path.read_bytes()
