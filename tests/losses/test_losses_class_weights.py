"""SemanticKITTI class-frequency CE weights (MonoScene's 1 / ln(f + 0.001)) as a switch."""

from __future__ import annotations

import math

import pytest
import torch

from hybridocc.config import load_config
from hybridocc.losses import ce_loss, class_weights, frequency_weights
from hybridocc.losses.class_weights import SEMANTIC_KITTI_CLASS_FREQUENCIES
from hybridocc.model.build import build_criterion


def test_weights_are_one_over_log_frequency():
    w = class_weights("semantickitti", 20)
    assert w.shape == (20,)
    for c, f in enumerate(SEMANTIC_KITTI_CLASS_FREQUENCIES):
        assert float(w[c]) == pytest.approx(1.0 / math.log(f + 0.001), rel=1e-6)
    # anchors §5.4's rounded values: empty 0.0446, bicycle 0.0852, vegetation 0.0530
    assert [round(float(w[i]), 4) for i in (0, 2, 15)] == [0.0446, 0.0852, 0.0530]
    assert float(w[0]) == float(w.min())  # the most frequent class (empty) weighs least


def test_switch_and_presets():
    assert class_weights("none", 20) is None
    assert build_criterion(load_config("nuscenes")).class_weights is None  # SurroundOcc: unweighted CE
    kitti = build_criterion(load_config("semantickitti")).class_weights
    torch.testing.assert_close(kitti, class_weights("semantickitti", 20))
    off = build_criterion(load_config("semantickitti", overrides=["loss.class_weights=none"]))
    assert off.class_weights is None
    both = build_criterion(load_config("semantickitti", overrides=["loss.empty_weight=2.0"])).class_weights
    assert float(both[0]) == pytest.approx(2.0 * float(kitti[0])) and torch.equal(both[1:], kitti[1:])
    with pytest.raises(ValueError, match="data.num_classes is 17"):
        build_criterion(load_config("nuscenes", overrides=["loss.class_weights=semantickitti"]))
    with pytest.raises(ValueError, match="voxel counts"):
        frequency_weights([0.5, 10.0])


def test_weighted_ce_differs_from_unweighted():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(50, 20, generator=g)
    target = torch.randint(0, 20, (50,), generator=g)
    w = class_weights("semantickitti", 20)
    weighted = ce_loss(logits, target, 255, w)
    manual = (torch.nn.functional.cross_entropy(logits, target, reduction="none") * w[target]).sum() / w[target].sum()
    torch.testing.assert_close(weighted, manual)
    assert not torch.allclose(weighted, ce_loss(logits, target, 255))
