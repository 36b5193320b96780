"""Where to put the samples along each ray.

All samplers work in camera z-depth t (a point is ``origin + t * direction`` with ``pixel_rays``
directions, DESIGN.md §3) and return t (R, S) sorted ascending, detached from the graph (gradients
flow through the densities, never through sample positions; SceneRF does the same).

- ``UniformSampler``: stratified uniform samples in [near, far].
- ``OccupancyAwareSampler`` (paper §III-C): 128 uniform candidates, looked up in a guide occupancy
  volume, keep 32 by ``occupancy_aware_indices``.
- ``HierarchicalSampler`` (NeRF): coarse uniform pass, then inverse-CDF samples from its weights.
- ``ProbabilisticSampler`` (SceneRF, anchors §3.6): uniform samples plus samples from a few Gaussians
  whose means/stds a small head predicts.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from hybridocc.geometry import Rays, VoxelGrid
from hybridocc.model.nerf import rng

GuideLookup = Callable[[Tensor, Tensor], Tensor]
"""(points (R, K, 3) in the guide's frame, ray_batch (R,) long) -> occupied (R, K) bool."""


def _check_range(near: float, far: float, where: str) -> None:
    if not (float(far) > float(near) >= 0.0):
        raise ValueError(f"{where}: need 0 <= near < far, got near={near}, far={far}")


# --------------------------------------------------------------------------- occupancy-aware rule
def occupancy_aware_indices(occupied: Tensor, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
    """Pick ``num_samples`` of K candidates per row, preferring occupied ones (paper §III-C).

    occupied (R, K) bool -> LongTensor (R, num_samples) of distinct indices into K, sorted ascending.
    A row with >= num_samples occupied candidates gets a uniformly random subset of them; otherwise all
    its occupied candidates plus uniformly random distinct empty ones.

    Vectorised: key = U[0,1) + 2 * occupied puts every occupied candidate above every empty one and
    orders each group randomly; the top ``num_samples`` keys are the choice.
    """
    if occupied.ndim != 2 or occupied.dtype != torch.bool:
        raise ValueError(
            f"occupancy_aware_indices: occupied must be a (R, K) bool tensor, got {occupied.dtype} {tuple(occupied.shape)}"
        )
    k = occupied.shape[1]
    if not 1 <= num_samples <= k:
        raise ValueError(f"occupancy_aware_indices: num_samples must be in [1, K={k}], got {num_samples}")
    keys = rng.uniform(tuple(occupied.shape), generator, occupied.device) + 2.0 * occupied.float()
    chosen = keys.topk(num_samples, dim=1, sorted=False).indices
    return chosen.sort(dim=1).values


def strata_intervals(occupied: Tensor, chosen: Tensor, width: float) -> Tensor:
    """The length of ray each kept candidate stands for (``render_depth(intervals="strata")``).

    occupied (R, K) bool guide occupancy of the candidates (one per stratum of ``width``); chosen (R, S)
    sorted distinct indices of the kept ones -> delta (R, S) = width x (1 + the occupied candidates dropped
    between the previous kept one and this one). A dropped guide-empty stratum stands for free space
    (density 0: no length), a dropped guide-occupied one for the density of the next kept sample.
    """
    if occupied.ndim != 2 or chosen.ndim != 2 or chosen.shape[0] != occupied.shape[0]:
        raise ValueError(f"strata_intervals: need occupied (R, K) and chosen (R, S), got {tuple(occupied.shape)}, "
                         f"{tuple(chosen.shape)}")
    kept = torch.zeros_like(occupied).scatter_(1, chosen, True)
    dropped = torch.cumsum((occupied & ~kept).to(torch.int64), dim=1).gather(1, chosen)  # (R, S), up to each kept one
    since = dropped - torch.cat([torch.zeros_like(dropped[:, :1]), dropped[:, :-1]], dim=1)
    return width * (1 + since).to(torch.get_default_dtype())


# ------------------------------------------------------------------------------------- uniform
def uniform_depths(
    num_rays: int,
    num_points: int,
    near: float,
    far: float,
    jitter: bool,
    generator: torch.Generator | None = None,
    device=None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Stratified depths (num_rays, num_points): [near, far] cut into equal bins, one sample per bin,
    at a uniform random position in it when ``jitter`` else at its centre. Sorted ascending."""
    _check_range(near, far, "uniform_depths")
    if num_points < 1 or num_rays < 0:
        raise ValueError(f"uniform_depths: need num_points >= 1 and num_rays >= 0, got {num_points}, {num_rays}")
    width = (float(far) - float(near)) / num_points
    lower = float(near) + width * torch.arange(num_points, device=device, dtype=dtype)
    if jitter:
        offset = rng.uniform((num_rays, num_points), generator, device, dtype)
    else:
        offset = torch.full((num_rays, num_points), 0.5, device=device, dtype=dtype)
    return lower + width * offset


class UniformSampler:
    """Stratified uniform samples: ``sampler(num_rays, near, far, jitter) -> t (R, num_samples)``."""

    def __init__(self, num_samples: int = 32) -> None:
        if num_samples < 1:
            raise ValueError(f"UniformSampler: num_samples must be >= 1, got {num_samples}")
        self.num_samples = int(num_samples)

    def __call__(self, num_rays: int, near: float, far: float, jitter: bool = False,
                 generator: torch.Generator | None = None, device=None) -> Tensor:
        return uniform_depths(num_rays, self.num_samples, near, far, jitter, generator, device)


# ---------------------------------------------------------------------------- occupancy-aware
def lookup_occupancy(points: Tensor, guide: Tensor, grid: VoxelGrid, ray_batch: Tensor) -> Tensor:
    """Occupancy of points in a dense guide volume.

    points (R, K, 3) in the grid frame; guide (B, X, Y, Z) bool (or (X, Y, Z) for one sample);
    ray_batch (R,) long batch element of each ray -> occupied (R, K) bool. Points outside the grid
    count as unoccupied.
    """
    if guide.dtype != torch.bool:
        raise ValueError(f"lookup_occupancy: guide must be bool (threshold it first), got {guide.dtype}")
    if guide.ndim == 3:
        guide = guide.unsqueeze(0)
    if guide.ndim != 4 or tuple(guide.shape[1:]) != grid.shape:
        raise ValueError(f"lookup_occupancy: guide must be (B, {grid.shape}) for its grid, got {tuple(guide.shape)}")
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"lookup_occupancy: points must be (R, K, 3), got {tuple(points.shape)}")
    if ray_batch.shape != points.shape[:1]:
        raise ValueError(f"lookup_occupancy: ray_batch must be ({points.shape[0]},), got {tuple(ray_batch.shape)}")
    index, inside = grid.point_to_index(points)
    flat = grid.flatten(index)  # (R, K)
    occ = guide.reshape(guide.shape[0], -1)[ray_batch.unsqueeze(1).expand_as(flat), flat]  # (B, V)[(R, K), (R, K)]
    return occ & inside


class OccupancyAwareSampler:
    """Paper §III-C: ``num_candidates`` stratified depths in [near, far], looked up in the guide
    occupancy (O of the coarser level), keep ``num_samples`` by ``occupancy_aware_indices``."""

    def __init__(self, num_candidates: int = 128, num_samples: int = 32) -> None:
        if not 1 <= num_samples <= num_candidates:
            raise ValueError(
                f"OccupancyAwareSampler: need 1 <= num_samples <= num_candidates, got {num_samples}, {num_candidates}"
            )
        self.num_candidates = int(num_candidates)
        self.num_samples = int(num_samples)

    def __call__(self, *args, **kwargs) -> Tensor:
        """The sample depths alone: ``sample(...)[0]``, t (R, num_samples) sorted."""
        return self.sample(*args, **kwargs)[0]

    def sample(
        self,
        rays: Rays,
        near: float,
        far: float,
        guide: Tensor | GuideLookup | None,
        guide_grid: VoxelGrid | None = None,
        ray_batch: Tensor | None = None,
        jitter: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """rays: origins/directions (R, 3) in the guide's frame, t = camera z-depth;
        guide: (B, X, Y, Z) / (X, Y, Z) bool volume on ``guide_grid``, or a lookup callable, or None
        (no guide: every candidate is empty, so a random subset is kept); ray_batch (R,) long, the batch
        element of each ray (default all 0). Returns (t (R, num_samples) sorted, delta (R, num_samples) in
        z-depth: the length each sample stands for, ``strata_intervals``)."""
        if rays.origins.ndim != 2 or rays.origins.shape != rays.directions.shape or rays.origins.shape[-1] != 3:
            raise ValueError(
                f"OccupancyAwareSampler: rays must hold (R, 3) origins and directions, got "
                f"{tuple(rays.origins.shape)} and {tuple(rays.directions.shape)}"
            )
        num_rays, device = rays.origins.shape[0], rays.origins.device
        cand = uniform_depths(num_rays, self.num_candidates, near, far, jitter, generator, device, rays.origins.dtype)
        if ray_batch is None:
            ray_batch = torch.zeros(num_rays, dtype=torch.long, device=device)
        with torch.no_grad():
            points = rays.at(cand)  # (R, K, 3)
            if guide is None:
                occupied = torch.zeros(cand.shape, dtype=torch.bool, device=device)
            elif callable(guide) and not isinstance(guide, Tensor):
                occupied = guide(points, ray_batch)
            else:
                if guide_grid is None:
                    raise ValueError("OccupancyAwareSampler: a guide volume needs its guide_grid")
                occupied = lookup_occupancy(points, guide, guide_grid, ray_batch)
        if occupied.shape != cand.shape or occupied.dtype != torch.bool:
            raise ValueError(f"OccupancyAwareSampler: guide lookup must return {tuple(cand.shape)} bool")
        idx = occupancy_aware_indices(occupied, self.num_samples, generator)
        width = (float(far) - float(near)) / self.num_candidates
        return cand.gather(1, idx).detach(), strata_intervals(occupied, idx, width).to(cand.dtype)


# ---------------------------------------------------------------------------------- hierarchical
def _bin_edges(t: Tensor, near: float | None = None, far: float | None = None) -> Tensor:
    """Sorted sample positions (R, M) -> the edges (R, M + 1) of one bin per sample: midpoints inside,
    the ends mirrored (for stratified-centre samples on [near, far] these are exactly near and far),
    then clamped into [near, far] when given (jittered samples would otherwise push them out)."""
    mids = 0.5 * (t[:, 1:] + t[:, :-1])
    first = t[:, :1] - (mids[:, :1] - t[:, :1])
    last = t[:, -1:] + (t[:, -1:] - mids[:, -1:])
    if near is not None:
        first = torch.minimum(first.clamp_min(float(near)), t[:, :1])
    if far is not None:
        last = torch.maximum(last.clamp_max(float(far)), t[:, -1:])
    return torch.cat([first, mids, last], dim=1)


def sample_pdf(
    edges: Tensor, weights: Tensor, num_samples: int, jitter: bool = False,
    generator: torch.Generator | None = None, floor: float = 1e-5,
) -> Tensor:
    """Inverse-CDF sampling of a piecewise-constant PDF (NeRF ``sample_pdf``).

    edges (R, M + 1) sorted bin edges; weights (R, M) >= 0 (a small ``floor`` is added so empty rays
    stay well defined) -> samples (R, num_samples), sorted. Quantiles are stratified: (j + 0.5) / n
    when ``jitter`` is off (deterministic), (j + U) / n when on.
    """
    if edges.ndim != 2 or weights.ndim != 2 or edges.shape != (weights.shape[0], weights.shape[1] + 1):
        raise ValueError(f"sample_pdf: need edges (R, M+1) and weights (R, M), got {tuple(edges.shape)}, {tuple(weights.shape)}")
    weights = weights.detach() + floor
    pdf = weights / weights.sum(dim=1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=1)], dim=1).clamp(max=1.0)  # (R, M+1)
    r, m = weights.shape
    j = torch.arange(num_samples, device=weights.device, dtype=weights.dtype)
    if jitter:
        off = rng.uniform((r, num_samples), generator, weights.device, weights.dtype)
    else:
        off = torch.full((r, num_samples), 0.5, device=weights.device, dtype=weights.dtype)
    u = ((j + off) / num_samples).contiguous()
    above = torch.searchsorted(cdf.contiguous(), u, right=True).clamp(1, m)
    below = above - 1
    c0, c1 = cdf.gather(1, below), cdf.gather(1, above)
    e0, e1 = edges.detach().gather(1, below), edges.detach().gather(1, above)
    denom = torch.where(c1 - c0 < 1e-12, torch.ones_like(c0), c1 - c0)
    frac = ((u - c0) / denom).clamp(0.0, 1.0)
    return e0 + frac * (e1 - e0)


class HierarchicalSampler:
    """NeRF hierarchical volume sampling in two stages.

    ``t_c = s.coarse(R, near, far)`` → evaluate the field, render weights →
    ``t = s.fine(t_c, weights)`` (coarse and fine merged, sorted). ``s.sample_fine`` gives the fine
    samples alone, so a caller can keep the coarse densities and only evaluate the new points.
    """

    def __init__(self, num_coarse: int = 64, num_fine: int = 64) -> None:
        if num_coarse < 2 or num_fine < 1:
            raise ValueError(f"HierarchicalSampler: need num_coarse >= 2 and num_fine >= 1, got {num_coarse}, {num_fine}")
        self.num_coarse = int(num_coarse)
        self.num_fine = int(num_fine)

    @property
    def num_samples(self) -> int:
        return self.num_coarse + self.num_fine

    def coarse(self, num_rays: int, near: float, far: float, jitter: bool = False,
               generator: torch.Generator | None = None, device=None) -> Tensor:
        return uniform_depths(num_rays, self.num_coarse, near, far, jitter, generator, device)

    def sample_fine(self, t_coarse: Tensor, weights: Tensor, jitter: bool = False,
                    generator: torch.Generator | None = None, near: float | None = None,
                    far: float | None = None) -> Tensor:
        """t_coarse, weights (R, num_coarse) -> fine samples (R, num_fine), sorted, detached. One bin per
        coarse sample (edges at the midpoints); pass near/far to keep the outer bins inside the range."""
        if t_coarse.shape != weights.shape or t_coarse.ndim != 2:
            raise ValueError(
                f"HierarchicalSampler: t_coarse and weights must both be (R, M), got "
                f"{tuple(t_coarse.shape)}, {tuple(weights.shape)}"
            )
        edges = _bin_edges(t_coarse.detach(), near, far)
        return sample_pdf(edges, weights, self.num_fine, jitter, generator).detach()

    def fine(self, t_coarse: Tensor, weights: Tensor, jitter: bool = False,
             generator: torch.Generator | None = None, near: float | None = None,
             far: float | None = None) -> Tensor:
        """-> merged coarse + fine samples (R, num_coarse + num_fine), sorted."""
        t_fine = self.sample_fine(t_coarse, weights, jitter, generator, near, far)
        return torch.cat([t_coarse.detach(), t_fine], dim=1).sort(dim=1).values


# --------------------------------------------------------------------------------- probabilistic
class ProbabilisticSampler:
    """SceneRF probabilistic ray sampling (anchors §3.6), in three steps:

    1. ``init = s.initial_means(R, near, far)`` (R, G): evenly spaced bin centres of [near, far];
    2. a head (owned by the caller) reads the point features at those depths and predicts offsets
       (R, G, 2) = (Δμ, Δσ); ``means, stds = s.gaussians(init, offsets)`` with
       mean = relu(init + Δμ) + mean_eps, std = relu(Δσ + base_std) + std_eps (metres);
    3. ``t = s.sample(means, stds, near, far)``: ``points_per_gaussian`` draws mean + std·N(0, 1) per
       Gaussian (fixed normal quantiles when ``jitter`` is off) and ``num_uniform`` stratified samples,
       clamped to [near, far] (SceneRF clamps at the near side only; the far clamp keeps every sample
       where LiDAR supervision exists), sorted and detached.

    SceneRF trains the Gaussians with a self-organising-map KL term because it has no depth labels;
    we have LiDAR depth, so the branch returns the means for a direct loss |closest mean − depth|
    (``closest_mean_distance``), which pulls one Gaussian onto the surface.
    """

    def __init__(self, num_uniform: int = 32, num_gaussians: int = 4, points_per_gaussian: int = 8,
                 base_std: float = 2.0, mean_eps: float = 1.5, std_eps: float = 1.5) -> None:
        if num_uniform < 1 or num_gaussians < 1 or points_per_gaussian < 1:
            raise ValueError(
                f"ProbabilisticSampler: counts must be >= 1, got {num_uniform}, {num_gaussians}, {points_per_gaussian}"
            )
        if base_std <= 0 or mean_eps < 0 or std_eps <= 0:
            raise ValueError(f"ProbabilisticSampler: need base_std > 0, mean_eps >= 0, std_eps > 0")
        self.num_uniform = int(num_uniform)
        self.num_gaussians = int(num_gaussians)
        self.points_per_gaussian = int(points_per_gaussian)
        self.base_std, self.mean_eps, self.std_eps = float(base_std), float(mean_eps), float(std_eps)

    @property
    def num_samples(self) -> int:
        return self.num_uniform + self.num_gaussians * self.points_per_gaussian

    def initial_means(self, num_rays: int, near: float, far: float, device=None, dtype=torch.float32) -> Tensor:
        return uniform_depths(num_rays, self.num_gaussians, near, far, False, None, device, dtype)

    def gaussians(self, init_means: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor]:
        """init_means (R, G), offsets (R, G, 2) -> (means (R, G), stds (R, G)), differentiable."""
        if offsets.shape != (*init_means.shape, 2):
            raise ValueError(f"ProbabilisticSampler: offsets must be {(*init_means.shape, 2)}, got {tuple(offsets.shape)}")
        means = torch.relu(init_means + offsets[..., 0]) + self.mean_eps
        stds = torch.relu(offsets[..., 1] + self.base_std) + self.std_eps
        return means, stds

    def sample(self, means: Tensor, stds: Tensor, near: float, far: float, jitter: bool = False,
               generator: torch.Generator | None = None) -> Tensor:
        """-> t (R, num_uniform + G * points_per_gaussian) sorted, detached."""
        r, g = means.shape
        p = self.points_per_gaussian
        if jitter:
            z = rng.normal((r, g, p), generator, means.device, means.dtype)
        else:
            q = (torch.arange(p, device=means.device, dtype=means.dtype) + 0.5) / p
            z = torch.special.ndtri(q).expand(r, g, p)
        gauss = (means.detach().unsqueeze(-1) + stds.detach().unsqueeze(-1) * z).reshape(r, g * p)  # (R, G, P) -> (R, G·P)
        uni = uniform_depths(r, self.num_uniform, near, far, jitter, generator, means.device, means.dtype)
        t = torch.cat([uni, gauss.clamp(float(near), float(far))], dim=1)
        return t.sort(dim=1).values.detach()


def closest_mean_distance(means: Tensor, target: Tensor) -> Tensor:
    """means (R, G), target depth (R,) -> |closest mean − target| (R,)."""
    if means.ndim != 2 or target.shape != means.shape[:1]:
        raise ValueError(
            f"closest_mean_distance: need means (R, G) and target (R,), got {tuple(means.shape)}, {tuple(target.shape)}"
        )
    return (means - target.unsqueeze(1)).abs().min(dim=1).values
