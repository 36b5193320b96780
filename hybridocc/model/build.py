"""The ONLY place that turns a Config into modules."""

from __future__ import annotations

from torch import nn

from hybridocc.config import Config
from hybridocc.data.batch import NUM_LEVELS
from hybridocc.geometry import VoxelGrid
from hybridocc.model.backbone import (
    FPN,
    TIMM_PRETRAINED,
    BackboneFPN,
    ImageBackbone,
    encoder_max_stride,
    load_encoder_pretrained,
)
from hybridocc.model.criterion import HybridOccCriterion
from hybridocc.model.hybridocc import HybridOcc, ProjectedFeatureHead, SurroundOccModel
from hybridocc.model.nerf import NerfBranch
from hybridocc.model.transformer import TransformerLevel
from hybridocc.model.transformer.depth_cue import DepthDistributionHead
from hybridocc.model.transformer.surroundocc import SurroundOccVolume

NO_IMPLICIT_BRANCH = "none"
"""``model.implicit.kind`` of a model without an implicit branch."""

IMPLICIT_BRANCHES: dict[str, type] = {"nerf": NerfBranch}
"""``model.implicit.kind`` -> the implicit branch class (an ``ImplicitBranch``: ``from_config``, ``needs_depth``);
``none`` (:data:`NO_IMPLICIT_BRANCH`) = no branch. A branch added here needs no other edit to be built, trained
and evaluated."""


def build_grid(cfg: Config) -> VoxelGrid:
    g = cfg.data.grid
    return VoxelGrid(g.lo, g.hi, g.shape)


def build_encoder(cfg: Config) -> BackboneFPN:
    """Backbone (style, DCN stages; ``runtime.channels_last`` / ``checkpoint_backbone``) + FPN + training
    GridMask. ``model.backbone.pretrained``: a file is loaded into backbone + FPN (mmdet/timm/native layouts),
    refusing missing or mismatched BACKBONE tensors unless ``strict_load=false``; its LoadReport summary is
    printed (rank 0) and kept in ``encoder.load_report``. 'timm' = timm's own weights."""
    from hybridocc.data.augment import GridMask

    b, d, r = cfg.model.backbone, cfg.data, cfg.runtime
    from_timm = b.pretrained == TIMM_PRETRAINED
    if from_timm and b.style == "caffe":
        raise ValueError("model.backbone.pretrained=timm gives pytorch-style ImageNet weights (RGB, ImageNet mean/std) "
                         "but model.backbone.style is caffe: set model.backbone.style=pytorch and data.mean/std/to_rgb "
                         "to ImageNet's (as the occ3d preset does), or pass a caffe-style file such as FCOS3D's")
    backbone = ImageBackbone(b.name, b.out_indices, b.frozen_stages, b.norm_eval,
                             TIMM_PRETRAINED if from_timm else None, style=b.style, dcn_stages=b.dcn_stages,
                             channels_last=r.channels_last or cfg.train.bf16 or cfg.eval.bf16,
                             checkpoint=r.checkpoint_backbone, stem=b.stem)
    fpn = FPN(backbone.channels, backbone.strides, b.fpn_channels, max(b.num_levels, len(backbone.channels)))
    grid_mask = GridMask(prob=d.grid_mask_prob) if d.grid_mask else None
    encoder = BackboneFPN(backbone, fpn, grid_mask, infer_chunk_mpix=r.infer_chunk_mpix)
    if b.pretrained and not from_timm:
        encoder.load_report = load_encoder_pretrained(encoder, b.pretrained, strict=b.strict_load)
        _print_main(f"model.backbone.pretrained: {encoder.load_report.summary()}")
    elif from_timm:
        _print_main(f"model.backbone.pretrained: timm's pretrained weights for {b.name} "
                    f"({len(backbone.dcn_convs)} DCN conv_offset layers zero-initialised)")
    return encoder


def _print_main(line: str) -> None:
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0:
        print(line, flush=True)


def input_pad_divisor(cfg: Config) -> int:
    """What images are padded to a multiple of: ``data.pad_divisor``, or (0) the encoder's largest output
    stride (``encoder_max_stride``: the FPN's extra levels included), so that every feature level covers
    exactly the padded input and a projected point falls on the same relative spot of each level's map."""
    b = cfg.model.backbone
    need = encoder_max_stride(b.name, tuple(b.out_indices), b.num_levels)
    given = int(cfg.data.pad_divisor)
    if given == 0:
        return need
    if given % need:
        raise ValueError(f"data.pad_divisor={given} is not a multiple of the encoder's largest stride {need} "
                         f"({b.name}, out_indices {list(b.out_indices)}, num_levels {b.num_levels}): the coarsest "
                         "feature maps would not register with the image; use 0 (automatic)")
    return given


def _check_levels(cfg: Config, encoder: BackboneFPN, needed: int) -> None:
    have = len(encoder.out_strides)
    if have < needed:
        raise ValueError(f"model.backbone: the FPN gives {have} levels but the model needs {needed} "
                         f"(raise model.backbone.num_levels)")


def _check_column_anchors(cfg: Config) -> None:
    """``model.transformer.column_anchors``: HybridOcc's Transformer levels only (without the Transformer, like
    every ``model.transformer`` key, it is not read), heights inside the grid."""
    anchors = cfg.model.transformer.column_anchors
    if not anchors:
        return
    if cfg.model.arch == "surroundocc":
        raise ValueError(f"model.transformer.column_anchors={list(anchors)} adds reference points to HybridOcc's "
                         "Transformer levels; the surroundocc baseline keeps SurroundOcc's one point per voxel: "
                         "set model.transformer.column_anchors=[]")
    lo, hi = cfg.data.grid.lo[2], cfg.data.grid.hi[2]
    outside = [z for z in anchors if not lo <= z <= hi]
    if outside:
        raise ValueError(f"model.transformer.column_anchors: heights {outside} lie outside the grid's z range "
                         f"[{lo:g}, {hi:g}] m (data.grid.lo / hi, the grid frame)")


def uses_depth_cue(cfg: Config) -> bool:
    """Whether the model built from ``cfg`` has the depth cue: ``model.transformer.depth_cue`` on HybridOcc's
    Transformer (without the Transformer, like every ``model.transformer`` key, it is not read). Refused on the
    surroundocc architecture."""
    t = cfg.model.transformer
    if not t.depth_cue:
        return False
    if cfg.model.arch != "hybridocc":
        raise ValueError(f"model.transformer.depth_cue=true feeds HybridOcc's Transformer queries; the "
                         f"{cfg.model.arch} architecture has none: set model.transformer.depth_cue=false")
    return bool(t.enabled)


def build_model(cfg: Config) -> nn.Module:
    """Config -> HybridOcc or SurroundOccModel (random init unless backbone.pretrained is set). The implicit
    branch is the ``from_config`` of the class :func:`implicit_branch_class` finds for ``model.implicit.kind``."""
    grid = build_grid(cfg)
    grids = grid.pyramid(NUM_LEVELS)
    _check_column_anchors(cfg)
    uses_depth_cue(cfg)  # refuses it where it cannot be read
    encoder = build_encoder(cfg)
    num_cams = len(cfg.data.cameras)
    c_in = encoder.out_channels
    if cfg.model.arch == "surroundocc":
        s, t = cfg.model.surroundocc, cfg.model.transformer
        _check_levels(cfg, encoder, 3)
        volume = SurroundOccVolume(grids, c_in, s.embed_dims, s.num_layers, s.num_points, s.decoder_dims,
                                   t.num_heads, t.ffn_ratio, t.dropout, cfg.data.num_classes, num_cams,
                                   cfg.runtime.query_chunk)
        _set_checkpoint(volume, cfg.runtime.checkpoint_transformer)
        return SurroundOccModel(encoder, volume, grids, cfg.data.num_classes)

    _check_levels(cfg, encoder, NUM_LEVELS)
    t, n, r = cfg.model.transformer, cfg.model.nerf, cfg.runtime
    transformer = None
    if n.depth_prior and t.enabled and implicit_branch_class(cfg) is NerfBranch and not uses_depth_cue(cfg):
        raise ValueError("model.nerf.depth_prior=true: the NeRF field reads the depth cue's distribution, which "
                         "needs model.transformer.depth_cue=true; or set model.nerf.depth_prior=false")
    if n.query_prior and not (t.enabled and implicit_branch_class(cfg) is NerfBranch):
        raise ValueError("model.nerf.query_prior=true feeds the NeRF branch's occupancy into the Transformer's "
                         "queries: it needs model.transformer.enabled=true and the NeRF branch "
                         "(model.nerf.enabled=true, model.implicit.kind=nerf); or set model.nerf.query_prior=false")
    prior_levels = {int(v) - 1 for v in n.levels} if n.query_prior else set()  # model levels the branch serves
    if t.enabled:
        transformer = nn.ModuleList(
            TransformerLevel(grids[l], c_in, t.embed_dims[l], None if l == 0 else t.embed_dims[l - 1],
                             t.num_layers[l], t.num_heads, t.num_points[l], t.ffn_ratio, t.dropout,
                             cfg.data.num_classes, num_cams, t.sparse_conv, r.conv_backend, r.query_chunk,
                             t.conv_depth[l], prior=l in prior_levels, column_anchors=t.column_anchors,
                             depth_cue=t.depth_cue)
            for l in range(NUM_LEVELS)
        )
    if transformer is not None:
        _set_checkpoint(transformer, r.checkpoint_transformer)
    branch_cls = implicit_branch_class(cfg)
    branch = None if branch_cls is None else branch_cls.from_config(cfg, c_in, grid)
    head = None if t.enabled else ProjectedFeatureHead(c_in, t.embed_dims[-1], cfg.data.num_classes)
    if n.oracle != "none" and not (t.enabled and branch is not None):
        raise ValueError(f"model.nerf.oracle={n.oracle} replaces the implicit proposals of the hybrid union: it needs "
                         "model.transformer.enabled=true and an implicit branch (model.nerf.enabled=true, "
                         f"model.implicit.kind other than {NO_IMPLICIT_BRANCH}; or model.nerf.oracle=none)")
    return HybridOcc(encoder, grids, transformer, branch, cfg.data.num_classes, t.threshold, t.max_queries, head,
                     cap_explicit_first=t.cap_explicit_first, oracle=n.oracle, oracle_recall=n.oracle_recall,
                     oracle_precision=n.oracle_precision, oracle_seed=cfg.train.seed,
                     train_proposals=n.train_proposals,
                     depth_head=DepthDistributionHead(c_in, t.depth_bins, cfg.data.depth_max) if uses_depth_cue(cfg)
                     else None)


def implicit_kind(cfg: Config) -> str:
    """The implicit branch ``cfg`` asks for: ``model.implicit.kind``, or none when ``model.nerf.enabled`` is
    false (the NeRF ablation switch: the same as kind none). Refused: a kind that is not in
    :data:`IMPLICIT_BRANCHES` (nor none), and ``model.nerf.enabled=false`` with a kind other than nerf / none."""
    kind = cfg.model.implicit.kind
    known = (NO_IMPLICIT_BRANCH, *IMPLICIT_BRANCHES)
    if kind not in known:
        raise ValueError(f"model.implicit.kind={kind!r}: expected one of {', '.join(known)} (the names of "
                         "hybridocc.model.build.IMPLICIT_BRANCHES, or none)")
    if not cfg.model.nerf.enabled:
        if kind not in ("nerf", NO_IMPLICIT_BRANCH):
            raise ValueError(f"model.nerf.enabled=false (no implicit branch) contradicts model.implicit.kind={kind}: "
                             f"set model.nerf.enabled=true to use the {kind} branch, or model.implicit.kind=none")
        return NO_IMPLICIT_BRANCH
    return kind


def implicit_branch_class(cfg: Config) -> type | None:
    """The class of the implicit branch the model built from ``cfg`` has (:func:`implicit_kind` in
    :data:`IMPLICIT_BRANCHES`), None without one (also for the SurroundOcc baseline)."""
    if cfg.model.arch != "hybridocc":
        return None
    kind = implicit_kind(cfg)
    return None if kind == NO_IMPLICIT_BRANCH else IMPLICIT_BRANCHES[kind]


def branch_needs_depth(cfg: Config) -> bool:
    """Whether the model built from ``cfg`` trains on LiDAR depth: its implicit branch's ``needs_depth``, or the
    depth cue (:func:`uses_depth_cue`). Nothing is built; the datasets read it where loading LiDAR is optional."""
    cls = implicit_branch_class(cfg)
    return (cls is not None and bool(cls.needs_depth)) or uses_depth_cue(cfg)


def _set_checkpoint(module: nn.Module, on: bool) -> None:
    """``runtime.checkpoint_transformer`` on every TransformerLevel inside ``module``."""
    for m in module.modules():
        if isinstance(m, TransformerLevel):
            m.checkpoint = bool(on)


def build_criterion(cfg: Config) -> HybridOccCriterion:
    import torch

    from hybridocc.losses import class_weights

    l = cfg.loss
    weights = class_weights(l.class_weights, cfg.data.num_classes)  # None for "none"
    if l.empty_weight != 1.0:
        weights = torch.ones(cfg.data.num_classes) if weights is None else weights.clone()
        weights[0] = weights[0] * l.empty_weight
    return HybridOccCriterion(NUM_LEVELS, l.level_decay, l.beta_imp, l.scal, weights,
                              depth_cue_weight=l.depth_cue_weight)
