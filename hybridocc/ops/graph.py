"""Empty results that stay in the autograd graph of what would have produced them.

A data-dependent shortcut (a sparse level without any query, a deformable attention without any visible
(query, camera) pair, a projected-feature head without any voxel) returns an empty tensor without running
its layers. Made with ``new_zeros`` such a result has no graph, so the layers' parameters would get no
gradient in that step: DDP without ``find_unused_parameters`` then stops at the next iteration, and the
set of parameters with a gradient would depend on the data. :func:`attach` joins the empty result to the
graph of the tensors and modules it stands for through an exact zero: the sum of an empty slice of each
(no arithmetic on their values, so not even an inf or NaN in them can show). The result is the same empty
tensor; the backward gives each of those tensors (each parameter) a zero gradient.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator

import torch
from torch import Tensor, nn

_enabled = True


def enabled() -> bool:
    """Whether :func:`attach` joins empty results to the graph (on unless switched off by :func:`disabled`)."""
    return _enabled


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """``with disabled():`` :func:`attach` returns its input unchanged (the empty results have no graph, as
    without it): the reference that tests compare the attached graph against. Restored after."""
    global _enabled
    previous, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = previous


def _tensors(sources: Iterable) -> Iterator[Tensor]:
    for src in sources:
        if src is None:
            continue
        if isinstance(src, Tensor):
            yield src
        elif isinstance(src, nn.Module):
            yield from src.parameters()
        else:
            yield from _tensors(src)


def _empty_sum(t: Tensor) -> Tensor:
    """An exact 0-d zero that depends on ``t``: the sum of an empty slice of it (a view, no copy)."""
    return (t.narrow(0, 0, 0) if t.dim() else t.reshape(1)[:0]).sum()


def graph_zero(*sources) -> Tensor | None:
    """A 0-d exact zero whose backward reaches every tensor in ``sources`` that requires a gradient
    (tensors, modules: their parameters, or iterables of them), or None when there is none, gradients are
    off or :func:`disabled` is active."""
    if not (_enabled and torch.is_grad_enabled()):
        return None
    parts = [_empty_sum(t) for t in _tensors(sources) if t.requires_grad]
    if not parts:
        return None
    zero = parts[0]
    for p in parts[1:]:
        zero = zero + p
    return zero


def attach(out: Tensor, *sources) -> Tensor:
    """``out``, an empty tensor (no element, so no value can change), joined to the graph of ``sources``
    (see :func:`graph_zero`); ``out`` itself where there is nothing to join. Same shape and dtype."""
    if out.numel() != 0:
        raise ValueError(f"attach: expects an empty tensor, got shape {tuple(out.shape)}")
    zero = graph_zero(*sources)
    if zero is None:
        return out
    return out + zero.to(out.dtype)
