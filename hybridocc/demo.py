"""``make demo``: synth -> train (preset demo) -> eval -> baselines -> report, resumable.

Rerunning continues: the dataset is reused when its meta.json matches, training resumes from the newest
checkpoint, and evaluation + report are recomputed from the final checkpoint (a few seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from hybridocc.fileio import write_json
from hybridocc.fileio import write_text as _write_text

# The regime where the model learns geometry above the ground (docs/performance.md: the validation curve at
# 25 / 50 / 75 / 100 % of the budget); `make tables` trains every row in it too (hybridocc.engine.ablate).
# steps: preset demo's train.max_steps (its val_every is a quarter of it).
DEFAULTS = dict(num_train=480, num_val=40, steps=1080, seed=0)


def _stage(msg: str) -> None:
    print(f"\n== demo: {msg}", flush=True)


# --------------------------------------------------------------------------------------- stages
def dataset_matches(meta: dict, num_train: int, num_val: int, seed: int) -> bool:
    """Whether a synthetic dataset's meta.json is the one the demo would generate (scenes, seed and this
    code's generator version): the demo reuses such a dataset instead of generating it again."""
    from hybridocc.synth import SYNTH_VERSION

    same = (meta.get("num_train"), meta.get("num_val"), meta.get("seed"), str(meta.get("version")))
    return same == (num_train, num_val, seed, SYNTH_VERSION)


def ensure_dataset(data_dir: Path, num_train: int, num_val: int, seed: int) -> dict:
    from hybridocc.geometry import grid_by_name
    from hybridocc.synth import SYNTH_VERSION, generate_dataset

    meta_path = data_dir / "meta.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        if dataset_matches(meta, num_train, num_val, seed):
            print(f"dataset {data_dir} already generated ({num_train}+{num_val} scenes, seed {seed}, "
                  f"v{SYNTH_VERSION}); reusing it")
            return meta
        print(f"dataset {data_dir} was generated with other settings (scenes, seed or generator version "
              f"{meta.get('version')!r} != {SYNTH_VERSION!r}); generating it again")
    t0 = time.time()
    summary = generate_dataset(data_dir, num_train, num_val, seed, grid_by_name("small"), workers=2)
    d = summary.to_dict() if hasattr(summary, "to_dict") else dict(vars(summary))
    d["wall_seconds"] = time.time() - t0
    return d


PRESET = "demo"
"""The preset the demo trains (hybridocc/config/presets/demo.yaml): preset ``synthetic`` + the demo's recipe."""


def recipe(bookkeeping: bool = False) -> tuple[tuple[str, object], ...]:
    """What preset :data:`PRESET` sets over its base preset ``synthetic``, as (key, value) in its YAML's order:
    the entries that change what is trained (the model, its loss and its optimisation), and with
    ``bookkeeping`` also those at the trainer's ``BOOKKEEPING_KEYS`` (budget, validation and checkpoint
    cadence)."""
    from hybridocc.config.loader import preset_changes
    from hybridocc.engine.trainer import BOOKKEEPING_KEYS

    skip = set() if bookkeeping else {".".join(k) for k in BOOKKEEPING_KEYS}
    return tuple((key, value) for key, value in preset_changes(PRESET) if key not in skip)


def recipe_overrides(bookkeeping: bool = False) -> tuple[str, ...]:
    """:func:`recipe` as ``--set`` overrides on preset ``synthetic``."""
    return tuple(f"{key}={_override_text(value)}" for key, value in recipe(bookkeeping))


def demo_overrides(data_dir: Path, steps: int, extra=()) -> list[str]:
    """The ``--set`` overrides of the demo's training on preset :data:`PRESET` (one process): the data, the
    budget and the user's ``extra``."""
    return [f"data.root={data_dir}", f"train.max_steps={steps}", *extra]


def demo_config(data_dir: Path, steps: int, extra=()):
    from hybridocc.config import load_config

    return load_config(PRESET, overrides=demo_overrides(data_dir, steps, extra))


def _cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def auto_procs(cfg) -> int:
    """Training processes the demo starts by default: 2 on a CPU-only machine with >= 2 cores (data-parallel
    ranks of one thread each use 2 cores better than one process with 2 intra-op threads: the demo's ops are
    small), when the global batch splits evenly; else 1."""
    if torch.cuda.is_available() or _cpu_cores() < 2 or cfg.train.batch_size % 2:
        return 1
    return 2


def rank_overrides(cfg, procs: int) -> list[str]:
    """Per-process settings for ``procs`` data-parallel ranks with the same global batch (and so the same
    optimisation recipe): batch_size / procs samples and cores / procs intra-op threads per rank."""
    if procs < 1:
        raise ValueError(f"--procs: expected >= 1 training processes, got {procs}")
    if cfg.train.batch_size % procs:
        raise ValueError(f"--procs {procs}: the demo's global batch (train.batch_size={cfg.train.batch_size}) "
                         "must split evenly over the processes")
    if procs == 1:
        return []
    return [f"train.batch_size={cfg.train.batch_size // procs}", f"train.threads={max(1, _cpu_cores() // procs)}"]


class DemoError(RuntimeError):
    """A demo failure with a one-line reason (printed without a traceback)."""


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _wait_ranks(ranks: list, grace_s: float = 10.0) -> list[int]:
    """Wait for every rank; once one fails, give the others ``grace_s`` (they may wait on it in a collective)
    and then terminate them. Ctrl-C reaches every rank (same process group): they checkpoint and exit."""
    failed_at = None
    while any(r.poll() is None for r in ranks):
        codes = [r.poll() for r in ranks]
        if failed_at is None and any(c not in (None, 0) for c in codes):
            failed_at = time.time()
        if failed_at is not None and time.time() - failed_at > grace_s:
            for r in ranks:
                if r.poll() is None:
                    r.terminate()
        time.sleep(0.2)
    return [r.returncode for r in ranks]


def train_ddp(overrides: list[str], data_dir: Path, run_dir: Path, procs: int, resume: bool,
              force: bool = False, progress: bool = True, *, preset: str = PRESET) -> dict:
    """Train ``preset`` + ``overrides`` with ``procs`` gloo ranks on this machine: ``procs`` processes
    of the same ``hybridocc train`` a user runs, with torchrun's environment (RANK, WORLD_SIZE, MASTER_ADDR /
    PORT on 127.0.0.1). Returns rank 0's TrainResult as a dict ({"status": "interrupted"} after a Ctrl-C).
    The ranks print to this terminal (rank 0 the progress bar unless ``progress`` is false); a failure raises
    :class:`DemoError`."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="hybridocc_demo_") as tmp:
        result_path = Path(tmp) / "train.json"
        cmd = [sys.executable, "-m", "hybridocc", "train", "--preset", preset, "--data", str(data_dir),
               "--out", str(run_dir), "--json", str(result_path), *(["--resume"] if resume else []),
               *(["--force"] if force else []), *([] if progress else ["--no-progress"])]
        for o in overrides:
            cmd += ["--set", o]
        port = _free_port()
        ranks = []
        try:
            for rank in range(procs):
                env = dict(os.environ, MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(procs),
                           RANK=str(rank), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(procs),
                           OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
                ranks.append(subprocess.Popen(cmd, env=env))
            codes = _wait_ranks(ranks)
        except KeyboardInterrupt:  # the ranks got the same Ctrl-C and checkpoint on their own
            codes = [r.wait() for r in ranks]
        if all(c == 0 for c in codes) and result_path.is_file():
            return json.loads(result_path.read_text())
        if all(c in (0, 3) or c < 0 for c in codes) and any(c == 3 or c < 0 for c in codes):
            return {"status": "interrupted"}
        raise DemoError(f"training with {procs} processes failed (exit codes {codes}; the ranks' errors are "
                        "printed above); `python -m hybridocc.demo --procs 1` trains in this process")


def class_prior(dataset) -> np.ndarray:
    """Per-voxel most frequent training label (X, Y, Z) uint8; ties -> the smaller label."""
    from hybridocc.data.formats import read_surroundocc_npy

    shape = tuple(dataset.grid_shape) if hasattr(dataset, "grid_shape") else None
    counts = None
    for rec in dataset.records:
        vol = read_surroundocc_npy(rec.occ_path, shape)
        if counts is None:
            counts = np.zeros((*vol.shape, 256), dtype=np.int32)
        x, y, z = np.indices(vol.shape)
        np.add.at(counts, (x, y, z, vol), 1)
    counts[..., 255] = 0  # never predict "ignore"
    return counts.argmax(-1).astype(np.uint8)


def _metric_dict(m: dict, names: list[str]) -> dict:
    out = {"iou": m["iou"], "miou": m["miou"], "per_class_iou": m["per_class_iou"],
           "per_class": {n: v for n, v in zip(names[1:], m["per_class_iou"])},
           "precision": m.get("precision"), "recall": m.get("recall")}
    for key in ("above_ground", "non_ground", "by_height", "depth", "depth_cue", "nerf_proposals", "proposals",
                "rayiou"):
        if m.get(key) is not None:
            out[key] = m[key]
    return out


def evaluate_all(run_dir: Path, data_dir: Path, report_dir: Path, num_panels: int = 4) -> dict:
    from hybridocc.data.datasets import build_dataset
    from hybridocc.engine.checkpoint import latest_checkpoint
    from hybridocc.engine.evaluate import evaluate_model, ground_classes
    from hybridocc.engine.inference import load_model
    from hybridocc.metrics import SSCMetric
    from hybridocc.viz.colors import palette

    ckpt = latest_checkpoint(run_dir)
    model, cfg, meta = load_model(ckpt)
    names = list(palette("nuscenes")[0])
    val = build_dataset(cfg, "val", str(data_dir))
    train_set = build_dataset(cfg, "train", str(data_dir))
    prior = torch.from_numpy(class_prior(train_set)).long()
    ground = ground_classes(cfg)
    empty_m, prior_m = (SSCMetric(cfg.data.num_classes, ground_classes=ground) for _ in range(2))
    keep: list = []

    def on_batch(batch, output):
        gt = batch.voxels
        empty_m.update(torch.zeros_like(gt), gt)
        prior_m.update(prior.expand_as(gt), gt)
        if len(keep) < num_panels:
            keep.append(_panel_data(model, batch, output, cfg))

    t0 = time.time()
    hyb = evaluate_model(model, val, cfg, progress=True, on_batch=on_batch)
    eval_s = time.time() - t0
    results = {
        "hybridocc": _metric_dict(hyb, names),
        "prior": _metric_dict(prior_m.compute(), names),
        "empty": _metric_dict(empty_m.compute(), names),
        "num_val_samples": hyb["num_samples"], "checkpoint": str(ckpt), "step": int(meta.get("step", 0)),
        "eval_seconds": eval_s,
    }
    return results, keep, cfg


def denormalize_for_display(image: torch.Tensor, data_cfg) -> np.ndarray:
    """(3, H, W) normalised network input -> (H, W, 3) uint8 RGB for pictures."""
    mean = torch.tensor(data_cfg.mean).view(3, 1, 1)
    std = torch.tensor(data_cfg.std).view(3, 1, 1)
    img = image.float() * std + mean
    if not data_cfg.to_rgb:
        img = img.flip(0)  # BGR input -> RGB picture
    return img.clamp(0, 255).byte().permute(1, 2, 0).numpy()


@torch.no_grad()
def _panel_data(model, batch, output, cfg) -> dict:
    """What the report pictures need from one val sample (batch size 1)."""
    images = [denormalize_for_display(img.cpu(), cfg.data) for img in batch.images[0]]
    rec = {
        "token": batch.meta[0].token, "images": images, "camera_names": list(batch.meta[0].camera_names),
        "gt": batch.voxels[0].cpu().numpy().astype(np.uint8),
        "pred": output.labels(cfg.eval.occupancy_threshold)[0].cpu().numpy().astype(np.uint8),
        "queries": [(lv.queries.index[lv.queries.batch == 0].cpu().numpy(), lv.prediction.grid.shape)
                    for lv in output.levels if lv.prediction is not None],
        "lidar": batch.depth[0, 0].cpu().numpy(),
    }
    rec["rendered"] = _render_camera_depth(model, batch, cfg, camera=0)
    return rec


def _render_camera_depth(model, batch, cfg, camera: int = 0, stride: int = 2):
    """Rendered depth of the finest implicit level for every ``stride``-th pixel of one camera: each such
    pixel is given a depth target inside the branch's ``depth_range``, so that it is one of the rays the
    branch renders, and the picture is the level's ``rendered`` depth. None when the model has no implicit
    branch or one that renders no depth (``depth_range`` None)."""
    branch = getattr(model, "branch", None)
    if branch is None or branch.depth_range is None:
        return None
    h, w = batch.image_hw
    near, far = branch.depth_range
    depth = torch.zeros_like(batch.depth)
    depth[0, camera, stride // 2::stride, stride // 2::stride] = (near + far) / 2  # "every pixel is a ray"
    # pure inference but for an oracle model, whose proposals are the GT occupancy of the label pyramid
    probe = replace(batch, depth=depth, voxels=None, labels=None if model.oracle == "none" else batch.labels)
    finest = len(model.grids) - 1
    out = model(probe, diagnose=(finest,), ray_budget=int(depth[0, camera].count_nonzero()))
    rays = out.levels[-1].rendered
    if rays is None:
        return None
    img = np.zeros(((h + stride - 1) // stride, (w + stride - 1) // stride), dtype=np.float32)
    sel = (rays.ray_camera == camera) & (rays.ray_batch == 0)
    px = rays.ray_pixel[sel].cpu().numpy()
    cols, rows = (px[:, 0] // stride).astype(int), (px[:, 1] // stride).astype(int)
    img[rows, cols] = rays.depth_pred[sel].cpu().numpy()
    return img


def _timing_line(key: str, value) -> str:
    if isinstance(value, float) and key.endswith("_seconds"):
        return f"- {key.replace('_', ' ')}: {value:.1f} s"
    if isinstance(value, float):
        return f"- {key.replace('_', ' ')}: {value:.2f}"
    return f"- {key.replace('_', ' ')}: {value}"


def _config_value(cfg, key: str):
    value = cfg
    for part in key.split("."):
        value = getattr(value, part)
    return value


def _override_text(value) -> str:
    """A config value as ``--set`` takes it (true / false, [1,2,3], plain strings and numbers)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return "[" + ",".join(_override_text(v) for v in value) + "]"
    return str(value)


def recipe_text(cfg, procs: int) -> str:
    """The report's one-line recipe: preset :data:`PRESET` as its deltas over ``synthetic`` (:func:`recipe`,
    read from the preset), then where ``cfg`` differs from the preset at those keys (a ``--set`` on top)."""
    from hybridocc.config import preset_base

    deltas = recipe()
    text = " + ".join([f"preset `{PRESET}` = preset `{preset_base(PRESET)}`",
                       *(f"`{key}={_override_text(value)}`" for key, value in deltas)])
    changed = [f"`{key}={_override_text(_config_value(cfg, key))}`" for key, value in deltas
               if _config_value(cfg, key) != value]
    if changed:
        text += "; with " + " + ".join(changed)
    return text + (f", {procs} data-parallel training processes" if procs > 1 else "")


def write_report(report_dir: Path, results: dict, panels: list, cfg, run_dir: Path, timings: dict) -> None:
    from hybridocc.config import dump_yaml
    from hybridocc.engine.logging import read_log
    from hybridocc.viz.colors import palette
    from hybridocc.viz.panels import save_depth_comparison, save_learning_curve, save_scene_panel, save_sparse_queries
    from hybridocc.viz.viewer import write_html_viewer

    report_dir.mkdir(parents=True, exist_ok=True)
    records = [r for r in read_log(run_dir / "log.jsonl")]
    train_props = training_proposals(records)
    targets = geometry_targets(results)
    validation = [{k: r.get(k) for k in ("step", "iou", "miou", "above_ground_iou", "non_ground_iou")}
                  for r in records if r.get("kind") == "val"]
    write_json(report_dir / "metrics.json", {**results, "timings": timings,
                                             **({"training_proposals": train_props} if train_props else {}),
                                             **({"validation": validation} if validation else {}),
                                             "geometry_targets": targets})
    grid = cfg.data.grid
    from hybridocc.geometry import VoxelGrid

    vgrid = VoxelGrid(grid.lo, grid.hi, grid.shape)
    pictures = []
    for i, p in enumerate(panels):
        f = f"scene_{i}_{p['token']}.png"
        save_scene_panel(report_dir / f, p["images"], p["camera_names"], p["gt"], p["pred"], dataset="nuscenes",
                         title=f"val scene {p['token']}: cameras, GT vs HybridOcc", grid=vgrid)
        pictures.append(f)
        f = f"queries_{i}.png"
        save_sparse_queries(report_dir / f, p["queries"], dataset="nuscenes", title="selected queries per level")
        pictures.append(f)
        if p["rendered"] is not None:
            f = f"depth_{i}.png"
            save_depth_comparison(report_dir / f, p["images"][0], p["rendered"], p["lidar"], cfg.data.depth_max,
                                  title=f"{p['camera_names'][0]}: NeRF rendered depth (V4) vs LiDAR")
            pictures.append(f)
    if panels:
        write_html_viewer(report_dir / "viewer.html", {"GT": panels[0]["gt"], "HybridOcc": panels[0]["pred"]},
                          vgrid.voxel_size, vgrid.lo, dataset="nuscenes", title=f"val scene {panels[0]['token']}")
    curve = [{"step": r["step"], "loss_total": r.get("total"),
              **{k: v for k, v in r.items() if k in ("loss_exp", "loss_imp", "lr")}}
             for r in records if r.get("kind") == "train"]
    val_curve = [{"step": r["step"], "val_iou": r.get("iou"), "val_miou": r.get("miou")} for r in records if r.get("kind") == "val"]
    if curve:
        save_learning_curve(report_dir / "learning_curve.png", curve + val_curve, title="HybridOcc on the synthetic benchmark")
    names = list(palette("nuscenes")[0])
    rows = ["| method | SC IoU | SSC mIoU | " + " | ".join(names[1:]) + " |",
            "|---|---|---|" + "---|" * (len(names) - 1)]
    for key, label in (("hybridocc", "HybridOcc (trained)"), ("prior", "per-voxel class prior"), ("empty", "all empty")):
        m = results[key]
        cells = " | ".join("–" if v != v else f"{100 * v:.1f}" for v in m["per_class_iou"])
        rows.append(f"| {label} | {100 * m['iou']:.2f} | {100 * m['miou']:.2f} | {cells} |")
    h, p = results["hybridocc"], results["prior"]
    geometry = _geometry_rows(results)
    nerf = _nerf_rows(h)
    if train_props:
        nerf += ["", "Training proposals (implicit-only: in O_imp, not in O_exp; the last quarter of the steps): " +
                 "; ".join(f"V{r['level']} {r['per_sample']:.0f} per sample, precision {_pct(r['precision'])} %"
                           for r in train_props)]
    verdict = (f"SC IoU {100 * h['iou']:.1f} vs prior {100 * p['iou']:.1f} (needs ≥ +10 points: "
               f"{'yes' if h['iou'] >= p['iou'] + 0.10 else 'NO'}); SSC mIoU {100 * h['miou']:.1f} vs prior "
               f"{100 * p['miou']:.1f} (needs ≥ 1.5×: {'yes' if h['miou'] >= 1.5 * p['miou'] else 'NO'})")
    if targets:
        verdict += "\n\nGeometry targets: " + "; ".join(
            f"{t['name']} {t['value']:.1f} (needs ≥ {t['needs']:g}{t['unit']}: {'yes' if t['met'] else 'NO'})"
            for t in targets)
    val_rows = validation_rows(records, results["step"])
    procs = timings.get("train_processes", 1)
    recipe_line = recipe_text(cfg, procs)
    md = [
        "# hybridocc demo report", "",
        f"HybridOcc ({recipe_line}) trained for {results['step']} steps on the embedded synthetic surround "
        f"benchmark and evaluated on {results['num_val_samples']} held-out val scenes (never seen in training).", "",
        "## Results (val split, %)", "", *rows, "", verdict, "",
        *([f"RayIoU {_pct(h['rayiou']['rayiou'])} (@1 {_pct(h['rayiou']['rayiou@1'])}, @2 "
           f"{_pct(h['rayiou']['rayiou@2'])}, @4 {_pct(h['rayiou']['rayiou@4'])}; rays from the "
           f"{h['rayiou'].get('origins', 'current frame')})", ""] if h.get("rayiou") else []),
        "## Geometry above the ground (val split)", "", *geometry, "",
        *(["## Validation during training", "", *val_rows, ""] if val_rows else []),
        *(["## NeRF branch (val split)", "", *nerf, ""] if nerf else []),
        "## Timing", "",
        *[_timing_line(k, v) for k, v in timings.items()], "",
        "## Pictures", "", *[f"![{f}]({f})" for f in pictures],
        *(["", "![learning curve](learning_curve.png)"] if curve else []), "",
        "3D viewer (offline, self-contained): [viewer.html](viewer.html)", "",
        "## Config (resolved)", "", "```yaml", dump_yaml(cfg).rstrip(), "```", "",
    ]
    _write_text(report_dir / "report.md", "\n".join(md))


def training_proposals(records: list[dict], share: float = 0.25) -> list[dict]:
    """From a run's log records: per NeRF level, the implicit-only training proposals per sample and their
    precision against the GT (the ``imp_n_<l>`` / ``imp_tp_<l>`` terms) over the last ``share`` of the logged
    training steps -> [{"level", "per_sample", "precision"}] (precision None without proposals)."""
    train = [r for r in records if r.get("kind") == "train"]
    train = train[int(len(train) * (1 - share)):]
    out = []
    for level in sorted({int(k[len("imp_n_"):]) for r in train for k in r if k.startswith("imp_n_")}):
        n = [r[f"imp_n_{level}"] for r in train if f"imp_n_{level}" in r]
        tp = sum(r.get(f"imp_tp_{level}", 0.0) for r in train if f"imp_n_{level}" in r)
        out.append({"level": level, "per_sample": sum(n) / len(n), "precision": tp / sum(n) if sum(n) else None})
    return out


GEOMETRY_TARGETS = (("above-ground SC IoU", ("above_ground", "iou"), 25.0, " %"),
                    ("non-ground SC IoU", ("non_ground", "iou"), 45.0, " %"))
"""The report's geometry targets: (name, key path in the metrics, needed value in %, unit); and SSC mIoU at
:data:`MIOU_PRIOR_TARGET` × the per-voxel prior's."""
MIOU_PRIOR_TARGET = 4.0


def geometry_targets(results: dict) -> list[dict]:
    """[{"name", "value", "needs", "unit", "met"}] of the trained model against the report's targets (values
    in %; the mIoU one as a multiple of the prior's mIoU); metrics it lacks are left out."""
    h, p = results["hybridocc"], results.get("prior") or {}
    out = []
    for name, (key, sub), needs, unit in GEOMETRY_TARGETS:
        v = (h.get(key) or {}).get(sub)
        if isinstance(v, (int, float)) and v == v:
            out.append({"name": name, "value": 100 * v, "needs": needs, "unit": unit, "met": 100 * v >= needs})
    if isinstance(p.get("miou"), (int, float)) and p["miou"] > 0:
        ratio = h["miou"] / p["miou"]
        out.append({"name": "SSC mIoU / prior", "value": ratio, "needs": MIOU_PRIOR_TARGET, "unit": "×",
                    "met": ratio >= MIOU_PRIOR_TARGET})
    return out


def validation_rows(records: list[dict], total_steps: int) -> list[str]:
    """Markdown: the trainer's validations (log records of kind "val") as step, share of the budget, SC IoU,
    SSC mIoU, above-ground and non-ground SC IoU (%); [] without validations."""
    val = [r for r in records if r.get("kind") == "val"]
    if not val:
        return []
    rows = ["| step | budget | SC IoU | SSC mIoU | above-ground SC IoU | non-ground SC IoU |",
            "|---|---|---|---|---|---|"]
    for r in val:
        share = f"{100 * r['step'] / total_steps:.0f} %" if total_steps else "–"
        rows.append(f"| {r['step']} | {share} | {_pct(r.get('iou'))} | {_pct(r.get('miou'))} | "
                    f"{_pct(r.get('above_ground_iou'))} | {_pct(r.get('non_ground_iou'))} |")
    return rows


def _pct(v) -> str:
    return "–" if v is None or v != v else f"{100 * v:.1f}"


def _geometry_rows(results: dict) -> list[str]:
    """Markdown: above-ground SC IoU (z-layers >= 1 pooled), non-ground SC IoU and every z-layer's SC IoU
    (predicted / GT occupied voxels) of HybridOcc and the baselines."""
    first = results["hybridocc"].get("by_height") or []
    head = ["| method | above-ground SC IoU | non-ground SC IoU | " + " | ".join(f"z{r['z']}" for r in first) + " |",
            "|---|---|---|" + "---|" * len(first)]
    for key, label in (("hybridocc", "HybridOcc"), ("prior", "per-voxel class prior"), ("empty", "all empty")):
        m = results[key]
        a, g = m.get("above_ground") or {}, m.get("non_ground") or {}
        cells = " | ".join(f"{_pct(r['iou'])} ({r['pred']}/{r['gt']})" for r in m.get("by_height") or [])
        head.append(f"| {label} | {_pct(a.get('iou'))} ({a.get('pred', 0)}/{a.get('gt', 0)}) | "
                    f"{_pct(g.get('iou'))} | {cells} |")
    return [*head, "", "Per z-layer: SC IoU % (predicted / GT occupied voxels over the split)."]


def _nerf_rows(h: dict) -> list[str]:
    """Markdown: rendered depth vs LiDAR and the implicit proposals alone, per NeRF level."""
    depth = {r["level"]: r for r in h.get("depth") or []}
    props = {r["level"]: r for r in h.get("nerf_proposals") or []}
    if not depth and not props:
        return []
    rows = ["| level | depth AbsRel | RMSE (m) | δ1 | LiDAR rays | NeRF proposals: precision | recall | per sample "
            "| recall where O_exp misses |",
            "|---|---|---|---|---|---|---|---|---|"]
    for level in sorted(set(depth) | set(props)):
        d, q = depth.get(level, {}), props.get(level, {})
        rows.append(f"| V{level} | {d.get('abs_rel', float('nan')):.3f} | {d.get('rmse', float('nan')):.2f} | "
                    f"{d.get('delta1', float('nan')):.3f} | {d.get('rays', 0)} | {_pct(q.get('precision'))} % | "
                    f"{_pct(q.get('recall'))} % | {q.get('pred_per_sample') or 0:.0f} | "
                    f"{_pct(q.get('recall_beyond_explicit'))} % of {q.get('missed_per_sample') or 0:.0f} |")
    from hybridocc.engine.evaluate import EVAL_RAYS_PER_CAMERA

    return [*rows, "", f"Depth over the LiDAR rays whose hit lies inside the grid (up to {EVAL_RAYS_PER_CAMERA} per "
                       "camera and scene, fixed seeds); proposals: O_imp of the field at every voxel; the last column: "
                       "its recall on the GT voxels per sample outside O_exp, the only ones the union can add."]


def _procs_arg(text: str):
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number of processes >= 1, got {text!r}")
    return value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="hybridocc.demo", description=__doc__)
    ap.add_argument("--out", default="runs/demo")
    ap.add_argument("--num-train", type=int, default=DEFAULTS["num_train"])
    ap.add_argument("--num-val", type=int, default=DEFAULTS["num_val"])
    ap.add_argument("--steps", type=int, default=DEFAULTS["steps"])
    ap.add_argument("--seed", type=int, default=DEFAULTS["seed"])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--procs", default="auto", type=_procs_arg,
                    help="training processes (gloo data-parallel ranks sharing the global batch); auto = 2 on a "
                         "CPU-only machine with >= 2 cores, else 1")
    ap.add_argument("--force", action="store_true",
                    help="train again from scratch in <out>/run (e.g. it holds a run of an older demo config)")
    args = ap.parse_args(argv)
    try:
        return _run(args)
    except (DemoError, ValueError) as exc:  # bad flags / overrides, a run folder of another config, failed ranks
        print(f"demo: error: {exc}", file=sys.stderr)
        return 1


def _run(args) -> int:
    out = Path(args.out)
    data_dir, run_dir, report_dir = out / "data", out / "run", out / "report"
    t_all = time.time()
    timings: dict = {}

    _stage(f"1/4 synthetic benchmark -> {data_dir}")
    t0 = time.time()
    meta = ensure_dataset(data_dir, args.num_train, args.num_val, args.seed)
    timings["synth_seconds"] = time.time() - t0

    _stage(f"2/4 train HybridOcc (preset {PRESET}, {args.steps} steps) -> {run_dir}")
    from hybridocc.engine.checkpoint import latest_checkpoint
    from hybridocc.engine.trainer import TrainOptions, run_dir_decision, train

    cfg = demo_config(data_dir, args.steps, args.overrides)
    procs = auto_procs(cfg) if args.procs == "auto" else args.procs
    per_rank = rank_overrides(cfg, procs)
    resume = ((run_dir / "config.yaml").is_file() or latest_checkpoint(run_dir) is not None) and not args.force
    print(f"training processes: {procs}" + (f" (data-parallel gloo ranks: {', '.join(per_rank)})" if per_rank else ""))
    t0 = time.time()
    # the run folder's verdict here, in one line, before any rank starts (the trainer checks it again)
    ranked = demo_config(data_dir, args.steps, [*args.overrides, *per_rank])
    verdict, why = run_dir_decision(ranked, run_dir, TrainOptions(resume=resume, force=args.force))
    if verdict == "error":
        raise DemoError(why.replace("use another --out, or --force to start over there",
                                    f"use another --out, the demo's --force, or delete {run_dir} to start over"))
    if procs > 1:
        res = train_ddp(demo_overrides(data_dir, args.steps, args.overrides) + per_rank, data_dir, run_dir, procs,
                        resume, args.force)
    else:
        res = vars(train(cfg, run_dir, str(data_dir), TrainOptions(resume=resume, force=args.force)))
    timings["train_seconds"] = time.time() - t0
    timings["train_processes"] = procs
    timings["train_samples_per_second"] = res.get("samples_per_second", float("nan"))
    if res["status"] != "finished":
        print("training interrupted; rerun `make demo` to continue", file=sys.stderr)
        return 3

    _stage("3/4 evaluate HybridOcc and the baselines on the val split")
    results, panels, cfg = evaluate_all(run_dir, data_dir, report_dir)
    timings["eval_seconds"] = results.pop("eval_seconds")

    _stage(f"4/4 report -> {report_dir}")
    timings["total_seconds_this_run"] = time.time() - t_all
    timings["dataset_scenes_per_second"] = meta.get("scenes_per_second", float("nan"))
    write_report(report_dir, results, panels, cfg, run_dir, timings)
    h, p, e = results["hybridocc"], results["prior"], results["empty"]
    above, nong = (h.get("above_ground") or {}).get("iou"), (h.get("non_ground") or {}).get("iou")
    print(f"demo: HybridOcc SC IoU {100 * h['iou']:.1f} / SSC mIoU {100 * h['miou']:.1f} (above-ground SC IoU "
          f"{_pct(above)}, non-ground {_pct(nong)}) | prior {100 * p['iou']:.1f} / "
          f"{100 * p['miou']:.1f} | empty {100 * e['iou']:.1f} / {100 * e['miou']:.1f} -> {report_dir / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
