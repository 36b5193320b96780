"""VoxelGrid: the one owner of voxel <-> metre arithmetic.

Arrays are indexed ``[x, y, z]`` (x first) and flattened in C order: ``flat = (x * Y + y) * Z + z``.
Voxel ``i`` along an axis covers ``[lo + i * s, lo + (i + 1) * s)``; its centre is ``lo + (i + 0.5) * s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel grid in the frame its dataset defines.

    lo, hi: metric range (x, y, z) of the grid; shape: number of voxels (X, Y, Z).
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        if len(self.lo) != 3 or len(self.hi) != 3 or len(self.shape) != 3:
            raise ValueError(f"VoxelGrid needs 3 values for lo, hi and shape, got {self.lo}, {self.hi}, {self.shape}")
        if any(int(n) < 1 for n in self.shape):
            raise ValueError(f"VoxelGrid shape must be positive, got {self.shape}")
        if any(h <= l for l, h in zip(self.lo, self.hi)):
            raise ValueError(f"VoxelGrid needs hi > lo on every axis, got lo={self.lo} hi={self.hi}")
        object.__setattr__(self, "lo", tuple(float(v) for v in self.lo))
        object.__setattr__(self, "hi", tuple(float(v) for v in self.hi))
        object.__setattr__(self, "shape", tuple(int(v) for v in self.shape))

    @classmethod
    def from_range(cls, point_cloud_range: list[float] | tuple[float, ...], shape) -> "VoxelGrid":
        """From an mmdet-style ``[x_min, y_min, z_min, x_max, y_max, z_max]`` range."""
        r = [float(v) for v in point_cloud_range]
        if len(r) != 6:
            raise ValueError(f"point_cloud_range needs 6 values, got {len(r)}")
        return cls(tuple(r[:3]), tuple(r[3:]), tuple(shape))

    # ------------------------------------------------------------------ sizes
    @property
    def voxel_size(self) -> tuple[float, float, float]:
        return tuple((h - l) / n for l, h, n in zip(self.lo, self.hi, self.shape))

    @property
    def num_voxels(self) -> int:
        x, y, z = self.shape
        return x * y * z

    # ------------------------------------------------------------- conversions
    def _consts(self, ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        dtype = ref.dtype if ref.is_floating_point() else torch.float32
        lo = torch.tensor(self.lo, dtype=dtype, device=ref.device)
        size = torch.tensor(self.voxel_size, dtype=dtype, device=ref.device)
        shape = torch.tensor(self.shape, dtype=torch.long, device=ref.device)
        return lo, size, shape

    def index_to_point(self, index: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """Voxel centres. index (..., 3) integer [x, y, z] -> points (..., 3) metres."""
        _check_last_dim(index, "index")
        lo, size, _ = self._consts(torch.empty(0, dtype=dtype, device=index.device))
        return lo + (index.to(dtype) + 0.5) * size

    def point_to_index(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """points (..., 3) metres -> (index (..., 3) long, inside (...) bool).

        Out-of-range points get ``inside = False`` and an index clamped into the grid (never used
        blindly: callers mask with ``inside``). The upper bound is exclusive. Non-finite points (NaN,
        inf) are outside; the range test is done in floating point, before any cast to integers,
        because casting NaN/inf/huge floats to int64 is undefined (x86 CPUs give INT64_MIN, CUDA and
        ARM give 0 for NaN, which would put a NaN point inside voxel 0).
        """
        _check_last_dim(points, "points")
        lo, size, shape = self._consts(points)
        rel = torch.floor((points - lo) / size)
        inside = ((rel >= 0) & (rel < shape.to(rel.dtype))).all(dim=-1)  # NaN compares False
        rel = torch.nan_to_num(rel, nan=0.0).clamp(torch.zeros_like(shape).to(rel.dtype), (shape - 1).to(rel.dtype))
        return rel.long(), inside

    def flatten(self, index: Tensor) -> Tensor:
        """index (..., 3) -> flat C-order index (...)."""
        _check_last_dim(index, "index")
        _, y, z = self.shape
        return (index[..., 0] * y + index[..., 1]) * z + index[..., 2]

    def unflatten(self, flat: Tensor) -> Tensor:
        """flat (...) -> index (..., 3)."""
        _, y, z = self.shape
        return torch.stack((flat // (y * z), (flat // z) % y, flat % z), dim=-1)

    def all_indices(self, device: torch.device | str | None = None) -> Tensor:
        """Every voxel's index in flat order: (X*Y*Z, 3) long."""
        return self.unflatten(torch.arange(self.num_voxels, device=device))

    def all_centers(self, device: torch.device | str | None = None, dtype=torch.float32) -> Tensor:
        """Every voxel centre in flat order: (X*Y*Z, 3)."""
        return self.index_to_point(self.all_indices(device), dtype)

    def centers_numpy(self) -> np.ndarray:
        """Voxel centres as a dense (X, Y, Z, 3) float64 array."""
        axes = [l + (np.arange(n) + 0.5) * s for l, n, s in zip(self.lo, self.shape, self.voxel_size)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    # ---------------------------------------------------------- coarse <-> fine
    def coarser(self, factor: int = 2) -> "VoxelGrid":
        _check_factor(factor)
        if any(n % factor for n in self.shape):
            raise ValueError(f"grid shape {self.shape} is not divisible by {factor}")
        return VoxelGrid(self.lo, self.hi, tuple(n // factor for n in self.shape))

    def finer(self, factor: int = 2) -> "VoxelGrid":
        _check_factor(factor)
        return VoxelGrid(self.lo, self.hi, tuple(n * factor for n in self.shape))

    def pyramid(self, num_levels: int = 4) -> list["VoxelGrid"]:
        """Per-level grids, coarse -> fine, the last one being ``self`` (factor 2 per level)."""
        grids = [self]
        for _ in range(num_levels - 1):
            grids.append(grids[-1].coarser(2))
        return grids[::-1]

    @staticmethod
    def parent_index(index: Tensor, factor: int = 2) -> Tensor:
        """Fine voxel index (..., 3) -> index of its parent in the grid ``factor`` times coarser."""
        _check_last_dim(index, "index")
        _check_factor(factor)
        return torch.div(index, factor, rounding_mode="floor")

    @staticmethod
    def child_indices(index: Tensor, factor: int = 2) -> Tensor:
        """Coarse index (..., 3) -> the factor**3 children (..., factor**3, 3), in C order of the offset."""
        _check_last_dim(index, "index")
        _check_factor(factor)
        r = torch.arange(factor, device=index.device)
        off = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)
        return index.unsqueeze(-2) * factor + off

    def upsample_mask(self, mask: Tensor, factor: int = 2) -> Tensor:
        """Dense coarse mask (..., X/f, Y/f, Z/f) -> mask of the children (..., X, Y, Z) of this (fine) grid."""
        _check_factor(factor)
        want = tuple(n // factor for n in self.shape)
        if mask.ndim < 3 or tuple(mask.shape[-3:]) != want or any(n % factor for n in self.shape):
            raise ValueError(
                f"upsample_mask: mask must be (..., {want[0]}, {want[1]}, {want[2]}) (grid {self.shape} / {factor}), "
                f"got {tuple(mask.shape)}"
            )
        return mask.repeat_interleave(factor, -3).repeat_interleave(factor, -2).repeat_interleave(factor, -1)

    def to_dict(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi), "shape": list(self.shape)}


def _check_last_dim(t: Tensor, name: str) -> None:
    if t.ndim < 1 or t.shape[-1] != 3:
        raise ValueError(f"VoxelGrid: {name} must be (..., 3) [x, y, z], got {tuple(t.shape)}")


def _check_factor(factor: int) -> None:
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 1:
        raise ValueError(f"VoxelGrid: factor must be a positive integer, got {factor!r}")


# The grids of the three real datasets (DESIGN.md §2).
NUSCENES_GRID = VoxelGrid((-50.0, -50.0, -5.0), (50.0, 50.0, 3.0), (200, 200, 16))
OCC3D_GRID = VoxelGrid((-40.0, -40.0, -1.0), (40.0, 40.0, 5.4), (200, 200, 16))
SEMANTICKITTI_GRID = VoxelGrid((0.0, -25.6, -2.0), (51.2, 25.6, 4.4), (256, 256, 32))
# The embedded synthetic benchmark's default (CPU demo) grid: LiDAR frame, 0.8 m voxels.
SYNTHETIC_GRID = VoxelGrid((-25.6, -25.6, -2.4), (25.6, 25.6, 4.0), (64, 64, 8))
NAMED_GRIDS = {"small": SYNTHETIC_GRID, "nuscenes": NUSCENES_GRID}


def grid_by_name(name: str) -> VoxelGrid:
    if name not in NAMED_GRIDS:
        raise ValueError(f"unknown grid {name!r}: expected one of {sorted(NAMED_GRIDS)}")
    return NAMED_GRIDS[name]
