"""Scatter reductions along the first dimension (sum, count, mean), differentiable w.r.t. ``src``.

src (M, *F) rows go to ``out[index[i]]``; index (M,) integer in ``[0, size)``; out (size, *F).
Rows that receive nothing are 0 (also for the mean).
"""

from __future__ import annotations

import torch
from torch import Tensor


def _check_index(index: Tensor, size: int, rows: int | None = None, name: str = "index") -> Tensor:
    if not isinstance(index, Tensor) or index.dim() != 1:
        raise ValueError(f"{name}: expected a 1-D integer tensor, got shape {tuple(getattr(index, 'shape', ()))}")
    if index.is_floating_point() or index.is_complex() or index.dtype == torch.bool:
        raise ValueError(f"{name}: expected an integer tensor, got dtype {index.dtype}")
    if int(size) < 0:
        raise ValueError(f"size: expected >= 0, got {size}")
    if rows is not None and index.shape[0] != rows:
        raise ValueError(f"{name}: {index.shape[0]} entries but src has {rows} rows")
    if index.numel() > 0:
        lo, hi = int(index.min()), int(index.max())
        if lo < 0 or hi >= size:
            raise ValueError(f"{name}: values span [{lo}, {hi}], expected within [0, {int(size) - 1}]")
    return index.long()


def scatter_sum(src: Tensor, index: Tensor, size: int) -> Tensor:
    """src (M, *F), index (M,) -> (size, *F): ``out[j] = sum_{i: index[i] = j} src[i]``."""
    if src.dim() < 1:
        raise ValueError("src: expected at least one dimension (M, ...)")
    idx = _check_index(index, size, src.shape[0])
    out = src.new_zeros((int(size), *src.shape[1:]))
    return out.index_add(0, idx, src)


def scatter_count(index: Tensor, size: int) -> Tensor:
    """index (M,) -> (size,) int64 number of entries per target."""
    idx = _check_index(index, size)
    return torch.bincount(idx, minlength=int(size))


def scatter_mean(src: Tensor, index: Tensor, size: int, return_count: bool = False
                 ) -> Tensor | tuple[Tensor, Tensor]:
    """src (M, *F), index (M,) -> mean (size, *F) (0 where nothing lands) [, count (size,) int64]."""
    total = scatter_sum(src, index, size)
    count = torch.bincount(index.long(), minlength=int(size))
    denom = count.clamp_min(1).to(total.dtype).view(-1, *([1] * (src.dim() - 1)))
    mean = total / denom
    return (mean, count) if return_count else mean
