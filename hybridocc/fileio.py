"""Atomic file writes for the whole package, and strict JSON.

Every file hybridocc writes (checkpoints, configs, predictions, figures, reports, JSON summaries) goes through
:func:`atomic_open`: the content is written to a hidden temp file in the target folder (``.<name>.<rand>.tmp``),
flushed and fsync'ed, then renamed over the target, so a reader never sees a half-written file and a failure
(an exception, Ctrl-C, SIGTERM turned into an exception) leaves the target untouched and no temp file behind.
The temp file is created with mode 0666 & ~umask, so outputs get the user's usual permissions (not mkstemp's
0600). A write that fails for lack of space raises :class:`WriteError` naming the target. A symbolic link
is written through (the file it points to is replaced, the link stays); a special file (``/dev/stdout``,
a FIFO, a character device) is written directly, since it cannot be replaced.

This module imports only the standard library: anything in the package may use it.
"""

from __future__ import annotations

import errno
import json
import math
import os
import secrets
import shutil
import stat
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

TEMP_SUFFIX = ".tmp"


class WriteError(OSError):
    """A file could not be written (disk full, read-only file system, a folder in the way); names the file."""

    def __str__(self) -> str:
        return str(self.strerror)


def _temp_beside(target: Path) -> tuple[int, Path]:
    """Create ``.<name>.<random>.tmp`` next to ``target`` (O_EXCL, mode 0666 & ~umask) -> (fd, path)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}{TEMP_SUFFIX}")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temp file name", str(target))


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some file systems do not open folders
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_failure(path: str | os.PathLike, exc: BaseException) -> str:
    """One line saying why writing ``path`` failed (names the file; says when the disk is full)."""
    path = Path(path)
    code = getattr(exc, "errno", None)
    if code == errno.ENOSPC or code == errno.EDQUOT:
        why = "no space left on the device"
    elif code == errno.EROFS:
        why = "the file system is read-only"
    elif code in (errno.EACCES, errno.EPERM):
        why = "permission denied"
    elif code == errno.ENOTDIR:
        why = "a parent of it is a file, not a folder"
    elif code == errno.EISDIR:
        why = "it is a folder"
    elif isinstance(exc, OSError) and exc.strerror:
        why = exc.strerror
    else:
        lines = str(exc).strip().splitlines()
        why = lines[0][:200] if lines else type(exc).__name__
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        if free is not None and free < 64 * 2**20:
            why = f"no space left on the device? ({free / 2**20:.1f} MiB free; {why})"
    return f"{path}: cannot write the file: {why}"


def is_special(path: Path) -> bool:
    """True if ``path`` (links followed) exists and is neither a regular file nor a folder: a character
    device (``/dev/null``, a terminal), a FIFO, a socket; ``/dev/stdout`` is one of these."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def resolve_link(path: Path) -> Path:
    """The file a symbolic link ``path`` points to (through a chain of links; a dangling link names the
    file it would point to), else ``path`` itself."""
    try:
        if path.is_symlink():
            return Path(os.path.realpath(path))
    except OSError:
        pass
    return path


@contextmanager
def _open_special(target: Path, mode: str) -> Iterator[IO]:
    """Write straight into a special file (no temp file, no rename: a device or FIFO cannot be replaced)."""
    try:
        fh = open(target, mode, **({"encoding": "utf-8"} if mode == "w" else {}))
    except OSError as exc:
        raise WriteError(getattr(exc, "errno", None) or errno.EIO, write_failure(target, exc)) from None
    try:
        with fh:
            yield fh
            fh.flush()
    except OSError as exc:
        if isinstance(exc, WriteError):
            raise
        raise WriteError(exc.errno or errno.EIO, write_failure(target, exc)) from None


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", fsync: bool = True) -> Iterator[IO]:
    """``with atomic_open(p, "w") as fh: ...`` -> ``p`` appears complete when the block ends, or not at all.

    ``mode`` is "wb" or "w" (text, UTF-8). The parent folder is created if needed. Any exception inside the
    block (or while renaming) removes the temp file and propagates; OSErrors become :class:`WriteError`
    naming ``path``.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open: mode must be 'wb' or 'w', got {mode!r}")
    target = Path(os.fspath(path))
    if is_special(target):
        with _open_special(target, mode) as fh:
            yield fh
        return
    target = resolve_link(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _temp_beside(target)
    except OSError as exc:
        raise WriteError(getattr(exc, "errno", None) or errno.EIO, write_failure(target, exc)) from None
    try:
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise WriteError(exc.errno or errno.EIO, write_failure(target, exc)) from None
        raise
    if fsync:
        _fsync_dir(target.parent)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any], fsync: bool = True) -> Path:
    """``write(fh)`` fills a binary temp file beside ``path``, which then replaces ``path``. Returns the path."""
    with atomic_open(path, "wb", fsync=fsync) as fh:
        write(fh)
    return Path(os.fspath(path))


def write_bytes(path: str | os.PathLike, data: bytes, fsync: bool = True) -> Path:
    return atomic_write(path, lambda fh: fh.write(data), fsync=fsync)


def write_text(path: str | os.PathLike, text: str, fsync: bool = True) -> Path:
    with atomic_open(path, "w", fsync=fsync) as fh:
        fh.write(text)
    return Path(os.fspath(path))


def strict_json(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (JSON null), tuples as lists, numpy / torch
    scalars as Python numbers and other unknown leaves (paths, ...) as strings: ``json.dumps(...,
    allow_nan=False)`` of the result never fails and never writes the non-JSON ``NaN`` / ``Infinity``."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [strict_json(v) for v in obj]
    item = getattr(obj, "item", None)  # numpy / torch scalars (0-d)
    if callable(item) and getattr(obj, "ndim", 1) == 0:
        return strict_json(item())
    tolist = getattr(obj, "tolist", None)  # numpy arrays / tensors
    if callable(tolist):
        return strict_json(tolist())
    return str(obj)


def dumps_json(payload: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``payload`` (see :func:`strict_json`)."""
    return json.dumps(strict_json(payload), indent=indent, allow_nan=False)


def write_json(path: str | os.PathLike, payload: Any, fsync: bool = True) -> Path:
    """Write ``payload`` as strict JSON (null for NaN / inf), atomically."""
    return write_text(path, dumps_json(payload) + "\n", fsync=fsync)


def weights_only_reason(text: str) -> str:
    """The reason torch's tensors-only unpickler (``torch.load(weights_only=True)``) gives in its error message
    ``text`` (the line after "WeightsUnpickler error:"), without torch's advice to load the file unrestricted."""
    lines = [ln.strip() for ln in text.splitlines()]
    for i, line in enumerate(lines):
        if "WeightsUnpickler error:" in line:
            rest = line.split("WeightsUnpickler error:", 1)[1].strip()
            following = [ln for ln in lines[i + 1:] if ln]
            reason = rest or (following[0] if following else "")
            if reason:
                return reason[:160]
    return "not a tensors-and-plain-values pickle"
