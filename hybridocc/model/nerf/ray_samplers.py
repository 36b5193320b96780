"""The NeRF branch's ray samplers behind one interface (as nerfstudio's): ``sampler(rays) -> RaySamples``.

A sampler gets the branch's training rays (``RayBatch``: camera- and grid-frame rays, their batch element
and camera, [near, far], the guide occupancy, and two callables to evaluate the level's field along the
rays) and returns the sorted sample depths with the densities there (``RaySamples``); the branch renders
them. Adding a sampler = one class here + its name in ``SAMPLERS`` (and in the config's choices).
The sampling rules themselves live in :mod:`hybridocc.model.nerf.sampling`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from hybridocc.geometry import Rays, VoxelGrid
from hybridocc.model.nerf.fields import GaussianHead
from hybridocc.model.nerf.render import render_depth
from hybridocc.model.nerf.sampling import (
    HierarchicalSampler,
    OccupancyAwareSampler,
    ProbabilisticSampler,
    uniform_depths,
)


@dataclass
class RayBatch:
    """R training rays of one level. t is camera z-depth: a point is ``cam.origins + t * cam.directions``."""

    cam: Rays
    """(R, 3) camera-frame rays (origins 0)."""
    grid: Rays
    """(R, 3) the same rays in the grid frame (for guide lookups)."""
    batch: Tensor
    """(R,) long batch element of each ray."""
    near: float
    far: float
    jitter: bool
    """Random sample positions (training) instead of fixed ones."""
    generator: torch.Generator | None
    guide: Tensor | None
    """(B, X', Y', Z') bool coarser-level occupancy on ``guide_grid``, or None."""
    guide_grid: VoxelGrid | None
    field_index: int
    """Which of the branch's fields (and per-field heads) this level uses."""
    density: Callable[[Tensor], Tensor]
    """t (R, S) -> sigma (R, S) of the level's field at the camera-frame points ``cam.at(t)``."""
    inputs: Callable[[Tensor], tuple[Tensor, Tensor]]
    """t (R, S) -> the field's inputs at ``cam.at(t)``: (sphere features (R·S, F), PE (R·S, P))."""
    intervals: str = "previous"
    """render_depth's delta convention (for samplers that render, e.g. the hierarchical one)."""

    @property
    def num_rays(self) -> int:
        return int(self.batch.shape[0])


@dataclass
class RaySamples:
    t: Tensor
    """(R, S) sorted sample z-depths (detached)."""
    sigma: Tensor
    """(R, S) densities at them (with gradients)."""
    gaussian_means: Tensor | None = None
    """(R, G) probabilistic sampler's Gaussian means, None for the others."""
    gaussian_stds: Tensor | None = None
    """(R, G) their standard deviations."""
    delta: Tensor | None = None
    """(R, S) z-depth length each sample stands for (occupancy-aware and uniform samplers), None for the others."""


@dataclass(frozen=True)
class SamplerSpec:
    """What a sampler may need to build itself (from the NerfBranch arguments)."""

    points_per_ray: int
    num_candidates: int
    num_gaussians: int
    gaussian_base_std: float
    gaussian_eps: float
    feat_dim: int
    """Field input feature size (sphere features + validity channel)."""
    pe_dim: int
    """Positional-encoding size."""
    num_fields: int


class UniformRaySampler(nn.Module):
    """``points_per_ray`` stratified uniform samples in [near, far]."""

    def __init__(self, spec: SamplerSpec) -> None:
        super().__init__()
        self.num_samples = spec.points_per_ray

    def forward(self, rays: RayBatch) -> RaySamples:
        dtype, device = rays.cam.directions.dtype, rays.cam.directions.device
        t = uniform_depths(rays.num_rays, self.num_samples, rays.near, rays.far, rays.jitter, rays.generator, device, dtype)
        delta = torch.full_like(t, (rays.far - rays.near) / self.num_samples)  # one stratum each
        return RaySamples(t, rays.density(t), delta=delta)


class OccupancyAwareRaySampler(nn.Module):
    """Paper §III-C: ``num_candidates`` uniform candidates, keep ``points_per_ray`` preferring the guide's
    occupied voxels (``OccupancyAwareSampler``)."""

    def __init__(self, spec: SamplerSpec) -> None:
        super().__init__()
        self.rule = OccupancyAwareSampler(spec.num_candidates, spec.points_per_ray)

    def forward(self, rays: RayBatch) -> RaySamples:
        t, delta = self.rule.sample(rays.grid, rays.near, rays.far, rays.guide, rays.guide_grid, rays.batch,
                                    rays.jitter, rays.generator)
        return RaySamples(t, rays.density(t), delta=delta)


class HierarchicalRaySampler(nn.Module):
    """NeRF coarse-to-fine: points_per_ray / 2 uniform, render their weights, the rest by inverse CDF;
    both sets' densities are kept (the coarse ones are not re-evaluated)."""

    def __init__(self, spec: SamplerSpec) -> None:
        super().__init__()
        coarse = spec.points_per_ray // 2
        self.rule = HierarchicalSampler(coarse, spec.points_per_ray - coarse)

    def forward(self, rays: RayBatch) -> RaySamples:
        hs, dirs = self.rule, rays.cam.directions
        t_c = hs.coarse(rays.num_rays, rays.near, rays.far, rays.jitter, rays.generator, dirs.device).to(dirs.dtype)
        sig_c = rays.density(t_c)
        _, w_c = render_depth(sig_c.detach(), t_c * dirs.norm(dim=-1, keepdim=True), z=t_c,
                              intervals=rendered_intervals(rays.intervals, None))
        t_f = hs.sample_fine(t_c, w_c, rays.jitter, rays.generator, rays.near, rays.far)
        sig_f = rays.density(t_f)
        t, order = torch.cat([t_c, t_f], dim=1).sort(dim=1)  # (R, S_c + S_f)
        return RaySamples(t, torch.cat([sig_c, sig_f], dim=1).gather(1, order))


class ProbabilisticRaySampler(nn.Module):
    """SceneRF probabilistic sampling: a head per field predicts num_gaussians Gaussians from the point
    features at their initial means; samples = points_per_ray / 2 uniform + draws from the Gaussians."""

    def __init__(self, spec: SamplerSpec) -> None:
        super().__init__()
        uni = spec.points_per_ray // 2
        per = (spec.points_per_ray - uni) // spec.num_gaussians
        if per < 1:
            raise ValueError(
                f"NerfBranch: points_per_ray={spec.points_per_ray} too small for {spec.num_gaussians} Gaussians"
            )
        self.rule = ProbabilisticSampler(spec.points_per_ray - spec.num_gaussians * per, spec.num_gaussians, per,
                                         spec.gaussian_base_std, spec.gaussian_eps, spec.gaussian_eps)
        self.heads = nn.ModuleList(GaussianHead(spec.feat_dim, spec.pe_dim) for _ in range(spec.num_fields))

    def forward(self, rays: RayBatch) -> RaySamples:
        ps, dirs = self.rule, rays.cam.directions
        init = ps.initial_means(rays.num_rays, rays.near, rays.far, dirs.device, dirs.dtype)  # (R, G)
        feat, pe = rays.inputs(init)  # (R·G, F), (R·G, P)
        offsets = self.heads[rays.field_index](feat, pe)  # (R·G, 2)
        means, stds = ps.gaussians(init, offsets.reshape(rays.num_rays, ps.num_gaussians, 2))  # (R·G, 2) -> (R, G, 2)
        t = ps.sample(means, stds, rays.near, rays.far, rays.jitter, rays.generator)
        return RaySamples(t, rays.density(t), means, stds)


SAMPLERS: dict[str, type[nn.Module]] = {
    "occupancy_aware": OccupancyAwareRaySampler,
    "probabilistic": ProbabilisticRaySampler,
    "hierarchical": HierarchicalRaySampler,
    "uniform": UniformRaySampler,
}
"""Sampler name (``model.nerf.sampler``) -> class built from a ``SamplerSpec``."""


def rendered_intervals(intervals: str, delta: Tensor | None) -> str:
    """The δ convention a level renders with: "strata" where the sampler gives its lengths; for samplers
    that skip no strata (hierarchical, probabilistic) a sample stands for the stretch since the previous
    one, i.e. "previous"; the other conventions as configured."""
    return "previous" if intervals == "strata" and delta is None else intervals
