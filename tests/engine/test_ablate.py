"""``hybridocc ablate``: the harness end to end on a tiny budget (2 rows x 2 seeds, 2 steps, 3 scenes), resume
skips finished runs, and the paired-difference CI against a hand computation."""

from __future__ import annotations

import json
import math

import pytest

from hybridocc.engine import ablate
from hybridocc.engine.ablate import ROWS, TABLES, mean_std, paired_ci, run_name, t975

TINY = (
    "model.backbone.fpn_channels=16", "model.transformer.embed_dims=[16,16,16,16]",
    "model.transformer.num_layers=[1,1,1,1]", "model.transformer.num_points=[2,2,2,2]", "model.nerf.width=16",
    "model.nerf.rays_per_camera=8", "model.nerf.num_candidates=16", "model.nerf.points_per_ray=8",
    "model.nerf.bce_voxels=64", "train.batch_size=1", "train.warmup_steps=1", "train.check_samples=0",
    "data.num_workers=0", "train.threads=1", "data.image_hw=[48,80]",
)


def test_paired_ci_matches_a_hand_computation():
    # d = row - ref = [0.1, 0.2, 0.05]: mean 0.116667, sd = sqrt((0.016667^2 + 0.083333^2 + 0.066667^2) / 2)
    # = 0.076376, half width = t(0.975, 2) * sd / sqrt(3) = 4.303 * 0.0763763 / 1.7320508 = 0.189744
    d = paired_ci([0.3, 0.5, 0.4], [0.2, 0.3, 0.35])
    assert d["n"] == 3 and d["mean"] == pytest.approx(0.116667, abs=1e-6) and d["std"] == pytest.approx(0.076376, abs=1e-6)
    assert d["ci95"] == pytest.approx([0.116667 - 0.189744, 0.116667 + 0.189744], abs=2e-6)
    # two seeds: t(0.975, 1) = 12.706; d = [0.1, 0.3] -> mean 0.2, sd 0.141421, half = 12.706 * 0.141421 / 1.414214
    two = paired_ci([0.5, 0.6], [0.4, 0.3])
    assert two["ci95"] == pytest.approx([0.2 - 1.2706, 0.2 + 1.2706], abs=1e-6)
    one = paired_ci([0.5], [0.4])
    assert one["mean"] == pytest.approx(0.1) and all(math.isnan(v) for v in one["ci95"])
    assert mean_std([1.0, 2.0, 3.0]) == pytest.approx((2.0, 1.0))
    assert t975(1) == 12.706 and t975(2) == 4.303 and t975(30) == 2.042 and t975(1000) == 1.96
    with pytest.raises(ValueError, match="pair"):
        paired_ci([0.1, 0.2], [0.1])


def test_rows_and_tables_are_the_papers():
    assert set(ROWS) == {"full", "no-nerf", "no-transformer", "no-sparse-conv", "hierarchical-64",
                         "probabilistic-32", "occupancy-aware-16", "occupancy-aware-32", "occupancy-aware-64",
                         "tiny-field", "surroundocc"}
    assert set(TABLES["iv"]) == {"full", "no-nerf", "no-transformer", "no-sparse-conv"}
    assert run_name("occupancy-aware-32") == "full" and run_name("no-nerf") == "no-nerf"
    # every row's overrides are valid config keys / values on the synthetic preset
    from hybridocc.config import load_config

    for row, ov in ROWS.items():
        cfg = load_config("synthetic", overrides=list(ov))
        assert cfg.model.nerf.points_per_ray == {"occupancy-aware-16": 16, "occupancy-aware-64": 64,
                                                 "hierarchical-64": 64}.get(row, 32) or row == "surroundocc"
    assert load_config("synthetic", overrides=list(ROWS["no-transformer"])).model.nerf.sampler == "probabilistic"


def _plan(logs: list[str]) -> str:
    return next(line for line in logs if " runs (" in line)


def test_end_to_end_tiny_budget_and_resume(tmp_path):
    out = tmp_path / "tables"
    logs: list[str] = []
    payload = ablate.main("iv", out, steps=2, seeds=2, num_train=2, num_val=1, extra=TINY,
                          only=("full", "no-nerf"), log=logs.append)
    assert "(0 finished, 4 to go)" in _plan(logs)
    assert any("ETA" in line for line in logs)
    results = json.loads((out / "results.json").read_text())
    assert [r["iou"] for r in results["runs"]] == [r["iou"] for r in payload["runs"]]
    runs = results["runs"]
    assert [(r["row"], r["seed"]) for r in runs] == [("no-nerf", 0), ("no-nerf", 1), ("full", 0), ("full", 1)]
    for r in runs:
        assert {"table", "row", "seed", "iou", "miou", "per_class_iou", "steps", "wall_s", "commit"} <= set(r)
        assert r["table"] == "iv" and r["steps"] == 2 and 0.0 <= r["iou"] <= 1.0 and len(r["per_class_iou"]) == 16
        assert r["wall_s"] > 0 and r["commit"] and r["loss_curve"] and r["loss_curve"][-1][0] <= 2
        # the synthetic val scenes carry mask_camera: visible / occluded results are present
        assert set(r["visible"]) == {"iou", "miou", "per_class_iou"} and set(r["range"]) == {"0-20", "20-35", "35+"}
    # seeds are paired and differ: the same seed gives the same data order in both rows, another seed another init
    assert runs[2]["iou"] != runs[3]["iou"] or runs[2]["per_class_iou"] != runs[3]["per_class_iou"]
    s = results["summary"]["iv"]
    ref = [r["iou"] for r in runs if r["row"] == "full"]
    row = [r["iou"] for r in runs if r["row"] == "no-nerf"]
    assert s["no-nerf"]["iou"]["diff"]["mean"] == pytest.approx(sum(row) / 2 - sum(ref) / 2)
    assert s["no-nerf"]["iou"]["diff"]["ci95"] == pytest.approx(paired_ci(row, ref)["ci95"])
    md = (out / "tables.md").read_text()
    assert "Table IV" in md and "33.07" in md and "w.o. NeRF branch" in md
    png = (out / "table_iv.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # train runs on its own folder per (row, seed); a second invocation trains and evaluates nothing
    results_mtime = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/seed*/result.json")}
    assert len(results_mtime) == 4
    logs.clear()
    again = ablate.main("iv", out, steps=2, seeds=2, num_train=2, num_val=1, extra=TINY, only=("full", "no-nerf"),
                        log=logs.append)
    assert "(4 finished, 0 to go)" in _plan(logs) and not any("ETA" in line for line in logs)
    assert {p: p.stat().st_mtime_ns for p in results_mtime} == results_mtime
    assert [r["iou"] for r in again["runs"]] == [r["iou"] for r in runs]
    # a run whose result is missing (killed during its evaluation) continues from its checkpoint: no retraining
    victim = out / "runs" / "full" / "seed1"
    (victim / "result.json").unlink()
    ckpts = sorted((victim / "checkpoints").glob("*.pt"))
    logs.clear()
    ablate.main("iv", out, steps=2, seeds=2, num_train=2, num_val=1, extra=TINY, only=("full", "no-nerf"),
                log=logs.append)
    assert "(3 finished, 1 to go)" in _plan(logs)
    assert sorted((victim / "checkpoints").glob("*.pt")) == ckpts
    assert json.loads((victim / "result.json").read_text())["iou"] == runs[3]["iou"]


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="--table"):
        ablate.main("vii", tmp_path)
    with pytest.raises(ValueError, match="unknown row"):
        ablate.main("iv", tmp_path, only=("nope",))
    with pytest.raises(ValueError, match="none of them"):
        ablate.main("iv", tmp_path, only=("surroundocc",))
