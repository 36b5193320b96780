"""The demo report's geometry and NeRF sections read the eval results and the training log as they are."""

from __future__ import annotations

import pytest

from hybridocc.demo import _geometry_rows, _nerf_rows, geometry_targets, training_proposals, validation_rows


def test_training_proposals_pool_the_last_quarter_of_the_steps():
    records = [{"kind": "train", "step": s, "imp_n_4": 10.0 * s, "imp_tp_4": float(s)} for s in range(1, 9)]
    records.insert(3, {"kind": "val", "step": 4, "iou": 0.5})
    (row,) = training_proposals(records)
    # the last quarter of the 8 training records: steps 7 and 8
    assert row["level"] == 4 and row["per_sample"] == pytest.approx(75.0)
    assert row["precision"] == pytest.approx(15 / 150)
    assert training_proposals([{"kind": "train", "step": 1, "total": 1.0}]) == []
    (none,) = training_proposals([{"kind": "train", "step": 1, "imp_n_3": 0.0, "imp_tp_3": 0.0}])
    assert none["precision"] is None


def test_geometry_and_nerf_rows_show_the_numbers():
    layers = [{"z": 0, "iou": 0.9, "gt": 10, "pred": 11}, {"z": 1, "iou": 0.25, "gt": 8, "pred": 2}]
    m = {"above_ground": {"iou": 0.25, "gt": 8, "pred": 2}, "non_ground": {"iou": 0.125}, "by_height": layers,
         "depth": [{"level": 4, "abs_rel": 0.2, "rmse": 3.0, "delta1": 0.7, "rays": 99}],
         "nerf_proposals": [{"level": 4, "precision": 0.5, "recall": 0.25, "pred_per_sample": 12.0,
                             "recall_beyond_explicit": 0.03, "missed_per_sample": 40.0}]}
    rows = _geometry_rows({"hybridocc": m, "prior": m, "empty": m})
    assert "| HybridOcc | 25.0 (2/8) | 12.5 | 90.0 (11/10) | 25.0 (2/8) |" in rows
    nerf = _nerf_rows(m)
    assert "| V4 | 0.200 | 3.00 | 0.700 | 99 | 50.0 % | 25.0 % | 12 | 3.0 % of 40 |" in nerf
    assert _nerf_rows({}) == []


def test_geometry_targets_say_met_or_not():
    h = {"above_ground": {"iou": 0.30}, "non_ground": {"iou": 0.20}, "miou": 0.25}
    targets = {t["name"]: t for t in geometry_targets({"hybridocc": h, "prior": {"miou": 0.05}})}
    assert targets["above-ground SC IoU"]["value"] == pytest.approx(30.0) and targets["above-ground SC IoU"]["met"]
    assert targets["non-ground SC IoU"]["needs"] == 45.0 and not targets["non-ground SC IoU"]["met"]
    assert targets["SSC mIoU / prior"]["value"] == pytest.approx(5.0) and targets["SSC mIoU / prior"]["met"]
    # metrics a run lacks (no geometry keys, no prior) are left out, not reported as failed
    assert geometry_targets({"hybridocc": {"miou": 0.2}}) == []


def test_validation_rows_read_the_trainers_val_records():
    records = [{"kind": "train", "step": 1, "total": 3.0},
               {"kind": "val", "step": 270, "iou": 0.6, "miou": 0.2, "above_ground_iou": 0.15, "non_ground_iou": 0.18},
               {"kind": "val", "step": 1080, "iou": 0.625, "miou": 0.3}]
    rows = validation_rows(records, 1080)
    assert rows[2] == "| 270 | 25 % | 60.0 | 20.0 | 15.0 | 18.0 |"
    assert rows[3] == "| 1080 | 100 % | 62.5 | 30.0 | – | – |"  # a log without the geometry keys
    assert validation_rows(records[:1], 1080) == []
