"""SSCMetric / Occ3DMetric: hand-computed cases, an independent numpy reference, accumulation, DDP."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from hybridocc.metrics import Occ3DMetric, SSCMetric

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared"
OCC3D_NPZ = SHARED / "fixtures/occ3d_cvpr2023/data/29796060110c4163b07f06eff4af0753/labels.npz"


# ------------------------------------------------------------------------------ hand-computed cases
TARGET = [0, 0, 1, 1, 2, 2, 255, 1]
PRED = [0, 1, 1, 2, 2, 0, 2, 1]


def test_hand_computed_case():
    m = SSCMetric(3)
    m.update(torch.tensor(PRED), torch.tensor(TARGET))
    r = m.compute()
    # Scored pairs (g, p): (0,0) (0,1) (1,1) (1,2) (2,2) (2,0) (1,1); voxel 6 is ignore.
    # SC: TP = 4 (voxels 2,3,4,7), FP = 1 (voxel 1), FN = 1 (voxel 5).
    assert r["iou"] == pytest.approx(4 / 6)
    assert r["precision"] == pytest.approx(4 / 5)
    assert r["recall"] == pytest.approx(4 / 5)
    # class 1: TP 2, G 3, P 3 -> 2/4; class 2: TP 1, G 2, P 2 (the ignored voxel's 2 does not count) -> 1/3
    assert r["per_class_iou"] == pytest.approx([0.5, 1 / 3])
    assert r["miou"] == pytest.approx((0.5 + 1 / 3) / 2)
    assert all(isinstance(r[k], float) for k in ("iou", "precision", "recall", "miou"))


def test_mask_is_folded_into_ignore():
    mask = np.ones(8, dtype=bool)
    mask[1] = False  # drop the only false positive of the SC task
    m = SSCMetric(3)
    m.update(np.array(PRED), np.array(TARGET), mask=mask)
    r = m.compute()
    assert r["iou"] == pytest.approx(4 / 5)  # TP 4, FP 0, FN 1
    assert r["precision"] == pytest.approx(1.0)
    assert r["per_class_iou"] == pytest.approx([2 / 3, 1 / 3])  # class 1: TP 2, G 3, P 2


def test_ignore_voxels_do_not_count_even_with_wild_predictions():
    m = SSCMetric(3)
    m.update(torch.tensor([1, 2, 2]), torch.tensor([1, 255, 255]))
    assert m.confusion.sum().item() == 1
    assert m.compute()["per_class_iou"][0] == 1.0
    # predictions at ignored voxels are never read, even out of range
    m.update(torch.tensor([1, 99]), torch.tensor([1, 255]))
    assert m.confusion.sum().item() == 2


def test_absent_class_is_nan_and_excluded_predicted_only_class_is_zero():
    m = SSCMetric(4)
    # class 1 perfect, class 2 only predicted (never in gt) -> IoU 0, class 3 never seen -> NaN
    m.update(torch.tensor([1, 1, 2, 0]), torch.tensor([1, 1, 0, 0]))
    r = m.compute()
    assert r["per_class_iou"][0] == 1.0
    assert r["per_class_iou"][1] == 0.0
    assert math.isnan(r["per_class_iou"][2])
    assert r["miou"] == pytest.approx(0.5)
    assert len(r["per_class_iou"]) == 3


def test_empty_metric_is_nan():
    r = SSCMetric(5).compute()
    assert math.isnan(r["miou"]) and math.isnan(r["iou"])


def test_bad_inputs_raise():
    m = SSCMetric(3)
    with pytest.raises(ValueError, match="shape"):
        m.update(torch.zeros(3, dtype=torch.long), torch.zeros(4, dtype=torch.long))
    with pytest.raises(ValueError, match="target holds label 7"):
        m.update(torch.zeros(2, dtype=torch.long), torch.tensor([0, 7]))
    with pytest.raises(ValueError, match="pred holds label 3"):
        m.update(torch.tensor([0, 3]), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="integer"):
        m.update(torch.zeros(2), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="mask"):
        m.update(torch.zeros(2, dtype=torch.long), torch.zeros(2, dtype=torch.long), mask=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="ignore_index"):
        SSCMetric(3, ignore_index=2)


# --------------------------------------------------------------------- independent numpy reference
def _numpy_ssc(preds, targets, masks, num_classes, ignore=255):
    """Loop reference: per-class boolean counting, summed over samples, ratios at the end."""
    tp = np.zeros(num_classes)
    g = np.zeros(num_classes)
    p = np.zeros(num_classes)
    sc = np.zeros(3)  # TP, FP, FN
    for pred, tgt, msk in zip(preds, targets, masks):
        keep = (tgt != ignore) & msk
        pr, gt = pred[keep], tgt[keep]
        for c in range(num_classes):
            tp[c] += np.sum((pr == c) & (gt == c))
            g[c] += np.sum(gt == c)
            p[c] += np.sum(pr == c)
        sc += [np.sum((pr != 0) & (gt != 0)), np.sum((pr != 0) & (gt == 0)), np.sum((pr == 0) & (gt != 0))]
    ious = tp[1:] / (g[1:] + p[1:] - tp[1:])
    return sc[0] / sc.sum(), ious


def _random_volumes(rng, n, shape, num_classes):
    preds, targets, masks = [], [], []
    for _ in range(n):
        t = rng.integers(0, num_classes, size=shape)
        t[rng.random(shape) < 0.5] = 0
        t[rng.random(shape) < 0.1] = 255
        p = np.where(rng.random(shape) < 0.6, t, rng.integers(0, num_classes, size=shape))
        p[p == 255] = 0
        preds.append(p)
        targets.append(t)
        masks.append(rng.random(shape) < 0.8)
    return preds, targets, masks


def test_matches_numpy_reference_on_random_volumes():
    rng = np.random.default_rng(0)
    preds, targets, masks = _random_volumes(rng, 3, (2, 10, 12, 4), 6)
    m = SSCMetric(6)
    for p, t, k in zip(preds, targets, masks):
        m.update(torch.from_numpy(p), torch.from_numpy(t).to(torch.uint8), mask=torch.from_numpy(k))
    iou, ious = _numpy_ssc(preds, targets, masks, 6)
    r = m.compute()
    assert r["iou"] == pytest.approx(iou, rel=1e-12)
    assert r["per_class_iou"] == pytest.approx(list(ious), rel=1e-12)
    assert r["miou"] == pytest.approx(float(np.mean(ious)), rel=1e-12)


def test_two_updates_equal_one_update_on_the_concatenation_and_merge():
    rng = np.random.default_rng(1)
    preds, targets, masks = _random_volumes(rng, 2, (8, 8, 4), 5)
    two = SSCMetric(5)
    for p, t, k in zip(preds, targets, masks):
        two.update(p, t, k)
    one = SSCMetric(5)
    one.update(np.concatenate(preds), np.concatenate(targets), np.concatenate(masks))
    assert torch.equal(two.confusion, one.confusion)
    a, b = SSCMetric(5), SSCMetric(5)
    a.update(preds[0], targets[0], masks[0])
    b.update(preds[1], targets[1], masks[1])
    assert torch.equal(a.merge(b).confusion, one.confusion)
    assert a.compute() == one.compute()


def test_state_round_trip_and_reset():
    rng = np.random.default_rng(2)
    preds, targets, masks = _random_volumes(rng, 1, (6, 6, 3), 4)
    m = SSCMetric(4)
    m.update(preds[0], targets[0], masks[0])
    st = m.state()
    m2 = SSCMetric(4)
    m2.load_state(st)
    assert torch.equal(m2.confusion, m.confusion)
    m.reset()
    assert m.confusion.sum().item() == 0 and m2.confusion.sum().item() > 0
    with pytest.raises(ValueError, match="num_classes"):
        SSCMetric(5).load_state(st)
    with pytest.raises(ValueError, match="occ3d"):
        Occ3DMetric().load_state(st)
    with pytest.raises(ValueError, match="merge"):
        SSCMetric(5).merge(m2)


def test_oracle_and_all_empty():
    rng = np.random.default_rng(3)
    _, targets, _ = _random_volumes(rng, 1, (10, 10, 4), 5)
    t = targets[0]
    assert (t == 0).any() and (t == 255).any()
    m = SSCMetric(5)
    m.update(np.where(t == 255, 0, t), t)
    r = m.compute()
    assert r["iou"] == 1.0 and r["miou"] == 1.0 and r["precision"] == 1.0 and r["recall"] == 1.0
    m = SSCMetric(5)
    m.update(np.zeros_like(t), t)
    r = m.compute()
    assert r["iou"] == 0.0 and r["recall"] == 0.0 and r["miou"] == 0.0
    assert math.isnan(r["precision"])  # nothing predicted occupied: 0/0


# --------------------------------------------------------------------------------------- Occ3D
def test_occ3d_hand_computed():
    m = Occ3DMetric()
    gt = torch.tensor([0, 4, 4, 17, 17, 11])
    pr = torch.tensor([0, 4, 17, 4, 17, 5])
    cam = torch.tensor([1, 1, 1, 1, 1, 0], dtype=torch.uint8)  # last voxel unseen
    m.update(pr, gt, cam)
    r = m.compute()
    # class 0: TP1 G1 P1 -> 1; class 4: TP1 G2 P2 -> 1/3; classes 5 and 11 unscored (masked) -> NaN
    assert len(r["per_class_iou"]) == 17
    assert r["per_class_iou"][0] == 1.0
    assert r["per_class_iou"][4] == pytest.approx(1 / 3)
    assert math.isnan(r["per_class_iou"][5]) and math.isnan(r["per_class_iou"][11])
    assert r["miou"] == pytest.approx((1 + 1 / 3) / 2)
    # geometry: occupied = != 17. gt occ {0,1,2}, pred occ {0,1,3}: TP 2, FP 1, FN 1
    assert r["iou"] == pytest.approx(2 / 4)


def _load_occ3d():
    if not OCC3D_NPZ.is_file():
        pytest.skip(f"fixture missing: {OCC3D_NPZ}")
    with np.load(OCC3D_NPZ) as d:
        return d["semantics"], d["mask_camera"].astype(bool)


def test_occ3d_real_fixture_oracle_and_all_free():
    sem, cam = _load_occ3d()
    assert sem.shape == (200, 200, 16) and sem.dtype == np.uint8
    m = Occ3DMetric()
    m.update(sem, sem, cam)
    r = m.compute()
    assert r["miou"] == 1.0 and r["iou"] == 1.0
    present = set(np.unique(sem[cam]).tolist()) - {17}
    for c, v in enumerate(r["per_class_iou"]):
        assert (v == 1.0) if c in present else math.isnan(v)
    assert m.confusion.sum().item() == int(cam.sum())
    m = Occ3DMetric()
    m.update(np.full_like(sem, 17), sem, cam)
    r = m.compute()
    assert r["miou"] == 0.0 and r["iou"] == 0.0


def test_occ3d_real_fixture_vs_numpy_bincount():
    sem, cam = _load_occ3d()
    rng = np.random.default_rng(4)
    pred = np.where(rng.random(sem.shape) < 0.7, sem, rng.integers(0, 18, size=sem.shape)).astype(np.uint8)
    m = Occ3DMetric()
    m.update(torch.from_numpy(pred), torch.from_numpy(sem), torch.from_numpy(cam))
    # independent path: Occ3D-style 18x18 histogram with np.bincount
    g, p = sem[cam].astype(np.int64), pred[cam].astype(np.int64)
    hist = np.bincount(18 * g + p, minlength=18 * 18).reshape(18, 18)
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.diag(hist) / (hist.sum(1) + hist.sum(0) - np.diag(hist))
    r = m.compute()
    np.testing.assert_allclose(r["per_class_iou"], iou[:17], rtol=1e-12)
    assert r["miou"] == pytest.approx(float(np.nanmean(iou[:17])), rel=1e-12)


# ---------------------------------------------------------------------------------------- DDP
def all_reduce_case(rank: int) -> dict:
    """On each of 2 gloo ranks (tests/metrics/conftest.py): this rank's counts, and the all-reduced ones."""
    rng = np.random.default_rng(10 + rank)
    preds, targets, masks = _random_volumes(rng, 1, (6, 6, 4), 4)
    m = SSCMetric(4)
    m.update(preds[0], targets[0], masks[0])
    return {"local": m.state(), "reduced": m.all_reduce().state()}


def test_all_reduce_two_gloo_processes(all_reduce_on_two_ranks):
    r0, r1 = all_reduce_on_two_ranks["ssc"]
    total = r0["local"]["confusion"] + r1["local"]["confusion"]
    assert not torch.equal(r0["local"]["confusion"], r1["local"]["confusion"])
    assert torch.equal(r0["reduced"]["confusion"], total)
    assert torch.equal(r1["reduced"]["confusion"], total)


def test_all_reduce_is_noop_without_process_group():
    m = SSCMetric(3)
    m.update(torch.tensor(PRED), torch.tensor(TARGET))
    before = m.confusion.clone()
    assert torch.equal(m.all_reduce().confusion, before)
