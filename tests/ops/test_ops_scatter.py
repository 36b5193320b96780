"""scatter_sum / scatter_count / scatter_mean against hand-written loops."""

from __future__ import annotations

import pytest
import torch

from hybridocc.ops import debug, scatter_count, scatter_mean, scatter_sum


def _loop_reference(src, index, size):
    total = torch.zeros((size, *src.shape[1:]), dtype=src.dtype)
    count = torch.zeros(size, dtype=torch.long)
    for i, j in enumerate(index.tolist()):
        total[j] += src[i]
        count[j] += 1
    mean = total / count.clamp_min(1).to(src.dtype).view(-1, *([1] * (src.dim() - 1)))
    return total, count, mean


def test_small_example_by_hand():
    src = torch.tensor([[1.0, 10.0], [3.0, 30.0], [5.0, 50.0]])
    index = torch.tensor([2, 0, 2])
    torch.testing.assert_close(scatter_sum(src, index, 4), torch.tensor([[3.0, 30.0], [0, 0], [6.0, 60.0], [0, 0]]))
    assert scatter_count(index, 4).tolist() == [1, 0, 2, 0]
    mean, count = scatter_mean(src, index, 4, return_count=True)
    torch.testing.assert_close(mean, torch.tensor([[3.0, 30.0], [0, 0], [3.0, 30.0], [0, 0]]))
    assert count.dtype == torch.long and count.tolist() == [1, 0, 2, 0]


@pytest.mark.parametrize("shape", [(50,), (50, 3), (50, 2, 4)])
def test_random_matches_loop(shape):
    g = torch.Generator().manual_seed(0)
    src = torch.randn(*shape, generator=g, dtype=torch.float64)
    index = torch.randint(0, 9, (shape[0],), generator=g)
    total, count, mean = _loop_reference(src, index, 12)  # targets 9..11 receive nothing
    torch.testing.assert_close(scatter_sum(src, index, 12), total)
    torch.testing.assert_close(scatter_count(index, 12), count)
    torch.testing.assert_close(scatter_mean(src, index, 12), mean)


def test_mean_gradient_is_one_over_count():
    src = torch.ones(4, 2, requires_grad=True)
    index = torch.tensor([0, 0, 0, 1])
    scatter_mean(src, index, 2).sum().backward()
    torch.testing.assert_close(src.grad, torch.tensor([[1 / 3] * 2] * 3 + [[1.0, 1.0]]))


def test_empty_and_bad_inputs():
    assert scatter_sum(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), 5).shape == (5, 3)
    assert scatter_mean(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), 2).abs().sum() == 0
    with debug.checks():  # index values: checked with the debug checks on
        with pytest.raises(ValueError, match="within"):
            scatter_sum(torch.ones(2, 1), torch.tensor([0, 3]), 3)
        with pytest.raises(ValueError, match="within"):
            scatter_mean(torch.ones(2, 1), torch.tensor([-1, 0]), 3)
    with debug.checks(False):  # off: torch's own index error, no host read of the values
        with pytest.raises((IndexError, RuntimeError)):
            scatter_sum(torch.ones(2, 1), torch.tensor([0, 3]), 3)
    with pytest.raises(ValueError, match="rows"):
        scatter_sum(torch.ones(2, 1), torch.tensor([0, 1, 2]), 3)
    with pytest.raises(ValueError, match="integer"):
        scatter_count(torch.tensor([0.0, 1.0]), 3)
    with pytest.raises(ValueError, match="1-D"):
        scatter_sum(torch.ones(2, 1), torch.tensor([[0, 1]]), 3)
