"""Each NeRF-branch switch changes what it should (δ convention, PE space, proposal
calibration, far, sphere U-Net); explicit proposals first under a binding cap."""

from __future__ import annotations

import math

import pytest
import torch

from hybridocc.config import load_config
from hybridocc.geometry import VoxelGrid
from hybridocc.model.build import build_model
from hybridocc.model.hybridocc import union_proposals
from hybridocc.model.nerf import NerfBranch, render_depth
from hybridocc.model.nerf.branch import calibrated_occupancy, check_far_covers_grid
from hybridocc.model.nerf.sphere_unet import SphereUNet
from tests.helpers.nerf import GRID, small_branch, toy_batch


pytestmark = pytest.mark.usefixtures("single_thread")  # tests/nerf/conftest.py


def _forward(branch, seed=0):
    return branch.forward_level(1, **toy_batch(), generator=torch.Generator().manual_seed(seed))


def test_intervals_switch_is_what_forward_level_renders_with():
    outs = {}
    for intervals in ("previous", "next"):
        torch.manual_seed(0)
        branch = small_branch("uniform", intervals=intervals).train()
        o = _forward(branch)
        outs[intervals] = o
        assert branch.intervals == intervals
    a, b = outs["previous"], outs["next"]
    assert torch.equal(a.t, b.t) and torch.allclose(a.sigma, b.sigma)  # same samples, same field
    assert not torch.allclose(a.weights, b.weights)  # only the rendering convention differs
    # previous: the first sample's interval runs from the camera centre, so its weight is not the
    # forward difference's
    d_prev, _ = render_depth(a.sigma.detach(), a.t, intervals="previous")
    d_next, _ = render_depth(a.sigma.detach(), a.t, intervals="next")
    assert not torch.allclose(d_prev, d_next)
    with pytest.raises(ValueError, match="intervals"):
        small_branch("uniform", intervals="middle")


def test_strata_intervals_render_the_guide_empty_strata_as_free_space():
    outs = {}
    for intervals in ("previous", "strata"):
        torch.manual_seed(0)
        branch = small_branch("occupancy_aware", intervals=intervals).train()
        outs[intervals] = _forward(branch)
    a, b = outs["previous"], outs["strata"]
    assert torch.equal(a.t, b.t) and torch.allclose(a.sigma, b.sigma)  # same samples, same field
    # strata: re-draw the sampler's choice and render with its lengths (candidates 48 over [0.5, 12] m)
    batch = toy_batch()
    torch.manual_seed(0)
    branch = small_branch("occupancy_aware", intervals="strata").train()
    captured = {}
    rule = branch.sampler.rule
    original = rule.sample

    def spy(*args, **kw):
        captured["t"], captured["delta"] = original(*args, **kw)
        return captured["t"], captured["delta"]

    rule.sample = spy
    out = branch.forward_level(1, **batch, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out.t, captured["t"])
    width = (12.0 - 0.5) / 48
    assert (captured["delta"] >= width - 1e-6).all()
    # the rendered optical depth of each sample is sigma x delta x (metres per unit z-depth, one per ray)
    w = out.weights.detach().double()
    trans = 1.0 - torch.cat([torch.zeros_like(w[:, :1]), w.cumsum(1)[:, :-1]], 1)
    ok = (trans > 1e-2) & (out.sigma.detach().double() > 1e-3) & (w / trans.clamp_min(1e-12) < 0.99)
    metres = -torch.log1p(-(w / trans.clamp_min(1e-12)).clamp(max=0.99)) / out.sigma.detach().double() / captured["delta"].double()
    per_ray = torch.where(ok, metres, torch.nan)
    assert int(ok.sum()) > 50
    spread = per_ray.nanmean(1, keepdim=True)
    assert torch.allclose(per_ray[ok], spread.expand_as(per_ray)[ok], rtol=1e-3)
    assert float(spread[~spread.isnan()].min()) >= 1.0 - 1e-4  # |direction| >= 1 per unit of z-depth
    assert not torch.allclose(a.weights, b.weights)  # under "strata" the skipped empty strata do not lengthen a sample
    # samplers that skip no strata render with "previous" under "strata"
    for sampler in ("hierarchical", "probabilistic"):
        outs = {}
        for intervals in ("previous", "strata"):
            torch.manual_seed(0)
            outs[intervals] = _forward(small_branch(sampler, intervals=intervals).train())
        assert torch.equal(outs["previous"].t, outs["strata"].t)
        torch.testing.assert_close(outs["previous"].depth_pred, outs["strata"].depth_pred)
        torch.testing.assert_close(outs["previous"].weights, outs["strata"].weights)


def test_config_default_intervals_is_strata_and_the_paper_one_set_away():
    assert load_config("synthetic").model.nerf.intervals == "strata"
    assert build_model(load_config("synthetic")).branch.intervals == "strata"
    paper = load_config("synthetic", overrides=["model.nerf.intervals=previous"])
    assert build_model(paper).branch.intervals == "previous"


def test_pe_space_switch_metric_vs_far():
    metric = build_model(load_config("synthetic"))
    far = build_model(load_config("synthetic", overrides=["model.nerf.pe_space=far"]))
    assert metric.branch.pe.scale == 1.0 and far.branch.pe.scale == pytest.approx(40.0)
    p = torch.tensor([[3.0, -1.0, 17.5]])
    assert torch.allclose(metric.branch.pe(p)[0, :3], p[0])  # raw metres prepended, as SceneRF
    # metric: the highest frequency pi * 32 changes sign within a 0.5 m voxel; /far it barely moves
    q = p + torch.tensor([[0.0, 0.0, 0.25]])
    assert (metric.branch.pe(p) - metric.branch.pe(q)).abs().max() > 1.0
    assert (far.branch.pe(p) - far.branch.pe(q)).abs().max() < 0.7


def test_calibration_shift_and_its_effect_on_proposals():
    batch = toy_batch()
    torch.manual_seed(0)
    branch = small_branch("uniform", calibrate=True).train()
    assert float(branch.prior_shift(1)) == 0.0  # nothing seen yet
    _forward(branch)
    true_f, sampled_f = (float(v) for v in branch.occ_fraction[1])
    labels = batch["bce_labels"]
    occ = ((labels >= 1) & (labels <= 254)).sum().item()
    assert true_f == pytest.approx(occ / (occ + (labels == 0).sum().item()))
    assert 0.3 < sampled_f < 0.7  # the BCE sample is about half occupied
    shift = float(branch.prior_shift(1))  # a 0-d tensor (no host read inside the model)
    assert shift == pytest.approx(math.log(true_f / (1 - true_f)) - math.log(sampled_f / (1 - sampled_f)))
    # the fractions move by EMA, not by replacement
    branch.occ_fraction[1] = torch.tensor([0.1, 0.5])
    _forward(branch, seed=1)
    assert float(branch.occ_fraction[1, 0]) == pytest.approx(0.1 + 0.01 * (true_f - 0.1), abs=1e-6)
    branch.occ_fraction[1] = torch.tensor([0.06, 0.5])  # a ~94 % empty world, a 50/50 BCE sample
    branch.eval()
    on = branch.propose(1, batch["feats"], batch["views"], GRID)
    branch.calibrate = False
    off = branch.propose(1, batch["feats"], batch["views"], GRID)
    seen = off > 0
    expected = torch.sigmoid(torch.logit(off[seen].double(), eps=1e-12) + math.log(0.06 / 0.94))
    torch.testing.assert_close(on[seen].double(), expected, rtol=1e-4, atol=1e-5)
    assert (on[seen] < off[seen]).all() and int((on >= 0.5).sum()) <= int((off >= 0.5).sum())
    assert calibrated_occupancy(torch.tensor([0.0, 1e4]), 0.5, -2.0).tolist() == pytest.approx([0.0, 1.0])


def test_checkpoints_without_calibration_buffers_load():
    branch = small_branch("uniform")
    state = {k: v for k, v in branch.state_dict().items() if k != "occ_fraction"}
    fresh = small_branch("uniform")
    fresh.load_state_dict(state)  # strict: the missing buffer is tolerated and stays unknown
    assert torch.isnan(fresh.occ_fraction).all() and float(fresh.prior_shift(0)) == 0.0
    branch.occ_fraction.fill_(0.25)
    fresh.load_state_dict(branch.state_dict())
    assert torch.equal(fresh.occ_fraction, branch.occ_fraction)
    off = small_branch("uniform", calibrate=False)  # a pre-calibration checkpoint fits it exactly
    assert "occ_fraction" not in off.state_dict() and float(off.prior_shift(0)) == 0.0
    off.load_state_dict(state)


def test_voxels_beyond_far_are_never_proposed():
    batch = toy_batch()
    torch.manual_seed(0)
    branch = small_branch("uniform", calibrate=False, far=4.0).eval()
    occ = branch.propose(1, batch["feats"], batch["views"], GRID)
    centres = GRID.index_to_point(GRID.unflatten(torch.arange(GRID.num_voxels)), torch.float32)  # (V, 3)
    # both toy cameras sit at the origin looking along +x / -x: camera z-depth = |x|
    beyond = (centres[:, 0].abs() > 4.0).reshape(GRID.shape)
    assert (occ[:, beyond] == 0).all() and (occ[:, ~beyond] > 0).any()


def test_far_must_cover_the_grid():
    check_far_covers_grid(40.0, VoxelGrid((-25.6, -25.6, -2.4), (25.6, 25.6, 4.0), (64, 64, 8)))  # synthetic: 36.4 m
    with pytest.raises(ValueError, match=r"model.nerf.far=60 .*70.9 m.*>= 71"):
        check_far_covers_grid(60.0, VoxelGrid((-50.0, -50.0, -5.0), (50.0, 50.0, 3.0), (200, 200, 16)))
    with pytest.raises(ValueError, match="model.nerf.far"):
        build_model(load_config("synthetic", overrides=["model.nerf.far=30"]))


def test_sphere_unet_starts_as_identity_and_fills_the_margins():
    batch = toy_batch()
    torch.manual_seed(0)
    plain = small_branch("uniform")
    with_net = small_branch("uniform", sphere_unet=True)
    assert plain.sphere_nets is None and len(with_net.sphere_nets) == 2
    a = plain.build_sphere(batch["feats"], batch["views"], 1)
    b = with_net.build_sphere(batch["feats"], batch["views"], 1)
    torch.testing.assert_close(a.maps, b.maps)  # zero-initialised output: the plain maps
    margin = a.maps[:, :, -1] == 0  # validity 0: beyond the image
    assert margin.any() and (a.maps[:, :, :-1].permute(0, 1, 3, 4, 2)[margin] == 0).all()
    torch.nn.init.normal_(with_net.sphere_nets[1].out.weight, std=0.1)
    c = with_net.build_sphere(batch["feats"], batch["views"], 1)
    assert (c.maps[:, :, :-1].permute(0, 1, 3, 4, 2)[margin].abs().sum(-1) > 0).float().mean() > 0.9
    torch.testing.assert_close(c.maps[:, :, -1], a.maps[:, :, -1])  # validity untouched
    # the U-Net is trained through the branch's losses
    with_net.train()
    o = _forward(with_net)
    (o.depth_pred.sum() + o.bce_sigma.sum()).backward()
    assert with_net.sphere_nets[1].out.weight.grad.abs().sum() > 0
    assert with_net.sphere_nets[0].out.weight.grad is None  # level 0's net is not used at level 1
    with pytest.raises(ValueError, match="SphereUNet"):
        SphereUNet(8)(torch.zeros(1, 8, 4, 4))


def _reference_unet(net: SphereUNet, maps: torch.Tensor) -> torch.Tensor:
    """The U-Net written out in NCHW (contiguous weights and maps), whatever layout ``net`` runs in."""
    import copy

    ref = copy.deepcopy(net).to(memory_format=torch.contiguous_format)
    m = maps.contiguous()
    e0 = ref.enc(m)
    e1 = ref.down1(e0)
    e2 = ref.down2(e1)
    u1 = ref.up1(torch.cat([torch.nn.functional.interpolate(e2, size=e1.shape[-2:], mode="bilinear"), e1], 1))
    u0 = ref.up0(torch.cat([torch.nn.functional.interpolate(u1, size=e0.shape[-2:], mode="bilinear"), e0], 1))
    out = ref.out(u0)
    if net.stride == 2:  # the U-Net ran on half-resolution maps: its output back to the maps' size
        out = torch.nn.functional.interpolate(out, size=m.shape[-2:], mode="bilinear")
    return torch.cat([m[:, :-1] + out, m[:, -1:]], dim=1)


def test_sphere_unet_stride_2_runs_at_half_resolution():
    """sphere_unet_stride=2 runs the U-Net on (Hs/2, Ws/2) (its first conv strided) and adds its
    upsampled output to the full-resolution maps; same parameters as stride 1, identity at initialisation,
    equal to its NCHW reference, also in place; odd map sizes included."""
    torch.manual_seed(0)
    full, half = SphereUNet(8, 8, 1), SphereUNet(8, 8, 2)
    assert [p.shape for p in full.parameters()] == [p.shape for p in half.parameters()]
    maps = torch.randn(3, 9, 13, 22)
    assert torch.equal(half(maps), maps.contiguous(memory_format=torch.channels_last))  # zero-initialised output
    half.load_state_dict(full.state_dict())
    torch.nn.init.normal_(half.out.weight, std=0.1)
    sizes = []
    hook = half.enc.register_forward_hook(lambda mod, args, out: sizes.append(tuple(out.shape[-2:])))
    out = half(maps)
    hook.remove()
    assert sizes == [(7, 11)] and out.shape == maps.shape  # ceil(13 / 2), ceil(22 / 2)
    torch.testing.assert_close(out, _reference_unet(half, maps), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out[:, -1], maps[:, -1])  # validity untouched
    full.load_state_dict(half.state_dict())
    assert not torch.allclose(out, full(maps), atol=1e-3)  # the same weights at stride 1: another function
    with torch.no_grad():
        mine = maps.clone(memory_format=torch.channels_last)
        torch.testing.assert_close(half(mine, inplace=True), out, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="stride must be 1 or 2"):
        SphereUNet(8, 8, 3)
    branch = small_branch("uniform", sphere_unet=True, sphere_unet_stride=2)
    assert all(net.stride == 2 for net in branch.sphere_nets)
    assert all(net.stride == 1 for net in small_branch("uniform", sphere_unet=True).sphere_nets)


def test_sphere_maps_are_channels_last_and_the_unet_can_add_in_place():
    """SphericalFeatures.build stores the maps channels-last (their table is a view, no copy);
    the U-Net runs channels-last, equals its NCHW reference, and without autograd adds into the maps."""
    batch = toy_batch()
    torch.manual_seed(0)
    branch = small_branch("uniform", sphere_unet=True)
    net = branch.sphere_nets[1]
    torch.nn.init.normal_(net.out.weight, std=0.1)
    assert net.out.weight.is_contiguous(memory_format=torch.channels_last)
    plain = small_branch("uniform").build_sphere(batch["feats"], batch["views"], 1)
    b, n, cc, hs, ws = plain.maps.shape
    assert plain.maps.permute(0, 1, 3, 4, 2).is_contiguous()  # channels innermost
    assert plain.table.data_ptr() == plain.maps.data_ptr()  # a view, not a copy
    flat = plain.maps.reshape(b * n, cc, hs, ws)
    expected = _reference_unet(net, flat)
    out = net(flat)  # autograd path: a new tensor, the input untouched
    assert out.is_contiguous(memory_format=torch.channels_last) and out.data_ptr() != flat.data_ptr()
    # the layouts pick different convolution kernels: equal up to float rounding
    torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-4)
    assert torch.equal(net(flat.contiguous()), out)  # NCHW maps are accepted (and taken channels-last)
    with torch.no_grad():
        mine = flat.clone(memory_format=torch.channels_last)
        same = net(mine, inplace=True)
        assert same.data_ptr() == mine.data_ptr()
        torch.testing.assert_close(same, out.detach(), rtol=1e-4, atol=1e-5)  # one map at a time: rounding only
        with pytest.raises(ValueError, match="channels-last"):
            net(flat.contiguous(), inplace=True)
    with pytest.raises(ValueError, match="autograd"):
        net(flat.clone(memory_format=torch.channels_last), inplace=True)
    # the branch: the same maps with and without autograd (batched vs one camera at a time, in place)
    feats = batch["feats"].clone().requires_grad_()
    with_grad = branch.build_sphere(feats, batch["views"], 1)
    assert with_grad.maps.requires_grad
    with torch.no_grad():
        without = branch.build_sphere(feats, batch["views"], 1)
        plain_without = small_branch("uniform").build_sphere(feats, batch["views"], 1)
    plain_with = small_branch("uniform").build_sphere(feats, batch["views"], 1)
    # grid_sample with autograd, its bilinear taps as one embedding_bag without: float rounding only
    assert plain_with.maps.requires_grad
    torch.testing.assert_close(plain_with.maps.detach(), plain_without.maps, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(with_grad.maps.detach(), without.maps, rtol=1e-4, atol=1e-5)
    assert without.table.data_ptr() == without.maps.data_ptr()
    assert with_grad.maps.permute(0, 1, 3, 4, 2).is_contiguous()


def test_binding_cap_keeps_explicit_voxels_first():
    explicit = torch.zeros(1, 4, 1, 1, dtype=torch.bool)
    explicit[0, :2] = True
    implicit = torch.zeros_like(explicit)
    implicit[0, 2:] = True
    score = torch.tensor([0.5, 0.6, 0.99, 0.98]).reshape(1, 4, 1, 1)  # NeRF is more confident
    kept = union_proposals(explicit, implicit, score, cap=2, explicit_first=True)
    assert torch.equal(kept, explicit)
    one_ranking = union_proposals(explicit, implicit, score, cap=2, explicit_first=False)
    assert torch.equal(one_ranking, implicit)  # one ranking: the implicit voxels push the explicit ones out
    kept3 = union_proposals(explicit, implicit, score, cap=3, explicit_first=True)
    assert kept3.reshape(-1).tolist() == [True, True, True, False]  # then implicit-only by score
    assert torch.equal(union_proposals(explicit, implicit, score, cap=0), explicit | implicit)
