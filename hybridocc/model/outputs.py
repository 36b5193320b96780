"""Typed model outputs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from hybridocc.geometry import VoxelGrid
from hybridocc.model.transformer.queries import QuerySet


@dataclass
class LevelPrediction:
    """Semantic logits of one volume level at its query voxels; unselected voxels are empty."""

    queries: QuerySet
    logits: Tensor
    """(M, num_classes) at ``queries``."""

    @property
    def grid(self) -> VoxelGrid:
        return self.queries.grid

    def occupancy(self) -> Tensor:
        """(M,) class-agnostic occupancy 1 - p_empty."""
        return 1.0 - self.logits.softmax(-1)[:, 0]

    def occupancy_dense(self) -> Tensor:
        """(B, X, Y, Z) float, 0 where no query."""
        return self.queries.scatter_dense(self.occupancy().detach().float(), 0.0)

    def labels_dense(self) -> Tensor:
        """(B, X, Y, Z) int64 argmax labels, 0 (empty) where no query."""
        return self.queries.scatter_dense(self.logits.detach().argmax(-1), 0)


@dataclass
class ProposalStats:
    """Query proposal counts of a sparse level, summed over the batch."""

    explicit: int
    """|O_exp|: children of coarse voxels with occupancy >= θ."""
    implicit: int
    """|O_imp|: NeRF occupancy fused over cameras >= θ."""
    selected: int
    """|Q_l,s| after the union (and the optional cap)."""
    total: int
    """Voxels of the level over the batch."""


@dataclass
class HybridOccOutput:
    levels: list[LevelPrediction | None]
    """V1..V4 (coarse -> fine); None for a level the configuration does not predict."""
    nerf: list[Any | None] = field(default_factory=list)
    """NeRF branch outputs for V2..V4 (training only; None where not run)."""
    proposals: list[ProposalStats | None] = field(default_factory=list)
    """Proposal statistics for V2..V4."""
    implicit: list[Tensor | None] = field(default_factory=list)
    """(B, X, Y, Z) fused NeRF occupancy for V2..V4 (detached), None where not computed."""

    def final(self) -> LevelPrediction:
        for level in reversed(self.levels):
            if level is not None:
                return level
        raise ValueError("HybridOccOutput has no predicted level")

    def labels(self) -> Tensor:
        """(B, X, Y, Z) int64 prediction on the finest grid."""
        return self.final().labels_dense()

    def summary(self) -> dict:
        return {
            "queries": [None if lv is None else lv.queries.size for lv in self.levels],
            "proposals": [None if p is None else vars(p) for p in self.proposals],
        }


def dense_prediction(logits: Tensor, grid: VoxelGrid) -> LevelPrediction:
    """Wrap dense logits (B, C, X, Y, Z) as a LevelPrediction over every voxel."""
    b, c = logits.shape[:2]
    qs = QuerySet.dense(grid, b, logits.device)
    return LevelPrediction(qs, logits.permute(0, 2, 3, 4, 1).reshape(-1, c))


