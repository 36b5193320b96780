"""Positional encoding values and the density fields against hand-written references."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from hybridocc.model.nerf import GaussianHead, PositionalEncoding, ResnetField, ResnetMLP, TinyField


def test_pe_dims_and_values():
    pe = PositionalEncoding(num_freqs=6)
    assert pe.out_dim == 39
    x = torch.tensor([[0.5, 0.0, 0.25]])
    out = pe(x)
    assert out.shape == (1, 39)
    torch.testing.assert_close(out[0, :3], x[0])
    # frequency k = 0 (pi): sines then cosines of the 3 coordinates
    torch.testing.assert_close(out[0, 3:6], torch.tensor([1.0, 0.0, math.sin(math.pi / 4)]))
    torch.testing.assert_close(out[0, 6:9], torch.tensor([0.0, 1.0, math.cos(math.pi / 4)]), atol=1e-6, rtol=0)
    # frequency k = 1 (2 pi)
    torch.testing.assert_close(out[0, 9:12], torch.tensor([0.0, 0.0, 1.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(out[0, 12:15], torch.tensor([-1.0, 1.0, 0.0]), atol=1e-6, rtol=0)
    # the last block is k = 5: cos(32 pi * 0.25) = cos(8 pi) = 1
    torch.testing.assert_close(out[0, 36:39], torch.tensor([1.0, 1.0, 1.0]), atol=1e-5, rtol=0)


def test_pe_scale_and_options():
    x = torch.randn(4, 5, 3) * 30
    torch.testing.assert_close(PositionalEncoding(6, scale=50.0)(x), PositionalEncoding(6)(x / 50.0))
    assert PositionalEncoding(4, include_input=False).out_dim == 24
    assert PositionalEncoding(4, include_input=False)(x).shape == (4, 5, 24)
    with pytest.raises(ValueError, match="last dim"):
        PositionalEncoding(6)(torch.zeros(2, 4))


def reference_resnet(mlp: ResnetMLP, f: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    x = e @ mlp.lin_in.weight.T + mlp.lin_in.bias
    for lf, blk in zip(mlp.lin_feat, mlp.blocks):
        x = x + f @ lf.weight.T + lf.bias
        h = torch.clamp(x, min=0) @ blk.fc0.weight.T + blk.fc0.bias
        x = x + torch.clamp(h, min=0) @ blk.fc1.weight.T + blk.fc1.bias
    return torch.clamp(x, min=0) @ mlp.lin_out.weight.T + mlp.lin_out.bias


def test_resnet_field_structure():
    torch.manual_seed(0)
    field = ResnetField(feat_dim=9, in_dim=39, width=32, num_blocks=3)
    mlp = field.mlp
    f, e = torch.randn(5, 7, 9), torch.randn(5, 7, 39)
    # zero-initialised fc1: every block starts as the identity
    x = mlp.lin_in(e) + sum(lf(f) for lf in mlp.lin_feat)
    torch.testing.assert_close(field.raw(f, e), mlp.lin_out(F.relu(x))[..., 0])
    for blk in mlp.blocks:
        torch.nn.init.normal_(blk.fc1.weight, std=0.1)
        torch.nn.init.normal_(blk.fc1.bias, std=0.1)
    raw = reference_resnet(mlp, f, e)[..., 0]
    torch.testing.assert_close(field.raw(f, e), raw)
    sigma = field(f, e)
    assert sigma.shape == (5, 7) and (sigma >= 0).all()
    torch.testing.assert_close(sigma, F.softplus(raw - 1.0))


def test_tiny_field_and_gaussian_head():
    torch.manual_seed(0)
    field = TinyField(feat_dim=4, in_dim=39, width=16, num_hidden=2)
    f, e = torch.randn(6, 4), torch.randn(6, 39)
    lin = [m for m in field.mlp.net if isinstance(m, torch.nn.Linear)]
    assert len(lin) == 3
    h = torch.cat([f, e], -1)
    for layer in lin[:-1]:
        h = torch.clamp(h @ layer.weight.T + layer.bias, min=0)
    raw = (h @ lin[-1].weight.T + lin[-1].bias)[..., 0]
    torch.testing.assert_close(field(f, e), F.softplus(raw - 1.0))
    head = GaussianHead(4, 39)
    assert torch.equal(head(f, e), torch.zeros(6, 2))  # zero-initialised output: start at the init means
    with pytest.raises(ValueError, match="features"):
        field(torch.randn(6, 5), e)
    with pytest.raises(ValueError, match="ResnetMLP"):
        ResnetMLP(4, 39)(torch.randn(3, 4), torch.randn(2, 39))


@pytest.mark.parametrize("rows", [1, 5, 4096 + 3])
def test_resnet_no_grad_path_matches_autograd_path(rows, monkeypatch):
    """The proposals' in-place, row-blocked no-grad path computes the same function as the autograd path
    (and as the hand-written reference), for any leading shape, across block boundaries."""
    import hybridocc.model.nerf.fields as fields

    monkeypatch.setattr(fields, "NO_GRAD_BLOCK_ROWS", 7)  # several blocks and a ragged last one
    torch.manual_seed(1)
    mlp = ResnetMLP(feat_dim=9, in_dim=39, width=32, num_blocks=3)
    for blk in mlp.blocks:  # non-identity blocks
        torch.nn.init.normal_(blk.fc1.weight, std=0.2)
        torch.nn.init.normal_(blk.fc1.bias, std=0.2)
    f, e = torch.randn(rows, 2, 9), torch.randn(rows, 2, 39)
    with_grad = mlp(f, e)
    assert with_grad.requires_grad
    with torch.no_grad():
        fast = mlp(f, e)
        ref = reference_resnet(mlp, f, e)
    assert fast.shape == (rows, 2, 1) and not fast.requires_grad
    torch.testing.assert_close(fast, with_grad.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    # the inputs are not modified in place
    torch.testing.assert_close(mlp(f, e), with_grad)


def test_resnet_no_grad_path_under_autocast():
    torch.manual_seed(2)
    mlp = ResnetMLP(feat_dim=9, in_dim=39, width=64, num_blocks=2)
    for blk in mlp.blocks:
        torch.nn.init.normal_(blk.fc1.weight, std=0.1)
    f, e = torch.randn(300, 9), torch.randn(300, 39)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        slow = mlp(f, e)
        with torch.no_grad():
            fast = mlp(f, e)
    assert fast.dtype == slow.dtype == torch.bfloat16
    exact = reference_resnet(mlp, f, e)
    scale = exact.abs().max()
    # both are bf16 computations of the same function (their roundings differ)
    assert (fast.float() - exact).abs().max() <= 0.05 * scale
    assert (slow.float() - exact).abs().max() <= 0.05 * scale
    with torch.no_grad(), pytest.raises(ValueError, match="dtype"):
        mlp(f.double(), e)
    with torch.no_grad():  # zero points: the normal path's empty result
        assert mlp(f[:0], e[:0]).shape == (0, 1)
