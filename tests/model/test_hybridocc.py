"""The assembled model: every preset builds, every ablation switch changes what it should."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from tiny import tiny_batch, tiny_config  # noqa: E402

from hybridocc.config import load_config, presets  # noqa: E402
from hybridocc.model.build import build_criterion, build_model  # noqa: E402
from hybridocc.model.hybridocc import HybridOcc, SurroundOccModel  # noqa: E402


def _nparams(m, prefix: str) -> int:
    return sum(p.numel() for n, p in m.named_parameters() if n.startswith(prefix))


@pytest.mark.parametrize("preset", ["synthetic", "surroundocc", "nuscenes", "occ3d", "semantickitti"])
def test_every_preset_builds(preset):
    assert preset in presets()
    cfg = load_config(preset, overrides=["model.backbone.name=resnet18", "model.backbone.out_indices=[2, 3, 4]"]
                      if preset != "synthetic" else [])
    model = build_model(cfg)
    if cfg.model.arch == "surroundocc":
        assert isinstance(model, SurroundOccModel)
        assert [g.shape for g in model.grids][-1] == tuple(cfg.data.grid.shape)
    else:
        assert isinstance(model, HybridOcc)
        assert len(model.levels) == 4 and model.nerf is not None
        assert [len(lv.layers) for lv in model.levels] == list(cfg.model.transformer.num_layers)
        assert [lv.layers[0].cross_attn.deform.num_points for lv in model.levels] == list(cfg.model.transformer.num_points)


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
    assert model.nerf is None and _nparams(model, "nerf") == 0
    batch = tiny_batch()
    out = model(batch)
    terms = build_criterion(cfg)(out, batch)
    assert "loss_imp" not in terms and not any(k.startswith(("silog", "bce")) for k in terms)
    assert all(p.implicit == 0 for p in out.proposals)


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
    assert len(out.nerf) == 3 and all(o is not None for o in out.nerf)
    assert all(imp is not None and imp.shape[1:] == lv.grid.shape for imp, lv in zip(out.implicit, out.levels[1:]))


def test_hybrid_queries_are_the_union_of_both_proposals():
    torch.manual_seed(0)
    cfg = tiny_config("model.transformer.threshold=0.5")
    model = build_model(cfg).eval()
    batch = tiny_batch(batch_size=1)
    out = model(batch)
    for i, lv in enumerate(out.levels[1:]):
        coarse = out.levels[i].occupancy_dense() >= 0.5
        explicit = lv.grid.upsample_mask(coarse)
        implicit = out.implicit[i] >= 0.5
        assert torch.equal(lv.queries.to_mask(), explicit | implicit)


def test_no_sparse_conv_switch():
    with_conv = build_model(tiny_config("model.nerf.enabled=false"))
    without = build_model(tiny_config("model.nerf.enabled=false", "model.transformer.sparse_conv=false"))
    assert _nparams(with_conv, "levels.1") > _nparams(without, "levels.1")
    assert all(layer.conv is None for lv in without.levels[1:] for layer in lv.layers)
    assert all(layer.conv is not None for lv in without.levels[:1] for layer in lv.layers)  # V1 keeps its dense conv


def test_no_transformer_switch_builds_a_nerf_only_volume():
    torch.manual_seed(0)
    cfg = tiny_config("model.transformer.enabled=false", "model.nerf.sampler=probabilistic")
    model = build_model(cfg)
    assert model.levels is None and _nparams(model, "levels") == 0
    batch = tiny_batch()
    out = model(batch)
    assert out.levels[:3] == [None, None, None] and out.levels[3] is not None
    terms = build_criterion(cfg)(out, batch)
    assert "ce_4" in terms and "ce_1" not in terms and "loss_imp" in terms
    terms["total"].backward()


@pytest.mark.parametrize("sampler,points", [("occupancy_aware", 16), ("probabilistic", 16), ("hierarchical", 16), ("occupancy_aware", 8)])
def test_sampler_and_points_switches(sampler, points):
    torch.manual_seed(0)
    cfg = tiny_config(f"model.nerf.sampler={sampler}", f"model.nerf.points_per_ray={points}")
    model = build_model(cfg)
    out = model(tiny_batch(batch_size=1))
    o = out.nerf[-1]
    assert o.t.shape[1] == points
    assert (o.gaussian_means is not None) == (sampler == "probabilistic")


def test_field_switch():
    tiny = build_model(tiny_config("model.nerf.field=tiny", "model.nerf.width=16"))
    resnet = build_model(tiny_config("model.nerf.field=resnet", "model.nerf.width=16"))
    assert type(tiny.nerf.fields[0]).__name__ == "TinyField" and type(resnet.nerf.fields[0]).__name__ == "ResnetField"


def test_batch_loss_is_the_mean_of_single_sample_losses():
    """Per-sample averaging: what DDP computes over ranks equals a 1-process batch (same eval-mode outputs)."""
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false", "model.transformer.dropout=0.0", "model.backbone.norm_eval=true",
                      "loss.scal=true")
    model, crit = build_model(cfg).eval(), build_criterion(cfg)
    batch = tiny_batch(batch_size=2, seed=3)
    batch.voxels[1, :, :, 3:5] = 16  # make the samples differ (and their sparse query counts)
    both = crit(model(batch), batch)
    singles = []
    for b in range(2):
        one = tiny_batch(batch_size=2, seed=3)
        one.voxels[1, :, :, 3:5] = 16
        keep = slice(b, b + 1)
        one = type(one)(images=one.images[keep], lidar2img=one.lidar2img[keep], cam2img=one.cam2img[keep],
                        lidar2cam=one.lidar2cam[keep], image_hw=one.image_hw, depth=one.depth[keep],
                        voxels=one.voxels[keep], mask_camera=None, meta=one.meta[keep])
        singles.append(crit(model(one), one)["total"])
    torch.testing.assert_close(both["total"], torch.stack(singles).mean(), rtol=1e-5, atol=1e-6)
