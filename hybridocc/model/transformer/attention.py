"""Spatial cross-attention (SurroundOcc/BEVFormer semantics) over sparse or dense voxel queries.

Every query owns one reference point (its voxel centre), projected into every camera, and optionally
A more anchors (``anchors`` = 1 + A: BEVFormer's pillar anchors on SurroundOcc's voxel queries), each with
its own deformable points. Each visible (query, camera) pair attends to that camera's feature map(s) with
multi-scale deformable attention, and the results are averaged over the cameras that see the voxel.
Invisible queries receive zeros (then the residual keeps them unchanged). By default the pairs attend unpadded, on a mosaic of the cameras' maps
(``MSDeformableAttention3D.forward_packed``); the plain form re-batches the visible queries of each
(batch, camera) with ONE padded gather (``SpatialCrossAttention.packed = False``; same values).

The re-batching depends only on the level's queries and cameras, not on the layer: a level builds one
:class:`RebatchPlan` (its one host read: the longest group) and every SCA layer of the level reuses it.
Feature-map shapes travel as Python ``(h, w)`` pairs, so no layer reads a tensor back to the host.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from torch import Tensor, nn

from hybridocc.geometry import CameraViews, project_points
from hybridocc.ops import deform_attn_init_, level_shapes, ms_deform_attn, scatter_mean
from hybridocc.ops.ms_deform_attn import transpose12


class MSDeformableAttention3D(nn.Module):
    """Deformable attention core without output projection / residual (SpatialCrossAttention does them).

    dim = num_heads x head_dim. Offsets are in pixels of each level and divided by (W_l, H_l).

    anchors: reference points per query (1: SurroundOcc's). With D anchors every head and level has
    D x num_points sampling points, the first num_points around anchor 0, the next around anchor 1, ...
    (BEVFormer's split of the points over its pillar anchors, with num_points per anchor); each anchor's
    offsets start from the same Deformable-DETR pattern. The softmax runs over all of a head's points.
    """

    def __init__(self, dim: int, num_heads: int = 8, num_levels: int = 1, num_points: int = 4, chunk_size: int = 32768,
                 anchors: int = 1):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed dim {dim} is not divisible by num_heads {num_heads}")
        if anchors < 1:
            raise ValueError(f"MSDeformableAttention3D: anchors must be >= 1, got {anchors}")
        self.dim, self.num_heads, self.num_levels, self.num_anchors = dim, num_heads, num_levels, anchors
        self.points_per_anchor = num_points
        self.num_points = num_points * anchors  # per head and level, over all anchors
        self.chunk_size = chunk_size
        self.value_proj = nn.Linear(dim, dim)
        self.sampling_offsets = nn.Linear(dim, num_heads * num_levels * self.num_points * 2)
        self.attention_weights = nn.Linear(dim, num_heads * num_levels * self.num_points)
        deform_attn_init_(self.sampling_offsets, self.attention_weights, num_heads, num_levels, self.num_points)
        if anchors > 1:  # each anchor's points start where a one-anchor layer's would
            with torch.no_grad():
                bias = self.sampling_offsets.bias.view(num_heads, num_levels, anchors, num_points, 2)
                bias.copy_(bias[:, :, :1].clone().expand_as(bias))
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)

    def forward(self, query: Tensor, reference: Tensor, value: Tensor,
                spatial_shapes: Sequence[tuple[int, int]] | Tensor) -> Tensor:
        """query (G, L, C); reference (G, L, 2) normalised (x, y), or (G, L, D, 2) for D = ``anchors`` > 1;
        value (G, S, C) flattened levels;
        spatial_shapes: num_levels pairs (h, w) (a (num_levels, 2) tensor is read back once) -> (G, L, C)."""
        shapes = level_shapes(spatial_shapes)
        g = query.shape[0]
        m = self.num_heads
        v = self.value_proj(value).view(g, value.shape[1], m, self.dim // m)  # (G, S, D) -> (G, S, M, D/M)
        locations, weights = self._locations_weights(query, reference, shapes)
        return ms_deform_attn(v, shapes, locations, weights, chunk_size=self.chunk_size)

    def forward_packed(self, query: Tensor, reference: Tensor, group: Tensor, value: Tensor,
                       spatial_shapes: Sequence[tuple[int, int]] | Tensor) -> Tensor:
        """The same attention for V (query, map group) pairs without padding: query (V, C); reference (V, 2)
        normalised (x, y) in the pair's group ((V, D, 2) with D = ``anchors`` > 1); group (V,) long in [0, G);
        value (G, S, C) -> (V, C).

        The G groups' maps of each level are stacked into one (G·(h+2), w) mosaic, each map between two
        zero rows, and a pair's sampling rows are moved into its group's band: a row clamped into [-1, h]
        (beyond it bilinear reads only zero rows, also in the per-group form) keeps every tap inside the
        band, so the values (and gradients) are those of :meth:`forward` on the padded (G, L) batch, to
        rounding. The work is V pairs instead of G x max-per-group (nuScenes: 25 % less at every level).
        Pairs sorted by group keep each chunk's reads within one map (cache locality)."""
        shapes = level_shapes(spatial_shapes)
        pair_ref = self._reference_shape(query.shape[0])
        if query.dim() != 2 or tuple(reference.shape) != pair_ref or group.shape != query.shape[:1]:
            want = str(self._reference_shape("V")).replace("'", "")
            raise ValueError(f"MSDeformableAttention3D.forward_packed: need query (V, C), reference {want}, "
                             f"group (V,); got {tuple(query.shape)}, {tuple(reference.shape)}, {tuple(group.shape)}")
        g = value.shape[0]
        m, md = self.num_heads, self.dim
        locations, weights = self._locations_weights(query.unsqueeze(0), reference.unsqueeze(0), shapes)
        # (1, V, M, L, P, 2): y of each level -> the pair's band of that level's mosaic
        x, y = locations.unbind(-1)
        hs = self._level_heights(shapes, locations)  # (L, 1) float: h_l
        rows = (y * hs - 0.5).clamp(min=-1.0).clamp_max(hs)  # pixel rows of the own map, clamped into [-1, h]
        band_top = group.to(locations.dtype).view(1, -1, 1, 1, 1) * (hs + 2.0) + 1.0  # (1, V, 1, L, 1)
        y = (rows + band_top + 0.5) / (hs + 2.0) / g
        # the mosaic in the layout and dtype ms_deform_attn samples ((1, M·D, S') memory: no copy there):
        # the projected value transposed once per group map (blocked), then its rows into the bands
        v = transpose12(self.value_proj(value))  # (G, S, D) -> (G, D, S)
        dtype = torch.promote_types(torch.promote_types(v.dtype, locations.dtype), weights.dtype)
        mosaic_shapes = [(g * (h + 2), w) for h, w in shapes]
        mosaic = v.new_zeros(md, sum(hm * w for hm, w in mosaic_shapes), dtype=dtype)  # (M·D, S')
        start = 0
        for (h, w), part in zip(shapes, v.split([h * w for h, w in shapes], dim=2)):
            bands = mosaic[:, start:start + g * (h + 2) * w].view(md, g, h + 2, w)
            bands[:, :, 1:h + 1] = part.view(g, md, h, w).transpose(0, 1)  # (G, M·D, h, w) -> (M·D, G, h, w)
            start += g * (h + 2) * w
        value_m = mosaic.view(1, m, md // m, -1).permute(0, 3, 1, 2)  # (1, S', M, D/M) view
        # chunks of about one group's pairs: a chunk then reads ~1 map of the mosaic per sweep over its
        # points (V4 of nuScenes, 108k pairs, 6 x 120x200, bf16 autocast: SCA 255 ms padded; packed in
        # chunks of 4k / 8k / 16k / 32k / all pairs 232 / 199 / 193 / 198 / 297 ms)
        chunk = min(self.chunk_size, max(4096, -(-query.shape[0] // g)))
        out = ms_deform_attn(value_m, mosaic_shapes, torch.stack([x, y], dim=-1), weights, chunk_size=chunk)
        return out[0]  # (1, V, C) -> (V, C)

    def _level_heights(self, shapes: Sequence[tuple[int, int]], like: Tensor) -> Tensor:
        """(L, 1) [h_l] in ``like``'s dtype and device (cached, see _level_constant)."""
        return self._level_constant("heights", shapes, like, lambda: [[float(h)] for h, _ in shapes], (-1, 1))

    def _locations_weights(self, query: Tensor, reference: Tensor, shapes: list[tuple[int, int]]
                           ) -> tuple[Tensor, Tensor]:
        """query (G, Lq, C), reference (G, Lq, 2) or (G, Lq, D, 2) -> sampling locations (G, Lq, M, L, P, 2)
        normalised per level, attention weights (G, Lq, M, L, P) (softmax over levels x points); P counts the
        points of all D anchors, anchor-major."""
        g, lq, _ = query.shape
        m, nl, p, d = self.num_heads, self.num_levels, self.num_points, self.num_anchors
        want = self._reference_shape(g, lq)
        if tuple(reference.shape) != want:
            raise ValueError(f"MSDeformableAttention3D: built for {d} anchor(s), reference must be {want}, got "
                             f"{tuple(reference.shape)}")
        offsets = self.sampling_offsets(query).view(g, lq, m, nl, p, 2)  # (G, Lq, M·L·P·2) -> (G, Lq, M, L, P, 2)
        # (G, Lq, M·L·P) -> (G, Lq, M, L·P), softmax over levels x points -> (G, Lq, M, L, P)
        logits = self.attention_weights(query).view(g, lq, m, nl * p)
        # softmax over levels x points along a middle axis of (G, M, L·P, Lq): on CPU a softmax over a
        # trailing axis of 4-32 is ~10x slower. In float32 also under bf16 autocast, the weights back in the
        # projection's dtype; (G, M, L·P, Lq) -> (G, Lq, M, L, P) is a view (the kernel's own layout).
        weights = logits.permute(0, 2, 3, 1).softmax(2, dtype=torch.promote_types(logits.dtype, torch.float32))
        weights = weights.to(logits.dtype).permute(0, 3, 1, 2).unflatten(3, (nl, p))
        if len(shapes) != nl:
            raise ValueError(f"MSDeformableAttention3D: built for {nl} feature levels, spatial_shapes has {len(shapes)}")
        # offsets in pixels of level l -> normalised: reference + (x / W_l, y / H_l), one fused op
        scale = self._offset_scale(shapes, reference)  # (L, 1, 2)
        anchors = reference if d > 1 else reference.unsqueeze(2)  # (G, Lq, D, 2)
        # anchor a's points (G, Lq, M, L, a, P/D, 2) around anchors[:, :, a] -> (G, Lq, M, L, P, 2)
        locations = torch.addcmul(anchors[:, :, None, None, :, None, :], offsets.unflatten(4, (d, p // d)),
                                  scale.unsqueeze(1)).flatten(4, 5)
        return locations, weights

    def _reference_shape(self, *lead) -> tuple:
        """The reference points' shape after the ``lead`` dims: (..., 2), or (..., D, 2) with D > 1 anchors."""
        return (*lead, 2) if self.num_anchors == 1 else (*lead, self.num_anchors, 2)

    def _offset_scale(self, shapes: Sequence[tuple[int, int]], like: Tensor) -> Tensor:
        """(L, 1, 2) [1 / W_l, 1 / H_l] in ``like``'s dtype and device, made once per feature-map shapes (a
        small cache on the module, not state: no host -> device copy per forward)."""
        return self._level_constant("scale", shapes, like, lambda: [[1.0 / w, 1.0 / h] for h, w in shapes], (-1, 1, 2))

    def _level_constant(self, kind: str, shapes: Sequence[tuple[int, int]], like: Tensor, rows, view: tuple[int, ...]
                        ) -> Tensor:
        """The per-level constant ``kind`` (``rows()``: nested Python floats, viewed as ``view``) in ``like``'s
        dtype and device, made once per (kind, shapes, device, dtype) and kept in a small module cache."""
        key = (kind, tuple(shapes), like.device, like.dtype)
        cache = self.__dict__.setdefault("_scale_cache", {})
        if key not in cache:
            if len(cache) > 16:  # many image sizes (e.g. multi-scale tests): keep the cache small
                cache.clear()
            cache[key] = torch.tensor(rows(), dtype=like.dtype).view(*view).to(like.device)
        return cache[key]


def rebatch_visible(query_batch: Tensor, visible: Tensor, num_groups_per_batch: int, batch_size: int):
    """Group (query, camera) pairs by (batch, camera) with one padded index tensor.

    query_batch (M,) long; visible (M, N) bool. Returns
    pair_query (V,) long, pair_cam (V,), group (V,) = b*N + n, slot (V,) position in its group,
    padded (G=B*N, L_max) long query rows (0 where padding), pad_mask (G, L_max) bool (True = real).
    Host syncs: the ``nonzero`` of ``visible`` and the read of L_max (the padded width), one each.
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


@dataclass
class RebatchPlan:
    """The (batch, camera) re-batching of one level's M queries, shared by all SCA layers of the level.

    q_idx, cam, group, slot (V,) long: the V visible (query, camera) pairs, their group b*N + n and
    position in it; padded (G, L) long query rows and pad_mask (G, L) bool (True = real), G = B*N;
    ref (G, L, 2): each pair's reference point in its camera (0 at padding; (G, L, D, 2) with D anchors);
    num_queries M. The same pairs sorted by group (for the unpadded attention): pair_query, pair_group (V,)
    long, pair_ref (V, 2) (or (V, D, 2)).
    """

    q_idx: Tensor
    cam: Tensor
    group: Tensor
    slot: Tensor
    padded: Tensor
    pad_mask: Tensor
    ref: Tensor
    num_queries: int
    pair_query: Tensor
    pair_group: Tensor
    pair_ref: Tensor

    @classmethod
    def build(cls, query_batch: Tensor, ref_uv: Tensor, visible: Tensor, num_cams: int, batch_size: int) -> "RebatchPlan":
        """query_batch (M,); ref_uv (M, N, 2) normalised, or (M, N, D, 2) with D anchors; visible (M, N) bool
        (the pair is visible when anchor 0, the voxel centre, is) -> the plan (see rebatch_visible)."""
        if visible.dim() != 2 or visible.shape[1] != num_cams or query_batch.shape != visible.shape[:1]:
            raise ValueError(f"RebatchPlan: visible must be (M, {num_cams}) with query_batch (M,), got "
                             f"{tuple(visible.shape)} and {tuple(query_batch.shape)}")
        if ref_uv.shape[:2] != visible.shape or ref_uv.shape[-1] != 2 or ref_uv.dim() not in (3, 4):
            raise ValueError(f"RebatchPlan: ref_uv must be {(*visible.shape, 2)} or {(*visible.shape, 'D', 2)}, "
                             f"got {tuple(ref_uv.shape)}")
        q_idx, cam, group, slot, padded, pad_mask = rebatch_visible(query_batch, visible, num_cams, batch_size)
        ref = ref_uv.new_zeros(padded.shape + ref_uv.shape[2:])  # (G, L, 2) or (G, L, D, 2)
        pair_ref = ref_uv[q_idx, cam]  # (V, 2) or (V, D, 2)
        ref[group, slot] = pair_ref
        order = torch.sort(group, stable=True).indices  # group-major, slot order within a group
        return cls(q_idx, cam, group, slot, padded, pad_mask, ref, int(visible.shape[0]),
                   q_idx[order], group[order], pair_ref[order])


class SpatialCrossAttention(nn.Module):
    """SCA: camera-visibility re-batching + deformable attention + camera averaging + out-proj + residual."""

    def __init__(self, dim: int, num_heads: int = 8, num_levels: int = 1, num_points: int = 4,
                 dropout: float = 0.1, chunk_size: int = 32768, anchors: int = 1):
        super().__init__()
        self.deform = MSDeformableAttention3D(dim, num_heads, num_levels, num_points, chunk_size, anchors)
        self.packed = True
        """Attend the visible pairs unpadded (``MSDeformableAttention3D.forward_packed``); False: the
        (B·N, max visible) padded batch (same values to rounding; kept as the plain form)."""
        self.output_proj = nn.Linear(dim, dim)
        self.dropout = nn.Dropout(dropout)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query: Tensor, query_batch: Tensor, ref_uv: Tensor | None, visible: Tensor | None,
                value: Tensor, spatial_shapes: Sequence[tuple[int, int]] | Tensor, batch_size: int,
                plan: RebatchPlan | None = None) -> Tensor:
        """query (M, C); query_batch (M,); ref_uv (M, N, 2) normalised ((M, N, D, 2) with D anchors);
        visible (M, N) bool;
        value (B, N, S, C) per-camera flattened features; spatial_shapes: (h, w) per level -> (M, C).

        plan: the level's RebatchPlan (then ref_uv / visible are not read); built here when None.
        No branch on the data: a query no camera sees gets zeros, also when none is seen at all."""
        m, c = query.shape
        n = value.shape[1]
        if plan is None:
            if ref_uv is None or visible is None:
                raise ValueError("SpatialCrossAttention: pass ref_uv and visible, or a RebatchPlan")
            plan = RebatchPlan.build(query_batch, ref_uv, visible, n, batch_size)
        if plan.num_queries != m or plan.padded.shape[0] != batch_size * n:
            raise ValueError(f"SpatialCrossAttention: the plan is for {plan.num_queries} queries and "
                             f"{plan.padded.shape[0]} (batch, camera) groups, got {m} queries and {batch_size * n}")
        out = query.new_zeros(m, c)
        if m > 0 and self.packed:
            attn = self.deform.forward_packed(query[plan.pair_query], plan.pair_ref, plan.pair_group,
                                              value.reshape(batch_size * n, *value.shape[2:]), spatial_shapes)  # (V, C)
            out = scatter_mean(attn.to(out.dtype), plan.pair_query, m)  # mean over each query's visible pairs
        elif m > 0:
            q_in = query[plan.padded] * plan.pad_mask.unsqueeze(-1)  # (M, C) -> (G, L, C), 0 at padding
            attn = self.deform(q_in, plan.ref, value.reshape(batch_size * n, *value.shape[2:]), spatial_shapes)  # (B, N, S, C) -> (B·N, S, C)
            # mean over the cameras that see each query (its visible pairs); unseen queries stay 0
            out = scatter_mean(attn[plan.group, plan.slot].to(out.dtype), plan.q_idx, m)
        return self.dropout(self.output_proj(out)) + query


def project_queries(centers: Tensor, query_batch: Tensor, views: CameraViews, anchor_z: Sequence[float] = ()):
    """centers (M, 3) grid-frame metres, query_batch (M,), views (B cameras sets of N) -> (uv (M, N, 2),
    visible (M, N)).

    Each query is projected with ITS OWN batch element's cameras (SurroundOcc used element 0 for all).
    anchor_z: A heights (grid-frame metres); then uv is (M, N, 1 + A, 2): the centre, then the point of the
    query's column (x, y) at each height. visible is the centre's.
    """
    mats = views.grid2img[query_batch]  # (M, N, 4, 4)
    points = centers.unsqueeze(1)  # (M, 1, 3)
    if len(anchor_z):
        heights = torch.tensor(list(anchor_z), dtype=centers.dtype, device=centers.device)  # (A,)
        column = torch.cat([centers[:, None, :2].expand(-1, len(heights), 2),
                            heights.view(1, -1, 1).expand(centers.shape[0], -1, 1)], dim=2)  # (M, A, 3)
        points = torch.cat([points, column], dim=1)  # (M, 1 + A, 3)
    uv, _, visible = project_points(points, mats, views.image_hw)  # (M, K, 3) -> (M, N, K, ·)
    uv = uv.to(centers.dtype)
    return (uv[:, :, 0] if not len(anchor_z) else uv), visible[:, :, 0]


def flatten_levels(feats: list[Tensor]) -> tuple[Tensor, tuple[tuple[int, int], ...]]:
    """feats: list of (B, N, C, H_l, W_l) -> (value (B, N, S, C), spatial_shapes: L Python pairs (H_l, W_l))."""
    shapes = tuple((int(f.shape[-2]), int(f.shape[-1])) for f in feats)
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


