"""The per-sample reduction of the criterion: every loss term is a mean over the batch of per-sample values."""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor


def per_sample_mean(fn: Callable[..., Tensor], sample: Tensor, batch_size: int, *tensors: Tensor) -> Tensor:
    """mean over b < B of fn(*(t[sample == b] for t in tensors)); sample (M,) long batch index of each row.

    Each sample weighs the same whatever its number of rows (query voxels, rays), so a batch of B is
    exactly the mean of B single-sample losses (what DDP's gradient averaging computes over B ranks).
    """
    values = [fn(*(t[sample == b] for t in tensors)) for b in range(batch_size)]
    return torch.stack(values).mean()
