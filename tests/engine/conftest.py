"""Engine test fixtures: a tiny synthetic dataset on disk and a finished tiny run."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.engine_data import engine_dataset, finished_run_in, one_thread  # noqa: F401 (one_thread: autouse)


@pytest.fixture(scope="session")
def engine_data(tmp_path_factory) -> Path:
    """6 train + 3 val samples on the 32 x 32 x 8 grid, 64 x 96 images (tests.helpers.engine_data.engine_dataset)."""
    return engine_dataset(tmp_path_factory.mktemp("engine_data"))


@pytest.fixture(scope="session")
def finished_run(engine_data, tmp_path_factory) -> Path:
    """A finished 4-step run of the tiny engine config (checkpoint every 2 steps, the newest, step 4, kept)."""
    return finished_run_in(tmp_path_factory.mktemp("finished") / "run", engine_data, 4, "train.ckpt_every=2")
