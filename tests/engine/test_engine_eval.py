"""Evaluation plumbing with stub models that know the answer, and the eval / predict CLI verbs end to end."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from tests.helpers.engine_data import GRID_SHAPE, engine_config

from hybridocc.cli import main as cli_main
from hybridocc.data.batch import collate
from hybridocc.data.datasets import build_dataset
from hybridocc.data.formats import read_occ3d_npz, read_surroundocc_npy
from hybridocc.engine.checkpoint import checkpoint_path
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.engine.inference import load_model
from hybridocc.geometry import VoxelGrid
from hybridocc.model.build import build_grid
from hybridocc.model.outputs import HybridOccOutput, LevelOutput, dense_prediction

WRONG = 7  # a class the stubs write where the answer does not count (ignore / outside the camera mask)


class AnswerModel(nn.Module):
    """forward(batch) -> one-hot logits of ``answer(batch)`` (B, X, Y, Z) long on the finest grid."""

    def __init__(self, grid: VoxelGrid, num_classes: int, answer):
        super().__init__()
        self.grid, self.num_classes, self.answer = grid, num_classes, answer
        self.anchor = nn.Parameter(torch.zeros(()))  # evaluate_model toggles train/eval

    def forward(self, batch) -> HybridOccOutput:
        labels = self.answer(batch)
        logits = torch.nn.functional.one_hot(labels, self.num_classes).permute(0, 4, 1, 2, 3).float()
        return HybridOccOutput(levels=[LevelOutput(), LevelOutput(), LevelOutput(),
                                       LevelOutput(prediction=dense_prediction(logits, self.grid))])


def oracle(batch) -> torch.Tensor:
    """The GT with every ignore (255) voxel replaced by a wrong class: ignore must not be scored."""
    return torch.where(batch.voxels == 255, torch.full_like(batch.voxels, WRONG), batch.voxels)


def _gt_volumes(dataset) -> list[np.ndarray]:
    return [read_surroundocc_npy(rec.occ_path, GRID_SHAPE, 17) for rec in dataset.records]


class _WithIgnore(torch.utils.data.Dataset):
    """A split with every 5th voxel (flat C order) set to 255 (SurroundOcc's noise label), empty or not."""

    def __init__(self, base):
        self.base, self.records = base, base.records

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i):
        sample = self.base[i]
        vox = sample.voxels.clone()
        vox.view(-1)[::5] = 255
        return dataclasses.replace(sample, voxels=vox)


def test_oracle_prediction_scores_iou_and_miou_one(engine_data):
    cfg = engine_config()
    val = _WithIgnore(build_dataset(cfg, "val", str(engine_data)))
    model = AnswerModel(build_grid(cfg), cfg.data.num_classes, oracle)
    res = evaluate_model(model, val, cfg, progress=False, max_samples=0)
    assert res["num_samples"] == 3
    assert res["iou"] == 1.0 and res["miou"] == 1.0 and res["precision"] == 1.0 and res["recall"] == 1.0
    present = set(np.unique(np.concatenate([v.ravel() for v in _gt_volumes(val)]))) - {0, 255}
    assert len(present) >= 3
    per_class = res["per_class_iou"]
    assert len(per_class) == 16
    for c in range(1, 17):  # classes present: 1; absent from GT and prediction: NaN (left out of the mean)
        assert per_class[c - 1] == 1.0 if c in present else math.isnan(per_class[c - 1]), c

    ray = res["rayiou"]  # the synthetic benchmark: rays from the LiDAR (the grid frame's origin)
    assert ray["rayiou"] == 1.0 and ray["rayiou@1"] == 1.0 and ray["origins"] == "current frame"
    assert ray["num_rays"] > 1000 and len(ray["per_class"]) == 16 and "empty" not in ray["per_class"]

    empty = evaluate_model(AnswerModel(build_grid(cfg), 17, lambda b: torch.zeros_like(b.voxels)), val, cfg,
                           progress=False, max_samples=0)
    assert empty["iou"] == 0.0 and empty["miou"] == 0.0  # the same plumbing can fail
    assert empty["rayiou"]["rayiou"] == 0.0 and empty["rayiou"]["num_rays"] == ray["num_rays"]


def test_one_wrong_voxel_is_scored_over_the_whole_dataset(engine_data):
    """Counts are summed over samples (one big volume): one occupied voxel of class c predicted empty in
    sample 0 gives SC IoU (N - 1) / N and IoU_c (n_c - 1) / n_c with N, n_c counted over all samples."""
    cfg = engine_config()
    val = build_dataset(cfg, "val", str(engine_data))
    gts = _gt_volumes(val)
    first = gts[0]
    x, y, z = np.argwhere((first > 0) & (first != 255))[0]
    c = int(first[x, y, z])
    token0 = val.records[0].token

    def answer(batch):
        labels = oracle(batch).clone()
        for b, meta in enumerate(batch.meta):
            if meta.token == token0:
                labels[b, x, y, z] = 0
        return labels

    res = evaluate_model(AnswerModel(build_grid(cfg), 17, answer), val, cfg, progress=False, max_samples=0)
    stacked = np.stack(gts)
    n_occ = int(((stacked > 0) & (stacked != 255)).sum())
    n_c = int((stacked == c).sum())
    assert res["iou"] == pytest.approx((n_occ - 1) / n_occ, abs=1e-12)
    assert res["recall"] == pytest.approx((n_occ - 1) / n_occ, abs=1e-12) and res["precision"] == 1.0
    assert res["per_class_iou"][c - 1] == pytest.approx((n_c - 1) / n_c, abs=1e-12)


class _WithCameraMask(torch.utils.data.Dataset):
    """The synthetic val split with Occ3D's mask_camera (occ3d/<token>/labels.npz next to the GT)."""

    def __init__(self, base, root: Path):
        self.base, self.root = base, root

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i):
        sample = self.base[i]
        labels = read_occ3d_npz(self.root / "occ3d" / sample.meta.token / "labels.npz", GRID_SHAPE)
        return dataclasses.replace(sample, mask_camera=torch.from_numpy(labels.mask_camera.astype(bool)))


def test_oracle_under_the_occ3d_metric_maps_labels_and_masks(engine_data):
    if not (Path(engine_data) / "occ3d").is_dir():
        pytest.skip("the hand-made fallback dataset has no Occ3D labels (hybridocc.synth not importable)")
    cfg = engine_config("eval.metric=occ3d")
    val = _WithCameraMask(build_dataset(cfg, "val", str(engine_data)), Path(engine_data))
    masks = [val[i].mask_camera for i in range(len(val))]
    assert 0 < sum(int(m.sum()) for m in masks) < sum(m.numel() for m in masks)

    def outside_wrong(batch):  # right inside the camera mask, wrong everywhere outside it
        return torch.where(batch.mask_camera, oracle(batch), torch.full_like(batch.voxels, WRONG))

    res = evaluate_model(AnswerModel(build_grid(cfg), 17, outside_wrong), val, cfg, progress=False, max_samples=0)
    assert res["miou"] == 1.0 and res["iou"] == 1.0
    assert len(res["per_class_iou"]) == 17 and math.isnan(res["per_class_iou"][0])  # "others": absent
    shifted = evaluate_model(AnswerModel(build_grid(cfg), 17, lambda b: torch.where(b.mask_camera, torch.full_like(
        b.voxels, WRONG), oracle(b))), val, cfg, progress=False, max_samples=0)
    assert shifted["miou"] < 0.5  # the mask is really applied: wrong inside it is scored
    assert res["rayiou"]["rayiou"] < 1.0  # RayIoU takes no camera mask: the wrong labels outside it count
    assert len(res["rayiou"]["per_class"]) == 17 and "free" not in res["rayiou"]["per_class"]


def test_eval_cli_writes_json(finished_run, engine_data, tmp_path, capsys):
    ckpt = checkpoint_path(finished_run, 4)
    out = tmp_path / "eval.json"
    rc = cli_main(["eval", "--checkpoint", str(ckpt), "--data", str(engine_data), "--json", str(out), "--no-progress"])
    assert rc == 0
    capsys_lines = capsys.readouterr().out.splitlines()
    (line,) = [ln for ln in capsys_lines if ln.startswith("eval:")]
    assert line.startswith("eval: 3 samples, SC IoU ")
    (ray_line,) = [ln for ln in capsys_lines if ln.startswith("rayiou: RayIoU ")]
    res = json.loads(out.read_text())
    assert res["num_samples"] == 3 and res["step"] == 4 and res["split"] == "val" and res["checkpoint"] == str(ckpt)
    assert 0.0 <= res["iou"] <= 1.0 and len(res["per_class_iou"]) == 16
    finite = [v for v in res["per_class_iou"] if v is not None]  # strict JSON: null for an undefined class
    assert res["miou"] == pytest.approx(sum(finite) / len(finite))
    assert f"{res['iou']:.4f}" in line and f"{res['miou']:.4f}" in line
    # the geometry above the ground (every model); no NeRF branch in this run: no depth or NeRF proposals
    assert [r["z"] for r in res["by_height"]] == list(range(GRID_SHAPE[2]))
    assert all({"z", "iou", "gt", "pred"} <= set(r) for r in res["by_height"])
    assert "iou" in res["non_ground"] and "iou" in res["above_ground"]
    assert "depth" not in res and "nerf_proposals" not in res
    assert f"RayIoU {res['rayiou']['rayiou']:.4f} " in ray_line and ray_line.endswith("origins: current frame")


def test_eval_measures_the_nerf_branch(engine_data, tmp_path, capsys):
    """With the NeRF branch: rendered depth per level and the implicit proposals alone, in the JSON and printed;
    the prediction is the one of the plain forward (measuring changes nothing)."""
    from tests.helpers.engine_data import finished_run_in

    run = finished_run_in(tmp_path / "nerf", engine_data, 1, "model.nerf.enabled=true")
    ckpt = checkpoint_path(run, 1)
    out = tmp_path / "eval.json"
    rc = cli_main(["eval", "--checkpoint", str(ckpt), "--data", str(engine_data), "--json", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    assert [r["level"] for r in res["depth"]] == [2, 3, 4]
    assert all({"level", "abs_rel", "rmse", "delta1"} <= set(r) and r["rays"] > 0 for r in res["depth"])
    assert [r["level"] for r in res["nerf_proposals"]] == [2, 3, 4]
    assert all({"level", "precision", "recall"} <= set(r) for r in res["nerf_proposals"])
    assert "rendered depth V4: AbsRel" in printed and "NeRF proposals V4: precision" in printed
    assert "geometry: above-ground SC IoU" in printed
    # the same prediction as an unmeasured forward
    model, cfg, _ = load_model(ckpt)
    sample = collate([build_dataset(cfg, "val", str(engine_data))[0]])
    with torch.no_grad():
        plain = model.eval()(sample).labels()
        from hybridocc.engine.evaluate import _forward_measured

        measured = _forward_measured(model, sample, model.branch.level_ids, seed=0)
    assert torch.equal(plain, measured.labels())
    assert all(measured.levels[l].implicit_measured is not None for l in model.branch.level_ids)
    assert model.branch.measure_everywhere is False  # switched off again


def test_predict_cli_writes_surroundocc_npy_per_sample(finished_run, engine_data, tmp_path, capsys):
    """Inference on an infos pkl with only the images next to it (no GT, no LiDAR files)."""
    ckpt = checkpoint_path(finished_run, 4)
    images_only = tmp_path / "images_only"
    shutil.copytree(Path(engine_data) / "samples", images_only / "samples", ignore=shutil.ignore_patterns("LIDAR*"))
    shutil.copy(Path(engine_data) / "infos_val.pkl", images_only / "infos_val.pkl")
    info = images_only / "infos_val.pkl"
    out = tmp_path / "pred"
    rc = cli_main(["predict", "--checkpoint", str(ckpt), "--info", str(info), "--out", str(out),
                   "--json", str(tmp_path / "p.json")])
    assert rc == 0 and "predict: wrote 3 predictions" in capsys.readouterr().out
    model, cfg, _ = load_model(ckpt)
    val = build_dataset(cfg, "val", str(engine_data))
    assert sorted(p.stem for p in out.glob("*.npy")) == sorted(r.token for r in val.records)
    assert len(list(out.glob("*.png"))) == 3
    with torch.no_grad():
        for i, rec in enumerate(val.records):
            vol = read_surroundocc_npy(out / f"{rec.token}.npy", tuple(cfg.data.grid.shape), cfg.data.num_classes)
            assert vol.shape == tuple(cfg.data.grid.shape) == GRID_SHAPE
            expected = model(collate([val[i]])).labels()[0].numpy()
            assert np.array_equal(vol, expected.astype(np.uint8)), rec.token
    assert json.loads((tmp_path / "p.json").read_text())["num_samples"] == 3
