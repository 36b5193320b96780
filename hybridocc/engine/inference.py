"""Checkpoint -> model, evaluation of a checkpoint, and prediction (in each dataset's own file format) for an
infos pkl, a SemanticKITTI sequence folder or a user's camera JSON."""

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
from hybridocc.data.formats import read_image_rgb
from hybridocc.engine.signals import Interrupted
from hybridocc.model.build import build_model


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
                             "at most 200 characters); predictions are written as <out>/<token>.npy / .npz / .label")
        if token in seen:
            raise ValueError(f"{source}: samples {seen[token]} and {i} have the same token {token!r}; "
                             "each prediction is written as <out>/<token>.npy / .npz / .label, so tokens must be unique")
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


# ------------------------------------------------------------------------------------------ predict
PREDICTION_SUFFIX = {"synthetic": ".npy", "surroundocc": ".npy", "occ3d": ".npz", "semantickitti": ".label"}
"""The file each dataset's predictions are written in: SurroundOcc rows ``.npy`` (synthetic, surroundocc),
Occ3D ``semantics`` ``.npz`` (occ3d), SemanticKITTI uint16 raw-id ``.label`` (semantickitti)."""


def write_prediction(path: str | os.PathLike, labels: np.ndarray, cfg: Config) -> Path:
    """Write one prediction in its dataset's own format (atomic). labels (X, Y, Z) uint8 model classes.

    synthetic / surroundocc: SurroundOcc rows [x, y, z, label] (``.npy``); occ3d: ``np.load(path)["semantics"]``
    in Occ3D indices (0 others, 1..16, 17 free); semantickitti: the SSC ``.label`` layout (uint16 raw ids).
    """
    from hybridocc.data.formats import model_to_occ3d, write_label_volume, write_occ3d_semantics, write_surroundocc_npy

    dataset = cfg.data.dataset
    if dataset == "occ3d":
        return write_occ3d_semantics(path, model_to_occ3d(labels))
    if dataset == "semantickitti":
        return write_label_volume(path, labels)
    return write_surroundocc_npy(path, labels, cfg.data.num_classes)


def _palette(cfg: Config) -> str:
    return {"occ3d": "occ3d", "semantickitti": "semantickitti"}.get(cfg.data.dataset, "nuscenes")


def _voxel_grid(cfg: Config):
    from hybridocc.geometry import VoxelGrid

    g = cfg.data.grid
    return VoxelGrid(g.lo, g.hi, g.shape)


def _input_files(dataset) -> dict[str, str]:
    """{file: what it is} of every file a predict dataset reads or references: images, LiDAR, GT."""
    files: dict[str, str] = {}
    for rec in getattr(dataset, "records", ()):
        for cam in rec.cameras:
            files.setdefault(cam.image_path, f"the {cam.name} image of sample {rec.token}")
        if rec.lidar_path:
            files.setdefault(rec.lidar_path, f"the LiDAR sweep of sample {rec.token}")
        gt = dataset.gt_path(rec) if hasattr(dataset, "gt_path") else rec.occ_path
        if gt:
            files.setdefault(gt, f"the ground truth of sample {rec.token}")
    root = getattr(dataset, "root", None)
    for seq, frame in getattr(dataset, "items", ()):
        base = Path(root) / seq
        for rel, what in ((f"image_2/{frame}.png", "image"), (f"velodyne/{frame}.bin", "LiDAR sweep"),
                          (f"voxels/{frame}.label", "ground truth"), (f"voxels/{frame}.invalid", "invalid mask"),
                          (f"voxels/{frame}.bin", "input voxels"), (f"voxels/{frame}.occluded", "occluded mask")):
            files.setdefault(str(base / rel), f"the {what} of frame {seq}/{frame}")
        files.setdefault(str(base / "calib.txt"), f"the calibration of sequence {seq}")
    return files


def _file_key(path: str | os.PathLike) -> tuple[str, tuple[int, int] | None]:
    """(resolved path, (device, inode) when the file exists): two names of one file share one of them."""
    real = os.path.realpath(path)
    try:
        st = os.stat(real)
        return real, (st.st_dev, st.st_ino)
    except OSError:
        return real, None


def refuse_overwriting_inputs(outputs: list[Path], inputs: dict[str, str], out_flag: str, source: str) -> None:
    """Raise (one line) when writing any of ``outputs`` would replace a file of ``inputs`` ({path: what it
    is}): compared by resolved path (symlinks of the output folder or of the files followed) and by inode
    (hard links)."""
    by_path: dict[str, tuple[str, str]] = {}
    by_inode: dict[tuple[int, int], tuple[str, str]] = {}
    for path, what in inputs.items():
        real, inode = _file_key(path)
        by_path.setdefault(real, (path, what))
        if inode is not None:
            by_inode.setdefault(inode, (path, what))
    for out in outputs:
        real, inode = _file_key(out)
        hit = by_path.get(real) or (by_inode.get(inode) if inode is not None else None)
        if hit is not None:
            path, what = hit
            raise ValueError(f"{out_flag}: writing {out} would replace {what} ({path}), an input of {source}; "
                             "choose an --out folder that holds none of the inputs")


def infos_dataset(cfg: Config, info_path: str | os.PathLike, data_root: str | os.PathLike | None = None):
    """The inference dataset of an infos pkl (Occ3D: also ``annotations.json``) for ``cfg``'s model: no GT, no
    LiDAR read; images prepared as in evaluation. GT paths (``data.occ_root`` under ``data_root``, else the
    pkl's folder) are resolved only to be named as inputs."""
    from hybridocc.data.datasets import NuScenesOccDataset, Occ3DDataset, config_image_args, under_root

    d = cfg.data
    cls = Occ3DDataset if d.dataset == "occ3d" else NuScenesOccDataset
    base = str(data_root) if data_root else str(Path(info_path).parent)
    extra = {"split": "val"} if d.dataset == "occ3d" else {}
    return cls(info_path, data_root or "", **config_image_args(cfg), cameras=tuple(d.cameras), photometric_aug=False,
               depth_max=d.depth_max, train=False, occ_root=under_root(base, d.occ_root), load_gt=False,
               load_lidar=False, resize_mode=d.image_resize, fix_v1_lidar2cam=d.fix_v1_lidar2cam, **extra)


def _kitti_datasets(info_path: str | os.PathLike, cfg: Config) -> list:
    """SemanticKITTI inputs for predict: a sequence folder (``image_2/``, ``calib.txt``) or a folder holding
    such sequences (directly or under ``sequences/``) -> one dataset per sequence (its image_2 frames)."""
    from hybridocc.data.datasets import SemanticKittiDataset, config_image_args, frame_ids

    base = Path(info_path)
    if not base.is_dir():
        raise ValueError(f"--info {base}: a SemanticKITTI model predicts for a sequence folder (with image_2/ and "
                         "calib.txt) or a folder of sequences, not a file")
    if (base / "image_2").is_dir():
        seqs = [(base.parent, base.name)]
    else:
        root = base / "sequences" if (base / "sequences").is_dir() else base
        seqs = [(root, p.name) for p in sorted(root.iterdir()) if (p / "image_2").is_dir()]
    if not seqs:
        raise ValueError(f"--info {base}: no SemanticKITTI sequence folder (with image_2/) found there")
    d = cfg.data
    out = []
    for root, seq in seqs:
        if not _SAFE_NAME.match(seq):
            raise ValueError(f"--info {base}: the sequence folder name {seq!r} is not a safe file name")
        frames = sorted(frame_ids(root / seq / "image_2", (".png",)))
        if not frames:
            raise ValueError(f"--info {root / seq / 'image_2'}: no NNNNNN.png frames")
        out.append(SemanticKittiDataset(
            root, [seq], frames=frames, **config_image_args(cfg), depth_max=d.depth_max, load_gt=False,
            load_lidar=False, lidar_dims=int(d.lidar_dims)))
    return out


def _run_predict(model, cfg: Config, datasets: list, stems: dict[str, str], out: Path, png: bool, html: bool,
                 progress: bool, panel: bool = False) -> list[str]:
    """Run the model over ``datasets`` and write, per sample, ``<out>/<stem><suffix>`` in the dataset's format
    (+ ``<stem>.png`` BEV / camera panel, + ``<stem>.html`` 3-D viewer); stems: token -> relative stem."""
    suffix = PREDICTION_SUFFIX[cfg.data.dataset]
    grid = _voxel_grid(cfg)
    written: list[str] = []
    total = sum(len(ds) for ds in datasets)

    def on_batch(batch, output):
        labels = output.labels(cfg.eval.occupancy_threshold).cpu().numpy().astype(np.uint8)
        for i, (meta, vol) in enumerate(zip(batch.meta, labels)):
            stem = out / stems[meta.token]
            path = stem.with_name(stem.name + suffix)
            write_prediction(path, vol, cfg)
            written.append(str(path))
            if png and panel and _surround_names(meta.camera_names):
                from hybridocc.viz.panels import save_scene_panel

                images = [read_image_rgb(p) for p in meta.image_paths]
                save_scene_panel(stem.with_name(stem.name + ".png"), images, meta.camera_names, None, vol,
                                 dataset=_palette(cfg), title=f"{meta.token} (prediction)", grid=grid)
            elif png:
                from hybridocc.viz.panels import save_bev_comparison

                save_bev_comparison(stem.with_name(stem.name + ".png"), None, vol, dataset=_palette(cfg),
                                    title=f"{meta.token} (prediction)", grid=grid)
            if html:
                from hybridocc.viz import write_html_viewer

                write_html_viewer(stem.with_name(stem.name + ".html"), {"Prediction": vol}, grid.voxel_size, grid.lo,
                                  dataset=_palette(cfg), title=f"{meta.token} (prediction)")

    try:
        for ds in datasets:
            evaluate_model(model, ds, cfg, DistInfo(), progress=progress, max_samples=0, on_batch=on_batch)
    except Interrupted as exc:
        raise Interrupted(exc.signum, f"{exc} after writing {len(written)} of {total} predictions to {out} "
                                      "(each file complete, no partial file left)") from None
    return written


def _surround_names(names: list[str]) -> bool:
    """Whether the camera panel can draw these cameras (nuScenes names, each once)."""
    from hybridocc.viz.panels import CAMERA_LAYOUT

    keys = [n.upper() if n.upper().startswith("CAM_") else "CAM_" + n.upper() for n in names]
    return all(k in CAMERA_LAYOUT for k in keys) and len(set(keys)) == len(keys)


def _outputs_of(stems: dict[str, str], out: Path, suffix: str, png: bool, html: bool) -> list[Path]:
    extra = [".png"] * png + [".html"] * html
    return [out / f"{stem}{ext}" for stem in stems.values() for ext in (suffix, *extra)]


def predict_infos(checkpoint, info_path, out_dir, data_root=None, png: bool = True, progress: bool = True,
                  overrides=()) -> dict:
    """Write one prediction per sample of an infos pkl, in the checkpoint's dataset format (no GT or LiDAR
    files needed), and optionally a BEV PNG beside each:

    - synthetic / surroundocc: ``<out>/<token>.npy``, SurroundOcc rows [x, y, z, label] on the config's grid;
    - occ3d: ``<out>/<token>.npz`` with ``semantics`` in Occ3D indices (17 = free); ``info_path`` is an infos
      pkl (with lidar2ego) or the release's ``annotations.json`` (its val split);
    - semantickitti: ``info_path`` is a sequence folder (``image_2/``, ``calib.txt`` with ``Tr``) or a folder
      of them; ``<out>/sequences/<seq>/predictions/<frame>.label`` (uint16 raw ids, the benchmark layout).

    The grid frame follows the checkpoint's dataset: LiDAR for surroundocc / synthetic, ego for occ3d (the
    infos must then carry lidar2ego), velodyne for semantickitti. Refused before any work: unsafe or
    duplicate tokens, and an ``--out`` where a prediction would replace one of the inputs (image, LiDAR, GT).
    """
    model, cfg, _ = load_model(checkpoint, overrides)  # e.g. eval.bf16=true
    d = cfg.data
    out = Path(out_dir)
    if d.dataset == "semantickitti":
        datasets = _kitti_datasets(info_path, cfg)
        stems = {f"{s}/{f}": f"sequences/{s}/predictions/{f}" for ds in datasets for s, f in ds.items}
    else:
        datasets = [infos_dataset(cfg, info_path, data_root)]
        tokens = [r.token for r in datasets[0].records]
        check_output_names(tokens, str(info_path))
        stems = {t: t for t in tokens}
    inputs = {str(info_path): "the infos file", str(checkpoint): "the checkpoint"}
    for ds in datasets:
        inputs.update(_input_files(ds))
    refuse_overwriting_inputs(_outputs_of(stems, out, PREDICTION_SUFFIX[d.dataset], png, False), inputs,
                              f"--out {out}", str(info_path))
    out.mkdir(parents=True, exist_ok=True)
    written = _run_predict(model, cfg, datasets, stems, out, png, False, progress)
    return {"num_samples": len(written), "files": written, "format": PREDICTION_SUFFIX[d.dataset]}


def predict_cameras(checkpoint, cameras_path, out_dir, png: bool = True, html: bool = True, progress: bool = True,
                    overrides=()) -> dict:
    """Predict one frame from a camera JSON (:mod:`hybridocc.data.formats.camera_rig`: per camera the image,
    K and the camera -> grid pose, in the frame the checkpoint was trained in; any number of cameras).

    The images are prepared exactly as an infos pkl's would be (the checkpoint's image_hw, resize mode,
    normalisation, padding; SemanticKITTI's crop), so the same frame gives the same prediction both ways.
    Writes ``<out>/<token><suffix>`` in the dataset's format (see :func:`predict_infos`; token = the JSON's
    ``"token"``, else its file stem), ``<token>.png`` (the cameras above the predicted BEV map) and
    ``<token>.html`` (the offline 3-D viewer).
    """
    from hybridocc.data.datasets import KITTI_CROP, CameraRigDataset, config_image_args
    from hybridocc.data.formats.camera_rig import read_camera_rig

    rig = read_camera_rig(cameras_path)  # a bad file is refused before the model is built
    check_output_names([rig.token], f"{cameras_path}: token")
    model, cfg, _ = load_model(checkpoint, overrides)
    d = cfg.data
    dataset = CameraRigDataset(cameras_path, **config_image_args(cfg), camera_order=tuple(d.cameras),
                               resize_mode=d.image_resize,
                               crop=KITTI_CROP if d.dataset == "semantickitti" else None, rig=rig)
    token = rig.token
    out = Path(out_dir)
    stems = {token: token}
    inputs = {str(cameras_path): "the camera file", str(checkpoint): "the checkpoint", **_input_files(dataset)}
    refuse_overwriting_inputs(_outputs_of(stems, out, PREDICTION_SUFFIX[d.dataset], png, html), inputs,
                              f"--out {out}", str(cameras_path))
    out.mkdir(parents=True, exist_ok=True)
    written = _run_predict(model, cfg, [dataset], stems, out, png, html, progress, panel=True)
    return {"num_samples": len(written), "files": written, "format": PREDICTION_SUFFIX[d.dataset],
            "cameras": [f"{n} as {dataset.camera_roles[n]}" if n in dataset.camera_roles else n
                        for n in dataset.cameras]}
