"""benchmarks/depth_breakdown.py: the parts against a hand count, and the script on a tiny trained checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.helpers.bench_scripts import load_benchmark
from tests.helpers.engine_data import finished_run_in


def _script():
    load_benchmark("depth_floor")  # the script imports its voxel entry as ``depth_floor``, its folder's module
    return load_benchmark("depth_breakdown")


def test_parts_equal_a_hand_count():
    bd = _script()
    lidar = np.array([2.0, 4.0, 8.0, 12.0, 3.0, 6.0, 20.0])
    rendered = np.array([2.2, 4.0, 6.0, 12.0, 6.0, 6.6, 10.0])
    entry = np.array([1.8, 3.6, 7.0, 11.0, 2.7, np.nan, 18.0])  # the 6th ray meets no occupied voxel: left out
    layer = np.array([0, 0, 0, 0, 2, 1, 3])
    rows = {r["part"]: r for r in bd.breakdown(lidar, rendered, entry, layer)}
    err = np.abs(rendered - lidar) / lidar  # 0.1, 0, 0.25, 0, 1, (0.1), 0.5
    total = err[[0, 1, 2, 3, 4, 6]].sum()
    assert rows["all"]["rays"] == 6 and rows["all"]["abs_rel"] == pytest.approx(total / 6)
    g, gn, gf = rows["ground layer"], rows["ground layer, < 10 m"], rows["ground layer, >= 10 m"]
    assert (g["rays"], gn["rays"], gf["rays"]) == (4, 3, 1)
    assert g["abs_rel"] == pytest.approx(0.35 / 4) and g["share_of_error"] == pytest.approx(0.35 / total)
    assert g["entry_abs_rel"] == pytest.approx(np.mean([0.1, 0.1, 1 / 8, 1 / 12]))
    assert g["median_ratio"] == pytest.approx(np.median([1.1, 1.0, 0.75, 1.0]))
    near, far = rows["above it, < 5 m"], rows["above it, >= 5 m"]
    assert (near["rays"], far["rays"]) == (1, 1) and near["median_ratio"] == pytest.approx(2.0)
    assert far["abs_rel"] == pytest.approx(0.5) and rows["above it"]["share_of_rays"] == pytest.approx(2 / 6)
    assert sum(rows[p]["share_of_error"] for p in ("ground layer", "above it")) == pytest.approx(1.0)


def test_the_script_on_a_trained_checkpoint(engine_data, tmp_path_factory, tmp_path, capsys):
    bd = _script()
    run = finished_run_in(tmp_path_factory.mktemp("nerf_run") / "run", engine_data, 2, "model.nerf.enabled=true",
                          "model.nerf.sphere_unet=false")
    ckpt = next((run / "checkpoints").glob("*.pt"))
    out = tmp_path / "breakdown.json"
    assert bd.main(["--checkpoint", str(ckpt), "--data", str(engine_data), "--scenes", "2", "--json", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert payload["level"] == 4 and payload["scenes"] == 2 and payload["rays"] > 0
    parts = {r["part"]: r for r in payload["parts"]}
    assert parts["all"]["rays"] > 0 and parts["all"]["abs_rel"] >= 0
    assert parts["ground layer"]["rays"] + parts["above it"]["rays"] == parts["all"]["rays"]
    assert "V4 rendered depth on" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="val scenes"):
        bd.main(["--checkpoint", str(ckpt), "--data", str(engine_data), "--scenes", "99", "--json", str(out)])
