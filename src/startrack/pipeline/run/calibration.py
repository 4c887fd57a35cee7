"""Calibration hand-off of a run: identified frames -> on-orbit calibration -> re-identification.

:func:`collect_matches` joins the identified frames' matches;
:func:`debiased_matches` removes the pull of the identifying camera (calibrate,
identify again with a wide gate; see ``docs/pipeline.md``);
:func:`calibrate_run` calibrates with any estimator of
:data:`startrack.calibrate.onorbit.ESTIMATORS` and :func:`reidentify` measures
the attitude errors again with the calibrated camera.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.pipeline.run.frame import FrameResult, count_wrong

__all__ = [
    "CALIBRATION_GATE_SIGMA",
    "REIDENTIFY_PASSES",
    "calibrate_run",
    "collect_matches",
    "debiased_matches",
    "reidentify",
]

#: Final pair gate (sigmas) when collecting calibration matches, and the
#: identify -> calibrate passes that remove the pull toward the identifying
#: camera (demo, measured: 0.26 px after none; 0.06 px after one pass at the
#: default 2.5-sigma gate; 0.02 px after one at 5 sigma). See docs/pipeline.md.
CALIBRATION_GATE_SIGMA = 5.0
REIDENTIFY_PASSES = 2


def collect_matches(frames: list[FrameResult]):
    """The calibration ``Matches`` of all identified frames (frame = run index)."""
    from startrack.calibrate.onorbit.matches import Matches
    from startrack.errors import CalibrationError

    parts = [f.match_columns for f in frames if f.identified and f.match_columns is not None]
    if not parts:
        raise CalibrationError("no frame was identified: nothing to calibrate")
    if any(set(p) != set(parts[0]) for p in parts):
        raise CalibrationError(
            "some frames were matched against apparent directions and some not: "
            "give every frame's time and observer, or none"
        )
    # One table of all frames' columns (rows in frame order, as a Table vstack).
    return Matches.from_table({k: np.concatenate([p[k] for p in parts]) for k in parts[0]})


def calibrate_run(frames: list[FrameResult], initial: Camera, *, method: str):
    """Calibrate on orbit from a run's frames, then re-identify them with the result.

    Parameters
    ----------
    frames : list of FrameResult
    initial : Camera
        The calibration's start (the camera the frames were identified with).
    method : str
        A name of :data:`startrack.calibrate.onorbit.ESTIMATORS`.

    Returns
    -------
    result : CalibrationResult
    recheck : list of (index, cross_err_arcsec, roll_err_arcsec, n_wrong, status)
    """
    from startrack.pipeline import stage_calls

    matches = debiased_matches(frames, initial)
    result = stage_calls.calibrate(matches, initial, method=method)
    return result, reidentify(frames, result.camera)


def debiased_matches(
    frames: list[FrameResult],
    initial: Camera,
    *,
    passes: int = REIDENTIFY_PASSES,
    gate_sigma: float = CALIBRATION_GATE_SIGMA,
    calibrate: Any = None,
    identify_options: Mapping[str, Any] | None = None,
    prior_sigma_deg: float | None = None,
):
    """Calibration matches free of the identifying camera's pull.

    Identification keeps a pair only if its residual against the camera it is
    given is small, so matches made with a wrong camera keep the centroid noise
    that agrees with it and bias a calibration toward it.  Calibrate (batch)
    once, then identify every frame again with the latest camera and a wide
    final gate (the calibrators reject outliers themselves), ``passes`` times.

    Parameters
    ----------
    calibrate : callable, optional
        ``calibrate(matches, initial) -> (camera, priors)``: the camera to
        identify again with and each frame's attitude to track from (a
        mapping index -> ``R_cam_from_icrs``, or None for lost-in-space).
        Default: the on-orbit batch estimator and no priors.  Night-sky
        calibration passes its bundle adjustment here
        (:mod:`startrack.calibrate.sky`).
    identify_options, prior_sigma_deg
        As for :func:`reidentify` (e.g. a faint-star ``database`` with priors).
    """
    from astropy.table import vstack

    from startrack.calibrate.onorbit.matches import Matches
    from startrack.identify import IdentifyConfig
    from startrack.pipeline import stage_calls

    if calibrate is None:

        def calibrate(m, cam):
            return stage_calls.calibrate(m, cam, method="batch").camera, None

    matches = collect_matches(frames)
    wide = IdentifyConfig(final_gate_sigma=gate_sigma)
    for _ in range(passes):
        camera, priors = calibrate(matches, initial)
        tables: list[Any] = []
        reidentify(
            frames,
            camera,
            matches_out=tables,
            config=wide,
            priors=priors,
            prior_sigma_deg=prior_sigma_deg,
            identify_options=identify_options,
        )
        if not tables:
            break
        matches = Matches.from_table(vstack(tables, metadata_conflicts="silent"))
    return matches


def reidentify(
    frames: list[FrameResult],
    camera: Camera,
    *,
    matches_out: list | None = None,
    config: Any = None,
    priors: Mapping[int, Rotation] | None = None,
    prior_sigma_deg: float | None = None,
    identify_options: Mapping[str, Any] | None = None,
    identifications_out: dict | None = None,
) -> list[tuple]:
    """Identify each frame's stored centroids again with ``camera``; errors vs truth.

    ``matches_out``, when given, receives each identified frame's matches table;
    ``config`` is an optional :class:`startrack.identify.IdentifyConfig`.
    ``priors`` (frame index -> ``R_cam_from_icrs``) makes identification
    track from a known attitude, with ``prior_sigma_deg`` its uncertainty:
    with it, ``identify_options`` may give a ``database`` of fainter stars
    than a lost-in-space search could use (re-matching to the faint limit).
    ``identifications_out`` (index -> Identification) receives every result.
    """
    from startrack.attitude import attitude_error
    from startrack.pipeline import stage_calls

    rows = []
    options = dict(identify_options or {})
    for f in frames:
        if f.star_columns is None:
            continue
        prior = priors.get(f.index) if priors is not None else None
        track = {"prior": prior, "prior_sigma_deg": prior_sigma_deg} if prior is not None else {}
        ident = stage_calls.identify(f.star_columns, camera, config=config, **track, **options)
        if identifications_out is not None:
            identifications_out[f.index] = ident
        cross = roll = math.nan
        if ident.attitude is not None and f.attitude_true is not None:
            cross, roll = attitude_error(f.attitude_true, ident.attitude)
        n_wrong = None
        if f.truth_hip is not None:
            n_wrong = count_wrong(f.truth_hip, ident)
        rows.append((f.index, float(cross), float(roll), n_wrong, ident.status))
        if matches_out is not None and ident.identified:
            matches_out.append(ident.to_matches(frame=f.index))
    return rows
