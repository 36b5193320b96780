"""Sparse voxel query sets: which voxels of a level carry a query, for every batch element."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from hybridocc.geometry import VoxelGrid
from hybridocc.ops.debug import checks_enabled
from hybridocc.ops.sparse_conv import SparseVoxels


@dataclass
class QuerySet:
    """M selected voxels of one level over a batch, sorted by (batch, flat index).

    batch (M,) long; index (M, 3) long [x, y, z] in ``grid``; batch_size B. Treat as immutable: what is
    derived from the voxels alone (the sparse-conv sites and rulebooks, :meth:`sparse_voxels`) is cached on
    the set and shared by every layer of its level.
    """

    batch: Tensor
    index: Tensor
    grid: VoxelGrid
    batch_size: int
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def size(self) -> int:
        return int(self.batch.shape[0])

    @classmethod
    def from_mask(cls, mask: Tensor, grid: VoxelGrid) -> "QuerySet":
        """mask (B, X, Y, Z) bool -> the set of True voxels (C order, batch-major)."""
        if tuple(mask.shape[1:]) != grid.shape:
            raise ValueError(f"QuerySet.from_mask: mask shape {tuple(mask.shape)} does not match grid {grid.shape}")
        nz = mask.nonzero()
        return cls(batch=nz[:, 0], index=nz[:, 1:], grid=grid, batch_size=int(mask.shape[0]))

    @classmethod
    def dense(cls, grid: VoxelGrid, batch_size: int, device=None) -> "QuerySet":
        idx = grid.all_indices(device)
        b = torch.arange(batch_size, device=device).repeat_interleave(idx.shape[0])
        return cls(batch=b, index=idx.repeat(batch_size, 1), grid=grid, batch_size=batch_size)

    def flat(self) -> Tensor:
        """(M,) flat voxel index within the level grid."""
        return self.grid.flatten(self.index)  # (M, 3) voxel index -> (M,) flat index

    def centers(self) -> Tensor:
        """(M, 3) voxel centres in metres."""
        return self.grid.index_to_point(self.index)

    def normalized(self) -> Tensor:
        """(M, 3) voxel centres normalised to [0, 1] over the grid extent."""
        shape = torch.tensor(self.grid.shape, device=self.index.device, dtype=torch.float32)
        return (self.index.float() + 0.5) / shape

    def to_mask(self) -> Tensor:
        """(B, X, Y, Z) bool mask of the selected voxels."""
        mask = torch.zeros((self.batch_size, *self.grid.shape), dtype=torch.bool, device=self.index.device)
        mask[self.batch, self.index[:, 0], self.index[:, 1], self.index[:, 2]] = True
        return mask

    def scatter_dense(self, values: Tensor, fill: float = 0.0) -> Tensor:
        """values (M, ...) -> dense (B, X, Y, Z, ...) with ``fill`` at unselected voxels."""
        out = values.new_full((self.batch_size, *self.grid.shape, *values.shape[1:]), fill)
        out[self.batch, self.index[:, 0], self.index[:, 1], self.index[:, 2]] = values
        return out

    def gather_dense(self, volume: Tensor) -> Tensor:
        """volume (B, X, Y, Z, ...) -> (M, ...) values at the selected voxels."""
        return volume[self.batch, self.index[:, 0], self.index[:, 1], self.index[:, 2]]

    def lookup_table(self) -> Tensor:
        """(B, X, Y, Z) long: row of each voxel in this set, -1 where unselected."""
        table = torch.full((self.batch_size, *self.grid.shape), -1, dtype=torch.long, device=self.index.device)
        table[self.batch, self.index[:, 0], self.index[:, 1], self.index[:, 2]] = torch.arange(
            self.size, device=self.index.device
        )
        return table

    def sparse_voxels(self, features: Tensor) -> SparseVoxels:
        """features (M, C) at this set's voxels -> SparseVoxels over ``grid``, indices [b, x, y, z].

        The int32 indices and every rulebook a sparse conv derives from them are cached on this set, so
        the convs of all layers of a level build them once. The sites are valid by construction (unique,
        inside the grid); they are re-checked only with the debug checks on (``hybridocc.ops.debug``)."""
        if features.dim() != 2 or features.shape[0] != self.size:
            raise ValueError(f"QuerySet.sparse_voxels: features must be ({self.size}, C), got {tuple(features.shape)}")
        cache = self._cache.setdefault("sparse_voxels", {})
        if "indices" not in cache:
            cache["indices"] = torch.cat([self.batch.unsqueeze(1), self.index], 1).to(torch.int32).contiguous()  # (M, 4)
            cache["derived"] = {}
        return SparseVoxels(features, cache["indices"], self.grid.shape, self.batch_size, check=checks_enabled(),
                            _cache=cache["derived"])

    def clear_cache(self) -> None:
        """Drop the cached sites / rulebooks (a level does so after its forward when no graph needs them)."""
        self._cache.clear()

    def parents_in(self, coarse: "QuerySet") -> Tensor:
        """(M,) long: row in ``coarse`` of each query's parent voxel (factor 2), -1 if the parent is unselected."""
        if self.size == 0:
            return torch.empty(0, dtype=torch.long, device=self.index.device)
        table = coarse.lookup_table()
        p = VoxelGrid.parent_index(self.index)
        return table[self.batch, p[:, 0], p[:, 1], p[:, 2]]


def select_children(occupied: Tensor, fine_grid: VoxelGrid) -> Tensor:
    """Explicit proposals O_exp: occupied (B, X, Y, Z) bool at level l -> (B, 2X, 2Y, 2Z) children mask."""
    if tuple(s * 2 for s in occupied.shape[1:]) != fine_grid.shape:
        raise ValueError(f"select_children: coarse {tuple(occupied.shape[1:])} is not half of {fine_grid.shape}")
    return fine_grid.upsample_mask(occupied)


def cap_mask(mask: Tensor, score: Tensor, max_count: int) -> Tensor:
    """Keep at most ``max_count`` True voxels per batch element, the highest ``score`` first.

    mask (B, X, Y, Z) bool, score (B, X, Y, Z) float. max_count <= 0 means no cap.

    One host read (the largest count) decides whether the cap binds: it saves a top-k over the whole grid
    when it does not, and costs no extra stall on a GPU because ``QuerySet.from_mask`` (a nonzero, which
    syncs anyway) follows it.
    """
    if max_count <= 0:
        return mask
    b = mask.shape[0]
    flat = mask.reshape(b, -1)  # (B, X, Y, Z) -> (B, V)
    counts = flat.sum(1)
    if int(counts.max()) <= max_count:
        return mask
    s = torch.where(flat, score.reshape(b, -1).float(), torch.full_like(score.reshape(b, -1).float(), -1.0))  # (B, V)
    top = s.topk(max_count, dim=1).indices
    keep = torch.zeros_like(flat)
    keep.scatter_(1, top, True)
    return (keep & flat).reshape(mask.shape)  # (B, V) -> (B, X, Y, Z)
