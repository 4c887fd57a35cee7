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


def _toml_text(data: dict) -> str:
    """A scenario dict as TOML: top-level scalars, then one ``[table]`` of scalars/lists each."""
    import json

    lines = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for table, keys in data.items():
        if isinstance(keys, dict):
            lines.append(f"[{table}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in keys.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="session")
def write_toml():
    """``write_toml(path, data) -> path``: a scenario dict written as a TOML file."""

    def write(path: Path, data: dict) -> Path:
        path.write_text(_toml_text(data))
        return path

    return write
