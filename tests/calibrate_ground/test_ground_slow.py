"""Long statistical studies of the ground procedures (``make test-slow``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from startrack.calibrate.ground.equipment import (
    ImageMeasure,
    LabSetup,
    Mounting,
    PointMeasure,
    seed_truth_camera,
)
from startrack.calibrate.ground.focal_length import fit_focal_length
from startrack.calibrate.ground.principal_point import principal_point_circle
from startrack.calibrate.ground.sky import observe_night_sky
from startrack.calibrate.ground.tilt import tilt_from_star_pair
from startrack.catalog import Catalog

pytestmark = pytest.mark.slow


def test_image_level_circle_fit_36_x_10_within_0p05_px():
    cam = seed_truth_camera()
    px, py = cam.principal_point_px
    for seed in range(3):
        setup = LabSetup(
            measure=ImageMeasure(camera=cam),
            mounting=Mounting.random(misalignment_arcsec=0.5, rng=seed + 50),
        )
        r = principal_point_circle(setup, n_positions=36, n_frames=10, rng=seed)
        assert math.hypot(r.x_px - px, r.y_px - py) < 0.05


def test_focal_length_scatter_matches_reported_sigma():
    cat = Catalog.load(mag_limit=6.5)
    truth = seed_truth_camera().replace(k1_per_mm2=0.0)
    errs, sig = [], []
    for seed in range(30):
        obs = observe_night_sky(PointMeasure(camera=truth), cat, n_pointings=50, rng=seed)
        r = fit_focal_length(obs, camera=truth.replace(f_mm=41.0), max_radius_px=100.0)
        errs.append(r.f_mm - truth.f_mm)
        sig.append(r.sigma["f_mm"])
    # Unbiased (mean within 3 sigma/sqrt(30)) and the scatter ~ the reported sigma
    # (pairs share stars, so the LSQ sigma may be optimistic by up to ~1.5x).
    assert abs(np.mean(errs)) < 3 * np.median(sig) / math.sqrt(30) * 1.5
    assert 0.7 < np.std(errs) / np.median(sig) < 1.6


def test_tilt_method_ii_scatter():
    truth = seed_truth_camera().replace(
        tilt_rad=math.radians(0.5), tilt_azimuth_rad=math.radians(120)
    )
    est = [
        tilt_from_star_pair(PointMeasure(camera=truth), camera=truth.replace(tilt_rad=0.0), rng=s)
        for s in range(100)
    ]
    mag = np.array([math.degrees(e.tilt_rad) for e in est])
    assert abs(mag.mean() - 0.5) < 0.01
    assert np.std(mag) == pytest.approx(
        np.median([math.degrees(e.tilt_sigma_rad) for e in est]), rel=0.3
    )


def test_all_image_level_small_campaign(capsys):
    from startrack.cli.calibrate_ground import register_ground
    from startrack.cli.main import ArgumentParser

    parser = ArgumentParser(prog="startrack calibrate")
    register_ground(parser.add_subparsers(dest="c", required=True, parser_class=ArgumentParser))
    args = parser.parse_args(
        [
            "ground",
            "all",
            "--image-level",
            "--pointings",
            "20",
            "--frames",
            "3",
            "--json",
            "--no-progress",
        ]
    )
    assert args.func(args) == 0
    steps = {s["method"]: s for s in json.loads(capsys.readouterr().out)["steps"]}
    pp = steps["principal-point"]
    assert abs(pp["estimate"]["x_px"] - pp["truth"]["x_px"]) < 0.05
    assert abs(pp["estimate"]["y_px"] - pp["truth"]["y_px"]) < 0.05
    ds = steps["distortion"]
    assert ds["estimate"]["k1_per_mm2"] == pytest.approx(ds["truth"]["k1_per_mm2"], rel=0.1)
    assert ds["estimate"]["f_mm"] == pytest.approx(43.3, abs=0.01)
