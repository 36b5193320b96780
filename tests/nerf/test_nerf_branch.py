"""NerfBranch: shapes with every sampler, gradients, a toy overfit, proposals vs a slow reference,
and the real nuScenes camera rig."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from hybridocc.geometry import project_points
from hybridocc.model.nerf import NerfBranch, NerfLevelOutput, density_to_occupancy
from hybridocc.model.nerf.ray_samplers import SAMPLERS
from tests.helpers.nerf import (FEAT_HW, GRID, IMAGE_HW, intrinsics, looking_along, small_branch, toy_batch, views_of,
                                wall_branch, wall_depth_error, wall_scene)

from tests.helpers.fixtures import KEYFRAME_PKL



@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """These tests run many tiny ops: one intra-op thread is faster, and far faster on a loaded machine
    (OpenMP threads spin against other processes)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def stable_bce(out: NerfLevelOutput) -> torch.Tensor:
    x = out.bce_sigma * out.voxel_size
    pos = -torch.log(-torch.expm1(-x.clamp_min(1e-6)))
    return (out.bce_target * pos + (1 - out.bce_target) * x).mean()


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_forward_level_shapes(sampler):
    batch = toy_batch()
    branch = small_branch(sampler).train()
    out = branch.forward_level(1, **batch, generator=torch.Generator().manual_seed(0))
    valid = ((batch["depth"] >= 0.5) & (batch["depth"] <= 12.0)).flatten(2).sum(-1).clamp(max=40)
    r = int(valid.sum())
    assert out.num_rays == r
    s = 16
    assert out.depth_pred.shape == out.depth_target.shape == out.ray_batch.shape == out.ray_camera.shape == (r,)
    assert out.t.shape == out.weights.shape == out.sigma.shape == (r, s)
    assert (out.t[:, 1:] >= out.t[:, :-1]).all()
    assert (out.t >= 0.5 - 1e-6).all() and (out.t <= 12.0 + 1e-6).all()
    assert (out.weights.sum(1) <= 1 + 1e-5).all()
    # per camera count and target = the depth map at the ray pixel (u = column + 0.5, v = row + 0.5)
    for bi in range(2):
        for ni in range(2):
            assert int(((out.ray_batch == bi) & (out.ray_camera == ni)).sum()) == int(valid[bi, ni])
    col = (out.ray_pixel[:, 0] - 0.5).long()
    row = (out.ray_pixel[:, 1] - 0.5).long()
    assert torch.equal(batch["depth"][out.ray_batch, out.ray_camera, row, col], out.depth_target)
    q = out.bce_sigma.shape[0]
    assert q > 0 and out.bce_target.shape == out.bce_batch.shape == out.bce_camera.shape == out.bce_voxel.shape == (q,)
    labels = batch["bce_labels"].reshape(2, -1)[out.bce_batch, out.bce_voxel]
    assert torch.equal(out.bce_target, ((labels >= 1) & (labels <= 254)).float())
    assert not (labels == 255).any()
    assert out.voxel_size == pytest.approx(1.0)
    assert ((out.bce_occupancy >= 0) & (out.bce_occupancy <= 1)).all()
    if sampler == "probabilistic":
        assert out.gaussian_means.shape == out.gaussian_stds.shape == (r, 4)
        assert out.gaussian_distance().shape == (r,)
    else:
        assert out.gaussian_means is None and out.gaussian_distance() is None
    occ = branch.propose(1, batch["feats"], batch["views"], GRID)
    assert occ.shape == (2, *GRID.shape) and ((occ >= 0) & (occ <= 1)).all()
    if sampler == "occupancy_aware":  # no guide: a random subset of the candidates, still valid
        out2 = branch.forward_level(1, **dict(batch, guide=None, guide_grid=None, bce_labels=None))
        assert out2.t.shape == (r, s) and out2.bce_sigma.shape == (0,)


def test_bce_voxel_sampling_balance():
    batch = toy_batch(1)
    labels = torch.zeros(2, *GRID.shape, dtype=torch.long)
    labels.view(2, -1)[0, :10] = 3  # batch 0: only 10 occupied voxels
    labels.view(2, -1)[1, :500] = 7
    labels.view(2, -1)[1, 500:600] = 255
    branch = small_branch("uniform", bce_voxels=100)
    vb, vi, target = branch._select_voxels(labels, torch.Generator().manual_seed(0))
    assert int(((vb == 0) & (target == 1)).sum()) == 10 and int(((vb == 0) & (target == 0)).sum()) == 90
    assert int(((vb == 1) & (target == 1)).sum()) == 50 and int(((vb == 1) & (target == 0)).sum()) == 50
    for b in range(2):
        assert vi[vb == b].unique().numel() == 100  # without replacement
    picked = labels.reshape(2, -1)[vb, vi]
    assert torch.equal(target == 1, picked > 0) and not (picked == 255).any()


@pytest.mark.parametrize("sampler,field", [("occupancy_aware", "resnet"), ("probabilistic", "resnet"),
                                           ("hierarchical", "tiny"), ("uniform", "tiny")])
def test_gradients_reach_every_field_parameter(sampler, field):
    batch = toy_batch(2)
    branch = small_branch(sampler, field=field).train()
    for p in branch.parameters():
        # zero-initialised weight matrices (ResNet fc1, Gaussian head output) block the gradient of the
        # layer before them at init: nudge them so every parameter can be checked
        if p.ndim == 2 and not p.any():
            torch.nn.init.normal_(p, std=0.05)
    feats = batch.pop("feats").requires_grad_(True)
    out = branch.forward_level(0, feats, **batch, generator=torch.Generator().manual_seed(0))
    loss = (out.depth_pred - out.depth_target).abs().mean() + stable_bce(out)
    if sampler == "probabilistic":
        loss = loss + out.gaussian_distance().mean()
    loss.backward()
    used = list(branch.fields[0].named_parameters())
    if hasattr(branch.sampler, "heads"):
        used += list(branch.sampler.heads[0].named_parameters())
    for name, p in used:
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in branch.fields[1].parameters())  # level 1's field untouched
    assert feats.grad is not None and feats.grad.abs().sum() > 0  # depth supervision reaches the images


def test_toy_wall_overfit():
    """One camera looking at a fronto-parallel wall at z = 10 m; occupancy-aware sampling guided by
    the wall voxels. 100 Adam steps must cut the rendered-depth error to < 0.3 x the initial one
    (measured: ~5.6 m -> ~0.45 m after 100 steps, ~0.26 m after 200)."""
    torch.manual_seed(0)
    _, args = wall_scene()
    branch = wall_branch()
    opt, g = torch.optim.Adam(branch.parameters(), lr=3e-3), torch.Generator().manual_seed(0)
    initial = wall_depth_error(branch, args)
    for _ in range(100):
        out = branch.forward_level(0, *args, generator=g)
        loss = (out.depth_pred - out.depth_target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = wall_depth_error(branch, args)
    assert initial > 2.0
    assert final < 0.3 * initial, (initial, final)


def reference_propose(branch: NerfBranch, level, feats, cam2img, grid2cam, grid) -> torch.Tensor:
    """Slow: every voxel in every camera with the dense grid_sample lookup, max over cameras."""
    from hybridocc.model.nerf.spherical import SphericalFeatures

    sph = SphericalFeatures.build(feats, cam2img, IMAGE_HW, branch.margin_deg)
    b, n = feats.shape[:2]
    centres = grid.all_centers()
    out = torch.zeros(b, grid.num_voxels)
    for bi in range(b):
        for ni in range(n):
            m = grid2cam[bi, ni]
            p = centres @ m[:3, :3].T + m[:3, 3]
            pts = torch.zeros(b, n, p.shape[0], 3)
            pts[bi, ni] = p
            f, inside = sph.lookup(pts)
            sigma = branch.fields[level](f[bi, ni], branch.pe(p))
            occ = torch.where(inside[bi, ni], density_to_occupancy(sigma, 1.0), torch.zeros(()))
            out[bi] = torch.maximum(out[bi], occ)
    return out.reshape(b, *grid.shape)


def test_propose_matches_reference_and_zero_behind():
    torch.manual_seed(0)
    b, n = 1, 2
    cam2img = torch.stack([intrinsics(80.0, 48.0, 32.0), intrinsics(70.0, 47.0, 33.0)]).unsqueeze(0)
    grid2cam = torch.stack([looking_along(0.0), looking_along(25.0, (0.5, 0.0, 0.0))]).unsqueeze(0)
    feats = torch.randn(b, n, 8, *FEAT_HW)
    branch = small_branch("uniform", field="resnet", proposal_chunk=97).train()
    occ = branch.propose(0, feats, views_of(cam2img, grid2cam), GRID)
    assert not occ.requires_grad
    ref = reference_propose(branch, 0, feats, cam2img, grid2cam, GRID)
    torch.testing.assert_close(occ, ref, atol=1e-5, rtol=1e-5)
    centres = GRID.centers_numpy()
    behind = torch.from_numpy(centres[..., 0] < 0)  # both cameras look towards +x from x <= 0.5
    assert torch.equal(occ[0][behind], torch.zeros(int(behind.sum())))
    # everything inside camera 0's image gets a positive occupancy (softplus > 0)
    l2i = (cam2img @ grid2cam)
    _, _, visible = project_points(torch.from_numpy(centres).float().reshape(1, -1, 3), l2i, IMAGE_HW)
    seen = visible[0].any(0).reshape(GRID.shape)
    assert seen.any() and (occ[0][seen] > 0).all()


def test_errors():
    with pytest.raises(ValueError, match="sampler"):
        NerfBranch(8, sampler="nope")
    with pytest.raises(ValueError, match="field"):
        NerfBranch(8, field="mlp")
    batch = toy_batch()
    branch = small_branch("uniform")
    with pytest.raises(ValueError, match="level_idx"):
        branch.forward_level(5, **batch)
    bad = dict(batch, depth=batch["depth"][..., :10])
    with pytest.raises(ValueError, match="depth"):
        branch.forward_level(0, **bad)
    bad = dict(batch, grid=None)
    with pytest.raises(ValueError, match="grid"):
        branch.forward_level(0, **bad)
    with pytest.raises(ValueError, match="feats"):
        branch.propose(0, batch["feats"][:, :, :4], batch["views"], GRID)
    with pytest.raises(ValueError, match="views must hold"):
        branch.propose(0, batch["feats"][:1], batch["views"], GRID)


def test_real_nuscenes_rig_coverage(fixtures_dir: Path):
    """The real 6-camera rig (mmdet3d demo sample), intrinsics scaled to a 90 x 160 input: every voxel
    of the coarse SurroundOcc grid that projects into some image (project_points, the geometry module's
    rule) gets a proposal > 0, and nothing outside all extended FOVs does."""
    from hybridocc.data.formats.nuscenes_infos import load_infos
    from hybridocc.geometry import NUSCENES_GRID

    rec = load_infos(fixtures_dir / KEYFRAME_PKL)[0]
    scale = 0.1
    k = []
    for c in rec.cameras:
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = torch.from_numpy(c.cam_intrinsic)
        m[:2] *= scale
        k.append(m)
    cam2img = torch.stack(k).float().unsqueeze(0)
    grid2cam = torch.from_numpy(__import__("numpy").stack([c.lidar2cam for c in rec.cameras])).float().unsqueeze(0)
    image_hw = (90, 160)
    grid = NUSCENES_GRID.coarser(8)  # 25 x 25 x 2
    branch = NerfBranch(8, levels=1, field="tiny", width=16, far=60.0, sampler="uniform")
    feats = torch.randn(1, 6, 8, 12, 20)
    occ = branch.propose(0, feats, views_of(cam2img, grid2cam, image_hw), grid)
    centres = grid.all_centers().unsqueeze(0)
    _, _, visible = project_points(centres, cam2img @ grid2cam, image_hw)
    seen = visible[0].any(0).reshape(grid.shape)
    assert seen.float().mean() > 0.9  # the rig covers 360 degrees
    assert (occ[0][seen] > 0).all()
    from hybridocc.model.nerf.spherical import SphericalFeatures

    sph = SphericalFeatures.build(feats, cam2img, image_hw)
    p_cam = torch.einsum("bnij,pj->bnpi", grid2cam[..., :3, :3], centres[0]) + grid2cam[..., None, :3, 3]
    _, inside = sph.to_unit(p_cam)
    covered = inside[0].any(0).reshape(grid.shape)
    assert torch.equal(occ[0] > 0, covered)


def test_shared_sphere_and_low_precision_features():
    batch = toy_batch(3)
    branch = small_branch("occupancy_aware").eval()
    sphere = branch.build_sphere(batch["feats"], batch["views"])
    a = branch.forward_level(0, **batch, generator=torch.Generator().manual_seed(0))
    b = branch.forward_level(0, **batch, generator=torch.Generator().manual_seed(0), sphere=sphere)
    assert torch.equal(a.depth_pred, b.depth_pred) and torch.equal(a.bce_sigma, b.bce_sigma)
    occ = branch.propose(0, batch["feats"], batch["views"], GRID, sphere=sphere)
    assert torch.equal(occ, branch.propose(0, batch["feats"], batch["views"], GRID))
    low = branch.build_sphere(batch["feats"].bfloat16(), batch["views"])
    assert low.maps.dtype == torch.bfloat16  # maps in the features' reduced precision (no autograd here)
    torch.testing.assert_close(low.maps.float(), sphere.maps, atol=0.05, rtol=0.02)
    occ_low = branch.propose(0, batch["feats"].bfloat16(), batch["views"], GRID, sphere=low)
    assert occ_low.dtype == occ.dtype
    torch.testing.assert_close(occ_low, occ, atol=0.05, rtol=0.05)
    with pytest.raises(ValueError, match="sphere"):
        branch.forward_level(0, **dict(batch, feats=batch["feats"][:1], views=batch["views"].select(slice(0, 1)),
                                       depth=batch["depth"][:1], guide=batch["guide"][:1],
                                       bce_labels=batch["bce_labels"][:1]), sphere=sphere)


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_no_lidar_pixels_gives_empty_rays(sampler):
    batch = toy_batch()
    batch["depth"] = torch.zeros_like(batch["depth"])
    out = small_branch(sampler).train().forward_level(0, **batch)
    assert out.num_rays == 0 and out.t.shape == (0, 16) and out.bce_sigma.numel() > 0
    ((out.depth_pred - out.depth_target).abs().sum() + out.bce_sigma.sum()).backward()
