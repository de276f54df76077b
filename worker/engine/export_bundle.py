"""Assemble a trained model and its cut into a .nbvh bundle."""

from __future__ import annotations

import datetime as dt
import os

import numpy as np

from nbvh.client.bundle import ModelHeader, write_bundle
from nbvh.proto.manifest import Accuracy, BundleManifest, LodCut, OutputHead, Quality
from nbvh.worker.engine.config import CompressConfig, bundle_model_header
from nbvh.worker.engine.export_onnx import OPSET, build_graph, check_graph
from nbvh.worker.engine.model import NORMAL_SCALE, OUTPUTS
from nbvh.worker.engine.trainer import TrainedModel

SELF_HIT_GUARD = 0.2
"""Reversed-chord hits closer to the origin than this fraction of the chord are rejected (recipe)."""
PRODUCER = "nbvh 0.1.0"

HEADS = [
    ("visibility", 1, "probability that the chord hits the asset; hit when > 0.5"),
    ("depth", 1, "t = t_enter + depth * (length + depth_epsilon) (from the exit for reversed chords)"),
    ("normal", 3, "unit shading normal (decoded from the linearised sigmoid)"),
    ("albedo", 3, "linear RGB base colour at the hit"),
]


def model_header(trained: TrainedModel, config: CompressConfig) -> tuple[ModelHeader, list[np.ndarray]]:
    tensors = trained.model.stored_tensors()
    tree, _ = trained.cut.tree()
    header = bundle_model_header(
        config.model,
        output_count=OUTPUTS,
        lod_count=trained.cut.lod_count,
        node_count=tree.node_count,
        norm_min=trained.norm_min.astype(np.float32),
        norm_max=trained.norm_max.astype(np.float32),
        depth_epsilon=float(trained.depth_epsilon),
        normal_scale=NORMAL_SCALE,
        self_hit_guard=SELF_HIT_GUARD,
        constant_albedo=trained.constant_albedo,
    )
    shapes = [(t.rows, t.cols) for t in header.tensors]
    if [a.shape for a in tensors] != shapes:
        raise RuntimeError(f"model tensors {[a.shape for a in tensors]} do not match the header's {shapes}")
    return header, tensors


def build_manifest(
    trained: TrainedModel,
    config: CompressConfig,
    header: ModelHeader,
    source: dict,
    asset_bounds: tuple[np.ndarray, np.ndarray],
    steps_done: int,
    accuracy: list[Accuracy] | None = None,
) -> BundleManifest:
    man = BundleManifest(
        producer=PRODUCER,
        onnx_opset=str(OPSET),
        created_utc=dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    )
    for k, v in source.items():
        if isinstance(v, list):
            getattr(man.source, k).extend(v)
        else:
            setattr(man.source, k, v)
    lo, hi = asset_bounds
    for box, (a, b) in ((man.asset_bounds, (lo, hi)), (man.normalization_bounds, (header.norm_min, header.norm_max))):
        box.min.x, box.min.y, box.min.z = map(float, a)
        box.max.x, box.max.y, box.max.z = map(float, b)
    g, m = config.model.grid, config.model.mlp
    man.model.grid.levels, man.model.grid.features_per_level = g.levels, g.features_per_level
    man.model.grid.log2_table_size, man.model.grid.base_resolution = g.log2_table_size, g.base_resolution
    man.model.grid.per_level_scale = g.per_level_scale
    man.model.mlp.width, man.model.mlp.hidden_layers = m.width, m.hidden_layers
    man.model.points_per_segment = config.model.points_per_segment
    man.model.parameter_count = trained.model.parameter_count()
    man.outputs.extend(OutputHead(name=n, channels=c, meaning=s) for n, c, s in HEADS)
    tree, _ = trained.cut.tree()
    for lod in range(header.lod_count):
        present = int((tree.lod <= lod).sum())
        man.lods.append(LodCut(lod=lod, node_count=present, leaf_count=len(tree.leaves(lod))))
    man.node_count = tree.node_count
    t = man.training
    t.steps, t.batch_size, t.seconds = steps_done, config.train.batch_size, trained.seconds
    t.device, t.seed, t.preset = trained.device, config.train.seed, config.preset
    t.final_loss = float(sum(trained.final_losses.values()))
    t.final_losses.update(trained.final_losses)
    t.config_json = config.to_json()
    if accuracy:
        man.accuracy.extend(accuracy)
    return man


def export_bundle(
    path: str | os.PathLike,
    trained: TrainedModel,
    config: CompressConfig,
    source: dict,
    asset_bounds: tuple[np.ndarray, np.ndarray],
    accuracy: list[Accuracy] | None = None,
    quality: Quality | None = None,
) -> int:
    """Write the bundle (validated ONNX graph included); returns its size in bytes."""
    header, tensors = model_header(trained, config)
    graph = build_graph(header)
    check_graph(graph, tensors)
    manifest = build_manifest(trained, config, header, source, asset_bounds, trained.steps_done, accuracy)
    if quality is not None:
        manifest.quality.CopyFrom(quality)
    return write_bundle(path, manifest, header, trained.cut.node_records(), tensors, graph.SerializeToString())
