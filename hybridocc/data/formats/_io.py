"""Small file helpers shared by the format modules: uniform error messages; atomic writes come from
:mod:`hybridocc.fileio` (re-exported here for the format writers)."""

from __future__ import annotations

import os
from pathlib import Path

from hybridocc.fileio import atomic_write

__all__ = ["FormatError", "as_path", "atomic_write", "require_file"]


class FormatError(ValueError):
    """A file exists but its content does not match the expected on-disk format."""


def as_path(path: str | os.PathLike) -> Path:
    return Path(os.fspath(path))


def require_file(path: str | os.PathLike, what: str) -> Path:
    """Return ``path`` as a Path, raising FileNotFoundError naming the file and its role if absent."""
    p = as_path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    return p
