"""The assembled model: every preset builds, every ablation switch changes what it should."""

from __future__ import annotations

import pytest
import torch

from hybridocc.config import load_config, presets
from hybridocc.losses import label_pyramid
from hybridocc.model.build import build_criterion, build_model
from hybridocc.model.hybridocc import HybridOcc, SurroundOccModel
from hybridocc.model.outputs import BranchLoss, BranchOutput
from tests.helpers.tiny import tiny_batch, tiny_config


def _nparams(m, prefix: str) -> int:
    return sum(p.numel() for n, p in m.named_parameters() if n.startswith(prefix))


@pytest.mark.parametrize("preset", ["synthetic", "demo", "surroundocc", "nuscenes", "occ3d", "semantickitti"])
def test_every_preset_builds(preset):
    assert preset in presets()
    cfg = load_config(preset, overrides=["model.backbone.name=resnet18", "model.backbone.out_indices=[2, 3, 4]"]
                      if preset not in ("synthetic", "demo") else [])
    model = build_model(cfg)
    if cfg.model.arch == "surroundocc":
        assert isinstance(model, SurroundOccModel)
        assert [g.shape for g in model.grids][-1] == tuple(cfg.data.grid.shape)
    else:
        assert isinstance(model, HybridOcc)
        assert len(model.transformer) == 4 and model.branch is not None and model.branch.level_ids == (1, 2, 3)
        assert [len(lv.layers) for lv in model.transformer] == list(cfg.model.transformer.num_layers)
        deform = [lv.layers[0].cross_attn.deform for lv in model.transformer]
        assert [d.points_per_anchor for d in deform] == list(cfg.model.transformer.num_points)
        assert {d.num_anchors for d in deform} == {1 + len(cfg.model.transformer.column_anchors)}
        points = cfg.model.transformer.num_points
        assert [d.num_points for d in deform] == [d.num_anchors * p for d, p in zip(deform, points)]


def test_paper_preset_numbers():
    cfg = load_config("nuscenes")
    t, n = cfg.model.transformer, cfg.model.nerf
    assert t.num_layers == (6, 3, 1, 3) and t.num_points == (8, 4, 4, 4) and t.threshold == 0.5
    assert n.points_per_ray == 32 and n.num_candidates == 128 and n.field == "resnet" and n.sampler == "occupancy_aware"
    assert cfg.model.backbone.name == "resnet101" and cfg.model.backbone.fpn_channels == 256
    assert cfg.loss.beta_imp == 0.5 and cfg.train.lr == 2e-4 and cfg.train.epochs == 24
    assert load_config("occ3d").model.nerf.sampler == "probabilistic"
    assert load_config("semantickitti").train.epochs == 30


def test_no_nerf_has_no_nerf_parameters_and_no_imp_loss():
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false")
    model = build_model(cfg)
    assert model.branch is None and _nparams(model, "branch") == 0
    batch = tiny_batch()
    out = model(batch)
    terms = build_criterion(cfg)(out, batch)
    assert "loss_imp" not in terms and not any(k.startswith(("silog", "bce")) for k in terms)
    assert len(out.levels) == 4 and out.levels[0].stats is None
    assert all(lv.stats.implicit == 0 and lv.implicit is None for lv in out.levels[1:])


def test_full_model_gradients_reach_every_parameter():
    torch.manual_seed(0)
    cfg = tiny_config()
    model, crit = build_model(cfg), build_criterion(cfg)
    batch = tiny_batch()
    out = model(batch)
    terms = crit(out, batch)
    assert {"loss_exp", "loss_imp", "silog_2", "silog_3", "silog_4", "bce_2", "bce_4"} <= set(terms)
    torch.testing.assert_close(terms["total"].detach(), terms["loss_exp"] + 0.5 * terms["loss_imp"])
    terms["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []
    assert len(out.levels) == 4 and out.levels[0].diagnostics is None and out.levels[0].branch_loss is None
    assert all(lv.diagnostics is not None and lv.branch_loss is not None for lv in out.levels[1:])
    assert all(lv.implicit.shape[1:] == lv.prediction.grid.shape for lv in out.levels[1:])


def test_hybrid_queries_are_the_union_of_both_proposals():
    torch.manual_seed(0)
    cfg = tiny_config("model.transformer.threshold=0.5")
    model = build_model(cfg).eval()
    batch = tiny_batch(batch_size=1)
    out = model(batch)
    for coarse_level, lv in zip(out.levels[:-1], out.levels[1:]):
        coarse = coarse_level.prediction.occupancy_dense() >= 0.5
        explicit = lv.prediction.grid.upsample_mask(coarse)
        assert torch.equal(lv.explicit, explicit)
        assert torch.equal(lv.queries.to_mask(), explicit | (lv.implicit >= 0.5))
        assert lv.stats.selected == lv.queries.size and lv.diagnostics is None  # eval: no rays


def test_no_sparse_conv_switch():
    with_conv = build_model(tiny_config("model.nerf.enabled=false"))
    without = build_model(tiny_config("model.nerf.enabled=false", "model.transformer.sparse_conv=false"))
    assert _nparams(with_conv, "transformer.1") > _nparams(without, "transformer.1")
    assert all(layer.conv is None for lv in without.transformer[1:] for layer in lv.layers)
    assert all(layer.conv is not None for lv in without.transformer[:1] for layer in lv.layers)  # V1 keeps its dense conv


def test_no_transformer_switch_builds_a_nerf_only_volume():
    torch.manual_seed(0)
    cfg = tiny_config("model.transformer.enabled=false", "model.nerf.sampler=probabilistic")
    model = build_model(cfg)
    assert model.transformer is None and _nparams(model, "transformer") == 0
    batch = tiny_batch()
    out = model(batch)
    assert [lv.prediction is None for lv in out.levels] == [True, True, True, False]
    assert out.levels[0].branch_loss is None and all(lv.branch_loss is not None for lv in out.levels[1:])
    terms = build_criterion(cfg)(out, batch)
    assert "ce_4" in terms and "ce_1" not in terms and "loss_imp" in terms
    terms["total"].backward()


@pytest.mark.parametrize("sampler,points", [("occupancy_aware", 16), ("probabilistic", 16), ("hierarchical", 16), ("occupancy_aware", 8)])
def test_sampler_and_points_switches(sampler, points):
    torch.manual_seed(0)
    cfg = tiny_config(f"model.nerf.sampler={sampler}", f"model.nerf.points_per_ray={points}")
    model = build_model(cfg)
    out = model(tiny_batch(batch_size=1))
    o = out.levels[-1].diagnostics
    assert o.t.shape[1] == points
    assert (o.gaussian_means is not None) == (sampler == "probabilistic")


def test_field_switch():
    tiny = build_model(tiny_config("model.nerf.field=tiny", "model.nerf.width=16"))
    resnet = build_model(tiny_config("model.nerf.field=resnet", "model.nerf.width=16"))
    assert type(tiny.branch.fields[0]).__name__ == "TinyField" and type(resnet.branch.fields[0]).__name__ == "ResnetField"


def test_batch_loss_is_the_mean_of_single_sample_losses():
    """Per-sample averaging: what DDP computes over ranks equals a 1-process batch (same eval-mode outputs)."""
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false", "model.transformer.dropout=0.0", "model.backbone.norm_eval=true",
                      "loss.scal=true")
    model, crit = build_model(cfg).eval(), build_criterion(cfg)
    batch = tiny_batch(batch_size=2, seed=3)
    batch.voxels[1, :, :, 3:5] = 16  # make the samples differ (and their sparse query counts)
    batch.labels = label_pyramid(batch.voxels)
    both = crit(model(batch), batch)
    singles = []
    for b in range(2):
        one = tiny_batch(batch_size=2, seed=3)
        one.voxels[1, :, :, 3:5] = 16
        keep = slice(b, b + 1)
        one = type(one)(images=one.images[keep], views=one.views.select(keep), depth=one.depth[keep],
                        voxels=one.voxels[keep], labels=label_pyramid(one.voxels[keep]), mask_camera=None,
                        meta=one.meta[keep])
        singles.append(crit(model(one), one)["total"])
    torch.testing.assert_close(both["total"], torch.stack(singles).mean(), rtol=1e-5, atol=1e-6)


class ConstantBranch(torch.nn.Module):
    """A toy ImplicitBranch: every voxel of V2..V4 has occupancy ``p``; one learnable loss term per level."""

    level_ids = (1, 2, 3)

    def __init__(self, p: float):
        super().__init__()
        self.p = p
        self.scale = torch.nn.Parameter(torch.ones(()))

    def forward(self, level, features, views, grid, guide, targets):
        b = features.shape[0]
        assert features.shape[:2] == views.shape and (guide is None or guide.occupied.dtype == torch.bool)
        occupancy = torch.full((b, *grid.shape), self.p)
        loss = None
        if self.training:
            assert targets.labels.shape == (b, *grid.shape)  # this level's labels from the batch's pyramid
            term = (self.scale - targets.labels.float().mean()) ** 2
            loss = BranchLoss(term, {"toy": term.detach()})
        return BranchOutput(occupancy, loss, {"level": level})


def test_a_toy_implicit_branch_trains_without_touching_model_or_criterion():
    torch.manual_seed(0)
    cfg = tiny_config()
    base = build_model(cfg)
    toy = ConstantBranch(1.0)
    model = HybridOcc(base.encoder, base.grids, base.transformer, toy, cfg.data.num_classes, 0.5,
                      cfg.model.transformer.max_queries)
    crit = build_criterion(cfg)
    batch = tiny_batch(batch_size=1)
    out = model(batch)
    terms = crit(out, batch)
    assert {"toy_2", "toy_3", "toy_4", "loss_imp"} <= set(terms) and not any(k.startswith("silog") for k in terms)
    assert [lv.diagnostics for lv in out.levels] == [None, {"level": 1}, {"level": 2}, {"level": 3}]
    # occupancy 1 everywhere: every voxel of V2..V4 is proposed
    assert all(lv.stats.implicit == lv.stats.total == lv.queries.size for lv in out.levels[1:])
    alpha = crit.alpha
    expect = sum(alpha[l] * terms[f"toy_{l + 1}"] for l in (1, 2, 3))
    torch.testing.assert_close(terms["loss_imp"], expect)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    before = toy.scale.detach().clone()
    terms["total"].backward()
    opt.step()
    assert toy.scale.grad is not None and not torch.equal(toy.scale.detach(), before)


def test_diagnostics_render_rays_in_eval_mode():
    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    batch = tiny_batch(batch_size=1)
    with torch.no_grad():
        plain = model(batch)
        probed = model(batch, diagnose=(3,), ray_budget=5)
    assert all(lv.diagnostics is None and lv.branch_loss is None for lv in plain.levels)
    d = probed.levels[-1].diagnostics
    assert [lv.diagnostics is None for lv in probed.levels[:3]] == [True, True, True]
    assert d.num_rays == 2 * 5 and probed.levels[-1].branch_loss is None
    assert torch.equal(plain.labels(), probed.labels())


def test_criterion_reads_the_batch_label_pyramid():
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false")
    model, crit = build_model(cfg), build_criterion(cfg)
    batch = tiny_batch(batch_size=1)
    out = model(batch)
    a = crit(out, batch)["ce_1"]
    batch.labels[0] = torch.zeros_like(batch.labels[0])  # V1 labels all empty: ce_1 changes, ce_4 does not
    b = crit(out, batch)
    assert not torch.equal(a, b["ce_1"])
    with pytest.raises(ValueError, match="label pyramid"):
        crit(out, type(batch)(images=batch.images, views=batch.views, depth=batch.depth, voxels=batch.voxels))


def test_proposal_recall_from_the_model_outputs():
    from hybridocc.metrics.proposals import ProposalRecall

    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    batch = tiny_batch(batch_size=1)
    with torch.no_grad():
        out = model(batch)
    meter = ProposalRecall(len(out.levels))
    meter.update(out.levels, batch.labels)
    rows = meter.compute()
    assert [r["level"] for r in rows] == [2, 3, 4]
    for r, lv, lab in zip(rows, out.levels[1:], batch.labels[1:]):
        selected = lv.queries.to_mask()
        occupied = (lab >= 1) & (lab <= 254)
        assert lv.implicit_mask is not None and torch.equal(lv.implicit_mask, lv.implicit >= model.threshold)
        assert r["recall"] == pytest.approx(float((selected & occupied).sum()) / float(occupied.sum()))
        only = selected & lv.implicit_mask & ~lv.explicit
        assert r["implicit_only_share"] == pytest.approx(float(only.sum()) / lv.queries.size)
        assert r["queries_per_sample"] == lv.queries.size


def _twin(model, *extra: str, **proposal):
    """A second model of tiny_config(*extra) with ``model``'s weights, in eval mode; ``proposal``: NeRF branch
    proposal settings (its constructor's candidates, candidate_threshold, ...) set on it."""
    other = build_model(tiny_config(*extra))
    other.load_state_dict(model.state_dict())
    for key, value in proposal.items():
        assert hasattr(other.branch, key)
        setattr(other.branch, key, value)
    return other.eval()


def test_nerf_candidates_coarse_reads_the_coarse_occupancy():
    """candidates=coarse: the guide carries the Transformer level's occupancy; the NeRF proposal is 0 outside
    candidate_mask(that occupancy) and, at V2 (whose guide V1 is the same in both models), equal to the
    candidates=all proposal at the candidates. θ_cand = 0 proposes what candidates=all proposes."""
    from hybridocc.model.nerf.branch import candidate_mask

    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    batch = tiny_batch(batch_size=1)
    with torch.no_grad():
        full = model(batch)
    theta = float(full.levels[0].prediction.occupancy_dense().quantile(0.5))  # half of V1 is a candidate parent
    sparse_model = _twin(model, candidates="coarse", candidate_dilation=1, candidate_threshold=theta)
    assert sparse_model.branch.candidates == "coarse" and sparse_model.branch.candidate_dilation == 1
    with torch.no_grad():
        sparse = sparse_model(batch)
    for l in (1, 2, 3):
        prob = sparse.levels[l - 1].prediction.occupancy_dense()
        mask = candidate_mask(prob, model.grids[l - 1], model.grids[l], theta, 1)
        assert (sparse.levels[l].implicit[~mask] == 0).all()
    mask = candidate_mask(full.levels[0].prediction.occupancy_dense(), model.grids[0], model.grids[1], theta, 1)
    assert 0.05 < mask.float().mean() < 0.95
    torch.testing.assert_close(sparse.levels[1].implicit[mask], full.levels[1].implicit[mask], rtol=0, atol=1e-6)
    everywhere = _twin(model, candidates="coarse", candidate_threshold=0.0)
    with torch.no_grad():
        same = everywhere(batch)
    for a, b in zip(full.levels[1:], same.levels[1:]):
        torch.testing.assert_close(b.implicit, a.implicit, rtol=0, atol=1e-6)
        assert torch.equal(a.explicit, b.explicit) and torch.equal(a.queries.to_mask(), b.queries.to_mask())


def test_nerf_candidates_coarse_in_the_branch_only_ablation():
    """No Transformer: the first NeRF level has no guide (every voxel), the next ones are guided by the
    previous level's implicit occupancy."""
    from hybridocc.model.nerf.branch import candidate_mask

    torch.manual_seed(0)
    model = build_model(tiny_config("model.transformer.enabled=false")).eval()
    batch = tiny_batch(batch_size=1)
    with torch.no_grad():
        full = model(batch)
    theta = float(full.levels[1].implicit.quantile(0.7))
    sparse_model = _twin(model, "model.transformer.enabled=false", candidates="coarse", candidate_dilation=0,
                         candidate_threshold=theta)
    with torch.no_grad():
        sparse = sparse_model(batch)
    torch.testing.assert_close(sparse.levels[1].implicit, full.levels[1].implicit, rtol=0, atol=0)  # no guide
    mask = candidate_mask(sparse.levels[1].implicit, model.grids[1], model.grids[2], theta, 0)
    assert 0.05 < mask.float().mean() < 0.95
    assert (sparse.levels[2].implicit[~mask] == 0).all()
    torch.testing.assert_close(sparse.levels[2].implicit[mask], full.levels[2].implicit[mask], rtol=0, atol=1e-6)
    assert sparse.levels[3].stats.selected == sparse.levels[3].queries.size


def test_proposal_stats_stay_on_the_device_until_read():
    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    with torch.no_grad():
        out = model(tiny_batch(batch_size=1))
    for lv in out.levels[1:]:
        s = lv.stats
        assert isinstance(s.explicit_count, torch.Tensor) and s.explicit_count.ndim == 0
        assert isinstance(s.implicit_count, torch.Tensor) and s.implicit_count.ndim == 0
        assert s.explicit == int(lv.explicit.sum()) and s.implicit == int(lv.implicit_mask.sum())
        assert isinstance(s.explicit, int) and isinstance(s.implicit, int) and s.total == lv.explicit.numel()


@pytest.mark.parametrize("train", [False, True])
def test_skip_explicit_keeps_the_query_sets_and_the_loss(train):
    """The NeRF branch's skip_explicit (on in model.nerf.proposals=fast): the NeRF proposal is not evaluated at
    O_exp (0 there), elsewhere it is the full evaluation's; the query set of every level, and so the training
    loss, is the same."""
    torch.manual_seed(0)
    cfg = tiny_config()
    model = build_model(cfg)
    model.branch.skip_explicit, model.branch.candidates = False, "all"
    skip = _twin(model, skip_explicit=True, candidates="all")
    assert skip.branch.skip_explicit and not model.branch.skip_explicit
    batch = tiny_batch(batch_size=2)
    with torch.no_grad():  # θ at the median V1 occupancy: a fresh model would make every voxel explicit
        theta = float(model.eval()(batch).levels[0].prediction.occupancy_dense().median())
    model.threshold = skip.threshold = theta
    outs, losses = [], []
    for m in (model.train(train), skip.train(train)):
        torch.manual_seed(1)  # the same rays, BCE voxels and dropout in both
        with torch.set_grad_enabled(train):
            out = m(batch)
        outs.append(out)
        if train:
            losses.append(build_criterion(cfg)(out, batch)["total"])
    full, sparse = outs
    for a, b in zip(full.levels[1:], sparse.levels[1:]):
        assert torch.equal(a.explicit, b.explicit) and a.explicit.any() and (~a.explicit).any()
        assert (b.implicit[b.explicit] == 0).all() and (a.implicit[a.explicit] > 0).any()
        torch.testing.assert_close(b.implicit[~b.explicit], a.implicit[~a.explicit], rtol=0, atol=1e-6)
        assert torch.equal(a.queries.to_mask(), b.queries.to_mask())
    if train:
        torch.testing.assert_close(losses[1], losses[0], rtol=1e-6, atol=1e-6)
