"""The ray terms of L_imp: free space (``loss.free_space_weight``: the ray samples in front of the LiDAR hit are
labelled empty) and surface (``loss.surface_weight``: the ray is opaque just behind the hit). Checked against
per-ray loops, for their gradients, for being off at the paper's default, and through the config into a
trained branch."""

from __future__ import annotations

import math

import pytest
import torch

from hybridocc.model.build import build_criterion, build_model
from hybridocc.model.nerf import NerfLevelOutput
from hybridocc.model.nerf.loss import NerfLoss, free_space_per_sample, surface_per_sample
from tests.helpers.nerf import small_branch, toy_batch, wall_branch, wall_depth_error, wall_scene
from tests.helpers.tiny import tiny_batch, tiny_config

pytestmark = pytest.mark.usefixtures("single_thread")  # tests/nerf/conftest.py


def free_space_loop(sigma, t, target, voxel, ray_sample, b, margin):
    """Per sample b: the mean of max(σ, 0)·voxel over every (ray, sample) of b with target > 0 and
    t < (1 - margin)·target, by explicit loops; 0 where there is none."""
    out = []
    for i in range(b):
        vals = []
        for r in range(t.shape[0]):
            if int(ray_sample[r]) != i or float(target[r]) <= 0:
                continue
            for s in range(t.shape[1]):
                if float(t[r, s]) < (1 - margin) * float(target[r]):
                    vals.append(max(float(sigma[r, s]), 0.0) * voxel)
        out.append(sum(vals) / len(vals) if vals else 0.0)
    return torch.tensor(out)


def level_output(b: int, rays=(30, 0, 7), seed: int = 0, s: int = 8) -> NerfLevelOutput:
    """rays[i] rays in sample i (interleaved), some without a LiDAR hit (target 0), S samples per ray at
    0..35 m with densities from below 0 (clamped) to 2.5, and a few BCE voxels."""
    g = torch.Generator().manual_seed(seed)
    rb = torch.cat([torch.full((r,), i, dtype=torch.long) for i, r in enumerate(rays[:b])])
    rb = rb[torch.randperm(rb.numel(), generator=g)]
    r = rb.numel()
    target = torch.rand(r, generator=g) * 30 + 0.5
    target[torch.rand(r, generator=g) < 0.15] = 0.0
    t = torch.sort(torch.rand(r, s, generator=g) * 35.0, dim=1).values
    sigma = (torch.rand(r, s, generator=g) * 3.0 - 0.5).requires_grad_()
    q = 10
    return NerfLevelOutput(
        level=0, depth_pred=(target + 1.0).requires_grad_(), depth_target=target, ray_batch=rb,
        ray_camera=torch.zeros_like(rb), ray_pixel=torch.zeros(r, 2), t=t, weights=torch.zeros(r, s), sigma=sigma,
        bce_sigma=torch.rand(q, generator=g), bce_target=(torch.rand(q, generator=g) < 0.5).float(),
        bce_batch=torch.arange(q) % b, bce_camera=torch.zeros(q, dtype=torch.long),
        bce_voxel=torch.zeros(q, dtype=torch.long), voxel_size=0.4)


@pytest.mark.parametrize("margin", [0.0, 0.05, 0.3])
def test_free_space_matches_the_loop(margin):
    o = level_output(3)
    got = free_space_per_sample(o.sigma, o.t, o.depth_target, o.voxel_size, o.ray_batch, 3, margin).detach()
    want = free_space_loop(o.sigma.detach(), o.t, o.depth_target, o.voxel_size, o.ray_batch, 3, margin)
    assert got.shape == (3,)
    assert torch.allclose(got, want, atol=1e-6)
    assert float(got[1]) == 0.0  # sample 1 has no rays
    assert float(got[0]) > 0 and float(got[2]) > 0


def test_only_the_densities_in_front_of_the_hit_get_a_gradient():
    o = level_output(2, rays=(12, 9), seed=1)
    margin = 0.05
    free_space_per_sample(o.sigma, o.t, o.depth_target, o.voxel_size, o.ray_batch, 2, margin).sum().backward()
    grad = o.sigma.grad
    front = (o.t < (1 - margin) * o.depth_target[:, None]) & (o.depth_target[:, None] > 0) & (o.sigma > 0)
    assert front.any() and (~front).any()
    assert bool((grad[front] > 0).all())  # pushes σ down where the ray must be free
    assert bool((grad[~front] == 0).all())  # behind the hit, at the hit margin, unsupervised rays, σ < 0


def test_nerf_loss_adds_the_term_only_when_weighted():
    o = level_output(3)
    paper, weighted = NerfLoss(), NerfLoss(free_space_weight=2.0, ray_margin=0.1)
    base = paper(o, 3)
    assert "free" not in base.terms
    out = weighted(o, 3)
    free = free_space_per_sample(o.sigma, o.t, o.depth_target, o.voxel_size, o.ray_batch, 3, 0.1).mean()
    assert torch.allclose(out.terms["free"], free)
    assert torch.allclose(out.value, base.value + 2.0 * free)
    with pytest.raises(ValueError, match="ray_margin"):
        NerfLoss(ray_margin=1.0)
    with pytest.raises(ValueError, match="margin"):
        free_space_per_sample(o.sigma, o.t, o.depth_target, o.voxel_size, o.ray_batch, 3, -0.1)
    with pytest.raises(ValueError, match=r"\(R, S\)"):
        free_space_per_sample(o.sigma[:, :3], o.t, o.depth_target, o.voxel_size, o.ray_batch, 3)


def test_free_space_lowers_the_density_in_front_of_the_hits_of_a_trained_branch():
    """A few steps of the branch's own loss with and without the term, from the same init: the term lowers
    the mean density in front of the LiDAR hits (what it is for)."""
    batch = toy_batch()
    front_sigma = {}
    for w in (0.0, 5.0):
        torch.manual_seed(0)
        branch = small_branch("uniform").train()
        branch.loss = NerfLoss(free_space_weight=w)
        opt = torch.optim.Adam(branch.parameters(), lr=1e-2)
        for step in range(12):
            out = branch.forward_level(1, **batch, generator=torch.Generator().manual_seed(step))
            value = branch.loss(out, 2).value
            opt.zero_grad()
            value.backward()
            opt.step()
        out = branch.forward_level(1, **batch, generator=torch.Generator().manual_seed(99))
        front = (out.t < 0.95 * out.depth_target[:, None]) & (out.depth_target[:, None] > 0)
        front_sigma[w] = float(out.sigma.detach()[front].mean())
    assert front_sigma[5.0] < 0.7 * front_sigma[0.0]


def test_config_sets_the_branch_loss_and_the_criterion_reports_the_term():
    cfg = tiny_config("loss.free_space_weight=0.5", "loss.surface_weight=0.25", "loss.ray_margin=0.1")
    torch.manual_seed(0)
    model = build_model(cfg)
    loss = model.branch.loss
    assert (loss.free_space_weight, loss.surface_weight, loss.ray_margin) == (0.5, 0.25, 0.1)
    paper = build_model(tiny_config()).branch.loss
    assert paper.free_space_weight == 0.0 and paper.surface_weight == 0.0  # the paper's L_imp by default
    model.train()
    batch = tiny_batch()
    terms = build_criterion(cfg)(model(batch), batch)
    assert {"free_2", "free_3", "free_4", "surface_2", "surface_4"} <= set(terms), sorted(terms)
    assert torch.isfinite(terms["total"])


def surface_loop(weights, t, target, inside, ray_sample, b, margin, eps=1e-4):
    """Per sample b: the mean over its rays with a hit inside the grid of -log(max(Σ w_i [t_i <= (1 + m) d], eps))."""
    out = []
    for i in range(b):
        vals = []
        for r in range(t.shape[0]):
            if int(ray_sample[r]) != i or float(target[r]) <= 0 or not bool(inside[r]):
                continue
            bound = (1 + margin) * float(target[r])
            a = sum(float(weights[r, s]) for s in range(t.shape[1]) if float(t[r, s]) <= bound)
            vals.append(-math.log(min(max(a, eps), 1.0)))
        out.append(sum(vals) / len(vals) if vals else 0.0)
    return torch.tensor(out)


def _weights(o, seed=3):
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(o.t.shape, generator=g)
    w = w / w.sum(1, keepdim=True) * torch.rand(o.t.shape[0], 1, generator=g)  # each ray sums to < 1
    inside = torch.rand(o.t.shape[0], generator=g) < 0.8
    return w.requires_grad_(), inside


@pytest.mark.parametrize("margin", [0.0, 0.05, 0.3])
def test_surface_matches_the_loop(margin):
    o = level_output(3)
    w, inside = _weights(o)
    got = surface_per_sample(w, o.t, o.depth_target, inside, o.ray_batch, 3, margin).detach()
    want = surface_loop(w.detach(), o.t, o.depth_target, inside, o.ray_batch, 3, margin)
    assert torch.allclose(got, want, atol=1e-5)
    assert float(got[1]) == 0.0 and float(got[0]) > 0
    everything = surface_per_sample(w, o.t, o.depth_target, None, o.ray_batch, 3, margin).detach()
    assert torch.allclose(everything, surface_loop(w.detach(), o.t, o.depth_target, torch.ones_like(inside),
                                                   o.ray_batch, 3, margin), atol=1e-5)


def test_surface_gradient_reaches_only_the_weights_up_to_the_bound():
    o = level_output(2, rays=(12, 9), seed=2)
    w, inside = _weights(o, seed=4)
    surface_per_sample(w, o.t, o.depth_target, inside, o.ray_batch, 2, 0.05).sum().backward()
    used = (o.t <= 1.05 * o.depth_target[:, None]) & (o.depth_target[:, None] > 0) & inside[:, None]
    assert used.any() and (~used).any()
    assert bool((w.grad[used] < 0).all())  # more weight up to the hit lowers the loss
    assert bool((w.grad[~used] == 0).all())


def test_the_two_ray_terms_alone_teach_the_surface_of_a_wall():
    """One camera before a wall at z = 10 m (as tests/nerf/test_nerf_branch.py's overfit): trained with the
    free-space and surface terms alone (no SILog, no BCE), the rendered depth converges on the wall."""
    torch.manual_seed(0)
    _, args = wall_scene()  # guide_grid and grid given: the voxel size of the free-space term
    branch = wall_branch(loss=NerfLoss(depth_weight=0.0, bce_weight=0.0, free_space_weight=1.0, surface_weight=1.0))
    opt, g = torch.optim.Adam(branch.parameters(), lr=3e-3), torch.Generator().manual_seed(0)
    initial = wall_depth_error(branch, args)
    for _ in range(100):
        out = branch.forward_level(0, *args, generator=g)
        loss = branch.loss(out, 1)
        assert set(loss.terms) == {"silog", "bce", "free", "surface"}
        opt.zero_grad()
        loss.value.backward()
        opt.step()
    final = wall_depth_error(branch, args)
    assert initial > 2.0
    assert final < 0.3 * initial, (initial, final)
