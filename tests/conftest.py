"""Shared fixtures: the seed cameras and the catalog (loaded once per worker)."""

from __future__ import annotations

from pathlib import Path

import pytest

from startrack.camera import Camera
from startrack.catalog import Catalog

REALSKY_DIR = Path(__file__).resolve().parents[2] / "shared" / "realsky"


@pytest.fixture(scope="session")
def seed_camera() -> Camera:
    return Camera.seed_default()


@pytest.fixture(scope="session")
def seed_initial_camera() -> Camera:
    return Camera.seed_initial_guess()


@pytest.fixture(scope="session")
def catalog() -> Catalog:
    """Full Hipparcos-2 at the default epoch J2026.0."""
    return Catalog.load()


@pytest.fixture(scope="session")
def realsky_dir() -> Path:
    """The real night-sky frames of ../shared/realsky (skips when absent)."""
    if not REALSKY_DIR.is_dir() or not any(REALSKY_DIR.iterdir()):
        pytest.skip("real-sky frames (../shared/realsky) not available")
    return REALSKY_DIR
