"""The training objective L = L_exp + β L_imp (paper §III-E), every term logged separately.

L_exp = Σ_l α_l CE_l over the level's query voxels (+ geo/sem scal when enabled); unselected voxels are
predicted empty by construction and carry no gradient. L_imp = Σ_{l=2..4} α_l (w_d SILog_l + w_b BCE_l)
(+ a Gaussian-mean depth term for the probabilistic sampler). α_l = decay^(L - l).

Every term is computed per sample and then averaged over the B samples of the batch, so each sample weighs
the same whatever its number of query voxels or rays. This makes a 1-process batch of B exactly the mean of
B single-sample losses, which is what DDP's gradient averaging computes over B ranks.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hybridocc.data.batch import OccBatch
from hybridocc.losses import ce_loss, density_bce_loss, geo_scal_loss, level_weights, multiscale_labels, sem_scal_loss, silog_loss
from hybridocc.model.outputs import HybridOccOutput


def per_sample_mean(fn, sample: Tensor, batch_size: int, *tensors: Tensor) -> Tensor:
    """mean over b < B of fn(*(t[sample == b] for t in tensors)); sample (M,) long batch index of each row."""
    values = [fn(*(t[sample == b] for t in tensors)) for b in range(batch_size)]
    return torch.stack(values).mean()


class HybridOccCriterion:
    def __init__(self, num_levels: int = 4, level_decay: float = 0.5, beta_imp: float = 0.5, scal: bool = False,
                 silog_lambda: float = 0.85, depth_weight: float = 1.0, bce_weight: float = 1.0,
                 class_weights: Tensor | None = None, ignore_index: int = 255):
        self.alpha = level_weights(num_levels, level_decay)
        self.num_levels = num_levels
        self.beta, self.scal, self.silog_lambda = beta_imp, scal, silog_lambda
        self.depth_weight, self.bce_weight = depth_weight, bce_weight
        self.class_weights, self.ignore_index = class_weights, ignore_index

    def __call__(self, output: HybridOccOutput, batch: OccBatch) -> dict[str, Tensor]:
        if batch.voxels is None:
            raise ValueError("losses need ground-truth voxels in the batch")
        terms: dict[str, Tensor] = {}
        anchor = next(p.logits for p in output.levels if p is not None)
        l_exp = anchor.new_zeros(())
        for l, pred in enumerate(output.levels):
            if pred is None:
                continue
            factor = 2 ** (self.num_levels - 1 - l)
            gt = batch.voxels if factor == 1 else multiscale_labels(batch.voxels, factor)
            target = pred.queries.gather_dense(gt)
            sample, b = pred.queries.batch, pred.queries.batch_size
            weights = None if self.class_weights is None else self.class_weights.to(pred.logits.device)
            loss = per_sample_mean(lambda x, t: ce_loss(x, t, self.ignore_index, weights), sample, b, pred.logits, target)
            terms[f"ce_{l + 1}"] = loss.detach()
            if self.scal and pred.logits.shape[0] > 0:
                sem = per_sample_mean(lambda x, t: sem_scal_loss(x, t, self.ignore_index), sample, b, pred.logits, target)
                geo = per_sample_mean(lambda x, t: geo_scal_loss(x, t, self.ignore_index), sample, b, pred.logits, target)
                terms[f"sem_scal_{l + 1}"], terms[f"geo_scal_{l + 1}"] = sem.detach(), geo.detach()
                loss = loss + sem + geo
            l_exp = l_exp + self.alpha[l] * loss
        total = l_exp
        terms["loss_exp"] = l_exp.detach()
        nerf_outs = [o for o in output.nerf if o is not None]
        if nerf_outs:
            l_imp = anchor.new_zeros(())
            for i, o in enumerate(output.nerf):
                if o is None:
                    continue
                l = i + 1  # NeRF outputs are for V2..V4
                b = batch.batch_size
                depth = per_sample_mean(lambda p, t: silog_loss(p, t, lam=self.silog_lambda), o.ray_batch, b,
                                        o.depth_pred, o.depth_target)
                bce = per_sample_mean(lambda s_, t: density_bce_loss(s_, o.voxel_size, t), o.bce_batch, b,
                                      o.bce_sigma, o.bce_target)
                terms[f"silog_{l + 1}"], terms[f"bce_{l + 1}"] = depth.detach(), bce.detach()
                level = self.depth_weight * depth + self.bce_weight * bce
                dist = o.gaussian_distance()
                if dist is not None:  # probabilistic sampler: pull the closest Gaussian to the LiDAR depth
                    extra = 0.01 * per_sample_mean(lambda d: d.mean() if d.numel() else d.sum(), o.ray_batch, b, dist)
                    terms[f"gauss_{l + 1}"] = extra.detach()
                    level = level + extra
                l_imp = l_imp + self.alpha[l] * level
            terms["loss_imp"] = l_imp.detach()
            total = total + self.beta * l_imp
        terms["total"] = total
        return terms
