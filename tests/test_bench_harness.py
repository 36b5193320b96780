"""benchmarks/harness.py (the clock, median, call timer and results file every benchmark shares) and
benchmarks/run_all.py (``make bench``: every benchmark script)."""

from __future__ import annotations

import json
import subprocess
from types import SimpleNamespace

import pytest

from tests.helpers.bench_scripts import BENCHMARKS, load_benchmark

WRITERS = ("bench_model", "bench_candidates", "bench_demo_throughput", "bf16_parity", "profile_train_step",
           "gpu_check", "depth_floor", "depth_breakdown")
"""The scripts that write a result (each to benchmarks/results/<script>.json unless given --json PATH)."""


@pytest.fixture(scope="module")
def harness():
    return load_benchmark("harness")


def test_median_and_clock(harness):
    assert harness.median([3.0, 1.0, 2.0]) == 2.0 and harness.median([4.0, 1.0]) == 2.5
    assert harness.median(x for x in (5.0,)) == 5.0 and harness.median([]) is None
    t0 = harness.clock()
    assert t0 <= harness.clock("cpu") <= harness.clock(None)  # nothing to synchronise off CUDA


def test_timeit_warms_up_then_times_each_call(harness):
    calls = []
    t = harness.timeit(lambda: calls.append("a"), repeats=3, warmup=2)
    assert calls == ["a"] * 5 and len(t.walls) == 3
    assert float(t) == harness.median(t.walls) and t.cpu >= 0.0 and "ms (cpu" in str(t)


def test_timeit_alternating_calls_in_turn(harness):
    calls = []
    a, b = harness.timeit_alternating([lambda: calls.append("a"), lambda: calls.append("b")], repeats=2, warmup=1)
    assert calls == ["a", "b"] * 3 and len(a.walls) == len(b.walls) == 2


def test_one_results_file_per_script_written_atomically(harness, tmp_path):
    assert harness.result_path("bench_model") == BENCHMARKS / "results" / "bench_model.json"
    assert harness.result_path("bench_model.py") == harness.result_path("bench_model")
    path = tmp_path / "results" / "x.json"  # the folder is created
    harness.write_result(path, {"a": float("nan"), "b": (1, 2)})
    assert json.loads(path.read_text()) == {"a": None, "b": [1, 2]}  # strict JSON
    harness.write_result(path, {"a": 1})  # the next run overwrites it
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in path.parent.iterdir()] == ["x.json"]  # no temp file left beside it


@pytest.mark.parametrize("script", WRITERS)
def test_every_writing_script_defaults_to_its_results_file(harness, script, capsys):
    mod = load_benchmark(script)
    with pytest.raises(SystemExit) as exc:
        mod.main(["--help"])
    assert exc.value.code == 0
    assert f"default benchmarks/results/{script}.json)" in " ".join(capsys.readouterr().out.split())
    if hasattr(mod, "build_parser"):
        assert mod.build_parser().get_default("json") == str(harness.result_path(script))
    assert harness.shown(harness.result_path(script)) == f"benchmarks/results/{script}.json"


def test_run_all_plans_every_benchmark_script():
    run_all = load_benchmark("run_all")
    scripts = {p.stem for p in BENCHMARKS.glob("*.py")} - set(run_all.NOT_RUN)
    bare = run_all.plan(run_all.build_parser().parse_args([]))
    assert {name for name, _, _ in bare} == scripts
    assert {name for name, a, _ in bare if a is not None} == {"bench_ops", "bench_model", "bench_fpn", "bench_bf16",
                                                             "profile_train_step", "depth_floor"}
    full = run_all.plan(run_all.build_parser().parse_args(["--quick", "--device", "cpu", "--checkpoint", "c.pt",
                                                           "--data", "d", "--demo-data", "demo"]))
    got = {name: a for name, a, _ in full}
    assert all(a is not None for a in got.values())
    assert got["bench_model"] == got["bench_ops"] == ["--quick", "--device", "cpu"] and got["bench_fpn"] == []
    assert got["bf16_parity"] == ["--checkpoint", "c.pt", "--data", "d"]
    assert got["bench_demo_throughput"] == ["--data", "demo"]


def test_run_all_runs_the_scripts_and_reports_failures(monkeypatch, capsys):
    run_all = load_benchmark("run_all")
    seen = []

    def fake_run(cmd, check):
        seen.append(cmd[1:])
        return SimpleNamespace(returncode=2 if cmd[1].endswith("bench_fpn.py") else 0)

    monkeypatch.setattr(subprocess, "run", fake_run)
    assert run_all.main(["--only", "bench_ops", "bench_fpn", "bf16_parity"]) == 1
    assert seen == [[str(BENCHMARKS / "bench_ops.py")], [str(BENCHMARKS / "bench_fpn.py")]]
    out = capsys.readouterr().out
    assert "skipped: bf16_parity (needs --checkpoint and --data)" in out and "failed: bench_fpn (exit 2)" in out
    with pytest.raises(SystemExit, match="no benchmark nope"):
        run_all.main(["--only", "nope"])
