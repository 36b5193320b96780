"""What every benchmark script shares: the clock, the median, timing a call, and where results go.

- :func:`clock` (``time.perf_counter`` after waiting for a CUDA device's queued work) and :func:`sync`;
- :func:`median` of a list of numbers (None for an empty one);
- :func:`timeit` (warm-up calls, then the median wall and process-CPU seconds of ``repeats`` calls) and
  :func:`timeit_alternating` (several callables timed in turn, a b a b ..., so that a change of the
  machine's load hits all of them alike);
- :func:`result_path` / :func:`write_result` (/ :func:`shown`): a script's results go to ONE file,
  ``benchmarks/results/<script>.json``, which its next run overwrites (its ``--json PATH`` writes elsewhere),
  written atomically: a temp file beside it, then ``os.replace``.

A script imports it as ``harness`` (``python benchmarks/<script>.py`` imports from the script's folder first).
Only the standard library is imported here; torch when a CUDA device is synchronised, hybridocc.fileio
when a result is written.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
"""benchmarks/results/: the latest result of each script, ``<script>.json``."""


# ----------------------------------------------------------------------------------------- the clock
def sync(device: Any = None) -> None:
    """Wait for ``device``'s queued work when it is a CUDA device (a torch.device or "cuda[:N]"; kernels run
    asynchronously); nothing for the CPU or None."""
    if device is None:
        return
    kind = getattr(device, "type", None) or str(device).split(":")[0]
    if kind == "cuda":
        import torch

        torch.cuda.synchronize(device)


def clock(device: Any = None) -> float:
    """``time.perf_counter()`` seconds, read after :func:`sync` of ``device``."""
    sync(device)
    return time.perf_counter()


def median(values: Iterable[float]) -> float | None:
    """The median of ``values`` (the mean of the two middle ones for an even count), None when empty."""
    values = list(values)
    return statistics.median(values) if values else None


# ----------------------------------------------------------------------------------------- timing calls
class Timing(float):
    """Median wall seconds (the float value), with the median process CPU seconds in ``.cpu`` and every
    timed call's wall seconds in ``.walls``."""

    cpu: float
    walls: list[float]

    def __str__(self) -> str:
        return f"{self * 1e3:9.1f} ms (cpu {self.cpu * 1e3:8.1f} ms)"


def _timing(walls: list[float], cpus: list[float]) -> Timing:
    out = Timing(median(walls))
    out.cpu = median(cpus)
    out.walls = walls
    return out


def timeit(fn: Callable[[], Any], repeats: int = 3, warmup: int = 1, device: Any = None) -> Timing:
    """Median wall and process-CPU time of ``fn()`` over ``repeats`` calls after ``warmup`` untimed ones (the
    device synchronised before each reading). On a shared CPU machine wall time includes waiting for cores;
    CPU time (summed over threads) is the steadier figure there."""
    return timeit_alternating([fn], repeats, warmup, device)[0]


def timeit_alternating(fns: Sequence[Callable[[], Any]], repeats: int = 3, warmup: int = 1,
                       device: Any = None) -> list[Timing]:
    """:func:`timeit` of each of ``fns``, called in turn (warm-up: each ``warmup`` times, a b a b ...; then
    ``repeats`` timed rounds a b a b ...): a load change of a shared machine then hits all alike, so their
    ratios are steadier than from separate runs."""
    walls: list[list[float]] = [[] for _ in fns]
    cpus: list[list[float]] = [[] for _ in fns]
    for _ in range(warmup):
        for fn in fns:
            fn()
    sync(device)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            sync(device)
            walls[i].append(time.perf_counter() - t0)
            cpus[i].append(time.process_time() - c0)
    return [_timing(w, c) for w, c in zip(walls, cpus)]


# ----------------------------------------------------------------------------------------- results
def result_path(script: str) -> Path:
    """benchmarks/results/<script>.json: where ``script`` (its file name without .py) writes its result."""
    return RESULTS / f"{Path(script).stem}.json"


def shown(path: str | os.PathLike) -> str:
    """``path`` relative to the repository root where it lies inside it, else as given (help texts, messages)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def write_result(path: str | os.PathLike, payload: Any) -> Path:
    """Write ``payload`` to ``path`` as strict JSON (null for NaN / inf), atomically (a temp file beside it,
    then ``os.replace``; the folder is created if needed): ``hybridocc.fileio.write_json``. Returns the path."""
    from hybridocc.fileio import write_json

    return write_json(path, payload)
