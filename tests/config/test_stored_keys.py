"""Stored configs written with the keys the schema holds elsewhere now: the ``runtime`` section's settings under
model.backbone / model.transformer / model.nerf, and the five NeRF proposal switches that
``model.nerf.proposals`` (paper | fast) replaced. They load (run folder config.yaml, checkpoint, ``--config``
file) into the same config; ``--set`` with such a key names the new one; a switch combination that is
neither mode is refused naming the keys and the modes."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest
import torch
import yaml

from tests.helpers.tiny import tiny_config

from hybridocc.config import (ConfigError, from_dict, from_stored, load_config, load_resolved, presets, save_config,
                              to_dict)
from hybridocc.config.loader import MOVED, PROPOSAL_SWITCHES, STORED_PROPOSALS, upgrade_stored

OLD_PLACES = {
    "model.backbone.infer_chunk_mpix": "runtime.infer_chunk_mpix",
    "model.backbone.channels_last": "runtime.channels_last",
    "model.backbone.checkpoint": "runtime.checkpoint_backbone",
    "model.transformer.conv_backend": "runtime.conv_backend",
    "model.transformer.query_chunk": "runtime.query_chunk",
    "model.transformer.checkpoint": "runtime.checkpoint_transformer",
    "model.nerf.proposal_chunk": "runtime.proposal_chunk",
}
"""Written out here (not read from the loader): where each stored key's setting is now."""

FAST = {"candidates": "coarse", "candidate_threshold": 0.1, "candidate_dilation": 0, "skip_explicit": True,
        "proposal_views": "image_first"}
PAPER = {"candidates": "all", "candidate_threshold": 0.1, "candidate_dilation": 0, "skip_explicit": False,
         "proposal_views": "all"}

OLD_SECTIONS = """
model:
  backbone:
    channels_last: false
    checkpoint: true
    infer_chunk_mpix: 0.5
  transformer:
    conv_backend: torch
    query_chunk: 1024
    checkpoint: true
  nerf:
    proposal_chunk: 4096
    candidates: all
    candidate_threshold: 0.2
    candidate_dilation: 1
    skip_explicit: false
    proposal_views: all
"""
"""A stored config's sections as written before the runtime section and model.nerf.proposals (values other
than the defaults; the paper's switches, whose threshold and dilation it does not read)."""


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d[part]
    return d


def _old_layout(cfg, switches: dict | None = None) -> dict:
    """to_dict(cfg) with its runtime settings at their stored places and model.nerf.proposals as the switches
    (``switches``, default the mode's)."""
    d = to_dict(cfg)
    runtime = d.pop("runtime")
    for old, new in OLD_PLACES.items():
        section, key = old.rsplit(".", 1)
        _get(d, section)[key] = runtime[new.split(".")[1]]
    nerf = d["model"]["nerf"]
    mode = nerf.pop("proposals")
    nerf.update(switches if switches is not None else (FAST if mode == "fast" else PAPER))
    return d


def _merge(base: dict, delta: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in delta.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def test_the_loader_tables_are_the_ones_written_here():
    from hybridocc.model.nerf.branch import PROPOSAL_MODES

    assert {".".join(k): ".".join(v) for k, v in MOVED.items()} == OLD_PLACES
    assert set(PROPOSAL_SWITCHES) == set(FAST) and list(STORED_PROPOSALS) == list(PROPOSAL_MODES) == ["paper", "fast"]
    for name, want in STORED_PROPOSALS.items():  # the loader's table is the branch's, keys paper reads
        mode = dataclasses.asdict(PROPOSAL_MODES[name])
        assert {k: mode[k] for k in want} == want
    assert dataclasses.asdict(PROPOSAL_MODES["fast"]) == FAST
    assert {k: v for k, v in dataclasses.asdict(PROPOSAL_MODES["paper"]).items()
            if k not in ("candidate_threshold", "candidate_dilation")} == \
        {k: v for k, v in PAPER.items() if k not in ("candidate_threshold", "candidate_dilation")}


@pytest.mark.parametrize("preset", presets())
def test_every_preset_is_its_stored_layout_leaf_for_leaf(preset):
    """Each preset's resolved values, under their new names, are those the stored layout holds: runtime at
    the defaults the keys had (synthetic's proposal chunk 32768), proposals fast = the switches' defaults."""
    cfg = load_config(preset)
    assert cfg.model.nerf.proposals == "fast"
    want_chunk = 32768 if preset in ("synthetic", "demo") else 65536
    assert dataclasses.asdict(cfg.runtime) == {
        "conv_backend": "auto", "query_chunk": 32768, "proposal_chunk": want_chunk, "infer_chunk_mpix": 2.0,
        "channels_last": True, "checkpoint_backbone": False, "checkpoint_transformer": False}
    old = _old_layout(cfg)
    assert from_stored(old, "stored") == cfg
    assert upgrade_stored(old) == to_dict(cfg)  # every leaf, in the schema's names


def test_a_stored_run_config_with_the_old_keys_loads_mapped(tmp_path: Path):
    base = _old_layout(load_config("synthetic"))
    stored = _merge(base, yaml.safe_load(OLD_SECTIONS))
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(stored, sort_keys=False))
    cfg = load_resolved(path)
    assert cfg.model.nerf.proposals == "paper"
    assert dataclasses.asdict(cfg.runtime) == {
        "conv_backend": "torch", "query_chunk": 1024, "proposal_chunk": 4096, "infer_chunk_mpix": 0.5,
        "channels_last": False, "checkpoint_backbone": True, "checkpoint_transformer": True}
    want = load_config("synthetic", overrides=[
        "model.nerf.proposals=paper", "runtime.conv_backend=torch", "runtime.query_chunk=1024",
        "runtime.proposal_chunk=4096", "runtime.infer_chunk_mpix=0.5", "runtime.channels_last=false",
        "runtime.checkpoint_backbone=true", "runtime.checkpoint_transformer=true"])
    assert cfg == want and from_stored(stored) == want
    assert "candidates" in stored["model"]["nerf"] and "runtime" not in stored  # the input is not modified
    # --resume compares the stored run config with the command's: the same recipe
    from hybridocc.engine.trainer import config_difference

    assert config_difference(cfg, want) is None
    save_config(cfg, tmp_path / "again.yaml")  # written back in the schema's names
    again = yaml.safe_load((tmp_path / "again.yaml").read_text())
    assert again["runtime"]["query_chunk"] == 1024 and "query_chunk" not in again["model"]["transformer"]
    assert again["model"]["nerf"]["proposals"] == "paper" and "candidates" not in again["model"]["nerf"]


@pytest.mark.parametrize("switches, mode", [
    (FAST, "fast"), (PAPER, "paper"), ({**PAPER, "candidate_threshold": 0.3, "candidate_dilation": 2}, "paper"),
    ({}, "fast"),  # written before any of the switches existed: their defaults
    ({"candidate_dilation": 0, "skip_explicit": True}, "fast"),
])
def test_the_switches_map_to_their_mode(switches, mode):
    old = _old_layout(tiny_config(), switches)
    assert from_stored(old, "stored").model.nerf.proposals == mode


@pytest.mark.parametrize("switches", [
    {**FAST, "candidate_dilation": 1},  # the coarse candidates dilated by one voxel
    {**FAST, "proposal_views": "all"},
    {**PAPER, "skip_explicit": True},
    {"candidates": "all"},  # with the others' defaults (skip_explicit true, image_first): no mode
    {**FAST, "candidate_threshold": 0.05},
])
def test_a_switch_combination_that_is_no_mode_is_refused_naming_keys_and_modes(switches):
    old = _old_layout(tiny_config(), switches)
    with pytest.raises(ConfigError) as err:
        from_stored(old, "run/config.yaml")
    msg = str(err.value)
    assert msg.startswith("run/config.yaml: ") and "model.nerf.proposals" in msg
    assert all(f"model.nerf.{k}=" in msg for k in FAST)
    assert "paper = candidates=all skip_explicit=false proposal_views=all" in msg
    assert "fast = candidates=coarse candidate_threshold=0.1 candidate_dilation=0 skip_explicit=true " \
           "proposal_views=image_first" in msg


def test_a_key_given_both_ways_must_agree():
    cfg = tiny_config()
    old = _old_layout(cfg)
    both = _merge(old, {"runtime": {"query_chunk": 32768}, "model": {"nerf": {"proposals": "fast"}}})
    assert from_stored(both) == cfg
    with pytest.raises(ConfigError, match=r"'model.transformer.query_chunk' = 32768 and 'runtime.query_chunk' = "
                                          r"1024 disagree"):
        from_stored(_merge(old, {"runtime": {"query_chunk": 1024}}))
    with pytest.raises(ConfigError, match=r"'model.nerf.proposals' = 'paper' disagrees"):
        from_stored(_merge(old, {"model": {"nerf": {"proposals": "paper"}}}))


def test_a_checkpoint_with_the_old_keys_loads(tmp_path: Path):
    from hybridocc.engine.checkpoint import save_atomic
    from hybridocc.engine.inference import load_model
    from hybridocc.model.build import build_model

    cfg = tiny_config("model.nerf.proposals=paper", "runtime.proposal_chunk=512")
    torch.manual_seed(0)
    state = build_model(cfg).state_dict()
    path = tmp_path / "step_00000001.pt"
    save_atomic({"model": state, "config": _old_layout(cfg), "step": 1}, path)
    model, loaded, _ = load_model(path)
    assert loaded == cfg
    b = model.branch
    assert (b.candidates, b.skip_explicit, b.proposal_views, b.proposal_chunk) == ("all", False, "all", 512)
    # --set on top of it uses the schema's names
    model, loaded, _ = load_model(path, ["model.nerf.proposals=fast"])
    b = model.branch
    assert (b.candidates, b.candidate_threshold, b.candidate_dilation, b.skip_explicit, b.proposal_views) == \
        ("coarse", 0.1, 0, True, "image_first")


@pytest.mark.parametrize("old", [*OLD_PLACES, *(f"model.nerf.{k}" for k in FAST)])
def test_set_with_a_replaced_key_names_the_new_one(old):
    value = {"candidates": "all", "skip_explicit": "false", "proposal_views": "all"}.get(old.rsplit(".", 1)[1], "1")
    with pytest.raises(ConfigError) as err:
        load_config("synthetic", overrides=[f"{old}={value}"])
    msg = str(err.value)
    assert msg.startswith(f"--set {old}={value}: '{old}' was replaced by ")
    new = OLD_PLACES.get(old, "model.nerf.proposals")
    assert f"'{new}'" in msg and "unknown key" not in msg
    if new == "model.nerf.proposals":
        assert "(paper | fast)" in msg and "paper = candidates=all skip_explicit=false proposal_views=all" in msg


def test_a_config_file_with_the_old_keys_loads_mapped(tmp_path: Path):
    path = tmp_path / "mine.yaml"
    path.write_text(OLD_SECTIONS)
    cfg = load_config("synthetic", path)
    assert cfg.model.nerf.proposals == "paper" and cfg.runtime.query_chunk == 1024
    assert cfg.runtime.checkpoint_backbone and not cfg.runtime.channels_last
    path.write_text("model:\n  nerf:\n    candidates: all\n")  # with the others' defaults: no mode
    with pytest.raises(ConfigError, match=r"mine.yaml: .*match neither model.nerf.proposals mode"):
        load_config("synthetic", path)


def test_from_dict_is_strict_and_names_the_new_key():
    old = _old_layout(tiny_config())
    with pytest.raises(ConfigError, match=r"'model.backbone.infer_chunk_mpix' was replaced by "
                                          r"'runtime.infer_chunk_mpix'"):
        from_dict(old, "resolved")


@pytest.mark.parametrize("mode", ["paper", "fast"])
def test_the_branch_is_built_with_its_mode(mode):
    from hybridocc.model.build import build_model
    from hybridocc.model.nerf.branch import PROPOSAL_MODES

    torch.manual_seed(0)
    b = build_model(tiny_config(f"model.nerf.proposals={mode}", "runtime.proposal_chunk=1000")).branch
    assert {k: getattr(b, k) for k in FAST} == dataclasses.asdict(PROPOSAL_MODES[mode])
    assert b.proposal_chunk == 1000
