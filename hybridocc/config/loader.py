"""Strict config loading: YAML deltas over the dataclass defaults, ``--set a.b=c`` overrides.

Every error is one line naming the key, the source (file or ``--set``) and what was expected.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import types
import typing
from pathlib import Path
from typing import Any, Union

import yaml

from hybridocc.config.schema import Config
from hybridocc.fileio import write_text
from hybridocc.limits import CONFIG_MAX_BYTES, CONFIG_MAX_DEPTH, CONFIG_MAX_ITEMS, short_repr, structure_problem

PRESET_DIR = Path(__file__).resolve().parent / "presets"


class ConfigError(ValueError):
    """A config value or key is wrong; the message names the key and where it came from."""


class _YamlLoader(yaml.SafeLoader):
    """SafeLoader that also reads exponent floats without a dot (``1e-4``, ``5E3``) as numbers.

    PyYAML implements YAML 1.1, whose float pattern needs a '.', so ``lr: 1e-4`` would be the string
    '1e-4' and be rejected as "wrong type" (YAML 1.2 and every other tool read it as 0.0001).

    A key given twice in one mapping is refused, naming the key and both lines (YAML would keep the last
    one silently: a second ``train:`` section would replace the first).
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        first: dict = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                seen = first.get(key)
            except TypeError:  # an unhashable key: the base constructor says so
                continue
            line = key_node.start_mark.line + 1
            if seen is not None:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {short_repr(key, 60)} at line {line}, first given at line {seen}",
                    key_node.start_mark)
            first[key] = line
        return super().construct_mapping(node, deep=deep)


_YamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


BASE_KEY = "base"
"""Top-level key of a preset YAML naming the preset it is a delta over (without one: the schema defaults)."""


# ---------------------------------------------------------------------------------- type checking
def _check_bounds(value, meta, key: str, source: str) -> None:
    items = value if isinstance(value, (tuple, list)) else [value]
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if meta.get("ge") is not None and v < meta["ge"]:
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} is out of range: expected >= {meta['ge']}")
        if meta.get("gt") is not None and v <= meta["gt"]:
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} is out of range: expected > {meta['gt']}")
        if meta.get("le") is not None and v > meta["le"]:
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} is out of range: expected <= {meta['le']}")
    if meta.get("choices") is not None and value not in meta["choices"]:
        raise ConfigError(f"{source}: '{key}' = {short_repr(value)} is not one of {list(meta['choices'])}")
    if meta.get("length") is not None and isinstance(value, tuple) and len(value) != meta["length"]:
        raise ConfigError(f"{source}: '{key}' needs {meta['length']} values, got {len(value)}")


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp, key: str, source: str):
    """Check ``value`` against the annotation ``tp``; return it in canonical form (tuples for sequences)."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, source)
            except ConfigError as exc:
                errors.append(str(exc))
        if len(errors) == 1:  # Optional[X]: X's own message says what was wrong (length, element type, ...)
            raise ConfigError(errors[0] + (" (or null)" if type(None) in args else ""))
        names = " or ".join("null" if a is type(None) else _type_name(a) for a in args)
        raise ConfigError(f"{source}: '{key}' = {short_repr(value)} has the wrong type: expected {names}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} has the wrong type: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{source}: '{key}' needs {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]", source) for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} has the wrong type: expected true/false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} has the wrong type: expected an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} has the wrong type: expected a number")
        if not math.isfinite(value):  # NaN would slip through every range check (all comparisons False)
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} is out of range: expected a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' = {short_repr(value)} has the wrong type: expected a string")
        return value
    raise ConfigError(f"{source}: '{key}': unsupported annotation {tp}")


def _merge(obj, delta: dict, prefix: str, source: str):
    """Return a copy of dataclass ``obj`` with ``delta`` (a nested dict) applied, strictly."""
    if not isinstance(delta, dict):
        raise ConfigError(f"{source}: '{prefix or '<root>'}' must be a mapping, got {type(delta).__name__}")
    hints = typing.get_type_hints(type(obj))
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for name, value in delta.items():
        shown = name if isinstance(name, str) and len(name) <= 60 else short_repr(name, 60)
        key = f"{prefix}.{shown}" if prefix else shown
        if name not in fields:
            replaced = replacement(key)
            if replaced:
                raise ConfigError(f"{source}: '{key}' {replaced}")
            near = ", ".join(sorted(fields))
            raise ConfigError(f"{source}: unknown key '{key}' (known here: {near})")
        current = getattr(obj, name)
        if dataclasses.is_dataclass(current):
            changes[name] = _merge(current, value, key, source)
            continue
        coerced = _coerce(value, hints[name], key, source)
        _check_bounds(coerced, fields[name].metadata, key, source)
        changes[name] = coerced
    return dataclasses.replace(obj, **changes)


# ------------------------------------------------------------------------------------ public API
def _check_structure(data: Any, source: str) -> None:
    """Refuse a config that nests deeper or holds more values than any config does (YAML anchors and
    pickle references can make a tiny file expand to billions of values)."""
    problem = structure_problem(data, CONFIG_MAX_DEPTH, max_items=CONFIG_MAX_ITEMS)
    if problem:
        raise ConfigError(f"{source}: refused: the config {problem} (a config holds a few hundred values)")


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    size = path.stat().st_size
    if size > CONFIG_MAX_BYTES:
        raise ConfigError(f"{path}: {size} bytes is too large for a config file (at most {CONFIG_MAX_BYTES})")
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.load(fh, Loader=_YamlLoader)
    except yaml.YAMLError as exc:
        lines = str(exc).splitlines()
        first = lines[0] if lines else type(exc).__name__
        raise ConfigError(f"{path}: not valid YAML ({first if len(first) <= 160 else first[:157] + '...'})") from None
    except RecursionError:
        raise ConfigError(f"{path}: refused: the config nests deeper than {CONFIG_MAX_DEPTH} levels") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    if data is None:
        return {}
    _check_structure(data, str(path))
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections, got {type(data).__name__}")
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b.c=value"`` -> (["a", "b", "c"], YAML-parsed value)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. train.lr=1e-4")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: malformed key")
    try:
        value = yaml.load(raw, Loader=_YamlLoader) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    # YAML reads 1e-4 as a string; accept numeric strings for numbers.
    if isinstance(value, str):
        try:
            value = float(value) if any(c in value for c in ".eE") else int(value)
        except ValueError:
            pass
    return key.split("."), value


def _check_preset_name(preset: str) -> None:
    if preset not in presets():  # a name, never a path: files go through --config
        if re.fullmatch(r"[A-Za-z0-9_-]+", preset):
            raise ConfigError(f"unknown preset '{preset}' (available: {', '.join(presets())})")
        raise ConfigError(f"--preset {preset!r} is not a preset name (available: {', '.join(presets())}); "
                          "give a YAML file with --config FILE")


def _preset_layers(name: str, below: tuple[str, ...] = ()) -> list[tuple[Path, dict]]:
    """(path, delta) of preset ``name`` and of the presets under it, the lowest base first; the
    :data:`BASE_KEY` entries are taken out of the deltas."""
    path = PRESET_DIR / f"{name}.yaml"
    data = dict(_read_yaml(path))
    if BASE_KEY not in data:
        return [(path, data)]
    base = data.pop(BASE_KEY)
    if not isinstance(base, str) or base not in presets():
        raise ConfigError(f"{path}: '{BASE_KEY}' = {short_repr(base)} is not a preset name (available: "
                          f"{', '.join(presets())})")
    if base == name or base in below:
        raise ConfigError(f"{path}: '{BASE_KEY}' = {base!r} makes the presets a cycle "
                          f"({' -> '.join((*below, name, base))})")
    return [*_preset_layers(base, (*below, name)), (path, data)]


def preset_base(name: str) -> str | None:
    """The preset that preset ``name`` is a delta over (its YAML's :data:`BASE_KEY`), or None (the schema
    defaults)."""
    _check_preset_name(name)
    layers = _preset_layers(name)
    return layers[-2][0].stem if len(layers) > 1 else None


def _leaves(node: dict, prefix: tuple[str, ...] = ()):
    for key, value in node.items():
        if isinstance(value, dict):
            yield from _leaves(value, (*prefix, key))
        else:
            yield (*prefix, key)


def preset_changes(name: str) -> list[tuple[str, Any]]:
    """What preset ``name``'s own YAML sets over its base (:func:`preset_base`, or the schema defaults):
    ("section.key", resolved value) for every value it holds, in the file's order."""
    cfg = load_config(name)
    out = []
    for parts in _leaves(_preset_layers(name)[-1][1]):
        value = cfg
        for part in parts:
            value = getattr(value, part)
        out.append((".".join(parts), value))
    return out


def _nest(parts: list[str], value) -> dict:
    out: dict = value
    for part in reversed(parts):
        out = {part: out}
    return out


def load_config(
    preset: str | None = None, config_file: str | os.PathLike | None = None, overrides: list[str] | tuple = ()
) -> Config:
    """Defaults <- preset YAML (over its :data:`BASE_KEY` preset's) <- config file YAML <- ``--set`` overrides,
    each checked strictly."""
    cfg = Config()
    if preset is not None:
        _check_preset_name(preset)
        for path, delta in _preset_layers(preset):  # its base presets first
            cfg = _merge(cfg, delta, "", str(path))
    if config_file is not None:
        path = Path(config_file)
        cfg = _merge(cfg, migrate_keys(_read_yaml(path), str(path)), "", str(path))
    if not overrides:
        check_consistent(cfg, str(config_file) if config_file is not None else f"preset {preset}")
    return apply_overrides(cfg, overrides)


def apply_overrides(cfg: Config, overrides: list[str] | tuple = ()) -> Config:
    """``--set KEY=VALUE`` overrides on top of an existing config, checked strictly."""
    for text in overrides:
        parts, value = parse_override(text)
        cfg = _merge(cfg, _nest(parts, value), "", f"--set {text}")
    if overrides:
        check_consistent(cfg, "the config with " + " ".join(f"--set {t}" for t in overrides))
    return cfg


def check_consistent(cfg: Config, source: str) -> None:
    """Rules between keys that no single key's check sees: the grid's lower corner below its upper one on
    every axis."""
    lo, hi = cfg.data.grid.lo, cfg.data.grid.hi
    bad = [axis for axis, a, b in zip("xyz", lo, hi) if not a < b]
    if bad:
        raise ConfigError(f"{source}: 'data.grid.lo' = {list(lo)} must be below 'data.grid.hi' = {list(hi)} on "
                          f"every axis (not on {', '.join(bad)})")


def to_dict(cfg) -> dict:
    """Plain nested dict (tuples become lists) — the resolved, serialisable config."""
    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(cfg)


def from_dict(data: dict, source: str = "<dict>") -> Config:
    """Inverse of :func:`to_dict` (strict)."""
    _check_structure(data, source)
    cfg = _merge(Config(), data, "", source)
    check_consistent(cfg, source)
    return cfg


# Keys added to the schema after configs were stored, with the value the code had before them: a stored
# (resolved) config without the key was trained with that value, not with today's default.
STORED_BEFORE: dict[tuple[str, ...], object] = {
    ("model", "nerf", "sphere_unet_stride"): 1,
    ("model", "nerf", "levels"): [2, 3, 4],
    ("model", "nerf", "bce_target"): "any",
    ("model", "nerf", "field_init"): "kaiming",
    ("model", "nerf", "depth_outside"): "keep",
    ("model", "nerf", "proposal_precision"): 0.0,
    ("model", "nerf", "proposal_threshold"): 0.0,
    ("model", "nerf", "grad_warmup"): 0,
    ("model", "nerf", "oracle"): "none",
    ("model", "nerf", "encoder_grad"): True,
    ("model", "nerf", "train_proposals"): True,
    ("model", "nerf", "query_prior"): False,
    ("loss", "free_space_weight"): 0.0,
    ("loss", "surface_weight"): 0.0,
}


MOVED: dict[tuple[str, ...], tuple[str, ...]] = {
    ("model", "backbone", "infer_chunk_mpix"): ("runtime", "infer_chunk_mpix"),
    ("model", "backbone", "channels_last"): ("runtime", "channels_last"),
    ("model", "backbone", "checkpoint"): ("runtime", "checkpoint_backbone"),
    ("model", "transformer", "conv_backend"): ("runtime", "conv_backend"),
    ("model", "transformer", "query_chunk"): ("runtime", "query_chunk"),
    ("model", "transformer", "checkpoint"): ("runtime", "checkpoint_transformer"),
    ("model", "nerf", "proposal_chunk"): ("runtime", "proposal_chunk"),
}
"""Keys that stored configs written before the ``runtime`` section hold -> the key of the same setting now
(:func:`migrate_keys` moves the value; ``--set`` with such a key is refused naming the new one)."""

PROPOSAL_SWITCHES: tuple[str, ...] = ("candidates", "candidate_threshold", "candidate_dilation", "skip_explicit",
                                      "proposal_views")
"""``model.nerf`` keys that stored configs written before ``model.nerf.proposals`` hold instead of it."""

STORED_PROPOSALS: dict[str, dict[str, object]] = {
    "paper": {"candidates": "all", "skip_explicit": False, "proposal_views": "all"},
    "fast": {"candidates": "coarse", "candidate_threshold": 0.1, "candidate_dilation": 0, "skip_explicit": True,
             "proposal_views": "image_first"},
}
"""Each ``model.nerf.proposals`` mode in the :data:`PROPOSAL_SWITCHES` (paper reads no threshold or dilation):
the values of ``hybridocc.model.nerf.branch.PROPOSAL_MODES``. fast's are also what a config that lacks a switch
had: the schema's defaults of those keys."""


def _modes_text() -> str:
    return "; ".join(f"{name} = " + " ".join(f"{k}={_yaml_scalar(v)}" for k, v in want.items())
                     for name, want in STORED_PROPOSALS.items())


def _yaml_scalar(value) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def replacement(key: str) -> str:
    """What replaced the dotted config ``key`` ('' if nothing did): 'was replaced by ...' for the keys of
    :data:`MOVED` and the :data:`PROPOSAL_SWITCHES`."""
    parts = tuple(key.split("."))
    if parts in MOVED:
        return f"was replaced by '{'.'.join(MOVED[parts])}' (the same setting)"
    if parts[:2] == ("model", "nerf") and len(parts) == 3 and parts[2] in PROPOSAL_SWITCHES:
        return (f"was replaced by 'model.nerf.proposals' (paper | fast): {_modes_text()} (paper: the paper's "
                "evaluation at every voxel in every camera; fast: the default)")
    return ""


def _same(a, b) -> bool:
    return isinstance(a, bool) == isinstance(b, bool) and type(a) in (bool, int, float, str) and a == b


def stored_proposals(switches: dict, source: str) -> str:
    """The ``model.nerf.proposals`` mode that a stored config's :data:`PROPOSAL_SWITCHES` (a dict of those it
    holds) describe: each one it lacks taken as fast's, then the mode whose every value they equal. Refused,
    naming the keys and the modes, when they equal neither."""
    full = {k: switches.get(k, STORED_PROPOSALS["fast"][k]) for k in PROPOSAL_SWITCHES}
    for name, want in STORED_PROPOSALS.items():
        if all(_same(full[k], v) for k, v in want.items()):
            return name
    given = ", ".join(f"model.nerf.{k}={_yaml_scalar(v)}" for k, v in full.items())
    raise ConfigError(f"{source}: {given} match neither model.nerf.proposals mode ({_modes_text()}); these keys were "
                      "replaced by model.nerf.proposals: set it to paper or fast in place of them")


def _pop_path(data: dict, path: tuple[str, ...]):
    """Remove and return ``data[path]`` (nested dicts); (False, None) where a section on the way is absent."""
    node = data
    for key in path[:-1]:
        node = node.get(key) if isinstance(node, dict) else None
    if not isinstance(node, dict) or path[-1] not in node:
        return False, None
    return True, node.pop(path[-1])


def migrate_keys(data: dict, source: str = "<dict>") -> dict:
    """A config (a YAML file's or a stored one's mapping) with the keys of :data:`MOVED` under their new
    names and the :data:`PROPOSAL_SWITCHES` as ``model.nerf.proposals`` (:func:`stored_proposals`); a copy,
    every other key untouched. A key given both ways with different values is refused."""
    import copy

    if not isinstance(data, dict):
        return data
    out = copy.deepcopy(data)
    for old, new in MOVED.items():
        found, value = _pop_path(out, old)
        if not found:
            continue
        node = out
        for key in new[:-1]:
            node = node.setdefault(key, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: '{key}' must be a mapping, got {type(node).__name__}")
        if new[-1] in node and not _same(node[new[-1]], value):
            raise ConfigError(f"{source}: '{'.'.join(old)}' = {short_repr(value)} and '{'.'.join(new)}' = "
                              f"{short_repr(node[new[-1]])} disagree (the same setting; keep '{'.'.join(new)}')")
        node[new[-1]] = value
    nerf = out.get("model", {}).get("nerf") if isinstance(out.get("model"), dict) else None
    if isinstance(nerf, dict) and any(k in nerf for k in PROPOSAL_SWITCHES):
        switches = {k: nerf.pop(k) for k in PROPOSAL_SWITCHES if k in nerf}
        mode = stored_proposals(switches, source)
        if "proposals" in nerf and nerf["proposals"] != mode:
            raise ConfigError(f"{source}: 'model.nerf.proposals' = {short_repr(nerf['proposals'])} disagrees with "
                              f"its {', '.join(f'model.nerf.{k}' for k in switches)} ({mode}); keep only proposals")
        nerf["proposals"] = mode
    return out


def upgrade_stored(data: dict, source: str = "<dict>") -> dict:
    """A stored resolved config (checkpoint or run folder config.yaml) -> the same with its keys under the
    names the schema has (:func:`migrate_keys`) and every key of :data:`STORED_BEFORE` it lacks filled with
    its old value (a copy; other keys untouched)."""
    out = migrate_keys(data, source)
    for path, old in STORED_BEFORE.items():
        node = out
        for key in path[:-1]:
            if not isinstance(node, dict) or not isinstance(node.get(key), dict):
                break
            node = node[key]
        else:
            node.setdefault(path[-1], old)
    return out


def from_stored(data: dict, source: str = "<dict>") -> Config:
    """A config stored by an earlier run (see :func:`upgrade_stored`), strict otherwise."""
    _check_structure(data, source)
    return from_dict(upgrade_stored(data, source), source)


def dump_yaml(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    """Write the resolved config as YAML, atomically."""
    write_text(path, dump_yaml(cfg))


def load_resolved(path: str | os.PathLike) -> Config:
    """Load a resolved config written by :func:`save_config` (every key present, or filled by
    :func:`upgrade_stored` when it was written before the key existed)."""
    return from_stored(_read_yaml(Path(path)), str(path))


def config_hash(cfg: Config) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(to_dict(cfg), sort_keys=True).encode()).hexdigest()[:16]
