"""The demo's training launch: preset demo (= preset synthetic + the demo's recipe, against golden overrides),
the report's recipe line read from the preset, the data-parallel split of its global batch
over ``--procs`` gloo ranks, and ``train_ddp`` (torchrun + ``hybridocc train``) end to end on the tiny engine
dataset."""

from __future__ import annotations

import argparse
import os

import pytest
import torch

from tests.helpers.engine_data import engine_overrides

from hybridocc import demo
from hybridocc.engine.checkpoint import load_checkpoint


GOLDEN_DEMO_SETS = ("train.ckpt_every=60", "train.val_every=270", "loss.scal=true", "model.backbone.name=resnet10t",
                    "model.backbone.out_indices=[1,2,3]", "model.backbone.stem=plain",
                    "model.nerf.rays_per_camera=64", "model.transformer.num_layers=[2,1,2,2]",
                    "model.transformer.conv_depth=[2,2,2,1]", "model.transformer.column_anchors=[-1.8]",
                    "model.transformer.depth_cue=true",
                    "loss.empty_weight=0.5", "train.lr=2e-3")
"""Golden: preset ``demo`` written out by hand as ``--set`` overrides on preset ``synthetic`` (with ``data.root`` and
``train.max_steps`` first): the preset must resolve to the same config."""


def _leaves(node, prefix=""):
    if isinstance(node, dict):
        out = {}
        for key, value in node.items():
            out.update(_leaves(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: node}


@pytest.mark.parametrize("steps", [12, 1080])
def test_preset_demo_resolves_to_synthetic_with_the_golden_overrides(tmp_path, steps):
    from hybridocc.config import load_config, to_dict

    sets = [f"data.root={tmp_path / 'data'}", f"train.max_steps={steps}"]
    got = _leaves(to_dict(load_config("demo", overrides=sets)))
    want = _leaves(to_dict(load_config("synthetic", overrides=[*sets, *GOLDEN_DEMO_SETS])))
    assert set(got) == set(want) and len(got) > 100
    assert {k: v for k, v in got.items() if v != want[k]} == {}  # every leaf equal


def test_preset_demo_budget_is_the_demos_default_steps():
    from hybridocc.config import load_config, preset_base

    cfg = load_config("demo")
    assert preset_base("demo") == "synthetic"
    assert cfg.train.max_steps == demo.DEFAULTS["steps"]
    assert cfg.train.val_every == demo.DEFAULTS["steps"] // 4  # validation at 25 / 50 / 75 % of the budget
    assert cfg.data.root == load_config("synthetic").data.root


def test_demo_config_is_preset_demo_with_the_data_the_steps_and_the_extras(tmp_path):
    from hybridocc.config import load_config

    cfg = demo.demo_config(tmp_path, 12, ["train.seed=3"])
    assert cfg == load_config("demo", overrides=[f"data.root={tmp_path}", "train.max_steps=12", "train.seed=3"])
    assert cfg.loss.scal is True  # the demo's changes of recipe (docs/DESIGN_NOTES.md: what they buy)
    assert cfg.model.backbone.name == "resnet10t"
    assert cfg.model.backbone.out_indices == (1, 2, 3) and cfg.model.backbone.num_levels == 4
    assert cfg.model.backbone.stem == "plain"
    assert cfg.model.nerf.rays_per_camera == 64 and cfg.model.transformer.conv_depth == (2, 2, 2, 1)
    from hybridocc.config import load_config

    preset = load_config("synthetic")
    assert (preset.model.backbone.name, preset.model.backbone.out_indices) == ("resnet18", (1, 2, 3, 4))
    assert preset.model.backbone.stem == "model" and preset.model.nerf.rays_per_camera == 96
    assert preset.model.transformer.conv_depth == (2, 2, 2, 2)
    assert (cfg.train.max_steps, cfg.train.seed, cfg.data.root) == (12, 3, str(tmp_path))
    assert cfg.train.batch_size == 2 and cfg.train.ckpt_every == 60 and cfg.train.val_every == demo.DEFAULTS["steps"] // 4


def test_demo_encoder_is_three_backbone_levels_and_an_fpn_level(tmp_path):
    """out_indices [1, 2, 3]: the backbone stops after its third stage (no 512-channel stage is built) and
    the FPN's stride-2 conv makes the coarsest of the 4 levels, as in the paper's encoder."""
    from hybridocc.model.build import build_model

    model = build_model(demo.demo_config(tmp_path, 12))
    enc = model.encoder
    assert not any(p.shape[0] == 512 for p in enc.backbone.parameters())
    stem = enc.backbone.body.conv1  # stem=plain: one 7x7/2 conv, not resnet10t's three 3x3 convs
    assert isinstance(stem, torch.nn.Conv2d) and stem.kernel_size == (7, 7) and stem.out_channels == 64
    images = torch.zeros(1, 6, 3, 96, 160)
    with torch.no_grad():
        feats = enc(images)
    assert [tuple(f.shape[-2:]) for f in feats] == [(3, 5), (6, 10), (12, 20), (24, 40)]  # X1 coarsest first


def _recipe_items(text: str) -> dict:
    """The `KEY=VALUE` items of a recipe line, parsed as ``--set`` parses them."""
    import re

    from hybridocc.config.loader import parse_override

    items = [m for m in re.findall(r"`([^`]*)`", text) if "=" in m]
    return {".".join(k): v for k, v in map(parse_override, items)}


def test_recipe_text_names_the_presets_deltas(tmp_path):
    from hybridocc.config.loader import parse_override

    golden = {".".join(k): v for k, v in map(parse_override, GOLDEN_DEMO_SETS) if k[0] != "train" or k[1] == "lr"}
    text = demo.recipe_text(demo.demo_config(tmp_path, 12), 2)
    assert text.startswith("preset `demo` = preset `synthetic` + ")
    assert text.endswith(", 2 data-parallel training processes") and "; with" not in text
    assert _recipe_items(text) == golden  # the model, loss and lr deltas; not the budget and cadence
    assert "data-parallel" not in demo.recipe_text(demo.demo_config(tmp_path, 12), 1)
    # a --set on top of the preset at one of those keys shows after the preset's deltas
    mine = demo.recipe_text(demo.demo_config(tmp_path, 12, ["loss.scal=false", "train.lr=1e-3", "train.seed=4"]), 1)
    head, tail = mine.split("; with ")
    assert _recipe_items(head) == golden
    assert _recipe_items(tail) == {"loss.scal": False, "train.lr": 0.001}


def test_recipe_text_is_read_from_the_preset_yaml(tmp_path, monkeypatch):
    import shutil

    import hybridocc.config.loader as loader

    presets = tmp_path / "presets"
    presets.mkdir()
    shutil.copy(loader.PRESET_DIR / "synthetic.yaml", presets)
    (presets / "demo.yaml").write_text("base: synthetic\nloss:\n  scal: true\ntrain:\n  ckpt_every: 60\n")
    monkeypatch.setattr(loader, "PRESET_DIR", presets)
    assert demo.recipe() == (("loss.scal", True),) and demo.recipe(bookkeeping=True)[1] == ("train.ckpt_every", 60)
    assert demo.recipe_text(demo.demo_config(tmp_path, 12), 1) == "preset `demo` = preset `synthetic` + `loss.scal=true`"


def test_rank_overrides_keep_the_global_batch(tmp_path, monkeypatch):
    monkeypatch.setattr(demo, "_cpu_cores", lambda: 2)
    cfg = demo.demo_config(tmp_path, 10)
    assert demo.rank_overrides(cfg, 1) == []
    per_rank = demo.rank_overrides(cfg, 2)
    assert per_rank == ["train.batch_size=1", "train.threads=1"]
    ranked = demo.demo_config(tmp_path, 10, per_rank)
    assert ranked.train.batch_size * 2 == cfg.train.batch_size
    with pytest.raises(ValueError, match=r"--procs 3: .*train.batch_size=2.* split evenly"):
        demo.rank_overrides(cfg, 3)
    with pytest.raises(ValueError, match="--procs"):
        demo.rank_overrides(cfg, 0)
    monkeypatch.setattr(demo, "_cpu_cores", lambda: 16)
    assert demo.rank_overrides(cfg, 2)[1] == "train.threads=8"


def test_auto_procs(tmp_path, monkeypatch):
    cfg = demo.demo_config(tmp_path, 10)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(demo, "_cpu_cores", lambda: 2)
    assert demo.auto_procs(cfg) == 2
    monkeypatch.setattr(demo, "_cpu_cores", lambda: 1)
    assert demo.auto_procs(cfg) == 1
    monkeypatch.setattr(demo, "_cpu_cores", lambda: 8)
    assert demo.auto_procs(demo.demo_config(tmp_path, 10, ["train.batch_size=3"])) == 1
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert demo.auto_procs(cfg) == 1


def test_procs_argument():
    assert demo._procs_arg("auto") == "auto" and demo._procs_arg("2") == 2
    for bad in ("0", "-1", "two", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="'auto' or a number of processes >= 1"):
            demo._procs_arg(bad)


@pytest.mark.slow
def test_train_ddp_runs_two_ranks_and_reports_rank0(engine_data, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    overrides = engine_overrides("train.max_steps=2", "train.ckpt_every=0", "train.val_every=0",
                                 "train.batch_size=1", "train.threads=1", "train.log_every=1")
    res = demo.train_ddp(overrides, engine_data, tmp_path / "run", 2, resume=False, preset="synthetic")
    assert res["status"] == "finished" and res["step"] == 2
    assert res["samples_per_second"] > 0
    ckpt = load_checkpoint(res["last_checkpoint"])
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2
    # a second call continues the same run (the demo's rerun): nothing left to train, the same step
    again = demo.train_ddp(overrides, engine_data, tmp_path / "run", 2, resume=True, preset="synthetic")
    assert again["status"] == "finished" and again["step"] == 2


def test_train_ddp_failure_names_the_exit_code(engine_data, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    with pytest.raises(demo.DemoError, match=r"training with 2 processes failed \(exit codes \[[^]]*[1-9].*--procs 1"):
        demo.train_ddp(["train.no_such_key=1"], engine_data, tmp_path / "run", 2, resume=False, preset="synthetic")
    assert not (tmp_path / "run" / "checkpoints").exists() or not os.listdir(tmp_path / "run" / "checkpoints")


def test_wait_ranks_stops_the_others_when_one_fails():
    import subprocess
    import sys
    import time

    hang = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    fail = subprocess.Popen([sys.executable, "-c", "raise SystemExit(5)"])
    t0 = time.time()
    codes = demo._wait_ranks([hang, fail], grace_s=0.5)
    assert codes[1] == 5 and codes[0] != 0  # terminated, not left waiting in a collective
    assert time.time() - t0 < 30


def test_demo_refuses_a_run_folder_of_another_config_in_one_line(tmp_path, capsys):
    from hybridocc.config.loader import save_config

    (tmp_path / "run").mkdir()
    other = demo.demo_config(tmp_path / "data", 5, ["loss.scal=false"])
    save_config(other, tmp_path / "run" / "config.yaml")
    (tmp_path / "run" / "checkpoints").mkdir()
    (tmp_path / "run" / "checkpoints" / "step_00000001.pt").write_bytes(b"")  # a run, not a failed start
    rc = demo.main(["--out", str(tmp_path), "--num-train", "2", "--num-val", "1", "--steps", "5", "--procs", "1"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "demo: error:" in err and "holds a run with a different config" in err and "the demo's --force, or delete" in err
    assert "Traceback" not in err
    rc = demo.main(["--out", str(tmp_path), "--num-train", "2", "--num-val", "1", "--steps", "5", "--procs", "3"])
    assert rc == 1 and "split evenly" in capsys.readouterr().err
