"""NerfLoss: the batched per-sample SILog / density BCE / Gaussian terms against the per-sample loop they
replace (``per_sample_mean`` over ``silog_loss`` / ``density_bce_loss``, kept here as the slow reference):
same values and gradients to float32 rounding, at batch 1 and above, with empty samples, without host syncs."""

from __future__ import annotations


import pytest
import torch

from hybridocc.losses import density_bce_loss, per_sample_mean, silog_loss
from hybridocc.model.nerf import NerfLevelOutput, NerfLoss
from hybridocc.model.nerf.loss import density_bce_per_sample, mean_per_sample, silog_per_sample
from hybridocc.model.outputs import BranchLoss
from tests.helpers.sync_counter import SYNC_METHODS, count_host_syncs

VOXEL = 0.4


def reference_loss(loss: NerfLoss, o: NerfLevelOutput, b: int) -> BranchLoss:
    """NerfLoss as a loop: one boolean selection per sample and term (per_sample_mean)."""
    depth = per_sample_mean(lambda p, t: silog_loss(p, t, lam=loss.silog_lambda), o.ray_batch, b,
                            o.depth_pred, o.depth_target)
    bce = per_sample_mean(lambda s_, t: density_bce_loss(s_, o.voxel_size, t), o.bce_batch, b,
                          o.bce_sigma, o.bce_target)
    terms = {"silog": depth.detach(), "bce": bce.detach()}
    value = loss.depth_weight * depth + loss.bce_weight * bce
    dist = o.gaussian_distance()
    if dist is not None:
        extra = loss.gaussian_weight * per_sample_mean(lambda d: d.mean() if d.numel() else d.sum(), o.ray_batch, b, dist)
        terms["gauss"] = extra.detach()
        value = value + extra
    return BranchLoss(value, terms)


def level_output(b: int, rays=(30, 0, 7), voxels=(20, 11, 0), gaussians: bool = False, seed: int = 0,
                 dtype=torch.float32) -> NerfLevelOutput:
    """A NerfLevelOutput with rays[i] rays and voxels[i] BCE voxels in sample i (interleaved, not sorted),
    some LiDAR targets 0 (unsupervised by SILog), densities from 0 to large."""
    g = torch.Generator().manual_seed(seed)
    rb = torch.cat([torch.full((r,), i, dtype=torch.long) for i, r in enumerate(rays[:b])])
    vb = torch.cat([torch.full((v,), i, dtype=torch.long) for i, v in enumerate(voxels[:b])])
    rb, vb = rb[torch.randperm(rb.numel(), generator=g)], vb[torch.randperm(vb.numel(), generator=g)]
    r, q, s = rb.numel(), vb.numel(), 8
    target = torch.rand(r, generator=g, dtype=dtype) * 30 + 0.5
    target[torch.rand(r, generator=g) < 0.15] = 0.0
    pred = (target * torch.exp(0.3 * torch.randn(r, generator=g, dtype=dtype))).requires_grad_()
    sigma = (torch.rand(q, generator=g, dtype=dtype) * 5.0).requires_grad_()
    bce_target = (torch.rand(q, generator=g) < 0.5).to(dtype)
    means = (torch.rand(r, 4, generator=g, dtype=dtype) * 30).requires_grad_() if gaussians else None
    t = torch.sort(torch.rand(r, s, generator=g, dtype=dtype), dim=1).values
    return NerfLevelOutput(
        level=0, depth_pred=pred, depth_target=target, ray_batch=rb, ray_camera=torch.zeros_like(rb),
        ray_pixel=torch.zeros(r, 2, dtype=dtype), t=t, weights=torch.zeros(r, s, dtype=dtype),
        sigma=torch.zeros(r, s, dtype=dtype), bce_sigma=sigma, bce_target=bce_target, bce_batch=vb,
        bce_camera=torch.zeros_like(vb), bce_voxel=torch.zeros_like(vb), voxel_size=VOXEL,
        gaussian_means=means, gaussian_stds=None if means is None else torch.ones_like(means))


def _leaves(o: NerfLevelOutput) -> list[torch.Tensor]:
    return [x for x in (o.depth_pred, o.bce_sigma, o.gaussian_means) if x is not None]


@pytest.mark.parametrize("b", [1, 2, 3])
@pytest.mark.parametrize("gaussians", [False, True])
def test_batched_loss_matches_the_per_sample_loop(b, gaussians):
    loss = NerfLoss(silog_lambda=0.85, depth_weight=1.3, bce_weight=0.7, gaussian_weight=0.05)
    o = level_output(b, gaussians=gaussians, seed=b)
    new, ref = loss(o, b), reference_loss(loss, o, b)
    assert set(new.terms) == set(ref.terms) == ({"silog", "bce", "gauss"} if gaussians else {"silog", "bce"})
    for name in ref.terms:
        assert new.terms[name].dtype == ref.terms[name].dtype == torch.float32
        torch.testing.assert_close(new.terms[name], ref.terms[name], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(new.value, ref.value, rtol=1e-6, atol=1e-7)
    g_new = torch.autograd.grad(new.value, _leaves(o))
    g_ref = torch.autograd.grad(ref.value, _leaves(o))
    for x, y in zip(g_new, g_ref):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-8)


def test_per_sample_values_one_by_one():
    """Each entry is the scalar loss of its own sample's rows; empty samples give 0 (with a gradient path)."""
    o = level_output(3, rays=(12, 0, 9), voxels=(0, 6, 5), seed=4)
    silog = silog_per_sample(o.depth_pred, o.depth_target, o.ray_batch, 3, lam=0.5)
    bce = density_bce_per_sample(o.bce_sigma, VOXEL, o.bce_target, o.bce_batch, 3)
    mean = mean_per_sample(o.depth_target, o.ray_batch, 3)
    assert silog.shape == bce.shape == mean.shape == (3,)
    for i in range(3):
        r, v = o.ray_batch == i, o.bce_batch == i
        torch.testing.assert_close(silog[i], silog_loss(o.depth_pred[r], o.depth_target[r], lam=0.5), rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(bce[i], density_bce_loss(o.bce_sigma[v], VOXEL, o.bce_target[v]), rtol=1e-6, atol=1e-7)
        want = o.depth_target[r].mean() if r.any() else torch.tensor(0.0)
        torch.testing.assert_close(mean[i], want, rtol=1e-6, atol=1e-7)
    assert silog[1].item() == 0.0 and bce[0].item() == 0.0
    (silog.sum() + bce.sum()).backward()
    assert torch.isfinite(o.depth_pred.grad).all() and torch.isfinite(o.bce_sigma.grad).all()
    # an unsupervised ray (target 0) gets no gradient, nor does a ray of another sample through sample 0's entry
    assert (o.depth_pred.grad[o.depth_target == 0] == 0).all()


def test_float64_outputs_and_no_rays_at_all():
    o = level_output(2, rays=(0, 0), voxels=(3, 0), seed=1, dtype=torch.float64)
    new, ref = NerfLoss()(o, 2), reference_loss(NerfLoss(), o, 2)
    assert new.value.dtype == torch.float32 and new.terms["silog"].item() == 0.0
    torch.testing.assert_close(new.value, ref.value.float(), rtol=1e-6, atol=1e-7)
    new.value.backward()
    assert o.bce_sigma.grad is not None


def test_no_host_sync_and_no_python_loop_over_samples():
    """The batched terms read nothing to the host (the loop's boolean selections did, one per sample)."""
    o = level_output(3, gaussians=True, seed=7)
    with count_host_syncs(methods=SYNC_METHODS + ("nonzero",)) as calls:
        NerfLoss()(o, 3).value.backward()
    assert not calls, dict(calls)


def test_bad_inputs():
    o = level_output(2)
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        silog_per_sample(o.depth_pred, o.depth_target, o.ray_batch, 0)
    with pytest.raises(ValueError, match=r"target must be \(\d+,\) like sample"):
        silog_per_sample(o.depth_pred, o.depth_target[:-1], o.ray_batch, 2)
    with pytest.raises(ValueError, match="sample must be a \\(M,\\) integer"):
        silog_per_sample(o.depth_pred, o.depth_target, o.ray_batch.float(), 2)
    with pytest.raises(ValueError, match="lam must be in"):
        silog_per_sample(o.depth_pred, o.depth_target, o.ray_batch, 2, lam=1.5)
    with pytest.raises(ValueError, match="voxel_size must be > 0"):
        density_bce_per_sample(o.bce_sigma, 0.0, o.bce_target, o.bce_batch, 2)
    with pytest.raises(ValueError, match=r"values must be \(\d+,\) like sample"):
        mean_per_sample(torch.zeros(3, 2), torch.zeros(3, dtype=torch.long), 1)
