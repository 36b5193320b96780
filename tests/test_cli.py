"""The ``hybridocc`` command line, run as users run it (``python -m hybridocc``), all commands launched
in parallel subprocesses once per module: help lists every verb, presets are listed, and config mistakes
end the run with a non-zero status and ONE line naming the key and its source, before any work starts."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hybridocc.config import presets

REPO = Path(__file__).resolve().parents[1]
VERBS = ("synth", "train", "eval", "predict", "viz", "bench", "presets")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("cli")
    bad = tmp / "bad.yaml"
    bad.write_text("train:\n  lr: -0.5\n")
    commands = {
        "help": ["--help"],
        "bare": [],
        "presets": ["presets"],
        "train_help": ["train", "--help"],
        "bad_set": ["train", "--preset", "synthetic", "--out", str(tmp / "run_set"), "--set", "train.lrr=1"],
        "bad_config": ["train", "--config", str(bad), "--out", str(tmp / "run_cfg")],
        "bad_preset": ["train", "--preset", "nuscene", "--out", str(tmp / "run_preset")],
        "both": ["train", "--preset", "synthetic", "--config", str(bad), "--out", str(tmp / "run_both")],
        "bad_verb": ["trian"],
    }
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    procs = {k: subprocess.Popen([sys.executable, "-m", "hybridocc", *a], cwd=REPO, env=env, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE) for k, a in commands.items()}
    out = {}
    for k, p in procs.items():
        stdout, stderr = p.communicate(timeout=120)
        out[k] = (p.returncode, stdout, stderr)
    out["tmp"] = tmp
    out["bad_yaml"] = bad
    return out


def _one_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{stderr[-2000:]}"
    return lines[0]


def test_help_lists_every_verb(runs: dict) -> None:
    rc, stdout, _ = runs["help"]
    assert rc == 0
    for verb in VERBS:
        assert f"  {verb} " in stdout, verb
    rc, bare, _ = runs["bare"]
    assert rc == 0 and all(f"  {v} " in bare for v in VERBS)  # no verb: help, not a traceback
    rc, train_help, _ = runs["train_help"]
    assert rc == 0
    for opt in ("--preset", "--config", "--set", "--data", "--out", "--resume"):
        assert opt in train_help


def test_presets_verb_lists_the_presets(runs: dict) -> None:
    rc, stdout, stderr = runs["presets"]
    assert rc == 0 and not stderr.strip()
    assert stdout.split() == presets() == ["demo", "nuscenes", "occ3d", "semantickitti", "surroundocc", "synthetic"]


def test_unknown_set_key_is_one_line_naming_the_key(runs: dict) -> None:
    rc, stdout, stderr = runs["bad_set"]
    assert rc != 0
    line = _one_line(stderr)
    assert "'train.lrr'" in line and "--set train.lrr=1" in line and "unknown key" in line
    assert "Traceback" not in stderr and not stdout.strip()
    assert not (runs["tmp"] / "run_set").exists()  # nothing was started


def test_out_of_range_value_in_config_file_names_file_and_key(runs: dict) -> None:
    rc, _, stderr = runs["bad_config"]
    assert rc != 0
    line = _one_line(stderr)
    assert str(runs["bad_yaml"]) in line and "'train.lr'" in line and "out of range" in line
    assert not (runs["tmp"] / "run_cfg").exists()


def test_unknown_preset_is_a_clear_error(runs: dict) -> None:
    rc, _, stderr = runs["bad_preset"]
    assert rc != 0
    line = _one_line(stderr)
    assert "unknown preset 'nuscene'" in line and "nuscenes" in line and "synthetic" in line


def test_argument_errors_come_from_argparse(runs: dict) -> None:
    rc, _, stderr = runs["both"]
    assert rc == 2 and "not allowed with argument" in stderr  # --preset and --config are exclusive
    rc, _, stderr = runs["bad_verb"]
    assert rc == 2 and "invalid choice: 'trian'" in stderr


def test_every_verb_has_a_handler() -> None:
    from hybridocc import cli

    assert set(cli.HANDLERS) == set(cli.VERBS)
    with pytest.raises(ValueError, match="unknown verb"):
        cli._dispatch(type("Args", (), {"verb": "nope"})())
