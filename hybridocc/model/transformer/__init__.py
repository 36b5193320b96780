"""Transformer branch: voxel queries, spatial cross-attention, coarse-to-fine sparse levels, sparse 3D conv."""

from hybridocc.model.transformer.attention import (
    MSDeformableAttention3D, RebatchPlan, SpatialCrossAttention, flatten_levels, project_queries, rebatch_visible,
)
from hybridocc.model.transformer.level import OccupancyHead, TransformerLevel
from hybridocc.model.transformer.queries import QuerySet, cap_mask, select_children

__all__ = [
    "MSDeformableAttention3D", "RebatchPlan", "SpatialCrossAttention", "flatten_levels", "project_queries", "rebatch_visible",
    "OccupancyHead", "TransformerLevel", "QuerySet", "cap_mask", "select_children",
]
