"""Checkpoint -> model, evaluation of a checkpoint, and SurroundOcc-format prediction for any infos pkl."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import torch

from hybridocc.config import Config, apply_overrides, from_stored, to_dict
from hybridocc.engine.checkpoint import CheckpointError, load_checkpoint
from hybridocc.engine.distributed import DistInfo
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.engine.signals import Interrupted
from hybridocc.model.build import build_model, input_pad_divisor


def load_model(checkpoint: str | os.PathLike, overrides=(), device="cpu") -> tuple[torch.nn.Module, Config, dict]:
    """Rebuild the model from the config stored in the checkpoint and load its weights."""
    ckpt = load_checkpoint(checkpoint, map_location=device)
    try:
        cfg = from_stored(ckpt["config"], f"{checkpoint}:config")
    except KeyError:
        raise CheckpointError(f"{checkpoint}: the checkpoint holds no config (not written by hybridocc train)") from None
    saved = cfg
    cfg = apply_overrides(cfg, overrides)
    # the checkpoint holds every weight: never re-read the initialisation file (it may not exist here)
    model = build_model(apply_overrides(cfg, ["model.backbone.pretrained="])).to(device)
    problem = _first_mismatch(model.state_dict(), ckpt["model"])
    if problem:
        raise ValueError(f"{checkpoint}: the weights do not fit the model built from "
                         f"{_changed_by(saved, cfg, overrides)}: {problem}")
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, cfg, ckpt


def _shape(t) -> str:
    return "x".join(str(n) for n in t.shape) or "scalar"


def _first_mismatch(want: dict, have: dict) -> str:
    """The first parameter / buffer whose shape differs, or that one side lacks ('' when all fit)."""
    for key, t in want.items():
        if key not in have:
            return f"'{key}' is in the model but not in the checkpoint"
        if tuple(have[key].shape) != tuple(t.shape):
            n = sum(1 for k, v in want.items() if k in have and tuple(have[k].shape) != tuple(v.shape))
            return (f"'{key}' is {_shape(have[key])} in the checkpoint but {_shape(t)} in the model "
                    f"({n} tensor{'s' * (n != 1)} differ in shape)")
    extra = [k for k in have if k not in want]
    return f"'{extra[0]}' is in the checkpoint but not in the model" if extra else ""


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(_flat(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


def _changed_by(saved: Config, cfg: Config, overrides) -> str:
    """'its config' or 'its config with --set ... (which changes model.x from A to B)'."""
    if not overrides:
        return "its config"
    a, b = _flat(to_dict(saved)), _flat(to_dict(cfg))
    changed = [f"{k} from {a[k]} to {b[k]}" for k in b if a.get(k) != b[k]]
    model_keys = [c for c in changed if c.startswith(("model.", "data."))] or changed
    sets = " ".join(f"--set {o}" for o in overrides)
    if not model_keys:
        return f"its config with {sets}"
    return f"its config with {sets} (which changes {'; '.join(model_keys[:3])}; drop it to use the checkpoint)"


_SAFE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+=-]{0,199}$")


def check_output_names(tokens: list[str], source: str) -> None:
    """Sample tokens become file names in ``--out``: each must be a safe base name (letters, digits, ``_ . + = -``,
    not starting with a dot, no path separators) and unique, or nothing is written."""
    seen: dict[str, int] = {}
    for i, token in enumerate(tokens):
        if not isinstance(token, str) or not _SAFE_NAME.match(token):
            raise ValueError(f"{source}: sample {i} has the token {token!r}, which is not a safe file name "
                             "(expected letters, digits, '_', '.', '+', '=' or '-', not starting with '.', "
                             "at most 200 characters); predictions are written as <out>/<token>.npy")
        if token in seen:
            raise ValueError(f"{source}: samples {seen[token]} and {i} have the same token {token!r}; "
                             "each prediction is written as <out>/<token>.npy, so tokens must be unique")
        seen[token] = i


def evaluate_checkpoint(checkpoint, data_root, split="val", info: DistInfo | None = None, max_samples: int = 0,
                        overrides=(), progress=True) -> dict:
    from hybridocc.data.datasets import build_dataset

    if int(max_samples) < 0:
        raise ValueError(f"max_samples: expected >= 0 (0 = all samples), got {max_samples}")
    info = info or DistInfo()
    model, cfg, ckpt = load_model(checkpoint, overrides, info.device)
    dataset = build_dataset(cfg, split, data_root)
    result = evaluate_model(model, dataset, cfg, info, progress=progress, max_samples=max_samples)
    result.update({"checkpoint": str(checkpoint), "step": int(ckpt.get("step", 0)), "split": split,
                   "metric": cfg.eval.metric})
    return result


def predict_infos(checkpoint, info_path, out_dir, data_root=None, png: bool = True, progress: bool = True,
                  overrides=()) -> dict:
    """Write ``<out>/<token>.npy`` (SurroundOcc rows [x, y, z, label], the model's labels on the config's grid)
    and optionally a BEV PNG per sample of a nuScenes-style infos pkl (no GT or LiDAR files needed).

    The grid frame follows the checkpoint's dataset: LiDAR for surroundocc / synthetic, ego for occ3d (the
    infos must then carry lidar2ego).
    """
    from hybridocc.data.datasets import NuScenesOccDataset, Occ3DDataset
    from hybridocc.data.formats.surroundocc import write_surroundocc_npy

    model, cfg, _ = load_model(checkpoint, overrides)  # e.g. eval.bf16=true
    d = cfg.data
    if d.dataset == "semantickitti":
        raise ValueError(f"{checkpoint}: a SemanticKITTI model has no nuScenes infos to predict for; "
                         "use hybridocc eval on the SemanticKITTI folder")
    cls = Occ3DDataset if d.dataset == "occ3d" else NuScenesOccDataset
    dataset = cls(info_path, data_root or "", tuple(d.grid.shape), d.num_classes, tuple(d.cameras), d.image_hw,
                  input_pad_divisor(cfg), tuple(d.mean), tuple(d.std), d.to_rgb, False, d.depth_max, train=False,
                  load_gt=False, load_lidar=False, resize_mode=d.image_resize,
                  fix_v1_lidar2cam=d.fix_v1_lidar2cam)
    check_output_names([r.token for r in dataset.records], str(info_path))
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

    try:
        evaluate_model(model, dataset, cfg, DistInfo(), progress=progress, max_samples=0, on_batch=on_batch)
    except Interrupted as exc:
        raise Interrupted(exc.signum, f"{exc} after writing {len(written)} of {len(dataset)} predictions to {out} "
                                      "(each file complete, no partial file left)") from None
    return {"num_samples": len(written), "files": written}
