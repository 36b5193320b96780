"""Semantic occupancy losses: cross-entropy and MonoScene's scene-class affinity losses (anchors §1.10).

Every function takes dense logits (B, C, X, Y, Z) (any number of spatial dims) with target (B, X, Y, Z),
or sparse logits (M, C) with target (M,); target holds class ids, class 0 = empty, ``ignore_index`` = not
supervised. Losses are computed in float32 and pooled over the whole batch (all voxels of all samples),
as SurroundOcc / MonoScene do. If no voxel is supervised they return 0 that still has a grad_fn.

The ``*_per_sample`` forms take sparse logits with ``sample`` (M,), the batch element of each row, and
return (B,) losses, each pooled over its own sample's rows (what the criterion averages); the scalar forms
are the same computation with every row in one sample. No host sync and no data-dependent shape: ignored
voxels are masked, not removed, an empty sample gives 0 through a clamped denominator instead of a branch,
and per-sample sums are masked reductions (deterministic, unlike atomics). The label range (``[0, C)`` or
``ignore_index``) is checked where the data is read (the datasets) and here only with the debug checks on
(``hybridocc.ops.debug``); off, torch's own index check catches a bad label.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from hybridocc.losses._shapes import flatten_logits
from hybridocc.ops.debug import checks_enabled

_TINY = 1e-12


def _neg_log(x: Tensor) -> Tensor:
    """-log(x) for a ratio in (0, 1] (BCE against target 1), with x clamped to [1e-12, 1].

    Written out instead of ``F.binary_cross_entropy`` because that op refuses to run under CUDA autocast.
    """
    return -torch.log(x.clamp(_TINY, 1.0))


def _guarded_neg_log(num: Tensor, den: Tensor) -> Tensor:
    """-log(num / den) where den > 0, else 0 (the term is skipped)."""
    return torch.where(den > 0, _neg_log(num / den.clamp_min(_TINY)), num.new_zeros(()))


def group_sum(values: Tensor, sample: Tensor | None, batch_size: int) -> Tensor:
    """values (N, *F) -> (B, *F): sums of the rows of each sample; sample (N,) long in [0, B) or None (one group).

    A masked reduction per sample (B x N x F work, B is small) instead of ``index_add_``: deterministic on
    CUDA, where index_add_ uses atomics. Same sums as ``values[sample == b].sum(0)`` up to summation order."""
    if sample is None or batch_size == 1:
        return values.sum(0, keepdim=True)
    if sample.shape != values.shape[:1]:
        raise ValueError(f"group_sum: sample must be ({values.shape[0]},), got {tuple(sample.shape)}")
    trailing = (1,) * (values.dim() - 1)
    member = sample.view(1, -1, *trailing) == torch.arange(batch_size, device=sample.device).view(-1, 1, *trailing)
    return torch.where(member, values.unsqueeze(0), values.new_zeros(())).sum(1)  # (B, N, *F) -> (B, *F)


def _prepare(logits: Tensor, target: Tensor, sample: Tensor | None, batch_size: int, ignore_index: int,
             fn: str) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """-> flat logits (N, C) float32, target (N,) with ignored rows set to 0, keep (N,) bool, sample or None."""
    flat, tgt = flatten_logits(logits, target, fn)
    if sample is not None:
        if logits.dim() != 2:
            raise ValueError(f"{fn}: per-sample losses take sparse logits (M, C), got shape {tuple(logits.shape)}")
        if sample.shape != tgt.shape or sample.is_floating_point():
            raise ValueError(f"{fn}: sample must be an integer tensor of shape {tuple(tgt.shape)}, "
                             f"got {tuple(sample.shape)} {sample.dtype}")
        if int(batch_size) < 1:
            raise ValueError(f"{fn}: batch_size must be >= 1, got {batch_size}")
        sample = sample.long()
    keep = tgt != ignore_index
    c = flat.shape[1]
    if checks_enabled():
        bad = keep & ((tgt < 0) | (tgt >= c))
        if bool(bad.any()):
            raise ValueError(f"{fn}: target holds label {tgt[bad][0].item()}, expected [0, {c}) or ignore {ignore_index}")
    return flat, torch.where(keep, tgt, torch.zeros_like(tgt)), keep, sample


def ce_loss_per_sample(logits: Tensor, target: Tensor, sample: Tensor, batch_size: int, ignore_index: int = 255,
                       class_weights: Tensor | Sequence[float] | None = None) -> Tensor:
    """Cross-entropy of each sample: logits (M, C), target (M,), sample (M,) in [0, B) -> (B,).

    Entry b = sum_i w_{t_i} CE_i / sum_i w_{t_i} over the supervised rows i of sample b (w = 1 without
    class weights), 0 for a sample without any."""
    return _ce(logits, target, sample, batch_size, ignore_index, class_weights, "ce_loss_per_sample")


def ce_loss(logits: Tensor, target: Tensor, ignore_index: int = 255,
            class_weights: Tensor | Sequence[float] | None = None) -> Tensor:
    """Multi-class cross-entropy, mean over supervised voxels (weighted mean with ``class_weights``).

    logits (B, C, *S) or (M, C); target (B, *S) or (M,) int; class_weights (C,) or None
    (SurroundOcc: None; MonoScene SemanticKITTI: 1/ln(freq + 1e-3), anchors §5.4). Returns a scalar.
    """
    return _ce(logits, target, None, 1, ignore_index, class_weights, "ce_loss")[0]


def _ce(logits, target, sample, batch_size, ignore_index, class_weights, fn: str) -> Tensor:
    flat, tgt, keep, sample = _prepare(logits, target, sample, batch_size, ignore_index, fn)
    c = flat.shape[1]
    if class_weights is None:
        w = keep.to(flat.dtype)
    else:
        weight = torch.as_tensor(class_weights, dtype=torch.float32, device=flat.device)
        if weight.shape != (c,):
            raise ValueError(f"{fn}: class_weights must have shape ({c},), got {tuple(weight.shape)}")
        w = weight[tgt] * keep
    per = F.cross_entropy(flat, tgt, reduction="none")  # (N,) unweighted CE of every row
    sums = group_sum(torch.stack([per * w, w], 1), sample, batch_size)  # (N, 2) -> (B, 2)
    num, den = sums[:, 0], sums[:, 1]
    return num / torch.where(den > 0, den, torch.ones_like(den))


def geo_scal_loss_per_sample(logits: Tensor, target: Tensor, sample: Tensor, batch_size: int,
                             ignore_index: int = 255) -> Tensor:
    """geo_scal_loss of each sample: logits (M, C), target (M,), sample (M,) -> (B,) (0 without supervision)."""
    return _geo_scal(logits, target, sample, batch_size, ignore_index, "geo_scal_loss_per_sample")


def geo_scal_loss(logits: Tensor, target: Tensor, ignore_index: int = 255) -> Tensor:
    """MonoScene geometry scene-class affinity loss (class-agnostic precision, recall, specificity).

    logits (B, C, *S) or (M, C) with class 0 = empty; target (B, *S) or (M,). With p = softmax(logits),
    p_o = 1 - p[0], t_o = (target != 0) over supervised voxels:
    loss = -log(Σp_o t_o / Σp_o) - log(Σp_o t_o / Σt_o) - log(Σ(1-p_o)(1-t_o) / Σ(1-t_o)).
    A term whose denominator is 0 (e.g. no occupied voxel in the target) is skipped (MonoScene would
    produce NaN there). Scalar.
    """
    return _geo_scal(logits, target, None, 1, ignore_index, "geo_scal_loss")[0]


def _geo_scal(logits, target, sample, batch_size, ignore_index, fn: str) -> Tensor:
    flat, tgt, keep, sample = _prepare(logits, target, sample, batch_size, ignore_index, fn)
    k = keep.to(flat.dtype)
    p_empty = torch.softmax(flat, dim=1)[:, 0]
    p_occ = 1.0 - p_empty
    t_occ = (tgt != 0).to(flat.dtype)  # ignored rows: tgt = 0, masked by k below
    # (N, 5): p_o t_o, p_o, t_o, p_e (1 - t_o), 1 - t_o over the supervised rows -> (B, 5) sums
    rows = torch.stack([p_occ * t_occ, p_occ, t_occ, p_empty * (1.0 - t_occ), 1.0 - t_occ], 1) * k.unsqueeze(1)
    s = group_sum(rows, sample, batch_size)
    inter = s[:, 0]
    precision = _guarded_neg_log(inter, s[:, 1])
    recall = _guarded_neg_log(inter, s[:, 2])
    specificity = _guarded_neg_log(s[:, 3], s[:, 4])
    return precision + recall + specificity


def sem_scal_loss_per_sample(logits: Tensor, target: Tensor, sample: Tensor, batch_size: int,
                             ignore_index: int = 255) -> Tensor:
    """sem_scal_loss of each sample: logits (M, C), target (M,), sample (M,) -> (B,) (0 without supervision)."""
    return _sem_scal(logits, target, sample, batch_size, ignore_index, "sem_scal_loss_per_sample")


def sem_scal_loss(logits: Tensor, target: Tensor, ignore_index: int = 255) -> Tensor:
    """MonoScene semantic scene-class affinity loss, averaged over the classes present in the target.

    logits (B, C, *S) or (M, C); target (B, *S) or (M,). For every class c (0 included) that occurs
    among the supervised voxels, with p_c = softmax[c] and t_c = (target == c):
    L_c = -log(Σp_c t_c / Σp_c) - log(Σp_c t_c / Σt_c) - log(Σ(1-p_c)(1-t_c) / Σ(1-t_c)),
    each term skipped when its denominator is 0. Returns mean_c L_c over present classes (scalar).
    """
    return _sem_scal(logits, target, None, 1, ignore_index, "sem_scal_loss")[0]


def _sem_scal(logits, target, sample, batch_size, ignore_index, fn: str) -> Tensor:
    flat, tgt, keep, sample = _prepare(logits, target, sample, batch_size, ignore_index, fn)
    c = flat.shape[1]
    k = keep.to(flat.dtype).unsqueeze(1)                          # (N, 1)
    prob = torch.softmax(flat, dim=1)                             # (N, C)
    onehot = F.one_hot(tgt, c).to(flat.dtype) * k                 # (N, C), 0 on ignored rows
    # (N, 5, C): p t, p, t, (1 - p)(1 - t), 1 - t over the supervised rows -> (B, 5, C) sums
    rows = torch.stack([prob * onehot, prob * k, onehot, (1.0 - prob) * (k - onehot), k - onehot], 1)
    s = group_sum(rows, sample, batch_size)
    inter, t_sum = s[:, 0], s[:, 2]
    precision = _guarded_neg_log(inter, s[:, 1])
    recall = _guarded_neg_log(inter, t_sum)
    specificity = _guarded_neg_log(s[:, 3], s[:, 4])
    present = (t_sum > 0).to(flat.dtype)                          # (B, C)
    per_class = (precision + recall + specificity) * present
    return per_class.sum(1) / present.sum(1).clamp_min(1.0)
