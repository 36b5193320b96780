"""Small trainer facts: the lr schedule, param groups, signal handling, bf16, the run folder's contents."""

from __future__ import annotations

import math
import signal

import pytest

from tests.helpers.engine_data import engine_config

from hybridocc.config import load_resolved
from hybridocc.engine.checkpoint import load_checkpoint
from hybridocc.engine.logging import read_log
from hybridocc.engine.schedule import lr_factor
from hybridocc.engine.signals import StopFlag
from hybridocc.engine.trainer import TrainOptions, train
from hybridocc.model.build import build_model


def test_lr_schedule_warmup_then_cosine():
    # linear from warmup_ratio to 1 over the warm-up, then cosine from 1 to min_lr_ratio at the last step
    assert lr_factor(0, 100, 10, 1 / 3, 1e-3) == pytest.approx(1 / 3)
    assert lr_factor(5, 100, 10, 1 / 3, 1e-3) == pytest.approx(1 / 3 + (2 / 3) * 0.5)
    assert lr_factor(10, 100, 10, 1 / 3, 1e-3) == pytest.approx(1.0)
    assert lr_factor(55, 100, 10, 1 / 3, 1e-3) == pytest.approx(1e-3 + (1 - 1e-3) * 0.5)  # half-way: cos = 0
    assert lr_factor(100, 100, 10, 1 / 3, 1e-3) == pytest.approx(1e-3)
    assert lr_factor(0, 10, 0, 1 / 3, 0.0) == pytest.approx(1.0)
    vals = [lr_factor(s, 50, 0, 0.0, 0.0) for s in range(51)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))


def test_logged_lr_and_param_groups_follow_the_config(engine_data, tmp_path):
    cfg = engine_config("train.max_steps=3", "train.warmup_steps=2", "train.backbone_lr_mult=0.1")
    res = train(cfg, tmp_path / "run", str(engine_data), TrainOptions(progress=False))
    assert res.status == "finished" and res.skipped_steps == 0
    recs = [r for r in read_log(tmp_path / "run" / "log.jsonl") if r["kind"] == "train"]
    want = [cfg.train.lr * lr_factor(s, 3, 2, cfg.train.warmup_ratio, cfg.train.min_lr_ratio) for s in range(3)]
    assert [r["lr"] for r in recs] == pytest.approx(want)
    assert all(math.isfinite(r["total"]) for r in recs)
    ckpt = load_checkpoint(res.last_checkpoint)
    groups = {g["name"]: g for g in ckpt["optimizer"]["param_groups"]}
    assert groups["backbone"]["lr"] == pytest.approx(want[-1] * 0.1) and groups["rest"]["lr"] == pytest.approx(want[-1])
    assert groups["backbone"]["weight_decay"] == cfg.train.weight_decay
    model = build_model(cfg)
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    in_backbone = [n for n in trainable if n in model.backbone_param_names()]
    assert 0 < len(in_backbone) < len(trainable)
    assert len(groups["backbone"]["params"]) == len(in_backbone)
    assert len(groups["rest"]["params"]) == len(trainable) - len(in_backbone)
    # the run folder: the resolved config (round-trips to the same Config), the log, TensorBoard events
    assert load_resolved(tmp_path / "run" / "config.yaml") == cfg
    assert any((tmp_path / "run" / "tb").iterdir())
    last = read_log(tmp_path / "run" / "log.jsonl")[-1]
    assert last["kind"] == "val"
    # the validation logs the geometry above the ground beside SC IoU / mIoU (the demo report's curve)
    assert last["above_ground_iou"] == pytest.approx(res.val_metrics["above_ground"]["iou"])
    assert last["non_ground_iou"] == pytest.approx(res.val_metrics["non_ground"]["iou"])


def test_bf16_autocast_trains(engine_data, tmp_path):
    cfg = engine_config("train.max_steps=1", "train.bf16=true")
    res = train(cfg, tmp_path / "run", str(engine_data), TrainOptions(progress=False))
    assert res.status == "finished" and res.skipped_steps == 0


def test_first_signal_requests_a_stop_second_one_stops_at_once():
    # A process started in the background by a non-interactive shell (CI) inherits SIGINT = SIG_IGN;
    # give the test Python's default Ctrl-C handler so the "second signal" path is exercised everywhere.
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    old = signal.getsignal(signal.SIGINT)
    flag = StopFlag()
    flag.install()
    try:
        signal.raise_signal(signal.SIGINT)
        assert flag.requested
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    finally:
        flag.restore()
        restored = signal.getsignal(signal.SIGINT)
        signal.signal(signal.SIGINT, inherited)
    assert restored is old
