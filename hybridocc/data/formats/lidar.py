"""LiDAR point files: nuScenes ``.pcd.bin`` (float32, 5 features x, y, z, intensity, ring) and
KITTI ``velodyne/*.bin`` (float32, 4 features x, y, z, remission)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hybridocc.data.formats._io import FormatError, atomic_write, require_file


MAX_LIDAR_BYTES = 1 << 30
"""Refuse LiDAR files above 1 GiB (a nuScenes sweep is ~0.7 MB, a KITTI scan ~2 MB): not a point file."""


def read_lidar_bin(path: str | os.PathLike, num_features: int = 5) -> np.ndarray:
    """Read a raw float32 point file -> points (N, num_features) float32.

    The layout (``num_features``) is a fact of the dataset (config ``data.lidar_dims`` / the infos'
    ``num_pts_feats``), never guessed from the size. Raises FileNotFoundError if the file is absent,
    FormatError if its size is not a multiple of 4 * num_features bytes (wrong feature count or a
    truncated file) or above :data:`MAX_LIDAR_BYTES`.
    """
    if num_features < 1:
        raise ValueError(f"num_features must be >= 1, got {num_features}")
    p = require_file(path, "LiDAR file")
    size = p.stat().st_size
    if size > MAX_LIDAR_BYTES:
        raise FormatError(f"{p}: LiDAR file of {size} B is larger than {MAX_LIDAR_BYTES} B: not a single sweep")
    row = 4 * num_features
    if size % row != 0:
        raise FormatError(
            f"{p}: LiDAR file size {size} B is not a multiple of {row} B "
            f"(float32 x {num_features} features): wrong num_features or truncated file"
        )
    return np.fromfile(p, dtype="<f4").reshape(-1, num_features)


def write_lidar_bin(path: str | os.PathLike, points: np.ndarray) -> Path:
    """Write points (N, F) as little-endian float32 rows (atomic). Non-finite values are refused."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 1:
        raise ValueError(f"{path}: points must be (N, F), got shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.number):
        raise ValueError(f"{path}: points must be numeric, got dtype {pts.dtype}")
    pts = np.ascontiguousarray(pts, dtype="<f4")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{path}: points contain non-finite values")
    return atomic_write(path, lambda fh: fh.write(pts.tobytes()))
