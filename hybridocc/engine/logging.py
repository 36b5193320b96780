"""Run logging: JSON lines (always; each record has kind, step, wall-clock time) + TensorBoard scalars (when
available), rank 0 only."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

from hybridocc.fileio import dumps_json, write_text


class RunLogger:
    def __init__(self, run_dir: str | os.PathLike, enabled: bool = True, tensorboard: bool = True):
        self.enabled = enabled
        self.path = Path(run_dir) / "log.jsonl"
        self.writer = None
        if enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if tensorboard:
                try:
                    from torch.utils.tensorboard import SummaryWriter

                    self.writer = SummaryWriter(str(Path(run_dir) / "tb"))
                except Exception:  # tensorboard missing or broken: JSONL still works
                    self.writer = None

    def log(self, kind: str, step: int, **values) -> None:
        if not self.enabled:
            return
        clean = {k: (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v) for k, v in values.items()}
        record = {"kind": kind, "step": step, "time": round(time.time(), 3), **clean}
        with open(self.path, "a") as fh:
            fh.write(dumps_json(record, indent=None) + "\n")  # strict JSON: null for a non-finite value
            fh.flush()
        if self.writer is not None:
            for k, v in clean.items():
                if isinstance(v, float) and math.isfinite(v):
                    self.writer.add_scalar(f"{kind}/{k}", v, step)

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
        if self.writer is not None:
            self.writer.close()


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
