"""Helpers of the fault-injection tests: ``hybridocc`` in this process with its output captured, and the
assertions every case makes (one stderr line, no temp files left, nothing touched). The tiny engine dataset,
configs and CLI subprocesses they run on are :mod:`tests.helpers.engine_data` / :mod:`tests.helpers.engine_cli`."""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

from tests.helpers.engine_cli import train_args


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


@contextlib.contextmanager
def no_printed_warnings():
    """Fails if the block warns where ``python -m hybridocc`` would print the warning on stderr (Python's
    default filters: every category but Deprecation-, PendingDeprecation-, Import- and ResourceWarning), which
    an in-process run cannot show: pytest records warnings instead of printing them."""
    quiet = (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    printed = [f"{w.category.__name__}: {w.message} ({w.filename}:{w.lineno})" for w in caught
               if not issubclass(w.category, quiet)]
    assert not printed, f"a fresh process would print these warnings: {printed}"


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
