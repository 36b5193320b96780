"""DepthMetric: hand-computed values, clamping, pooling over updates, merge and state."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hybridocc.metrics import DepthMetric


def test_hand_computed():
    m = DepthMetric()
    m.update(torch.tensor([2.0, 1.0, 3.0, 7.0]), torch.tensor([1.0, 1.0, 5.0, 0.0]))  # last pixel: no gt
    r = m.compute()
    assert r["count"] == 3
    assert r["abs_rel"] == pytest.approx((1 + 0 + 2 / 5) / 3)
    assert r["sq_rel"] == pytest.approx((1 + 0 + 4 / 5) / 3)
    assert r["rmse"] == pytest.approx(math.sqrt(5 / 3))
    assert r["rmse_log"] == pytest.approx(math.sqrt((math.log(2) ** 2 + math.log(3 / 5) ** 2) / 3))
    # max(p/g, g/p) = 2, 1, 5/3; thresholds 1.25, 1.5625, 1.953125
    assert (r["a1"], r["a2"], r["a3"]) == pytest.approx((1 / 3, 1 / 3, 2 / 3))


def test_prediction_is_clamped_and_valid_mask_applies():
    m = DepthMetric(max_depth=80.0)
    m.update(np.array([100.0, 0.0, 5.0]), np.array([50.0, 2.0, 5.0]), valid=np.array([True, True, False]))
    r = m.compute()
    assert r["count"] == 2
    # p = 80 vs g = 50 and p = 1e-3 vs g = 2
    assert r["abs_rel"] == pytest.approx((30 / 50 + (2 - 1e-3) / 2) / 2)


def test_pooled_over_updates_merge_and_state():
    rng = np.random.default_rng(0)
    g = rng.uniform(0.5, 60, size=(2, 3, 8, 10))
    g[rng.random(g.shape) < 0.5] = 0
    p = g * rng.uniform(0.7, 1.4, size=g.shape) + rng.uniform(0, 1, size=g.shape)
    whole = DepthMetric()
    whole.update(torch.from_numpy(p), torch.from_numpy(g))
    a, b = DepthMetric(), DepthMetric()
    a.update(p[0], g[0])
    b.update(p[1], g[1])
    merged = DepthMetric()
    merged.load_state(a.state())
    merged.merge(b)
    for k, v in whole.compute().items():
        assert merged.compute()[k] == pytest.approx(v, rel=1e-12)
    # independent pooled reference over valid pixels
    keep = g > 0
    pv, gv = np.clip(p[keep], 1e-3, 80), g[keep]
    assert whole.compute()["rmse"] == pytest.approx(float(np.sqrt(np.mean((pv - gv) ** 2))), rel=1e-12)
    assert whole.compute()["a1"] == pytest.approx(float(np.mean(np.maximum(pv / gv, gv / pv) < 1.25)), rel=1e-12)
    whole.reset()
    assert math.isnan(whole.compute()["abs_rel"]) and whole.compute()["count"] == 0
    with pytest.raises(ValueError, match="merge"):
        DepthMetric(max_depth=50).merge(a)
    with pytest.raises(ValueError, match="shape"):
        a.update(torch.ones(3), torch.ones(4))
