"""Geometry above the ground (by_height, above_ground, non_ground), the NeRF proposals alone and the rendered
depth per level, each against an independent numpy count on hand-built volumes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from hybridocc.metrics import Occ3DMetric, SSCMetric
from hybridocc.metrics.depth import RenderedDepthMetric
from hybridocc.metrics.proposals import NerfProposalMetric

GROUND = (11, 12, 13, 14)


def _volumes(seed: int, shape=(2, 6, 5, 4), classes: int = 17):
    rng = np.random.default_rng(seed)
    gt = rng.integers(0, classes, shape)
    gt[rng.random(shape) < 0.4] = 0
    gt[rng.random(shape) < 0.1] = 255
    pred = rng.integers(0, classes, shape)
    pred[rng.random(shape) < 0.4] = 0
    return gt, pred


def _layer_numpy(gt, pred, empty=0, ignore=255):
    rows = []
    for z in range(gt.shape[-1]):
        g, p = gt[..., z].ravel(), pred[..., z].ravel()
        scored = g != ignore
        go, po = (g != empty) & scored, (p != empty) & scored
        tp, ng, npred = int((go & po).sum()), int(go.sum()), int(po.sum())
        rows.append((tp, ng, npred))
    return rows


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_by_height_above_ground_and_non_ground_match_a_numpy_count(seed):
    gt, pred = _volumes(seed)
    m = SSCMetric(17, ground_classes=GROUND)
    for b in range(gt.shape[0]):  # two updates: the counts add up
        m.update(torch.from_numpy(pred[b:b + 1]), torch.from_numpy(gt[b:b + 1]))
    out = m.compute()
    rows = _layer_numpy(gt, pred)
    assert [r["z"] for r in out["by_height"]] == list(range(gt.shape[-1]))
    for r, (tp, ng, npred) in zip(out["by_height"], rows):
        assert (r["gt"], r["pred"]) == (ng, npred)
        assert r["iou"] == pytest.approx(tp / (ng + npred - tp))
    tp, ng, npred = (sum(v[i] for v in rows[1:]) for i in range(3))
    assert out["above_ground"] == {"iou": pytest.approx(tp / (ng + npred - tp)), "gt": ng, "pred": npred}
    scored = gt != 255
    g_ng = scored & (gt != 0) & ~np.isin(gt, GROUND)
    p_ng = scored & (pred != 0) & ~np.isin(pred, GROUND)
    inter, union = (g_ng & p_ng).sum(), (g_ng | p_ng).sum()
    assert out["non_ground"]["iou"] == pytest.approx(inter / union)
    assert out["non_ground"]["precision"] == pytest.approx(inter / p_ng.sum())
    assert out["non_ground"]["recall"] == pytest.approx(inter / g_ng.sum())


def test_non_ground_treats_ground_predicted_on_a_car_as_a_miss():
    gt = torch.zeros(1, 2, 1, 2, dtype=torch.long)
    gt[0, 0, 0, 1] = 4  # a car voxel
    gt[0, 1, 0, 0] = 11  # road
    pred = gt.clone()
    pred[0, 0, 0, 1] = 11  # the car called road: SC IoU perfect, non-ground IoU 0
    m = SSCMetric(17, ground_classes=GROUND)
    m.update(pred, gt)
    out = m.compute()
    assert out["iou"] == 1.0 and out["non_ground"]["iou"] == 0.0
    assert out["by_height"][1] == {"z": 1, "iou": 1.0, "gt": 1, "pred": 1}
    assert SSCMetric(17).compute()["non_ground"] is None  # no ground classes given


def test_occ3d_geometry_uses_free_as_empty_and_the_camera_mask():
    gt, pred = _volumes(3, classes=18)
    gt[gt == 255] = 17
    mask = np.random.default_rng(3).random(gt.shape) < 0.7
    m = Occ3DMetric(ground_classes=GROUND)
    m.update(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(mask))
    out = m.compute()
    masked_gt = np.where(mask, gt, 255)
    for r, (tp, ng, npred) in zip(out["by_height"], _layer_numpy(masked_gt, pred, empty=17)):
        assert (r["gt"], r["pred"]) == (ng, npred)
        assert r["iou"] == pytest.approx(tp / (ng + npred - tp))


def test_layer_counts_merge_state_and_differing_volumes():
    gt, pred = _volumes(4)
    a, b, whole = (SSCMetric(17, ground_classes=GROUND) for _ in range(3))
    a.update(torch.from_numpy(pred[:1]), torch.from_numpy(gt[:1]))
    b.update(torch.from_numpy(pred[1:]), torch.from_numpy(gt[1:]))
    whole.update(torch.from_numpy(pred), torch.from_numpy(gt))
    assert a.merge(b).compute()["by_height"] == whole.compute()["by_height"]
    c = SSCMetric(17, ground_classes=GROUND)
    c.load_state(whole.state())
    assert c.compute()["above_ground"] == whole.compute()["above_ground"]
    d = SSCMetric(17)
    d.update(torch.from_numpy(pred), torch.from_numpy(gt))
    d.update(torch.zeros(3, 3, 7, dtype=torch.long), torch.zeros(3, 3, 7, dtype=torch.long))  # other layer count
    assert d.compute()["by_height"] is None and d.compute()["above_ground"] is None


def _level(measured=None, mask=None, explicit=None):
    return SimpleNamespace(implicit_measured=measured, implicit_mask=mask, explicit=explicit)


def _proposal_case(seed: int, b: int, empty: float, p_a: float, p_b: float):
    """Random level labels (B, 4, 4, 2) with a share ``empty`` of 0 and 10 % ignore, two random masks of
    densities p_a, p_b, and the 2-level label pyramid (V1 a dummy) -> (labels, a, b, pyramid)."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 5, (b, 4, 4, 2))
    labels[rng.random(labels.shape) < empty] = 0
    labels[rng.random(labels.shape) < 0.1] = 255
    a, bm = rng.random(labels.shape) < p_a, rng.random(labels.shape) < p_b
    return labels, a, bm, [torch.zeros(b, 1, 1, 1, dtype=torch.long), torch.from_numpy(labels)]


def test_nerf_proposal_precision_and_recall_match_a_numpy_count():
    labels, measured, mask, lab = _proposal_case(5, 2, 0.5, 0.4, 0.2)
    m = NerfProposalMetric(2)
    m.update([_level(), _level(torch.from_numpy(measured), torch.from_numpy(mask))], lab)
    rows = m.compute()
    assert [r["level"] for r in rows] == [2]  # V1 has no implicit proposals
    known, occ = labels != 255, (labels >= 1) & (labels <= 254)
    p = measured & known
    assert rows[0]["precision"] == pytest.approx((p & occ).sum() / p.sum())  # measured wins over the mask
    assert rows[0]["recall"] == pytest.approx((p & occ).sum() / occ.sum())
    assert rows[0]["pred_per_sample"] == pytest.approx(p.sum() / 2)
    m2 = NerfProposalMetric(2)
    m2.update([_level(), _level(None, torch.from_numpy(mask))], lab)
    pm = mask & known
    assert m2.compute()[0]["precision"] == pytest.approx((pm & occ).sum() / pm.sum())
    assert m2.compute()[0]["recall_beyond_explicit"] is None  # no O_exp known at this level


def test_nerf_recall_beyond_explicit_counts_what_the_union_can_add():
    labels, measured, explicit, lab = _proposal_case(7, 3, 0.4, 0.5, 0.6)
    m = NerfProposalMetric(2)
    for i in range(3):  # one sample per update: the counts add up
        m.update([_level(), _level(torch.from_numpy(measured[i:i + 1]), None, torch.from_numpy(explicit[i:i + 1]))],
                 [lab[0][i:i + 1], lab[1][i:i + 1]])
    row = m.compute()[0]
    missed = 0
    recovered = 0
    for idx in np.ndindex(*labels.shape):
        if 1 <= labels[idx] <= 254 and not explicit[idx]:
            missed += 1
            recovered += int(measured[idx])
    assert missed > 0 and 0 < recovered < missed
    assert row["recall_beyond_explicit"] == pytest.approx(recovered / missed)
    assert row["missed_per_sample"] == pytest.approx(missed / 3)
    everything = NerfProposalMetric(2)
    all_explicit = torch.ones(labels.shape, dtype=torch.bool)
    everything.update([_level(), _level(torch.from_numpy(measured), None, all_explicit)], lab)
    assert everything.compute()[0]["recall_beyond_explicit"] is None  # O_exp misses nothing


def test_rendered_depth_metric_counts_inside_rays_only():
    pred = torch.tensor([10.0, 5.0, 30.0, 8.0])
    target = torch.tensor([8.0, 5.0, 20.0, 10.0])
    inside = torch.tensor([True, True, False, True])
    m = RenderedDepthMetric((1, 3))
    m.update(3, SimpleNamespace(depth_pred=pred, depth_target=target, depth_inside=inside))
    rows = m.compute()
    assert [r["level"] for r in rows] == [4]  # level 1 (V2) got no rays: not listed
    p, g = pred[inside].numpy(), target[inside].numpy()
    r = rows[0]
    assert r["abs_rel"] == pytest.approx(np.mean(np.abs(p - g) / g))
    assert r["rmse"] == pytest.approx(np.sqrt(np.mean((p - g) ** 2)))
    assert r["delta1"] == pytest.approx(np.mean(np.maximum(p / g, g / p) < 1.25))
    assert r["rays"] == 3 and r["inside_share"] == pytest.approx(0.75)
    with pytest.raises(ValueError, match="level"):
        m.update(2, SimpleNamespace(depth_pred=pred, depth_target=target, depth_inside=inside))
