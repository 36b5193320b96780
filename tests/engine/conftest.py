"""Engine test fixtures: a finished tiny run (on ``engine_data``, the tiny dataset of tests/conftest.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.engine_data import finished_run_in, one_thread  # noqa: F401 (one_thread: autouse)


@pytest.fixture(scope="session")
def finished_run(engine_data, tmp_path_factory) -> Path:
    """A finished 4-step run of the tiny engine config (checkpoint every 2 steps, the newest, step 4, kept)."""
    return finished_run_in(tmp_path_factory.mktemp("finished") / "run", engine_data, 4, "train.ckpt_every=2")
