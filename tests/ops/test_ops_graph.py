"""ops.graph: empty results that keep the autograd graph of what they stand for (zero gradients)."""

from __future__ import annotations

import pytest
import torch

from hybridocc.ops import graph, ms_deform_attn


def test_attention_without_queries_keeps_its_inputs_in_the_graph():
    value = torch.randn(2, 12, 2, 4, requires_grad=True)
    loc = torch.rand(2, 0, 2, 1, 3, 2, requires_grad=True)
    w = torch.rand(2, 0, 2, 1, 3, requires_grad=True)
    out = ms_deform_attn(value, [(3, 4)], loc, w)
    assert out.shape == (2, 0, 8)
    out.sum().backward()
    assert torch.count_nonzero(value.grad) == 0 and value.grad.shape == value.shape
    assert loc.grad is not None and w.grad is not None
    with graph.disabled():
        assert ms_deform_attn(value, [(3, 4)], loc, w).grad_fn is None
    with torch.no_grad():
        assert ms_deform_attn(value, [(3, 4)], loc, w).grad_fn is None


def test_attach_takes_empty_tensors_only():
    p = torch.nn.Parameter(torch.randn(3, 2))
    out = graph.attach(torch.zeros(0, 5), p, torch.nn.Linear(2, 2))
    assert out.shape == (0, 5) and out.grad_fn is not None
    out.sum().backward()
    assert torch.equal(p.grad, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="empty"):
        graph.attach(torch.zeros(1, 5), p)
    plain = torch.zeros(0, 5)
    assert graph.attach(plain, torch.randn(3)) is plain  # nothing that needs a gradient
