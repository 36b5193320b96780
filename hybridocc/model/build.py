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
from hybridocc.model.transformer import TransformerLevel
from hybridocc.model.transformer.surroundocc import SurroundOccVolume


def build_grid(cfg: Config) -> VoxelGrid:
    g = cfg.data.grid
    return VoxelGrid(g.lo, g.hi, g.shape)


def build_encoder(cfg: Config) -> BackboneFPN:
    """Backbone (style, DCN stages, channels_last) + FPN + training GridMask. ``model.backbone.pretrained``:
    a file is loaded into backbone + FPN (mmdet/timm/native layouts), refusing missing or mismatched
    BACKBONE tensors unless ``strict_load=false``; its LoadReport summary is printed (rank 0) and kept in
    ``encoder.load_report``. 'timm' = timm's own weights."""
    from hybridocc.data.augment import GridMask

    b, d = cfg.model.backbone, cfg.data
    from_timm = b.pretrained == TIMM_PRETRAINED
    if from_timm and b.style == "caffe":
        raise ValueError("model.backbone.pretrained=timm gives pytorch-style ImageNet weights (RGB, ImageNet mean/std) "
                         "but model.backbone.style is caffe: set model.backbone.style=pytorch and data.mean/std/to_rgb "
                         "to ImageNet's (as the occ3d preset does), or pass a caffe-style file such as FCOS3D's")
    backbone = ImageBackbone(b.name, b.out_indices, b.frozen_stages, b.norm_eval,
                             TIMM_PRETRAINED if from_timm else None, style=b.style, dcn_stages=b.dcn_stages,
                             channels_last=b.channels_last or cfg.train.bf16 or cfg.eval.bf16,
                             checkpoint=b.checkpoint, stem=b.stem)
    fpn = FPN(backbone.channels, backbone.strides, b.fpn_channels, max(b.num_levels, len(backbone.channels)))
    grid_mask = GridMask(prob=d.grid_mask_prob) if d.grid_mask else None
    encoder = BackboneFPN(backbone, fpn, grid_mask, infer_chunk_mpix=b.infer_chunk_mpix)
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


def build_model(cfg: Config) -> nn.Module:
    """Config -> HybridOcc or SurroundOccModel (random init unless backbone.pretrained is set)."""
    grid = build_grid(cfg)
    grids = grid.pyramid(NUM_LEVELS)
    encoder = build_encoder(cfg)
    num_cams = len(cfg.data.cameras)
    c_in = encoder.out_channels
    if cfg.model.arch == "surroundocc":
        s, t = cfg.model.surroundocc, cfg.model.transformer
        _check_levels(cfg, encoder, 3)
        volume = SurroundOccVolume(grids, c_in, s.embed_dims, s.num_layers, s.num_points, s.decoder_dims,
                                   t.num_heads, t.ffn_ratio, t.dropout, cfg.data.num_classes, num_cams, t.query_chunk)
        _set_checkpoint(volume, t.checkpoint)
        return SurroundOccModel(encoder, volume, grids, cfg.data.num_classes)

    _check_levels(cfg, encoder, NUM_LEVELS)
    t, n = cfg.model.transformer, cfg.model.nerf
    transformer = None
    if t.enabled:
        transformer = nn.ModuleList(
            TransformerLevel(grids[l], c_in, t.embed_dims[l], None if l == 0 else t.embed_dims[l - 1],
                             t.num_layers[l], t.num_heads, t.num_points[l], t.ffn_ratio, t.dropout,
                             cfg.data.num_classes, num_cams, t.sparse_conv, t.conv_backend, t.query_chunk,
                             t.conv_depth[l])
            for l in range(NUM_LEVELS)
        )
    if transformer is not None:
        _set_checkpoint(transformer, t.checkpoint)
    branch = None
    if n.enabled:
        from hybridocc.model.nerf import NerfBranch, NerfLoss

        l = cfg.loss
        check_far_covers_grid(n.far, grid)
        levels = tuple(int(v) for v in n.levels)
        if not levels or list(levels) != sorted(set(levels)):
            raise ValueError(f"model.nerf.levels={list(levels)}: expected distinct model levels from 2 (V2) to "
                             f"{NUM_LEVELS} (V{NUM_LEVELS}) in increasing order")
        if not t.enabled and levels != tuple(range(2, NUM_LEVELS + 1)):
            raise ValueError(f"model.nerf.levels={list(levels)}: the no-Transformer ablation needs the NeRF branch "
                             f"at every level from V2 to V{NUM_LEVELS}")
        branch = NerfBranch(
            feat_channels=c_in, levels=len(levels), level_ids=tuple(v - 1 for v in levels), field=n.field,
            width=n.width, num_blocks=n.num_blocks,
            pe_freqs=n.pe_freqs, pe_scale=1.0 if n.pe_space == "metric" else n.far, sampler=n.sampler,
            points_per_ray=n.points_per_ray,
            num_candidates=n.num_candidates, rays_per_camera=n.rays_per_camera, near=n.near, far=n.far,
            margin_deg=n.margin_deg, proposal_chunk=n.proposal_chunk, bce_voxels=n.bce_voxels,
            shared_field=n.shared_field, loss=NerfLoss(l.silog_lambda, l.depth_weight, l.bce_weight),
            intervals=n.intervals, calibrate=n.calibrate, sphere_unet=n.sphere_unet,
            candidates=n.candidates, candidate_threshold=n.candidate_threshold,
            candidate_dilation=n.candidate_dilation, skip_explicit=n.skip_explicit, proposal_views=n.proposal_views,
            sphere_unet_width=n.sphere_unet_width or None, sphere_unet_stride=n.sphere_unet_stride,
            bce_target=n.bce_target, field_init=n.field_init, depth_outside=n.depth_outside,
            proposal_precision=n.proposal_precision, threshold=t.threshold, grad_warmup=n.grad_warmup,
            encoder_grad=n.encoder_grad,
        )
    head = None if t.enabled else ProjectedFeatureHead(c_in, t.embed_dims[-1], cfg.data.num_classes)
    if n.oracle != "none" and not (t.enabled and n.enabled):
        raise ValueError(f"model.nerf.oracle={n.oracle} replaces the implicit proposals of the hybrid union: it needs "
                         "model.transformer.enabled=true and model.nerf.enabled=true (or model.nerf.oracle=none)")
    return HybridOcc(encoder, grids, transformer, branch, cfg.data.num_classes, t.threshold, t.max_queries, head,
                     cap_explicit_first=t.cap_explicit_first, oracle=n.oracle, oracle_recall=n.oracle_recall,
                     oracle_precision=n.oracle_precision, oracle_seed=cfg.train.seed,
                     train_proposals=n.train_proposals)


def check_far_covers_grid(far: float, grid: VoxelGrid) -> None:
    """``model.nerf.far`` must reach the grid's farthest corner from the grid-frame origin (where the rig
    is): beyond far the field is never trained, so the branch would propose from encodings it never saw.
    Refused with the value to use rather than raised silently: far also sets the training rays' range."""
    import itertools
    import math

    corner = max(math.sqrt(sum(c * c for c in p)) for p in itertools.product(*zip(grid.lo, grid.hi)))
    if far < corner:
        raise ValueError(f"model.nerf.far={far:g} does not reach the grid's farthest corner ({corner:.1f} m from the "
                         f"grid-frame origin, grid lo {list(grid.lo)} hi {list(grid.hi)}): set model.nerf.far >= "
                         f"{math.ceil(corner)}")


def _set_checkpoint(module: nn.Module, on: bool) -> None:
    """``model.transformer.checkpoint`` on every TransformerLevel inside ``module``."""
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
    return HybridOccCriterion(NUM_LEVELS, l.level_decay, l.beta_imp, l.scal, weights)
