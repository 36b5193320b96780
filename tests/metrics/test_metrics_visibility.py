"""SSCMetric's visible / occluded / range-band results: hand-computed cases, an independent numpy
computation, accumulation (merge, state, DDP all_reduce) and strict JSON."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from hybridocc.fileio import dumps_json
from hybridocc.geometry import NAMED_GRIDS, VoxelGrid
from hybridocc.metrics import SSCMetric
from hybridocc.metrics.ssc import default_range_bands

# 4 voxels along x, 10 m each: centres at x = 5, 15, 25, 35 (y = z = 0) -> bands 0-20, 0-20, 20-35, 35+
LINE = VoxelGrid((0.0, -0.5, -0.5), (40.0, 0.5, 0.5), (4, 1, 1))


def _line(values):
    return torch.tensor(values).reshape(4, 1, 1)


def test_hand_computed_visible_occluded_and_bands():
    m = SSCMetric(3, grid=LINE)
    m.update(_line([1, 1, 2, 0]), _line([1, 0, 2, 1]), visible=_line([True, True, False, False]))
    r = m.compute()
    # visible: v0 (1 -> 1), v1 (0 -> 1): SC TP 1, FP 1 -> 1/2; class 1 TP 1, G 1, P 2 -> 1/2; class 2 absent
    assert r["visible"]["iou"] == pytest.approx(0.5) and r["visible"]["miou"] == pytest.approx(0.5)
    assert r["visible"]["per_class_iou"][0] == pytest.approx(0.5) and math.isnan(r["visible"]["per_class_iou"][1])
    # occluded: v2 (2 -> 2), v3 (1 -> 0): SC TP 1, FN 1 -> 1/2; class 1: 0, class 2: 1 -> mIoU 1/2
    assert r["occluded"]["iou"] == pytest.approx(0.5)
    assert r["occluded"]["per_class_iou"] == pytest.approx([0.0, 1.0]) and r["occluded"]["miou"] == pytest.approx(0.5)
    assert list(r["range"]) == ["0-20", "20-35", "35+"]
    assert r["range"]["0-20"] == pytest.approx({"iou": 0.5, "miou": 0.5})
    assert r["range"]["20-35"] == pytest.approx({"iou": 1.0, "miou": 1.0})
    assert r["range"]["35+"] == pytest.approx({"iou": 0.0, "miou": 0.0})
    # the overall numbers are unchanged by the extra counts
    assert r["iou"] == pytest.approx(2 / 4) and r["per_class_iou"] == pytest.approx([1 / 3, 1.0])


def test_without_mask_or_grid_the_extra_results_are_null_in_json():
    m = SSCMetric(3)
    m.update(_line([1, 1, 2, 0]), _line([1, 0, 2, 1]))
    r = m.compute()
    assert r["visible"] is None and r["occluded"] is None and r["range"] is None
    # visibility given but a class absent: NaN -> null, the output is strict JSON
    m = SSCMetric(3, grid=LINE)
    m.update(_line([1, 1, 2, 0]), _line([1, 0, 2, 1]), visible=_line([True, True, False, False]))
    text = dumps_json(m.compute())
    back = json.loads(text)
    assert back["visible"]["per_class_iou"][1] is None and "NaN" not in text
    assert set(back["range"]["0-20"]) == {"iou", "miou"}
    assert set(back["visible"]) == {"iou", "miou", "per_class_iou"}


def test_default_bands_follow_the_grid():
    assert default_range_bands(NAMED_GRIDS["nuscenes"]) == ((0, 20), (20, 35), (35, 50))
    assert default_range_bands(NAMED_GRIDS["small"]) == ((0, 20), (20, 35), (35, math.inf))
    names = list(SSCMetric(17, grid=NAMED_GRIDS["nuscenes"]).compute()["range"])
    assert names == ["0-20", "20-35", "35-50"]
    custom = SSCMetric(3, grid=LINE, range_bands=[(0, 10), (10, 30)])
    custom.update(_line([1, 1, 2, 0]), _line([1, 0, 2, 1]))
    assert list(custom.compute()["range"]) == ["0-10", "10-30"]
    # voxel 0 (5 m) alone in 0-10; voxels 1, 2 in 10-30; voxel 3 (35 m) in no band
    assert custom.range_confusion.sum(dim=(1, 2)).tolist() == [1, 2]


def _numpy_reference(preds, targets, masks, visible, dist_xy, bands, c, ignore=255):
    """Independent computation: flatten everything, select, count with numpy."""
    def summary(sel):
        pr, gt = preds[sel], targets[sel]
        tp = np.sum((pr != 0) & (gt != 0))
        den = tp + np.sum((pr != 0) & (gt == 0)) + np.sum((pr == 0) & (gt != 0))
        ious = []
        for k in range(1, c):
            inter = np.sum((pr == k) & (gt == k))
            union = np.sum(pr == k) + np.sum(gt == k) - inter
            ious.append(inter / union if union else np.nan)
        return (tp / den if den else np.nan), np.array(ious)

    keep = (targets != ignore) & masks
    out = {"visible": summary(keep & visible), "occluded": summary(keep & ~visible)}
    for a, b in bands:
        out[(a, b)] = summary(keep & (dist_xy >= a) & (dist_xy < b))
    return out


def test_matches_numpy_on_random_batches_with_masks_and_ignore():
    rng = np.random.default_rng(5)
    grid = VoxelGrid((-25.6, -25.6, -2.4), (25.6, 25.6, 4.0), (16, 16, 4))
    c = 5
    shape = (2, 16, 16, 4)
    metric = SSCMetric(c, grid=grid)
    all_p, all_t, all_m, all_v = [], [], [], []
    for _ in range(3):
        t = rng.integers(0, c, size=shape)
        t[rng.random(shape) < 0.4] = 0
        t[rng.random(shape) < 0.1] = 255
        p = np.where(rng.random(shape) < 0.6, t, rng.integers(0, c, size=shape))
        p[p == 255] = 0
        m = rng.random(shape) < 0.9
        v = rng.random(shape) < 0.5
        metric.update(torch.from_numpy(p), torch.from_numpy(t), mask=torch.from_numpy(m), visible=torch.from_numpy(v))
        all_p.append(p), all_t.append(t), all_m.append(m), all_v.append(v)
    centres = grid.centers_numpy()
    d = np.broadcast_to(np.hypot(centres[..., 0], centres[..., 1]), shape)
    bands = default_range_bands(grid)
    ref = _numpy_reference(np.concatenate(all_p), np.concatenate(all_t), np.concatenate(all_m),
                           np.concatenate(all_v), np.concatenate([d] * 3), bands, c)
    r = metric.compute()
    for key in ("visible", "occluded"):
        iou, ious = ref[key]
        assert r[key]["iou"] == pytest.approx(iou, rel=1e-12)
        np.testing.assert_allclose(r[key]["per_class_iou"], ious, rtol=1e-12)
        assert r[key]["miou"] == pytest.approx(np.nanmean(ious), rel=1e-12)
    for a, b in bands:
        iou, ious = ref[(a, b)]
        got = r["range"]["35+" if math.isinf(b) else f"{a:g}-{b:g}"]
        miou = np.nanmean(ious) if not np.isnan(ious).all() else np.nan
        assert got["iou"] == pytest.approx(iou, rel=1e-12, nan_ok=True)
        assert got["miou"] == pytest.approx(miou, rel=1e-12, nan_ok=True)
    # voxel centres reach 33.9 m on this grid: the 35+ band is empty (undefined), the others are not
    assert math.isnan(r["range"]["35+"]["iou"]) and not math.isnan(r["range"]["20-35"]["iou"])
    # every scored voxel is in exactly one of visible / occluded
    assert int(metric.visibility_confusion.sum()) == int(metric.confusion.sum())


def test_merge_state_and_reset_carry_the_extra_counts():
    rng = np.random.default_rng(6)
    def batch():
        t = rng.integers(0, 3, size=(4, 1, 1))
        return rng.integers(0, 3, size=(4, 1, 1)), t, rng.random((4, 1, 1)) < 0.5
    b1, b2 = batch(), batch()
    one = SSCMetric(3, grid=LINE)
    for p, t, v in (b1, b2):
        one.update(p, t, visible=v)
    a, b = SSCMetric(3, grid=LINE), SSCMetric(3, grid=LINE)
    a.update(b1[0], b1[1], visible=b1[2])
    b.update(b2[0], b2[1], visible=b2[2])
    a.merge(b)
    assert torch.equal(a.visibility_confusion, one.visibility_confusion)
    assert torch.equal(a.range_confusion, one.range_confusion)
    restored = SSCMetric(3, grid=LINE)
    restored.load_state(one.state())
    assert dumps_json(restored.compute()) == dumps_json(one.compute())
    with pytest.raises(ValueError, match="merge"):
        SSCMetric(3).merge(one)  # a metric without bands does not merge one with bands
    one.reset()
    assert int(one.visibility_confusion.sum()) == 0 and int(one.range_confusion.sum()) == 0


def test_bad_inputs_raise_and_leave_the_counts_alone():
    m = SSCMetric(3, grid=LINE)
    with pytest.raises(ValueError, match="visible"):
        m.update(_line([1, 1, 2, 0]), _line([1, 0, 2, 1]), visible=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="range bands"):
        m.update(torch.zeros(4, dtype=torch.long), torch.zeros(4, dtype=torch.long))
    assert int(m.confusion.sum()) == 0 and int(m.range_confusion.sum()) == 0
    with pytest.raises(ValueError, match="range_bands needs a grid"):
        SSCMetric(3, range_bands=[(0, 20)])
    with pytest.raises(ValueError, match="range_bands"):
        SSCMetric(3, grid=LINE, range_bands=[(20, 10)])


def all_reduce_case(rank: int) -> dict:
    """On each of 2 gloo ranks (tests/metrics/conftest.py): this rank's counts, and the all-reduced ones."""
    rng = np.random.default_rng(10 + rank)
    m = SSCMetric(3, grid=LINE)
    m.update(rng.integers(0, 3, size=(2, 4, 1, 1)), rng.integers(0, 3, size=(2, 4, 1, 1)),
             visible=rng.random((2, 4, 1, 1)) < 0.5)
    local = m.state()
    return {"local": local, "reduced": m.all_reduce().state()}


def test_all_reduce_sums_the_extra_counts_over_two_gloo_processes(all_reduce_on_two_ranks):
    r0, r1 = all_reduce_on_two_ranks["visibility"]
    for key in ("visibility_confusion", "range_confusion"):
        total = r0["local"][key] + r1["local"][key]
        assert torch.equal(r0["reduced"][key], total) and torch.equal(r1["reduced"][key], total)
