"""Config: presets load and round-trip, presets hold only deltas, strict one-line errors naming key and
source, ``--set`` parsing, paper defaults (DESIGN.md §3-§5) and a docstring under every schema field."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest
import yaml

import hybridocc.config.schema as schema
from hybridocc.config import (Config, ConfigError, config_hash, from_dict, load_config, load_resolved, preset_base,
                              preset_changes, presets, save_config, to_dict)
from hybridocc.config.loader import PRESET_DIR, parse_override
from hybridocc.geometry import NUSCENES_GRID, OCC3D_GRID, SEMANTICKITTI_GRID, SYNTHETIC_GRID, VoxelGrid

PRESETS = ("demo", "nuscenes", "occ3d", "semantickitti", "surroundocc", "synthetic")


def grid_of(cfg: Config) -> VoxelGrid:
    g = cfg.data.grid
    return VoxelGrid(g.lo, g.hi, g.shape)


def write_yaml(tmp_path: Path, text: str, name: str = "bad.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------------ presets
def test_preset_list_is_the_design_set() -> None:
    assert presets() == sorted(PRESETS)


@pytest.mark.parametrize("name", PRESETS)
def test_preset_loads_and_round_trips_exactly(name: str, tmp_path: Path) -> None:
    cfg = load_config(name)
    assert isinstance(cfg, Config)
    d = to_dict(cfg)
    assert from_dict(d) == cfg
    assert yaml.safe_load(yaml.safe_dump(d)) == d  # plain YAML-able data (lists, not tuples)
    path = tmp_path / "run" / "config.yaml"
    save_config(cfg, path)
    assert load_resolved(path) == cfg
    assert config_hash(load_resolved(path)) == config_hash(cfg)
    assert list(path.parent.iterdir()) == [path]  # atomic write left no temp file behind
    # every key is present in the resolved file
    def leaves(x, prefix=""):
        if isinstance(x, dict):
            for k, v in x.items():
                yield from leaves(v, f"{prefix}{k}.")
        else:
            yield prefix[:-1]
    assert set(leaves(yaml.safe_load(path.read_text()))) == set(leaves(to_dict(Config())))


def _preset_leaves(node, prefix: str = ""):
    for key, value in node.items():
        if isinstance(value, dict):
            yield from _preset_leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _default(path: str, base: Config | None = None):
    obj = base if base is not None else Config()
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


@pytest.mark.parametrize("name", PRESETS)
def test_preset_holds_only_deltas(name: str) -> None:
    """Every value a preset sets must differ from the schema default, or from its base preset's value when it
    names one (DESIGN §1: presets hold deltas only)."""
    data = yaml.safe_load((PRESET_DIR / f"{name}.yaml").read_text()) or {}
    base_name = data.pop("base", None)
    assert base_name == preset_base(name)
    base = load_config(base_name) if base_name else None
    canon = lambda v: list(v) if isinstance(v, (list, tuple)) else v  # noqa: E731
    repeats = [f"{k} = {v!r}" for k, v in _preset_leaves(data) if canon(_default(k, base)) == canon(v)]
    assert not repeats, f"{name}.yaml repeats the values of {base_name or 'the schema defaults'}: {', '.join(repeats)}"


def test_a_preset_over_a_base_preset(tmp_path: Path, monkeypatch) -> None:
    """``base: NAME`` in a preset: the base preset's values under the preset's own, its changes listed in file
    order; an unknown base and a cycle are one-line errors naming the file."""
    import hybridocc.config.loader as loader

    monkeypatch.setattr(loader, "PRESET_DIR", tmp_path)
    write_yaml(tmp_path, "train:\n  lr: 1.0e-3\n  epochs: 3\n", "low.yaml")
    write_yaml(tmp_path, "base: low\nmodel:\n  nerf:\n    enabled: false\ntrain:\n  epochs: 5\n", "mid.yaml")
    write_yaml(tmp_path, "base: mid\ntrain:\n  lr: 2.0e-3\n", "top.yaml")
    top = load_config("top")
    assert (top.train.lr, top.train.epochs, top.model.nerf.enabled) == (2e-3, 5, False)
    assert load_config("top", overrides=["train.epochs=7"]).train.epochs == 7  # --set over every layer
    assert (preset_base("top"), preset_base("mid"), preset_base("low")) == ("mid", "low", None)
    assert preset_changes("mid") == [("model.nerf.enabled", False), ("train.epochs", 5)]
    assert preset_changes("top") == [("train.lr", 2e-3)]
    for text, what in (("base: nowhere\n", r"'base' = 'nowhere' is not a preset name \(available: "),
                       ("base: 5\n", "'base' = 5 is not a preset name"),
                       ("base: loop\n", r"'base' = 'loop' makes the presets a cycle \(loop -> loop\)")):
        path = write_yaml(tmp_path, text, "loop.yaml")
        with pytest.raises(ConfigError, match=what) as info:
            load_config("loop")
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    write_yaml(tmp_path, "base: top\n", "low.yaml")
    with pytest.raises(ConfigError, match=r"makes the presets a cycle \(top -> mid -> low -> top\)"):
        load_config("top")


def test_default_config_is_the_paper_setting() -> None:
    c = Config()
    assert grid_of(c) == NUSCENES_GRID
    assert c.data.num_classes == 17 and c.data.dataset == "surroundocc"
    assert c.model.arch == "hybridocc" and c.model.backbone.name == "resnet101"
    assert c.model.backbone.fpn_channels == 256 and c.model.backbone.num_levels == 4
    t = c.model.transformer
    assert t.num_layers == (6, 3, 1, 3) and t.num_points == (8, 4, 4, 4) and t.num_heads == 8 and t.threshold == 0.5
    n = c.model.nerf
    assert n.margin_deg == (8.0, 20.0) and n.pe_freqs == 6 and n.num_candidates == 128 and n.points_per_ray == 32
    assert n.sampler == "occupancy_aware" and n.field == "resnet"
    assert c.loss.beta_imp == 0.5 and c.loss.level_decay == 0.5
    tr = c.train
    assert (tr.lr, tr.weight_decay, tr.backbone_lr_mult, tr.grad_clip, tr.epochs) == (2e-4, 0.01, 0.1, 35.0, 24)


def test_preset_facts_from_the_design() -> None:
    occ3d, kitti, so, syn = (load_config(n) for n in ("occ3d", "semantickitti", "surroundocc", "synthetic"))
    assert grid_of(occ3d) == OCC3D_GRID and occ3d.data.image_hw == (256, 704) and occ3d.data.num_classes == 18
    assert occ3d.model.backbone.name == "resnet50" and occ3d.model.nerf.sampler == "probabilistic"
    assert occ3d.eval.metric == "occ3d"
    assert grid_of(kitti) == SEMANTICKITTI_GRID and kitti.data.num_classes == 20 and len(kitti.data.cameras) == 1
    assert kitti.model.backbone.name == "efficientnet_b7" and kitti.train.epochs == 30
    assert so.model.arch == "surroundocc" and not so.model.nerf.enabled and so.loss.scal
    assert grid_of(syn) == SYNTHETIC_GRID and syn.data.dataset == "synthetic"
    assert load_config("nuscenes") == Config()  # the defaults ARE the nuScenes setting


# ----------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "text, key, what",
    [
        ("train:\n  lrr: 1\n", "train.lrr", "unknown key"),
        ("model:\n  backbone:\n    nam: resnet50\n", "model.backbone.nam", "unknown key"),
        ("train:\n  epochs: ten\n", "train.epochs", "wrong type"),
        ("train:\n  epochs: 2.5\n", "train.epochs", "wrong type"),
        ("train:\n  bf16: 1\n", "train.bf16", "wrong type"),
        ("data:\n  root: 5\n", "data.root", "wrong type"),
        ("data:\n  mean: 5\n", "data.mean", "wrong type"),
        ("train:\n  lr: -1.0e-4\n", "train.lr", "out of range"),
        ("train:\n  lr: 0\n", "train.lr", "out of range"),
        ("train:\n  lr: .nan\n", "train.lr", "finite"),
        ("model:\n  transformer:\n    threshold: 1.5\n", "model.transformer.threshold", "out of range"),
        ("data:\n  grid:\n    shape: [200, 0, 16]\n", "data.grid.shape", "out of range"),
        ("data:\n  dataset: nuscenes\n", "data.dataset", "not one of"),
        ("model:\n  nerf:\n    sampler: importance\n", "model.nerf.sampler", "not one of"),
        ("data:\n  grid:\n    lo: [1.0, 2.0]\n", "data.grid.lo", "needs 3 values"),
        ("model:\n  transformer:\n    num_layers: [1, 2, 3]\n", "model.transformer.num_layers", "needs 4 values"),
        ("data:\n  image_hw: [256, 704, 3]\n", "data.image_hw", "needs 2 values, got 3 (or null)"),
        ("data:\n  image_hw: 256\n", "data.image_hw", "wrong type: expected a list (or null)"),
        ("train: 5\n", "train", "must be a mapping"),
    ],
)
def test_bad_yaml_value_gives_one_line_naming_file_and_key(tmp_path: Path, text: str, key: str, what: str) -> None:
    path = write_yaml(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(config_file=path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg and f"'{key}'" in msg and what in msg, msg


def test_file_level_errors(tmp_path: Path) -> None:
    for text, what in (("- a\n- b\n", "top level must be a mapping"), ("train: [unclosed\n", "not valid YAML")):
        path = write_yaml(tmp_path, text)
        with pytest.raises(ConfigError, match=what) as info:
            load_config(config_file=path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="not found"):
        load_config(config_file=tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match=r"unknown preset 'nuscene' \(available: demo, nuscenes, occ3d"):
        load_config("nuscene")
    assert load_config(config_file=write_yaml(tmp_path, "# only a comment\n")) == Config()


@pytest.mark.parametrize(
    "override, key, what",
    [
        ("train.lrr=1", "train.lrr", "unknown key"),
        ("trian.lr=1", "trian", "unknown key"),
        ("train.epochs=1.5", "train.epochs", "wrong type"),
        ("train.epochs=true", "train.epochs", "wrong type"),
        ("train.lr=-1", "train.lr", "out of range"),
        ("data.dataset=kitti", "data.dataset", "not one of"),
        ("model.transformer.num_points=[4,4]", "model.transformer.num_points", "needs 4 values"),
        ("train.lr=.inf", "train.lr", "finite"),
        ("model.backbone=resnet", "model.backbone", "must be a mapping"),
    ],
)
def test_bad_override_gives_one_line_naming_set_and_key(override: str, key: str, what: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config("synthetic", overrides=[override])
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"--set {override}") and f"'{key}'" in msg and what in msg, msg


def test_malformed_overrides() -> None:
    for text in ("train.lr", "=3", "train..lr=3", ".lr=3"):
        with pytest.raises(ConfigError, match="--set"):
            parse_override(text)


# ------------------------------------------------------------------------------- --set parsing
@pytest.mark.parametrize(
    "text, value",
    [
        ("train.epochs=3", 3),
        ("train.lr=1e-4", 1e-4),
        ("train.lr=2.5e-3", 2.5e-3),
        ("train.lr=1E-3", 1e-3),
        ("train.lr=0.5", 0.5),
        ("train.bf16=true", True),
        ("train.bf16=false", False),
        ("model.transformer.num_layers=[1, 2, 3, 4]", [1, 2, 3, 4]),
        ("model.backbone.name=resnet50", "resnet50"),
        ("model.backbone.name=efficientnet_b7", "efficientnet_b7"),
        ("data.root=", ""),
        ("data.root=/data/a=b", "/data/a=b"),  # only the first '=' splits
        ("data.image_hw=null", None),
    ],
)
def test_parse_override_values(text: str, value) -> None:
    key, got = parse_override(text)
    assert key == text.split("=", 1)[0].split(".")
    assert got == value and type(got) is type(value)


def test_overrides_apply_in_order_and_canonicalise() -> None:
    cfg = load_config("synthetic", overrides=[
        "train.lr=1e-4", "train.lr=3e-4", "train.epochs=2", "model.transformer.num_layers=[1,1,1,1]",
        "data.image_hw=[48, 80]", "train.grad_clip=10", "model.nerf.enabled=false",
    ])
    assert cfg.train.lr == 3e-4 and cfg.train.epochs == 2
    assert cfg.model.transformer.num_layers == (1, 1, 1, 1)  # lists become tuples (hashable, frozen)
    assert cfg.data.image_hw == (48, 80)
    assert cfg.train.grad_clip == 10.0 and isinstance(cfg.train.grad_clip, float)  # int accepted for a float
    assert cfg.model.nerf.enabled is False
    # everything else is the synthetic preset, untouched
    base = load_config("synthetic")
    assert cfg.data.grid == base.data.grid and cfg.model.backbone == base.model.backbone
    # precedence: defaults <- preset <- file <- --set
    assert load_config("synthetic").train.lr == 1e-3


def test_config_file_over_preset_and_exponent_floats_in_yaml(tmp_path: Path) -> None:
    path = write_yaml(tmp_path, "train:\n  lr: 1e-4\n  warmup_ratio: 5E-1\n", "delta.yaml")
    cfg = load_config(config_file=path)
    assert cfg.train.lr == 1e-4 and cfg.train.warmup_ratio == 0.5
    cfg = load_config(config_file=path, overrides=["train.lr=2e-4"])
    assert cfg.train.lr == 2e-4


def test_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        Config().train.lr = 1.0  # type: ignore[misc]


# --------------------------------------------------------------------------------- docstrings
def _dataclass_fields_without_doc() -> list[str]:
    tree = ast.parse(Path(schema.__file__).read_text())
    missing = []
    for node in tree.body:
        if not isinstance(node, ast.ClassDef):
            continue
        if not any((isinstance(d, ast.Call) and getattr(d.func, "id", "") == "dataclass") or getattr(d, "id", "") == "dataclass"
                   for d in node.decorator_list):
            continue
        for i, stmt in enumerate(node.body):
            if not isinstance(stmt, ast.AnnAssign):
                continue
            nxt = node.body[i + 1] if i + 1 < len(node.body) else None
            ok = (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)
                  and nxt.value.value.strip())
            if not ok:
                missing.append(f"{node.name}.{stmt.target.id}")
    return missing


def test_schema_parse_finds_every_dataclass_field() -> None:
    """Guard for the docstring check itself: the AST walk sees exactly the dataclass fields."""
    tree = ast.parse(Path(schema.__file__).read_text())
    seen = {f"{n.name}.{s.target.id}" for n in tree.body if isinstance(n, ast.ClassDef)
            for s in n.body if isinstance(s, ast.AnnAssign)}
    want = {f"{cls.__name__}.{f.name}" for cls in vars(schema).values()
            if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == schema.__name__
            for f in dataclasses.fields(cls)}
    assert seen == want and len(want) > 80


def test_every_schema_field_has_a_docstring() -> None:
    missing = _dataclass_fields_without_doc()
    assert not missing, f"schema fields without a docstring under them: {', '.join(missing)}"


def test_a_stored_config_from_before_a_new_key_loads_with_the_old_behaviour(tmp_path: Path) -> None:
    """Keys added after configs were stored (loader.STORED_BEFORE, e.g. model.nerf.sphere_unet_stride, 1
    before the switch) are filled with their old value when a stored config lacks them, not with today's
    default; a stored config that has the key keeps it; user configs get the default."""
    from hybridocc.config import from_stored
    from hybridocc.config.loader import STORED_BEFORE, upgrade_stored

    assert STORED_BEFORE[("model", "nerf", "sphere_unet_stride")] == 1
    assert Config().model.nerf.sphere_unet_stride == 2
    old = to_dict(Config())
    del old["model"]["nerf"]["sphere_unet_stride"]
    assert from_stored(old).model.nerf.sphere_unet_stride == 1
    assert "sphere_unet_stride" not in old["model"]["nerf"]  # the input is not modified
    assert from_dict(old).model.nerf.sphere_unet_stride == 2
    kept = to_dict(Config())
    assert upgrade_stored(kept) == kept and from_stored(kept).model.nerf.sphere_unet_stride == 2
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(old))
    assert load_resolved(path).model.nerf.sphere_unet_stride == 1  # a run folder from before the switch


def _choices(cls, name: str) -> tuple:
    return next(f for f in dataclasses.fields(cls) if f.name == name).metadata["choices"]


def test_schema_choices_match_the_tables_the_modules_dispatch_on() -> None:
    """The schema does not import the model, so a name list it validates against is written twice: once in
    ``choices`` and once in the module that builds from it. Each pair must agree, or a value the config
    accepts fails (or a module's option cannot be reached) only at build time."""
    from hybridocc.model.backbone import backbone
    from hybridocc.model.nerf import SAMPLERS
    from hybridocc.model.nerf.branch import FIELDS, PROPOSAL_MODES
    from hybridocc.ops import sparse_conv

    pairs = {
        "model.backbone.stem": (_choices(schema.BackboneConfig, "stem"), tuple(backbone._STEMS)),
        "model.backbone.style": (_choices(schema.BackboneConfig, "style"), backbone._STYLES),
        "runtime.conv_backend": (_choices(schema.RuntimeConfig, "conv_backend"), sparse_conv.BACKENDS),
        "model.nerf.proposals": (_choices(schema.NerfConfig, "proposals"), tuple(PROPOSAL_MODES)),
        "model.nerf.field": (_choices(schema.NerfConfig, "field"), tuple(FIELDS)),
        "model.nerf.sampler": (_choices(schema.NerfConfig, "sampler"), tuple(SAMPLERS)),
    }
    assert {k: sorted(a) for k, (a, _) in pairs.items()} == {k: sorted(b) for k, (_, b) in pairs.items()}
