"""The NeRF branch's own loss at one level (paper §III-E, L_imp per level), owned by the branch.

level loss = w_d · SILog(rendered depth, LiDAR depth) + w_b · BCE(1 - exp(-σ s_l), occupied)
             (+ w_f · free-space BCE on the ray samples in front of the LiDAR hit)
             (+ w_s · -log(the ray's opacity just behind the LiDAR hit))
             (+ w_g · |closest Gaussian mean - LiDAR depth| with the probabilistic sampler),
each term the mean over the batch of its per-sample values (a sample weighs the same whatever its number
of rays or BCE voxels, as ``losses.per_sample_mean`` defines it). The criterion weighs it by α_l and β.

The per-sample values come from one batched computation per term (``silog_per_sample``,
``density_bce_per_sample``, ``mean_per_sample``: masked per-sample sums through ``losses.group_sum``), not
from a Python loop over the samples with a boolean selection each (a host sync per sample on a GPU); the
values are those of ``silog_loss`` / ``density_bce_loss`` on each sample's rows, to float32 rounding.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hybridocc.losses import group_sum
from hybridocc.model.outputs import BranchLoss


def _check_rows(fn: str, sample: Tensor, batch_size: int, **tensors: Tensor) -> None:
    """sample (M,) integer batch index and every named tensor (M,): same M; batch_size >= 1."""
    if int(batch_size) < 1:
        raise ValueError(f"{fn}: batch_size must be >= 1, got {batch_size}")
    if sample.dim() != 1 or sample.is_floating_point() or sample.dtype == torch.bool:
        raise ValueError(f"{fn}: sample must be a (M,) integer batch index, got {sample.dtype} {tuple(sample.shape)}")
    for name, t in tensors.items():
        if tuple(t.shape) != tuple(sample.shape):
            raise ValueError(f"{fn}: {name} must be ({sample.shape[0]},) like sample, got {tuple(t.shape)}")


def silog_per_sample(pred: Tensor, target: Tensor, sample: Tensor, batch_size: int, lam: float = 0.85,
                     min_depth: float = 1e-3) -> Tensor:
    """SILog of each sample: pred, target (M,) depths, sample (M,) long in [0, B) -> (B,) float32.

    Entry b = sqrt(max(mean(d²) - lam · mean(d)², 1e-12)), d = log(max(pred, min_depth)) - log(target), over
    the rows of sample b with target > 0; 0 for a sample without any (``silog_loss`` on that sample's rows,
    scale 1). Rows outside the mask are replaced (not removed): no data-dependent shape, no host sync."""
    _check_rows("silog_per_sample", sample, batch_size, pred=pred, target=target)
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"silog_per_sample: lam must be in [0, 1], got {lam}")
    keep = target > 0
    one = torch.ones((), dtype=torch.float32, device=pred.device)
    p = torch.where(keep, pred.float(), one).clamp_min(min_depth)  # 1 at masked rows: finite log, no NaN grad
    t = torch.where(keep, target.float(), one)
    d = torch.where(keep, torch.log(p) - torch.log(t), one.new_zeros(()))
    sums = group_sum(torch.stack([d, d.square(), keep.float()], 1), sample.long(), batch_size)  # (M, 3) -> (B, 3)
    count = sums[:, 2]
    n = count.clamp_min(1.0)
    mean = sums[:, 0] / n
    var = sums[:, 1] / n - lam * mean.square()
    loss = torch.sqrt(var.clamp_min(1e-12))
    return torch.where(count > 0, loss, loss.new_zeros(()))


def density_bce_per_sample(sigma: Tensor, voxel_size: float, target: Tensor, sample: Tensor, batch_size: int,
                           eps: float = 1e-6) -> Tensor:
    """BCE of the occupancy 1 - exp(-σ·s) of each sample: sigma, target (M,), sample (M,) -> (B,) float32.

    Entry b = the mean over sample b's rows of -y·log(-expm1(-(τ + eps))) + (1 - y)·τ, τ = max(σ, 0)·s
    (``density_bce_loss`` on that sample's rows); 0 for a sample without rows."""
    _check_rows("density_bce_per_sample", sample, batch_size, sigma=sigma, target=target)
    if not float(voxel_size) > 0:
        raise ValueError(f"density_bce_per_sample: voxel_size must be > 0, got {voxel_size}")
    tau = sigma.float().clamp_min(0.0) * float(voxel_size)
    y = target.float()
    per = -(y * torch.log(-torch.expm1(-(tau + eps)))) + (1.0 - y) * tau  # (M,)
    return mean_per_sample(per, sample, batch_size)


def _check_ray_samples(fn: str, name: str, values: Tensor, t: Tensor, target: Tensor, ray_sample: Tensor,
                       batch_size: int, margin: float) -> None:
    """values, t (R, S) per ray sample; target, ray_sample (R,); margin in [0, 1)."""
    _check_rows(fn, ray_sample, batch_size, target=target)
    if values.dim() != 2 or values.shape != t.shape or values.shape[0] != target.shape[0]:
        raise ValueError(f"{fn}: {name} and t must be (R, S) with R = {target.shape[0]}, got "
                         f"{tuple(values.shape)} and {tuple(t.shape)}")
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"{fn}: margin must be in [0, 1), got {margin}")


def free_space_per_sample(sigma: Tensor, t: Tensor, target: Tensor, voxel_size: float, ray_sample: Tensor,
                          batch_size: int, margin: float = 0.05) -> Tensor:
    """Free-space BCE of each sample: the mean of τ = max(σ, 0)·s over the ray samples in front of the hit.

    sigma, t (R, S) densities and z-depths of the ray samples; target (R,) LiDAR z-depth (0 = no hit);
    ray_sample (R,) long batch element of each ray -> (B,) float32. A ray sample with t < (1 - margin) · target
    lies in the free space between the camera and the LiDAR hit, so its occupancy 1 - exp(-σ s) has label 0
    and its BCE is -log(1 - p) = τ. The gradient does not vanish when the ray already stops early (unlike a
    penalty on rendering weights). Rays whose hit lies outside the grid count: their free space is still free.
    0 for a sample without such ray samples."""
    _check_ray_samples("free_space_per_sample", "sigma", sigma, t, target, ray_sample, batch_size, margin)
    if not float(voxel_size) > 0:
        raise ValueError(f"free_space_per_sample: voxel_size must be > 0, got {voxel_size}")
    tgt = target.float().unsqueeze(1)  # (R, 1)
    front = (t.float() < (1.0 - margin) * tgt) & (tgt > 0)  # (R, S)
    tau = torch.where(front, sigma.float().clamp_min(0.0) * float(voxel_size), sigma.new_zeros((), dtype=torch.float32))
    return mean_per_sample(tau.sum(1), ray_sample, batch_size, counts=front.sum(1))  # (R,) -> (B,)


def surface_per_sample(weights: Tensor, t: Tensor, target: Tensor, inside: Tensor | None, ray_sample: Tensor,
                       batch_size: int, margin: float = 0.05, eps: float = 1e-4) -> Tensor:
    """Surface term of each sample: the mean over its rays of -log(max(A, eps)), A = Σ w_i over the ray samples
    with t_i <= (1 + margin) · target, the opacity the ray has accumulated just behind its LiDAR hit.

    weights, t (R, S) rendering weights and z-depths of the ray samples; target (R,) LiDAR z-depth (0 = no
    hit); inside (R,) bool rays whose hit lies inside the grid, or None (every ray): beyond the grid there is
    no density to stop a ray; ray_sample (R,) long -> (B,) float32. The free-space term alone lets the ray run
    on past the hit; this one asks it to stop there. Its gradient grows as the ray stays transparent
    (∂A/∂σ_j = δ_j (1 - A) for the samples before the bound). 0 for a sample without such rays."""
    _check_ray_samples("surface_per_sample", "weights", weights, t, target, ray_sample, batch_size, margin)
    tgt = target.float()
    keep = tgt > 0 if inside is None else (tgt > 0) & inside.to(torch.bool)  # (R,)
    within = t.float() <= (1.0 + margin) * tgt.unsqueeze(1)  # (R, S)
    opacity = torch.where(within, weights.float(), weights.new_zeros((), dtype=torch.float32)).sum(1)  # (R,)
    per = torch.where(keep, -torch.log(opacity.clamp(eps, 1.0)), opacity.new_zeros(()))
    return mean_per_sample(per, ray_sample, batch_size, counts=keep)  # (R,) -> (B,)


def mean_per_sample(values: Tensor, sample: Tensor, batch_size: int, counts: Tensor | None = None) -> Tensor:
    """values (M,), sample (M,) -> (B,) float32: the mean of each sample's rows, 0 for a sample without rows.
    counts (M,) or None (1 each): how many entries a row stands for, its value being their sum (the mean is
    Σ values / Σ counts over the sample's rows; a row of count 0 adds nothing)."""
    _check_rows("mean_per_sample", sample, batch_size, values=values)
    v = values.float()
    n = torch.ones_like(v) if counts is None else counts.float()
    sums = group_sum(torch.stack([v, n], 1), sample.long(), batch_size)  # (M, 2) -> (B, 2)
    return sums[:, 0] / sums[:, 1].clamp_min(1.0)


class NerfLoss:
    """silog_lambda: SILog λ; depth_weight w_d, bce_weight w_b; free_space_weight w_f (``free_space_per_sample``),
    surface_weight w_s (``surface_per_sample``) and their ray_margin (w_f = w_s = 0 is the paper's loss);
    gaussian_weight w_g (probabilistic sampler)."""

    def __init__(self, silog_lambda: float = 0.85, depth_weight: float = 1.0, bce_weight: float = 1.0,
                 gaussian_weight: float = 0.01, free_space_weight: float = 0.0, surface_weight: float = 0.0,
                 ray_margin: float = 0.05) -> None:
        if free_space_weight < 0 or surface_weight < 0 or not 0.0 <= ray_margin < 1.0:
            raise ValueError(f"NerfLoss: need free_space_weight >= 0, surface_weight >= 0 and ray_margin in [0, 1), "
                             f"got {free_space_weight}, {surface_weight}, {ray_margin}")
        self.silog_lambda, self.depth_weight, self.bce_weight = silog_lambda, depth_weight, bce_weight
        self.gaussian_weight = gaussian_weight
        self.free_space_weight, self.surface_weight = float(free_space_weight), float(surface_weight)
        self.ray_margin = float(ray_margin)

    def __call__(self, o, batch_size: int) -> BranchLoss:
        """o: a ``NerfLevelOutput``; batch_size B -> BranchLoss with terms silog, bce (free, surface, gauss), each the
        mean over the B samples of the per-sample value."""
        b = batch_size
        target = o.depth_target if o.depth_mask is None else torch.where(o.depth_mask, o.depth_target, 0.0)
        depth = silog_per_sample(o.depth_pred, target, o.ray_batch, b, lam=self.silog_lambda).mean()  # (B,) -> ()
        bce = density_bce_per_sample(o.bce_sigma, o.voxel_size, o.bce_target, o.bce_batch, b).mean()  # (B,) -> ()
        terms = {"silog": depth.detach(), "bce": bce.detach()}
        value = self.depth_weight * depth + self.bce_weight * bce
        if self.free_space_weight > 0 and o.sigma.numel() > 0:
            free = free_space_per_sample(o.sigma, o.t, o.depth_target, o.voxel_size, o.ray_batch, b,
                                         self.ray_margin).mean()  # (B,) -> ()
            terms["free"] = free.detach()
            value = value + self.free_space_weight * free
        if self.surface_weight > 0 and o.weights.numel() > 0:
            surface = surface_per_sample(o.weights, o.t, o.depth_target, o.depth_inside, o.ray_batch, b,
                                         self.ray_margin).mean()  # (B,) -> ()
            terms["surface"] = surface.detach()
            value = value + self.surface_weight * surface
        dist = o.gaussian_distance()
        if dist is not None:  # probabilistic sampler: pull the closest Gaussian to the LiDAR depth
            extra = self.gaussian_weight * mean_per_sample(dist, o.ray_batch, b).mean()  # (B,) -> ()
            terms["gauss"] = extra.detach()
            value = value + extra
        return BranchLoss(value, terms)
