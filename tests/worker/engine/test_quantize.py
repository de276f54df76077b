"""int8 storage of the weights (format 1.2): the quantization rule, straight-through gradients, and that
quantization-aware training switches on where the configuration says."""

import numpy as np
import pytest
import torch

from nbvh.worker.engine import quantize as qz
from nbvh.worker.engine.config import HashGridConfig, MLPConfig, ModelConfig, TrainConfig
from nbvh.worker.engine.model import NeuralBVHModel
from nbvh.worker.engine.trainer import quantize_start_step


def test_grid_scales_are_the_per_level_per_feature_maximum_over_127():
    table = torch.zeros(7, 2)
    table[:3] = torch.tensor([[0.5, -2.0], [-1.27, 0.1], [0.2, 0.3]])
    table[3:] = torch.tensor([[0.0, 4.0], [0.0, -1.0], [0.0, 0.5], [0.0, 0.0]])
    scales = qz.grid_scales(table, [3, 4])
    torch.testing.assert_close(scales, torch.tensor([[1.27 / 127, 2.0 / 127], [1.0, 4.0 / 127]]))
    q, stored = qz.int8_grid(table, [3, 4])
    assert q.dtype == np.int8 and stored.dtype == np.float32
    np.testing.assert_array_equal(q[:, 1], [-127, 6, 19, 127, -32, 16, 0])  # round(v / scale)
    assert (q[3:, 0] == 0).all()  # an all-zero group gets scale 1 and stays exactly zero


def test_round_trip_error_is_at_most_half_a_step():
    torch.manual_seed(0)
    weight = torch.randn(16, 40)
    q, scales = qz.int8_rows(weight)
    assert np.abs(q).max() == 127 and (np.abs(q) == 127).any(axis=1).all()  # every row uses its full range
    error = np.abs(q * scales - weight.numpy())
    assert (error <= scales / 2 * (1 + 1e-6)).all()


def test_fake_quantize_passes_gradients_straight_through():
    x = torch.randn(5, 3, requires_grad=True)
    weights = torch.randn(5, 3)
    y = qz.fake_quantize_rows(x)
    (y * weights).sum().backward()
    torch.testing.assert_close(x.grad, weights)
    q, scales = qz.int8_rows(x)
    torch.testing.assert_close(y.detach(), torch.from_numpy(q.astype(np.float32) * scales))


@pytest.mark.parametrize("grid,mlp", [("int8", "fp16"), ("fp16", "int8"), ("int8", "int8")])
def test_quantization_aware_forward_is_what_the_bundle_stores(grid, mlp):
    config = ModelConfig(
        grid=HashGridConfig(levels=3, log2_table_size=8, base_resolution=4),
        mlp=MLPConfig(width=16, hidden_layers=2),
        grid_precision=grid,
        mlp_precision=mlp,
    )
    torch.manual_seed(1)
    lo, hi = np.zeros(3), np.ones(3)
    model = NeuralBVHModel(config, lo, hi)
    with torch.no_grad():
        model.grid.table.uniform_(-0.3, 0.3)
    entry, exit_ = torch.rand(300, 3), torch.rand(300, 3)
    with torch.no_grad():
        plain = model(entry, exit_)
        model.set_quantization_aware(True)
        seen = model(entry, exit_)
        stored = NeuralBVHModel(config, lo, hi)
        stored.load_stored(model.stored_tensors())
        reloaded = stored(entry, exit_)
    # Equal up to float32 rounding; a part stored as fp16 is rounded in the bundle only (not fake-quantized).
    tolerance = 1e-5 if grid == mlp == "int8" else 2e-3
    torch.testing.assert_close(seen, reloaded, atol=tolerance, rtol=tolerance)
    assert (seen - plain).abs().max() > 1e-6  # the rounding is visible, so the optimiser can learn around it


def test_quantization_aware_training_starts_after_the_cut_is_frozen():
    tc = TrainConfig(steps=1000, quantize_start=0.5)
    assert quantize_start_step(1000, 300, tc) == 500
    assert quantize_start_step(1000, 700, tc) == 700
    assert quantize_start_step(1000, 300, TrainConfig(quantize_start=1.0)) == 1000


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match=r"model\.grid_precision must be one of fp16, int8"):
        NeuralBVHModel(ModelConfig(grid_precision="int4"), np.zeros(3), np.ones(3))


@pytest.mark.parametrize("shape", [(64, 96), (8, 64), (3, 32)])
def test_native_row_fake_quantization_is_the_reference_bit_for_bit(shape):
    from nbvh.worker.engine.model import fake_quantize_rows

    weight = torch.nn.Parameter(torch.randn(shape))
    with torch.no_grad():
        weight[1] = 0.0  # an all-zero row gets scale 1
    grad = torch.randn(shape)
    want, got = qz.fake_quantize_rows(weight), fake_quantize_rows(weight)
    assert torch.equal(got, want)
    # Straight through: the gradient reaches the float weights unchanged, as autograd's through the reference.
    assert torch.equal(torch.autograd.grad(got, weight, grad)[0], torch.autograd.grad(want, weight, grad)[0])
