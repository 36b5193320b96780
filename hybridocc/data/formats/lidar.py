"""LiDAR point files: nuScenes ``.pcd.bin`` (float32, 5 features x, y, z, intensity, ring) and
KITTI ``velodyne/*.bin`` (float32, 4 features x, y, z, remission)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hybridocc.data.formats._io import FormatError, atomic_write, require_file


def read_lidar_bin(path: str | os.PathLike, num_features: int = 5) -> np.ndarray:
    """Read a raw float32 point file -> points (N, num_features) float32.

    Raises FileNotFoundError if the file is absent, FormatError if its size is not a multiple of
    4 * num_features bytes (wrong feature count or a truncated file).
    """
    if num_features < 1:
        raise ValueError(f"num_features must be >= 1, got {num_features}")
    p = require_file(path, "LiDAR file")
    size = p.stat().st_size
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
