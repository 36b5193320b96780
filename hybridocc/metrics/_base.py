"""Shared plumbing of the accumulating metrics: input conversion, DDP reduction, state round trips."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor


def as_long_tensor(x: Tensor | np.ndarray, name: str) -> Tensor:
    """Integer label array (torch or numpy, any shape) -> int64 tensor on its own device."""
    if isinstance(x, np.ndarray):
        if not (np.issubdtype(x.dtype, np.integer) or x.dtype == np.bool_):
            raise ValueError(f"{name}: expected an integer label array, got numpy dtype {x.dtype}")
        return torch.from_numpy(np.ascontiguousarray(x).astype(np.int64, copy=False))
    if isinstance(x, Tensor):
        if x.is_floating_point() or x.is_complex():
            raise ValueError(f"{name}: expected an integer label tensor, got dtype {x.dtype}")
        return x.long()
    raise ValueError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(x).__name__}")


def as_bool_tensor(x: Tensor | np.ndarray, name: str, device: torch.device) -> Tensor:
    """Boolean (or 0/1 integer) mask, torch or numpy -> bool tensor on ``device``."""
    if isinstance(x, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(x))
    elif isinstance(x, Tensor):
        t = x
    else:
        raise ValueError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(x).__name__}")
    if t.dtype != torch.bool:
        if t.is_floating_point() or t.is_complex():
            raise ValueError(f"{name}: expected a bool or 0/1 integer mask, got dtype {t.dtype}")
        if bool(((t != 0) & (t != 1)).any()):
            raise ValueError(f"{name}: integer mask must hold only 0 and 1")
        t = t != 0
    return t.to(device)


def check_same_shape(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name_a} has shape {tuple(a.shape)} but {name_b} has shape {tuple(b.shape)}; they must match")


def reduce_sum_(t: Tensor) -> Tensor:
    """Sum ``t`` in place across torch.distributed ranks; no-op when the process group is not initialised.

    The tensor is moved to the device the backend needs (CUDA for nccl) and copied back.
    """
    return _reduce_(t, "SUM")


def reduce_max_(t: Tensor) -> Tensor:
    """Element-wise max of ``t`` in place across torch.distributed ranks (as :func:`reduce_sum_`)."""
    return _reduce_(t, "MAX")


def _reduce_(t: Tensor, op: str) -> Tensor:
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return t
    backend = dist.get_backend()
    device = torch.device("cuda", torch.cuda.current_device()) if backend == "nccl" else torch.device("cpu")
    buf = t.to(device).contiguous()
    dist.all_reduce(buf, op=getattr(dist.ReduceOp, op))
    t.copy_(buf.to(t.device))
    return t


def safe_ratio(num: Tensor, den: Tensor) -> Tensor:
    """num / den in float64, NaN where den == 0."""
    num = num.double()
    den = den.double()
    out = torch.full_like(num, float("nan"))
    ok = den != 0
    out[ok] = num[ok] / den[ok]
    return out


def to_float(x: Tensor) -> float:
    return float(x.item())


def nanmean(x: Tensor) -> float:
    """Mean of the non-NaN entries; NaN if every entry is NaN."""
    keep = ~torch.isnan(x)
    if not bool(keep.any()):
        return float("nan")
    return float(x[keep].mean().item())


def check_state(state: Any, kind: str, expect: dict[str, Any]) -> None:
    if not isinstance(state, dict) or state.get("kind") != kind:
        got = state.get("kind") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"load_state: expected a '{kind}' metric state, got {got!r}")
    for key, value in expect.items():
        if state.get(key) != value:
            raise ValueError(f"load_state: state field '{key}' is {state.get(key)!r}, this metric has {value!r}")
