"""Interrupted training continues exactly: kill -9 mid-run and SIGTERM, then ``--resume``.

Two ``python -m hybridocc train`` children run at once (8 steps over 2 epochs of 6 samples, checkpoint
every 2 steps, deterministic, 1 thread): one (a DataLoader worker) is SIGKILLed as soon as a checkpoint for
step >= 2 exists, one (NeRF on, random rays; no loader worker) gets SIGTERM once it has logged step 3.
Meanwhile this process trains the uninterrupted references. Each interrupted run is resumed with the CLI's
``--resume`` and its final checkpoint must equal the reference BIT FOR BIT: weights, AdamW state, RNG states,
counters; its log must hold every step once with the reference's values.

The kill runs with num_workers 1, the harder case: the batches come from a loader worker process that the
resume starts anew in mid-epoch, on top of the main process's RNG states to restore. With num_workers 0
(everything in the main process) the SIGTERM run here and the in-process stop below resume, from a
checkpoint written by the same call as a periodic one.
"""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path

import pytest
import torch

from tests.helpers.engine_cli import kill_all, start_cli, train_args, wait_for
from tests.helpers.engine_data import engine_config

from hybridocc.cli import main as cli_main
from hybridocc.engine.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from hybridocc.engine.logging import read_log
from hybridocc.engine.trainer import TrainOptions, train

BASE = ("train.max_steps=8", "train.ckpt_every=2")
RUNS = {  # name: (extra overrides, signal, condition)
    "kill_w1": (("data.num_workers=1",), signal.SIGKILL, "checkpoint"),
    "term_nerf": (("model.nerf.enabled=true",), signal.SIGTERM, "log"),
}
TIMEOUT = 300


def _logged_step(run: Path) -> int:
    steps = [r["step"] for r in read_log(run / "log.jsonl") if r.get("kind") == "train"]
    return max(steps, default=0)


def _ckpt_step(run: Path) -> int:
    ckpts = list_checkpoints(run)
    return int(ckpts[-1].stem.split("_")[1]) if ckpts else 0


@pytest.fixture(scope="module")
def interrupted(engine_data, tmp_path_factory):
    base = tmp_path_factory.mktemp("interrupted")
    children, outcome = {}, {}
    for name, (extra, sig, cond) in RUNS.items():
        run = base / name
        children[name] = start_cli(train_args(engine_data, run, *BASE, *extra), base / f"{name}.out")

    def watch(name: str) -> None:
        extra, sig, cond = RUNS[name]
        proc, run = children[name], base / name
        ready = (lambda: _ckpt_step(run) >= 2) if cond == "checkpoint" else (lambda: _logged_step(run) >= 3)
        try:
            wait_for(ready, proc, TIMEOUT, f"{name}: {cond}")
            outcome[name] = {"signalled_at": (_ckpt_step(run), _logged_step(run))}
            proc.send_signal(sig)
            proc.wait(TIMEOUT)
        except AssertionError as exc:
            outcome[name] = {"error": str(exc)}
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()

    threads = [threading.Thread(target=watch, args=(n,), daemon=True) for n in RUNS]
    for th in threads:
        th.start()
    refs = {}
    try:
        for nerf in ("false", "true"):
            res = train(engine_config(*BASE, f"model.nerf.enabled={nerf}"), base / f"ref_nerf_{nerf}",
                        str(engine_data), TrainOptions(progress=False))
            assert res.status == "finished" and res.step == 8 and res.start_step == 0
            refs[nerf] = base / f"ref_nerf_{nerf}"
        for th in threads:
            th.join(TIMEOUT)
    finally:
        kill_all(children.values())
    for name in RUNS:
        outcome[name].update(rc=children[name].returncode, output=(base / f"{name}.out").read_text(), run=base / name)
    return {"refs": refs, "runs": outcome, "data": engine_data}


def assert_same_checkpoint(path_a: Path, path_b: Path) -> None:
    a, b = load_checkpoint(path_a), load_checkpoint(path_b)
    for key in ("step", "epoch", "batch_in_epoch", "skipped_steps", "consecutive_nonfinite"):
        assert a[key] == b[key], key
    assert a["model"].keys() == b["model"].keys()
    diff = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert not diff, f"weights differ in {len(diff)} tensors, e.g. {diff[:3]}"
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        for k in sa[i]:
            assert torch.equal(torch.as_tensor(sa[i][k]), torch.as_tensor(sb[i][k])), f"optimizer state {i}.{k}"
    assert [g["lr"] for g in a["optimizer"]["param_groups"]] == [g["lr"] for g in b["optimizer"]["param_groups"]]
    ra, rb = a["rng"][0], b["rng"][0]
    assert torch.equal(ra["torch"], rb["torch"]) and torch.equal(ra["numpy"][1], rb["numpy"][1])
    assert ra["python"] == rb["python"]


def assert_same_train_log(run: Path, ref: Path) -> None:
    def records(p: Path) -> dict[int, dict]:
        recs = [r for r in read_log(p / "log.jsonl") if r["kind"] == "train"]
        steps = [r["step"] for r in recs]
        assert steps == sorted(set(steps)), f"{p}: train records not once per step: {steps}"
        return {r["step"]: {k: v for k, v in r.items() if k not in ("samples_per_s", "time")} for r in recs}

    got, want = records(run), records(ref)
    assert got == want


def _resume(outcome: dict, name: str, data: Path, tmp_path: Path) -> dict:
    extra = RUNS[name][0]
    out_json = tmp_path / "resume.json"
    rc = cli_main(train_args(data, outcome["run"], *BASE, *extra) + ["--resume", "--json", str(out_json)])
    assert rc == 0
    return json.loads(out_json.read_text())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["kill_w1"])
def test_kill9_then_resume_is_bit_exact(interrupted, name, tmp_path):
    outcome = interrupted["runs"][name]
    assert "error" not in outcome, outcome.get("error")
    assert outcome["rc"] == -signal.SIGKILL, outcome["output"][-2000:]
    run = outcome["run"]
    killed_at = _ckpt_step(run)
    assert 2 <= killed_at < 8
    load_checkpoint(latest_checkpoint(run))  # what kill -9 left is a complete checkpoint
    result = _resume(outcome, name, interrupted["data"], tmp_path)
    assert result["status"] == "finished" and result["step"] == 8
    assert result["start_step"] == killed_at  # it continued, it did not start over
    resumes = [r for r in read_log(run / "log.jsonl") if r["kind"] == "resume"]
    assert [r["step"] for r in resumes] == [killed_at]
    ref = interrupted["refs"]["false"]
    assert_same_checkpoint(latest_checkpoint(run), latest_checkpoint(ref))
    assert_same_train_log(run, ref)


@pytest.mark.slow
def test_sigterm_checkpoints_exits_3_and_resumes(interrupted, tmp_path):
    outcome = interrupted["runs"]["term_nerf"]
    assert "error" not in outcome, outcome.get("error")
    assert outcome["rc"] == 3, outcome["output"][-2000:]  # the CLI's exit code for "interrupted"
    assert "train: interrupted at step" in outcome["output"]
    run = outcome["run"]
    stopped = _ckpt_step(run)
    assert stopped == _logged_step(run) and 3 <= stopped < 8  # the checkpoint is of the last finished step
    assert load_checkpoint(latest_checkpoint(run))["step"] == stopped
    result = _resume(outcome, "term_nerf", interrupted["data"], tmp_path)
    assert result["status"] == "finished" and result["step"] == 8 and result["start_step"] == stopped
    ref = interrupted["refs"]["true"]
    assert_same_checkpoint(latest_checkpoint(run), latest_checkpoint(ref))
    assert_same_train_log(run, ref)


def test_stop_after_steps_in_process_resumes_exactly(engine_data, tmp_path):
    """The in-process path of the same logic (TrainOptions.stop_after_steps ~ SIGTERM), across an epoch end."""
    cfg = engine_config("train.max_steps=7", "train.ckpt_every=0")
    first = train(cfg, tmp_path / "run", str(engine_data), TrainOptions(progress=False, stop_after_steps=6))
    assert first.status == "interrupted" and first.step == 6
    second = train(cfg, tmp_path / "run", str(engine_data), TrainOptions(progress=False, resume=True))
    assert second.status == "finished" and second.step == 7 and second.start_step == 6
    ref = train(cfg, tmp_path / "ref", str(engine_data), TrainOptions(progress=False))
    assert_same_checkpoint(latest_checkpoint(tmp_path / "run"), latest_checkpoint(tmp_path / "ref"))
    assert_same_train_log(tmp_path / "run", tmp_path / "ref")
    vals = [r["step"] for r in read_log(tmp_path / "run" / "log.jsonl") if r["kind"] == "val"]
    assert vals == [r["step"] for r in read_log(tmp_path / "ref" / "log.jsonl") if r["kind"] == "val"]
