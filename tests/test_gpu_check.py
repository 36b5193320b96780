"""benchmarks/gpu_check.py (``make gpu-check``): its CPU-only path end to end, and its CUDA path's parts
(budget, stage runner, pytest / log parsing, the loss comparison, the stage wiring with stand-in commands)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.bench_scripts import load_benchmark

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "gpu_check.py"


@pytest.fixture(scope="module")
def gc():
    yield load_benchmark("gpu_check")  # registered in sys.modules: its dataclasses resolve their annotations
    sys.modules.pop("gpu_check", None)


def test_cpu_only_machine_says_so_in_one_line_and_exits_0(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA machine runs the real check")
    env = {**os.environ, "PYTHONPATH": str(REPO), "PATH": os.defpath}  # no nvidia-smi on the PATH
    proc = subprocess.run([sys.executable, str(SCRIPT), "--out", str(tmp_path / "gc"), "--json", str(tmp_path / "r.json")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("gpu-check: no CUDA GPU here (torch "), proc.stdout
    assert lines[0].endswith("sees no CUDA device); nothing to check")
    assert proc.stderr.strip() == ""
    assert not (tmp_path / "gc").exists() and not (tmp_path / "r.json").exists()


def test_makefile_has_the_target():
    text = (REPO / "Makefile").read_text()
    assert "\ngpu-check:" in text and "benchmarks/gpu_check.py" in text and "gpu-check" in text.split(".PHONY:")[1].split("\n")[0]


def test_budget_cuts_every_stage_to_what_is_left(gc):
    now = [0.0]
    b = gc.Budget(100.0, reserve_s=5.0, clock=lambda: now[0])
    assert b.timeout("train_torch") == gc.STAGE_CAPS_S["train_torch"]
    now[0] = 60.0
    assert b.timeout("suite") == pytest.approx(35.0) and b.timeout("unknown") == pytest.approx(35.0)
    now[0] = 200.0
    assert b.timeout("suite") == 0.0


def test_run_stage_reports_ok_failed_timeout_and_skipped(gc, tmp_path):
    py = sys.executable
    ok = gc.run_stage([py, "-c", "print('hi')"], 30, min_s=0)
    assert ok.status == "ok" and ok.data["output"].strip() == "hi" and ok.detail == ""
    bad = gc.run_stage([py, "-c", "import sys; print('boom'); sys.exit(3)"], 30, min_s=0)
    assert bad.status == "failed" and bad.detail == "exit code 3: boom"
    slow = gc.run_stage([py, "-c", "import time; print('started', flush=True); time.sleep(30)"], 1.0, min_s=0)
    assert slow.status == "timeout" and slow.wall_s < 10 and slow.detail.startswith("stopped after 1 s")
    assert gc.run_stage([py, "-c", "pass"], 3.0).status == "skipped"  # below MIN_STAGE_S: not started
    missing = gc.run_stage([str(tmp_path / "no_such_python")], 30, min_s=0)
    assert missing.status == "failed" and "no_such_python" in missing.detail


def test_pytest_counts_from_the_summary_or_the_progress_of_a_cut_run(gc):
    assert gc.pytest_counts("..F\nFAILED tests/x.py::t\n1 failed, 860 passed, 4 skipped, 2 errors in 301.2s\n") == \
        {"failed": 1, "passed": 860, "skipped": 4, "errors": 2}
    cut = "........s..F.. [ 10%]\n......E.\n"
    assert gc.pytest_counts(cut) == {"passed": 19, "failed": 1, "skipped": 1, "errors": 1, "partial": 1}


def test_train_losses_and_their_comparison(gc, tmp_path):
    log = tmp_path / "log.jsonl"
    rows = [{"kind": "train", "step": 1, "total": 4.0}, {"kind": "val", "step": 1, "iou": 0.1},
            {"kind": "train", "step": 2, "total": 3.0}]
    log.write_text("\n".join(json.dumps(r) for r in rows) + "\nnot json\n")
    assert gc.train_losses(log) == {1: 4.0, 2: 3.0}
    ref = {1: 4.0, 2: 3.0, 3: 2.0}
    same = gc.compare_losses({1: 4.0 * (1 + 5e-4), 2: 3.0 * 1.01, 3: 2.0}, ref)
    assert same["agree"] and same["steps"] == 3 and same["max_rel_step"] == 2
    assert same["first_step_rel"] == pytest.approx(5e-4)
    assert not gc.compare_losses({1: 4.0 * 1.002, 2: 3.0, 3: 2.0}, ref)["agree"]  # step 1 off by 2e-3
    assert not gc.compare_losses({1: 4.0, 2: 3.0, 3: 2.2}, ref)["agree"]  # a later step off by 10 %
    assert not gc.compare_losses({1: 4.0, 2: 3.0}, ref)["agree"]  # a run that stopped early
    assert not gc.compare_losses({}, {})["agree"]


def _fake_stages(gc, monkeypatch, spconv_scale: float = 1.0):
    """run_stage stand-in: records each command and fakes what the real one would leave behind."""
    calls: list[list[str]] = []

    def fake(cmd, timeout_s, env=None, cwd=gc.ROOT, min_s=gc.MIN_STAGE_S):
        calls.append([str(c) for c in cmd])
        text = ""
        if "train" in cmd:
            run = Path(cmd[cmd.index("--out") + 1])
            run.mkdir(parents=True, exist_ok=True)
            scale = spconv_scale if "runtime.conv_backend=spconv" in cmd else 1.0
            run.joinpath("log.jsonl").write_text("\n".join(
                json.dumps({"kind": "train", "step": s, "total": (5.0 - 0.1 * s) * scale}) for s in range(1, 21)))
            text = "train: finished at step 20 (epoch 0), 12.50 samples/s, skipped 0; val ..."
        elif "--json" in cmd and "bench_model.py" in cmd[1]:
            Path(cmd[cmd.index("--json") + 1]).write_text(json.dumps({"configs": {"hybridocc-resnet": {
                "forward_s": 0.5, "step_s": 1.5, "peak_gpu_gib": 21.0, "peak_rss_gib": 3.0}}}))
        elif "pytest" in cmd:
            text = "....\n4 passed, 1 skipped in 3.0s\n"
        elif cmd[1:3] == ["-c", gc._PROBE]:
            text = json.dumps({"torch": "2.13.0", "cuda": True, "device": "fake GPU"})
        return gc.StageResult("ok", 0.1, "", {"output": text})

    monkeypatch.setattr(gc, "run_stage", fake)
    monkeypatch.setattr(gc, "probe", lambda py, timeout_s=60: {"torch": "2.13.0", "cuda": True, "device": "fake"})
    return calls


def test_cuda_path_wiring_with_stand_in_commands(gc, monkeypatch, tmp_path):
    calls = _fake_stages(gc, monkeypatch)
    monkeypatch.setattr(gc, "FIXTURES", tmp_path)  # present
    report = gc.run_check(tmp_path / "gc", 570, use_venv=False, echo=lambda *a: None)
    json.dumps(report, allow_nan=False)  # strict JSON
    assert report["ok"] and report["train_compare"]["agree"] and report["train_compare"]["steps"] == 20
    assert list(report["stages"]) == ["venv", "synth", "train_spconv", "train_torch", "bench_fp32", "bench_bf16",
                                      "paper_step", "cuda_tests", "suite"]
    trains = [c for c in calls if "train" in c]
    assert [next(a for a in c if "conv_backend" in a) for c in trains] == [
        "runtime.conv_backend=spconv", "runtime.conv_backend=torch"]
    assert all("train.max_steps=20" in c for c in trains)
    benches = [c for c in calls if len(c) > 1 and c[1].endswith("bench_model.py")]
    assert len(benches) == 3 and all(c[c.index("--device") + 1] == "cuda" for c in benches)
    assert "bf16" in benches[1] and "--train" in benches[2]
    assert report["stages"]["paper_step"]["configs"]["hybridocc-resnet"]["peak_gpu_gib"] == 21.0
    assert report["stages"]["train_torch"]["samples_per_second"] == 12.5
    assert report["stages"]["suite"]["counts"] == {"passed": 4, "skipped": 1}
    assert all("output" not in s for s in report["stages"].values())


def test_cuda_path_fails_when_the_backends_disagree_or_fixtures_are_missing(gc, monkeypatch, tmp_path):
    _fake_stages(gc, monkeypatch, spconv_scale=1.2)
    monkeypatch.setattr(gc, "FIXTURES", tmp_path / "absent")
    report = gc.run_check(tmp_path / "gc", 570, use_venv=False, echo=lambda *a: None)
    assert report["train_compare"]["agree"] is False and not report["ok"]
    assert report["stages"]["bench_fp32"]["status"] == "skipped"
    assert "fixtures are not on this machine" in report["stages"]["paper_step"]["detail"]
