"""Small file helpers shared by the format modules: atomic writes and uniform error messages."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO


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


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Write a file atomically: ``write(fh)`` fills a temp file in the same folder, then os.replace.

    The parent folder is created if needed. On any error the temp file is removed and the target is
    left untouched.
    """
    target = as_path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return target
