"""HybridOcc (paper §III): backbone + FPN, coarse-to-fine Transformer branch, NeRF branch, hybrid proposals.

Data flow for one batch (levels l = 1..4, coarse -> fine, level l attends FPN map X_l):

    V1: dense queries -> SCA layers -> O_1 = h(Q_1)
    for l = 2..4:
        O_exp,l = children of V_{l-1} voxels with 1 - p_empty >= θ
        NeRF (training): rays through LiDAR pixels, occupancy-aware samples guided by O_{l-1},
                         rendered depth (SILog) + occupancy BCE at voxel centres of V_l
        O_imp,l = max over cameras of the field's occupancy at V_l voxel centres, >= θ
        Q_l,s   = Q[O_imp,l] ∪ Q[O_exp,l]  (optional cap: the most confident first)
        SCA + sparse 3D conv over Q_l,s; O_l = h(Q_l,s + up(Q_{l-1,s}))

Ablations (config switches): no NeRF (O_imp = ∅, no L_imp), no Transformer (NeRF-only volume: V4
queries = O_imp,4, semantic features = image features of X_4 bilinearly sampled at the projected voxel
centre, averaged over the cameras that see it), no sparse conv, sampler, points per ray, field.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybridocc.data.batch import OccBatch
from hybridocc.geometry import VoxelGrid
from hybridocc.losses import multiscale_labels
from hybridocc.model.outputs import HybridOccOutput, LevelPrediction, ProposalStats, dense_prediction
from hybridocc.model.transformer import QuerySet, TransformerLevel, cap_mask, project_queries, rebatch_visible
from hybridocc.model.transformer.level import OccupancyHead
from hybridocc.model.transformer.queries import select_children
from hybridocc.ops import scatter_mean


def backbone_param_names(encoder: nn.Module, prefix: str = "encoder") -> set[str]:
    """Names (as seen from the model) of the image-backbone parameters; they get the backbone lr multiplier."""
    return {f"{prefix}.backbone.{n}" for n, _ in encoder.backbone.named_parameters()}


class ProjectedFeatureHead(nn.Module):
    """Semantic head of the NeRF-only ablation: image features at the projected voxel centre.

    feature(v) = mean over cameras that see v of bilinear X_l(project(v)), + MLP(normalised centre);
    logits = h(feature).
    """

    def __init__(self, in_channels: int, dim: int, num_classes: int):
        super().__init__()
        self.transfer = nn.Sequential(nn.Conv2d(in_channels, dim, 1), nn.ReLU(inplace=True))
        self.pos = nn.Sequential(nn.Linear(3, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.head = OccupancyHead(dim, num_classes)

    def forward(self, feats: Tensor, qs: QuerySet, lidar2img: Tensor, image_hw) -> Tensor:
        b, n = feats.shape[:2]
        x = self.transfer(feats.flatten(0, 1))  # (B*N, D, h, w)
        out = x.new_zeros(qs.size, x.shape[1])
        if qs.size:
            uv, visible = project_queries(qs.centers(), qs.batch, lidar2img, image_hw)
            if bool(visible.any()):
                q_idx, cam, group, slot, padded, _ = rebatch_visible(qs.batch, visible, n, b)
                grid = uv.new_zeros(padded.shape + (2,))
                grid[group, slot] = uv[q_idx, cam]
                sampled = F.grid_sample(x, grid.unsqueeze(2) * 2 - 1, align_corners=False)  # (G, D, L, 1)
                out = scatter_mean(sampled[..., 0].permute(0, 2, 1)[group, slot].to(out.dtype), q_idx, qs.size)
        return self.head(out + self.pos(qs.normalized()))


class HybridOcc(nn.Module):
    """The assembled model. Built by :func:`hybridocc.model.build.build_model`; takes built parts.

    encoder: images (B, N, 3, H, W) -> list of L maps (B, N, C, h_l, w_l), coarsest first.
    levels: 4 TransformerLevel modules (V1 dense) or None (no-Transformer ablation).
    nerf: a NerfBranch for V2..V4 or None (no-NeRF ablation).
    grids: the 4 level grids, coarse -> fine.
    """

    def __init__(self, encoder: nn.Module, grids: list[VoxelGrid], levels: nn.ModuleList | None,
                 nerf: nn.Module | None, num_classes: int, threshold: float = 0.5,
                 max_queries: tuple[int, ...] = (0, 0, 0, 0), nerf_only_head: nn.Module | None = None):
        super().__init__()
        if levels is None and nerf is None:
            raise ValueError("HybridOcc needs the Transformer branch, the NeRF branch, or both")
        if levels is None and nerf_only_head is None:
            raise ValueError("the no-Transformer ablation needs a nerf_only_head")
        self.encoder, self.levels, self.nerf, self.nerf_only_head = encoder, levels, nerf, nerf_only_head
        self.grids, self.num_classes, self.threshold = list(grids), num_classes, threshold
        self.max_queries = tuple(max_queries)

    # ------------------------------------------------------------------------------------ helpers
    def backbone_param_names(self) -> set[str]:
        return backbone_param_names(self.encoder)

    def _nerf_level(self, l: int, feats: Tensor, batch: OccBatch, guide: Tensor | None, gt: Tensor | None):
        """NeRF branch at V_l: (training output or None, fused implicit occupancy (B, X, Y, Z) or None).

        The spherical feature maps are built once and shared by the training rays and the proposals.
        """
        if self.nerf is None:
            return None, None
        sphere = self.nerf.build_sphere(feats, batch.cam2img, batch.image_hw)
        train_out = None
        if self.training:
            train_out = self.nerf.forward_level(
                l - 1, feats, batch.cam2img, batch.lidar2cam, batch.image_hw, batch.depth, guide=guide,
                guide_grid=self.grids[l - 1] if guide is not None else None, grid=self.grids[l], bce_labels=gt,
                sphere=sphere)
        with torch.no_grad():
            implicit = self.nerf.propose(l - 1, feats, batch.cam2img, batch.lidar2cam, batch.image_hw,
                                         self.grids[l], sphere=sphere).float()
        return train_out, implicit

    def _level_gt(self, batch: OccBatch, l: int) -> Tensor | None:
        if batch.voxels is None:
            return None
        factor = 2 ** (len(self.grids) - 1 - l)
        return batch.voxels if factor == 1 else multiscale_labels(batch.voxels, factor)

    # ------------------------------------------------------------------------------------ forward
    def forward(self, batch: OccBatch) -> HybridOccOutput:
        feats = self.encoder(batch.images)
        if len(feats) < len(self.grids):
            raise ValueError(f"encoder gave {len(feats)} feature levels, the model needs {len(self.grids)}")
        b = batch.batch_size
        out = HybridOccOutput(levels=[], nerf=[], proposals=[], implicit=[])
        if self.levels is None:
            return self._forward_nerf_only(batch, feats, out)
        prev: tuple[Tensor, QuerySet] | None = None
        for l, grid in enumerate(self.grids):
            if l == 0:
                qs = QuerySet.dense(grid, b, feats[0].device)
            else:
                coarse = out.levels[-1].occupancy_dense()  # (B, X', Y', Z'), detached
                occupied = coarse >= self.threshold
                explicit = select_children(occupied, grid)
                score = grid.upsample_mask(coarse)
                gt = self._level_gt(batch, l) if self.training else None
                nerf_out, implicit_p = self._nerf_level(l, feats[l], batch, occupied, gt)
                implicit = implicit_p >= self.threshold if implicit_p is not None else torch.zeros_like(explicit)
                if implicit_p is not None:
                    score = torch.maximum(score, implicit_p)
                mask = cap_mask(explicit | implicit, score, self.max_queries[l])
                qs = QuerySet.from_mask(mask, grid)
                out.nerf.append(nerf_out)
                out.implicit.append(implicit_p)
                out.proposals.append(ProposalStats(int(explicit.sum()), int(implicit.sum()), qs.size,
                                                   b * grid.num_voxels))
            feat, logits = self.levels[l](feats[l], qs, batch.lidar2img, batch.image_hw, prev)
            out.levels.append(LevelPrediction(qs, logits))
            prev = (feat, qs)
        return out

    def _forward_nerf_only(self, batch: OccBatch, feats: list[Tensor], out: HybridOccOutput) -> HybridOccOutput:
        guide = None
        out.levels.append(None)
        for l in range(1, len(self.grids)):
            gt = self._level_gt(batch, l) if self.training else None
            nerf_out, p = self._nerf_level(l, feats[l], batch, guide, gt)
            implicit = p >= self.threshold
            out.nerf.append(nerf_out)
            out.implicit.append(p)
            guide = implicit
            if l < len(self.grids) - 1:
                out.levels.append(None)
                out.proposals.append(ProposalStats(0, int(implicit.sum()), 0, implicit.numel()))
                continue
            mask = cap_mask(implicit, p, self.max_queries[l])
            qs = QuerySet.from_mask(mask, self.grids[l])
            out.proposals.append(ProposalStats(0, int(implicit.sum()), qs.size, implicit.numel()))
            logits = self.nerf_only_head(feats[l], qs, batch.lidar2img, batch.image_hw)
            out.levels.append(LevelPrediction(qs, logits))
        return out


class SurroundOccModel(nn.Module):
    """The SurroundOcc baseline with the same interface as HybridOcc (forward(batch) -> HybridOccOutput)."""

    def __init__(self, encoder: nn.Module, volume: nn.Module, grids: list[VoxelGrid], num_classes: int):
        super().__init__()
        self.encoder, self.volume, self.grids, self.num_classes = encoder, volume, list(grids), num_classes
        self.nerf = None

    def backbone_param_names(self) -> set[str]:
        return backbone_param_names(self.encoder)

    def forward(self, batch: OccBatch) -> HybridOccOutput:
        feats = self.encoder(batch.images)
        logits = self.volume(feats, batch.lidar2img, batch.image_hw)
        return HybridOccOutput(levels=[dense_prediction(x, g) for x, g in zip(logits, self.grids)])
