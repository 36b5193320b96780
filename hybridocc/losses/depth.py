"""Depth supervision of the NeRF branch: scale-invariant log loss (Eigen et al. 2014)."""

from __future__ import annotations

import torch
from torch import Tensor


def silog_loss(pred: Tensor, target: Tensor, valid: Tensor | None = None, lam: float = 0.85,
               scale: float = 1.0, min_depth: float = 1e-3) -> Tensor:
    """SILog = scale · sqrt(mean(d²) - lam · mean(d)²), d = log(max(pred, min_depth)) - log(target).

    pred, target: depths of the same (any) shape, e.g. rendered ray depths (R,) or (B, N, H, W); valid:
    same shape bool or None. Pixels with ``target > 0`` (and ``valid``) are used, pooled over the whole
    input (one mean over all valid pixels of the batch, not a mean of per-image losses).

    lam = 0.85 and the sqrt follow BTS / AdaBins (the common "SILog" of depth estimation); lam = 1 is
    fully scale invariant, Eigen's paper uses 0.5. scale = 1.0 keeps the loss in log-depth units so that
    the paper's level weights α_l and β balance it against the other terms as written; BTS/AdaBins use
    scale = 10, which only rescales it. The argument of the sqrt is floored at 1e-12 (finite gradient
    at a perfect, or perfectly scaled with lam = 1, prediction). Returns 0 with grad_fn when no pixel
    is valid. Scalar float32. No host sync: invalid pixels are masked (not removed) and the means divide
    by the clamped count, so the empty case needs no branch.
    """
    if pred.shape != target.shape:
        raise ValueError(f"silog_loss: pred shape {tuple(pred.shape)} != target shape {tuple(target.shape)}")
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"silog_loss: lam must be in [0, 1], got {lam}")
    keep = target > 0
    if valid is not None:
        if valid.shape != target.shape:
            raise ValueError(f"silog_loss: valid shape {tuple(valid.shape)} != target shape {tuple(target.shape)}")
        keep = keep & valid.to(torch.bool)
    one = torch.ones((), dtype=torch.float32, device=pred.device)
    p = torch.where(keep, pred.float(), one).clamp_min(min_depth)  # 1 at masked pixels: finite log, no NaN grad
    t = torch.where(keep, target.float(), one)
    d = torch.where(keep, torch.log(p) - torch.log(t), one.new_zeros(()))
    count = keep.sum()
    n = count.clamp_min(1).to(torch.float32)
    mean = d.sum() / n
    var = d.square().sum() / n - lam * mean.square()
    loss = torch.sqrt(var.clamp_min(1e-12)) * scale
    return torch.where(count > 0, loss, loss.new_zeros(()))
