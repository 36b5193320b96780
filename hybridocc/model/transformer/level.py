"""One volume level of the coarse-to-fine Transformer branch (paper eq. 1)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from hybridocc.geometry import CameraViews, VoxelGrid
from hybridocc.model.transformer.attention import RebatchPlan, flatten_levels, project_queries
from hybridocc.model.transformer.layers import VoxelEncoderLayer
from hybridocc.model.transformer.queries import QuerySet
from hybridocc.ops.graph import attach


class OccupancyHead(nn.Module):
    """h(.): per-level MLP predicting the semantic classes (class 0 = empty)."""

    def __init__(self, dim: int, num_classes: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, num_classes))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class TransformerLevel(nn.Module):
    """Level l: queries (dense for V1, sparse for V2..V4) attend to X_l of every camera.

    Dense level: learned per-voxel query embeddings. Sparse level: a query is initialised from its parent's
    feature (up(Q_{l-1,s}), a learned "empty parent" vector when the parent was not selected) plus an MLP
    embedding of its normalised voxel centre (+ with ``prior``, an MLP embedding of a per-query scalar in [0, 1],
    the implicit branch's occupancy at the voxel). Output O_l = h(Q_l,s + up(Q_{l-1,s})).

    column_anchors: heights (grid-frame metres) at which every query also samples the images, at the point of
    its own column (x, y), with num_points deformable points per height (``model.transformer.column_anchors``;
    empty: SurroundOcc's one reference point, the voxel centre).

    depth_cue: the initial queries also embed (an MLP whose last layer starts at 0) the depth cue (M, 3) of
    their voxels (``model.transformer.depth_cue``, :mod:`hybridocc.model.transformer.depth_cue`).
    """

    def __init__(self, grid: VoxelGrid, in_channels: int, dim: int, prev_dim: int | None, num_layers: int,
                 num_heads: int, num_points: int, ffn_ratio: int, dropout: float, num_classes: int,
                 num_cams: int, sparse_conv: bool = True, conv_backend: str = "auto", chunk_size: int = 32768,
                 conv_depth: int = 2, prior: bool = False, column_anchors: Sequence[float] = (),
                 depth_cue: bool = False):
        super().__init__()
        self.column_anchors = tuple(float(z) for z in column_anchors)
        self.grid, self.dense = grid, prev_dim is None
        if prior and self.dense:
            raise ValueError("TransformerLevel: the dense first level takes no query prior (no implicit branch there)")
        self.transfer = nn.Sequential(nn.Conv2d(in_channels, dim, 1), nn.ReLU(inplace=True))
        self.cams_embed = nn.Parameter(torch.randn(num_cams, dim))
        if self.dense:
            self.embed = nn.Embedding(grid.num_voxels, dim)
            conv = "dense"
        else:
            self.pos = nn.Sequential(nn.Linear(3, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
            self.up_proj = nn.Linear(prev_dim, dim)
            self.skip_proj = nn.Linear(prev_dim, dim)
            self.empty_parent = nn.Parameter(torch.zeros(prev_dim))
            conv = "sparse" if sparse_conv else None
        self.prior = nn.Sequential(nn.Linear(1, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim)) if prior else None
        self.cue = None
        if depth_cue:  # starts as the level without the cue: the last layer is 0
            self.cue = nn.Sequential(nn.Linear(3, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
            nn.init.zeros_(self.cue[2].weight)
            nn.init.zeros_(self.cue[2].bias)
        self.layers = nn.ModuleList(
            VoxelEncoderLayer(dim, dim * ffn_ratio, num_heads, num_points, 1, dropout, conv, conv_backend, chunk_size,
                              conv_depth, 1 + len(self.column_anchors))
            for _ in range(num_layers)
        )
        self.dim = dim
        self.head = OccupancyHead(dim, num_classes) if num_classes > 0 else None
        self.checkpoint = False
        """Activation checkpointing of each SCA layer in training (``runtime.checkpoint_transformer``)."""

    def value(self, feats: Tensor, camera_ids: Tensor | None = None) -> tuple[Tensor, tuple[tuple[int, int], ...]]:
        """feats (B, N, C_in, h, w) -> value (B, N, h*w, dim) with camera embeddings, spatial_shapes ((h, w),).

        camera_ids (B, N) int64: the trained camera each view is (its embedding); None = view n is camera n."""
        b, n = feats.shape[:2]
        x = self.transfer(feats.flatten(0, 1)).unflatten(0, (b, n))  # (B, N, C, h, w) -> (B·N, ...) -> (B, N, D, h, w)
        value, shapes = flatten_levels([x])
        if camera_ids is None:
            return value + self.cams_embed[:n, None, :], shapes
        return value + self.cams_embed[camera_ids][:, :, None, :], shapes

    def forward(self, feats: Tensor, qs: QuerySet, views: CameraViews,
                prev: tuple[Tensor, QuerySet] | None = None, prior: Tensor | None = None,
                cue: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """feats (B, N, C_in, h, w); qs: this level's queries; views: the batch's cameras; prior (M,) float: the
        queries' prior, exactly when built with ``prior``; cue (M, 3): the queries' depth cue, exactly when built
        with ``depth_cue`` -> (features (M, dim), logits (M, classes) or None when built with num_classes=0)."""
        if (prior is None) != (self.prior is None):
            raise ValueError("TransformerLevel: a level built with prior=True (model.nerf.query_prior) needs the "
                             "queries' prior (M,) and one built without takes none; built with "
                             f"prior={self.prior is not None}, given "
                             f"{'none' if prior is None else tuple(prior.shape)}")
        if prior is not None and tuple(prior.shape) != (qs.size,):
            raise ValueError(f"TransformerLevel: prior must be ({qs.size},), one value per query, got "
                             f"{tuple(prior.shape)}")
        if (cue is None) != (self.cue is None):
            raise ValueError("TransformerLevel: a level built with depth_cue=True (model.transformer.depth_cue) needs "
                             "the queries' depth cue (M, 3) and one built without takes none; built with "
                             f"depth_cue={self.cue is not None}, given {'none' if cue is None else tuple(cue.shape)}")
        if cue is not None and tuple(cue.shape) != (qs.size, 3):
            raise ValueError(f"TransformerLevel: cue must be ({qs.size}, 3), one row per query, got {tuple(cue.shape)}")
        if self.dense:
            if qs.size != qs.batch_size * self.grid.num_voxels:
                raise ValueError("dense level expects QuerySet.dense(...) queries")
            query = self.embed.weight.repeat(qs.batch_size, 1)
            skip = None
        else:
            if prev is None:
                raise ValueError("a sparse level needs the previous level's (features, QuerySet)")
            prev_feat, prev_qs = prev
            rows = qs.parents_in(prev_qs)
            gathered = prev_feat[rows.clamp_min(0)] if prev_feat.shape[0] else prev_feat.new_zeros(rows.shape[0], prev_feat.shape[1])
            parent = torch.where((rows >= 0).unsqueeze(1), gathered, self.empty_parent.expand_as(gathered))
            query = self.up_proj(parent) + self.pos(qs.normalized())
            if self.prior is not None:
                query = query + self.prior(prior.to(query.dtype).unsqueeze(1))  # (M,) -> (M, 1) -> (M, dim)
            skip = self.skip_proj(parent)
        if self.cue is not None:
            query = query + self.cue(cue.to(query.dtype))  # (M, 3) -> (M, dim)
        if qs.size == 0:
            # no query (no coarse voxel over θ and no implicit proposal): nothing to attend. The empty output
            # stays in the graph of what the level uses otherwise (its input maps and every parameter: value
            # projection, camera embeddings, query embeddings, layers, head) through an exact zero, so that
            # each of them gets a gradient (0) in every step whatever the data: DDP needs no search for
            # unused parameters, and which parameters have a gradient does not depend on the proposals.
            empty = attach(feats.new_zeros(0, self.dim), feats, self)
            return empty, (self.head(empty) if self.head is not None else None)
        value, shapes = self.value(feats, views.camera_ids)
        ref_uv, visible = project_queries(qs.centers(), qs.batch, views, self.column_anchors)
        # the camera re-batching is the same for every layer: built once per level (its host syncs included)
        plan = RebatchPlan.build(qs.batch, ref_uv, visible, feats.shape[1], qs.batch_size)
        ckpt = self.checkpoint and self.training and torch.is_grad_enabled()
        for layer in self.layers:
            if ckpt:  # keep only the layer's input; recompute in backward (same dropout masks: RNG preserved)
                query = checkpoint(layer, query, qs, plan, value, shapes, use_reentrant=False)
            else:
                query = layer(query, qs, plan, value, shapes)
        if not torch.is_grad_enabled():  # no backward will recompute a layer: free the cached rulebooks now
            qs.clear_cache()
        if self.head is None:
            return query, None
        out = query if skip is None else query + skip
        return query, self.head(out)
