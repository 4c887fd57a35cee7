"""One estimator registry behind the CLI, the pipeline and the paper reproduction; the
demo's LSE baseline reports its failures instead of hiding them."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from startrack.calibrate.onorbit import ESTIMATORS, reproduce_paper, simulate_matches
from startrack.camera import Camera
from startrack.cli.main import main
from startrack.errors import ConfigError
from startrack.pipeline import RunConfig, stage_calls


@pytest.fixture(scope="module")
def point_matches():
    """150 frames of projected Hp <= 5 stars with 0.1 px noise (the paper's setting)."""
    return simulate_matches(150, rng=11).matches


def test_every_name_reaches_its_own_estimator(point_matches):
    from startrack.calibrate.onorbit import crb

    truth, initial = Camera.seed_default(), Camera.seed_initial_guess()
    bound_f_mm = float(np.sqrt(np.diag(crb(point_matches, truth)))[2])  # ~2.4e-4 mm
    for name in ("lse", "paper-ekf", "ekf", "batch"):
        res = stage_calls.calibrate(point_matches, initial, method=name)
        # Each estimator stamps its own name on its result: a crossed
        # dispatch (e.g. "ekf" -> paper_ekf) shows here.
        assert res.method == name
        # And it calibrates, from 41 mm, to within 4x the Cramer-Rao bound of
        # these frames (ekf and batch reach the bound; LSE and the paper's EKF
        # are within about 2.5x of it).
        assert abs(res.camera.f_mm - truth.f_mm) < 4 * bound_f_mm, name


def test_options_are_checked_against_the_estimator(point_matches, tmp_path, capsys):
    initial = Camera.seed_initial_guess()
    with pytest.raises(ConfigError, match=r"takes no option\(s\) gate_probability.*ekf, batch"):
        stage_calls.calibrate(point_matches, initial, method="lse", gate_probability=None)
    with pytest.raises(ConfigError, match="unknown calibration method 'kalman'; allowed: lse"):
        stage_calls.calibrate(point_matches, initial, method="kalman")
    assert "gate_probability" in ESTIMATORS["batch"].options
    assert "process_noise" in ESTIMATORS["ekf"].options
    # The CLI flags go through the same registry: a flag the method cannot
    # take is one line and exit 2 (it used to be ignored silently for lse).
    path = tmp_path / "m.ecsv"
    point_matches.write(path)
    for argv, message in (
        (["--method", "lse", "--no-gate"], "--no-gate needs --method ekf or batch (not lse)"),
        (["--method", "batch", "--process-noise-f-mm", "1e-5"], "needs --method ekf"),
    ):
        assert main(["calibrate", "onorbit", str(path), *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    with pytest.raises(ConfigError, match="unknown calibration method 'nope'"):
        reproduce_paper(frames=20, runs=1, methods=("nope",), progress=False)
    with pytest.raises(SystemExit) as exc:
        main(["run", "--frames", "1", "--out", str(tmp_path / "r"), "--calibrate", "magic"])
    assert exc.value.code == 2 and "unknown method 'magic'" in capsys.readouterr().err
    # Every registry name is a run's --calibrate method.
    for name in ESTIMATORS:
        assert RunConfig(calibrate=name).calibrate == name


# ---------------------------------------------------------------------- demo LSE
def test_demo_lse_baseline_says_why_it_failed(point_matches, monkeypatch, caplog):
    from startrack.pipeline.demo import _lse_baseline, _table_markdown

    initial = Camera.seed_initial_guess()
    lse, error = _lse_baseline(point_matches, initial)
    assert error is None and lse.method == "lse"
    # Real data on which no frame can be fitted (3 stars a frame; LSE needs 4):
    # an expected CalibrationError, reported as such.
    counts = np.bincount(point_matches.frame)
    keep = np.concatenate(
        [np.flatnonzero(point_matches.frame == f)[:3] for f in np.flatnonzero(counts >= 3)]
    )
    lse, error = _lse_baseline(point_matches[keep], initial)
    assert lse is None and error.startswith("per-frame LSE baseline not available:")
    assert error in _table_markdown([], error)
    # Anything else is a defect: logged with its traceback, flagged, not '-'.

    def broken(*args, **kwargs):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(stage_calls, "calibrate", broken)
    with caplog.at_level(logging.ERROR, logger="startrack.pipeline.demo"):
        lse, error = _lse_baseline(point_matches, initial)
    assert lse is None and "FAILED (ZeroDivisionError: boom)" in error
    assert any(r.exc_info and r.exc_info[0] is ZeroDivisionError for r in caplog.records)
