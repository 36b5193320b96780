"""Fault injection, training edges and loaders: an accumulation larger than an epoch, a stop between
micro-batches, memory bombs in small files, writes through links and into special files, 16-bit images,
a full disk in the logger, refused pickles, reruns and resumes of run folders, duplicate YAML keys, and
one-line messages."""

from __future__ import annotations

from pathlib import Path

import torch

from faults_util import engine_config, one_line, run_cli, train_args

from hybridocc.cli import main as cli_main
from hybridocc.engine.checkpoint import list_checkpoints, load_checkpoint
from hybridocc.engine.logging import read_log


def _cli(capsys, args: list[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli_main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def _train(capsys, data: Path, run: Path, *extra: str, flags: tuple[str, ...] = ()) -> tuple[int, str, str]:
    return _cli(capsys, [*train_args(data, run, *extra), *flags])


# ------------------------------------------------------------------------------------------ accumulation
def test_accumulate_larger_than_an_epoch_is_refused_naming_the_numbers(engine_data, tmp_path):
    run = tmp_path / "run"
    proc = run_cli(train_args(engine_data, run, "train.accumulate=7", "train.max_steps=2"), timeout=90)
    line = one_line(proc.stderr)
    assert proc.returncode == 2 and proc.stdout == "" and not run.exists(), line
    assert "train.accumulate = 7" in line and "6 micro-batch(es)" in line and "train.batch_size = 1" in line


def test_stop_between_micro_batches_is_honoured_and_resumes_exactly(engine_data, tmp_path, monkeypatch):
    from hybridocc.engine import trainer as trainer_mod
    from hybridocc.engine.trainer import TrainOptions, train

    extra = ("train.accumulate=2", "train.max_steps=3", "train.ckpt_every=0")
    plain = train(engine_config(*extra), tmp_path / "plain", str(engine_data), TrainOptions(progress=False))
    assert plain.status == "finished"

    original = trainer_mod.Trainer._forward_backward
    calls = {"n": 0}

    def signal_on_third_micro_batch(self, batch, sync):
        original(self, batch, sync)
        calls["n"] += 1
        if calls["n"] == 3:  # the first micro-batch of step 2: a SIGTERM arrives here
            self.stop.requested = True

    monkeypatch.setattr(trainer_mod.Trainer, "_forward_backward", signal_on_third_micro_batch)
    run = tmp_path / "run"
    res = train(engine_config(*extra), run, str(engine_data), TrainOptions(progress=False))
    assert res.status == "interrupted" and res.step == 1 and calls["n"] == 3
    ckpt = load_checkpoint(list_checkpoints(run)[-1])
    assert ckpt["step"] == 1 and ckpt["batch_in_epoch"] == 2  # back at the start of the unfinished group
    monkeypatch.setattr(trainer_mod.Trainer, "_forward_backward", original)
    res = train(engine_config(*extra), run, str(engine_data), TrainOptions(progress=False, resume=True))
    assert res.status == "finished" and res.step == 3
    a = load_checkpoint(list_checkpoints(tmp_path / "plain")[-1])["model"]
    b = load_checkpoint(list_checkpoints(run)[-1])["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [r["step"] for r in read_log(run / "log.jsonl") if r["kind"] == "train"]
    assert steps == [1, 2, 3]
