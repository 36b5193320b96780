"""Restricted unpickling for info files (.pkl) of unknown origin.

``pickle.load`` runs arbitrary code; info pkls only need builtin containers and numpy arrays/scalars,
so ``SafeUnpickler.find_class`` allows exactly:
- safe builtins (containers, numbers, strings, bytes, slice/range, bool/None helpers) — never
  ``eval``/``exec``/``getattr``/``__import__``/``open``/``object``/``type``;
- ``_codecs.encode`` (how protocol-2 pickles written by Python 3 store ``bytes``);
- numpy's reconstruction entry points: ``numpy.ndarray``, ``numpy.dtype``, ``numpy.dtypes.<X>DType``,
  ``numpy[._]core.multiarray._reconstruct`` / ``scalar`` and ``numpy[._]core.numeric._frombuffer``
  (protocol 5). ``numpy.core.*`` names (numpy 1.x pickles) are resolved through ``numpy._core`` on
  numpy 2 so no deprecation warning is triggered.
Anything else raises ``UnsafePickleError`` naming the file and the refused ``module.name``.
"""

from __future__ import annotations

import builtins
import importlib
import io
import os
import pickle
from typing import Any

import numpy as np

from hybridocc.data.formats._io import FormatError, require_file
from hybridocc.limits import DATA_MAX_DEPTH, DATA_SHARED_RATIO, DATA_SHARED_SLACK, structure_problem

SAFE_BUILTINS = frozenset(
    {
        "dict", "list", "tuple", "set", "frozenset", "bytearray", "bytes", "str", "int", "float",
        "complex", "bool", "slice", "range", "NoneType", "Ellipsis", "NotImplemented",
    }
)
_NUMPY_RECONSTRUCT = frozenset(
    {
        ("multiarray", "_reconstruct"),
        ("multiarray", "scalar"),
        ("numeric", "_frombuffer"),
    }
)
_HAS_NUMPY_CORE_PRIVATE = hasattr(np, "_core")


class UnsafePickleError(pickle.UnpicklingError, FormatError):
    """The pickle asked for a global that is not on the allow-list."""


def _is_allowed(module: str, name: str) -> bool:
    if module in ("builtins", "__builtin__"):
        return name in SAFE_BUILTINS
    if module == "_codecs":
        return name == "encode"
    if module == "numpy":
        return name in ("ndarray", "dtype")
    if module == "numpy.dtypes":
        return name.endswith("DType")
    for prefix in ("numpy.core.", "numpy._core."):
        if module.startswith(prefix):
            return (module[len(prefix):], name) in _NUMPY_RECONSTRUCT
    return False


class SafeUnpickler(pickle.Unpickler):
    """pickle.Unpickler that resolves only allow-listed globals (see module docstring)."""

    def __init__(self, file: io.BufferedIOBase, source: str = "<pickle>") -> None:
        super().__init__(file, fix_imports=True, encoding="latin1")
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        if not _is_allowed(module, name):
            raise UnsafePickleError(
                f"{self.source}: refusing to unpickle '{module}.{name}' (only builtin containers and numpy "
                "arrays/scalars are allowed in info files)"
            )
        if module in ("builtins", "__builtin__"):
            if name == "NoneType":
                return type(None)
            return getattr(builtins, name)
        if module.startswith("numpy.core.") and _HAS_NUMPY_CORE_PRIVATE:
            module = "numpy._core." + module[len("numpy.core."):]
        return getattr(importlib.import_module(module), name)


def safe_loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle bytes with the allow-list; ``source`` names the data in errors."""
    return _load(io.BytesIO(data), source)


def _load(fh: io.BufferedIOBase, source: str) -> Any:
    try:
        obj = SafeUnpickler(fh, source).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError, IndexError,
            MemoryError, RecursionError) as err:
        raise FormatError(f"{source}: not a readable pickle ({type(err).__name__}: {first_line(err)})") from None
    problem = structure_problem(obj, DATA_MAX_DEPTH, shared_ratio=DATA_SHARED_RATIO, shared_slack=DATA_SHARED_SLACK)
    if problem:
        raise FormatError(f"{source}: refused: the pickle {problem}; an infos pkl holds plain nested records")
    return obj


def first_line(err: BaseException, limit: int = 160) -> str:
    """The first line of ``str(err)``, at most ``limit`` characters."""
    lines = str(err).strip().splitlines()
    text = lines[0] if lines else type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def safe_load_pickle(path: str | os.PathLike) -> Any:
    """Load a pickle file allowing only builtins and numpy arrays/scalars (FileNotFoundError if absent)."""
    p = require_file(path, "pickle file")
    if p.stat().st_size == 0:
        raise FormatError(f"{p}: empty file (0 bytes), expected a pickle")
    with open(p, "rb") as fh:
        return _load(fh, str(p))
