"""Samplers: the occupancy-aware rule (property tests), stratified uniform, inverse-CDF, probabilistic."""

from __future__ import annotations

import pytest
import torch

from hybridocc.geometry import Rays, VoxelGrid
from hybridocc.model.nerf import (
    HierarchicalSampler,
    OccupancyAwareSampler,
    ProbabilisticSampler,
    UniformSampler,
    closest_mean_distance,
    lookup_occupancy,
    occupancy_aware_indices,
    sample_pdf,
    strata_intervals,
    uniform_depths,
)


# ------------------------------------------------------------------------- occupancy-aware rule
@pytest.mark.parametrize("seed", range(20))
def test_occupancy_aware_properties(seed):
    g = torch.Generator().manual_seed(seed)
    k, s = 40, 8
    rate = torch.rand(64, 1, generator=g)  # rows from almost empty to almost full
    occupied = torch.rand(64, k, generator=g) < rate
    idx = occupancy_aware_indices(occupied, s, generator=g)
    assert idx.shape == (64, s) and idx.dtype == torch.long
    assert (idx[:, 1:] > idx[:, :-1]).all()  # sorted and distinct
    assert ((idx >= 0) & (idx < k)).all()
    chosen_occ = occupied.gather(1, idx)
    for row in range(64):
        n_occ = int(occupied[row].sum())
        if n_occ >= s:
            assert chosen_occ[row].all()
        else:
            assert int(chosen_occ[row].sum()) == n_occ  # every occupied candidate is chosen


def test_occupancy_aware_uniform_subset_and_determinism():
    occupied = torch.zeros(1, 10, dtype=torch.bool)
    occupied[0, :6] = True
    g = torch.Generator().manual_seed(3)
    counts = torch.zeros(10)
    for _ in range(3000):
        counts[occupancy_aware_indices(occupied, 3, generator=g)[0]] += 1
    assert counts[6:].sum() == 0
    # each occupied candidate is picked with probability 3/6
    assert torch.allclose(counts[:6] / 3000, torch.full((6,), 0.5), atol=0.04)
    a = occupancy_aware_indices(occupied.repeat(5, 1), 4, generator=torch.Generator().manual_seed(7))
    b = occupancy_aware_indices(occupied.repeat(5, 1), 4, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)


def test_occupancy_aware_errors():
    with pytest.raises(ValueError, match="num_samples"):
        occupancy_aware_indices(torch.zeros(2, 4, dtype=torch.bool), 5)
    with pytest.raises(ValueError, match="bool"):
        occupancy_aware_indices(torch.zeros(2, 4), 2)


# ------------------------------------------------------------------------------------ uniform
def test_uniform_depths_stratified():
    t = uniform_depths(3, 4, 2.0, 10.0, jitter=False)
    torch.testing.assert_close(t, torch.tensor([3.0, 5.0, 7.0, 9.0]).expand(3, 4))
    g = torch.Generator().manual_seed(0)
    tj = uniform_depths(500, 4, 2.0, 10.0, jitter=True, generator=g)
    lower = torch.tensor([2.0, 4.0, 6.0, 8.0])
    assert ((tj >= lower) & (tj < lower + 2.0)).all()
    assert (tj[:, 1:] > tj[:, :-1]).all()
    assert UniformSampler(6)(2, 1.0, 2.0).shape == (2, 6)
    with pytest.raises(ValueError, match="near"):
        uniform_depths(1, 4, 5.0, 1.0, jitter=False)


# ---------------------------------------------------------------------- occupancy-aware sampler
def test_occupancy_aware_sampler_keeps_wall_samples():
    grid = VoxelGrid((0.0, -4.0, -4.0), (16.0, 4.0, 4.0), (16, 8, 8))
    guide = torch.zeros(2, *grid.shape, dtype=torch.bool)
    guide[0, 10] = True  # wall x in [10, 11) for sample 0
    guide[1, 5] = True  # x in [5, 6) for sample 1
    rays = Rays(torch.zeros(4, 3), torch.tensor([[1.0, 0.0, 0.0]]).repeat(4, 1))
    ray_batch = torch.tensor([0, 0, 1, 1])
    sampler = OccupancyAwareSampler(num_candidates=128, num_samples=12)
    t = sampler(rays, 0.5, 15.0, guide, grid, ray_batch, jitter=True, generator=torch.Generator().manual_seed(0))
    assert t.shape == (4, 12) and (t[:, 1:] >= t[:, :-1]).all()
    # 128 candidates over 14.5 m: ~8.8 per metre, so ~8 of the 12 fall in the wall voxel.
    in_wall0 = ((t[:2] >= 10) & (t[:2] < 11)).sum(1)
    in_wall1 = ((t[2:] >= 5) & (t[2:] < 6)).sum(1)
    assert (in_wall0 >= 8).all() and (in_wall1 >= 8).all()
    # a callable guide gives the same answer as the volume
    fn = lambda pts, rb: lookup_occupancy(pts, guide, grid, rb)  # noqa: E731
    t2 = sampler(rays, 0.5, 15.0, fn, None, ray_batch, jitter=True, generator=torch.Generator().manual_seed(0))
    assert torch.equal(t, t2)


def test_lookup_occupancy_outside_grid_is_empty():
    grid = VoxelGrid((0.0, 0.0, 0.0), (2.0, 2.0, 2.0), (2, 2, 2))
    guide = torch.ones(1, 2, 2, 2, dtype=torch.bool)
    pts = torch.tensor([[[0.5, 0.5, 0.5], [2.5, 0.5, 0.5], [-0.1, 1.0, 1.0], [1.99, 1.99, 1.99]]])
    occ = lookup_occupancy(pts, guide, grid, torch.zeros(1, dtype=torch.long))
    assert occ.tolist() == [[True, False, False, True]]
    with pytest.raises(ValueError, match="bool"):
        lookup_occupancy(pts, guide.float(), grid, torch.zeros(1, dtype=torch.long))


# ---------------------------------------------------------------------------------- hierarchical
def reference_inverse_cdf(edges, weights, u):
    """Scalar loops: find the bin whose CDF interval holds u, interpolate linearly inside it."""
    w = [float(x) + 1e-5 for x in weights]
    total = sum(w)
    cdf = [0.0]
    for x in w:
        cdf.append(cdf[-1] + x / total)
    out = []
    for q in u:
        for i in range(len(w)):
            if cdf[i] <= q < cdf[i + 1] or i == len(w) - 1:
                out.append(float(edges[i]) + (q - cdf[i]) / (cdf[i + 1] - cdf[i]) * float(edges[i + 1] - edges[i]))
                break
    return torch.tensor(out)


def test_sample_pdf_matches_reference():
    g = torch.Generator().manual_seed(0)
    edges = torch.sort(torch.rand(1, 9, generator=g) * 10, dim=1).values
    weights = torch.rand(1, 8, generator=g)
    got = sample_pdf(edges, weights, 16, jitter=False)
    u = [(j + 0.5) / 16 for j in range(16)]
    torch.testing.assert_close(got[0], reference_inverse_cdf(edges[0], weights[0], u), atol=1e-5, rtol=1e-5)


def test_hierarchical_concentrates_on_weights():
    hs = HierarchicalSampler(num_coarse=32, num_fine=64)
    t_c = hs.coarse(3, 1.0, 33.0)  # bins of 1 m, centres 1.5 .. 32.5
    weights = torch.zeros(3, 32)
    weights[0, 10] = 1.0  # bin [11, 12)
    weights[1, 20] = 0.6  # bin [21, 22)
    weights[1, 5] = 0.3  # bin [6, 7)
    weights[2] = 1.0 / 32  # flat
    t_f = hs.sample_fine(t_c, weights)
    assert ((t_f[0] >= 11) & (t_f[0] <= 12)).float().mean() > 0.95
    assert abs(((t_f[1] >= 21) & (t_f[1] <= 22)).float().mean() - 2 / 3) < 0.05
    assert abs(((t_f[1] >= 6) & (t_f[1] <= 7)).float().mean() - 1 / 3) < 0.05
    # flat weights -> fine samples spread evenly over [near, far]
    torch.testing.assert_close(t_f[2], torch.linspace(1.25, 32.75, 64), atol=1e-3, rtol=0)
    merged = hs.fine(t_c, weights)
    assert merged.shape == (3, 96) and (merged[:, 1:] >= merged[:, :-1]).all()
    assert torch.equal(hs.sample_fine(t_c, weights), t_f)  # deterministic without jitter
    tj = hs.sample_fine(t_c, weights, jitter=True, generator=torch.Generator().manual_seed(0))
    assert (tj[:, 1:] >= tj[:, :-1]).all() and ((tj[0] >= 11) & (tj[0] <= 12)).float().mean() > 0.95


# --------------------------------------------------------------------------------- probabilistic
def test_probabilistic_sampler():
    ps = ProbabilisticSampler(num_uniform=8, num_gaussians=4, points_per_gaussian=6, base_std=2.0, mean_eps=0.0, std_eps=0.5)
    init = ps.initial_means(2, 0.0, 40.0)
    torch.testing.assert_close(init[0], torch.tensor([5.0, 15.0, 25.0, 35.0]))
    offsets = torch.zeros(2, 4, 2)
    offsets[1, :, 0] = torch.tensor([1.0, -20.0, 0.0, 0.0])  # second Gaussian relu'd to 0
    offsets[1, :, 1] = -10.0  # std -> relu(-8) + 0.5 = 0.5
    means, stds = ps.gaussians(init, offsets)
    torch.testing.assert_close(means[1], torch.tensor([6.0, 0.0, 25.0, 35.0]))
    torch.testing.assert_close(stds[0], torch.full((4,), 2.5))
    torch.testing.assert_close(stds[1], torch.full((4,), 0.5))
    t = ps.sample(means, stds, 1.0, 40.0)
    assert t.shape == (2, ps.num_samples) == (2, 32)
    assert (t[:, 1:] >= t[:, :-1]).all() and (t >= 1.0).all() and (t <= 40.0).all()
    # deterministic samples are the normal quantiles: symmetric around each mean
    g0 = (means[0, 0] + stds[0, 0] * torch.special.ndtri((torch.arange(6) + 0.5) / 6))
    for v in g0:
        assert (t[0] - v).abs().min() < 1e-5
    tj = ps.sample(means, stds, 1.0, 40.0, jitter=True, generator=torch.Generator().manual_seed(0))
    assert (tj >= 1.0).all() and (tj[:, 1:] >= tj[:, :-1]).all()
    # gradients reach the offsets through the means/stds (for the Gaussian loss)
    off = torch.zeros(1, 4, 2, requires_grad=True)
    m, s = ps.gaussians(init[:1], off)
    closest_mean_distance(m, torch.tensor([16.0])).sum().backward()
    assert off.grad[0, 1, 0] != 0 and off.grad[0, 0, 0] == 0


def test_closest_mean_distance():
    d = closest_mean_distance(torch.tensor([[1.0, 5.0, 9.0], [2.0, 3.0, 4.0]]), torch.tensor([6.0, 10.0]))
    torch.testing.assert_close(d, torch.tensor([1.0, 6.0]))


def test_hierarchical_jittered_stays_in_range():
    hs = HierarchicalSampler(num_coarse=8, num_fine=16)
    g = torch.Generator().manual_seed(0)
    t_c = hs.coarse(200, 0.5, 12.0, jitter=True, generator=g)
    weights = torch.zeros(200, 8)
    weights[:, 0] = 1.0  # all mass in the first bin
    weights[:100, 0], weights[:100, -1] = 0.0, 1.0  # or in the last one
    t = hs.fine(t_c, weights, jitter=True, generator=g, near=0.5, far=12.0)
    assert (t >= 0.5).all() and (t <= 12.0).all() and (t[:, 1:] >= t[:, :-1]).all()


def reference_strata(occupied: torch.Tensor, chosen: torch.Tensor, width: float) -> torch.Tensor:
    """Loop: walk the candidates; a dropped occupied one adds its width to the next kept sample."""
    out = torch.zeros(chosen.shape, dtype=torch.float64)
    for r in range(occupied.shape[0]):
        kept = set(int(c) for c in chosen[r])
        pending, col = 0.0, 0
        for k in range(occupied.shape[1]):
            if k in kept:
                out[r, col] = width + pending
                pending, col = 0.0, col + 1
            elif occupied[r, k]:
                pending += width
    return out


def test_strata_intervals_against_a_loop():
    g = torch.Generator().manual_seed(3)
    for s in (1, 4, 9, 16):
        occupied = torch.rand(20, 16, generator=g) < 0.5
        idx = occupancy_aware_indices(occupied, s, generator=g)
        got = strata_intervals(occupied, idx, 0.25)
        torch.testing.assert_close(got.double(), reference_strata(occupied, idx, 0.25))
    # every kept sample stands for at least its own stratum; the lengths never exceed the occupied + kept ones
    assert (got >= 0.25).all()
    assert torch.all(got.sum(1) <= 0.25 * (occupied.sum(1) + s) + 1e-6)


def test_occupancy_aware_sample_returns_the_strata():
    rays = Rays(torch.zeros(3, 3), torch.tensor([[1.0, 0.0, 0.0]]).repeat(3, 1))
    grid = VoxelGrid((0.0, -1.0, -1.0), (8.0, 1.0, 1.0), (4, 1, 1))  # 2 m voxels along x
    guide = torch.tensor([False, True, False, False]).view(1, 4, 1, 1)  # x in [2, 4) occupied
    sampler = OccupancyAwareSampler(num_candidates=16, num_samples=4)
    t, delta = sampler.sample(rays, 0.0, 8.0, guide, grid, generator=torch.Generator().manual_seed(0))
    # the 4 candidates in [2, 4) are the 4 kept: each stands for its own 0.5 m stratum, the rest is free
    assert torch.all((t >= 2.0) & (t < 4.0)) and torch.allclose(delta, torch.full_like(delta, 0.5))
    t2, delta2 = OccupancyAwareSampler(16, 2).sample(rays, 0.0, 8.0, guide, grid, generator=torch.Generator().manual_seed(0))
    # 2 kept of the 4 occupied: each also stands for the occupied strata dropped just before it
    centres = torch.arange(16, dtype=torch.float32) * 0.5 + 0.25
    occupied = ((centres >= 2.0) & (centres < 4.0)).repeat(3, 1)
    idx = ((t2 - 0.25) / 0.5).round().long()
    torch.testing.assert_close(delta2.double(), reference_strata(occupied, idx, 0.5))
