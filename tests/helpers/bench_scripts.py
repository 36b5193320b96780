"""Loading a script of benchmarks/ as a module in tests (it is not a package)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def load_benchmark(name: str) -> ModuleType:
    """benchmarks/<name>.py as module ``name`` (registered in sys.modules: its dataclasses resolve their
    annotations through it). The scripts' shared benchmarks/harness.py is registered first as ``harness``,
    the name a script imports it by (``python benchmarks/<name>.py`` imports from the script's folder first)."""
    if "harness" not in sys.modules:
        _load("harness")
    return _load(name)
