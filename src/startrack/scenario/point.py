"""Point level: truth centroids plus noise, identified frame after frame with tracking.

For one chunk of the timeline, :func:`point_chunk`

1. projects the catalog stars brighter than ``mag_limit`` into every frame
   with the real sensor's attitude and the frame's (drifting) camera, in
   one vectorised call of :func:`startrack.sky.project_stars`;
2. perturbs each star's mid-exposure position by Gaussian centroid noise
   (``centroid_noise_px`` per axis, frame ``i``'s own stream), widened along
   the star's streak: a streak of length ``L`` px (the star's motion over the
   exposure at the frame's true rate) has the second moment of the PSF
   convolved with a uniform segment, ``sigma_psf^2 + L^2 / 12``, so the
   noise along it grows by ``sqrt(1 + L^2 / (12 sigma_psf^2))`` (the
   photon-limited centroid error scales with the image width; Liebe 2002);
   detections lost to smear are not modelled at this level (the image level
   renders them);
3. identifies the delivered frames in order with a
   :class:`~startrack.pipeline.run.tracking.Tracker` (lost-in-space first,
   then tracking from the prior propagated by the measured or commanded
   rate); frames inside an exclusion or above the rate limit deliver no
   attitude and are not identified.

The flux given to identification is the catalog's, ``10^(-0.4 m)`` (exact
relative photometry).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.scenario.matches import matches_of
from startrack.scenario.records import FrameRecords
from startrack.scenario.timeline import Timeline, frame_rng

__all__ = [
    "catalog_for",
    "database_for",
    "identify_config",
    "point_chunk",
    "streak_px",
    "true_cameras",
]


@functools.lru_cache(maxsize=4)
def catalog_for(mag_limit: float, epoch_jyear: float):
    """Hipparcos-2 brighter than ``mag_limit`` at ``epoch_jyear`` (cached per process)."""
    from startrack.catalog import Catalog

    return Catalog.load(mag_limit=mag_limit, epoch_jyear=epoch_jyear)


def database_for(camera: Any, mag_limit: float, epoch_jyear: float):
    """The identification database of the nominal camera (cached per process)."""
    from startrack.identify import default_database

    return default_database(camera, mag_limit=mag_limit, epoch_jyear=round(epoch_jyear, 3))


def epoch_jyear(timeline: Timeline) -> float:
    """Julian year (TT) of the chunk's middle frame, rounded to 1e-3 yr for caching."""
    mid = len(timeline) // 2
    jd = timeline.jd_tt1[mid] + timeline.jd_tt2[mid]
    return round(2000.0 + (jd - 2451545.0) / 365.25, 3)


def true_cameras(scenario: Any, timeline: Timeline) -> Any:
    """One camera for all frames, or one per frame when the thermal profile drifts."""
    cam = scenario.sensor.camera
    if not scenario.thermal.active:
        return cam
    return [
        cam.replace(f_mm=float(f), x0_mm=float(x), y0_mm=float(y))
        for f, x, y in zip(timeline.f_mm, timeline.x0_mm, timeline.y0_mm, strict=True)
    ]


def streak_px(
    camera: Any, s_cam: NDArray, rate_rad_s: NDArray, exposure_s: float
) -> tuple[NDArray, NDArray]:
    """Each star's motion over the exposure, ``(dx_px, dy_px)`` (end minus start).

    ``s_cam`` (N, 3) are the mid-exposure directions and ``rate_rad_s`` (N, 3)
    the sensor-frame rate of each row's frame; the directions at +-T/2 are
    ``Rot(-+w T/2) s`` (the renderer's convention), projected by the camera.
    """
    half = 0.5 * float(exposure_s)
    if half == 0.0 or not np.any(rate_rad_s):
        z = np.zeros(s_cam.shape[0])
        return z, z
    after = Rotation.from_rotvec(-rate_rad_s * half).apply(s_cam)
    before = Rotation.from_rotvec(rate_rad_s * half).apply(s_cam)
    xa, ya, _ = camera.vector_to_pixel(after)
    xb, yb, _ = camera.vector_to_pixel(before)
    return np.nan_to_num(xa - xb), np.nan_to_num(ya - yb)


def identify_config(calibrating: bool) -> Any:
    """Identification settings: with calibration, the pipeline's wide final gate.

    Identification keeps a pair only if its residual against the camera it
    is given is small; with a drifting true camera that keeps the centroid
    noise that agrees with the nominal one and pulls a calibration toward it
    (measured: a 0.01 mm f drift estimated 10 % short at the default 2.5-sigma
    gate).  Matches for calibration are therefore identified with the
    pipeline's ``CALIBRATION_GATE_SIGMA`` (5 sigma); the calibrators gate
    outliers themselves.
    """
    if not calibrating:
        return None
    from startrack.identify import IdentifyConfig
    from startrack.pipeline.run.calibration import CALIBRATION_GATE_SIGMA

    return IdentifyConfig(final_gate_sigma=CALIBRATION_GATE_SIGMA)


def point_chunk(scenario: Any, timeline: Timeline, *, collect_matches: bool = False):
    """Simulate and identify one chunk of frames at point level.

    Parameters
    ----------
    scenario : Scenario
    timeline : Timeline
        The chunk's frames (consecutive).
    collect_matches : bool
        Also return the identified stars (for on-orbit calibration).

    Returns
    -------
    records : FrameRecords
    matches : Matches or None
    """
    from startrack.pipeline.run.tracking import Tracker
    from startrack.sky import field_radius_rad, project_stars

    sensor = scenario.sensor
    n = len(timeline)
    records = FrameRecords.empty(timeline.index, timeline.t_s)
    epoch = epoch_jyear(timeline)
    catalog = catalog_for(float(sensor.mag_limit), epoch)
    nominal = sensor.camera
    cameras = true_cameras(scenario, timeline)
    widest = nominal
    if isinstance(cameras, list):
        widest = nominal.replace(f_mm=float(np.min(timeline.f_mm)))
    delivered = (timeline.excluded_bits == 0) & ~timeline.rate_exceeded
    records.cause[timeline.excluded_bits != 0] = 1
    records.cause[(timeline.excluded_bits == 0) & timeline.rate_exceeded] = 2
    # The apparent sky of each frame, and identification given the same
    # observer (one ephemeris evaluation for the chunk).
    observer = timeline.observer() if scenario.environment.aberration else None
    stars = project_stars(
        catalog,
        cameras,
        timeline.attitude_true,
        observer=observer,
        mag_limit_mag=float(sensor.mag_limit),
        radius_rad=field_radius_rad(widest),
    )
    stars = stars[stars.in_frame & delivered[stars.frame]]
    rates_true = timeline.rate_true_rad_s[stars.frame]
    dx, dy = streak_px(nominal, stars.s_cam, rates_true, sensor.exposure_s)
    bounds = np.searchsorted(stars.frame, np.arange(n + 1))
    tracker = Tracker(
        nominal,
        config=scenario.tracking,
        database=database_for(nominal, float(sensor.mag_limit), epoch),
        identify_config=identify_config(collect_matches),
        identify_options={} if observer is None else {"catalog": catalog},
    )
    rates = timeline.rate(scenario.rate_source)
    frames = np.flatnonzero(delivered)
    # Noise for every star of the chunk at once; the draws come from each
    # frame's own stream (so they do not depend on the chunking).
    draws = np.empty((2, stars.x_px.shape[0]))
    for k in frames:
        lo, hi = bounds[k], bounds[k + 1]
        rng = frame_rng(scenario.seed, 2, int(timeline.index[k]))
        draws[:, lo:hi] = rng.standard_normal((2, hi - lo))
    x_all, y_all, sigma_all = _measure(
        stars.x_px,
        stars.y_px,
        dx,
        dy,
        draws,
        sigma0=float(sensor.centroid_noise_px),
        sigma_psf_px=float(sensor.psf_sigma_px),
    )
    flux_all = 10.0 ** (-0.4 * stars.mag)
    kept: list[tuple[int, Any]] = []
    found: list[int] = []
    for k in frames:
        lo, hi = bounds[k], bounds[k + 1]
        centroids = {
            "x_px": x_all[lo:hi],
            "y_px": y_all[lo:hi],
            "sigma_px": sigma_all[lo:hi],
            "flux": flux_all[lo:hi],
        }
        step = tracker.step(
            centroids,
            index=int(timeline.index[k]),
            t_s=float(timeline.t_s[k]),
            rate_rad_s=None if rates is None else rates[k],
            observer=observer,
            observer_frame=None if observer is None else int(k),
        )
        ident = step.identification
        records.n_stars[k] = hi - lo
        records.identify_ms[k] = step.time_ms
        records.mode[k] = 1 if step.mode == "tracking" else 2
        if not ident.identified:
            records.cause[k] = 3 if ident.status == "too_few_stars" else 4
            continue
        found.append(k)
        kept.append((int(timeline.index[k]), ident))
    records.set_identified(
        found, [r for _, r in kept], [stars.hip[bounds[k] : bounds[k + 1]] for k in found]
    )
    records.finish_errors(timeline.q_cam_nominal)
    return records, (matches_of(kept) if collect_matches else None)


def _measure(
    x: NDArray,
    y: NDArray,
    dx: NDArray,
    dy: NDArray,
    draws: NDArray,
    *,
    sigma0: float,
    sigma_psf_px: float,
) -> tuple[NDArray, NDArray, NDArray]:
    """Noisy centroids: ``sigma0`` across the streak, widened along it; their per-axis sigma.

    ``draws`` (2, N) are standard normal: along and across each star's streak.
    """
    length = np.hypot(dx, dy)
    along = sigma0 * np.sqrt(1.0 + length**2 / (12.0 * sigma_psf_px**2))
    safe = np.where(length > 0, length, 1.0)
    ux = np.where(length > 0, dx / safe, 1.0)
    uy = np.where(length > 0, dy / safe, 0.0)
    na, nc = draws[0] * along, draws[1] * sigma0
    sigma = np.sqrt(0.5 * (along**2 + sigma0**2))
    return x + na * ux - nc * uy, y + na * uy + nc * ux, np.maximum(sigma, 1e-3)
