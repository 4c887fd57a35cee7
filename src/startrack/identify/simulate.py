"""Point-level simulation: catalog stars projected into a camera as centroid lists.

Used by the identification tests and benchmark.  A field is the catalog stars
brighter than a limit projected by :func:`startrack.sky.project_stars` through
the true camera at a given attitude, then perturbed the way a real centroider
does: blends, dropped stars, Gaussian position noise
(:func:`startrack.sky.noisy_centroids`), magnitude errors and false stars (hot
pixels, planets, debris) at uniform positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.sky import Observer, noisy_centroids, project_stars

__all__ = [
    "FieldConfig",
    "SimulatedField",
    "boresight_chi2",
    "score_identification",
    "simulate_field",
]


@dataclass(frozen=True, kw_only=True)
class FieldConfig:
    """How a simulated centroid list departs from the truth.

    Parameters
    ----------
    mag_limit : float
        Faintest catalog star that appears, mag.
    sigma_px : float
        Standard deviation of the centroid position noise per axis, px.
    n_false : int
        False stars added per frame.
    drop_fraction : float
        Probability that a true star is missing.
    mag_sigma_mag : float
        Standard deviation of the magnitude error, mag.
    margin_px : float
        True stars closer than this to the image edge are not detected, px.
    blend_px : float
        True stars closer together than this merge into one centroid (as a
        centroider sees them): flux-weighted position, summed flux, the HIP of
        the brighter, px.
    """

    mag_limit: float = 5.5
    sigma_px: float = 0.1
    n_false: int = 0
    drop_fraction: float = 0.0
    mag_sigma_mag: float = 0.0
    margin_px: float = 0.0
    blend_px: float = 2.0


@dataclass(frozen=True, kw_only=True)
class SimulatedField:
    """A simulated centroid list (brightest first) and its truth.

    Attributes
    ----------
    x_px, y_px : ndarray
        Centroid positions, px.
    sigma_px : ndarray
        The position noise used, px.
    mag : ndarray
        Observed magnitudes, mag.
    flux : ndarray
        ``10 ** (-0.4 mag)``, arbitrary units.
    hip : ndarray of int64
        True HIP number of each centroid, -1 for a false star.
    attitude : Rotation
        True ``R_cam_from_icrs``.
    """

    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    mag: NDArray[np.float64]
    flux: NDArray[np.float64]
    hip: NDArray[np.int64]
    attitude: Rotation

    def __len__(self) -> int:
        return int(self.x_px.shape[0])

    @property
    def xy(self) -> NDArray[np.float64]:
        """Positions as an (N, 2) array, px."""
        return np.column_stack([self.x_px, self.y_px])

    def to_table(self):
        """The centroid list as an astropy Table (columns of the centroid contract)."""
        from astropy.table import Table

        return Table(
            {
                "x_px": self.x_px,
                "y_px": self.y_px,
                "flux": self.flux,
                "sigma_px": self.sigma_px,
                "mag": self.mag,
                "hip": self.hip,
            }
        )


def simulate_field(
    catalog: Catalog,
    camera: Camera,
    attitude: Rotation,
    *,
    config: FieldConfig = FieldConfig(),
    observer: Observer | None = None,
    rng: np.random.Generator | int | None = None,
) -> SimulatedField:
    """Project ``catalog`` through ``camera`` at ``attitude`` and perturb it.

    Parameters
    ----------
    catalog : Catalog
        Stars to project (at the observation epoch).
    camera : Camera
        The true camera.
    attitude : Rotation
        ``R_cam_from_icrs``.
    config : FieldConfig
        Noise, false stars, drops, magnitude errors.
    observer : Observer, optional
        Frame time and spacecraft state: with a time the centroids are the
        stars' apparent directions (aberration); default catalog directions.
    rng : Generator or int, optional
        Random source.

    Returns
    -------
    SimulatedField
        Sorted by observed magnitude (brightest first).
    """
    rng = np.random.default_rng(rng)
    # Stars within the margin of the edge are not detected: a shrunk detector.
    stars = project_stars(
        catalog,
        camera,
        attitude,
        margin_px=-config.margin_px,
        mag_limit_mag=config.mag_limit,
        observer=observer,
    )
    idx, x, y = _blend(stars.index, stars.x_px, stars.y_px, catalog.mag, config.blend_px)
    keep = rng.random(idx.shape[0]) >= config.drop_fraction
    idx, x, y = idx[keep], x[keep], y[keep]
    n_true = idx.shape[0]
    x, y = noisy_centroids(x, y, sigma_px=config.sigma_px, rng=rng)
    mag = catalog.mag[idx] + rng.normal(0.0, config.mag_sigma_mag, n_true)
    hip = catalog.hip[idx]
    if config.n_false > 0:
        k = config.n_false
        fx = rng.uniform(-0.5, camera.width_px - 0.5, k)
        fy = rng.uniform(-0.5, camera.height_px - 0.5, k)
        # False stars as bright as the field's stars: uniform between the
        # brightest star in view (or 1 mag) and the limit.
        bright = float(np.min(mag)) if n_true else 1.0
        fmag = rng.uniform(min(bright, config.mag_limit - 1.0), config.mag_limit, k)
        x = np.concatenate([x, fx])
        y = np.concatenate([y, fy])
        mag = np.concatenate([mag, fmag])
        hip = np.concatenate([hip, np.full(k, -1, dtype=np.int64)])
    order = np.argsort(mag, kind="stable")
    return SimulatedField(
        x_px=x[order],
        y_px=y[order],
        sigma_px=np.full(order.shape[0], float(config.sigma_px)),
        mag=mag[order],
        flux=10.0 ** (-0.4 * mag[order]),
        hip=hip[order].astype(np.int64),
        attitude=attitude,
    )


def _blend(
    idx: NDArray[np.int64], x: NDArray, y: NDArray, mag: NDArray, blend_px: float
) -> tuple[NDArray[np.int64], NDArray, NDArray]:
    """Merge stars closer than ``blend_px``: keep the brighter, at the flux-weighted centre."""
    if blend_px <= 0 or idx.size < 2:
        return idx, x, y
    from scipy.spatial import cKDTree

    pairs = cKDTree(np.column_stack([x, y])).query_pairs(blend_px, output_type="ndarray")
    if pairs.size == 0:
        return idx, x, y
    x, y = x.copy(), y.copy()
    alive = np.ones(idx.shape[0], dtype=bool)
    flux = 10.0 ** (-0.4 * mag[idx])
    for a, b in pairs:
        if not (alive[a] and alive[b]):
            continue
        keep, drop = (a, b) if flux[a] >= flux[b] else (b, a)
        w = flux[keep] + flux[drop]
        x[keep] = (flux[keep] * x[keep] + flux[drop] * x[drop]) / w
        y[keep] = (flux[keep] * y[keep] + flux[drop] * y[drop]) / w
        alive[drop] = False
    return idx[alive], x[alive], y[alive]


def score_identification(
    result, field: SimulatedField, *, max_error_arcsec: float = 60.0, min_matches: int = 3
) -> str:
    """Classify one result against the truth: ``correct``, ``wrong`` or ``failed``.

    ``wrong`` means the result claims an identification but reports any wrong
    HIP (a false star or the wrong catalog star for a centroid) or a boresight
    error above ``max_error_arcsec``; ``failed`` means no identification (or
    fewer than ``min_matches`` pairs); otherwise ``correct``.

    Parameters
    ----------
    result : Identification
    field : SimulatedField
        The field given to :func:`~startrack.identify.identify` (its rows in
        the same order).
    max_error_arcsec : float
        Largest cross-boresight error of a correct attitude, arcsec.
    """
    from startrack.attitude import attitude_error

    if not result.identified or result.n_matches < min_matches:
        return "failed"
    truth = field.hip[result.centroid_index]
    if np.any(truth != result.hip):
        return "wrong"
    cross_arcsec, _ = attitude_error(field.attitude, result.attitude)
    return "correct" if cross_arcsec <= max_error_arcsec else "wrong"


def boresight_chi2(result, attitude: Rotation, *, sigma_px: float, f_px: float) -> float:
    """Cross-boresight error of an identified attitude in units of its Cramer-Rao covariance.

    With isotropic centroid noise of ``sigma_px`` per axis, the attitude error
    (a small rotation in the camera frame) of the M matched camera vectors
    ``b_i`` has the Fisher information ``(f_px / sigma_px)^2 sum_i (I - b_i
    b_i^T)`` (the QUEST covariance, Shuster & Oh 1981).  The boresight tilts by
    the error's x and y components, so for an efficient estimator the returned
    ``e_xy^T P_xy^-1 e_xy`` is chi-square with 2 degrees of freedom (mean 2,
    99.9 % quantile 13.8).  A false star or a wrong pair pulling the attitude
    shows as a value far in that tail.

    Parameters
    ----------
    result : Identification
        An identified result (its ``cam_vectors`` and ``attitude_matrix``).
    attitude : Rotation
        The true ``R_cam_from_icrs``.
    sigma_px : float
        Centroid noise per axis, px.
    f_px : float
        Focal length, px.
    """
    b = np.asarray(result.cam_vectors, dtype=np.float64)
    info = (f_px / sigma_px) ** 2 * (b.shape[0] * np.eye(3) - b.T @ b)
    cov_xy = np.linalg.inv(info)[:2, :2]
    err = Rotation.from_matrix(result.attitude_matrix @ attitude.as_matrix().T).as_rotvec()
    return float(err[:2] @ np.linalg.solve(cov_xy, err[:2]))
