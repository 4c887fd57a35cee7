"""Scenario test helpers: a minimal scenario dict (the issue's example) to modify."""

from __future__ import annotations

import copy

import pytest

#: The issue's minimal scenario file, as a dict (``[time]`` shortened per test).
MINIMAL = {
    "time": {"start_utc": "2027-06-01T00:00:00", "duration_s": 5700, "rate_hz": 1.0},
    "orbit": {
        "altitude_km": 550.0,
        "eccentricity": 0.0,
        "inclination_deg": 97.6,
        "raan_deg": 30.0,
        "arg_perigee_deg": 0.0,
        "true_anomaly_deg": 0.0,
    },
    "attitude": {"law": "nadir"},
    "sensor": {
        "camera": "seed",
        "mount_euler_deg": [150.0, 0.0, 0.0],
        "exposure_s": 0.1,
        "centroid_noise_px": 0.1,
        "mag_limit": 5.5,
        "sun_exclusion_deg": 35.0,
        "earth_exclusion_deg": 20.0,
        "moon_exclusion_deg": 10.0,
    },
}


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
