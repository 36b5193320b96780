"""Fault injection, training edges and loaders: an accumulation larger than an epoch, a stop between
micro-batches, memory bombs in small files, writes through links and into special files, 16-bit images,
a full disk in the logger, refused pickles, reruns and resumes of run folders, duplicate YAML keys, and
one-line messages."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tests.helpers.engine_cli import run_cli, set_args, train_args
from tests.helpers.engine_data import engine_config
from tests.helpers.faults import cli_capture as _cli, no_printed_warnings, one_line, train_capture as _train

from hybridocc.engine.checkpoint import list_checkpoints, load_checkpoint
from hybridocc.engine.logging import read_log


# ------------------------------------------------------------------------------------------ accumulation
def test_accumulate_larger_than_an_epoch_is_refused_naming_the_numbers(engine_data, tmp_path, capsys):
    run = tmp_path / "run"
    with no_printed_warnings():  # in this process; a fresh one would print them as more stderr lines
        rc, stdout, err = _train(capsys, engine_data, run, "train.accumulate=7", "train.max_steps=2")
    line = one_line(err)
    assert rc == 2 and stdout == "" and not run.exists(), line
    assert "train.accumulate = 7" in line and "6 micro-batch(es)" in line and "train.batch_size = 1" in line


def test_stop_between_micro_batches_is_honoured_and_resumes_exactly(engine_data, tmp_path, monkeypatch):
    from hybridocc.engine import trainer as trainer_mod
    from hybridocc.engine.trainer import TrainOptions, train

    extra = ("train.accumulate=2", "train.max_steps=3", "train.ckpt_every=0")
    plain = train(engine_config(*extra), tmp_path / "plain", str(engine_data), TrainOptions(progress=False))
    assert plain.status == "finished"

    original = trainer_mod.Trainer.forward_backward
    calls = {"n": 0}

    def signal_on_third_micro_batch(self, batch, sync):
        original(self, batch, sync)
        calls["n"] += 1
        if calls["n"] == 3:  # the first micro-batch of step 2: a SIGTERM arrives here
            self.stop.requested = True

    monkeypatch.setattr(trainer_mod.Trainer, "forward_backward", signal_on_third_micro_batch)
    run = tmp_path / "run"
    res = train(engine_config(*extra), run, str(engine_data), TrainOptions(progress=False))
    assert res.status == "interrupted" and res.step == 1 and calls["n"] == 3
    ckpt = load_checkpoint(list_checkpoints(run)[-1])
    assert ckpt["step"] == 1 and ckpt["batch_in_epoch"] == 2  # back at the start of the unfinished group
    monkeypatch.setattr(trainer_mod.Trainer, "forward_backward", original)
    res = train(engine_config(*extra), run, str(engine_data), TrainOptions(progress=False, resume=True))
    assert res.status == "finished" and res.step == 3
    a = load_checkpoint(list_checkpoints(tmp_path / "plain")[-1])["model"]
    b = load_checkpoint(list_checkpoints(run)[-1])["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [r["step"] for r in read_log(run / "log.jsonl") if r["kind"] == "train"]
    assert steps == [1, 2, 3]


# ------------------------------------------------------------------------------------------ memory bombs
def _shared_bomb(levels: int, width: int = 9) -> list:
    """``levels`` nested lists of ``width`` references to the same inner list: width**(levels + 1) values
    when expanded, a few hundred bytes when pickled or written as YAML anchors."""
    node: list = [1.0] * width
    for _ in range(levels):
        node = [node] * width
    return node


def _yaml_bomb(levels: int) -> str:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels + 1):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    lines.append(f"train: {{seed: *a{levels}}}")
    return "\n".join(lines) + "\n"


def test_yaml_bomb_is_refused_fast_in_one_short_line(engine_data, tmp_path, capsys):
    import time

    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(_yaml_bomb(9))
    assert bomb.stat().st_size < 1000
    t0 = time.time()
    rc, stdout, err = _cli(capsys, ["check-data", "--config", str(bomb), "--data", str(engine_data)])
    line = one_line(err)
    assert rc == 2 and time.time() - t0 < 10 and len(line) < 300, line[:500]
    assert str(bomb) in line and "expands to more than" in line


def test_checkpoint_config_bomb_is_refused_fast_in_one_short_line(engine_data, tmp_path, capsys):
    import time

    for levels in (9, 5):  # 5 levels: 531441 values, under the shared-reference bound of a checkpoint
        ckpt = tmp_path / f"bomb{levels}.pt"
        torch.save({"model": {}, "config": {"train": {"seed": _shared_bomb(levels)}}}, ckpt)
        assert ckpt.stat().st_size < 4000
        t0 = time.time()
        rc, stdout, err = _cli(capsys, ["eval", "--checkpoint", str(ckpt), "--data", str(engine_data), "--no-progress"])
        line = one_line(err)
        assert rc in (1, 2) and time.time() - t0 < 10 and len(line) < 300, line[:500]
        assert str(ckpt) in line and "expands to" in line, line


def test_long_config_values_are_shortened_in_the_message(tmp_path):
    import pytest

    from hybridocc.config import ConfigError, from_dict

    with pytest.raises(ConfigError) as err:
        from_dict({"train": {"seed": list(range(5000))}}, "ckpt:config")
    assert len(str(err.value)) < 300 and "'train.seed'" in str(err.value)
    with pytest.raises(ConfigError) as err:
        from_dict({"train": {"x" * 10_000: 1}}, "ckpt:config")
    assert len(str(err.value)) < 600 and "unknown key" in str(err.value)


def test_infos_pkl_bomb_is_refused_fast_in_one_short_line(data_copy, capsys):
    import pickle
    import time

    pkl = data_copy / "infos_train.pkl"
    data = pickle.loads(pkl.read_bytes())
    cam = next(iter(data["infos"][0]["cams"].values()))
    cam["cam_intrinsic"] = _shared_bomb(9)
    pkl.write_bytes(pickle.dumps(data, protocol=4))
    t0 = time.time()
    rc, stdout, err = _cli(capsys, ["check-data", "--preset", "synthetic", "--data", str(data_copy), *set_args(),
                                    "--quick"])
    text = (stdout + err).strip()
    assert rc == 1 and time.time() - t0 < 20 and "Traceback" not in text, text[:500]
    assert all(len(ln) < 400 for ln in text.splitlines()) and str(pkl) in text and "expands to" in text, text[:500]


# ------------------------------------------------------------------------------------ links and devices
def test_json_through_a_symlink_updates_its_target_and_keeps_the_link(tmp_path):
    import json

    from hybridocc.cli import _check_writable
    from hybridocc.fileio import write_json

    target = tmp_path / "elsewhere" / "target.json"
    target.parent.mkdir()
    target.write_text("{}\n")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    chain = tmp_path / "chain.json"
    chain.symlink_to(link)
    _check_writable(chain, "--json", want_dir=False)
    write_json(chain, {"a": 1})
    assert link.is_symlink() and chain.is_symlink() and json.loads(target.read_text()) == {"a": 1}
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "elsewhere" / "new.json")
    write_json(dangling, {"b": 2})
    assert dangling.is_symlink() and json.loads((tmp_path / "elsewhere" / "new.json").read_text()) == {"b": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chain.json", "dangling.json", "elsewhere", "link.json"]


def test_json_into_special_files_is_written_directly(tmp_path):
    import os
    import stat
    import subprocess
    import sys
    import threading

    import pytest

    from tests.helpers.engine_cli import REPO, cli_env
    from hybridocc.fileio import write_json

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(open(fifo, "rb").read()), daemon=True)
    reader.start()
    write_json(fifo, {"a": 1})
    reader.join(10)
    assert got == [b'{\n  "a": 1\n}\n'] and stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo"]

    stdout = tmp_path / "stdout"  # what /dev/stdout is: a link to the process's descriptor 1 (a pipe here)
    stdout.symlink_to("/proc/self/fd/1")
    code = f"from hybridocc.fileio import write_json; write_json({str(stdout)!r}, {{'b': 2}})"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=cli_env(), capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and proc.stdout == '{\n  "b": 2\n}\n', proc.stderr[-2000:]
    assert stdout.is_symlink()

    null = tmp_path / "null"
    try:
        os.mknod(null, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except (OSError, AttributeError):
        pytest.skip("cannot create a character device here")
    write_json(null, {"c": 3})
    assert stat.S_ISCHR(os.lstat(null).st_mode)


# ---------------------------------------------------------------------------------------- 16-bit images
def test_16_bit_png_is_scaled_by_its_bit_depth(tmp_path):
    import numpy as np
    from PIL import Image

    from hybridocc.data.formats import read_image_rgb

    ramp = (np.arange(64 * 96, dtype=np.uint32).reshape(64, 96) * 10).astype(np.uint16)
    path = tmp_path / "cam16.png"
    Image.fromarray(ramp).save(path)
    assert Image.open(path).mode.startswith("I")
    rgb = read_image_rgb(path)
    assert rgb.shape == (64, 96, 3) and rgb.dtype == np.uint8
    assert np.array_equal(rgb[..., 0], (ramp >> 8).astype(np.uint8)) and rgb.min() == 0 and rgb.max() == 239


def test_float_image_is_refused_naming_the_file(tmp_path):
    import numpy as np
    import pytest
    from PIL import Image

    from hybridocc.data.formats import FormatError, read_image_rgb

    path = tmp_path / "camf.tif"
    Image.fromarray(np.full((8, 8), 0.5, dtype=np.float32)).save(path)
    with pytest.raises(FormatError, match="camf.tif: a 32-bit floating-point image"):
        read_image_rgb(path)


def test_check_data_fails_a_single_colour_image(data_copy, capsys):
    import numpy as np
    from PIL import Image

    from hybridocc.data.formats import load_infos

    img = Path(load_infos(data_copy / "infos_train.pkl")[0].cameras[0].image_path)
    h, w = np.asarray(Image.open(img)).shape[:2]
    Image.fromarray(np.full((h, w, 3), 255, dtype=np.uint8)).save(img, format="PNG")
    rc, stdout, err = _cli(capsys, ["check-data", "--preset", "synthetic", "--data", str(data_copy), *set_args(),
                                    "--max-samples", "1"])
    assert rc == 1 and "FAILED" in stdout and f"{img}: every pixel of the decoded image has the value 255" in stdout


# --------------------------------------------------------------------------------------- logger disk full
def test_disk_full_in_the_logger_is_one_error_naming_the_file(tmp_path, capfd):
    import os

    import pytest

    from hybridocc.engine.logging import RunLogger
    from hybridocc.fileio import WriteError

    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full (every write fails with ENOSPC)")
    run = tmp_path / "run"
    logger = RunLogger(run)
    logger.log("train", 1, loss=1.0)
    events = sorted((run / "tb").iterdir())
    assert len(events) == 1 and events[0].stat().st_size > 0
    events[0].unlink()
    events[0].symlink_to("/dev/full")  # the disk fills up under the TensorBoard file
    with pytest.raises(WriteError) as err:
        logger.log("train", 2, loss=0.5)
    assert str(err.value) == f"{events[0]}: cannot write the file: no space left on the device"
    logger.close()

    (run / "log.jsonl").unlink()
    (run / "log.jsonl").symlink_to("/dev/full")  # ... and under log.jsonl
    with pytest.raises(WriteError) as err:
        RunLogger(run, tensorboard=False).log("train", 3, loss=0.25)
    assert str(err.value) == f"{run / 'log.jsonl'}: cannot write the file: no space left on the device"
    captured = capfd.readouterr()
    assert "Exception in thread" not in captured.err and "Traceback" not in captured.err, captured.err[-2000:]


# ---------------------------------------------------------------------------------------- refused pickles
class _MakeDir:
    """Unpickling this runs ``os.mkdir(marker)``: proof that the payload ran."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.mkdir, (str(self.marker),)


def test_refused_raw_pickle_gives_no_unsafe_advice(engine_data, tmp_path, capsys):
    import pickle

    for protocol in (2, 4):
        marker = tmp_path / f"ran{protocol}"
        evil = tmp_path / f"evil_raw{protocol}.pkl"
        evil.write_bytes(pickle.dumps({"model": _MakeDir(marker)}, protocol=protocol))
        rc, stdout, err = _cli(capsys, ["eval", "--checkpoint", str(evil), "--data", str(engine_data), "--no-progress"])
        line = one_line(err)
        assert rc == 1 and not marker.exists() and str(evil) in line and "refused to load the checkpoint" in line
        for unsafe in ("weights_only", "Re-running", "allow_pickle", "Warning"):
            assert unsafe not in line, line


def test_refused_pickle_as_pretrained_weights_gives_no_unsafe_advice(tmp_path):
    import pickle

    from hybridocc.model.backbone.checkpoint import CheckpointError, read_state_dict

    marker = tmp_path / "ran"
    evil = tmp_path / "evil_weights.pth"
    evil.write_bytes(pickle.dumps({"state_dict": _MakeDir(marker)}, protocol=2))
    with pytest.raises(CheckpointError) as info:
        read_state_dict(evil)
    line = str(info.value)
    assert not marker.exists() and "\n" not in line and "re-save only its state_dict" in line
    for unsafe in ("weights_only", "Re-running", "allow_pickle", "if you trust"):
        assert unsafe not in line, line


# ----------------------------------------------------------------------------------------- run folders
def test_a_run_that_failed_before_its_first_checkpoint_does_not_block_its_rerun(engine_data, tmp_path, capsys,
                                                                                monkeypatch):
    from hybridocc.engine import trainer as trainer_mod

    original = trainer_mod.Trainer.train_step

    def out_of_memory(self):
        raise RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate 19327352832 bytes")

    for rerun in (("train.max_steps=1",), ("train.max_steps=1", "train.lr=5e-4")):  # the same, a corrected one
        run = tmp_path / f"run{len(rerun)}"
        monkeypatch.setattr(trainer_mod.Trainer, "train_step", out_of_memory)
        rc, _, err = _train(capsys, engine_data, run, "train.max_steps=1")
        assert rc == 1 and "can't allocate memory" in one_line(err)
        assert (run / "config.yaml").is_file() and list_checkpoints(run) == []
        monkeypatch.setattr(trainer_mod.Trainer, "train_step", original)
        rc, stdout, err = _train(capsys, engine_data, run, *rerun)
        assert rc == 0 and stdout.startswith("train: finished at step 1"), err
        kinds = [(r["kind"], r["step"]) for r in read_log(run / "log.jsonl")]
        assert kinds == [("train", 1), ("val", 1)], kinds
        assert len(list((run / "tb").iterdir())) == 1  # the failed start's events are gone


def test_resume_may_change_bookkeeping_keys_and_names_a_changed_recipe_key(engine_data, tmp_path, capsys):
    run = tmp_path / "run"
    rc, stdout, err = _train(capsys, engine_data, run, "train.max_steps=1")
    assert rc == 0, err
    base = ("train.max_steps=1",)
    rc, stdout, err = _train(capsys, engine_data, run, *base, "train.lr=5e-4", flags=("--resume",))
    line = one_line(err)
    assert rc == 1 and "train.lr = 0.001 in the run, 0.0005 now" in line and "may change" in line, line
    rc, stdout, err = _train(capsys, engine_data, run, *base, "model.transformer.dropout=0.1")
    line = one_line(err)
    assert rc == 1 and "model.transformer.dropout = 0.0 in the run, 0.1 now" in line, line
    before = list_checkpoints(run)
    rc, stdout, err = _train(capsys, engine_data, run, "train.max_steps=2", "data.num_workers=1", "train.keep_last=2",
                             "train.log_every=2", "train.ckpt_every=1", flags=("--resume",))
    assert rc == 0 and stdout.startswith("train: finished at step 2"), err
    assert [p.name for p in list_checkpoints(run)] == [before[0].name, "step_00000002.pt"]
    resumed = [r for r in read_log(run / "log.jsonl") if r["kind"] == "resume"]
    assert [r["step"] for r in resumed] == [1]
    assert "max_steps: 2" in (run / "config.yaml").read_text()


def test_resume_of_a_finished_run_redoes_nothing(engine_data, tmp_path, capsys):
    run = tmp_path / "run"
    rc, _, err = _train(capsys, engine_data, run, "train.max_steps=1")
    assert rc == 0, err
    ckpt = list_checkpoints(run)[-1]
    files = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in (ckpt, run / "log.jsonl", run / "config.yaml")}
    rc, stdout, err = _train(capsys, engine_data, run, "train.max_steps=1", flags=("--resume",))
    assert rc == 0 and stdout.startswith("train: finished at step 1") and str(ckpt) in stdout, err
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in files} == files  # no validation, no rewrite
    assert [r["kind"] for r in read_log(run / "log.jsonl")].count("val") == 1


def test_resume_removes_stale_temp_files_and_a_fresh_start_keeps_no_old_log(engine_data, tmp_path, capsys):
    from hybridocc.engine.trainer import TrainOptions, train

    run = tmp_path / "run"
    res = train(engine_config("train.max_steps=2", "train.ckpt_every=1"), run, str(engine_data),
                TrainOptions(progress=False, stop_after_steps=1))
    assert res.status == "interrupted"
    stale = run / "checkpoints" / ".step_00000002.pt.0a1b2c3d.tmp"  # a kill -9 during a checkpoint write
    stale.write_bytes(b"\0" * 4096)
    rc, stdout, err = _train(capsys, engine_data, run, "train.max_steps=2", "train.ckpt_every=1", flags=("--resume",))
    assert rc == 0 and stdout.startswith("train: finished at step 2") and not stale.exists(), err

    run = tmp_path / "killed"  # killed during its first checkpoint write: a log, a temp file, no checkpoint
    res = train(engine_config("train.max_steps=1"), run, str(engine_data), TrainOptions(progress=False))
    ckpt = list_checkpoints(run)[0]
    ckpt.rename(run / "checkpoints" / f".{ckpt.name}.9f8e7d6c.tmp")
    rc, stdout, err = _train(capsys, engine_data, run, "train.max_steps=1", flags=("--resume",))
    assert rc == 0 and stdout.startswith("train: finished at step 1"), err
    assert [(r["kind"], r["step"]) for r in read_log(run / "log.jsonl")] == [("train", 1), ("val", 1)]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [ckpt.name]


# ------------------------------------------------------------------------------------ duplicate YAML keys
def test_duplicate_yaml_keys_are_refused_naming_key_and_line(engine_data, tmp_path, capsys):
    cases = {
        "inline.yaml": ("train: {max_steps: 5, max_steps: 1}\n", "duplicate key 'max_steps' at line 1"),
        "sections.yaml": ("train:\n  max_steps: 5\ndata:\n  num_workers: 0\ntrain:\n  lr: 0.1\n",
                          "duplicate key 'train' at line 5, first given at line 1"),
    }
    for name, (text, expected) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        rc, stdout, err = _cli(capsys, ["check-data", "--config", str(path), "--data", str(engine_data)])
        line = one_line(err)
        assert rc == 2 and str(path) in line and expected in line, line


# --------------------------------------------------------------------------------------------- messages
def _occ3d_annotations(path: Path, timestamp, intrinsic) -> Path:
    import json

    cam = {"img_path": "a.jpg", "intrinsic": intrinsic,
           "extrinsic": {"translation": [0, 0, 0], "rotation": [1, 0, 0, 0]}}
    frame = {"timestamp": timestamp, "camera_sensor": {"CAM_FRONT": cam}, "prev": "", "next": ""}
    path.write_text(json.dumps({"train_split": ["s1"], "val_split": [], "scene_infos": {"s1": {"t1": frame}}}))
    return path


def test_bad_timestamps_and_intrinsics_name_the_file_and_field(data_copy, tmp_path, capsys):
    import pickle

    import pytest

    from hybridocc.data.formats import FormatError
    from hybridocc.data.formats.occ3d import read_occ3d_annotations

    good_k = [[100, 0, 50], [0, 100, 50], [0, 0, 1]]
    ann = _occ3d_annotations(tmp_path / "a.json", "yesterday", good_k)
    with pytest.raises(FormatError, match=rf"^{ann}: scene s1, frame t1 timestamp: expected a number, got 'yesterday'$"):
        read_occ3d_annotations(ann, "train")
    ann = _occ3d_annotations(tmp_path / "b.json", 1_000_000, [[0, 0, 0], [0, 0, 0], [0, 0, 1]])
    with pytest.raises(FormatError, match=rf"^{ann}: scene s1, frame t1, camera CAM_FRONT intrinsic: focal lengths"):
        read_occ3d_annotations(ann, "train")

    pkl = data_copy / "infos_train.pkl"
    data = pickle.loads(pkl.read_bytes())
    data["infos"][1]["timestamp"] = "yesterday"
    pkl.write_bytes(pickle.dumps(data, protocol=4))
    rc, stdout, err = _cli(capsys, ["check-data", "--preset", "synthetic", "--data", str(data_copy), *set_args(),
                                    "--quick"])
    assert rc == 1 and f"{pkl}: infos[1].timestamp: expected a number, got 'yesterday'" in stdout, stdout + err


def test_config_and_checkpoint_messages_name_the_field(engine_data, tmp_path, capsys):
    rc, _, err = _cli(capsys, ["check-data", "--preset", "synthetic", "--data", str(engine_data),
                               "--set", "train.seed=100000000000000000000000"])
    line = one_line(err)
    assert rc == 2 and "'train.seed' = 100000000000000000000000 is out of range: expected <= 4294967295" in line
    rc, _, err = _cli(capsys, ["check-data", "--preset", "synthetic", "--data", str(engine_data), *set_args(),
                               "--set", "data.grid.lo=[60,-1,-1]"])
    line = one_line(err)
    assert rc == 2 and "'data.grid.lo' = [60.0, -1.0, -1.0] must be below 'data.grid.hi'" in line and "x" in line
    ckpt = tmp_path / "tensor.pt"
    torch.save({"model": torch.zeros(3), "config": {}}, ckpt)
    rc, _, err = _cli(capsys, ["eval", "--checkpoint", str(ckpt), "--data", str(engine_data), "--no-progress"])
    line = one_line(err)
    assert rc == 1 and f"{ckpt}: not a hybridocc checkpoint (its 'model' is a Tensor, not a state dict)" in line


def test_missing_ground_truth_suggests_the_cli_flag(data_copy):
    import pickle

    import pytest

    from hybridocc.data.datasets import build_dataset

    pkl = data_copy / "infos_train.pkl"
    data = pickle.loads(pkl.read_bytes())
    data["infos"][0]["occ_path"] = ""
    pkl.write_bytes(pickle.dumps(data, protocol=4))
    ds = build_dataset(engine_config(), "train", str(data_copy))
    with pytest.raises(FileNotFoundError) as err:
        ds[0]
    assert "check-data --no-gt" in str(err.value) and "load_gt" not in str(err.value)


def test_cli_warnings_are_one_line(faults_ckpt, data_copy):
    import pickle

    from tests.helpers.engine_cli import set_args as engine_sets

    infos = pickle.loads((data_copy / "infos_val.pkl").read_bytes())
    token = infos["infos"][0]["token"]
    masks = [p for p in data_copy.rglob("labels.npz") if token in str(p)]
    assert masks, "the synthetic val samples carry camera masks"
    for p in masks:
        p.unlink()
    proc = run_cli(["eval", "--checkpoint", str(faults_ckpt), "--data", str(data_copy), "--no-progress",
                    *engine_sets("eval.max_samples=1")], timeout=120)
    warn = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 0 and warn and all(ln.startswith("warning: ") for ln in warn), proc.stderr[-2000:]
    assert any("no camera mask" in ln for ln in warn)


def test_an_error_after_a_ctrl_c_is_reported_as_the_interruption(capsys, monkeypatch):
    import signal

    from hybridocc import cli
    from hybridocc.engine import signals

    def half_imported(args):
        signals._RECEIVED.append(signal.SIGINT)  # a Ctrl-C that left numpy half-imported
        raise AttributeError("module 'numpy' has no attribute 'logical_and'")

    monkeypatch.setattr(cli, "_dispatch", half_imported)
    monkeypatch.setattr(signals, "_RECEIVED", [])
    rc, _, err = _cli(capsys, ["presets"])
    assert rc == 130 and one_line(err) == "hybridocc presets: interrupted by SIGINT"


def test_sigterm_during_train_start_up_is_one_line_and_leaves_no_stub(engine_data, tmp_path):
    import signal
    import subprocess

    from tests.helpers.engine_cli import kill_all, start_cli, wait_for

    run = tmp_path / "run"
    log = tmp_path / "child.out"
    child = start_cli(train_args(engine_data, run, "train.max_steps=3", "train.check_samples=6"), log)
    try:
        wait_for(lambda: (run / ".lock").exists(), child, 120, "the run folder's lock")
        child.send_signal(signal.SIGTERM)
        rc = child.wait(120)
    except subprocess.TimeoutExpired:
        rc = None
    finally:
        kill_all([child])
    text = log.read_text()
    assert rc == 3 and "Traceback" not in text and "interrupted" in text, (rc, text[-2000:])
    assert not run.exists() or list_checkpoints(run), sorted(p.name for p in run.rglob("*"))


def test_a_stop_before_the_first_step_leaves_no_folder(engine_data, tmp_path, monkeypatch):
    from hybridocc.engine import trainer as trainer_mod
    from hybridocc.engine.trainer import TrainOptions, train

    monkeypatch.setattr(trainer_mod.Trainer, "_stop_requested", lambda self: True)  # SIGTERM while starting
    run = tmp_path / "run"
    res = train(engine_config("train.max_steps=2"), run, str(engine_data), TrainOptions(progress=False))
    assert res.status == "interrupted" and res.step == 0 and not run.exists()


def test_viz_of_a_fifo_is_refused_at_once(tmp_path):
    import os

    fifo = tmp_path / "pred.npy"
    os.mkfifo(fifo)
    proc = run_cli(["viz", "--pred", str(fifo), "--out", str(tmp_path / "v.png")], timeout=60)
    assert proc.returncode == 1
    assert one_line(proc.stderr) == f"hybridocc viz: error: --pred {fifo}: is a FIFO, not a regular file"
