"""Volume rendering of depth along rays (paper §III-C, DESIGN.md §3).

For samples t_1 < ... < t_N on a ray with densities sigma_i, the interval delta_i of sample i is

    intervals="previous" (the paper, SceneRF, default): delta_i = t_i - t_{i-1}, delta_1 = t_1
        (the distance from the ray origin): sample i stands for the stretch that ends at it;
    intervals="next" (the NeRF forward difference):      delta_i = t_{i+1} - t_i, delta_N = 1e10
        (the last sample absorbs what is left of the ray);
    intervals="strata" (the sampler's strata):           delta_i given by the sampler, the length of ray
        that sample i stands for (``sampling.strata_intervals``: a stratum's width, plus the guide-occupied
        strata dropped just before it; the guide-empty strata it skipped count as free space);

then alpha_i = 1 - exp(-sigma_i * delta_i), T_i = prod_{j<i} (1 - alpha_j) = exp(-sum_{j<i} sigma_j * delta_j),
w_i = T_i * alpha_i, D = sum_i w_i * z_i (z defaults to t). No normalisation by sum(w) and no background
term (SceneRF, anchors §3.7): with "previous", a ray that stays transparent up to t_N renders a depth
short of t_N, and its weights sum to less than 1.
"""

from __future__ import annotations

import torch
from torch import Tensor

LAST_DELTA = 1e10
INTERVALS = ("previous", "next", "strata")
"""delta conventions of ``render_depth``: the paper's / SceneRF's backward one, NeRF's forward one, the
sampler's strata (needs ``delta``)."""


def sample_intervals(t: Tensor, intervals: str = "previous") -> Tensor:
    """t (R, N) sorted sample positions -> delta (R, N) under the ``intervals`` convention (see module doc;
    "strata" is not derived from t: the sampler passes its delta to ``render_depth``)."""
    if intervals == "previous":
        return torch.cat([t[:, :1], t[:, 1:] - t[:, :-1]], dim=1)
    if intervals == "next":
        return torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], LAST_DELTA)], dim=1)
    if intervals == "strata":
        raise ValueError("render_depth: intervals='strata' needs the sampler's delta (R, N)")
    raise ValueError(f"render_depth: intervals must be one of {INTERVALS}, got {intervals!r}")


def render_depth(density: Tensor, t: Tensor, z: Tensor | None = None,
                 intervals: str = "previous", delta: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Render depth from densities.

    density (R, N) >= 0; t (R, N) sample positions along each ray from its origin, sorted ascending
    (the distance measure that ``density`` is per unit of); z (R, N) the value to composite (camera
    z-depth), defaults to ``t``; intervals: "previous" (delta_1 = t_1, then backward differences; the
    paper's), "next" (forward differences, last 1e10) or "strata" (``delta`` (R, N) >= 0, in the units
    of ``t``, as the sampler gives it; ignored otherwise). Returns depth (R,) and weights (R, N) with
    sum(weights) <= 1.
    """
    if density.ndim != 2:
        raise ValueError(f"render_depth: density must be (R, N), got shape {tuple(density.shape)}")
    if t.shape != density.shape:
        raise ValueError(f"render_depth: t must match density {tuple(density.shape)}, got {tuple(t.shape)}")
    if z is None:
        z = t
    elif z.shape != density.shape:
        raise ValueError(f"render_depth: z must match density {tuple(density.shape)}, got {tuple(z.shape)}")
    if density.shape[1] == 0:
        raise ValueError("render_depth: need at least one sample per ray")
    if intervals == "strata":
        if delta is None or delta.shape != density.shape:
            raise ValueError(f"render_depth: intervals='strata' needs delta of shape {tuple(density.shape)}, got "
                             f"{None if delta is None else tuple(delta.shape)}")
    else:
        delta = sample_intervals(t, intervals)
    optical = density * delta  # (R, N)
    alpha = -torch.expm1(-optical)
    # Exclusive cumulative sum (T_i uses the samples before i only), built by shifting rather than by
    # subtracting: a huge last term ("next") is never summed, so no precision is lost and no inf appears.
    before = torch.cat([torch.zeros_like(optical[:, :1]), torch.cumsum(optical[:, :-1], dim=1)], dim=1)
    transmittance = torch.exp(-before)
    weights = transmittance * alpha
    depth = (weights * z).sum(dim=1)
    return depth, weights


def density_to_occupancy(density: Tensor, voxel_size: float) -> Tensor:
    """Occupancy probability of a voxel of edge ``voxel_size`` (metres) from density (any shape):
    1 - exp(-sigma * s), the chance that a ray crossing the voxel stops inside it."""
    if voxel_size <= 0:
        raise ValueError(f"density_to_occupancy: voxel_size must be > 0, got {voxel_size}")
    return -torch.expm1(-density * voxel_size)
