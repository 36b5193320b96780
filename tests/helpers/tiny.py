"""Tiny hand-made inputs for model tests: 2 cameras (front / back) around a small grid."""

from __future__ import annotations

import numpy as np
import torch

from hybridocc.config import load_config
from hybridocc.data.batch import OccBatch, SampleMeta
from hybridocc.geometry import CameraViews
from hybridocc.losses import label_pyramid

# LiDAR frame x right, y forward, z up -> camera x right, y down, z forward.
FRONT = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
BACK = np.array([[-1, 0, 0, 0], [0, 0, -1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)

TINY_OVERRIDES = [
    "data.cameras=[CAM_FRONT, CAM_BACK]",
    "data.grid.lo=[-12.8, -12.8, -2.0]", "data.grid.hi=[12.8, 12.8, 4.4]", "data.grid.shape=[32, 32, 8]",
    "model.backbone.fpn_channels=16", "model.transformer.embed_dims=[16, 16, 16, 16]",
    "model.transformer.num_layers=[1, 1, 1, 1]", "model.transformer.num_points=[2, 2, 2, 2]",
    "model.transformer.num_heads=2", "model.nerf.width=16", "model.nerf.rays_per_camera=16",
    "model.nerf.num_candidates=16", "model.nerf.points_per_ray=8", "model.nerf.bce_voxels=64",
    "model.nerf.far=20.0",
]


def tiny_config(*extra: str, preset: str = "synthetic"):
    return load_config(preset, overrides=[*TINY_OVERRIDES, *extra])


def tiny_batch(batch_size: int = 2, hw=(64, 96), grid_shape=(32, 32, 8), num_classes: int = 17, seed: int = 0) -> OccBatch:
    g = torch.Generator().manual_seed(seed)
    h, w = hw
    k = np.eye(4)
    k[0, 0] = k[1, 1] = 40.0
    k[0, 2], k[1, 2] = w / 2, h / 2
    l2c = torch.tensor(np.stack([FRONT, BACK]), dtype=torch.float32)
    c2i = torch.tensor(np.stack([k, k]), dtype=torch.float32)
    l2i = c2i @ l2c
    depth = torch.zeros(batch_size, 2, h, w)
    rows = torch.randint(0, h, (batch_size, 2, 200), generator=g)
    cols = torch.randint(0, w, (batch_size, 2, 200), generator=g)
    vals = torch.rand(batch_size, 2, 200, generator=g) * 15 + 2
    for b in range(batch_size):
        for n in range(2):
            depth[b, n, rows[b, n], cols[b, n]] = vals[b, n]
    voxels = torch.zeros(batch_size, *grid_shape, dtype=torch.long)
    voxels[:, :, :, 0] = 11  # a road layer
    voxels[:, 10:14, 20:24, 1:3] = 4  # a car
    voxels[:, 0, 0, :] = 255
    views = CameraViews(grid2img=l2i.expand(batch_size, -1, -1, -1).clone(),
                        grid2cam=l2c.expand(batch_size, -1, -1, -1).clone(),
                        cam2img=c2i.expand(batch_size, -1, -1, -1).clone(), image_hw=(h, w))
    return OccBatch(
        images=torch.randn(batch_size, 2, 3, h, w, generator=g), views=views,
        depth=depth, voxels=voxels, labels=label_pyramid(voxels), mask_camera=None,
        meta=[SampleMeta(token=f"tiny{b}") for b in range(batch_size)],
    )


def assert_packed_equals_padded(sca, query, qbatch, value, shapes, batch_size: int, plan):
    """SpatialCrossAttention ``sca`` on ``plan`` in its packed and its padded form: the same values and the same
    gradients to ``query`` and ``value`` (float64, to 1e-12) -> the padded form's output."""
    results = []
    for packed in (True, False):
        sca.packed = packed
        out = sca(query, qbatch, None, None, value, shapes, batch_size, plan=plan)
        weight = torch.linspace(-1, 1, out.shape[1], dtype=out.dtype)
        results.append((out, *torch.autograd.grad((out * weight).sum(), (query, value))))
    for got, want in zip(*results):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-12)
    return results[1][0]
