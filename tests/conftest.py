"""Shared test fixtures: where the shared folder (real-data fixtures) lives."""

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
