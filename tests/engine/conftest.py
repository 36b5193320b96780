"""Engine test fixtures: a tiny synthetic dataset on disk and a finished tiny run."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from engine_data import GRID_HI, GRID_LO, GRID_SHAPE, IMAGE_HW, engine_config, make_dataset  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Engine tests run torch single-threaded in this process as in their children (train.threads=1, which
    train() restores on return): 2 OpenMP threads on a busy 2-core machine spin and crawl. Restored after."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture(scope="session")
def engine_data(tmp_path_factory) -> Path:
    """6 train + 3 val samples on the 32 x 32 x 8 grid, 64 x 96 images: the embedded synthetic benchmark
    (hybridocc.synth) when importable, else the hand-made writer of engine_data.py (same layout)."""
    root = tmp_path_factory.mktemp("engine_data")
    try:
        from hybridocc.geometry import VoxelGrid
        from hybridocc.synth import generate_dataset
    except ImportError:
        return make_dataset(root)
    grid = VoxelGrid(tuple(GRID_LO), tuple(GRID_HI), GRID_SHAPE)
    generate_dataset(root, 6, 3, 0, grid, image_hw=IMAGE_HW, workers=1, progress=False)
    return root


@pytest.fixture(scope="session")
def finished_run(engine_data, tmp_path_factory) -> Path:
    """A finished 4-step run of the tiny engine config (checkpoint every 2 steps, the newest, step 4, kept)."""
    from hybridocc.engine.trainer import TrainOptions, train

    run = tmp_path_factory.mktemp("finished") / "run"
    res = train(engine_config("train.ckpt_every=2"), run, str(engine_data), TrainOptions(progress=False))
    assert res.status == "finished" and res.step == 4
    return run
