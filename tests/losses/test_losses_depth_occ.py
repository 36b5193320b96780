"""silog_loss, density_bce_loss."""

from __future__ import annotations

import math

import pytest
import torch

from hybridocc.losses import density_bce_loss, silog_loss


def test_silog_hand_value_and_invalid_pixels():
    pred = torch.tensor([2.0, 1.0, 9.0, 5.0])
    gt = torch.tensor([1.0, 1.0, 0.0, 3.0])
    valid = torch.tensor([True, True, True, False])
    # used pixels: d = [ln 2, 0]; mean d² = ln²2 / 2, mean d = ln 2 / 2
    expect = math.log(2) * math.sqrt(0.5 - 0.85 / 4)
    assert silog_loss(pred, gt, valid).item() == pytest.approx(expect, rel=1e-5)
    assert silog_loss(pred, gt, valid, scale=10.0).item() == pytest.approx(10 * expect, rel=1e-5)


def test_silog_scale_invariance_with_lambda_one():
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 3, 5, 7, generator=g) * 50 + 1
    pred = (gt * 3.7).requires_grad_(True)
    loss = silog_loss(pred, gt, lam=1.0)
    assert loss.item() < 1e-4
    (grad,) = torch.autograd.grad(loss, pred)
    assert torch.isfinite(grad).all()
    assert silog_loss(gt * 3.7, gt).item() > 0.1  # lam 0.85 is not fully scale invariant
    noisy = gt * torch.exp(0.3 * torch.randn(gt.shape, generator=g))
    assert silog_loss(noisy, gt, lam=1.0).item() > 0.1


def test_silog_no_valid_pixel_is_zero_with_grad():
    pred = torch.rand(4, requires_grad=True)
    loss = silog_loss(pred, torch.zeros(4))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(pred.grad, torch.zeros(4))
    with pytest.raises(ValueError, match="shape"):
        silog_loss(torch.ones(3), torch.ones(4))


def test_density_bce_matches_naive_formula_for_moderate_sigma():
    s = 0.5
    sigma = torch.tensor([0.2, 1.0, 3.0, 0.7, 6.0], dtype=torch.float64)
    y = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0])
    p = 1 - torch.exp(-sigma * s)
    naive = -(y * p.log() + (1 - y) * (1 - p).log()).mean()
    assert density_bce_loss(sigma.float(), s, y).item() == pytest.approx(naive.item(), rel=1e-4)


def test_density_bce_is_finite_at_extremes():
    sigma = torch.tensor([0.0, 0.0, 1e4, 1e4], requires_grad=True)
    y = torch.tensor([1.0, 0.0, 1.0, 0.0])
    loss = density_bce_loss(sigma, 0.5, y)
    (grad,) = torch.autograd.grad(loss, sigma)
    assert torch.isfinite(loss) and torch.isfinite(grad).all()
    assert grad[0] < 0          # occupied voxel at σ = 0 is pushed to higher density
    assert grad[1] > 0          # empty voxel: d/dσ (σ s) / N = 0.5 / 4
    assert grad[1].item() == pytest.approx(0.5 / 4)
    assert abs(grad[2].item()) < 1e-12  # p = 1 already
    # per-voxel losses: σ=0,y=1 -> -log(eps) ≈ 13.8; σ=0,y=0 -> 0; σ=1e4,y=1 -> 0; σ=1e4,y=0 -> 5000
    assert loss.item() == pytest.approx((-math.log(1e-6) + 0 + 0 + 5000) / 4, rel=1e-4)


def _silog_on_kept(pred, target, keep, lam=0.85):
    """Slow form: the SILog formula on the kept pixels only (boolean selection, then plain means)."""
    d = torch.log(pred[keep].double().clamp_min(1e-3)) - torch.log(target[keep].double())
    return math.sqrt(max(float(d.square().mean() - lam * d.mean().square()), 1e-12))


def test_silog_masked_form_matches_the_selection_and_nan_outside_is_harmless():
    g = torch.Generator().manual_seed(3)
    gt = torch.rand(3, 50, generator=g) * 40
    gt[gt < 8] = 0.0  # no LiDAR there
    pred = (gt + torch.rand(3, 50, generator=g) * 5 + 0.1).requires_grad_(True)
    valid = torch.rand(3, 50, generator=g) > 0.3
    keep = (gt > 0) & valid
    assert silog_loss(pred, gt, valid).item() == pytest.approx(_silog_on_kept(pred.detach(), gt, keep), rel=1e-5)
    # garbage where nothing is supervised changes neither the loss nor the gradient of the kept pixels
    wild = torch.where(keep, pred.detach(), torch.full_like(gt, float("nan"))).requires_grad_(True)
    (g_wild,) = torch.autograd.grad(silog_loss(wild, gt, valid), wild)
    (g_ref,) = torch.autograd.grad(silog_loss(pred, gt, valid), pred)
    assert torch.isfinite(g_wild).all() and torch.equal(g_wild[~keep], torch.zeros_like(g_wild[~keep]))
    torch.testing.assert_close(g_wild[keep], g_ref[keep])
