"""The training objective L = L_exp + β L_imp (paper §III-E), every term logged separately.

L_exp = Σ_l α_l CE_l over the level's query voxels (+ geo/sem scal when enabled); unselected voxels are
predicted empty by construction and carry no gradient. L_imp = Σ_l α_l branch_loss_l: the implicit
branch's own loss at each level it serves (NeRF: w_d SILog_l + w_b BCE_l (+ a Gaussian-mean depth term for
the probabilistic sampler), see ``hybridocc.model.nerf.loss``); the criterion only weighs and logs its
terms as ``<name>_<l+1>``. α_l = decay^(L - l). Targets come from the batch's label pyramid. With the depth
cue (``model.transformer.depth_cue``), L also has w_c · CE of its depth bins against the batch's LiDAR depth
(``depth_cue``, ``hybridocc.model.transformer.depth_cue``).

Every term is computed per sample and then averaged over the B samples of the batch, so each sample weighs
the same whatever its number of query voxels or rays. This makes a 1-process batch of B exactly the mean of
B single-sample losses, which is what DDP's gradient averaging computes over B ranks. The per-sample values
come from one batched computation per term (``losses.*_per_sample``: no Python loop over samples, no host
sync); the terms are tensors, read by the trainer on log steps only.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hybridocc.data.batch import OccBatch
from hybridocc.losses import ce_loss_per_sample, geo_scal_loss_per_sample, level_weights, sem_scal_loss_per_sample
from hybridocc.model.outputs import HybridOccOutput
from hybridocc.model.transformer.depth_cue import depth_bin_targets, depth_ce_per_sample


class HybridOccCriterion:
    def __init__(self, num_levels: int = 4, level_decay: float = 0.5, beta_imp: float = 0.5, scal: bool = False,
                 class_weights: Tensor | None = None, ignore_index: int = 255, depth_cue_weight: float = 1.0):
        self.alpha = level_weights(num_levels, level_decay)
        self.depth_cue_weight = float(depth_cue_weight)
        self.num_levels = num_levels
        self.beta, self.scal = beta_imp, scal
        self.class_weights, self.ignore_index = class_weights, ignore_index
        self._weights_on: dict[torch.device, Tensor] = {}  # class_weights moved to each device once

    def _weights(self, device: torch.device) -> Tensor | None:
        if self.class_weights is None:
            return None
        if device not in self._weights_on:
            self._weights_on[device] = self.class_weights.to(device)
        return self._weights_on[device]

    def __call__(self, output: HybridOccOutput, batch: OccBatch) -> dict[str, Tensor]:
        """-> the logged terms (detached) and ``total`` = L_exp + β L_imp (with gradients)."""
        return self.parts(output, batch)[0]

    def parts(self, output: HybridOccOutput, batch: OccBatch) -> tuple[dict[str, Tensor], Tensor, Tensor | None]:
        """-> (the terms of ``__call__``, L_exp, L_imp or None without an implicit branch loss), the two
        losses with gradients (e.g. to compare their gradients, ``model.diagnostics``)."""
        if batch.voxels is None or batch.labels is None:
            raise ValueError("losses need ground-truth voxels and their label pyramid in the batch (data.batch.collate)")
        if len(output.levels) != len(batch.labels):
            raise ValueError(f"criterion: {len(output.levels)} output levels but {len(batch.labels)} label levels")
        terms: dict[str, Tensor] = {}
        anchor = next(lv.prediction.logits for lv in output.levels if lv.prediction is not None)
        l_exp = anchor.new_zeros(())
        for l, level in enumerate(output.levels):
            pred = level.prediction
            if pred is None:
                continue
            target = pred.queries.gather_dense(batch.labels[l])  # (M,) labels at the query voxels
            sample, b = pred.queries.batch, pred.queries.batch_size
            weights = self._weights(pred.logits.device)
            loss = ce_loss_per_sample(pred.logits, target, sample, b, self.ignore_index, weights).mean()  # (B,) -> ()
            terms[f"ce_{l + 1}"] = loss.detach()
            if self.scal and pred.logits.shape[0] > 0:
                sem = sem_scal_loss_per_sample(pred.logits, target, sample, b, self.ignore_index).mean()
                geo = geo_scal_loss_per_sample(pred.logits, target, sample, b, self.ignore_index).mean()
                terms[f"sem_scal_{l + 1}"], terms[f"geo_scal_{l + 1}"] = sem.detach(), geo.detach()
                loss = loss + sem + geo
            l_exp = l_exp + self.alpha[l] * loss
        total = l_exp
        terms["loss_exp"] = l_exp.detach()
        branch = [(l, lv.branch_loss) for l, lv in enumerate(output.levels) if lv.branch_loss is not None]
        l_imp = None
        if branch:
            l_imp = anchor.new_zeros(())
            for l, loss in branch:
                terms.update({f"{name}_{l + 1}": v for name, v in loss.terms.items()})
                l_imp = l_imp + self.alpha[l] * loss.value
            terms["loss_imp"] = l_imp.detach()
            total = total + self.beta * l_imp
        if output.depth is not None:
            logits = output.depth.logits  # (B, N, D, h, w)
            if batch.depth is None or tuple(batch.depth.shape[:2]) != tuple(logits.shape[:2]):
                raise ValueError("the depth cue (model.transformer.depth_cue) trains on the batch's LiDAR depth "
                                 f"(OccBatch.depth (B, N, H, W)), got "
                                 f"{None if batch.depth is None else tuple(batch.depth.shape)} for logits "
                                 f"{tuple(logits.shape)}")
            targets = depth_bin_targets(batch.depth, tuple(logits.shape[-2:]), logits.shape[2], output.depth.far)
            cue = depth_ce_per_sample(logits, targets).mean()  # (B,) -> ()
            terms["depth_cue"] = cue.detach()
            total = total + self.depth_cue_weight * cue
        terms["total"] = total
        return terms, l_exp, l_imp
