"""Semantic occupancy losses: cross-entropy and MonoScene's scene-class affinity losses (anchors §1.10).

Every function takes dense logits (B, C, X, Y, Z) (any number of spatial dims) with target (B, X, Y, Z),
or sparse logits (M, C) with target (M,); target holds class ids, class 0 = empty, ``ignore_index`` = not
supervised. Losses are computed in float32 and pooled over the whole batch (all voxels of all samples),
as SurroundOcc / MonoScene do. If no voxel is supervised they return 0 that still has a grad_fn.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from hybridocc.losses._shapes import flatten_logits

_TINY = 1e-12


def _zero(logits: Tensor) -> Tensor:
    return logits.sum() * 0.0


def _neg_log(x: Tensor) -> Tensor:
    """-log(x) for a ratio in (0, 1] (BCE against target 1), with x clamped to [1e-12, 1].

    Written out instead of ``F.binary_cross_entropy`` because that op refuses to run under CUDA autocast.
    """
    return -torch.log(x.clamp(_TINY, 1.0))


def _guarded_neg_log(num: Tensor, den: Tensor) -> Tensor:
    """-log(num / den) where den > 0, else 0 (the term is skipped)."""
    return torch.where(den > 0, _neg_log(num / den.clamp_min(_TINY)), num.new_zeros(()))


def ce_loss(logits: Tensor, target: Tensor, ignore_index: int = 255,
            class_weights: Tensor | Sequence[float] | None = None) -> Tensor:
    """Multi-class cross-entropy, mean over supervised voxels (weighted mean with ``class_weights``).

    logits (B, C, *S) or (M, C); target (B, *S) or (M,) int; class_weights (C,) or None
    (SurroundOcc: None; MonoScene SemanticKITTI: 1/ln(freq + 1e-3), anchors §5.4). Returns a scalar.
    """
    flat, tgt = flatten_logits(logits, target, "ce_loss")
    weight = None
    if class_weights is not None:
        weight = torch.as_tensor(class_weights, dtype=torch.float32, device=flat.device)
        if weight.shape != (flat.shape[1],):
            raise ValueError(f"ce_loss: class_weights must have shape ({flat.shape[1]},), got {tuple(weight.shape)}")
    keep = tgt != ignore_index
    if not bool(keep.any()):
        return _zero(logits)
    bad = keep & ((tgt < 0) | (tgt >= flat.shape[1]))
    if bool(bad.any()):
        raise ValueError(f"ce_loss: target holds label {tgt[bad][0].item()}, expected [0, {flat.shape[1]}) "
                         f"or ignore {ignore_index}")
    return F.cross_entropy(flat[keep], tgt[keep], weight=weight)


def geo_scal_loss(logits: Tensor, target: Tensor, ignore_index: int = 255) -> Tensor:
    """MonoScene geometry scene-class affinity loss (class-agnostic precision, recall, specificity).

    logits (B, C, *S) or (M, C) with class 0 = empty; target (B, *S) or (M,). With p = softmax(logits),
    p_o = 1 - p[0], t_o = (target != 0) over supervised voxels:
    loss = -log(Σp_o t_o / Σp_o) - log(Σp_o t_o / Σt_o) - log(Σ(1-p_o)(1-t_o) / Σ(1-t_o)).
    A term whose denominator is 0 (e.g. no occupied voxel in the target) is skipped (MonoScene would
    produce NaN there). Scalar.
    """
    flat, tgt = flatten_logits(logits, target, "geo_scal_loss")
    keep = tgt != ignore_index
    if not bool(keep.any()):
        return _zero(logits)
    p_empty = torch.softmax(flat[keep], dim=1)[:, 0]
    p_occ = 1.0 - p_empty
    t_occ = (tgt[keep] != 0).float()
    inter = (p_occ * t_occ).sum()
    precision = _guarded_neg_log(inter, p_occ.sum())
    recall = _guarded_neg_log(inter, t_occ.sum())
    specificity = _guarded_neg_log((p_empty * (1.0 - t_occ)).sum(), (1.0 - t_occ).sum())
    return precision + recall + specificity


def sem_scal_loss(logits: Tensor, target: Tensor, ignore_index: int = 255) -> Tensor:
    """MonoScene semantic scene-class affinity loss, averaged over the classes present in the target.

    logits (B, C, *S) or (M, C); target (B, *S) or (M,). For every class c (0 included) that occurs
    among the supervised voxels, with p_c = softmax[c] and t_c = (target == c):
    L_c = -log(Σp_c t_c / Σp_c) - log(Σp_c t_c / Σt_c) - log(Σ(1-p_c)(1-t_c) / Σ(1-t_c)),
    each term skipped when its denominator is 0. Returns mean_c L_c over present classes (scalar).
    """
    flat, tgt = flatten_logits(logits, target, "sem_scal_loss")
    keep = tgt != ignore_index
    if not bool(keep.any()):
        return _zero(logits)
    c = flat.shape[1]
    tgt = tgt[keep]
    bad = (tgt < 0) | (tgt >= c)
    if bool(bad.any()):
        raise ValueError(f"sem_scal_loss: target holds label {tgt[bad][0].item()}, expected [0, {c}) or ignore")
    prob = torch.softmax(flat[keep], dim=1)                       # (N, C)
    onehot = F.one_hot(tgt, c).float()                            # (N, C)
    inter = (prob * onehot).sum(0)                                # (C,)
    t_sum = onehot.sum(0)
    precision = _guarded_neg_log(inter, prob.sum(0))
    recall = _guarded_neg_log(inter, t_sum)
    specificity = _guarded_neg_log(((1.0 - prob) * (1.0 - onehot)).sum(0), (1.0 - onehot).sum(0))
    present = (t_sum > 0).float()
    per_class = (precision + recall + specificity) * present
    return per_class.sum() / present.sum()
