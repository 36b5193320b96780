"""Run logging: JSON lines (always; each record has kind, step, wall-clock time) + TensorBoard scalars (when
available), rank 0 only.

Both are written synchronously by the calling thread (the TensorBoard event file through tensorboard's
record format, not SummaryWriter's background thread), so a write that fails (disk full) raises one
:class:`~hybridocc.fileio.WriteError` naming the file, in the training loop, instead of a traceback from a
thread."""

from __future__ import annotations

import errno
import itertools
import json
import math
import os
import socket
import time
from pathlib import Path

from hybridocc.fileio import WriteError, dumps_json, write_failure, write_text

_EVENT_FILES = itertools.count()


def _write_error(path: Path, exc: OSError) -> WriteError:
    return WriteError(exc.errno or errno.EIO, write_failure(path, exc))


class TensorBoardFile:
    """TensorBoard scalars in one event file (``events.out.tfevents.<time>.<host>.<pid>.<n>``), each record
    appended and flushed by the caller; errors are :class:`WriteError` naming the file."""

    def __init__(self, folder: Path):
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.compat.proto.summary_pb2 import Summary
        from tensorboard.summary.writer.record_writer import RecordWriter

        self._event, self._summary, self._record_writer = Event, Summary, RecordWriter
        self.path = folder / (f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}."
                              f"{next(_EVENT_FILES)}")
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise _write_error(folder, exc) from None
        self._append(Event(wall_time=time.time(), file_version="brain.Event:2"))

    def add_scalars(self, scalars: dict[str, float], step: int) -> None:
        """One event holding every ``tag: value`` of ``scalars`` at ``step``."""
        if not scalars:
            return
        values = [self._summary.Value(tag=tag, simple_value=value) for tag, value in scalars.items()]
        self._append(self._event(wall_time=time.time(), step=step, summary=self._summary(value=values)))

    def _append(self, event) -> None:
        try:
            with open(self.path, "ab") as fh:
                self._record_writer(fh).write(event.SerializeToString())
                fh.flush()
        except OSError as exc:
            raise _write_error(self.path, exc) from None


class RunLogger:
    def __init__(self, run_dir: str | os.PathLike, enabled: bool = True, tensorboard: bool = True):
        self.enabled = enabled
        self.path = Path(run_dir) / "log.jsonl"
        self.writer: TensorBoardFile | None = None
        if enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if tensorboard:
                try:
                    self.writer = TensorBoardFile(Path(run_dir) / "tb")
                except ImportError:  # tensorboard missing: JSONL still works
                    self.writer = None

    def log(self, kind: str, step: int, **values) -> None:
        if not self.enabled:
            return
        clean = {k: (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v) for k, v in values.items()}
        record = {"kind": kind, "step": step, "time": round(time.time(), 3), **clean}
        try:
            with open(self.path, "a") as fh:
                fh.write(dumps_json(record, indent=None) + "\n")  # strict JSON: null for a non-finite value
                fh.flush()
        except OSError as exc:
            raise _write_error(self.path, exc) from None
        if self.writer is not None:
            self.writer.add_scalars({f"{kind}/{k}": v for k, v in clean.items()
                                     if isinstance(v, float) and math.isfinite(v)}, step)

    def truncate_after(self, step: int, drop_at_step: tuple[str, ...] = ()) -> None:
        """On resume: drop records written after the checkpoint's step (they will be written again), and
        records of the kinds ``drop_at_step`` at that step (work done after the checkpoint was written)."""
        if not self.enabled or not self.path.is_file():
            return
        keep = []
        with open(self.path) as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by a kill
                at = rec.get("step", 0)
                if at < step or (at == step and rec.get("kind") not in drop_at_step):
                    keep.append(line if line.endswith("\n") else line + "\n")
        write_text(self.path, "".join(keep))

    def close(self) -> None:
        """Nothing stays open between records."""


def read_log(path: str | os.PathLike) -> list[dict]:
    out = []
    p = Path(path)
    if not p.is_file():
        return out
    with open(p) as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out
