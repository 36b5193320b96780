"""Evaluation (SC IoU / SSC mIoU or Occ3D camera-mask mIoU), sharded over ranks with merged confusion counts."""

from __future__ import annotations

import torch

from hybridocc.config import Config
from hybridocc.engine.distributed import DistInfo, ResumableSampler
from hybridocc.engine.loader import make_loader
from hybridocc.metrics import Occ3DMetric, SSCMetric
from hybridocc.metrics.proposals import ProposalRecall
from hybridocc.ops.precision import warn_if_slow_bf16


def make_metric(cfg: Config):
    if cfg.eval.metric == "occ3d":
        return Occ3DMetric()
    from hybridocc.geometry import VoxelGrid

    g = cfg.data.grid  # range bands (0-20 / 20-35 / 35+ or 35-50 m) from the grid's voxel centres
    return SSCMetric(cfg.data.num_classes, grid=VoxelGrid(tuple(g.lo), tuple(g.hi), tuple(g.shape)))


def make_rayiou(cfg: Config, dataset):
    """RayIoU beside the voxel metric (the occ3d metric and the synthetic benchmark; None otherwise) ->
    (RayIoUMetric, origins(metas) -> list of (T, 3) per sample, description of the origins used).

    Origins: the LiDAR positions of the other frames of each sample's scene where the dataset's records
    carry ego poses and scenes (hybridocc.metrics.rayiou.scene_ray_origins), else the current frame's LiDAR.
    """
    if cfg.eval.metric != "occ3d" and cfg.data.dataset != "synthetic":
        return None
    from hybridocc.geometry import VoxelGrid
    from hybridocc.metrics.rayiou import OCC3D_CLASS_NAMES, RayIoUMetric, current_frame_origin, scene_ray_origins

    g = cfg.data.grid
    grid = VoxelGrid(tuple(g.lo), tuple(g.hi), tuple(g.shape))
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
    rayiou = make_rayiou(cfg, dataset)
    proposals = ProposalRecall(len(getattr(model, "grids", ())) or 4)  # per-level query-set recall (issue 11)
    bar = None
    if progress and info.is_main:
        from tqdm import tqdm

        bar = tqdm(total=len(sampler), desc="eval", dynamic_ncols=True)
    try:
        for batch in loader:
            batch = batch.to(info.device)
            with torch.autocast(info.device.type, dtype=torch.bfloat16, enabled=cfg.eval.bf16):  # eval.bf16
                output = model(batch)
            if batch.voxels is not None:
                pred = to_metric_labels(cfg, output.labels())
                target = to_metric_labels(cfg, batch.voxels)
                if cfg.eval.metric == "occ3d":
                    metric.update(pred, target, batch.mask_camera)
                else:  # a camera-visibility mask (synthetic) adds the visible / occluded results
                    metric.update(pred, target, visible=batch.mask_camera)
                if rayiou is not None:
                    rayiou[0].update(pred, target, rayiou[1](batch.meta))
            if batch.labels is not None and len(output.levels) == proposals.num_levels:
                proposals.update(output.levels, batch.labels)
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
    if rayiou is not None:
        ray = rayiou[0].all_reduce()
        result["rayiou"] = {**ray.compute(), "origins": rayiou[2], "num_rays": ray.num_rays}
    rows = proposals.all_reduce().compute()
    if rows:  # models with sparse proposal levels (not the SurroundOcc baseline)
        result["proposals"] = rows
    return result
