"""Field observation: the Earth as the turntable (seed paper section 3.1, second method).

A sensor fixed on the ground points at the zenith; the Earth's rotation sweeps
stars across the field.  Each frame's timestamp (with a clock error) tells
where the stars were: their apparent places at the *start epoch* are rotated
about the celestial pole by the sidereal angle elapsed since then ("reduced to
the start epoch"), optionally with atmospheric refraction added, and the eq.
(2) polynomial is fitted from the centroids to these reference directions.

The truth is astropy's ``AltAz`` transform (aberration, precession/nutation,
and refraction from pressure, temperature, humidity and wavelength) at the
true time.  The modelled refraction is ERFA's ``refco`` law ``R = A tan z + B
tan^3 z`` for the same weather (the one astropy applies), used on the reduced
positions.

The calibrated model is judged against the truth camera on a dense grid,
after removing the best rigid rotation (Wahba, :func:`startrack.attitude.wahba_svd`),
since a rotation of the whole frame is an alignment, not an intrinsic error.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.attitude import wahba_svd
from startrack.calibrate.ground.coefficient import (
    angle_px,
    fit_eq2,
    radius_fraction,
    residual_profile,
)
from startrack.calibrate.ground.equipment import ARCSEC_PER_RAD, Measure
from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.errors import CalibrationError, ConfigError
from startrack.identified import IdentifiedStars, per_star

__all__ = [
    "EARTH_ROTATION_RAD_PER_S",
    "FieldResult",
    "FieldSite",
    "apply_refraction",
    "enu_directions",
    "field_calibration",
    "icrs_from_enu",
    "observe_field",
    "remove_refraction",
]

# Earth's rotation rate relative to the stars (sidereal), rad/s (IERS).
EARTH_ROTATION_RAD_PER_S = 7.292115e-5


# Allowed value of each FieldSite field: (low, high, unit shown in the message).
_SITE_RANGES = {
    "latitude_deg": (-90.0, 90.0, ""),
    "longitude_deg": (-360.0, 360.0, ""),
    "height_m": (-500.0, 1e4, " m"),
    "pressure_hpa": (0.0, 1200.0, ""),
    "temperature_c": (-90.0, 60.0, ""),
    "relative_humidity": (0.0, 1.0, ""),
    "wavelength_um": (0.3, 2.5, ""),
}


@dataclass(frozen=True, kw_only=True)
class FieldSite:
    """Observing site and weather.

    Parameters
    ----------
    latitude_deg, longitude_deg : float
        Geodetic site position (default Beijing, 39.9 N 116.4 E).
    height_m : float
        Height above the ellipsoid, m.
    pressure_hpa, temperature_c, relative_humidity, wavelength_um : float
        Weather for the refraction (``pressure_hpa = 0``: no atmosphere).
    """

    latitude_deg: float = 39.9
    longitude_deg: float = 116.4
    height_m: float = 50.0
    pressure_hpa: float = 1013.25
    temperature_c: float = 10.0
    relative_humidity: float = 0.5
    wavelength_um: float = 0.6

    def __post_init__(self) -> None:
        for name, (low, high, unit) in _SITE_RANGES.items():
            value = getattr(self, name)
            if not low <= value <= high:
                raise ConfigError(
                    f"{name} must be within [{low:g}, {high:g}]{unit}, got {value:g}"
                )

    @staticmethod
    def standard_pressure_hpa(height_m: float) -> float:
        """Pressure of the standard atmosphere at ``height_m`` (8.4 km scale height), hPa."""
        return 1013.25 * math.exp(-height_m / 8434.0)

    def location(self):
        import astropy.units as u
        from astropy.coordinates import EarthLocation

        return EarthLocation(
            lat=self.latitude_deg * u.deg,
            lon=self.longitude_deg * u.deg,
            height=self.height_m * u.m,
        )

    def refraction_coefficients(self) -> tuple[float, float]:
        """ERFA ``refco``: ``A, B`` of ``R = A tan z + B tan^3 z`` (rad)."""
        import erfa

        if self.pressure_hpa <= 0:
            return 0.0, 0.0
        a, b = erfa.refco(
            self.pressure_hpa, self.temperature_c, self.relative_humidity, self.wavelength_um
        )
        return float(a), float(b)


@dataclass(frozen=True, kw_only=True)
class FieldObservation(IdentifiedStars):
    """Centroids of stars drifting through a fixed zenith-pointing sensor.

    Attributes
    ----------
    frame : ndarray of int
    hip : ndarray of int
    x_px, y_px : ndarray
        Measured centroids.
    sigma_px : ndarray
        Expected per-axis centroid error, px (NaN if unknown, the default).
    t_true_s, t_recorded_s : ndarray
        True and recorded time of each frame since the start epoch, s (per star).
    enu_start : ndarray, shape (N, 3)
        Apparent (vacuum) East-North-Up direction at the start epoch.
    start_time : str
        ISO start epoch (UTC).
    site : FieldSite
    mounting : Rotation
        The sensor's true orientation in the local ENU frame.

    The table type and its validation are
    :class:`startrack.identified.IdentifiedStars`'s.
    """

    sigma_px: NDArray[np.float64] = field(default=math.nan, metadata=per_star("sigma"))
    t_true_s: NDArray[np.float64] = field(metadata=per_star("float"))
    t_recorded_s: NDArray[np.float64] = field(metadata=per_star("float"))
    enu_start: NDArray[np.float64] = field(
        metadata=per_star("unit", columns=("east_start", "north_start", "up_start"))
    )
    start_time: str
    site: FieldSite
    mounting: Rotation = field(default_factory=Rotation.identity)

    what: ClassVar[str] = "field observation"
    sigma_weights: ClassVar[bool] = False


def _altaz_enu(coords, times, site: FieldSite, *, refraction: bool) -> NDArray:
    import astropy.units as u
    from astropy.coordinates import AltAz
    from astropy.utils import iers

    kw = {}
    if refraction and site.pressure_hpa > 0:
        kw = {
            "pressure": site.pressure_hpa * u.hPa,
            "temperature": site.temperature_c * u.deg_C,
            "relative_humidity": site.relative_humidity,
            "obswl": site.wavelength_um * u.um,
        }
    # Offline: no IERS download; predictive/degraded UT1 is fine for a simulation.
    with (
        iers.conf.set_temp("auto_download", False),
        iers.conf.set_temp("iers_degraded_accuracy", "ignore"),
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore")
        aa = coords.transform_to(AltAz(obstime=times, location=site.location(), **kw))
    alt, az = aa.alt.rad, aa.az.rad
    return np.stack([np.cos(alt) * np.sin(az), np.cos(alt) * np.cos(az), np.sin(alt)], -1)


def enu_directions(
    vectors_icrs: NDArray, time, site: FieldSite, *, refraction: bool
) -> NDArray[np.float64]:
    """Topocentric East-North-Up unit vectors of ICRS directions seen from ``site`` at ``time``.

    astropy's ``AltAz`` (precession-nutation, aberration, polar motion from
    the bundled IERS tables; no download), with the site's refraction when
    ``refraction`` (its pressure, temperature, humidity and wavelength).

    Parameters
    ----------
    vectors_icrs : ndarray (N, 3)
        Catalog unit vectors (at the observation epoch).
    time : str or astropy.time.Time
        Observation time (UTC ISO string or a Time).
    site : FieldSite
    refraction : bool
    """
    import astropy.units as u
    from astropy.coordinates import SkyCoord
    from astropy.time import Time

    from startrack.catalog import vectors_to_radec

    ra, dec = vectors_to_radec(np.asarray(vectors_icrs, float))
    coords = SkyCoord(ra=ra * u.rad, dec=dec * u.rad, frame="icrs")
    t = time if isinstance(time, Time) else Time(time, scale="utc")
    return _altaz_enu(coords, t, site, refraction=refraction)


def icrs_from_enu(enu: NDArray, time, site: FieldSite) -> NDArray[np.float64]:
    """ICRS unit vectors of vacuum (unrefracted) ENU directions: the inverse of
    :func:`enu_directions` with ``refraction=False``."""
    import astropy.units as u
    from astropy.coordinates import AltAz, SkyCoord
    from astropy.time import Time
    from astropy.utils import iers

    enu = np.asarray(enu, float)
    alt = np.arctan2(enu[:, 2], np.hypot(enu[:, 0], enu[:, 1]))
    az = np.arctan2(enu[:, 0], enu[:, 1])
    t = time if isinstance(time, Time) else Time(time, scale="utc")
    with (
        iers.conf.set_temp("auto_download", False),
        iers.conf.set_temp("iers_degraded_accuracy", "ignore"),
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore")
        frame = AltAz(obstime=t, location=site.location())
        icrs = SkyCoord(alt=alt * u.rad, az=az * u.rad, frame=frame).icrs
    from startrack.catalog import radec_to_vectors

    return radec_to_vectors(icrs.ra.rad, icrs.dec.rad)


def observe_field(
    measure: Measure,
    catalog: Catalog,
    *,
    site: FieldSite | None = None,
    start_time: str = "2026-03-20T14:00:00",
    duration_s: float = 1800.0,
    cadence_s: float = 60.0,
    clock_offset_s: float = 0.0,
    clock_jitter_s: float = 0.0,
    mag_limit: float = 6.0,
    mounting_error_arcsec: float = 60.0,
    rng: np.random.Generator | int | None = None,
) -> FieldObservation:
    """Simulate a zenith-pointing sensor fixed on the ground.

    Parameters
    ----------
    measure : Measure
        The sensor; one frame per timestamp (the stars move).
    catalog : Catalog
    site : FieldSite
        Site and weather (default Beijing, standard atmosphere).
    start_time : str
        Start epoch, ISO UTC.
    duration_s, cadence_s : float
        Length of the run and time between frames, s.
    clock_offset_s, clock_jitter_s : float
        Timestamp error: a constant offset plus Gaussian jitter per frame, s.
    mag_limit : float
        Faintest star, mag.
    mounting_error_arcsec : float
        1-sigma misalignment of the sensor from the local vertical per axis,
        arcsec (plus a random roll about it).
    rng : Generator, int or None
    """
    import astropy.units as u
    from astropy.coordinates import SkyCoord
    from astropy.time import Time

    if duration_s <= 0 or cadence_s <= 0:
        raise ConfigError("duration_s and cadence_s must be > 0")
    site = site or FieldSite()
    rng = np.random.default_rng(rng)
    cam = measure.camera
    t_rel = np.arange(0.0, duration_s + 1e-9, cadence_s)
    t0 = Time(start_time, scale="utc")
    times = t0 + t_rel * u.s
    tip = rng.normal(0.0, mounting_error_arcsec / ARCSEC_PER_RAD, 2)
    mount = Rotation.from_rotvec([tip[0], tip[1], 0.0]) * Rotation.from_euler(
        "z", rng.uniform(0, 2 * math.pi)
    )
    # Candidate stars: within the field radius of the zenith's path on the sky.
    from astropy.coordinates import AltAz

    zen = SkyCoord(
        alt=90 * u.deg, az=0 * u.deg, frame=AltAz(obstime=times[[0, -1]], location=site.location())
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        zen_icrs = zen.icrs
    stars = catalog.brighter_than(mag_limit)
    radius = math.radians(0.5 * cam.fov_diagonal_deg + 1.0)
    ra0, ra1 = zen_icrs.ra.rad
    dec0 = float(np.mean(zen_icrs.dec.rad))
    dra = (ra1 - ra0 + math.pi) % (2 * math.pi) - math.pi
    near = np.abs(stars.dec_rad - dec0) < radius
    mid = ra0 + 0.5 * dra
    dra_star = (stars.ra_rad - mid + math.pi) % (2 * math.pi) - math.pi
    near &= np.abs(dra_star) * math.cos(dec0) < radius + 0.5 * abs(dra) * math.cos(dec0)
    stars = stars[np.flatnonzero(near)]
    if len(stars) == 0:
        raise CalibrationError("field observation: no catalog star crosses the field")
    coords = SkyCoord(ra=stars.ra_rad * u.rad, dec=stars.dec_rad * u.rad)
    enu_true = _altaz_enu(coords[None, :], times[:, None], site, refraction=True)
    enu_start = _altaz_enu(coords, t0, site, refraction=False)
    t_rec = t_rel + clock_offset_s + rng.normal(0.0, clock_jitter_s, t_rel.size)
    out: dict[str, list] = {k: [] for k in ("frame", "hip", "x", "y", "tt", "tr", "e0")}
    for k in range(t_rel.size):
        s_cam = mount.apply(enu_true[k])
        _, _, inside = cam.vector_to_pixel(s_cam)
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            continue
        x, y = measure(
            s_cam[idx], n_frames=1, rng=rng, together=True, magnitudes_mag=stars.mag[idx]
        )
        ok = np.isfinite(x) & np.isfinite(y)
        idx = idx[ok]
        out["frame"].append(np.full(idx.size, k))
        out["hip"].append(stars.hip[idx])
        out["x"].append(x[ok])
        out["y"].append(y[ok])
        out["tt"].append(np.full(idx.size, t_rel[k]))
        out["tr"].append(np.full(idx.size, t_rec[k]))
        out["e0"].append(enu_start[idx])
    if not out["frame"]:
        raise CalibrationError("field observation: no star was measured")
    cat = {k: np.concatenate(v) for k, v in out.items()}
    return FieldObservation(
        frame=cat["frame"].astype(np.int64),
        hip=cat["hip"].astype(np.int64),
        x_px=cat["x"],
        y_px=cat["y"],
        sigma_px=getattr(measure, "sigma_px", math.nan),
        t_true_s=cat["tt"],
        t_recorded_s=cat["tr"],
        enu_start=cat["e0"],
        start_time=str(start_time),
        site=site,
        mounting=mount,
    )


def reduce_to_start_epoch(
    enu_start: NDArray, t_s: NDArray, *, latitude_deg: float
) -> NDArray[np.float64]:
    """Apparent ENU directions at ``t_s`` after the start: rotate about the celestial pole.

    Stars turn westward about the pole (ENU ``(0, cos lat, sin lat)``) at the
    sidereal rate, i.e. by ``-omega t`` about the pole axis.
    """
    lat = math.radians(latitude_deg)
    pole = np.array([0.0, math.cos(lat), math.sin(lat)])
    rot = Rotation.from_rotvec(-EARTH_ROTATION_RAD_PER_S * np.asarray(t_s)[:, None] * pole)
    return rot.apply(enu_start)


def apply_refraction(enu: NDArray, site: FieldSite) -> NDArray[np.float64]:
    """Raise each vacuum ENU direction to where refraction shows it (ERFA ``refco`` law).

    The law ``z_vac - z_obs = A tan z_obs + B tan^3 z_obs`` is written in the
    *observed* zenith distance, so ``z_obs`` is solved from ``z_vac`` by
    Newton's method (evaluating it at ``z_vac`` instead errs by ``R dR/dz``:
    0.1 arcsec at z = 60 deg, 2 arcsec at 80 deg).  As in ERFA's ``atioq``,
    ``tan z`` is capped at ``z = 87 deg``, beyond which the law does not hold.
    """
    a, b = site.refraction_coefficients()
    if a == 0.0 and b == 0.0:
        return np.array(enu, dtype=float)
    up = np.clip(enu[:, 2], -1.0, 1.0)
    z = np.arccos(up)
    z_obs = z.copy()
    for _ in range(3):  # quadratic convergence: 1e-15 rad after three steps
        zc = np.minimum(z_obs, math.radians(87.0))
        tz = np.tan(zc)
        resid = z_obs + a * tz + b * tz**3 - z
        slope = 1.0 + (a + 3.0 * b * tz**2) / np.cos(zc) ** 2
        z_obs = z_obs - resid / slope
    horiz = enu[:, :2] / np.maximum(np.linalg.norm(enu[:, :2], axis=1, keepdims=True), 1e-300)
    return np.concatenate([horiz * np.sin(z_obs)[:, None], np.cos(z_obs)[:, None]], -1)


def remove_refraction(enu: NDArray, site: FieldSite) -> NDArray[np.float64]:
    """Lower observed ENU directions to their vacuum place (inverse of :func:`apply_refraction`).

    Explicit, since the law is written in the observed zenith distance:
    ``z_vac = z_obs + A tan z_obs + B tan^3 z_obs`` (``tan z`` capped at 87 deg).
    """
    a, b = site.refraction_coefficients()
    enu = np.asarray(enu, dtype=float)
    if a == 0.0 and b == 0.0:
        return enu.copy()
    z_obs = np.arccos(np.clip(enu[:, 2], -1.0, 1.0))
    tz = np.tan(np.minimum(z_obs, math.radians(87.0)))
    z = z_obs + a * tz + b * tz**3
    horiz = enu[:, :2] / np.maximum(np.linalg.norm(enu[:, :2], axis=1, keepdims=True), 1e-300)
    return np.concatenate([horiz * np.sin(z)[:, None], np.cos(z)[:, None]], -1)


@dataclass(frozen=True)
class FieldResult:
    """A field calibration and its accuracy against the truth.

    Attributes
    ----------
    model : PolynomialCamera
    model_refraction : bool
        Whether the reduction added refraction.
    fit_rms_px : float
        RMS fit residual, px.
    error_rms_px : float
        RMS model error against the truth camera on a dense grid after
        removing the best rotation, px.
    error_profile : list of dict
        The same per radius bin.
    n_points : int
    """

    model: object
    model_refraction: bool
    fit_rms_px: float
    error_rms_px: float
    error_profile: list[dict]
    n_points: int

    def to_dict(self) -> dict:
        return {
            "model_refraction": self.model_refraction,
            "order": self.model.order,
            "fit_rms_px": self.fit_rms_px,
            "error_rms_px": self.error_rms_px,
            "error_profile": self.error_profile,
            "n_points": self.n_points,
        }


def field_calibration(
    obs: FieldObservation,
    *,
    truth: Camera,
    order: int = 3,
    model_refraction: bool = True,
    surface: str = "direction",
) -> FieldResult:
    """Fit eq. (2) to a field observation and measure its error against the truth.

    Parameters
    ----------
    obs : FieldObservation
    truth : Camera
        The simulated sensor (for the accuracy only).
    order : int
        Polynomial order.
    model_refraction : bool
        Add the site's refraction to the reduced positions (False: ignore it).
    surface : str
        ``"direction"`` (eq. 2) or ``"tangent"``.
    """
    ref = reduce_to_start_epoch(
        obs.enu_start, obs.t_recorded_s, latitude_deg=obs.site.latitude_deg
    )
    if model_refraction:
        ref = apply_refraction(ref, obs.site)
    model = fit_eq2(obs.x_px, obs.y_px, ref, camera=truth, order=order, surface=surface)
    fit_res = angle_px(truth, model.pixel_to_vector(obs.x_px, obs.y_px), ref)
    # Accuracy: model vs truth directions on a dense grid, up to a rotation.
    g = np.linspace(2, truth.width_px - 3, 41)
    gx, gy = np.meshgrid(g, np.linspace(2, truth.height_px - 3, 41))
    gx, gy = gx.ravel(), gy.ravel()
    s_model = model.pixel_to_vector(gx, gy)
    s_true = truth.pixel_to_vector(gx, gy)
    ok = np.all(np.isfinite(s_model), axis=1)
    rot = wahba_svd(s_true[ok], s_model[ok])
    err = angle_px(truth, rot.apply(s_model[ok]), s_true[ok])
    rf = radius_fraction(truth, gx[ok], gy[ok])
    return FieldResult(
        model=model,
        model_refraction=model_refraction,
        fit_rms_px=float(np.sqrt(np.mean(fit_res**2))),
        error_rms_px=float(np.sqrt(np.mean(err**2))),
        error_profile=residual_profile(err, rf),
        n_points=int(obs.x_px.size),
    )
