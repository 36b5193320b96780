"""LiDAR points -> sparse per-camera depth maps at network-input pixels (depth supervision, SILog).

A point p (grid/LiDAR frame) projects with ``lidar2img`` to ``(u*d, v*d, d)`` (``geometry.transform_points``,
the project's one frame change, in float64); it lands in pixel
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

from hybridocc.geometry import transform_points


def _as_array(value, name: str) -> np.ndarray:
    if isinstance(value, Tensor):
        value = value.detach().cpu().numpy()
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


def _check_inputs(points, lidar2img) -> tuple[np.ndarray, np.ndarray]:
    pts = _as_array(points, "points")
    mat = _as_array(lidar2img, "lidar2img")
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (P, 3) (or (P, F >= 3)), got {tuple(pts.shape)}")
    if mat.ndim != 3 or mat.shape[1:] != (4, 4):
        raise ValueError(f"lidar2img: expected shape (N, 4, 4), got {tuple(mat.shape)}")
    return pts[:, :3], mat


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
    Computed in float64 (numpy; single-threaded, it runs inside DataLoader workers).
    """
    h, w = (int(image_hw[0]), int(image_hw[1]))
    if h < 1 or w < 1:
        raise ValueError(f"image_hw: expected positive (H, W), got {image_hw}")
    hv, wv = (h, w) if valid_hw is None else (int(valid_hw[0]), int(valid_hw[1]))
    if not (0 < hv <= h and 0 < wv <= w):
        raise ValueError(f"valid_hw: expected 0 < (Hv, Wv) <= image_hw {image_hw}, got {valid_hw}")
    if not 0 < min_depth < max_depth:
        raise ValueError(f"depth range: expected 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    pts, mat = _check_inputs(points, lidar2img)
    n, p = mat.shape[0], pts.shape[0]
    # (1, P, 3) x (N, 1, 4, 4) -> (N, P, 3) = (u*d, v*d, d)
    cam = transform_points(torch.from_numpy(np.require(pts, requirements=("C", "W")))[None],
                           torch.tensor(mat)[:, None]).numpy()
    d = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):  # d <= 0 is dropped by the depth test
        u, v = cam[..., 0] / d, cam[..., 1] / d
        # floor(u) in [0, Wv) <=> u in [0, Wv) for an integer Wv (same for v)
        keep = np.flatnonzero((d >= min_depth) & (d <= max_depth) & (u >= 0) & (u < wv) & (v >= 0) & (v < hv))
    flat = ((keep // p) * h + np.floor(v.reshape(-1)[keep]).astype(np.int64)) * w \
        + np.floor(u.reshape(-1)[keep]).astype(np.int64)
    nearest = np.full(n * h * w, np.inf)
    np.minimum.at(nearest, flat, d.reshape(-1)[keep])  # several points in one pixel: the nearest wins
    out = np.where(np.isfinite(nearest), nearest, 0.0).astype(np.float32)
    return torch.from_numpy(out.reshape(n, h, w))


def transform_point_cloud(points, matrix) -> np.ndarray:
    """A point cloud (P, F >= 3) through a 4x4 transform (``geometry.transform_points``, in float64);
    extra feature columns pass through. Returns float64 (P, F) ndarray (e.g. LiDAR -> ego with ``lidar2ego``).
    """
    pts = np.asarray(points, dtype=np.float64)
    m = np.asarray(matrix, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (P, 3) (or (P, F >= 3)), got {pts.shape}")
    if m.shape != (4, 4):
        raise ValueError(f"transform: expected a 4x4 matrix, got shape {m.shape}")
    out = pts.copy()
    out[:, :3] = transform_points(torch.tensor(pts[:, :3]), torch.tensor(m)).numpy()
    return out
