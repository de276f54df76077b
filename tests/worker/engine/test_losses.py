import torch

from nbvh.worker.engine.losses import segment_losses


def test_masked_heads_have_no_loss_and_no_gradient_on_misses():
    logits = torch.randn(6, 8, requires_grad=True)
    vis = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    depth = torch.rand(6)
    normal01 = torch.rand(6, 3)
    albedo = torch.rand(6, 3)
    losses = segment_losses(logits, vis, depth, normal01, albedo)
    for name in ("depth", "normal", "albedo"):
        assert (losses[name][vis == 0] == 0).all()
        assert (losses[name][vis == 1] > 0).all()
    sum(losses[n].sum() for n in ("depth", "normal", "albedo")).backward()
    assert (logits.grad[vis == 0] == 0).all()
    assert (logits.grad[vis == 1, 1:] != 0).any()


def test_loss_values():
    logits = torch.zeros(1, 8)  # sigmoid = 0.5 everywhere
    losses = segment_losses(
        logits, torch.ones(1), torch.tensor([0.25]), torch.full((1, 3), 0.6), torch.full((1, 3), 0.7)
    )
    torch.testing.assert_close(losses["visibility"], torch.tensor([0.693147]), atol=1e-5, rtol=0)
    torch.testing.assert_close(losses["depth"], torch.tensor([0.25]))
    torch.testing.assert_close(losses["normal"], torch.tensor([0.1]))  # |0.5 - 0.6| on the linearised output
    torch.testing.assert_close(losses["albedo"], torch.tensor([0.04 / 0.26]))  # (0.5-0.7)^2 / (0.25 + 0.01)
