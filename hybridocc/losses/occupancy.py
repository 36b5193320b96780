"""Class-agnostic occupancy losses of the NeRF branch and the binary target they use."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from hybridocc.losses._shapes import masked_mean


def binary_occupancy(labels: Tensor, ignore_index: int = 255) -> tuple[Tensor, Tensor]:
    """labels (*S) int (0 = empty, 1..C-1 semantic, ignore_index) -> (target (*S) float32, valid (*S) bool).

    target = 1 for semantic classes, 0 for empty and for ignored voxels; valid = labels != ignore_index.
    """
    if labels.is_floating_point():
        raise ValueError(f"binary_occupancy: labels must be integer class ids, got dtype {labels.dtype}")
    valid = labels != ignore_index
    return ((labels != 0) & valid).float(), valid


def occupancy_bce_loss(pred: Tensor, target: Tensor, weight: Tensor | None = None, valid: Tensor | None = None,
                       *, from_logits: bool = True, eps: float = 1e-6) -> Tensor:
    """Binary cross-entropy of occupancy, mean over valid elements.

    pred (*S): logits (``from_logits=True``, computed with the stable log-sigmoid form) or probabilities
    in [0, 1] (``from_logits=False``, clamped to [eps, 1 - eps] so each term is at most -log(eps)).
    target (*S) in [0, 1]; weight broadcastable to (*S) (elementwise) or None; valid (*S) bool or None.
    Scalar float32. (For densities σ use :func:`density_bce_loss`, which needs no clamping of p.)
    """
    if pred.shape != target.shape:
        raise ValueError(f"occupancy_bce_loss: pred shape {tuple(pred.shape)} != target shape {tuple(target.shape)}")
    x = pred.float()
    y = target.float()
    if from_logits:
        per = F.binary_cross_entropy_with_logits(x, y, reduction="none")
    else:
        p = x.clamp(eps, 1.0 - eps)
        per = -(y * torch.log(p) + (1.0 - y) * torch.log1p(-p))
    return masked_mean(per, valid, weight, "occupancy_bce_loss")


def density_bce_loss(sigma: Tensor, voxel_size: float, target: Tensor, weight: Tensor | None = None,
                     valid: Tensor | None = None, eps: float = 1e-6) -> Tensor:
    """BCE of the occupancy p = 1 - exp(-σ·s) computed from the density σ directly.

    sigma (*S) ≥ 0 (softplus output; negatives are treated as 0); voxel_size s (metres, > 0);
    target (*S) in [0, 1]; weight broadcastable or None; valid (*S) bool or None.
    With τ = σ·s: log(1 - p) = -τ exactly, and log p = log(-expm1(-(τ + eps))). The eps shift bounds
    -log p by -log(eps) ≈ 13.8 and its slope by ~1/eps at σ = 0, so σ = 0 on an occupied voxel gets a
    finite, non-zero gradient; it changes p by at most eps. Large σ (1e4) is exact: -log p → 0 and the
    empty term is just τ. Mean over valid elements, scalar float32.
    """
    if sigma.shape != target.shape:
        raise ValueError(f"density_bce_loss: sigma shape {tuple(sigma.shape)} != target shape {tuple(target.shape)}")
    if not float(voxel_size) > 0:
        raise ValueError(f"density_bce_loss: voxel_size must be > 0, got {voxel_size}")
    tau = sigma.float().clamp_min(0.0) * float(voxel_size)
    y = target.float()
    log_p = torch.log(-torch.expm1(-(tau + eps)))
    per = -(y * log_p) + (1.0 - y) * tau
    return masked_mean(per, valid, weight, "density_bce_loss")
