"""The truth of every frame of a scenario, computed at once for all frame times.

:func:`build_timeline` evaluates, vectorised over the frame times, the orbit
(position, velocity, orbit phase), the Sun and the Moon (DE421,
:func:`startrack.sky.ephemeris.solar_system`, with the Moon's parallax from
the spacecraft), the attitude law, the jitter and the gyro, the sensor's
attitude through its mount (nominal, and the real one with the
misalignment), the exclusion angles (:func:`startrack.sky.exclusion.exclusion`
from the true boresight) and the thermal camera drift.  Frames are then
processed chunk by chunk from slices of it (``timeline[lo:hi]``), so the
truth does not depend on how the work is split.

Random streams (``docs/conventions.md``): jitter from
``SeedSequence(seed, spawn_key=(0,))``, the gyro from ``(1,)``; the
per-frame streams of centroid and pixel noise are ``(2, i)`` and ``(3, i)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.columns import RowColumns

__all__ = ["EXCLUSION_BITS", "Timeline", "build_timeline", "frame_rng"]

#: Bit of each body in :attr:`Timeline.excluded_bits`.
EXCLUSION_BITS = {"sun": 1, "earth": 2, "moon": 4}
_DAY_S = 86400.0


def frame_rng(seed: int, stream: int, index: int) -> np.random.Generator:
    """The generator of frame ``index``'s stream ``stream`` (2: centroids, 3: pixels)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(stream, int(index))))


@dataclass(frozen=True, eq=False)
class Timeline(RowColumns):
    """Per-frame truth of a scenario (parallel arrays on a leading frame axis).

    ``timeline[lo:hi]`` (or an index array, a mask) is those frames
    (:class:`startrack.columns.RowColumns`).

    Attributes
    ----------
    index : ndarray of int64
        Frame number.
    t_s : ndarray
        Mid-exposure time from the scenario start, s.
    jd_tt1, jd_tt2 : ndarray
        Two-part TT Julian date of each frame.
    position_km, velocity_km_s : ndarray, shape (N, 3)
        Spacecraft state relative to Earth's centre, GCRS axes.
    phase_deg : ndarray
        Argument of latitude (orbit phase from the ascending node), deg.
    q_cam_true : ndarray, shape (N, 4)
        ``R_cam_from_icrs`` of the real sensor (mount misalignment and
        jitter included): what the stars are projected with.
    q_cam_nominal : ndarray, shape (N, 4)
        ``R_cam_from_icrs`` through the nominal mount: the truth errors are
        measured against.
    rate_true_rad_s, rate_measured_rad_s, rate_commanded_rad_s : ndarray, shape (N, 3)
        Body rate in sensor axes: the true mean over the exposure (it smears
        the stars), the gyro's measurement, the law's (no jitter), rad/s.
    sun_direction, moon_direction : ndarray, shape (N, 3)
        Apparent directions from the spacecraft (ICRS axes).
    sun_angle_deg, moon_angle_deg, earth_limb_angle_deg : ndarray
        Boresight to the Sun, the Moon and the nearest Earth limb, deg.
    sun_mag, moon_mag : ndarray
        Their apparent V magnitudes (the Moon's with its phase), mag.
    excluded_bits : ndarray of int8
        ``EXCLUSION_BITS`` of the bodies inside their exclusion angle.
    rate_exceeded : ndarray of bool
        True rate above the sensor's ``max_rate_deg_per_s``.
    f_mm, x0_mm, y0_mm : ndarray
        The true camera's parameters (thermal drift).
    """

    index: NDArray[np.int64]
    t_s: NDArray[np.float64]
    jd_tt1: NDArray[np.float64]
    jd_tt2: NDArray[np.float64]
    position_km: NDArray[np.float64]
    velocity_km_s: NDArray[np.float64]
    phase_deg: NDArray[np.float64]
    q_cam_true: NDArray[np.float64]
    q_cam_nominal: NDArray[np.float64]
    rate_true_rad_s: NDArray[np.float64]
    rate_measured_rad_s: NDArray[np.float64]
    rate_commanded_rad_s: NDArray[np.float64]
    sun_direction: NDArray[np.float64]
    moon_direction: NDArray[np.float64]
    sun_angle_deg: NDArray[np.float64]
    moon_angle_deg: NDArray[np.float64]
    earth_limb_angle_deg: NDArray[np.float64]
    sun_mag: NDArray[np.float64]
    moon_mag: NDArray[np.float64]
    excluded_bits: NDArray[np.int8]
    rate_exceeded: NDArray[np.bool_]
    f_mm: NDArray[np.float64]
    x0_mm: NDArray[np.float64]
    y0_mm: NDArray[np.float64]

    @property
    def attitude_true(self) -> Rotation:
        return Rotation.from_quat(self.q_cam_true)

    @property
    def attitude_nominal(self) -> Rotation:
        return Rotation.from_quat(self.q_cam_nominal)

    @property
    def boresight(self) -> NDArray[np.float64]:
        """True boresight unit vectors (ICRS), shape (N, 3)."""
        return self.attitude_true.as_matrix()[:, 2, :]

    def times(self):
        """Frame times as an astropy ``Time`` (TT scale)."""
        from astropy.time import Time

        return Time(self.jd_tt1, self.jd_tt2, format="jd", scale="tt")

    def observer(self):
        """The spacecraft as a :class:`startrack.sky.Observer`, one state per frame."""
        from startrack.sky import Observer

        return Observer(
            time=self.times(),
            gcrs_position_km=self.position_km,
            gcrs_velocity_km_s=self.velocity_km_s,
        )

    def excluded_by(self, i: int) -> list[str]:
        """Names of the bodies excluding frame ``i`` of this timeline."""
        bits = int(self.excluded_bits[i])
        return [name for name, bit in EXCLUSION_BITS.items() if bits & bit]

    def rate(self, source: str) -> NDArray[np.float64] | None:
        """The rates that propagate the tracking prior (``measured``, ``commanded``, ``none``)."""
        if source == "measured":
            return self.rate_measured_rad_s
        if source == "commanded":
            return self.rate_commanded_rad_s
        return None


def _orbit_function(scenario: Any, jd_utc: tuple[float, float], jd_tt: tuple[float, float]):
    """``t_s -> OrbitState`` of the scenario's orbit (seconds from the start)."""
    from startrack.scenario.orbit import TleOrbit

    orbit = scenario.orbit
    if isinstance(orbit, TleOrbit):

        def state(t_s: NDArray):
            t = np.atleast_1d(t_s) / _DAY_S
            return orbit.state_at(jd_utc[0], jd_utc[1] + t, jd_tt[0], jd_tt[1] + t)

        return state
    offset = float(scenario.orbit_offset_s)
    return lambda t_s: orbit.state(np.atleast_1d(t_s) + offset)


def start_jd(scenario: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """Two-part UTC and TT Julian dates of the scenario start."""
    from startrack.sky.timescale import as_time

    start = as_time(scenario.time.start_utc)
    return (float(start.utc.jd1), float(start.utc.jd2)), (float(start.tt.jd1), float(start.tt.jd2))


def build_timeline(scenario: Any, *, n_frames: int | None = None) -> Timeline:
    """The truth of the scenario's frames (all, or the first ``n_frames``).

    Parameters
    ----------
    scenario : Scenario
    n_frames : int, optional
        Only the first frames (quick looks); default all.

    Returns
    -------
    Timeline
    """
    from startrack.scenario.jitter import exposure_jitter
    from startrack.scenario.laws import LawContext
    from startrack.sky.bodies import body_magnitude
    from startrack.sky.ephemeris import solar_system
    from startrack.sky.exclusion import exclusion

    t = scenario.time.t_s()
    if n_frames is not None:
        t = t[: int(n_frames)]
    n = t.size
    jd_utc, jd_tt = start_jd(scenario)
    orbit = _orbit_function(scenario, jd_utc, jd_tt)
    state = orbit(t)
    tt1 = np.full(n, jd_tt[0])
    tt2 = jd_tt[1] + t / _DAY_S
    from astropy.time import Time

    bodies = solar_system(
        Time(tt1, tt2, format="jd", scale="tt"),
        bodies=("sun", "moon"),
        gcrs_position_km=state.position_km,
        gcrs_velocity_km_s=state.velocity_km_s,
    )
    sun, moon = bodies["sun"].direction, bodies["moon"].direction
    sensor = scenario.sensor
    mount = sensor.r_body_from_sensor
    ctx = LawContext(orbit=orbit, sun_direction=sun, r_body_from_sensor=mount)
    law = scenario.attitude.law
    body_law = law.body_attitude(t, ctx)
    rate_law_body = law.body_rate_rad_s(t, ctx)
    att = scenario.attitude
    streams = np.random.SeedSequence(int(scenario.seed)).spawn(2)
    if att.jitter_rate_psd_rad2_per_s2_per_hz > 0:
        theta, jitter_rate = exposure_jitter(
            t,
            exposure_s=sensor.exposure_s,
            psd_rad2_per_s2_per_hz=att.jitter_rate_psd_rad2_per_s2_per_hz,
            correlation_s=att.jitter_correlation_s,
            rng=np.random.default_rng(streams[0]),
        )
        body_true = Rotation.from_rotvec(-theta) * body_law
    else:
        jitter_rate = np.zeros((n, 3))
        body_true = body_law
    sensor_from_body = mount.inv()
    cam_nominal = sensor_from_body * body_true
    cam_true = sensor.misalignment * cam_nominal
    rate_true = sensor.misalignment.apply(sensor_from_body.apply(rate_law_body + jitter_rate))
    rate_cmd = sensor_from_body.apply(rate_law_body)
    gyro = math.radians(scenario.gyro_noise_deg_per_s)
    rate_meas = rate_true + gyro * np.random.default_rng(streams[1]).standard_normal((n, 3))
    boresight = cam_true.as_matrix()[:, 2, :]
    ex = exclusion(
        boresight,
        sun_direction=sun,
        moon_direction=moon,
        observer_gcrs_position_km=state.position_km,
        angles=sensor.exclusion,
    )
    bits = np.array(
        [sum(EXCLUSION_BITS[name] for name in names) for names in ex.excluded], dtype=np.int8
    ).reshape(n)
    cam = sensor.camera
    drift = scenario.thermal.offsets_mm(t, orbit_period_s=scenario.orbit_period_s)
    rate_norm = np.degrees(np.linalg.norm(rate_true, axis=1))

    def base(name: str) -> NDArray:
        return np.full(n, float(getattr(cam, name, math.nan)))

    return Timeline(
        index=np.arange(n, dtype=np.int64),
        t_s=t,
        jd_tt1=tt1,
        jd_tt2=tt2,
        position_km=state.position_km,
        velocity_km_s=state.velocity_km_s,
        phase_deg=state.argument_of_latitude_deg,
        q_cam_true=cam_true.as_quat().reshape(n, 4),
        q_cam_nominal=cam_nominal.as_quat().reshape(n, 4),
        rate_true_rad_s=rate_true,
        rate_measured_rad_s=rate_meas,
        rate_commanded_rad_s=rate_cmd,
        sun_direction=sun,
        moon_direction=moon,
        sun_angle_deg=np.degrees(ex.sun_angle_rad),
        moon_angle_deg=np.degrees(ex.moon_angle_rad),
        earth_limb_angle_deg=np.degrees(ex.earth_limb_angle_rad),
        sun_mag=body_magnitude(bodies["sun"]),
        moon_mag=body_magnitude(bodies["moon"]),
        excluded_bits=bits,
        rate_exceeded=rate_norm > sensor.max_rate_deg_per_s,
        f_mm=base("f_mm") + drift["f_mm"],
        x0_mm=base("x0_mm") + drift["x0_mm"],
        y0_mm=base("y0_mm") + drift["y0_mm"],
    )
