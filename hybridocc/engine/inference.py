"""Checkpoint -> model, evaluation of a checkpoint, and SurroundOcc-format prediction for any infos pkl."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from hybridocc.config import Config, from_dict, load_config, to_dict
from hybridocc.engine.checkpoint import load_checkpoint
from hybridocc.engine.distributed import DistInfo
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.model.build import build_model


def load_model(checkpoint: str | os.PathLike, overrides=(), device="cpu") -> tuple[torch.nn.Module, Config, dict]:
    """Rebuild the model from the config stored in the checkpoint and load its weights."""
    ckpt = load_checkpoint(checkpoint, map_location=device)
    cfg = from_dict(ckpt["config"], f"{checkpoint}:config")
    if overrides:
        import yaml

        tmp = Path(checkpoint).with_suffix(".resolved.yaml.tmp")
        tmp.write_text(yaml.safe_dump(to_dict(cfg)))
        try:
            cfg = load_config(None, tmp, overrides)
        finally:
            tmp.unlink(missing_ok=True)
    model = build_model(cfg).to(device)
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
    """Write ``<out>/<token>.npy`` (SurroundOcc rows [x, y, z, label]) and optionally a BEV PNG per sample."""
    from hybridocc.data.datasets import NuScenesOccDataset
    from hybridocc.data.formats.surroundocc import write_surroundocc_npy

    model, cfg, _ = load_model(checkpoint)
    d = cfg.data
    dataset = NuScenesOccDataset(info_path, data_root or "", tuple(d.grid.shape), d.num_classes, tuple(d.cameras),
                                 d.image_hw, d.pad_divisor, tuple(d.mean), tuple(d.std), d.to_rgb, False,
                                 d.depth_max, train=False, load_gt=False)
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

                save_bev_comparison(out / f"{meta.token}.png", vol, vol, dataset="nuscenes",
                                    title=f"{meta.token} (prediction)")

    evaluate_model(model, dataset, cfg, DistInfo(), progress=True, max_samples=0, on_batch=on_batch)
    return {"num_samples": len(written), "files": written}
