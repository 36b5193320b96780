"""The switches behind the ``decide`` ablation table: the implicit proposals of the union replaced by the GT
occupancy, exact or degraded (model.nerf.oracle), the NeRF branch without gradient into the image encoder
(model.nerf.encoder_grad) and the implicit proposals left out of the training queries
(model.nerf.train_proposals)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from hybridocc.config import from_dict, from_stored, to_dict
from hybridocc.config.loader import STORED_BEFORE
from hybridocc.model.build import build_model
from hybridocc.model.hybridocc import degrade_occupancy, gt_occupancy, oracle_occupancy
from tests.helpers.tiny import tiny_batch, tiny_config

pytestmark = pytest.mark.usefixtures("single_thread")  # tests/nerf/conftest.py


def _forward(model, batch, train: bool):
    model.train(train)
    if train:
        return model(batch)
    with torch.no_grad():
        return model(batch)


def _selected_mask(level) -> torch.Tensor:
    return level.queries.to_mask()


@pytest.mark.parametrize("train", [True, False])
def test_oracle_gt_proposes_the_gt_occupancy_of_each_branch_level(train):
    torch.manual_seed(0)
    model = build_model(tiny_config("model.nerf.oracle=gt", "model.nerf.levels=[3, 4]"))
    batch = tiny_batch()
    out = _forward(model, batch, train)
    assert out.levels[1].implicit_mask is None  # V2 is not a branch level: no oracle there
    for l in (2, 3):
        lv = out.levels[l]
        gt = (batch.labels[l] > 0) & (batch.labels[l] != 255)
        assert torch.equal(lv.implicit_mask, gt) and int(gt.sum()) > 0
        assert torch.equal(_selected_mask(lv), lv.explicit | gt)  # no cap binds on the tiny grid
        assert int(lv.stats.implicit) == int(gt.sum())
        # the branch still ran on its own: its occupancy and its own O_imp are kept apart from the oracle's
        assert lv.implicit is not None and lv.implicit_measured is not None
        assert torch.equal(lv.implicit_measured, lv.implicit >= 0.5)
        assert (lv.branch_loss is not None) == train


def test_oracle_needs_labels_and_the_hybrid_model():
    torch.manual_seed(0)
    model = build_model(tiny_config("model.nerf.oracle=gt")).eval()
    with pytest.raises(ValueError, match="model.nerf.oracle"), torch.no_grad():
        model(replace(tiny_batch(), labels=None, voxels=None))
    for bad in ("model.transformer.enabled=false", "model.nerf.enabled=false"):
        with pytest.raises(ValueError, match="model.nerf.oracle"):
            build_model(tiny_config("model.nerf.oracle=degraded", bad))


@pytest.mark.parametrize("oracle", ["none", "gt"])
def test_the_demo_depth_panel_renders_for_an_oracle_model(oracle):
    from hybridocc.demo import _render_camera_depth

    torch.manual_seed(0)
    cfg = tiny_config(f"model.nerf.oracle={oracle}")
    model = build_model(cfg).eval()
    with torch.no_grad():
        img = _render_camera_depth(model, tiny_batch(), cfg, camera=0)
    assert img is not None and img.shape[0] > 0 and (img > 0).any()


def test_degraded_oracle_hits_the_requested_recall_and_precision():
    g = torch.Generator().manual_seed(0)
    labels = torch.randint(1, 17, (96, 96, 32), generator=g)
    labels[torch.rand(labels.shape, generator=g) < 0.7] = 0
    labels[torch.rand(labels.shape, generator=g) < 0.05] = 255
    gt = gt_occupancy(labels)
    for recall, precision in ((0.86, 0.89), (0.56, 0.8), (1.0, 1.0), (0.3, 0.2)):
        mask = degrade_occupancy(labels, recall, precision, torch.Generator().manual_seed(1))
        tp = int((mask & gt).sum())
        assert tp / int(gt.sum()) == pytest.approx(recall, abs=0.01)
        assert tp / int(mask.sum()) == pytest.approx(precision, abs=0.01)
        assert not (mask & (labels == 255)).any()  # ignored voxels are never proposed
    # fewer GT-empty voxels than false positives asked for: all of them
    full = torch.ones(4, 4, 4, dtype=torch.long)
    full[0, 0, :2] = 0
    mask = degrade_occupancy(full, 1.0, 0.1, torch.Generator().manual_seed(0))
    assert bool(mask.all())
    same = [degrade_occupancy(labels, 0.5, 0.5, torch.Generator().manual_seed(3)) for _ in range(2)]
    assert torch.equal(*same)
    with pytest.raises(ValueError, match="recall and precision"):
        degrade_occupancy(labels, 0.0, 0.5, torch.Generator())
    with pytest.raises(ValueError, match="one seed per sample"):
        oracle_occupancy(labels[None], "degraded", 0.5, 0.5, seeds=())


def test_degraded_oracle_repeats_in_eval_and_draws_anew_in_training():
    torch.manual_seed(0)
    model = build_model(tiny_config("model.nerf.oracle=degraded", "model.nerf.oracle_recall=[0.5, 0.5, 0.6]",
                                    "model.nerf.oracle_precision=[0.9, 0.8, 0.7]"))
    batch = tiny_batch()
    evals = [_forward(model, batch, False) for _ in range(2)]
    for l in model.branch.level_ids:
        a, b = evals[0].levels[l].implicit_mask, evals[1].levels[l].implicit_mask
        assert torch.equal(a, b)
        assert not torch.equal(a[0], a[1])  # two samples (tokens tiny0, tiny1): two draws
        gt = gt_occupancy(batch.labels[l])
        assert int((a & gt).sum()) < int(gt.sum()) and int((a & ~gt).sum()) > 0  # misses and false positives
        assert not (a & (batch.labels[l] == 255)).any()
    # a batch of the same samples in another order: each sample keeps its own draw
    swapped = replace(batch, labels=[x.flip(0) for x in batch.labels], meta=batch.meta[::-1])
    again = _forward(model, swapped, False)
    for l in model.branch.level_ids:
        assert torch.equal(again.levels[l].implicit_mask, evals[0].levels[l].implicit_mask.flip(0))
    trains = [_forward(model, batch, True) for _ in range(2)]
    assert model.oracle_calls == 2
    assert any(not torch.equal(trains[0].levels[l].implicit_mask, trains[1].levels[l].implicit_mask)
               for l in model.branch.level_ids)
    # V4's expected precision 0.7 against the real count (the tiny GT is ~1k occupied voxels per sample)
    l = 3
    m, gt = trains[0].levels[l].implicit_mask, gt_occupancy(batch.labels[l])
    assert int((m & gt).sum()) / int(m.sum()) == pytest.approx(0.7, abs=0.05)
    assert int((m & gt).sum()) / int(gt.sum()) == pytest.approx(0.6, abs=0.05)


@pytest.mark.parametrize("encoder_grad", [True, False])
def test_encoder_grad_false_keeps_l_imp_out_of_the_encoder(encoder_grad):
    torch.manual_seed(0)
    model = build_model(tiny_config(f"model.nerf.encoder_grad={str(encoder_grad).lower()}")).train()
    assert model.branch.encoder_gradient_scale() == (1.0 if encoder_grad else 0.0)
    out = model(tiny_batch())
    l_imp = sum(lv.branch_loss.value for lv in out.levels if lv.branch_loss is not None)
    l_imp.backward()
    encoder = [p.grad for p in model.encoder.parameters() if p.requires_grad]
    touched = [g is not None and bool(g.abs().max() > 0) for g in encoder]
    assert any(touched) == encoder_grad
    fields = [p.grad for p in model.branch.fields.parameters()]
    assert all(g is not None for g in fields) and any(bool(g.abs().max() > 0) for g in fields)


def test_encoder_grad_false_detaches_the_branch_features():
    torch.manual_seed(0)
    model = build_model(tiny_config("model.nerf.encoder_grad=false")).train()
    out = model(tiny_batch())
    for lv in out.levels:
        if lv.branch_loss is not None:
            grads = torch.autograd.grad(lv.branch_loss.value, list(model.encoder.parameters()), allow_unused=True)
            assert all(g is None for g in grads)  # no graph into the encoder at all


def test_train_proposals_false_trains_on_the_explicit_queries_only():
    torch.manual_seed(0)
    # θ = 0.99: the fresh coarse level (~0.94 occupied everywhere) proposes no explicit voxel, and the oracle
    # makes sure there are implicit-only proposals (the GT) to leave out
    extra = ("model.transformer.threshold=0.99", "model.nerf.oracle=gt")
    model = build_model(tiny_config("model.nerf.train_proposals=false", *extra))
    batch = tiny_batch()
    out = _forward(model, batch, True)
    for l in model.branch.level_ids:
        lv = out.levels[l]
        assert torch.equal(_selected_mask(lv), lv.explicit)
        assert int((lv.implicit_mask & ~lv.explicit).sum()) > 0  # there were implicit-only proposals to leave out
        assert lv.branch_loss is not None  # the branch still trains
    ev = _forward(model, batch, False)
    for l in model.branch.level_ids:
        lv = ev.levels[l]
        assert torch.equal(_selected_mask(lv), lv.explicit | lv.implicit_mask)
        assert int((lv.implicit_mask & ~lv.explicit).sum()) > 0
    # the default: the training queries hold the implicit proposals too
    torch.manual_seed(0)
    plain = build_model(tiny_config(*extra))
    out = _forward(plain, batch, True)
    for l in plain.branch.level_ids:
        lv = out.levels[l]
        assert torch.equal(_selected_mask(lv), lv.explicit | lv.implicit_mask)


def test_the_switches_round_trip_and_stored_configs_load_with_the_paper_behaviour():
    cfg = tiny_config("model.nerf.oracle=degraded", "model.nerf.oracle_recall=[0.5, 0.6, 0.7]",
                      "model.nerf.encoder_grad=false", "model.nerf.train_proposals=false")
    back = from_dict(to_dict(cfg)).model.nerf
    assert (back.oracle, back.oracle_recall, back.encoder_grad, back.train_proposals) == (
        "degraded", (0.5, 0.6, 0.7), False, False)
    old = to_dict(tiny_config())
    for key in ("oracle", "encoder_grad", "train_proposals"):
        assert ("model", "nerf", key) in STORED_BEFORE
        del old["model"]["nerf"][key]
    n = from_stored(old).model.nerf
    assert (n.oracle, n.encoder_grad, n.train_proposals) == ("none", True, True)
    model = build_model(from_stored(old))
    assert model.oracle == "none" and model.train_proposals and model.branch.encoder_grad
    # a checkpoint of one setting loads into a model of another: the switches add no weights or buffers
    a = build_model(tiny_config()).state_dict()
    b = build_model(cfg).state_dict()
    assert set(a) == set(b)
