"""The exported ONNX graph: valid (onnx checker) and reproduced by onnxruntime within fp16 tolerance, for fp16
and int8 (format 1.2) storage."""

import numpy as np
import onnxruntime as ort
import pytest
import torch

from nbvh.client.bundle import ModelHeader
from nbvh.worker.engine.config import HashGridConfig, MLPConfig, ModelConfig, bundle_model_header
from nbvh.worker.engine.export_onnx import OPSET, build_graph, check_graph, tensor_names
from nbvh.worker.engine.model import NORMAL_SCALE, NeuralBVHModel


def header_for(model: NeuralBVHModel, config: ModelConfig, lo, hi) -> ModelHeader:
    header = bundle_model_header(
        config,
        norm_min=np.asarray(lo, np.float32),
        norm_max=np.asarray(hi, np.float32),
        depth_epsilon=1e-3,
        normal_scale=NORMAL_SCALE,
        self_hit_guard=0.2,
    )
    assert [(t.rows, t.cols) for t in header.tensors] == [t.shape for t in model.stored_tensors()]
    return header


@pytest.fixture(
    scope="module",
    params=[
        ModelConfig(grid=HashGridConfig(levels=4, log2_table_size=10, base_resolution=4)),
        ModelConfig(
            grid=HashGridConfig(levels=8, log2_table_size=14),
            mlp=MLPConfig(width=32, hidden_layers=2),
            points_per_segment=4,
        ),
        ModelConfig(grid=HashGridConfig(levels=4, log2_table_size=10, base_resolution=4), grid_precision="int8"),
        ModelConfig(
            grid=HashGridConfig(levels=8, log2_table_size=14),
            mlp=MLPConfig(width=32, hidden_layers=2),
            points_per_segment=4,
            grid_precision="int8",
            mlp_precision="int8",
        ),
        ModelConfig(grid=HashGridConfig(levels=4, log2_table_size=10, base_resolution=4), point_normals=True),
        ModelConfig(
            grid=HashGridConfig(levels=8, log2_table_size=14),
            mlp=MLPConfig(width=32, hidden_layers=2),
            grid_precision="int8",
            mlp_precision="int8",
            point_normals=True,
            point_normal_layers=1,
        ),
    ],
    ids=["small", "paper-like", "small-int8-grid", "paper-like-int8", "small-point-normals", "int8-point-normals"],
)
def exported(request):
    config = request.param
    torch.manual_seed(0)
    lo, hi = np.array([-1.0, -2.0, 0.5]), np.array([1.0, 1.0, 2.5])
    model = NeuralBVHModel(config, lo, hi)
    with torch.no_grad():
        model.grid.table.uniform_(-0.5, 0.5)  # far from the tiny init so the encoding matters
    header = header_for(model, config, lo, hi)
    graph = build_graph(header)
    tensors = model.stored_tensors()
    options = ort.SessionOptions()
    options.add_external_initializers(tensor_names(header), [ort.OrtValue.ortvalue_from_numpy(t) for t in tensors])
    session = ort.InferenceSession(graph.SerializeToString(), options, providers=["CPUExecutionProvider"])
    return model, header, graph, tensors, session, lo, hi


def test_graph_passes_the_onnx_checker(exported):
    _, _, graph, tensors, _, _, _ = exported
    check_graph(graph, tensors)
    assert graph.opset_import[0].version >= 18 == OPSET
    assert graph.ir_version == 8  # opset 18's, whatever onnx package wrote it (onnxruntime-web reads <= 13)
    assert all(init.data_location == 1 for init in graph.graph.initializer if init.name.startswith(("grid", "layer")))


def test_onnxruntime_reproduces_pytorch(exported):
    model, header, _, tensors, session, lo, hi = exported
    rng = np.random.default_rng(1)
    entry = rng.uniform(lo, hi, (2000, 3)).astype(np.float32)
    exit_ = rng.uniform(lo, hi, (2000, 3)).astype(np.float32)
    ort_out = dict(zip(("visibility", "depth", "normal", "albedo"), session.run(None, {"entry": entry, "exit": exit_})))
    with torch.no_grad():
        fp32 = model.decode(model(torch.from_numpy(entry), torch.from_numpy(exit_)))
        rounded = NeuralBVHModel(model.config, lo, hi)
        rounded.load_stored(tensors)
        fp16 = rounded.decode(rounded(torch.from_numpy(entry), torch.from_numpy(exit_)))
        model.set_quantization_aware(True)  # what quantization-aware training's forward pass sees
        seen = model.decode(model(torch.from_numpy(entry), torch.from_numpy(exit_)))
        model.set_quantization_aware(False)
    int8 = model.config.grid_precision == "int8" or model.config.mlp_precision == "int8"
    for name in ("visibility", "depth", "albedo"):
        # Exactly the stored weights: float32 rounding only.
        np.testing.assert_allclose(ort_out[name].reshape(fp16[name].shape), fp16[name].numpy(), atol=2e-5)
        # Against the fp32 training weights: within fp16 tolerance, int8's within its (coarser) step.
        np.testing.assert_allclose(
            ort_out[name].reshape(fp32[name].shape), fp32[name].numpy(), atol=3e-2 if int8 else 5e-3
        )
        # The fake-quantized forward pass is the stored network (fp16 layers round the same either way).
        np.testing.assert_allclose(
            ort_out[name].reshape(seen[name].shape),
            seen[name].numpy(),
            atol=2e-5 if model.config.mlp_precision == "int8" else 5e-3,
        )
    if model.config.point_normals:  # §7.5: the point MLP at the hit point the graph's own depth gives
        with torch.no_grad():
            seg = torch.from_numpy(exit_ - entry)
            length = seg.norm(dim=1, keepdim=True)
            depth = torch.from_numpy(ort_out["depth"])
            hit = torch.from_numpy(entry) + seg * (depth * (length + header.depth_epsilon) / length.clamp_min(1e-12))
            logits = torch.zeros(len(entry), 8)
            logits[:, 2:5] = rounded.point_normal_logits(hit)
            fp16["normal"] = rounded.decode(logits)["normal"]
    cos = (ort_out["normal"] * fp16["normal"].numpy()).sum(1)
    assert cos.min() > 0.9999
    assert [t.dtype for t in tensors[: header.network_tensor_count]] == (
        [np.dtype(np.int8) if model.config.grid_precision == "int8" else np.dtype(np.float16)]
        + [np.dtype(np.int8) if model.config.mlp_precision == "int8" else np.dtype(np.float16)]
        * (header.network_tensor_count - 1)
    )
