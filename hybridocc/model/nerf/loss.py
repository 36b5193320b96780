"""The NeRF branch's own loss at one level (paper §III-E, L_imp per level), owned by the branch.

level loss = w_d · SILog(rendered depth, LiDAR depth) + w_b · BCE(1 - exp(-σ s_l), occupied)
             (+ w_g · |closest Gaussian mean - LiDAR depth| with the probabilistic sampler),
each term a per-sample mean (``losses.per_sample_mean``). The criterion weighs it by α_l and β.
"""

from __future__ import annotations

from hybridocc.losses import density_bce_loss, per_sample_mean, silog_loss
from hybridocc.model.outputs import BranchLoss


class NerfLoss:
    """silog_lambda: SILog λ; depth_weight w_d, bce_weight w_b; gaussian_weight w_g (probabilistic sampler)."""

    def __init__(self, silog_lambda: float = 0.85, depth_weight: float = 1.0, bce_weight: float = 1.0,
                 gaussian_weight: float = 0.01) -> None:
        self.silog_lambda, self.depth_weight, self.bce_weight = silog_lambda, depth_weight, bce_weight
        self.gaussian_weight = gaussian_weight

    def __call__(self, o, batch_size: int) -> BranchLoss:
        """o: a ``NerfLevelOutput``; batch_size B -> BranchLoss with terms silog, bce (and gauss)."""
        b = batch_size
        depth = per_sample_mean(lambda p, t: silog_loss(p, t, lam=self.silog_lambda), o.ray_batch, b,
                                o.depth_pred, o.depth_target)
        bce = per_sample_mean(lambda s_, t: density_bce_loss(s_, o.voxel_size, t), o.bce_batch, b,
                              o.bce_sigma, o.bce_target)
        terms = {"silog": depth.detach(), "bce": bce.detach()}
        value = self.depth_weight * depth + self.bce_weight * bce
        dist = o.gaussian_distance()
        if dist is not None:  # probabilistic sampler: pull the closest Gaussian to the LiDAR depth
            extra = self.gaussian_weight * per_sample_mean(lambda d: d.mean() if d.numel() else d.sum(),
                                                           o.ray_batch, b, dist)
            terms["gauss"] = extra.detach()
            value = value + extra
        return BranchLoss(value, terms)
