"""Shape checks shared by the losses: dense (B, C, *S) and sparse (M, C) logits."""

from __future__ import annotations

import torch
from torch import Tensor


def flatten_logits(logits: Tensor, target: Tensor, fn: str) -> tuple[Tensor, Tensor]:
    """Dense logits (B, C, *S) + target (B, *S), or sparse logits (M, C) + target (M,) -> (N, C), (N,).

    The logits are cast to float32 (losses are computed in full precision under autocast).
    """
    if logits.dim() < 2:
        raise ValueError(f"{fn}: logits must be (M, C) or (B, C, *spatial), got shape {tuple(logits.shape)}")
    expect = (logits.shape[0], *logits.shape[2:])
    if tuple(target.shape) != tuple(expect):
        raise ValueError(f"{fn}: target shape {tuple(target.shape)} does not match logits {tuple(logits.shape)}; "
                         f"expected {tuple(expect)} (logits without the class dim 1)")
    if target.is_floating_point():
        raise ValueError(f"{fn}: target must hold integer class ids, got dtype {target.dtype}")
    c = logits.shape[1]
    flat = logits.movedim(1, -1).reshape(-1, c).float()  # (B, C, *S) -> (B, *S, C) -> (B·S, C)
    return flat, target.reshape(-1).long()  # (B, *S) -> (B·S,)


def masked_mean(values: Tensor, valid: Tensor | None, weight: Tensor | None, fn: str) -> Tensor:
    """Mean of ``weight * values`` over the elements where ``valid`` is True (0 with grad if none).

    values (*S); valid (*S) bool or None; weight broadcastable to (*S) or None. Denominator = number of
    valid elements (torch's elementwise-``weight`` convention).
    """
    if weight is not None:
        try:
            values = values * weight.to(values)
        except RuntimeError as err:
            raise ValueError(f"{fn}: weight of shape {tuple(weight.shape)} does not broadcast to "
                             f"{tuple(values.shape)}") from err
    if valid is None:
        return values.mean() if values.numel() else values.sum() * 0.0
    if tuple(valid.shape) != tuple(values.shape):
        raise ValueError(f"{fn}: valid has shape {tuple(valid.shape)}, expected {tuple(values.shape)}")
    valid = valid.to(device=values.device, dtype=torch.bool)
    count = valid.sum()
    total = torch.where(valid, values, values.new_zeros(())).sum()
    return total / count.clamp_min(1).to(values.dtype)

