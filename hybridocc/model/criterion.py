"""The training objective L = L_exp + β L_imp (paper §III-E), every term logged separately.

L_exp = Σ_l α_l CE_l over the level's query voxels (+ geo/sem scal when enabled); unselected voxels are
predicted empty by construction and carry no gradient. L_imp = Σ_{l=2..4} α_l (w_d SILog_l + w_b BCE_l)
(+ a Gaussian-mean depth term for the probabilistic sampler). α_l = decay^(L - l).
"""

from __future__ import annotations

import torch
from torch import Tensor

from hybridocc.data.batch import OccBatch
from hybridocc.losses import ce_loss, density_bce_loss, geo_scal_loss, level_weights, multiscale_labels, sem_scal_loss, silog_loss
from hybridocc.model.outputs import HybridOccOutput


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
            weights = None if self.class_weights is None else self.class_weights.to(pred.logits.device)
            loss = ce_loss(pred.logits, target, self.ignore_index, weights)
            terms[f"ce_{l + 1}"] = loss.detach()
            if self.scal and pred.logits.shape[0] > 0:
                sem = sem_scal_loss(pred.logits, target, self.ignore_index)
                geo = geo_scal_loss(pred.logits, target, self.ignore_index)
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
                depth = silog_loss(o.depth_pred, o.depth_target, lam=self.silog_lambda)
                bce = density_bce_loss(o.bce_sigma, o.voxel_size, o.bce_target)
                terms[f"silog_{l + 1}"], terms[f"bce_{l + 1}"] = depth.detach(), bce.detach()
                level = self.depth_weight * depth + self.bce_weight * bce
                dist = o.gaussian_distance()
                if dist is not None:  # probabilistic sampler: pull the closest Gaussian to the LiDAR depth
                    extra = 0.01 * dist.mean() if dist.numel() else dist.sum()
                    terms[f"gauss_{l + 1}"] = extra.detach()
                    level = level + extra
                l_imp = l_imp + self.alpha[l] * level
            terms["loss_imp"] = l_imp.detach()
            total = total + self.beta * l_imp
        terms["total"] = total
        return terms
