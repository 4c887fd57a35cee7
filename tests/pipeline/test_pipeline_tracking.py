"""Tracking through sequences: a 0.5 deg/s slew at 5 Hz, fault recovery, run --source scenario:."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from startrack.scenario import Scenario, run_scenario

# Start at the zenith of the orbit's first point (RA 30, Dec 0) and slew about
# the sensor's x axis: the boresight stays > 50 deg above the Earth's limb for
# the two minutes.  Exclusion angles off: this is about identification.
SLEW = {
    "time": {"start_utc": "2027-06-01T00:00:00", "duration_s": 120, "rate_hz": 5.0},
    "orbit": {"altitude_km": 550.0, "inclination_deg": 97.6, "raan_deg": 30.0},
    "attitude": {
        "law": "slew",
        "ra_deg": 30.0,
        "dec_deg": 0.0,
        "roll_deg": 0.0,
        "axis": [1.0, 0.0, 0.0],
        "rate_deg_per_s": 0.5,
    },
    "sensor": {
        "camera": "seed",
        "centroid_noise_px": 0.1,
        "mag_limit": 5.5,
        "sun_exclusion_deg": 0.0,
        "earth_exclusion_deg": 0.0,
        "moon_exclusion_deg": 0.0,
    },
    "tracking": {"chunk_frames": 200, "fault_frames": [350]},
}


@pytest.fixture(scope="module")
def slew_run():
    return run_scenario(Scenario.from_dict(SLEW), progress=False)


def test_slew_is_tracked_with_every_star_right(slew_run):
    r = slew_run.records
    n = len(r)
    assert n == 600
    assert r.valid.all()
    assert r.n_wrong.sum() == 0
    tracked = r.mode == 1
    # Three chunks start lost-in-space, and the injected fault is recovered lost-in-space.
    assert tracked.sum() >= 0.99 * n
    assert set(np.flatnonzero(~tracked)) == {0, 200, 350, 400}
    # The report counts the frames by mode with their identification times
    # (whether tracking is faster than lost-in-space is measured in
    # benchmarks/scenario.py, not asserted on a shared machine's clock).
    s = slew_run.summary()
    times = s["timing"]["identify_ms"]
    for mode in ("tracking", "lost_in_space"):
        assert times[mode]["identify_median_ms"] > 0
    assert s["modes"]["tracking"]["identified"] == tracked.sum()
    assert s["tracking_frames"] == tracked.sum() and s["lost_in_space_frames"] == 4


def test_injected_fault_recovers_lost_in_space(slew_run):
    r = slew_run.records
    assert r.mode[350] == 2 and r.valid[350] and r.n_wrong[350] == 0
    assert np.all(r.mode[351:400] == 1)
    # The attitude after recovery is as good as before it.
    err = np.degrees(np.linalg.norm(r.error_rad[:, :2], axis=1)) * 3600
    assert err[350] < 10.0


def test_tracker_falls_back_and_propagates(seed_camera, catalog):
    """The Tracker alone: its prior follows the rate; a frame without stars keeps it."""
    from startrack.attitude import from_radec_roll
    from startrack.identify import default_database
    from startrack.identify.simulate import FieldConfig, simulate_field
    from startrack.pipeline.run.tracking import Tracker, TrackingConfig

    db = default_database(seed_camera)
    w = np.radians([0.0, 0.4, 0.0])
    start = from_radec_roll(100.0, 20.0, 0.0)
    tracker = Tracker(seed_camera, config=TrackingConfig(prior_sigma_deg=0.05), database=db)
    modes = []
    for k in range(6):
        truth = Rotation.from_rotvec(-w * k) * start
        field = simulate_field(
            catalog, seed_camera, truth, config=FieldConfig(mag_limit=5.5), rng=k
        )
        table = field.to_table()
        if k == 3:  # a blind frame: no stars, no attitude; the prior carries on
            table = table[:0]
        step = tracker.step(table, index=k, t_s=float(k), rate_rad_s=w)
        modes.append(step.mode if step.identification.identified else "none")
        if step.identification.identified:
            assert np.all(field.hip[step.identification.centroid_index] == step.identification.hip)
            # The prior was within its sigma of the truth.
            if step.prior is not None:
                assert np.degrees((step.prior * truth.inv()).magnitude()) < 0.05
    assert modes == ["lost_in_space", "tracking", "tracking", "none", "tracking", "tracking"]


def test_run_tracks_a_scenario_source(tmp_path, capsys, write_toml):
    """startrack run --source scenario:FILE.toml renders, tracks and counts modes."""
    from startrack.cli.main import main

    data = copy.deepcopy(SLEW)
    data["time"].update(duration_s=3.0, rate_hz=5.0)
    data["tracking"] = {"chunk_frames": 8}
    path = write_toml(tmp_path / "slew.toml", data)
    code = main(
        [
            "run",
            "--source",
            f"scenario:{path}",
            "--frames",
            "15",
            "--out",
            str(tmp_path / "r"),
            "--json",
            "--no-progress",
        ]
    )
    assert code == 0
    s = json.loads(capsys.readouterr().out)["summary"]
    assert s["identified"] == 15 and s["wrong_stars"] == 0
    assert s["lost_in_space_frames"] == 2 and s["tracking_frames"] == 13
    assert s["modes"]["tracking"]["frames"] == 13
