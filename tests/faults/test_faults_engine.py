"""Fault injection, training and its files: disk full during a checkpoint save,
read-only disk, two trainings on one run folder (lock; --force cannot delete a live run), a failed start
leaves no stub config, a corrupt newest checkpoint falls back to the previous one, bad data refused at
start by the quick data check, files written with the user's umask."""

from __future__ import annotations

import os
import signal
import stat
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.engine_cli import start_cli, train_args, wait_for
from tests.helpers.engine_data import engine_config
from tests.helpers.faults import one_line, temp_files, train_capture as _train, tree

from hybridocc.data.formats import load_infos
from hybridocc.engine.checkpoint import list_checkpoints, load_checkpoint
from hybridocc.engine.logging import read_log


# -------------------------------------------------------------------------------------------- disks
def test_disk_full_during_checkpoint_save_names_the_file(engine_data, tiny_tmpfs, tmp_path, capsys):
    disk = tiny_tmpfs(1024)  # config, log and TensorBoard fit; a 60 MB checkpoint does not
    run = disk / "run"
    rc, _, err = _train(capsys, engine_data, run, "train.max_steps=1")
    line = one_line(err)
    ckpt = run / "checkpoints" / "step_00000001.pt"
    assert rc == 1 and str(ckpt) in line and "no space left" in line, line
    assert temp_files(disk) == [] and not ckpt.exists()  # no partial checkpoint, no temp file
    rc, stdout, _ = _train(capsys, engine_data, tmp_path / "ok", "train.max_steps=1")  # a correct run works
    assert rc == 0 and stdout.startswith("train: finished at step 1")


def test_read_only_disk_is_refused_before_training(engine_data, tiny_tmpfs, capsys):
    ro = tiny_tmpfs(256, read_only=True)
    rc, _, err = _train(capsys, engine_data, ro / "run", "train.max_steps=1")
    line = one_line(err)
    assert rc == 1 and str(ro) in line and "not writable" in line and not any(ro.iterdir())


# ---------------------------------------------------------------------------------------- run folders
def test_second_train_on_a_live_run_folder_is_refused_and_force_deletes_nothing(engine_data, tmp_path, capsys):
    run = tmp_path / "run"
    extra = ("train.max_steps=200", "train.ckpt_every=1", "train.log_every=1")
    child = start_cli(train_args(engine_data, run, *extra), tmp_path / "child.out")
    try:
        wait_for(lambda: len(list_checkpoints(run)) >= 1, child, 180, "the first checkpoint of the live run")
        before = {k: v for k, v in tree(run).items() if k.startswith("checkpoints/")}
        for flags in (("--resume",), ("--force",)):
            rc, stdout, err = _train(capsys, engine_data, run, *extra, flags=flags)
            line = one_line(err)
            assert rc == 1 and "another hybridocc train is running in this folder" in line and str(run) in line
            assert f"pid {child.pid}" in line and stdout == ""
        after = tree(run)
        assert all(k in after for k in before) and (run / "config.yaml").is_file()  # --force deleted nothing
        child.send_signal(signal.SIGTERM)
        assert child.wait(120) == 3
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    steps = [r["step"] for r in read_log(run / "log.jsonl") if r["kind"] == "train"]
    assert steps == list(range(1, len(steps) + 1))  # one writer: no duplicated log lines
    rc, stdout, _ = _train(capsys, engine_data, run, "train.max_steps=1", flags=("--force",))  # lock released
    assert rc == 0 and stdout.startswith("train: finished at step 1")


def test_failed_start_leaves_no_stub_config(engine_data, tmp_path, capsys):
    run = tmp_path / "run"
    empty = tmp_path / "no_data"
    empty.mkdir()
    rc, _, err = _train(capsys, empty, run, "train.max_steps=1")
    line = one_line(err)
    assert rc == 1 and "infos_train.pkl" in line and not run.exists()
    rc, stdout, _ = _train(capsys, engine_data, run, "train.max_steps=1")  # the corrected command just works
    assert rc == 0 and stdout.startswith("train: finished at step 1")


@pytest.mark.parametrize("damage", ["truncated", "empty"])
def test_corrupt_newest_checkpoint_falls_back_to_the_previous_one(damage, engine_data, tmp_path, capsys):
    run = tmp_path / "run"
    extra = ("train.max_steps=3", "train.ckpt_every=1", "train.keep_last=2")
    from hybridocc.engine.trainer import TrainOptions, train

    res = train(engine_config(*extra), run, str(engine_data), TrainOptions(progress=False, stop_after_steps=2))
    assert res.status == "interrupted" and [p.name for p in list_checkpoints(run)] == ["step_00000001.pt",
                                                                                        "step_00000002.pt"]
    newest = list_checkpoints(run)[-1]
    newest.write_bytes(newest.read_bytes()[:1000] if damage == "truncated" else b"")
    rc, stdout, err = _train(capsys, engine_data, run, *extra, flags=("--resume",))
    assert rc == 0 and stdout.startswith("train: finished at step 3"), err
    warn = one_line(err)
    assert warn.startswith(f"warning: {newest}") and "resuming from the previous checkpoint" in warn
    assert str(run / "checkpoints" / "step_00000001.pt") in warn and "step_00000002.pt.corrupt" in warn
    assert newest.with_name(newest.name + ".corrupt").is_file()
    resumed = [r for r in read_log(run / "log.jsonl") if r["kind"] == "resume"]
    assert resumed[-1]["step"] == 1 and resumed[-1]["skipped_corrupt"] == [str(newest)]
    steps = [r["step"] for r in read_log(run / "log.jsonl") if r["kind"] == "train"]
    assert steps == [1, 2, 3]  # step 2 redone once, not logged twice
    assert load_checkpoint(list_checkpoints(run)[-1])["step"] == 3


# ----------------------------------------------------------------------------------- data check at start
def test_train_refuses_bad_data_at_start_with_the_report_lines(data_copy, tmp_path, capsys):
    pytest.importorskip("hybridocc.data.check")
    img = Path(load_infos(data_copy / "infos_train.pkl")[0].cameras[0].image_path)
    img.write_bytes(b"garbage, not an image")
    run = tmp_path / "run"
    rc, stdout, err = _train(capsys, data_copy, run, "train.max_steps=1")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1 and "Traceback" not in err and stdout == ""
    assert lines[0].startswith("hybridocc train: error: the data check of the first 4 training samples found")
    assert any(img.name in ln for ln in lines[1:]) and not run.exists()


def test_empty_lidar_is_warned_and_counted_in_the_log(data_copy, tmp_path, capsys):
    rec = load_infos(data_copy / "infos_train.pkl")[2]
    Path(rec.lidar_path).write_bytes(b"")  # an empty sweep: usable, but no depth supervision
    run = tmp_path / "run"
    rc, stdout, err = _train(capsys, data_copy, run, "train.max_steps=6")  # 1 epoch: every sample once
    assert rc == 0 and stdout.startswith("train: finished at step 6") and "Traceback" not in err
    assert "1 training sample(s) had an empty LiDAR sweep" in err
    counts = [r["empty_lidar"] for r in read_log(run / "log.jsonl") if r["kind"] == "train"]
    assert counts[-1] == 1 and counts == sorted(counts) and counts[0] <= 1
    assert load_checkpoint(list_checkpoints(run)[-1])["empty_lidar_samples"] == 1


# ------------------------------------------------------------------------------------------------ umask
def test_outputs_follow_the_umask(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from hybridocc.cli import _write_json
    from hybridocc.config import save_config
    from hybridocc.data.formats import write_surroundocc_npy
    from hybridocc.engine.checkpoint import save_atomic
    from hybridocc.viz._io import save_figure

    old = os.umask(0o002)
    try:
        save_config(engine_config(), tmp_path / "config.yaml")
        save_atomic({"model": {}}, tmp_path / "ckpt.pt")
        write_surroundocc_npy(tmp_path / "pred.npy", np.zeros((4, 4, 2), dtype=np.uint8))
        save_figure(Figure(figsize=(1, 1)), tmp_path / "fig.png")
        _write_json(str(tmp_path / "r.json"), {"a": 1})
    finally:
        os.umask(old)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes == dict.fromkeys(["config.yaml", "ckpt.pt", "pred.npy", "fig.png", "r.json"], 0o664), modes
