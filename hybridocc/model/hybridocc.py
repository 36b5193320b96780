"""HybridOcc (paper §III): backbone + FPN, coarse-to-fine Transformer branch, an implicit branch (NeRF),
hybrid proposals.

Data flow for one batch (levels l = 0..3 are V1..V4, coarse -> fine; level l attends FPN map X_l):

    batch = collate(samples): images, views (CameraViews), depth, labels (the label pyramid V1..V4)
    V1: dense queries -> SCA layers -> O_1 = h(Q_1)
    for l = V2..V4:
        O_exp,l = children of V_{l-1} voxels with 1 - p_empty >= θ        (guide = that occupancy)
        branch(l, X_l, views, grid_l, guide, targets_l) -> occupancy, loss terms, diagnostics
            (NeRF: training rays through LiDAR pixels, samples from the branch's sampler, SILog + BCE;
             occupancy = max over cameras of the field's occupancy at V_l voxel centres)
        O_imp,l = occupancy >= θ
        Q_l,s   = Q[O_imp,l] ∪ Q[O_exp,l]  (optional cap: explicit voxels first, then implicit-only by score)
        (model.nerf.query_prior: each query's initial embedding also reads the branch's occupancy at its voxel)
        SCA + sparse 3D conv over Q_l,s; O_l = h(Q_l,s + up(Q_{l-1,s}))
    -> HybridOccOutput.levels: 4 LevelOutput (prediction, proposals, stats, branch loss, diagnostics)
    criterion: L = Σ_l α_l CE_l + β Σ_l α_l branch_loss_l

Ablations (config switches): no NeRF (O_imp = ∅, no L_imp), no Transformer (NeRF-only volume: V4
queries = O_imp,4, semantic features = image features of X_4 bilinearly sampled at the projected voxel
centre, averaged over the cameras that see it), no sparse conv, sampler, points per ray, field.
Diagnostics of the union (``model.nerf.oracle``, ``model.nerf.train_proposals``): O_imp replaced by the GT
occupancy of the level, exact or degraded to a given recall / precision (``oracle_occupancy``); O_imp left out
of the training queries.
"""

from __future__ import annotations

import hashlib
import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybridocc.data.batch import OccBatch
from hybridocc.geometry import CameraViews, VoxelGrid
from hybridocc.model.outputs import (
    DepthDistribution,
    HybridOccOutput,
    ImplicitBranch,
    LevelOutput,
    LevelPrediction,
    LevelTargets,
    OccupancyGuide,
    ProposalStats,
    dense_prediction,
)
from hybridocc.model.transformer import QuerySet, TransformerLevel, cap_mask, project_queries, rebatch_visible
from hybridocc.model.transformer.depth_cue import DepthDistributionHead, voxel_depth_evidence
from hybridocc.model.transformer.level import OccupancyHead
from hybridocc.model.transformer.queries import select_children
from hybridocc.ops import scatter_mean
from hybridocc.ops.graph import attach


def backbone_param_names(encoder: nn.Module, prefix: str = "encoder") -> set[str]:
    """Names (as seen from the model) of the image-backbone parameters; they get the backbone lr multiplier."""
    return {f"{prefix}.backbone.{n}" for n, _ in encoder.backbone.named_parameters()}


def union_proposals(explicit: Tensor, implicit: Tensor, score: Tensor, cap: int, explicit_first: bool = True) -> Tensor:
    """Q_l,s mask = O_exp ∪ O_imp (B, X, Y, Z) bool, at most ``cap`` per sample (0 = no cap). A binding cap
    keeps the highest ``score`` first (score (B, X, Y, Z) in [0, 1]: max of the coarse and the implicit
    occupancy); with ``explicit_first`` every explicit voxel ranks above every implicit-only one, so NeRF
    voxels never push explicit ones out."""
    if explicit_first:
        score = score + 2.0 * explicit.to(score.dtype)
    return cap_mask(explicit | implicit, score, cap)


ORACLES = ("none", "gt", "degraded")
"""``model.nerf.oracle``: O_imp of the union from the branch (none), the GT occupancy (gt) or a degraded GT."""
ORACLE_SEED = 20240517
"""Base seed of the degraded oracle's draws when the model is given none."""


def gt_occupancy(labels: Tensor) -> Tensor:
    """labels (..., X, Y, Z) int (0 empty, 1..254 occupied, 255 ignore) -> (..., X, Y, Z) bool occupied."""
    return (labels > 0) & (labels != 255)


def oracle_seed(*parts) -> int:
    """A 63-bit generator seed from ``parts`` (ints / strings), the same in every process and Python run."""
    digest = hashlib.sha256(repr(tuple(parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


def degrade_occupancy(labels: Tensor, recall: float, precision: float, generator: torch.Generator) -> Tensor:
    """One sample's GT occupancy with misses and false positives: labels (X, Y, Z) int -> (X, Y, Z) bool.

    Every GT-occupied voxel is kept with probability ``recall`` (independently); then round(kept · (1 - p) / p)
    false positives (p = ``precision``) are drawn uniformly without replacement among the GT-empty voxels
    (label 0; all of them if fewer), so the expected recall is ``recall`` and the precision ``precision``.
    Ignored voxels (255) are never proposed. Draws on the CPU from ``generator`` (a CPU generator)."""
    if not (0.0 < float(recall) <= 1.0 and 0.0 < float(precision) <= 1.0):
        raise ValueError(f"degrade_occupancy: recall and precision must be in (0, 1], got {recall}, {precision}")
    occupied = gt_occupancy(labels).cpu()
    empty = (labels == 0).cpu()
    keep = occupied & (torch.rand(occupied.shape, generator=generator) < float(recall))
    kept = int(keep.sum())
    free = empty.reshape(-1).nonzero(as_tuple=True)[0]
    num_fp = min(int(math.floor(kept * (1.0 - float(precision)) / float(precision) + 0.5)), int(free.numel()))
    out = keep.reshape(-1)
    if num_fp > 0:
        out[free[torch.randperm(int(free.numel()), generator=generator)[:num_fp]]] = True
    return out.reshape(labels.shape).to(labels.device)


def oracle_occupancy(labels: Tensor, mode: str, recall: float = 1.0, precision: float = 1.0,
                     seeds: Sequence[int] = ()) -> Tensor:
    """The oracle's O_imp of one level: labels (B, X, Y, Z) int -> (B, X, Y, Z) bool. ``gt``: the GT occupancy;
    ``degraded``: :func:`degrade_occupancy` per sample, sample b drawn from a generator seeded with seeds[b]."""
    if mode == "gt":
        return gt_occupancy(labels)
    if mode != "degraded":
        raise ValueError(f"oracle_occupancy: mode must be 'gt' or 'degraded', got {mode!r}")
    if len(seeds) != labels.shape[0]:
        raise ValueError(f"oracle_occupancy: one seed per sample needed, got {len(seeds)} for {labels.shape[0]}")
    return torch.stack([degrade_occupancy(labels[b], recall, precision, torch.Generator().manual_seed(int(s)))
                        for b, s in enumerate(seeds)])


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

    def forward(self, feats: Tensor, qs: QuerySet, views: CameraViews) -> Tensor:
        b, n = feats.shape[:2]
        x = self.transfer(feats.flatten(0, 1))  # (B, N, C, h, w) -> (B*N, C, h, w) -> (B*N, D, h, w)
        out = x.new_zeros(qs.size, x.shape[1])
        if qs.size:
            uv, visible = project_queries(qs.centers(), qs.batch, views)  # (M, N, 2), (M, N)
            # no bool(visible.any()) guard (a host sync): with no visible pair the rows below are empty and
            # the mean is 0, the same as the zeros above
            q_idx, cam, group, slot, padded, _ = rebatch_visible(qs.batch, visible, n, b)
            grid = uv.new_zeros(padded.shape + (2,))  # (G, L, 2)
            grid[group, slot] = uv[q_idx, cam]
            sampled = F.grid_sample(x, grid.unsqueeze(2) * 2 - 1, align_corners=False)  # (G, L, 1, 2) -> (G, D, L, 1)
            # (G, D, L) -> (G, L, D) -> one row per visible (query, camera) pair -> mean over cameras (M, D)
            out = scatter_mean(sampled[..., 0].permute(0, 2, 1)[group, slot].to(out.dtype), q_idx, qs.size)  # (M, D)
        else:  # no voxel: the empty features keep the maps' graph (transfer, encoder: zero gradients, ops.graph)
            out = attach(out, x)
        return self.head(out + self.pos(qs.normalized()))


class HybridOcc(nn.Module):
    """The assembled model. Built by :func:`hybridocc.model.build.build_model`; takes built parts.

    encoder: images (B, N, 3, H, W) -> list of L maps (B, N, C, h_l, w_l), coarsest first.
    transformer: 4 TransformerLevel modules (V1 dense) or None (no-Transformer ablation).
    branch: an ``ImplicitBranch`` (``model.implicit.kind``, e.g. a NerfBranch) for the levels in its
    ``level_ids``, or None (no implicit branch).
    grids: the 4 level grids, coarse -> fine. cap_explicit_first: see ``union_proposals``.
    oracle: "none" | "gt" | "degraded" (``model.nerf.oracle``): at the levels the branch serves, the O_imp
    that enters the union (and its cap score) is the branch's own, the level's GT occupancy, or that GT degraded
    to ``oracle_recall`` / ``oracle_precision`` (one value per sparse level V2..V4; draws seeded from
    ``oracle_seed``, the sample's position, the level and a training-forward counter in training, the sample's
    token in eval). train_proposals: False = O_imp joins the union in eval only (``model.nerf.train_proposals``).
    depth_head: the depth cue's per-pixel distribution on the finest map (``model.transformer.depth_cue``;
    every Transformer level is then built with ``depth_cue``), or None.
    """

    def __init__(self, encoder: nn.Module, grids: list[VoxelGrid], transformer: nn.ModuleList | None,
                 branch: ImplicitBranch | None, num_classes: int, threshold: float = 0.5,
                 max_queries: tuple[int, ...] = (0, 0, 0, 0), nerf_only_head: nn.Module | None = None,
                 cap_explicit_first: bool = True, oracle: str = "none",
                 oracle_recall: Sequence[float] = (1.0, 1.0, 1.0), oracle_precision: Sequence[float] = (1.0, 1.0, 1.0),
                 oracle_seed: int | None = None, train_proposals: bool = True,
                 depth_head: DepthDistributionHead | None = None):
        super().__init__()
        if depth_head is not None and transformer is None:
            raise ValueError("HybridOcc: the depth cue feeds the Transformer's queries; it needs the Transformer")
        if transformer is None and branch is None:
            raise ValueError("HybridOcc needs the Transformer branch, an implicit branch, or both")
        if transformer is None and nerf_only_head is None:
            raise ValueError("the no-Transformer ablation needs a nerf_only_head")
        if oracle not in ORACLES:
            raise ValueError(f"model.nerf.oracle: expected one of {ORACLES}, got {oracle!r}")
        if oracle != "none" and (transformer is None or branch is None):
            raise ValueError(f"model.nerf.oracle={oracle} replaces the implicit proposals of the hybrid union: it "
                             "needs the Transformer branch and an implicit branch (model.transformer.enabled=true, "
                             "model.nerf.enabled=true, model.implicit.kind other than none)")
        for name, values in (("oracle_recall", oracle_recall), ("oracle_precision", oracle_precision)):
            values = tuple(float(v) for v in values)
            if oracle == "degraded" and (len(values) != len(grids) - 1 or not all(0.0 < v <= 1.0 for v in values)):
                raise ValueError(f"model.nerf.{name}={list(values)}: expected {len(grids) - 1} values in (0, 1], one "
                                 f"per sparse level (V2 .. V{len(grids)})")
        self.encoder, self.transformer, self.branch, self.nerf_only_head = encoder, transformer, branch, nerf_only_head
        self.grids, self.num_classes, self.threshold = list(grids), num_classes, threshold
        self.max_queries = tuple(max_queries)
        self.cap_explicit_first = bool(cap_explicit_first)
        self.oracle = oracle
        self.oracle_recall = tuple(float(v) for v in oracle_recall)
        self.oracle_precision = tuple(float(v) for v in oracle_precision)
        self.oracle_seed = ORACLE_SEED if oracle_seed is None else int(oracle_seed)
        self.oracle_calls = 0
        """Training forwards seen by the degraded oracle (each draws anew)."""
        self.train_proposals = bool(train_proposals)
        self.depth_head = depth_head

    def backbone_param_names(self) -> set[str]:
        return backbone_param_names(self.encoder)

    def _run_branch(self, l: int, feats: Tensor, batch: OccBatch, guide: OccupancyGuide | None,
                    diagnose: tuple[int, ...], ray_budget: int | None, depth: DepthDistribution | None = None):
        """The implicit branch at level l, or None where there is none. ``depth``: the depth cue's distribution,
        for a branch whose field reads it (``model.nerf.depth_prior``)."""
        if self.branch is None or l not in self.branch.level_ids:
            return None
        targets = None
        if self.training or l in diagnose:
            labels = batch.labels
            targets = LevelTargets(None if labels is None else labels[l], batch.depth, ray_budget,
                                   None if labels is None else labels[-1])
        if getattr(self.branch, "depth_prior", False):
            return self.branch(l, feats, batch.views, self.grids[l], guide, targets, depth=depth)
        return self.branch(l, feats, batch.views, self.grids[l], guide, targets)

    def forward(self, batch: OccBatch, diagnose: tuple[int, ...] = (), ray_budget: int | None = None) -> HybridOccOutput:
        """batch -> 4 LevelOutput. ``diagnose``: levels at which, also in eval mode, the implicit branch gets
        the batch's depth and renders rays through its valid pixels (``ray_budget`` per camera); e.g. the
        demo's depth panel reads ``levels[-1].rendered``."""
        feats = self.encoder(batch.images)
        if len(feats) < len(self.grids):
            raise ValueError(f"encoder gave {len(feats)} feature levels, the model needs {len(self.grids)}")
        if self.training and batch.voxels is not None and batch.labels is None:
            raise ValueError("OccBatch.labels (the label pyramid) is missing: build batches with data.batch.collate")

        depth = None
        if self.depth_head is not None:
            depth = DepthDistribution(self.depth_head(feats[-1]), self.depth_head.far)

        def run_branch(l: int, guide: OccupancyGuide | None):
            return self._run_branch(l, feats[l], batch, guide, diagnose, ray_budget, depth)

        if self.oracle != "none":
            if batch.labels is None:
                raise ValueError(f"model.nerf.oracle={self.oracle}: the implicit proposals are the batch's GT "
                                 "occupancy, but the batch has no labels (OccBatch.labels, the label pyramid); "
                                 "evaluate with ground truth or set model.nerf.oracle=none")
            if self.training:
                self.oracle_calls += 1

        if self.transformer is None:
            return HybridOccOutput(self._branch_only_levels(feats, batch, run_branch))
        return HybridOccOutput(self._hybrid_levels(feats, batch, run_branch, depth), depth)

    def _hybrid_levels(self, feats: list[Tensor], batch: OccBatch, run_branch,
                       depth: DepthDistribution | None = None) -> list[LevelOutput]:
        """Paper Fig. 2: V1 dense; V_l (l >= 2) over the union of the explicit proposals (children of the
        occupied V_{l-1} voxels) and the implicit branch's proposals. ``depth``: the depth cue's distribution
        (each level's queries then read it at their voxels), or None."""
        b = batch.batch_size
        probability = None if depth is None else depth.logits.float().softmax(dim=2)  # (B, N, D, h, w)
        levels: list[LevelOutput] = []
        prev: tuple[Tensor, QuerySet] | None = None
        for l, grid in enumerate(self.grids):
            level = LevelOutput()
            prior = None  # (M,) the branch's occupancy at the queries (model.nerf.query_prior), else None
            if l == 0:
                qs = QuerySet.dense(grid, b, feats[0].device)
            else:
                coarse = levels[-1].prediction.occupancy_dense()  # (B, X', Y', Z'), detached
                occupied = coarse >= self.threshold
                level.explicit = select_children(occupied, grid)
                score = grid.upsample_mask(coarse)  # (B, X, Y, Z)
                # the coarse occupancy and O_exp travel too: the NeRF branch's candidates=coarse reads the
                # first, its skip_explicit the second
                branch = run_branch(l, OccupancyGuide(occupied, self.grids[l - 1], coarse, level.explicit))
                implicit = torch.zeros_like(level.explicit)
                offered, offered_score = implicit, score
                if branch is not None:
                    implicit = branch.occupancy >= self.implicit_threshold(branch)
                    proposal_score = branch.occupancy
                    self._add_branch(level, branch)
                    if self.oracle != "none":
                        if level.implicit_measured is None:  # the branch's own O_imp stays measurable
                            level.implicit_measured = implicit
                        implicit = self._oracle_mask(l, batch)
                        proposal_score = implicit.to(score.dtype)
                    level.implicit_mask = implicit
                    if self.train_proposals or not self.training:
                        offered, offered_score = implicit, torch.maximum(score, proposal_score)
                selected = union_proposals(level.explicit, offered, offered_score, self.max_queries[l],
                                           self.cap_explicit_first)
                qs = QuerySet.from_mask(selected, grid)
                # counts stay 0-d device tensors (no GPU -> CPU sync per level); readers convert
                level.stats = ProposalStats(level.explicit.sum(), implicit.sum(), qs.size, b * grid.num_voxels)
                if branch is not None and branch.prior is not None:
                    prior = qs.gather_dense(branch.prior)  # (B, X, Y, Z) -> (M,)
            cue = None
            if probability is not None:  # (M, 3) front / inside / seen
                cue = voxel_depth_evidence(probability, qs.centers(), qs.batch, batch.views,
                                           0.5 * max(grid.voxel_size), depth.far)
            # the level refuses a prior (a cue) it was not built for, and a missing one it needs
            feat, logits = self.transformer[l](feats[l], qs, batch.views, prev, prior=prior, cue=cue)
            level.prediction = LevelPrediction(qs, logits)
            levels.append(level)
            prev = (feat, qs)
        return levels

    def _branch_only_levels(self, feats: list[Tensor], batch: OccBatch, run_branch) -> list[LevelOutput]:
        """No-Transformer ablation: the implicit branch alone, each level guided by its own coarser
        proposal; queries (and the projected-feature head) at the finest level only."""
        levels: list[LevelOutput] = []
        guide: OccupancyGuide | None = None
        for l, grid in enumerate(self.grids):
            level = LevelOutput()
            levels.append(level)
            branch = run_branch(l, guide)
            if branch is None:
                continue
            self._add_branch(level, branch)
            implicit = branch.occupancy >= self.implicit_threshold(branch)
            level.implicit_mask = implicit
            guide = OccupancyGuide(implicit, grid, branch.occupancy)  # probability: for candidates=coarse
            selected = 0
            if l == len(self.grids) - 1:
                qs = QuerySet.from_mask(cap_mask(implicit, branch.occupancy, self.max_queries[l]), grid)
                level.prediction = LevelPrediction(qs, self.nerf_only_head(feats[l], qs, batch.views))
                selected = qs.size
            level.stats = ProposalStats(0, implicit.sum(), selected, implicit.numel())
        return levels

    def _oracle_mask(self, l: int, batch: OccBatch) -> Tensor:
        """The oracle's O_imp at model level l (one the branch serves) from the batch's label pyramid."""
        labels = batch.labels[l]
        if self.oracle == "gt":
            return oracle_occupancy(labels, "gt")
        k = l - 1  # the values are V2, V3, V4's
        if self.training:
            import torch.distributed as dist

            rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
            seeds = [oracle_seed(self.oracle_seed, "train", rank, self.oracle_calls, b, l)
                     for b in range(labels.shape[0])]
        else:  # per sample: its token (its position without one), so that evaluations repeat
            metas = list(batch.meta or [])
            seeds = [oracle_seed(self.oracle_seed, "eval", metas[b].token if b < len(metas) and metas[b].token
                                 else b, l) for b in range(labels.shape[0])]
        return oracle_occupancy(labels, "degraded", self.oracle_recall[k], self.oracle_precision[k], seeds)

    def implicit_threshold(self, branch) -> float | Tensor:
        """The threshold of O_imp on ``branch.occupancy``: the branch's own (a 0-d tensor) when it gives one,
        else θ."""
        return self.threshold if branch.threshold is None else branch.threshold

    @staticmethod
    def _add_branch(level: LevelOutput, branch) -> None:
        if branch is not None:
            level.implicit, level.branch_loss, level.diagnostics = branch.occupancy, branch.loss, branch.diagnostics
            level.implicit_measured, level.rendered = branch.measured, branch.rendered


class SurroundOccModel(nn.Module):
    """The SurroundOcc baseline with the same interface as HybridOcc (forward(batch) -> HybridOccOutput)."""

    def __init__(self, encoder: nn.Module, volume: nn.Module, grids: list[VoxelGrid], num_classes: int):
        super().__init__()
        self.encoder, self.volume, self.grids, self.num_classes = encoder, volume, list(grids), num_classes
        self.branch = None

    def backbone_param_names(self) -> set[str]:
        return backbone_param_names(self.encoder)

    def forward(self, batch: OccBatch) -> HybridOccOutput:
        feats = self.encoder(batch.images)
        logits = self.volume(feats, batch.views)
        return HybridOccOutput(levels=[LevelOutput(dense_prediction(x, g)) for x, g in zip(logits, self.grids)])
