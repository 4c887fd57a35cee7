"""Point-level simulation of on-orbit calibration data (seed paper section 5).

Random boresights over the whole sky; catalog stars (Hipparcos Hp <= 5.0 by
default, the paper's "Mv = 5" sensitivity; about 14 stars in the 20 x 20 deg
field) are projected through the true camera for all frames in one call of
:func:`startrack.sky.project_stars` and perturbed by zero-mean Gaussian
centroid noise (0.1 px per axis, :func:`startrack.sky.noisy_centroids`).
Optionally some matches get a wrong catalog vector (misidentification), and
the focal length may drift linearly during the run (thermal change: one
camera per frame).

With an :class:`~startrack.sky.Observer` that has a time, the true centroids
are the stars' apparent directions (aberration, the Sun's deflection,
parallax) and the matches carry both the catalog vectors (``u_icrs``) and the
apparent ones (``u_app``), as ``startrack matches`` builds them from frame
times; ``matches.with_apparent(None)`` is what a calibration that ignores
aberration sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.checks import check_finite
from startrack.errors import CalibrationError
from startrack.sky import Observer, field_radius_rad, noisy_centroids, project_stars

from .matches import Matches

__all__ = ["PAPER_MAG_LIMIT", "SimulatedRun", "simulate_matches"]

#: The paper's "Mv = 5" sensitivity, applied to Hipparcos Hp.
PAPER_MAG_LIMIT = 5.0

_CATALOG_CACHE: dict[tuple[float, float | None], Catalog] = {}


def _bright_catalog(mag_limit: float, epoch_jyear: float | None) -> Catalog:
    key = (float(mag_limit), epoch_jyear)
    if key not in _CATALOG_CACHE:
        _CATALOG_CACHE[key] = Catalog.load(mag_limit=mag_limit, epoch_jyear=epoch_jyear)
    return _CATALOG_CACHE[key]


@dataclass(frozen=True)
class SimulatedRun:
    """Simulated matches and their truth.

    Attributes
    ----------
    matches : Matches
        What a calibrator sees (with ``u_app`` when the observer has a time).
    camera : Camera
        The true camera (at frame 0 when ``f_true_mm`` drifts).
    attitudes : Rotation
        True ``R_cam_from_icrs`` of every frame.
    f_true_mm : ndarray, shape (n_frames,)
        True focal length of every frame, mm.
    x_true_px, y_true_px : ndarray, shape (N,)
        Noise-free centroids of the matches.
    misidentified : ndarray of bool, shape (N,)
        Matches whose catalog vector was replaced by a wrong one.
    observer : Observer or None
        The observer the stars were seen by (None: catalog directions).
    """

    matches: Matches
    camera: Camera
    attitudes: Rotation
    f_true_mm: NDArray[np.float64]
    x_true_px: NDArray[np.float64]
    y_true_px: NDArray[np.float64]
    misidentified: NDArray[np.bool_]
    observer: Observer | None = None


def simulate_matches(
    n_frames: int,
    *,
    camera: Camera | None = None,
    mag_limit: float = PAPER_MAG_LIMIT,
    sigma_px: float = 0.1,
    misid_fraction: float = 0.0,
    misid_offset_deg: tuple[float, float] = (0.2, 2.0),
    f_drift_mm: float = 0.0,
    catalog: Catalog | None = None,
    epoch_jyear: float | None = None,
    observer: Observer | None = None,
    attitudes: Rotation | None = None,
    rng: np.random.Generator | int | None = None,
) -> SimulatedRun:
    """Simulate identified stars of ``n_frames`` random-boresight frames.

    Parameters
    ----------
    n_frames : int
        Number of frames (each gets a uniformly random attitude).
    camera : Camera, optional
        True camera (default :meth:`Camera.seed_default`: f 43.3 mm, principal
        point (75, 45) um).
    mag_limit : float
        Faintest Hipparcos Hp magnitude observed (default 5.0).
    sigma_px : float
        Centroid noise per axis, px (default 0.1).
    misid_fraction : float
        Fraction of matches given a wrong catalog vector: the true direction
        rotated by a random angle in ``misid_offset_deg`` (a neighbouring star).
    f_drift_mm : float
        Total linear change of the true focal length from the first to the
        last frame, mm.
    catalog : Catalog, optional
        Star catalog (default Hipparcos-2 with ``mag_limit``).
    epoch_jyear : float, optional
        Observation epoch, Julian year (default the observer's time, else
        J2026.0, or the given catalog's own epoch).
    observer : Observer, optional
        Frame time(s) and spacecraft state: one for every frame, or one per
        frame (``n_frames`` entries).  With a time the centroids are the
        apparent directions and the matches carry ``u_app``.
    attitudes : Rotation, optional
        True ``R_cam_from_icrs`` of the ``n_frames`` frames (default: drawn
        uniformly over SO(3) from ``rng``).
    rng : Generator, int or None
        Random generator or seed.

    Returns
    -------
    SimulatedRun
    """
    if n_frames < 1:
        raise CalibrationError(f"n_frames must be >= 1, got {n_frames}")
    check_finite("sigma_px", sigma_px, low=0.0, error=CalibrationError)
    if not 0.0 <= misid_fraction < 1.0:
        raise CalibrationError(f"misid_fraction must be in [0, 1), got {misid_fraction}")
    rng = np.random.default_rng(rng)
    cam = Camera.seed_default() if camera is None else camera
    if epoch_jyear is None and observer is not None and observer.has_time:
        epoch_jyear = observer.epoch_jyear
    cat = _bright_catalog(mag_limit, epoch_jyear) if catalog is None else catalog
    if catalog is not None:
        cat = cat.brighter_than(mag_limit)
    if attitudes is None:
        attitudes = random_attitudes(n_frames, rng=rng)
    elif len(attitudes.as_quat().reshape(-1, 4)) != n_frames:
        raise CalibrationError(f"give one attitude per frame ({n_frames})")
    f_true = cam.f_mm + f_drift_mm * np.linspace(0.0, 1.0, n_frames)
    cameras = cam if f_drift_mm == 0.0 else [cam.replace(f_mm=float(f)) for f in f_true]
    # The shortest focal length sees the widest field: its radius covers all.
    radius = field_radius_rad(cam.replace(f_mm=float(f_true.min())))
    stars = project_stars(
        cat,
        cameras,
        attitudes,
        # The default catalog is loaded at the epoch already.
        epoch_jyear=cat.epoch_jyear if catalog is None else epoch_jyear,
        radius_rad=radius,
        observer=observer,
    )
    # Catalog order within each frame (the order seeded runs have always drawn
    # their noise in), not the projector's brightest first.
    stars = stars[np.lexsort((stars.index, stars.frame))]
    n = len(stars)
    x_true, y_true = stars.x_px, stars.y_px
    x_meas, y_meas = noisy_centroids(x_true, y_true, sigma_px=sigma_px, rng=rng)
    u = stars.u_icrs.copy()
    u_app = stars.u_app.copy() if observer is not None and observer.has_time else None
    bad = rng.random(n) < misid_fraction
    if np.any(bad):
        k = int(bad.sum())
        axis = np.cross(u[bad], rng.standard_normal((k, 3)))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        angle = np.radians(rng.uniform(*misid_offset_deg, size=k))
        wrong = Rotation.from_rotvec(axis * angle[:, None])
        u[bad] = wrong.apply(u[bad])
        if u_app is not None:  # the wrong star's apparent direction
            u_app[bad] = wrong.apply(u_app[bad])
    matches = Matches(
        frame=stars.frame,
        hip=stars.hip,
        x_px=x_meas,
        y_px=y_meas,
        sigma_px=np.full(n, max(sigma_px, 1e-6)),
        u_icrs=u,
        u_app=u_app,
    )
    return SimulatedRun(matches, cam, attitudes, f_true, x_true, y_true, bad, observer)
