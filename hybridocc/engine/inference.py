"""Checkpoint -> model, evaluation of a checkpoint, and SurroundOcc-format prediction for any infos pkl."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from hybridocc.config import Config, apply_overrides, from_dict
from hybridocc.engine.checkpoint import CheckpointError, load_checkpoint
from hybridocc.engine.distributed import DistInfo
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.model.build import build_model, input_pad_divisor


def load_model(checkpoint: str | os.PathLike, overrides=(), device="cpu") -> tuple[torch.nn.Module, Config, dict]:
    """Rebuild the model from the config stored in the checkpoint and load its weights."""
    ckpt = load_checkpoint(checkpoint, map_location=device)
    try:
        cfg = from_dict(ckpt["config"], f"{checkpoint}:config")
    except KeyError:
        raise CheckpointError(f"{checkpoint}: the checkpoint holds no config (not written by hybridocc train)") from None
    cfg = apply_overrides(cfg, overrides)
    # the checkpoint holds every weight: never re-read the initialisation file (it may not exist here)
    model = build_model(apply_overrides(cfg, ["model.backbone.pretrained="])).to(device)
    missing, unexpected = model.load_state_dict(ckpt["model"], strict=False)
    if missing or unexpected:
        raise ValueError(f"{checkpoint}: weights do not fit the model built from its config "
                         f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    model.eval()
    return model, cfg, ckpt


def evaluate_checkpoint(checkpoint, data_root, split="val", info: DistInfo | None = None, max_samples: int = 0,
                        overrides=(), progress=True) -> dict:
    from hybridocc.data.datasets import build_dataset

    info = info or DistInfo()
    model, cfg, ckpt = load_model(checkpoint, overrides, info.device)
    dataset = build_dataset(cfg, split, data_root)
    result = evaluate_model(model, dataset, cfg, info, progress=progress, max_samples=max_samples)
    result.update({"checkpoint": str(checkpoint), "step": int(ckpt.get("step", 0)), "split": split,
                   "metric": cfg.eval.metric})
    return result


def predict_infos(checkpoint, info_path, out_dir, data_root=None, png: bool = True) -> dict:
    """Write ``<out>/<token>.npy`` (SurroundOcc rows [x, y, z, label], the model's labels on the config's grid)
    and optionally a BEV PNG per sample of a nuScenes-style infos pkl (no GT or LiDAR files needed).

    The grid frame follows the checkpoint's dataset: LiDAR for surroundocc / synthetic, ego for occ3d (the
    infos must then carry lidar2ego).
    """
    from hybridocc.data.datasets import NuScenesOccDataset, Occ3DDataset
    from hybridocc.data.formats.surroundocc import write_surroundocc_npy

    model, cfg, _ = load_model(checkpoint)
    d = cfg.data
    if d.dataset == "semantickitti":
        raise ValueError(f"{checkpoint}: a SemanticKITTI model has no nuScenes infos to predict for; "
                         "use hybridocc eval on the SemanticKITTI folder")
    cls = Occ3DDataset if d.dataset == "occ3d" else NuScenesOccDataset
    dataset = cls(info_path, data_root or "", tuple(d.grid.shape), d.num_classes, tuple(d.cameras), d.image_hw,
                  input_pad_divisor(cfg), tuple(d.mean), tuple(d.std), d.to_rgb, False, d.depth_max, train=False,
                  load_gt=False, load_lidar=False, resize_mode=d.image_resize)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []

    def on_batch(batch, output):
        labels = output.labels().cpu().numpy().astype(np.uint8)
        for meta, vol in zip(batch.meta, labels):
            path = out / f"{meta.token}.npy"
            write_surroundocc_npy(path, vol)
            written.append(str(path))
            if png:
                from hybridocc.viz.panels import save_bev_comparison

                from hybridocc.geometry import VoxelGrid

                palette = {"occ3d": "occ3d", "semantickitti": "semantickitti"}.get(cfg.data.dataset, "nuscenes")
                g = cfg.data.grid
                save_bev_comparison(out / f"{meta.token}.png", None, vol, dataset=palette,
                                    title=f"{meta.token} (prediction)", grid=VoxelGrid(g.lo, g.hi, g.shape))

    evaluate_model(model, dataset, cfg, DistInfo(), progress=True, max_samples=0, on_batch=on_batch)
    return {"num_samples": len(written), "files": written}
