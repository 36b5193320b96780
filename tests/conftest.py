"""Shared test fixtures: where the shared folder (real-data fixtures) lives, and the tiny engine dataset."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """<repo>/../shared (design docs, research notes, real-data fixtures); skips if absent."""
    path = (REPO_ROOT / ".." / "shared").resolve()
    if not path.is_dir():
        pytest.skip(f"shared folder not found at {path} (expected next to the repository)")
    return path


@pytest.fixture(scope="session")
def fixtures_dir(shared_dir: Path) -> Path:
    """<repo>/../shared/fixtures (byte-exact real dataset files, see its README.md); skips if absent."""
    path = shared_dir / "fixtures"
    if not path.is_dir():
        pytest.skip(f"real-data fixtures not found at {path}")
    return path


@pytest.fixture(scope="session")
def engine_data(tmp_path_factory) -> Path:
    """6 train + 3 val samples on the 32 x 32 x 8 grid, 64 x 96 images (tests.helpers.engine_data.engine_dataset),
    generated once for the engine and the fault tests; tests read it (the fault tests corrupt copies)."""
    from tests.helpers.engine_data import engine_dataset

    return engine_dataset(tmp_path_factory.mktemp("engine_data"))
