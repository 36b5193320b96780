"""Configuration: frozen dataclasses (schema), YAML presets holding deltas (over the defaults or over a base
preset), a strict loader."""

from hybridocc.config.loader import (
    ConfigError,
    apply_overrides,
    config_hash,
    dump_yaml,
    from_dict,
    from_stored,
    load_config,
    load_resolved,
    preset_base,
    preset_changes,
    presets,
    save_config,
    to_dict,
)
from hybridocc.config.schema import Config

__all__ = [
    "Config", "ConfigError", "apply_overrides", "config_hash", "dump_yaml", "from_dict", "from_stored", "load_config", "load_resolved",
    "preset_base", "preset_changes", "presets", "save_config", "to_dict",
]
