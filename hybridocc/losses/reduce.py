"""The per-sample reduction of the criterion: every loss term is a mean over the batch of per-sample values."""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor


def per_sample_mean(fn: Callable[..., Tensor], sample: Tensor, batch_size: int, *tensors: Tensor) -> Tensor:
    """mean over b < B of fn(*(t[sample == b] for t in tensors)); sample (M,) long batch index of each row.

    Each sample weighs the same whatever its number of rows (query voxels, rays), so a batch of B is
    exactly the mean of B single-sample losses (what DDP's gradient averaging computes over B ranks).

    B = 1 calls fn on the tensors as they are (every row belongs to sample 0: same values, and no boolean
    mask, whose data-dependent size is a host sync on a GPU). For B > 1 this is the slow, obvious form;
    the criterion's CE / scal terms use the batched ``*_per_sample`` losses instead.
    """
    if int(batch_size) < 1:
        raise ValueError(f"per_sample_mean: batch_size must be >= 1, got {batch_size}")
    if sample.dim() != 1 or any(t.shape[:1] != sample.shape for t in tensors):
        raise ValueError(f"per_sample_mean: sample (M,) and every tensor (M, ...) must share M, got sample "
                         f"{tuple(sample.shape)} and {[tuple(t.shape) for t in tensors]}")
    if batch_size == 1:
        return fn(*tensors)
    values = [fn(*(t[sample == b] for t in tensors)) for b in range(batch_size)]
    return torch.stack(values).mean()
