"""benchmarks/bench_candidates.py on a tiny trained checkpoint (2 steps, NeRF on) and on the no-NeRF run."""

from __future__ import annotations

import json

import pytest

from tests.helpers.bench_scripts import load_benchmark
from tests.helpers.engine_data import finished_run_in


def _bench():
    return load_benchmark("bench_candidates")


@pytest.fixture(scope="module")
def nerf_ckpt(engine_data, tmp_path_factory):
    """The checkpoint of a finished 2-step run with the NeRF branch (the tests below only read it)."""
    run = finished_run_in(tmp_path_factory.mktemp("nerf_run") / "run", engine_data, 2, "model.nerf.enabled=true",
                          "model.nerf.sphere_unet=false")
    return next((run / "checkpoints").glob("*.pt"))


def test_bench_candidates_all_and_coarse_on_a_trained_checkpoint(engine_data, finished_run, nerf_ckpt, tmp_path,
                                                                  capsys):
    ckpt = nerf_ckpt
    no_nerf = next((finished_run / "checkpoints").glob("*.pt"))
    out = tmp_path / "candidates.json"
    bench = _bench()
    assert bench.main(["--checkpoint", str(ckpt), str(no_nerf), "--data", str(engine_data), "--thresholds", "0.0",
                       "1.0", "--dilation", "0", "--max-samples", "2", "--threads", "1", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    payload = json.loads(out.read_text())
    nerf, plain = payload["checkpoints"]
    modes = nerf["modes"]
    assert [(m["mode"], m["threshold"], m["dilation"]) for m in modes] == [("all", None, None), ("coarse", 0.0, 0),
                                                                            ("coarse", 1.0, 0)]
    for m in modes:
        assert m["num_samples"] == 2 and 0.0 <= m["iou"] <= 1.0 and m["miou"] is not None
        assert m["propose_s_median"] > 0 and len(m["propose_s"]) == 2 and m["propose_points_median"] >= 0
        assert [r["level"] for r in m["proposals"]] == [2, 3, 4]
        assert all(r["implicit_only_per_sample"] >= 0 and 0 <= r["recall"] <= 1 for r in m["proposals"])
        assert len(m["implicit_per_sample"]) == 4 and m["implicit_per_sample"][0] == 0
    everything, strict = modes[1], modes[2]
    assert modes[0]["propose_points_median"] > 0
    # θ_cand = 0: every voxel is a candidate, the same field evaluations and the same result as all
    assert everything["propose_points_median"] == modes[0]["propose_points_median"]
    assert everything["iou"] == pytest.approx(modes[0]["iou"], abs=1e-3)
    assert everything["propose_points_ratio"] == 1.0 and everything["delta_miou"] == pytest.approx(0.0, abs=1e-3)
    # θ_cand = 1, no dilation: only children of coarse voxels with occupancy exactly 1 (none after 2 steps)
    assert strict["propose_points_median"] < modes[0]["propose_points_median"]
    assert [m["mode"] for m in plain["modes"]] == ["all"] and "propose_s_median" not in plain["modes"][0]
    assert "coarse θ=0 d=0 image_first" in printed and "no NeRF branch" in printed and "implicit-only V2/V3/V4" in printed
    assert set(modes[0]["propose_points_per_level"]) == {"V2", "V3", "V4"}
    assert sum(modes[0]["propose_points_per_level"].values()) == pytest.approx(modes[0]["propose_points_median"], rel=0.5)
    assert all(m["proposal_views"] == "image_first" for m in modes)  # the checkpoint's (the default)


def test_bench_candidates_names_the_proposal_views(engine_data, nerf_ckpt, tmp_path, capsys):
    out = tmp_path / "views.json"
    assert _bench().main(["--checkpoint", str(nerf_ckpt), "--data", str(engine_data), "--thresholds", "0.1",
                          "--max-samples", "1", "--threads", "1", "--set", "model.nerf.proposals=paper",
                          "--json", str(out)]) == 0
    modes = json.loads(out.read_text())["checkpoints"][0]["modes"]
    assert [m["proposal_views"] for m in modes] == ["all", "all"]
    printed = capsys.readouterr().out
    assert "coarse θ=0.1 d=0 " in printed and "image_first" not in printed  # the config default dilation


def test_bench_candidates_refuses_bad_arguments(tmp_path):
    bench = _bench()
    with pytest.raises(SystemExit, match="thresholds"):
        bench.main(["--checkpoint", "x.pt", "--data", str(tmp_path), "--thresholds", "1.5"])
    with pytest.raises(SystemExit, match="no such file"):
        bench.main(["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(tmp_path)])
