"""Fault injection, the command line: unsafe / duplicate / empty tokens in predict,
output paths that cannot be written (checked before the work), read-only disks, DataLoader worker errors,
zero-byte and exploit checkpoints, negative --max-samples, strict JSON, SIGTERM during predict / eval,
preset paths, --set that changes the model's shapes against a checkpoint."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.engine_cli import REPO, cli_env, kill_all
from tests.helpers.faults import one_line, temp_files, tree

from hybridocc.cli import main as cli_main
from hybridocc.config import ConfigError, load_config
from hybridocc.data.formats import load_infos, write_legacy_infos


def _cli(capsys, args: list[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli_main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def _infos_with_tokens(engine_data: Path, dst: Path, tokens: list[str]) -> Path:
    """A copy of the val infos (paths still pointing into engine_data) whose samples carry ``tokens``."""
    recs = load_infos(engine_data / "infos_val.pkl")
    recs = [dataclasses.replace(recs[i % len(recs)], token=tok) for i, tok in enumerate(tokens)]
    return write_legacy_infos(dst, recs)


def _predict(ckpt: Path, info: Path, out: Path, *extra: str) -> list[str]:
    return ["predict", "--checkpoint", str(ckpt), "--info", str(info), "--out", str(out), "--no-progress", "--no-png",
            *extra]


def _eval(ckpt: Path, data: Path, *extra: str) -> list[str]:
    return ["eval", "--checkpoint", str(ckpt), "--data", str(data), "--no-progress", *extra]


# ---------------------------------------------------------------------------------------- predict tokens
@pytest.mark.parametrize("bad", ["../../escape", "/abs/escape", "", ".hidden", "a/b"])
def test_predict_refuses_unsafe_tokens_before_writing(bad, faults_ckpt, engine_data, tmp_path, capsys):
    info = _infos_with_tokens(engine_data, tmp_path / "infos.pkl", ["ok0", bad])
    out = tmp_path / "sub" / "pred"
    before = tree(engine_data)
    rc, stdout, err = _cli(capsys, _predict(faults_ckpt, info, out))
    line = one_line(err)
    assert rc == 1 and str(info) in line and repr(bad) in line and "safe file name" in line
    assert not out.exists() and "wrote" not in stdout  # nothing written, not even the good sample
    assert tree(engine_data) == before and not (tmp_path / "escape").exists() and not Path("/abs/escape").exists()


def test_predict_refuses_duplicate_tokens_then_a_correct_predict_works(faults_ckpt, engine_data, tmp_path, capsys):
    info = _infos_with_tokens(engine_data, tmp_path / "dup.pkl", ["tokA", "tokB", "tokA"])
    out = tmp_path / "pred"
    rc, _, err = _cli(capsys, _predict(faults_ckpt, info, out))
    line = one_line(err)
    assert rc == 1 and str(info) in line and "samples 0 and 2" in line and "'tokA'" in line
    assert not out.exists()
    good = _infos_with_tokens(engine_data, tmp_path / "good.pkl", ["tokA", "tokB"])
    rc, stdout, err = _cli(capsys, _predict(faults_ckpt, good, out))
    assert rc == 0 and "wrote 2 predictions" in stdout
    assert sorted(p.name for p in out.iterdir()) == ["tokA.npy", "tokB.npy"]


# -------------------------------------------------------------------------------- outputs, before the work
def test_out_that_is_a_file_is_refused_in_one_line(faults_ckpt, engine_data, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("keep me")
    rc, _, err = _cli(capsys, _predict(faults_ckpt, engine_data / "infos_val.pkl", blocker))
    line = one_line(err)
    assert rc == 1 and f"--out {blocker}: exists and is not a folder" in line
    rc, _, err = _cli(capsys, ["train", "--preset", "synthetic", "--data", str(engine_data), "--out", str(blocker / "run")])
    line = one_line(err)
    assert rc == 1 and str(blocker) in line and "is a file, not a folder" in line
    assert blocker.read_text() == "keep me"


def test_json_that_is_a_folder_is_refused_before_the_eval_runs(faults_ckpt, engine_data, tmp_path, capsys, monkeypatch):
    import hybridocc.engine.inference as inference

    def must_not_run(*a, **k):
        raise AssertionError("the eval ran before --json was checked")

    monkeypatch.setattr(inference, "evaluate_checkpoint", must_not_run)
    folder = tmp_path / "results"
    folder.mkdir()
    rc, stdout, err = _cli(capsys, _eval(faults_ckpt, engine_data, "--json", str(folder)))
    line = one_line(err)
    assert rc == 1 and f"--json {folder}: is a folder" in line and stdout == ""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, _, err = _cli(capsys, _eval(faults_ckpt, engine_data, "--json", str(blocker / "r.json")))
    line = one_line(err)
    assert rc == 1 and str(blocker) in line and "is a file, not a folder" in line


def test_read_only_disk_is_one_line_before_the_work(faults_ckpt, engine_data, tiny_tmpfs, tmp_path, capsys):
    ro = tiny_tmpfs(256, read_only=True)
    rc, _, err = _cli(capsys, _predict(faults_ckpt, engine_data / "infos_val.pkl", ro / "pred"))
    line = one_line(err)
    assert rc == 1 and str(ro) in line and "not writable" in line
    rc, _, err = _cli(capsys, _eval(faults_ckpt, engine_data, "--max-samples", "1", "--json", str(ro / "e.json")))
    line = one_line(err)
    assert rc == 1 and str(ro) in line and "not writable" in line
    assert not any(ro.iterdir())


def test_disk_full_during_predict_names_the_file(faults_ckpt, engine_data, tiny_tmpfs, tmp_path, capsys):
    disk = tiny_tmpfs(64)  # room for a PNG or two
    out = disk / "pred"
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(faults_ckpt), "--info",
                                    str(engine_data / "infos_val.pkl"), "--out", str(out), "--no-progress"])
    line = one_line(err)
    assert rc == 1 and f"{out}/" in line and "no space left on the device" in line and "wrote" not in stdout
    assert temp_files(disk) == []
    for f in out.glob("*.npy"):  # what was written is complete
        assert np.load(f, allow_pickle=False).shape[1] == 4
    rc, stdout, _ = _cli(capsys, _predict(faults_ckpt, engine_data / "infos_val.pkl", tmp_path / "ok"))
    assert rc == 0 and "wrote 3 predictions" in stdout


def test_dataloader_worker_error_is_the_one_line_message(faults_ckpt, data_copy, tmp_path, capsys):
    img = Path(load_infos(data_copy / "infos_val.pkl")[0].cameras[0].image_path)
    img.write_bytes(b"not an image at all")
    rc, _, err = _cli(capsys, _eval(faults_ckpt, data_copy, "--set", "data.num_workers=1"))
    line = one_line(err)
    assert rc == 1 and img.name in line and "DataLoader worker" not in line and "Original Traceback" not in err
    assert line.startswith("hybridocc eval: error: ")


def test_zero_byte_checkpoint_is_one_line(engine_data, tmp_path, capsys):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    rc, stdout, err = _cli(capsys, _eval(empty, engine_data))
    line = one_line(err)
    assert rc == 1 and str(empty) in line and "empty file" in line and stdout == ""


class _Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_exploit_checkpoint_refusal_names_the_global(engine_data, faults_ckpt, tmp_path, capsys):
    import torch

    evil = tmp_path / "evil.pt"
    torch.save({"model": {}, "payload": _Exploit()}, evil)
    rc, _, err = _cli(capsys, _eval(evil, engine_data))
    line = one_line(err)
    assert rc == 1 and str(evil) in line and "system" in line and "refused" in line
    assert "weights_only" not in line  # not torch's advice to load it unsafely
    rc, stdout, _ = _cli(capsys, _eval(faults_ckpt, engine_data, "--max-samples", "1"))  # a correct eval works
    assert rc == 0 and stdout.startswith("eval: 1 samples")


# ------------------------------------------------------------------------------------ eval arguments, JSON
def test_negative_max_samples_is_rejected(faults_ckpt, engine_data, tmp_path, capsys):
    out = tmp_path / "e.json"
    with pytest.raises(SystemExit) as info:
        cli_main(_eval(faults_ckpt, engine_data, "--max-samples", "-1", "--json", str(out)))
    err = capsys.readouterr().err
    assert info.value.code == 2 and "Traceback" not in err and not out.exists()
    assert "argument --max-samples: expected an integer >= 0 (0 = all), got -1" in err.splitlines()[-1]
    from hybridocc.engine.inference import evaluate_checkpoint

    with pytest.raises(ValueError, match="max_samples: expected >= 0"):
        evaluate_checkpoint(faults_ckpt, str(engine_data), max_samples=-1)


def _strict(text: str):
    def bad(name):
        raise ValueError(f"non-JSON constant {name}")

    return json.loads(text, parse_constant=bad)


def test_eval_json_is_strict_with_null_for_undefined_classes(faults_ckpt, engine_data, tmp_path, capsys):
    out = tmp_path / "e.json"
    rc, _, _ = _cli(capsys, _eval(faults_ckpt, engine_data, "--max-samples", "1", "--json", str(out)))
    assert rc == 0
    res = _strict(out.read_text())
    assert None in res["per_class_iou"]  # one sample: some classes have no union
    assert all(v is None or 0.0 <= v <= 1.0 for v in res["per_class_iou"])


# ---------------------------------------------------------------------------------------- SIGTERM
def test_sigterm_during_predict_and_eval_ends_cleanly(faults_ckpt, data_copy, tmp_path):
    """Each child gets SIGTERM while it works (predict: once it wrote a file; eval: once its progress bar
    shows), and ends with rc 3, one message line, complete files only, no temp file, no JSON."""
    tokens = [f"s{i:03d}" for i in range(60)]
    info = _infos_with_tokens(data_copy, data_copy / "infos_val.pkl", tokens)  # 60 val samples
    pred, eval_json = tmp_path / "pred", tmp_path / "e.json"
    args = {"predict": _predict(faults_ckpt, info, pred)[:-1],  # with the PNGs, no progress bar
            "eval": ["eval", "--checkpoint", str(faults_ckpt), "--data", str(data_copy), "--json", str(eval_json)]}
    logs = {k: tmp_path / f"{k}.err" for k in args}
    procs = {}
    for k, a in args.items():
        with open(logs[k], "w") as err:
            procs[k] = subprocess.Popen([sys.executable, "-m", "hybridocc", *a], cwd=REPO, env=cli_env(), text=True,
                                        stdout=subprocess.PIPE, stderr=err)
    working = {"predict": lambda: pred.is_dir() and any(pred.glob("*.npy")),
               "eval": lambda: "eval:" in logs["eval"].read_text()}
    try:
        t0, pending = time.time(), set(procs)
        while pending:
            for k in sorted(pending):
                assert procs[k].poll() is None, f"{k} ended early: {logs[k].read_text()[-3000:]}"
                if working[k]():
                    procs[k].send_signal(signal.SIGTERM)
                    pending.discard(k)
            assert time.time() - t0 < 180, f"not working after 180 s: {pending}"
            time.sleep(0.02)
        outs = {k: p.communicate(timeout=120)[0] for k, p in procs.items()}
    finally:
        kill_all(procs.values())
    for k in procs:
        stderr = logs[k].read_text()
        assert procs[k].returncode == 3 and "Traceback" not in stderr, stderr[-3000:]
        last = [ln for ln in stderr.splitlines() if ln.strip()][-1]  # after the progress bar's line
        assert outs[k] == ""
        if k == "predict":
            assert last.startswith("hybridocc predict: interrupted by SIGTERM after writing ")
            assert "of 60 predictions" in last and "no partial file" in last
        else:
            assert last == "hybridocc eval: interrupted by SIGTERM"
    assert temp_files(tmp_path) == [] and not eval_json.exists()
    files = sorted(pred.glob("*.npy"))
    assert 0 < len(files) < 60
    for f in files:  # every file that exists is complete
        assert np.load(f, allow_pickle=False).shape[1] == 4


# ------------------------------------------------------------------------------------------------ presets
def test_preset_must_be_a_name_not_a_path(tmp_path, capsys):
    from hybridocc.config.loader import PRESET_DIR

    target = tmp_path / "evil.yaml"
    target.write_text("train:\n  lr: 0.5\n")
    rel = os.path.relpath(target.with_suffix(""), PRESET_DIR)
    assert (PRESET_DIR / f"{rel}.yaml").resolve() == target.resolve()  # the path main would have read
    with pytest.raises(ConfigError, match="is not a preset name"):
        load_config(rel)
    rc, stdout, err = _cli(capsys, ["train", "--preset", rel, "--out", str(tmp_path / "run")])
    line = one_line(err)
    assert rc == 2 and repr(rel) in line and "--config" in line and not (tmp_path / "run").exists()
    assert load_config("synthetic").data.dataset == "synthetic"  # names still work


# ---------------------------------------------------------------------------------- --set vs a checkpoint
def test_set_that_changes_shapes_names_the_key(faults_ckpt, engine_data, capsys):
    rc, stdout, err = _cli(capsys, _eval(faults_ckpt, engine_data, "--set", "model.backbone.fpn_channels=24"))
    line = one_line(err)
    assert rc == 1 and str(faults_ckpt) in line and "--set model.backbone.fpn_channels=24" in line
    assert "model.backbone.fpn_channels from 16 to 24" in line and "in the checkpoint but" in line
    assert "' is " in line and len(line) < 1000 and stdout == ""


def test_an_interruption_closes_a_bar_left_open(capsys, monkeypatch):
    """A signal that lands between a bar's creation and the try that closes it: the message still gets its own
    line (the bar is closed first)."""
    from tqdm import tqdm

    import hybridocc.cli as cli
    from hybridocc.engine.signals import Interrupted

    left_open = []  # a reference keeps the bar from closing itself when collected

    def dispatch(args):
        left_open.append(tqdm(total=5, desc="eval", file=sys.stderr))  # as by an interrupted start
        raise Interrupted(15)

    monkeypatch.setattr(cli, "_dispatch", dispatch)
    monkeypatch.setattr(cli, "_check_inputs", lambda args: None)
    monkeypatch.setattr(cli, "_check_outputs", lambda args: None)
    assert cli.main(["eval", "--checkpoint", "x.pt", "--data", "d"]) == 3
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == "hybridocc eval: interrupted by SIGTERM"
    assert not list(getattr(tqdm, "_instances", ()))
