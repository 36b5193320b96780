"""Failure handling: truncated checkpoints, non-finite steps, a run folder that holds another run."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from tests.helpers.engine_cli import train_args
from tests.helpers.engine_data import engine_config
from tests.helpers.faults import no_printed_warnings

from hybridocc.cli import main as cli_main
from hybridocc.engine.checkpoint import CheckpointError, checkpoint_path, list_checkpoints, load_checkpoint
from hybridocc.engine.inference import load_model
from hybridocc.engine.logging import read_log
from hybridocc.engine.trainer import NonFiniteError, RunFolderError, TrainOptions, train


# ------------------------------------------------------------------------------------ truncated checkpoint
@pytest.fixture()
def truncated(finished_run, tmp_path) -> Path:
    src = checkpoint_path(finished_run, 4)
    dst = tmp_path / "step_00000004.pt"
    blob = src.read_bytes()
    dst.write_bytes(blob[: len(blob) // 2])
    return dst


def test_truncated_checkpoint_raises_checkpoint_error_naming_the_file(truncated):
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(truncated)
    msg = str(info.value)
    assert str(truncated) in msg and "truncated" in msg and "\n" not in msg
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        load_checkpoint(truncated.with_name("missing.pt"))


def test_truncated_checkpoint_cli_eval_fails_with_one_line(truncated, engine_data, capsys):
    """``hybridocc eval`` in this process (its exit code and output; tests/test_cli.py runs the entry point),
    warnings counted as the stderr lines a fresh process would print."""
    capsys.readouterr()
    with no_printed_warnings():
        rc = cli_main(["eval", "--checkpoint", str(truncated), "--data", str(engine_data), "--no-progress"])
    out = capsys.readouterr()
    assert rc != 0
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, out.err
    assert lines[0].startswith("hybridocc eval: error:") and str(truncated) in lines[0] and "truncated" in lines[0]
    assert "Traceback" not in out.err and out.out == ""


# ------------------------------------------------------------------------------------------- non-finite
def _weights(path: Path) -> dict:
    return load_checkpoint(path)["model"]


def _same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def test_nonfinite_steps_are_skipped_counted_and_training_continues(engine_data, tmp_path):
    cfg = engine_config("train.max_steps=6", "train.ckpt_every=1", "train.keep_last=10")
    res = train(cfg, tmp_path / "run", str(engine_data), TrainOptions(progress=False, inject_nonfinite={2, 3}))
    assert res.status == "finished" and res.step == 6 and res.skipped_steps == 2
    w = {s: _weights(checkpoint_path(tmp_path / "run", s)) for s in range(1, 7)}
    # optimizer steps 2 and 3 (0-based) are skipped: the weights after steps 2, 3 and 4 (1-based) are equal
    assert _same(w[2], w[3]) and _same(w[3], w[4])
    assert not _same(w[1], w[2]) and not _same(w[4], w[5]) and not _same(w[5], w[6])  # real steps change them
    adam = {s: load_checkpoint(checkpoint_path(tmp_path / "run", s))["optimizer"]["state"] for s in (2, 4, 5)}
    some = next(iter(adam[2]))
    assert float(adam[2][some]["step"]) == float(adam[4][some]["step"]) == 2.0 and float(adam[5][some]["step"]) == 3.0
    log = {r["step"]: r for r in read_log(tmp_path / "run" / "log.jsonl") if r["kind"] == "train"}
    assert log[3]["grad_norm"] is None and log[4]["grad_norm"] is None and log[5]["grad_norm"] is not None
    assert [log[s]["skipped"] for s in range(1, 7)] == [0, 0, 1, 2, 2, 2]
    assert load_checkpoint(checkpoint_path(tmp_path / "run", 6))["skipped_steps"] == 2


def test_consecutive_nonfinite_steps_stop_with_clear_error_and_intact_checkpoint(engine_data, tmp_path):
    cfg = engine_config("train.max_steps=6", "train.ckpt_every=1", "train.max_nonfinite=3", "train.keep_last=5")
    run = tmp_path / "run"
    with pytest.raises(NonFiniteError) as info:
        train(cfg, run, str(engine_data), TrainOptions(progress=False, inject_nonfinite={1, 2, 3}))
    msg = str(info.value)
    assert "3 consecutive steps" in msg and "non-finite" in msg
    last = list_checkpoints(run)[-1]
    assert last.name == "step_00000003.pt" and str(last) in msg  # nothing written for the step that stopped it
    ckpt = load_checkpoint(last)
    assert ckpt["step"] == 3 and ckpt["skipped_steps"] == 2 and ckpt["consecutive_nonfinite"] == 2
    assert _same(ckpt["model"], _weights(checkpoint_path(run, 1)))  # the skipped steps left the weights alone
    model, _, _ = load_model(last)
    assert all(torch.isfinite(p).all() for p in model.parameters())


# ------------------------------------------------------------------------------------------- run folder
def test_run_folder_with_another_config_needs_resume_or_force(engine_data, tmp_path, capsys):
    run = tmp_path / "run"
    first = train(engine_config("train.max_steps=1"), run, str(engine_data), TrainOptions(progress=False))
    assert first.step == 1
    other = engine_config("train.max_steps=1", "train.lr=5e-4")
    with pytest.raises(RunFolderError, match="different config"):
        train(other, run, str(engine_data), TrainOptions(progress=False))
    with pytest.raises(RunFolderError, match="different config"):
        train(other, run, str(engine_data), TrainOptions(progress=False, resume=True))
    with pytest.raises(RunFolderError, match="already holds this run"):
        train(engine_config("train.max_steps=1"), run, str(engine_data), TrainOptions(progress=False))
    capsys.readouterr()
    rc = cli_main(train_args(engine_data, run, "train.max_steps=1", "train.lr=5e-4"))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "--force" in err[0] and str(run) in err[0]
    assert [p.name for p in list_checkpoints(run)] == ["step_00000001.pt"]  # the refusal touched nothing
    old = load_checkpoint(list_checkpoints(run)[0])["model"]

    res = train(other, run, str(engine_data), TrainOptions(progress=False, force=True))
    assert res.status == "finished" and res.step == 1 and res.start_step == 0
    ckpt = load_checkpoint(list_checkpoints(run)[-1])
    assert ckpt["config"]["train"]["lr"] == 5e-4
    assert not _same(ckpt["model"], old)  # a different lr from the same init: a new run, not the old weights
    assert [r["step"] for r in read_log(run / "log.jsonl") if r["kind"] == "train"] == [1]
    assert "lr: 0.0005" in (run / "config.yaml").read_text()


def test_resume_refuses_a_checkpoint_that_does_not_fit(engine_data, finished_run, tmp_path):
    """--resume with a truncated newest checkpoint: a CheckpointError naming it (no silent restart)."""
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    newest = list_checkpoints(run)[-1]
    newest.write_bytes(newest.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=str(newest)):
        train(engine_config("train.ckpt_every=2"), run, str(engine_data), TrainOptions(progress=False, resume=True))
