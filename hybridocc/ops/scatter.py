"""Scatter reductions along the first dimension (sum, count, mean), differentiable w.r.t. ``src``.

src (M, *F) rows go to ``out[index[i]]``; index (M,) integer in ``[0, size)``; out (size, *F).
Rows that receive nothing are 0 (also for the mean). No host sync: the index *values* are checked (within
``[0, size)``) only with the debug checks on (:mod:`hybridocc.ops.debug`); counts are an ``index_add_``, not
``bincount`` (whose output size depends on the data, a sync on CUDA).
"""

from __future__ import annotations

import torch
from torch import Tensor

from hybridocc.ops.debug import checks_enabled


def _check_index(index: Tensor, size: int, rows: int | None = None, name: str = "index") -> Tensor:
    if not isinstance(index, Tensor) or index.dim() != 1:
        raise ValueError(f"{name}: expected a 1-D integer tensor, got shape {tuple(getattr(index, 'shape', ()))}")
    if index.is_floating_point() or index.is_complex() or index.dtype == torch.bool:
        raise ValueError(f"{name}: expected an integer tensor, got dtype {index.dtype}")
    if int(size) < 0:
        raise ValueError(f"size: expected >= 0, got {size}")
    if rows is not None and index.shape[0] != rows:
        raise ValueError(f"{name}: {index.shape[0]} entries but src has {rows} rows")
    if checks_enabled() and index.numel() > 0:
        lo, hi = torch.stack(torch.aminmax(index)).tolist()  # one host read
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
    return _count(idx, size)


def _count(idx: Tensor, size: int) -> Tensor:
    """idx (M,) long -> (size,) int64 entries per target (an index_add_: no data-dependent output size)."""
    return torch.zeros(int(size), dtype=torch.long, device=idx.device).index_add_(0, idx, torch.ones_like(idx))


def scatter_mean(src: Tensor, index: Tensor, size: int, return_count: bool = False
                 ) -> Tensor | tuple[Tensor, Tensor]:
    """src (M, *F), index (M,) -> mean (size, *F) (0 where nothing lands) [, count (size,) int64]."""
    total = scatter_sum(src, index, size)
    count = _count(index.long(), size)
    denom = count.clamp_min(1).to(total.dtype).view(-1, *([1] * (src.dim() - 1)))
    mean = total / denom
    return (mean, count) if return_count else mean
