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
