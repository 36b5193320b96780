"""Class-agnostic occupancy loss of the NeRF branch (BCE computed from the density)."""

from __future__ import annotations

import torch
from torch import Tensor

from hybridocc.losses._shapes import masked_mean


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
