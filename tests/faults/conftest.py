"""Fault-injection suite: every test here is marked ``faults`` (``pytest -m faults`` runs only
them; ``make test`` runs them with the rest). Each case asserts the exit code, ONE stderr line naming the
file and the problem, no traceback, no partial output, and that a correct run afterwards works.

Fixtures: the tiny engine dataset (tests/conftest.py) and config (6 + 3 synthetic samples, ResNet-10t), a
finished 1-step run, copies of the dataset to corrupt, and a tiny tmpfs for full / read-only disks (tests
run as root here, where chmod stops nothing; skipped where mounting is not allowed).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from tests.helpers.engine_data import finished_run_in, one_thread  # noqa: F401 (one_thread: autouse)


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).resolve().parent
    for item in items:
        if here in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.faults)


@pytest.fixture(scope="session")
def faults_run(engine_data, tmp_path_factory) -> Path:
    """A finished 1-step run of the tiny engine config: <run>/checkpoints/step_00000001.pt."""
    return finished_run_in(tmp_path_factory.mktemp("faults_run") / "run", engine_data, 1)


@pytest.fixture(scope="session")
def faults_ckpt(faults_run) -> Path:
    return faults_run / "checkpoints" / "step_00000001.pt"


@pytest.fixture()
def data_copy(engine_data, tmp_path) -> Path:
    """A private copy of the tiny dataset to corrupt."""
    dst = tmp_path / "data"
    shutil.copytree(engine_data, dst)
    return dst


# ----------------------------------------------------------------------------------------------- disks
def _can_mount() -> bool:
    return sys.platform.startswith("linux") and shutil.which("mount") is not None and os.geteuid() == 0


@pytest.fixture()
def tiny_tmpfs(tmp_path):
    """mount(size_kib, read_only=False) -> a fresh tmpfs folder (unmounted at the end); skips where
    mounting is not allowed (not root, no mount, a container without CAP_SYS_ADMIN)."""
    mounted: list[Path] = []

    def mount(size_kib: int = 1024, read_only: bool = False) -> Path:
        if not _can_mount():
            pytest.skip("full / read-only disk cases need root and mount(8) to create a tiny tmpfs")
        point = tmp_path / f"tmpfs_{uuid.uuid4().hex[:6]}"
        point.mkdir()
        opts = f"size={size_kib}k" + (",ro" if read_only else "")
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(point)], capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({proc.stderr.strip()[:200]})")
        mounted.append(point)
        return point

    yield mount
    for point in mounted:
        subprocess.run(["umount", "-l", str(point)], capture_output=True)
