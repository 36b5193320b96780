"""benchmarks/harness.py: the clock, median, call timer and results file every benchmark shares."""

from __future__ import annotations

import json

import pytest

from tests.helpers.bench_scripts import BENCHMARKS, load_benchmark

WRITERS = ("bench_model", "bench_candidates", "bench_demo_throughput", "bf16_parity", "profile_train_step",
           "gpu_check")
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

