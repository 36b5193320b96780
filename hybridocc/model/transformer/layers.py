"""Encoder layers over voxel queries: SCA -> LN -> FFN -> LN -> (dense | sparse) 3D conv."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hybridocc.model.transformer.attention import FFN, RebatchPlan, SpatialCrossAttention
from hybridocc.model.transformer.queries import QuerySet
from hybridocc.ops.sparse_conv import SubMConv3d


def group_norm_groups(channels: int, preferred: int = 16) -> int:
    """GroupNorm group count for ``channels``: the largest g <= ``preferred`` that divides it."""
    g = min(preferred, channels)
    while channels % g:
        g -= 1
    return g


def _check_depth(depth: int, where: str) -> int:
    if depth not in (1, 2):
        raise ValueError(f"{where}: depth (convs per block, model.transformer.conv_depth) must be 1 or 2, got {depth!r}")
    return depth


class DenseConvBlock(nn.Module):
    """depth x [Conv3d 3x3x3 (no bias) -> GroupNorm -> ReLU] with a residual (depth 2: SurroundOcc's
    per-layer conv; 1: the first half only, same parameter names).

    Operates on queries that cover the whole grid of every batch element, in QuerySet.dense order.
    """

    def __init__(self, dim: int, depth: int = 2):
        super().__init__()
        modules: list[nn.Module] = []
        for _ in range(_check_depth(depth, "DenseConvBlock")):
            modules += [nn.Conv3d(dim, dim, 3, padding=1, bias=False), nn.GroupNorm(group_norm_groups(dim), dim),
                        nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*modules)

    def forward(self, x: Tensor, qs: QuerySet) -> Tensor:
        """x (B*X*Y*Z, C) in dense order -> same shape."""
        b, (gx, gy, gz), c = qs.batch_size, qs.grid.shape, x.shape[1]
        vol = x.view(b, gx, gy, gz, c).permute(0, 4, 1, 2, 3)  # (B·X·Y·Z, C) -> (B, X, Y, Z, C) -> (B, C, X, Y, Z)
        out = self.net(vol).permute(0, 2, 3, 4, 1).reshape(-1, c)  # (B, C, X, Y, Z) -> (B, X, Y, Z, C) -> (B·X·Y·Z, C)
        return x + out


class SparseConvBlock(nn.Module):
    """depth x [submanifold SubMConv3d 3x3x3 -> LayerNorm -> ReLU] with a residual, over the selected voxels
    only (depth 2: conv1, norm1, conv2, norm2; depth 1: conv1, norm1).

    The sites and the rulebook come from ``qs.sparse_voxels`` (cached on the QuerySet): built by the first
    block of a level, reused by every conv of every block of that level."""

    def __init__(self, dim: int, backend: str = "auto", depth: int = 2):
        super().__init__()
        self.depth = _check_depth(depth, "SparseConvBlock")
        self.conv1 = SubMConv3d(dim, dim, 3, bias=False, backend=backend)
        self.norm1 = nn.LayerNorm(dim)
        if depth == 2:
            self.conv2 = SubMConv3d(dim, dim, 3, bias=False, backend=backend)
            self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: Tensor, qs: QuerySet) -> Tensor:
        """x (M, C) of ``qs`` -> same shape."""
        if x.shape[0] == 0:
            return x
        sv = qs.sparse_voxels(x)
        out = self.conv1(sv)  # the rulebook is cached on qs and shared through replace_features
        h = torch.relu(self.norm1(out.features))
        if self.depth == 2:
            h = torch.relu(self.norm2(self.conv2(out.replace_features(h)).features))
        return x + h


class VoxelEncoderLayer(nn.Module):
    """One encoder layer: cross_attn -> LayerNorm -> FFN -> LayerNorm -> conv (anchors §1.7 order)."""

    def __init__(self, dim: int, ffn_dim: int, num_heads: int, num_points: int, num_levels: int = 1,
                 dropout: float = 0.1, conv: str | None = "sparse", conv_backend: str = "auto",
                 chunk_size: int = 32768, conv_depth: int = 2, anchors: int = 1):
        super().__init__()
        self.cross_attn = SpatialCrossAttention(dim, num_heads, num_levels, num_points, dropout, chunk_size, anchors)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn = FFN(dim, ffn_dim, dropout)
        if conv == "dense":
            self.conv: nn.Module | None = DenseConvBlock(dim, conv_depth)
        elif conv == "sparse":
            self.conv = SparseConvBlock(dim, conv_backend, conv_depth)
        elif conv is None:
            self.conv = None
        else:
            raise ValueError(f"VoxelEncoderLayer: conv must be 'dense', 'sparse' or None, got {conv!r}")

    def forward(self, query: Tensor, qs: QuerySet, plan: RebatchPlan, value: Tensor,
                spatial_shapes: tuple[tuple[int, int], ...]) -> Tensor:
        """query (M, C) of ``qs``; plan: the level's camera re-batching; value (B, N, S, C); spatial_shapes
        (h, w) per feature level -> (M, C)."""
        q = self.cross_attn(query, qs.batch, None, None, value, spatial_shapes, qs.batch_size, plan=plan)
        q = self.norm2(self.ffn(self.norm1(q)))
        if self.conv is not None:
            q = self.conv(q, qs)
        return q
