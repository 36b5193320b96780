"""per_sample_mean: the mean of per-sample values; batch 1 without a boolean mask."""

from __future__ import annotations

import pytest
import torch

from hybridocc.losses import per_sample_mean


def test_mean_of_the_samples_and_batch_one_calls_fn_on_everything():
    x = torch.tensor([1.0, 2.0, 3.0, 10.0])
    sample = torch.tensor([0, 0, 0, 1])
    assert per_sample_mean(lambda v: v.mean(), sample, 2, x).item() == pytest.approx((2.0 + 10.0) / 2)
    seen = []
    out = per_sample_mean(lambda v: seen.append(v) or v.sum(), torch.zeros(4, dtype=torch.long), 1, x)
    assert out.item() == 16.0 and seen[0] is x  # the tensor itself: no masked copy (a sync on a GPU)


def test_bad_inputs():
    with pytest.raises(ValueError, match="batch_size"):
        per_sample_mean(lambda v: v.sum(), torch.zeros(2, dtype=torch.long), 0, torch.ones(2))
    with pytest.raises(ValueError, match="share M"):
        per_sample_mean(lambda v: v.sum(), torch.zeros(2, dtype=torch.long), 1, torch.ones(3))
