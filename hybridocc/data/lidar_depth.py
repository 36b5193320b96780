"""LiDAR points -> sparse per-camera depth maps at network-input pixels (depth supervision, SILog).

A point p (grid/LiDAR frame) projects with ``lidar2img`` to ``(u*d, v*d, d)``; it lands in pixel
``(row, col) = (floor(v), floor(u))`` when ``0 <= u < W`` and ``0 <= v < H`` (the continuous pixel
convention of :mod:`hybridocc.geometry.camera`) and ``min_depth <= d <= max_depth``. Several points in
one pixel: the nearest (smallest camera z-depth) wins. Pixels without a point hold 0.

``lidar2img`` must be the matrix of the *augmented* input image (after resize/crop/flip), and the
points must be in the frame that matrix expects (for Occ3D: LiDAR points with the LiDAR-frame matrix,
or equivalently ego points with the ego-composed matrix).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def _as_tensor(value, name: str) -> Tensor:
    if isinstance(value, Tensor):
        return value.detach().to("cpu", torch.float64)
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float64))


def project_to_pixels(points, lidar2img) -> tuple[Tensor, Tensor, Tensor]:
    """Project points into every camera (float64).

    points (P, F >= 3) (only x, y, z are used); lidar2img (N, 4, 4).
    Returns col (N, P) = u, row (N, P) = v in input pixels, depth (N, P) camera z-depth.
    """
    pts = _as_tensor(points, "points")
    mat = _as_tensor(lidar2img, "lidar2img")
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (P, 3) (or (P, F >= 3)), got {tuple(pts.shape)}")
    if mat.ndim != 3 or mat.shape[1:] != (4, 4):
        raise ValueError(f"lidar2img: expected shape (N, 4, 4), got {tuple(mat.shape)}")
    hom = torch.cat([pts[:, :3], torch.ones_like(pts[:, :1])], dim=1)  # (P, 4)
    cam = torch.matmul(mat, hom.T)  # (N, 4, P)
    depth = cam[:, 2]
    safe = torch.where(depth.abs() > 0, depth, torch.ones_like(depth))
    return cam[:, 0] / safe, cam[:, 1] / safe, depth


def lidar_depth_maps(
    points,
    lidar2img,
    image_hw: tuple[int, int],
    max_depth: float,
    min_depth: float = 0.1,
    valid_hw: tuple[int, int] | None = None,
) -> Tensor:
    """Sparse camera z-depth of LiDAR points at input pixels, nearest point per pixel.

    points (P, 3) (extra feature columns are ignored) in the frame ``lidar2img`` expects;
    lidar2img (N, 4, 4) for the augmented input; image_hw = (H, W) of the (padded) input.
    valid_hw: (Hv, Wv) <= (H, W), the real image content of a zero-padded input: points landing in the
    padding (row >= Hv or col >= Wv) are dropped. None = the whole (H, W).
    Returns (N, H, W) float32, 0 where no point lands. Keeps points with min_depth <= d <= max_depth.
    """
    h, w = (int(image_hw[0]), int(image_hw[1]))
    if h < 1 or w < 1:
        raise ValueError(f"image_hw: expected positive (H, W), got {image_hw}")
    hv, wv = (h, w) if valid_hw is None else (int(valid_hw[0]), int(valid_hw[1]))
    if not (0 < hv <= h and 0 < wv <= w):
        raise ValueError(f"valid_hw: expected 0 < (Hv, Wv) <= image_hw {image_hw}, got {valid_hw}")
    if not 0 < min_depth < max_depth:
        raise ValueError(f"depth range: expected 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    u, v, depth = project_to_pixels(points, lidar2img)
    n = depth.shape[0]
    col = torch.floor(u)
    row = torch.floor(v)
    keep = (depth >= min_depth) & (depth <= max_depth) & (col >= 0) & (col < wv) & (row >= 0) & (row < hv)
    keep &= torch.isfinite(u) & torch.isfinite(v)
    cam_idx = torch.arange(n).unsqueeze(1).expand_as(depth)
    flat = (cam_idx[keep] * h + row[keep].long()) * w + col[keep].long()
    d = depth[keep]
    # nearest wins: order by depth, then (stably) by pixel; the first entry of each pixel run is its minimum
    by_depth = torch.sort(d, stable=True).indices
    by_pixel = torch.sort(flat[by_depth], stable=True).indices
    order = by_depth[by_pixel]
    flat, d = flat[order], d[order]
    first = torch.ones_like(flat, dtype=torch.bool)
    first[1:] = flat[1:] != flat[:-1]
    out = torch.zeros(n * h * w, dtype=torch.float32)
    out[flat[first]] = d[first].to(torch.float32)
    return out.view(n, h, w)


def transform_points(points, matrix) -> np.ndarray:
    """Apply a 4x4 rigid/affine transform to points (P, F >= 3); extra columns pass through.

    Returns float64 (P, F) ndarray (e.g. LiDAR -> ego with ``lidar2ego``).
    """
    pts = np.asarray(points, dtype=np.float64)
    m = np.asarray(matrix, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (P, 3) (or (P, F >= 3)), got {pts.shape}")
    if m.shape != (4, 4):
        raise ValueError(f"transform: expected a 4x4 matrix, got shape {m.shape}")
    out = pts.copy()
    out[:, :3] = pts[:, :3] @ m[:3, :3].T + m[:3, 3]
    return out
