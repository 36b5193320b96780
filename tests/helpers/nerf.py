"""The NeRF tests' toy setting: a 16 x 16 x 4 grid seen by 2 cameras looking opposite ways, a random batch
of branch inputs on it and a small ``NerfBranch``."""

from __future__ import annotations

import math

import torch

from hybridocc.geometry import CameraViews, VoxelGrid
from hybridocc.model.nerf import NerfBranch

IMAGE_HW = (64, 96)
FEAT_HW = (16, 24)
GRID = VoxelGrid((-8.0, -8.0, -2.0), (8.0, 8.0, 2.0), (16, 16, 4))


def intrinsics(fx: float, cx: float, cy: float) -> torch.Tensor:
    k = torch.eye(4)
    k[0, 0] = k[1, 1] = fx
    k[0, 2], k[1, 2] = cx, cy
    return k


def looking_along(yaw_deg: float, origin=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """grid2cam of a camera at ``origin`` (grid frame, z up) looking horizontally at azimuth yaw."""
    a = math.radians(yaw_deg)
    fwd = torch.tensor([math.cos(a), math.sin(a), 0.0])
    right = torch.tensor([math.sin(a), -math.cos(a), 0.0])
    down = torch.tensor([0.0, 0.0, -1.0])
    r = torch.stack([right, down, fwd])  # rows: camera axes in the grid frame
    m = torch.eye(4)
    m[:3, :3] = r
    m[:3, 3] = -r @ torch.tensor(origin)
    return m


def toy_batch(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    b, n = 2, 2
    cam2img = torch.stack([intrinsics(80.0, 48.0, 32.0), intrinsics(70.0, 47.0, 33.0)]).expand(b, n, 4, 4).clone()
    grid2cam = torch.stack([looking_along(0.0), looking_along(180.0)]).expand(b, n, 4, 4).clone()
    feats = torch.randn(b, n, 8, *FEAT_HW, generator=g)
    depth = torch.rand(b, n, *IMAGE_HW, generator=g) * 7 + 1
    depth = depth * (torch.rand(b, n, *IMAGE_HW, generator=g) < 0.1)
    guide_grid = GRID.coarser(2)
    guide = torch.rand(b, *guide_grid.shape, generator=g) < 0.3
    labels = torch.randint(0, 6, (b, *GRID.shape), generator=g)
    labels[torch.rand(b, *GRID.shape, generator=g) < 0.5] = 0
    labels[torch.rand(b, *GRID.shape, generator=g) < 0.1] = 255
    return dict(feats=feats, views=views_of(cam2img, grid2cam), depth=depth,
                guide=guide, guide_grid=guide_grid, grid=GRID, bce_labels=labels)


def views_of(cam2img, grid2cam, image_hw=IMAGE_HW) -> CameraViews:
    return CameraViews(cam2img @ grid2cam, grid2cam, cam2img, image_hw)


def small_branch(sampler: str, field: str = "tiny", **kw) -> NerfBranch:
    args = dict(levels=2, field=field, width=16, num_blocks=2, sampler=sampler, points_per_ray=16,
                num_candidates=48, rays_per_camera=40, near=0.5, far=12.0, bce_voxels=64)
    args.update(kw)
    return NerfBranch(8, **args)


def wall_scene():
    """One camera looking along +x at a fronto-parallel wall at x = 10 m, LiDAR on every third pixel, constant
    features, the wall's voxels as the occupancy guide -> (grid, forward_level's positional args after the
    level: feats, views, depth, guide, guide_grid, grid)."""
    grid = VoxelGrid((0.0, -8.0, -4.0), (16.0, 8.0, 4.0), (16, 16, 8))
    guide = torch.zeros(1, *grid.shape, dtype=torch.bool)
    guide[0, 9:11] = True  # voxels with x in [9, 11): the wall at x = 10 m
    depth = torch.zeros(1, 1, *IMAGE_HW)
    depth[..., ::3, ::3] = 10.0
    feats = torch.ones(1, 1, 8, *FEAT_HW)
    views = views_of(intrinsics(80.0, 48.0, 32.0).view(1, 1, 4, 4), looking_along(0.0).view(1, 1, 4, 4))
    return grid, (feats, views, depth, guide, grid, grid)


def wall_depth_error(branch: NerfBranch, args) -> float:
    """Mean |rendered - LiDAR| depth of ``branch`` on ``wall_scene``'s args (eval mode, a fixed ray draw)."""
    was = branch.training
    branch.eval()
    with torch.no_grad():
        o = branch.forward_level(0, *args, generator=torch.Generator().manual_seed(1))
    branch.train(was)
    return float((o.depth_pred - o.depth_target).abs().mean())


def wall_branch(**kw) -> NerfBranch:
    """The branch the wall tests train: one level, ResnetFC field, occupancy-aware 32 of 128 samples."""
    args = dict(levels=1, field="resnet", width=32, num_blocks=2, sampler="occupancy_aware", points_per_ray=32,
                num_candidates=128, rays_per_camera=32, near=1.0, far=20.0)
    args.update(kw)
    return NerfBranch(8, **args)
