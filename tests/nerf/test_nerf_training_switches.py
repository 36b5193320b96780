"""The NeRF branch's training switches change what they should: BCE targets from the finest labels
(bce_target), the field's output initialisation (field_init) and the gradient it sends into the encoder,
LiDAR hits outside the grid (depth_outside), the precision-controlled and the fixed implicit threshold
(proposal_precision, proposal_threshold) and the levels the branch serves (levels)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from hybridocc.geometry import VoxelGrid
from hybridocc.losses import label_pyramid
from hybridocc.model.build import build_criterion, build_model
from hybridocc.model.diagnostics import branch_gradient_ratio
from hybridocc.model.nerf.branch import (
    PROPOSAL_BINS,
    implicit_only_stats,
    inside_grid,
    occupied_fraction,
    precision_threshold,
)
from hybridocc.model.nerf.loss import NerfLoss
from hybridocc.model.outputs import LevelTargets
from tests.helpers.nerf import GRID, small_branch, toy_batch
from tests.helpers.tiny import tiny_batch, tiny_config

pytestmark = pytest.mark.usefixtures("single_thread")  # tests/nerf/conftest.py


def _fraction_numpy(fine: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Occupied / labelled children of every coarse voxel, by explicit loops."""
    b, x, y, z = fine.shape
    shape = (b, x // factor, y // factor, z // factor)
    frac, known = np.zeros(shape, np.float64), np.zeros(shape, bool)
    for idx in np.ndindex(*shape):
        bi, i, j, k = idx
        block = fine[bi, i * factor:(i + 1) * factor, j * factor:(j + 1) * factor, k * factor:(k + 1) * factor]
        lab = block[block != 255]
        known[idx] = lab.size > 0
        frac[idx] = ((lab >= 1) & (lab <= 254)).sum() / max(lab.size, 1)
    return frac, known


@pytest.mark.parametrize("factor", [1, 2, 4])
def test_occupied_fraction_counts_the_finest_children(factor):
    g = torch.Generator().manual_seed(factor)
    fine = torch.randint(0, 5, (2, 8, 8, 4), generator=g)
    fine[torch.rand(fine.shape, generator=g) < 0.5] = 0
    fine[torch.rand(fine.shape, generator=g) < 0.2] = 255
    fine[0, :factor, :factor, :factor] = 255  # a coarse voxel with no labelled child
    grid = VoxelGrid((0.0, 0.0, 0.0), (8.0, 8.0, 4.0), (8 // factor, 8 // factor, 4 // factor))
    frac, known = occupied_fraction(fine, grid)
    want_f, want_k = _fraction_numpy(fine.numpy(), factor)
    assert np.array_equal(known.numpy(), want_k)
    assert np.allclose(frac.numpy(), want_f, atol=1e-6)
    assert not known[0, 0, 0, 0] and frac[0, 0, 0, 0] == 0
    with pytest.raises(ValueError, match="integer multiple"):
        occupied_fraction(fine[:, :6], grid)


def test_bce_target_fraction_uses_the_finest_labels_and_any_the_level_label():
    batch = toy_batch()
    fine = batch["bce_labels"]  # (2, 16, 16, 4) on GRID
    coarse_grid = GRID.coarser(2)
    coarse = label_pyramid(fine, 2)[0]  # the any-child level labels (B, 8, 8, 2)
    kw = dict(batch, grid=coarse_grid, bce_labels=coarse, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    any_branch = small_branch("uniform").train()
    out_any = any_branch.forward_level(0, **kw)
    assert set(out_any.bce_target.unique().tolist()) <= {0.0, 1.0}
    torch.manual_seed(0)
    frac_branch = small_branch("uniform", bce_target="fraction").train()
    kw["generator"] = torch.Generator().manual_seed(0)
    out_frac = frac_branch.forward_level(0, **kw, fine_labels=fine)
    assert torch.equal(out_any.bce_voxel, out_frac.bce_voxel)  # the same voxels are drawn
    frac, _ = occupied_fraction(fine, coarse_grid)
    want = frac.reshape(2, -1)[out_frac.bce_batch, out_frac.bce_voxel]
    assert torch.allclose(out_frac.bce_target, want)
    occupied = out_any.bce_target == 1
    assert (out_frac.bce_target[occupied] > 0).all()  # any child occupied -> a fraction > 0 ...
    assert (out_frac.bce_target[occupied] < 1).any()  # ... and often below 1 at a coarse level
    assert (out_frac.bce_target[~occupied] == 0).all()
    with pytest.raises(ValueError, match="fine_labels"):
        frac_branch.forward_level(0, **{**kw, "generator": None})
    with pytest.raises(ValueError, match="bce_target"):
        small_branch("uniform", bce_target="coarse")


def test_field_init_small_starts_near_the_constant_density():
    torch.manual_seed(0)
    kaiming = small_branch("uniform")
    torch.manual_seed(0)
    small = small_branch("uniform", field_init="small")
    wk, ws = kaiming.fields[0].output_layer().weight, small.fields[0].output_layer().weight
    assert torch.allclose(ws, wk * 1e-2)  # the same draw, scaled
    feats, enc = torch.randn(500, 9), torch.randn(500, kaiming.pe.out_dim) * 5
    sk, ss = kaiming.fields[0](feats, enc), small.fields[0](feats, enc)
    assert sk.std() > 20 * ss.std()
    assert torch.allclose(ss, torch.nn.functional.softplus(torch.tensor(-1.0)), atol=0.05)
    torch.manual_seed(0)
    half = small_branch("uniform", field_init="half")
    assert torch.allclose(half.fields[0].output_layer().weight, wk * 0.5)
    with pytest.raises(ValueError, match="field_init"):
        small_branch("uniform", field_init="zero")


@functools.lru_cache(maxsize=None)
def _init_ratios(override: str) -> tuple[float, ...]:
    """branch_gradient_ratio at initialisation of the tiny CE-only model with ``override``, seeds 0-2 (each
    seeds its own init and batch; cached, so the Kaiming reference is measured once for both cases below)."""
    ratios = []
    for seed in range(3):
        torch.manual_seed(seed)
        cfg = tiny_config(override)
        model, crit = build_model(cfg), build_criterion(cfg)
        ratios.append(branch_gradient_ratio(model, crit, tiny_batch(seed=seed))["ratio"])
    return tuple(ratios)


@pytest.mark.parametrize("bounded", ["model.nerf.field_init=small", "model.nerf.grad_warmup=50"])
def test_bounded_inits_keep_the_encoder_gradient_ratio_at_init_bounded(bounded):
    """‖β ∇L_imp‖ / ‖∇L_exp‖ on the image encoder at initialisation (the tiny CE-only model), 3 seeds: at most 2
    with a small output layer or the encoder-gradient warm-up; the paper's Kaiming field is checked to exceed
    them 5x on every seed, so the measurement can tell the two apart."""
    ratios = {"bounded": _init_ratios(bounded), "kaiming": _init_ratios("model.nerf.field_init=kaiming")}
    assert max(ratios["bounded"]) <= 2.0, ratios
    assert all(k > 5 * b for k, b in zip(ratios["kaiming"], ratios["bounded"])), ratios
    assert max(ratios["kaiming"]) > 2.0, ratios


def test_depth_outside_drop_masks_rays_whose_hit_leaves_the_grid():
    batch = toy_batch()
    batch["depth"] = batch["depth"] * 1.6  # up to 12.8 m: part of the hits lie beyond the 8 m grid
    outs = {}
    for mode in ("keep", "drop"):
        torch.manual_seed(0)
        branch = small_branch("uniform", depth_outside=mode).train()
        outs[mode] = branch.forward_level(1, **batch, generator=torch.Generator().manual_seed(0))
    keep, drop = outs["keep"], outs["drop"]
    assert torch.equal(keep.depth_inside, drop.depth_inside)
    assert keep.depth_mask is None and torch.equal(drop.depth_mask, drop.depth_inside)
    inside = drop.depth_inside
    assert 0 < int(inside.sum()) < inside.numel()
    # the inside test: the hit's grid-frame point (camera centre at the grid origin, looking along +-x)
    views = batch["views"]
    pix, z = drop.ray_pixel, drop.depth_target
    kinv = torch.linalg.inv(views.cam2img[drop.ray_batch, drop.ray_camera][:, :3, :3])
    p_cam = (kinv @ torch.cat([pix, torch.ones_like(pix[:, :1])], 1).unsqueeze(-1))[..., 0] * z.unsqueeze(1)
    cam2grid = torch.linalg.inv(views.grid2cam[drop.ray_batch, drop.ray_camera])
    p_grid = (cam2grid[:, :3, :3] @ p_cam.unsqueeze(-1))[..., 0] + cam2grid[:, :3, 3]
    assert torch.equal(inside, inside_grid(p_grid, GRID))
    # the depth loss of "drop" is the loss over the inside rays alone
    loss = NerfLoss(bce_weight=0.0)
    dropped = loss(drop, 2).value
    alone = loss(_with(drop, torch.where(inside, drop.depth_target, 0.0)), 2).value
    assert torch.allclose(dropped, alone)
    assert not torch.allclose(loss(keep, 2).value, dropped)


def _with(out, target):
    from dataclasses import replace

    return replace(out, depth_target=target, depth_mask=None)


def test_precision_threshold_is_the_lowest_edge_reaching_the_precision():
    k = PROPOSAL_BINS
    hist = torch.zeros(k, 2)
    hist[4] = torch.tensor([100.0, 10.0])  # 0.20-0.25: 10 % occupied
    hist[10] = torch.tensor([50.0, 30.0])  # 0.50-0.55: 60 %
    hist[16] = torch.tensor([20.0, 18.0])  # 0.80-0.85: 90 %
    # precision of "score >= edge": edges 0.25..0.50 -> 48/70 = 0.686; up to 0.20 -> 58/170 = 0.34
    assert float(precision_threshold(hist, 0.6, 0.5)) == pytest.approx(5 / k)
    assert float(precision_threshold(hist, 0.3, 0.5)) == pytest.approx(1 / k)  # never 0: unevaluated voxels
    assert float(precision_threshold(hist, 0.7, 0.5)) == pytest.approx(11 / k)
    assert float(precision_threshold(hist, 0.95, 0.5)) > 1.0  # nothing reaches it: no proposals
    assert float(precision_threshold(torch.zeros(k, 2), 0.6, 0.5)) == 0.5  # no counts yet: θ


def test_proposal_precision_tracks_counts_and_the_model_thresholds_with_them():
    torch.manual_seed(0)
    # θ = 0.99: a fresh V_{l-1} (every voxel ~0.94 occupied) proposes no explicit voxel, so the field's
    # proposals are all implicit-only
    # (a Kaiming field: its random occupancies spread over [0, 1], so the thresholds select different sets)
    cfg = tiny_config("model.nerf.proposal_precision=0.9", "model.transformer.threshold=0.99",
                      "model.nerf.field_init=kaiming")
    model = build_model(cfg).train()
    assert model.branch.proposal_counts.shape == (3, PROPOSAL_BINS, 2)
    out = model(tiny_batch())
    counts = model.branch.proposal_counts
    assert counts.sum() > 0  # the implicit-only candidates of the step were counted
    for l in model.branch.level_ids:
        lv = out.levels[l]
        assert lv.branch_loss is not None and {"imp_n", "imp_tp"} <= set(lv.branch_loss.terms)
    # an O_imp from the calibrated threshold: force the counts to say "from 0.1 on it is precise enough"
    with torch.no_grad():
        model.branch.proposal_counts.zero_()
        model.branch.proposal_counts[:, :2] = torch.tensor([100.0, 1.0])
        model.branch.proposal_counts[:, 2:] = torch.tensor([10.0, 10.0])
    model.eval()
    with torch.no_grad():
        out = model(tiny_batch())
    for l in model.branch.level_ids:
        lv = out.levels[l]
        assert torch.equal(lv.implicit_mask, lv.implicit >= 0.1)
        assert int(lv.implicit_mask.sum()) > int((lv.implicit >= 0.5).sum())  # not θ's set
    # without the switch: θ and no buffer
    plain = build_model(tiny_config())
    assert plain.branch.proposal_counts is None and plain.branch.proposal_threshold(0) is None


def test_proposal_threshold_sets_o_imp_at_every_branch_level_in_training_and_eval():
    torch.manual_seed(0)
    # a Kaiming field: its random occupancies spread over [0, 1], so 0.3 and θ = 0.5 select different sets;
    # proposals=paper: the field at every voxel (fast leaves out O_exp and the children of empty coarse voxels)
    cfg = tiny_config("model.nerf.proposal_threshold=0.3", "model.nerf.field_init=kaiming",
                      "model.nerf.proposals=paper")
    model = build_model(cfg)
    assert model.branch.proposal_counts is None
    for training in (True, False):
        model.train(training)
        with torch.set_grad_enabled(training):
            out = model(tiny_batch())
        for l in model.branch.level_ids:
            lv = out.levels[l]
            assert torch.equal(lv.implicit_mask, lv.implicit >= 0.3)
            assert int(lv.implicit_mask.sum()) > int((lv.implicit >= 0.5).sum())  # not θ's set
            if training:  # the training proposals' stats count with the same threshold
                assert float(lv.branch_loss.terms["imp_n"]) == float(((lv.implicit >= 0.3) & ~lv.explicit).sum())
            # O_exp still comes from θ on the coarser level's prediction
            coarse = out.levels[l - 1].prediction.occupancy_dense() >= 0.5
            assert int(lv.explicit.sum()) == 8 * int(coarse.sum())
    with pytest.raises(ValueError, match="proposal_threshold=0.3 and proposal_precision=0.9"):
        build_model(tiny_config("model.nerf.proposal_threshold=0.3", "model.nerf.proposal_precision=0.9"))
    with pytest.raises(ValueError, match="proposal_threshold"):
        tiny_config("model.nerf.proposal_threshold=1.5")


def test_implicit_only_stats_counts_by_hand():
    occ = torch.tensor([[[[0.9]], [[0.6]], [[0.2]], [[0.7]]]])  # (1, 4, 1, 1)
    explicit = torch.tensor([[[[True]], [[False]], [[False]], [[False]]]])
    labels = torch.tensor([[[[3]], [[0]], [[5]], [[4]]]])
    s = implicit_only_stats(occ, explicit, labels, 0.5)
    assert float(s["imp_n"]) == 2 and float(s["imp_tp"]) == 1  # voxels 1 (empty) and 3 (occupied)


def test_levels_switch_leaves_a_level_without_the_branch():
    torch.manual_seed(0)
    model = build_model(tiny_config("model.nerf.levels=[3, 4]")).train()
    assert model.branch.level_ids == (2, 3) and len(model.branch.fields) == 2
    out = model(tiny_batch())
    assert out.levels[1].implicit is None and out.levels[1].branch_loss is None
    assert all(out.levels[l].branch_loss is not None for l in (2, 3))
    for bad in ("[4, 3]", "[3, 3]"):
        with pytest.raises(ValueError, match="model.nerf.levels"):
            build_model(tiny_config(f"model.nerf.levels={bad}"))
    with pytest.raises(ValueError, match="no-Transformer"):
        build_model(tiny_config("model.nerf.levels=[4]", "model.transformer.enabled=false"))


def test_grad_warmup_scales_only_the_gradient_into_the_features():
    """t-th training forward of grad_warmup=N: the features get (t - 1) / N of L_imp's gradient (0 at the
    first), the field's parameters all of it; the forward values are those without the warm-up."""
    batch = toy_batch()
    level = 1
    grads = {}
    for warmup in (0, 4):
        torch.manual_seed(0)
        branch = small_branch("uniform", grad_warmup=warmup, level_ids=(0, 1)).train()
        for t in range(1, 4):
            feats = batch["feats"].clone().requires_grad_(True)
            targets = LevelTargets(batch["bce_labels"], batch["depth"])
            branch(0, batch["feats"], batch["views"], GRID, None, targets)  # a forward starts at its first level
            out = branch(level, feats, batch["views"], GRID, None, targets)
            branch.zero_grad()
            out.loss.value.backward()
            grads[(warmup, t)] = (feats.grad.clone(), branch.fields[1].output_layer().weight.grad.clone(),
                                  out.loss.value.detach())
    for t in range(1, 4):
        (f0, w0, l0), (f4, w4, l4) = grads[(0, t)], grads[(4, t)]
        assert torch.equal(l0, l4) and torch.allclose(w0, w4)  # same forward, same field gradient
        assert torch.allclose(f4, f0 * (t - 1) / 4, atol=1e-7)
    assert grads[(4, 1)][0].abs().max() == 0 and grads[(0, 1)][0].abs().max() > 0
    assert small_branch("uniform", grad_warmup=4).steps_seen is not None
    assert small_branch("uniform").steps_seen is None
    with pytest.raises(ValueError, match="grad_warmup"):
        small_branch("uniform", grad_warmup=-1)


@pytest.mark.parametrize("paper", [True, False])
def test_measuring_everywhere_evaluates_the_field_once_where_the_proposal_already_does(paper, monkeypatch):
    """With the paper's proposals (model.nerf.proposals=paper) the eval-time measurement is the proposal itself
    (one ``propose`` per level); with fast it is a second, everywhere evaluation that includes the first's voxels."""
    extra = ("model.nerf.proposals=paper",) if paper else ()
    torch.manual_seed(0)
    model = build_model(tiny_config("model.nerf.field_init=kaiming", *extra)).eval()
    calls = []
    original = type(model.branch).propose

    def counting(self, *args, **kwargs):
        calls.append(kwargs.get("everywhere", False))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(type(model.branch), "propose", counting)
    model.branch.measure_everywhere = True
    with torch.no_grad():
        out = model(tiny_batch())
    assert calls == ([False] * 3 if paper else [False, True] * 3)
    for l in model.branch.level_ids:
        lv = out.levels[l]
        assert lv.implicit_measured is not None
        if paper:
            assert torch.equal(lv.implicit_measured, lv.implicit_mask)
        else:
            assert (lv.implicit_measured | ~lv.implicit_mask).all()  # O_imp at candidates ⊂ O_imp everywhere
