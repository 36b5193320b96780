"""Checkpoints: atomic writes (temp + fsync + rename), keep-last-k, safe loading (weights_only=True)."""

from __future__ import annotations

import os
import random
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from hybridocc.fileio import atomic_open, weights_only_reason, write_failure
from hybridocc.limits import DATA_MAX_DEPTH, DATA_SHARED_RATIO, DATA_SHARED_SLACK, structure_problem

CKPT_RE = re.compile(r"^step_(\d{8})\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated or not a hybridocc checkpoint."""


def rng_state() -> dict:
    """Python, numpy, torch CPU and (when CUDA is in use) the current CUDA device's RNG states, in a form
    torch.load(weights_only=True) accepts. Each DDP rank saves its own (one device per rank)."""
    py = random.getstate()
    np_state = np.random.get_state()
    state = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]), int(np_state[3]),
                  float(np_state[4])],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict) -> None:
    """Inverse of :func:`rng_state` (the CUDA state goes to the current device when CUDA is available)."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n[0], n[1].cpu().numpy().astype(np.uint32), n[2], n[3], n[4]))
    torch.set_rng_state(state["torch"].cpu())  # a checkpoint loaded with map_location=cuda moved it
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state(cuda.cpu())


def first_line(exc: BaseException, limit: int = 200) -> str:
    """The first non-empty line of ``str(exc)`` (or the exception's type name), at most ``limit`` characters."""
    for line in str(exc).splitlines():
        if line.strip():
            return line.strip()[:limit]
    return type(exc).__name__


def save_atomic(obj: dict, path: str | os.PathLike) -> None:
    """torch.save to a temp file in the same folder, fsync, then rename over ``path`` (:mod:`hybridocc.fileio`).

    A failed write (disk full: torch says only ``[enforce fail at inline_container.cc]``) raises
    :class:`CheckpointError` naming ``path``; no temp file is left and an older ``path`` is untouched.
    """
    try:
        with atomic_open(path, "wb") as fh:
            torch.save(obj, fh)
    except (OSError, RuntimeError) as exc:
        why = write_failure(path, exc).replace("cannot write the file", "cannot write the checkpoint")
        raise CheckpointError(why) from None


_GLOBAL_RE = re.compile(r"GLOBAL ([\w.]+)")


def _unreadable(path: Path, exc: Exception) -> str:
    """Why torch.load refused ``path``, in one line."""
    text = str(exc)
    refused = _GLOBAL_RE.search(text)
    if refused:
        return (f"{path}: refused to load the checkpoint: it asks to run the Python global '{refused.group(1)}' "
                "(a hybridocc checkpoint holds only tensors and plain values; the file may be malicious)")
    if "Weights only load failed" in text or "WeightsUnpickler" in text:
        detail = weights_only_reason(text)
        return (f"{path}: refused to load the checkpoint: the tensors-only loader rejected it ({detail}); a "
                "hybridocc checkpoint holds only tensors and plain values (the file may be malicious, or a "
                "pickle that is not a checkpoint)")
    return (f"{path}: cannot read checkpoint ({type(exc).__name__}: {first_line(exc)}); "
            "the file is truncated or not a hybridocc checkpoint")


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """torch.load(weights_only=True) -> the checkpoint dict; any problem is a one-line CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: the checkpoint is an empty file (0 bytes): a write that was cut off?")
    try:
        with warnings.catch_warnings():  # torch's note on the pickle protocol of a file it may refuse anyway
            warnings.filterwarnings("ignore", message=r"Detected pickle protocol")
            obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated zip, wrong format, disallowed globals
        raise CheckpointError(_unreadable(path, exc)) from None
    if not isinstance(obj, dict) or not isinstance(obj.get("model"), dict):
        what = "no 'model' entry" if not isinstance(obj, dict) or "model" not in obj else \
            f"its 'model' is a {type(obj['model']).__name__}, not a state dict"
        raise CheckpointError(f"{path}: not a hybridocc checkpoint ({what})")
    problem = structure_problem(obj, DATA_MAX_DEPTH, shared_ratio=DATA_SHARED_RATIO, shared_slack=DATA_SHARED_SLACK)
    if problem:
        raise CheckpointError(f"{path}: refused: the checkpoint {problem}; a hybridocc checkpoint holds plain values")
    return obj


def checkpoint_path(run_dir: str | os.PathLike, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}.pt"


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted((p for p in folder.iterdir() if CKPT_RE.match(p.name)), key=lambda p: p.name)


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def prune_checkpoints(run_dir: str | os.PathLike, keep_last: int) -> None:
    for p in list_checkpoints(run_dir)[:-keep_last]:
        p.unlink(missing_ok=True)
