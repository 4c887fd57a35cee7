"""Scenario test helpers: a minimal scenario dict (the issue's example) to modify."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import tomllib

#: The issue's minimal scenario file, as a dict (``[time]`` shortened per test).
MINIMAL = tomllib.loads(
    (Path(__file__).resolve().parents[2] / "examples" / "scenario_minimal.toml").read_text()
)


def scenario_dict(**tables) -> dict:
    """The minimal scenario with some tables updated (``time={"duration_s": 60}``)."""
    data = copy.deepcopy(MINIMAL)
    for name, values in tables.items():
        if values is None:
            data.pop(name, None)
        elif isinstance(values, dict) and isinstance(data.get(name), dict):
            data[name].update(values)
        else:
            data[name] = values
    return data


def make_scenario(**tables):
    from startrack.scenario import Scenario

    return Scenario.from_dict(scenario_dict(**tables))


@pytest.fixture(scope="session")
def make():
    """``make(**tables)`` -> a Scenario: the minimal one with tables updated."""
    return make_scenario


@pytest.fixture(scope="session")
def as_dict():
    """``as_dict(**tables)`` -> the minimal scenario dict with tables updated."""
    return scenario_dict
