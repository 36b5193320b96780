"""CLI subprocess helpers of the engine tests (``python -m hybridocc ...`` with one thread)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from tests.helpers.engine_data import engine_overrides

REPO = Path(__file__).resolve().parents[2]


def cli_env() -> dict:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    return env


def set_args(*extra: str) -> list[str]:
    """The tiny engine config (+ extra overrides) as ``--set k=v`` CLI arguments."""
    out: list[str] = []
    for item in engine_overrides(*extra):
        out += ["--set", item]
    return out


def train_args(data: Path, run: Path, *extra: str) -> list[str]:
    return ["train", "--preset", "synthetic", "--data", str(data), "--out", str(run), "--no-progress", *set_args(*extra)]


def run_cli(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m hybridocc ARGS`` in a fresh process (the installed entry point's code path)."""
    return subprocess.run([sys.executable, "-m", "hybridocc", *args], cwd=REPO, env=cli_env(), capture_output=True,
                          text=True, timeout=timeout)


def start_cli(args: list[str], log: Path) -> subprocess.Popen:
    """Start ``python -m hybridocc ARGS`` with stdout + stderr going to the file ``log``."""
    with open(log, "w") as fh:  # the child keeps its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-m", "hybridocc", *args], cwd=REPO, env=cli_env(), stdout=fh,
                                stderr=subprocess.STDOUT, text=True)


def wait_for(predicate, proc: subprocess.Popen | None = None, timeout: float = 120, what: str = "") -> None:
    """Poll ``predicate()`` every 20 ms; fail if ``proc`` exits first or the timeout passes."""
    t0 = time.time()
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process exited (rc {proc.returncode}) before {what}")
        if time.time() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


def kill_all(procs) -> None:
    """SIGKILL and reap every child still running (a test's ``finally``: no orphan outlives it)."""
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
