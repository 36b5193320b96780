"""Helpers of the fault-injection tests (a module of its own: ``conftest`` is not importable by name when
several test folders have one)."""

from __future__ import annotations

import sys
from pathlib import Path

ENGINE_TESTS = Path(__file__).resolve().parents[1] / "engine"
sys.path.insert(0, str(ENGINE_TESTS))
from engine_cli import REPO, cli_env, kill_all, run_cli, set_args, start_cli, train_args, wait_for  # noqa: E402,F401
from engine_data import engine_config, engine_dataset, finished_run_in, one_thread  # noqa: E402,F401


# ----------------------------------------------------------------------------------------- in-process CLI
def cli_capture(capsys, args: list[str]) -> tuple[int, str, str]:
    """``hybridocc <args>`` in this process -> (exit code, its stdout, its stderr) from pytest's capsys."""
    from hybridocc.cli import main as cli_main

    capsys.readouterr()
    rc = cli_main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def train_capture(capsys, data: Path, run: Path, *extra: str, flags: tuple[str, ...] = ()) -> tuple[int, str, str]:
    """``hybridocc train`` of the tiny engine config on ``data`` into ``run`` (``--set`` extras, more flags)."""
    return cli_capture(capsys, [*train_args(data, run, *extra), *flags])


# ----------------------------------------------------------------------------------------- assertions
def one_line(stderr: str) -> str:
    """The single non-empty stderr line (fails with the whole stderr otherwise, or on a traceback)."""
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{stderr[-3000:]}"
    return lines[0]


def temp_files(folder: Path) -> list[Path]:
    """Leftover atomic-write temp files (``.<name>.<rand>.tmp``) anywhere below ``folder``."""
    return sorted(p for p in Path(folder).rglob(".*.tmp")) if Path(folder).exists() else []


def tree(folder: Path) -> dict[str, int]:
    """{relative path: size} of every file below ``folder`` (to show that a refusal touched nothing)."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): p.stat().st_size for p in sorted(folder.rglob("*")) if p.is_file()}
