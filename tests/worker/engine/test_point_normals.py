"""The point-normal MLP's one-pass training forward equals the two separate evaluations, values and gradients."""

import numpy as np
import pytest
import torch

from nbvh.worker.engine.config import HashGridConfig, MLPConfig, ModelConfig
from nbvh.worker.engine.model import NeuralBVHModel


@pytest.mark.parametrize("precision", ["fp16", "int8"])
def test_one_grid_pass_equals_two(precision):
    config = ModelConfig(
        grid=HashGridConfig(levels=3, log2_table_size=8, base_resolution=4),
        mlp=MLPConfig(width=16, hidden_layers=2),
        grid_precision=precision,
        mlp_precision=precision,
        point_normals=True,
    )
    torch.manual_seed(2)
    model = NeuralBVHModel(config, np.zeros(3), np.ones(3))
    with torch.no_grad():
        model.grid.table.uniform_(-0.3, 0.3)
    model.set_quantization_aware(precision == "int8")
    entry, exit_, hit = torch.rand(200, 3), torch.rand(200, 3), torch.rand(200, 3) * 1.2 - 0.1

    def grads(fn):
        model.zero_grad(set_to_none=True)
        logits, normals = fn()
        (logits.square().sum() + normals.square().sum()).backward()
        return logits.detach(), normals.detach(), [p.grad.clone() for p in model.parameters()]

    one = grads(lambda: model.forward_with_point_normals(entry, exit_, hit))
    two = grads(lambda: (model(entry, exit_), model.point_normal_logits(hit)))
    torch.testing.assert_close(one[0], two[0])
    torch.testing.assert_close(one[1], two[1])
    for a, b in zip(one[2], two[2]):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
