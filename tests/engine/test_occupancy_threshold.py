"""``eval.occupancy_threshold``: the finest level's labels by an occupancy threshold instead of the argmax."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from tests.helpers.engine_data import engine_config

from hybridocc.config import ConfigError, load_config
from hybridocc.data.datasets import build_dataset
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.model.build import build_grid
from hybridocc.model.outputs import HybridOccOutput, LevelOutput, dense_prediction


def _reference_labels(logits: np.ndarray, tau: float | None) -> np.ndarray:
    """One voxel at a time: softmax, then the rule written out."""
    out = []
    for row in logits.astype(np.float64):
        p = np.exp(row - row.max())
        p /= p.sum()
        if tau is None:
            out.append(int(np.argmax(p)))
        elif 1.0 - p[0] >= tau:
            out.append(1 + int(np.argmax(p[1:])))
        else:
            out.append(0)
    return np.array(out)


def _prediction(logits: torch.Tensor):
    """(N, C) logits as a dense V of shape (1, N, 1, 1)."""
    n, c = logits.shape
    from hybridocc.geometry import VoxelGrid

    grid = VoxelGrid((0.0, 0.0, 0.0), (float(n), 1.0, 1.0), (n, 1, 1))
    return dense_prediction(logits.t().reshape(1, c, n, 1, 1), grid)


def test_labels_follow_the_rule_on_hand_built_logits():
    probs = torch.tensor([
        [0.60, 0.05, 0.30, 0.05],  # argmax empty; occupancy 0.40
        [0.40, 0.20, 0.20, 0.20],  # argmax empty, though occupancy 0.60
        [0.10, 0.10, 0.20, 0.60],  # argmax class 3
        [0.95, 0.01, 0.01, 0.03],  # empty at any tau above 0.05
        [0.50, 0.10, 0.30, 0.10],  # occupancy exactly 0.5
    ], dtype=torch.float64)
    logits = probs.log()
    pred = _prediction(logits)
    assert pred.labels().tolist() == [0, 0, 3, 0, 0]
    assert pred.labels(0.5).tolist() == [0, 1, 3, 0, 2]
    assert pred.labels(0.3).tolist() == [2, 1, 3, 0, 2]
    assert pred.labels(1.0).tolist() == [0, 0, 0, 0, 0]
    gen = torch.Generator().manual_seed(0)
    random = torch.randn(500, 17, generator=gen) * 3
    pred = _prediction(random)
    for tau in (None, 0.1, 0.35, 0.5, 0.8):
        assert np.array_equal(pred.labels(tau).numpy(), _reference_labels(random.numpy(), tau)), tau
    dense = pred.labels_dense(0.35)
    assert dense.shape == (1, 500, 1, 1) and torch.equal(dense.flatten(), pred.labels(0.35))
    out = HybridOccOutput([LevelOutput(), LevelOutput(prediction=pred)])
    assert torch.equal(out.labels(0.35), dense) and torch.equal(out.labels(), pred.labels_dense())


@pytest.mark.parametrize("tau", [0.0, -0.1, 1.5])
def test_labels_refuse_a_threshold_outside_0_1(tau):
    with pytest.raises(ValueError, match=r"occupancy_threshold must lie in \(0, 1\]"):
        _prediction(torch.zeros(3, 4)).labels(tau)


@pytest.mark.parametrize("value", ["0", "1.5", "-0.2"])
def test_config_refuses_a_threshold_outside_0_1(value):
    with pytest.raises(ConfigError, match="eval.occupancy_threshold"):
        load_config("synthetic", overrides=[f"eval.occupancy_threshold={value}"])
    assert load_config("synthetic").eval.occupancy_threshold is None
    assert load_config("synthetic", overrides=["eval.occupancy_threshold=0.3"]).eval.occupancy_threshold == 0.3


class _Unsure(nn.Module):
    """Every GT-occupied voxel: p_empty 0.55, its GT class 0.45; every other voxel: empty at p 0.99."""

    def __init__(self, grid, num_classes: int):
        super().__init__()
        self.grid, self.num_classes = grid, num_classes
        self.anchor = nn.Parameter(torch.zeros(()))

    def forward(self, batch) -> HybridOccOutput:
        gt = torch.where(batch.voxels == 255, torch.zeros_like(batch.voxels), batch.voxels)
        probs = torch.full((*gt.shape, self.num_classes), 1e-4)
        occupied = gt > 0
        probs[..., 0] = torch.where(occupied, 0.55, 0.99)
        probs.scatter_(-1, gt.unsqueeze(-1), torch.where(occupied, 0.45, 0.99).unsqueeze(-1).float())
        logits = probs.log().permute(0, 4, 1, 2, 3)
        return HybridOccOutput([LevelOutput(), LevelOutput(), LevelOutput(),
                                LevelOutput(prediction=dense_prediction(logits, self.grid))])


def test_eval_reads_the_threshold(engine_data):
    """The argmax predicts nothing (SC IoU 0); τ = 0.4 predicts every occupied voxel with its class (1);
    τ = 0.5 is above the occupancy 0.45 (0 again)."""
    results = {}
    for tau in (None, 0.5, 0.4):
        cfg = engine_config(*([] if tau is None else [f"eval.occupancy_threshold={tau}"]))
        val = build_dataset(cfg, "val", str(engine_data))
        model = _Unsure(build_grid(cfg), cfg.data.num_classes)
        results[tau] = evaluate_model(model, val, cfg, progress=False, max_samples=0)
    assert results[None]["iou"] == 0.0 and results[0.5]["iou"] == 0.0
    assert results[0.4]["iou"] == 1.0 and results[0.4]["miou"] == 1.0
    assert results[0.4]["above_ground"]["iou"] == 1.0
    assert results[None]["occupancy_threshold"] is None and results[0.4]["occupancy_threshold"] == 0.4


def test_eval_prints_the_rule(capsys):
    from hybridocc.cli import _print_eval

    _print_eval({"num_samples": 2, "iou": 0.5, "miou": 0.25, "occupancy_threshold": 0.3})
    assert "labels: occupied where 1 - p_empty >= 0.3" in capsys.readouterr().out
    _print_eval({"num_samples": 2, "iou": 0.5, "miou": 0.25, "occupancy_threshold": None})
    assert "labels:" not in capsys.readouterr().out
