"""Evaluation (SC IoU / SSC mIoU or Occ3D camera-mask mIoU), sharded over ranks with merged confusion counts."""

from __future__ import annotations

from contextlib import contextmanager

import torch

from hybridocc.config import Config
from hybridocc.engine.distributed import DistInfo, ResumableSampler
from hybridocc.engine.loader import make_loader
from hybridocc.metrics import Occ3DMetric, SSCMetric
from hybridocc.metrics.depth import DepthMetric, RenderedDepthMetric
from hybridocc.metrics.proposals import NerfProposalMetric, ProposalRecall
from hybridocc.ops.precision import warn_if_slow_bf16

GROUND_CLASS_NAMES = ("driveable_surface", "other_flat", "sidewalk", "terrain",  # nuScenes-16 (and Occ3D)
                      "road", "parking", "other-ground")  # SemanticKITTI (with its sidewalk and terrain)
"""Classes of the ground, for the ``non_ground`` result (the flat surface classes of each dataset)."""

EVAL_RAYS_PER_CAMERA = 512
"""Rendered-depth evaluation: up to this many LiDAR pixels per camera and sample, drawn uniformly with a
seed fixed per evaluated sample (the same rays for every checkpoint on the same split and ranks)."""


def ground_classes(cfg: Config) -> tuple[int, ...]:
    """Ids (in the metric's labels) of the dataset's ground classes, by name (``GROUND_CLASS_NAMES``)."""
    from hybridocc.viz.colors import palette

    # Occ3D's own indices: 1..16 are the nuScenes classes (0 others, 17 free)
    names = palette("nuscenes" if cfg.eval.metric == "occ3d" else cfg.data.dataset)[0]
    return tuple(i for i, n in enumerate(names) if n in GROUND_CLASS_NAMES)


def make_metric(cfg: Config):
    ground = ground_classes(cfg)
    if cfg.eval.metric == "occ3d":
        return Occ3DMetric(ground_classes=ground)
    from hybridocc.model.build import build_grid

    # range bands (0-20 / 20-35 / 35+ or 35-50 m) from the grid's voxel centres
    return SSCMetric(cfg.data.num_classes, grid=build_grid(cfg), ground_classes=ground)


@contextmanager
def measuring_implicit_branch(model):
    """Within: the model's implicit branch (when it has one that can) also measures its proposals alone,
    at every voxel (``NerfBranch.measure_everywhere``)."""
    branch = getattr(model, "branch", None)
    can = branch is not None and hasattr(branch, "measure_everywhere")
    if can:
        branch.measure_everywhere = True
    try:
        yield branch if can else None
    finally:
        if can:
            branch.measure_everywhere = False


def make_rayiou(cfg: Config, dataset):
    """RayIoU beside the voxel metric (the occ3d metric and the synthetic benchmark; None otherwise) ->
    (RayIoUMetric, origins(metas) -> list of (T, 3) per sample, description of the origins used).

    Origins: the LiDAR positions of the other frames of each sample's scene where the dataset's records
    carry ego poses and scenes (hybridocc.metrics.rayiou.scene_ray_origins), else the current frame's LiDAR.
    """
    if cfg.eval.metric != "occ3d" and cfg.data.dataset != "synthetic":
        return None
    from hybridocc.metrics.rayiou import OCC3D_CLASS_NAMES, RayIoUMetric, current_frame_origin, scene_ray_origins
    from hybridocc.model.build import build_grid

    grid = build_grid(cfg)
    if cfg.eval.metric == "occ3d":  # Occ3D's own indices (to_metric_labels): 17 = free
        metric = RayIoUMetric(grid, 18, free_index=17, class_names=OCC3D_CLASS_NAMES)
    else:
        from hybridocc.viz.colors import palette

        names = palette(cfg.data.dataset)[0]
        metric = RayIoUMetric(grid, cfg.data.num_classes, free_index=0,
                              class_names=names if len(names) == cfg.data.num_classes else None)
    frame = "ego" if cfg.data.dataset == "occ3d" else "lidar"
    records = getattr(dataset, "records", None)
    by_token, how = scene_ray_origins(records, grid, frame) if records else ({}, "current frame")
    fallback = current_frame_origin(frame)
    return metric, lambda metas: [by_token.get(m.token, fallback) for m in metas], how


def to_metric_labels(cfg: Config, labels: torch.Tensor) -> torch.Tensor:
    """Model labels -> the labels the metric expects (Occ3D: back to its own indices, 17 = free)."""
    if cfg.eval.metric == "occ3d":
        from hybridocc.data.formats.occ3d import model_to_occ3d

        return torch.from_numpy(model_to_occ3d(labels.cpu().numpy().astype("uint8")).astype("int64"))
    return labels


@torch.no_grad()
def evaluate_model(model, dataset, cfg: Config, info: DistInfo | None = None, progress: bool = True,
                   max_samples: int | None = None, on_batch=None) -> dict:
    """Run ``model`` over ``dataset`` (each sample exactly once over all ranks) -> metric dict.

    on_batch(batch, output) is called per batch (e.g. to write predictions).
    """
    info = info or DistInfo()
    warn_if_slow_bf16("eval.bf16", info.device, cfg.eval.bf16)
    was_training = model.training
    model.eval()
    limit = cfg.eval.max_samples if max_samples is None else max_samples
    n = len(dataset) if not limit else min(limit, len(dataset))
    sampler = ResumableSampler(n, info.rank, info.world_size, shuffle=False, pad=False)
    loader = make_loader(dataset, sampler, 1, cfg.data.num_workers)
    metric = make_metric(cfg)
    num_levels = len(getattr(model, "grids", ())) or 4
    proposals = ProposalRecall(num_levels)  # per-level query-set recall
    nerf_props = NerfProposalMetric(num_levels)
    branch = getattr(model, "branch", None)
    depth_range = None if branch is None else branch.depth_range  # None: a branch that renders no depth
    depth_levels = tuple(branch.level_ids) if depth_range is not None else ()
    depth = RenderedDepthMetric(depth_levels, max_depth=depth_range[1]) if depth_levels else None
    # the depth cue's distribution (model.transformer.depth_cue): its mean depth per map cell against LiDAR
    cue = DepthMetric(max_depth=cfg.data.depth_max) if getattr(model, "depth_head", None) is not None else None
    rayiou = make_rayiou(cfg, dataset)
    bar = None
    if progress and info.is_main:
        from tqdm import tqdm

        bar = tqdm(total=len(sampler), desc="eval", dynamic_ncols=True)
    try:
        for index, batch in enumerate(loader):
            batch = batch.to(info.device)
            with torch.autocast(info.device.type, dtype=torch.bfloat16, enabled=cfg.eval.bf16):  # eval.bf16
                if depth is not None and batch.depth is not None:  # the implicit branch measured too
                    output = _forward_measured(model, batch, depth_levels, seed=index * info.world_size + info.rank)
                else:
                    output = model(batch)
            if batch.voxels is not None:
                pred = to_metric_labels(cfg, output.labels(cfg.eval.occupancy_threshold))
                target = to_metric_labels(cfg, batch.voxels)
                if cfg.eval.metric == "occ3d":
                    metric.update(pred, target, batch.mask_camera)
                else:  # a camera-visibility mask (synthetic) adds the visible / occluded results
                    metric.update(pred, target, visible=batch.mask_camera)
                if rayiou is not None:
                    rayiou[0].update(pred, target, rayiou[1](batch.meta))
            if batch.labels is not None and len(output.levels) == proposals.num_levels:
                proposals.update(output.levels, batch.labels)
                nerf_props.update(output.levels, batch.labels)
            if cue is not None and output.depth is not None and batch.depth is not None:
                _update_depth_cue(cue, output.depth, batch.depth)
            if depth is not None:
                for l in depth_levels:
                    if output.levels[l].rendered is not None:
                        depth.update(l, output.levels[l].rendered)
            if on_batch is not None:
                on_batch(batch, output)
            if bar is not None:
                bar.update(1)
    finally:  # an error or an interrupt ends the bar's line: the message that follows gets its own
        if bar is not None:
            bar.close()
        model.train(was_training)
    metric.all_reduce()
    result = metric.compute()
    result["num_samples"] = n
    result["occupancy_threshold"] = cfg.eval.occupancy_threshold  # the labelling rule (None: the argmax)
    if rayiou is not None:
        ray = rayiou[0].all_reduce()
        result["rayiou"] = {**ray.compute(), "origins": rayiou[2], "num_rays": ray.num_rays}
    rows = proposals.all_reduce().compute()
    if rows:  # models with sparse proposal levels (not the SurroundOcc baseline)
        result["proposals"] = rows
    rows = nerf_props.all_reduce().compute()
    if rows:
        result["nerf_proposals"] = rows
    if depth is not None:
        rows = depth.all_reduce().compute()
        if rows:
            result["depth"] = rows
    if cue is not None:
        m = cue.all_reduce().compute()
        if m["count"] > 0:
            result["depth_cue"] = {"abs_rel": m["abs_rel"], "rmse": m["rmse"], "delta1": m["a1"],
                                   "cells": int(m["count"])}
    return result


def _update_depth_cue(metric: DepthMetric, dist, depth: torch.Tensor) -> None:
    """The depth cue's mean depth (``DepthDistribution``) at every map cell that holds a LiDAR point, against
    the nearest point of the cell (its training target)."""
    from hybridocc.model.transformer.depth_cue import expected_depth, nearest_cell_depth

    gt = nearest_cell_depth(depth, tuple(dist.logits.shape[-2:]), dist.far)  # (B, N, h, w), 0 = no point
    metric.update(expected_depth(dist.logits, dist.far), gt, gt > 0)


def _forward_measured(model, batch, levels: tuple[int, ...], seed: int):
    """model(batch) with the implicit branch measured: rendered depth through up to EVAL_RAYS_PER_CAMERA
    LiDAR pixels per camera at its levels (drawn from a generator seeded with ``seed``, the global RNG left
    as it was) and its proposals at every voxel. The prediction is the plain forward's."""
    devices = [batch.images.device] if batch.images.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices), measuring_implicit_branch(model):
        torch.manual_seed(seed)
        return model(batch, diagnose=levels, ray_budget=EVAL_RAYS_PER_CAMERA)
