"""The hash encoding against a direct, loop-by-loop reference implementation of its definition."""

import math

import numpy as np
import pytest
import torch

from nbvh.client.bundle import format as fmt
from nbvh.worker.engine.config import HashGridConfig, ModelConfig
from nbvh.worker.engine.model import HashGrid, NeuralBVHModel


def reference_encoding(x: np.ndarray, table: np.ndarray, config: HashGridConfig) -> np.ndarray:
    levels = fmt.grid_levels(config.levels, config.log2_table_size, config.base_resolution, config.per_level_scale)
    out = []  # the loops are the point: one corner at a time, straight from the definition
    for p in x:
        feats = []
        for lv in levels:
            pos = np.clip(p, 0, 1) * (lv.resolution - 1)
            cell = np.clip(np.floor(pos), 0, lv.resolution - 2)
            frac = pos - cell
            acc = np.zeros(table.shape[1])
            for c in range(8):
                b = [(c >> a) & 1 for a in range(3)]
                ix, iy, iz = (int(cell[a]) + b[a] for a in range(3))
                if lv.dense:
                    idx = ix + iy * lv.resolution + iz * lv.resolution**2
                else:
                    idx = (ix * 1 ^ iy * 2654435761 ^ iz * 805459861) % (1 << config.log2_table_size)
                w = math.prod(frac[a] if b[a] else 1 - frac[a] for a in range(3))
                acc += w * table[lv.entry_offset + idx]
            feats.append(acc)
        out.append(np.concatenate(feats))
    return np.array(out)


CONFIG = HashGridConfig(levels=5, features_per_level=2, log2_table_size=10, base_resolution=4, per_level_scale=2.0)


@pytest.mark.parametrize("fused", [True, False])
def test_encoding_matches_reference(fused):
    grid = HashGrid(CONFIG)
    grid.use_fused = fused
    with torch.no_grad():
        grid.table.uniform_(-1, 1)
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.random((40, 3)), [[0, 0, 0], [1, 1, 1], [1, 0, 0.5]]]).astype(np.float32)
    got = grid(torch.from_numpy(x)).detach().numpy()
    want = reference_encoding(x.astype(np.float64), grid.table.detach().numpy().astype(np.float64), CONFIG)
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_levels_dense_then_hashed():
    levels = fmt.grid_levels(CONFIG.levels, CONFIG.log2_table_size, CONFIG.base_resolution, CONFIG.per_level_scale)
    assert [lv.resolution for lv in levels] == [4, 8, 16, 32, 64]
    assert [lv.dense for lv in levels] == [True, True, False, False, False]  # 16^3 = 4096 > 1024
    assert levels[-1].entry_offset == 64 + 512 + 2 * 1024


def test_fused_gradient_equals_autograd_reference():
    grid = HashGrid(CONFIG)
    x = torch.rand(500, 3)
    g = torch.randn(500, CONFIG.levels * CONFIG.features_per_level)
    grads = []
    for fused in (True, False):
        grid.use_fused = fused
        grid.table.grad = None
        grid(x).backward(g)
        grads.append(grid.table.grad.clone())
    torch.testing.assert_close(grads[0], grads[1], atol=1e-5, rtol=1e-5)


def test_parameter_counts_match_the_recipe():
    for log2, grid_params in ((18, 5_392_384), (14, 411_648)):
        model = NeuralBVHModel(ModelConfig(grid=HashGridConfig(log2_table_size=log2)), np.zeros(3), np.ones(3))
        assert model.grid.table.numel() == grid_params
        assert sum(layer.weight.numel() for layer in model.layers) == 96 * 64 + 3 * 64 * 64 + 64 * 8


def test_native_fake_quantization_is_the_reference_bit_for_bit():
    from nbvh.worker.engine import quantize as qz
    from nbvh.worker.engine.model import _hashgrid_cpu

    grid = HashGrid(CONFIG)
    with torch.no_grad():
        grid.table.uniform_(-1, 1)
        grid.table[: grid.entries[0]] = 0.0  # an all-zero level gets scale 1
    want = qz.fake_quantize_grid(grid.table, grid.entries).detach()
    got = torch.empty_like(want)
    _hashgrid_cpu.fake_quantize_grid(grid.table.detach().numpy(), grid._entries_arr.numpy(), 2, got.numpy())
    assert torch.equal(got, want)


@pytest.mark.parametrize("quantized", [False, True])
def test_point_sets_encode_as_their_concatenation_and_grads_match_autograd(quantized):
    grid = HashGrid(CONFIG)
    grid.fake_quantize = quantized
    with torch.no_grad():
        grid.table.uniform_(-1, 1)
    xs = (torch.rand(300, 3), torch.rand(120, 3))
    g = (torch.randn(300, 10), torch.randn(120, 10))
    results = []
    for fused, sets in ((True, True), (True, False), (False, True)):
        grid.use_fused = fused
        grid.table.grad = None
        if sets:
            out = torch.cat(grid.encode_sets(*xs))
        else:
            out = grid(torch.cat(xs))
        out.backward(torch.cat(g))
        results.append((out.detach(), grid.table.grad.clone()))
    # Two sets through one native pass: the very bits of one set made of both (same accumulation order)...
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])
    # ...and, fake quantization included, PyTorch autograd's values and straight-through gradient.
    torch.testing.assert_close(results[0][0], results[2][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(results[0][1], results[2][1], atol=1e-5, rtol=1e-5)


def test_a_point_set_without_gradient_adds_nothing():
    grid = HashGrid(CONFIG)
    xs = (torch.rand(50, 3), torch.rand(40, 3))
    grid.encode_sets(*xs)[0].sum().backward()
    first = grid.table.grad.clone()
    grid.table.grad = None
    grid(xs[0]).sum().backward()
    assert torch.equal(first, grid.table.grad)


@pytest.mark.parametrize("features", [4, 2])
def test_vector_forward_kernel_is_the_scalar_kernel_bit_for_bit(features):
    from nbvh.worker.engine.model import _hashgrid_cpu

    if not _hashgrid_cpu.has_vector_kernels():
        pytest.skip("no AVX-512 on this CPU: the scalar kernel is the only one")
    config = HashGridConfig(levels=6, features_per_level=features, log2_table_size=10, base_resolution=4)
    grid = HashGrid(config)
    with torch.no_grad():
        grid.table.uniform_(-1, 1)
    # Blocks of 16 and a tail; corners and faces of the cube, points outside it, a NaN, signed zeros.
    x = torch.rand(16 * 40 + 5, 3)
    special = [[0, 0, 0], [1, 1, 1], [-0.1, 1.2, 0.5], [0.5, float("nan"), 0.2], [-0.0, 0.9999999, 1e-9]]
    special += [[0.25, 0.5, 0.75], [1e-30, 1 - 1e-7, 0.5], [2.0, -3.0, 0.0]]
    x[:8] = torch.tensor(special)
    outs = []
    for vector in (False, True):
        out = np.empty((len(x), config.levels * features), np.float32)
        _hashgrid_cpu.encode_forward(
            x.numpy(), grid.table.detach().numpy(), grid.level_table.numpy(), 10, 2, out, vector
        )
        outs.append(out)
    np.testing.assert_array_equal(outs[0], outs[1])  # NaN where NaN, else identical bits
    assert outs[0].tobytes() == outs[1].tobytes()
