"""Spatial cross-attention (SurroundOcc/BEVFormer semantics) over sparse or dense voxel queries.

Every query owns one reference point (its voxel centre), projected into every camera. For each
(batch, camera) the visible queries are re-batched with ONE padded gather, attend to that camera's
feature map(s) with multi-scale deformable attention, and the results are averaged over the cameras that
see the voxel. Invisible queries receive zeros (then the residual keeps them unchanged).
"""

from __future__ import annotations

import torch

from torch import Tensor, nn

from hybridocc.geometry import CameraViews, project_points
from hybridocc.ops import deform_attn_init_, ms_deform_attn, scatter_mean


class MSDeformableAttention3D(nn.Module):
    """Deformable attention core without output projection / residual (SpatialCrossAttention does them).

    dim = num_heads x head_dim. Offsets are in pixels of each level and divided by (W_l, H_l).
    """

    def __init__(self, dim: int, num_heads: int = 8, num_levels: int = 1, num_points: int = 4, chunk_size: int = 32768):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed dim {dim} is not divisible by num_heads {num_heads}")
        self.dim, self.num_heads, self.num_levels, self.num_points = dim, num_heads, num_levels, num_points
        self.chunk_size = chunk_size
        self.value_proj = nn.Linear(dim, dim)
        self.sampling_offsets = nn.Linear(dim, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(dim, num_heads * num_levels * num_points)
        deform_attn_init_(self.sampling_offsets, self.attention_weights, num_heads, num_levels, num_points)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)

    def forward(self, query: Tensor, reference: Tensor, value: Tensor, spatial_shapes: Tensor) -> Tensor:
        """query (G, L, C); reference (G, L, 2) normalised (x, y); value (G, S, C) flattened levels;
        spatial_shapes (num_levels, 2) -> (G, L, C)."""
        g, lq, _ = query.shape
        m, nl, p = self.num_heads, self.num_levels, self.num_points
        v = self.value_proj(value).view(g, value.shape[1], m, self.dim // m)  # (G, S, D) -> (G, S, M, D/M)
        offsets = self.sampling_offsets(query).view(g, lq, m, nl, p, 2)  # (G, Lq, M·L·P·2) -> (G, Lq, M, L, P, 2)
        # (G, Lq, M·L·P) -> (G, Lq, M, L·P), softmax over levels x points -> (G, Lq, M, L, P)
        logits = self.attention_weights(query).view(g, lq, m, nl * p)
        # the softmax in float32 also under bf16 autocast, the weights back in the projection's dtype
        weights = logits.softmax(-1, dtype=torch.promote_types(logits.dtype, torch.float32)).to(logits.dtype).view(g, lq, m, nl, p)
        normaliser = torch.stack([spatial_shapes[:, 1], spatial_shapes[:, 0]], -1).to(offsets.dtype)
        locations = reference[:, :, None, None, None, :] + offsets / normaliser[None, None, None, :, None, :]
        return ms_deform_attn(v, spatial_shapes, locations, weights, chunk_size=self.chunk_size)


def rebatch_visible(query_batch: Tensor, visible: Tensor, num_groups_per_batch: int, batch_size: int):
    """Group (query, camera) pairs by (batch, camera) with one padded index tensor.

    query_batch (M,) long; visible (M, N) bool. Returns
    pair_query (V,) long, pair_cam (V,), group (V,) = b*N + n, slot (V,) position in its group,
    padded (G=B*N, L_max) long query rows (0 where padding), pad_mask (G, L_max) bool (True = real).
    """
    n = num_groups_per_batch
    q_idx, cam = visible.nonzero(as_tuple=True)
    group = query_batch[q_idx] * n + cam
    order = torch.argsort(group, stable=True)
    q_idx, cam, group = q_idx[order], cam[order], group[order]
    g_total = batch_size * n
    counts = torch.bincount(group, minlength=g_total)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(group.numel(), device=group.device) - starts[group]
    l_max = int(counts.max()) if group.numel() else 0
    padded = torch.zeros((g_total, max(l_max, 1)), dtype=torch.long, device=group.device)
    pad_mask = torch.zeros((g_total, max(l_max, 1)), dtype=torch.bool, device=group.device)
    padded[group, slot] = q_idx
    pad_mask[group, slot] = True
    return q_idx, cam, group, slot, padded, pad_mask


class SpatialCrossAttention(nn.Module):
    """SCA: camera-visibility re-batching + deformable attention + camera averaging + out-proj + residual."""

    def __init__(self, dim: int, num_heads: int = 8, num_levels: int = 1, num_points: int = 4,
                 dropout: float = 0.1, chunk_size: int = 32768):
        super().__init__()
        self.deform = MSDeformableAttention3D(dim, num_heads, num_levels, num_points, chunk_size)
        self.output_proj = nn.Linear(dim, dim)
        self.dropout = nn.Dropout(dropout)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query: Tensor, query_batch: Tensor, ref_uv: Tensor, visible: Tensor,
                value: Tensor, spatial_shapes: Tensor, batch_size: int) -> Tensor:
        """query (M, C); query_batch (M,); ref_uv (M, N, 2) normalised; visible (M, N) bool;
        value (B, N, S, C) per-camera flattened features; spatial_shapes (levels, 2) -> (M, C)."""
        m, c = query.shape
        n = value.shape[1]
        out = query.new_zeros(m, c)
        if m > 0 and bool(visible.any()):
            q_idx, cam, group, slot, padded, pad_mask = rebatch_visible(query_batch, visible, n, batch_size)
            q_in = query[padded] * pad_mask.unsqueeze(-1)  # (G, L, C)
            ref = ref_uv.new_zeros(padded.shape + (2,))
            ref[group, slot] = ref_uv[q_idx, cam]
            attn = self.deform(q_in, ref, value.reshape(batch_size * n, *value.shape[2:]), spatial_shapes)  # (B, N, S, C) -> (B·N, S, C)
            # mean over the cameras that see each query (its visible pairs); unseen queries stay 0
            out = scatter_mean(attn[group, slot].to(out.dtype), q_idx, m)
        return self.dropout(self.output_proj(out)) + query


def project_queries(centers: Tensor, query_batch: Tensor, views: CameraViews):
    """centers (M, 3) grid-frame metres, query_batch (M,), views (B cameras sets of N) -> (uv (M, N, 2),
    visible (M, N)).

    Each query is projected with ITS OWN batch element's cameras (SurroundOcc used element 0 for all).
    """
    mats = views.grid2img[query_batch]  # (M, N, 4, 4)
    uv, _, visible = project_points(centers.unsqueeze(1), mats, views.image_hw)  # (M, 1, 3) -> (M, N, 1, ·)
    return uv[:, :, 0].to(centers.dtype), visible[:, :, 0]


def flatten_levels(feats: list[Tensor]) -> tuple[Tensor, Tensor]:
    """feats: list of (B, N, C, H_l, W_l) -> (value (B, N, S, C), spatial_shapes (L, 2) long)."""
    shapes = torch.tensor([f.shape[-2:] for f in feats], dtype=torch.long, device=feats[0].device)
    value = torch.cat([f.flatten(3).transpose(2, 3) for f in feats], dim=2)  # (B, N, C, H_l·W_l) -> (B, N, H_l·W_l, C) -> (B, N, S, C)
    return value, shapes


class FFN(nn.Module):
    """Linear -> ReLU -> Dropout -> Linear -> Dropout, plus identity (mmcv FFN)."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.1):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(hidden, dim), nn.Dropout(dropout))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.net(x)


