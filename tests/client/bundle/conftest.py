"""A small bundle built without training: a hand-made model header, random fp16 weights, five cut nodes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from nbvh.client.bundle import ModelHeader, write_bundle
from nbvh.client.bundle import format as fmt
from nbvh.proto.manifest import Accuracy, BundleManifest, LodCut, OutputHead
from tests.support.bundles import tiny_model_header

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


@pytest.fixture
def parts() -> SimpleNamespace:
    header = small_header()
    return SimpleNamespace(
        manifest=small_manifest(header),
        header=header,
        nodes=small_nodes(),
        tensors=small_tensors(header),
        onnx=ONNX_STANDIN,
    )


@pytest.fixture
def bundle_path(tmp_path, parts):
    path = tmp_path / "small.nbvh"
    write_bundle(path, parts.manifest, parts.header, parts.nodes, parts.tensors, parts.onnx)
    return path


@pytest.fixture
def bundle_bytes(bundle_path) -> bytes:
    return bundle_path.read_bytes()
