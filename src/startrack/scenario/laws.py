"""Attitude laws: the body (or sensor) attitude and body rate at every frame time.

Every law gives ``R_body_from_icrs`` (a scipy ``Rotation`` stack: ICRS
vectors into body axes) and the body angular velocity in body axes (rad/s).
Rotations move as the renderer's slew does (``docs/conventions.md``): a frame
turning at ``w`` (its own axes) has ``R(t) = Rot(-w t) R(0)``.

* ``inertial``: a fixed ``(ra_deg, dec_deg, roll_deg)`` attitude;
* ``nadir``: LVLH, body +z to the Earth's centre, +x along the velocity (in
  the orbit plane, perpendicular to +z), +y completing (``-h``, the negative
  orbit normal);
* ``sun-pointing``: a body axis (default +z) at the Sun, a second body axis
  (default +x) toward a target (ecliptic north by default) as far as it can;
* ``slew``: from a start attitude, an eigen-axis rotation at a constant rate
  (to an end attitude and held there, or about a given axis without end);
* ``spin``: constant rate about a fixed axis from a start attitude;
* ``file``: a table of time and quaternion, interpolated by ``Slerp``.

``frame = "sensor"`` (default for ``inertial``, ``slew``, ``spin`` and
``file``) means the angles, axes and quaternions are those of the star
tracker (``R_cam_from_icrs`` of the boresight convention); the body follows
through the nominal mount, ``R_body_from_icrs = R_body_from_sensor R_cam_from_icrs``.
``frame = "body"`` means they are the body's own.

Rates are analytic for the fixed-rate laws and central differences over
+-0.05 s of the attitude for ``nadir``, ``sun-pointing`` and ``file`` (the
Sun's own apparent motion, 1e-7 rad/s, is left out of ``sun-pointing``'s rate).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.errors import ConfigError

__all__ = [
    "LAWS",
    "AttitudeLaw",
    "FileLaw",
    "InertialLaw",
    "LawContext",
    "NadirLaw",
    "SlewLaw",
    "SpinLaw",
    "SunPointingLaw",
    "lvlh_from_state",
    "triad",
]

#: Law names of the ``[attitude] law`` key.
LAWS = ("inertial", "nadir", "sun-pointing", "slew", "spin", "file")
FRAMES = ("sensor", "body")
_RATE_STEP_S = 0.05
# Ecliptic north in ICRS (obliquity 23.4392911 deg, IAU 2006 at J2000).
_EPS = math.radians(23.4392911)
_TARGETS = {
    "ecliptic_north": np.array([0.0, -math.sin(_EPS), math.cos(_EPS)]),
    "celestial_north": np.array([0.0, 0.0, 1.0]),
}


@dataclass(frozen=True, eq=False)
class LawContext:
    """What a law may need besides time.

    Attributes
    ----------
    orbit : callable
        ``orbit(t_s) -> OrbitState`` (GCRS position and velocity).
    sun_direction : ndarray, shape (T, 3) or None
        Apparent Sun directions at the frame times (sun-pointing).
    r_body_from_sensor : Rotation
        The nominal mount.
    """

    orbit: Callable[[NDArray], Any]
    sun_direction: NDArray[np.float64] | None
    r_body_from_sensor: Rotation


def _unit(v: Any, name: str) -> NDArray[np.float64]:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.linalg.norm(arr) == 0:
        raise ConfigError(f"attitude {name} must be 3 finite numbers, not all zero; got {v!r}")
    return arr / np.linalg.norm(arr)


def triad(body_a: NDArray, body_b: NDArray, ref_a: NDArray, ref_b: NDArray) -> NDArray[np.float64]:
    """``R_body_from_ref`` (T, 3, 3): ``ref_a`` onto ``body_a`` exactly, ``ref_b`` near ``body_b``.

    The TRIAD algorithm (Black 1964); ``ref_*`` have shape (T, 3) or (3,).
    """

    def frame(a: NDArray, b: NDArray) -> NDArray:
        a = a / np.linalg.norm(a, axis=-1, keepdims=True)
        c = np.cross(a, b)
        norm = np.linalg.norm(c, axis=-1, keepdims=True)
        if np.any(norm < 1e-9):
            raise ConfigError(
                "attitude law: the secondary target is parallel to the primary direction; "
                "choose another secondary_target or secondary_axis_body"
            )
        c = c / norm
        return np.stack([a, c, np.cross(a, c)], axis=-1)  # columns

    mb = frame(np.broadcast_to(body_a, np.shape(ref_a)), np.broadcast_to(body_b, np.shape(ref_a)))
    mr = frame(ref_a, np.broadcast_to(ref_b, np.shape(ref_a)))
    return np.einsum("...ij,...kj->...ik", mb, mr)


def lvlh_from_state(position_km: NDArray, velocity_km_s: NDArray) -> NDArray[np.float64]:
    """``R_lvlh_from_gcrs`` (T, 3, 3): rows +x along-track, +y = -h, +z to the Earth's centre."""
    z = -position_km / np.linalg.norm(position_km, axis=-1, keepdims=True)
    h = np.cross(position_km, velocity_km_s)
    y = -h / np.linalg.norm(h, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-2)


@dataclass(frozen=True, kw_only=True)
class AttitudeLaw:
    """Base of the laws: ``R_body_from_icrs`` and the body rate at frame times."""

    def _sensor_attitude(self, t_s: NDArray, ctx: LawContext) -> Rotation:  # pragma: no cover
        raise NotImplementedError

    def body_attitude(self, t_s: NDArray, ctx: LawContext) -> Rotation:
        """``R_body_from_icrs`` at ``t_s`` (seconds from the scenario start)."""
        return ctx.r_body_from_sensor * self._sensor_attitude(t_s, ctx)

    def body_rate_rad_s(self, t_s: NDArray, ctx: LawContext) -> NDArray[np.float64]:
        """Body angular velocity in body axes, rad/s, shape (T, 3) (central differences)."""
        h = _RATE_STEP_S
        after = self.body_attitude(t_s + h, ctx)
        before = self.body_attitude(t_s - h, ctx)
        return -(after * before.inv()).as_rotvec().reshape(-1, 3) / (2.0 * h)


def _frame_check(frame: str) -> None:
    if frame not in FRAMES:
        raise ConfigError(f"attitude frame {frame!r} unknown; allowed: {', '.join(FRAMES)}")


@dataclass(frozen=True, kw_only=True)
class _Fixed(AttitudeLaw):
    """Shared: a start attitude given as boresight angles in the sensor or body frame."""

    ra_deg: float = 0.0
    dec_deg: float = 0.0
    roll_deg: float = 0.0
    frame: str = "sensor"

    def __post_init__(self) -> None:
        _frame_check(self.frame)
        for name in ("ra_deg", "dec_deg", "roll_deg"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ConfigError(f"attitude {name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if not -90.0 <= self.dec_deg <= 90.0:
            raise ConfigError(f"attitude dec_deg must be in [-90, 90], got {self.dec_deg}")

    def _start(self) -> Rotation:
        from startrack.attitude import from_radec_roll

        return from_radec_roll(self.ra_deg, self.dec_deg, self.roll_deg)

    def _own(self, t_s: NDArray) -> tuple[Rotation, NDArray]:  # pragma: no cover
        raise NotImplementedError

    def body_attitude(self, t_s: NDArray, ctx: LawContext) -> Rotation:
        own, _ = self._own(np.atleast_1d(t_s))
        return ctx.r_body_from_sensor * own if self.frame == "sensor" else own

    def body_rate_rad_s(self, t_s: NDArray, ctx: LawContext) -> NDArray[np.float64]:
        _, rate = self._own(np.atleast_1d(t_s))
        return ctx.r_body_from_sensor.apply(rate) if self.frame == "sensor" else rate


@dataclass(frozen=True, kw_only=True)
class InertialLaw(_Fixed):
    """A fixed attitude ``(ra_deg, dec_deg, roll_deg)`` of the sensor (or body)."""

    def _own(self, t_s: NDArray) -> tuple[Rotation, NDArray]:
        n = t_s.size
        q = np.broadcast_to(self._start().as_quat(), (n, 4))
        return Rotation.from_quat(q), np.zeros((n, 3))


@dataclass(frozen=True, kw_only=True)
class SpinLaw(_Fixed):
    """Constant rate ``rate_deg_per_s`` about ``axis`` (own frame) from the start attitude."""

    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    rate_deg_per_s: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "axis", tuple(_unit(self.axis, "axis")))
        rate = float(self.rate_deg_per_s)
        if not math.isfinite(rate):
            raise ConfigError(f"attitude rate_deg_per_s must be finite, got {rate!r}")
        object.__setattr__(self, "rate_deg_per_s", rate)

    def _own(self, t_s: NDArray) -> tuple[Rotation, NDArray]:
        w = math.radians(self.rate_deg_per_s) * np.asarray(self.axis)
        rot = Rotation.from_rotvec(-np.outer(t_s, w)) * self._start()
        return rot, np.broadcast_to(w, (t_s.size, 3)).copy()


@dataclass(frozen=True, kw_only=True)
class SlewLaw(_Fixed):
    """Eigen-axis slew at ``rate_deg_per_s`` from the start attitude, beginning at ``start_s``.

    With ``to_ra_deg``/``to_dec_deg`` (and ``to_roll_deg``) it turns to that
    attitude and holds it; otherwise it turns about ``axis`` (own frame) without end.
    """

    rate_deg_per_s: float = 0.5
    start_s: float = 0.0
    axis: tuple[float, float, float] | None = None
    to_ra_deg: float | None = None
    to_dec_deg: float | None = None
    to_roll_deg: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        rate = float(self.rate_deg_per_s)
        if not (math.isfinite(rate) and rate >= 0):
            raise ConfigError(f"attitude rate_deg_per_s must be >= 0, got {rate!r}")
        object.__setattr__(self, "rate_deg_per_s", rate)
        if not math.isfinite(float(self.start_s)):
            raise ConfigError(f"attitude start_s must be finite, got {self.start_s!r}")
        has_to = self.to_ra_deg is not None or self.to_dec_deg is not None
        if has_to and self.axis is not None:
            raise ConfigError("attitude slew: give an end attitude (to_ra_deg...) or an axis")
        if has_to and (self.to_ra_deg is None or self.to_dec_deg is None):
            raise ConfigError("attitude slew: an end attitude needs to_ra_deg and to_dec_deg")
        if has_to and not -90.0 <= float(self.to_dec_deg) <= 90.0:
            raise ConfigError(f"attitude to_dec_deg must be in [-90, 90], got {self.to_dec_deg}")
        axis = (1.0, 0.0, 0.0) if self.axis is None and not has_to else self.axis
        if axis is not None:
            object.__setattr__(self, "axis", tuple(_unit(axis, "axis")))

    def _geometry(self) -> tuple[NDArray, float]:
        """Unit axis (own frame) and total angle (rad; inf without an end)."""
        if self.to_ra_deg is None:
            return np.asarray(self.axis), math.inf
        from startrack.attitude import from_radec_roll

        end = from_radec_roll(
            float(self.to_ra_deg), float(self.to_dec_deg), float(self.to_roll_deg or 0.0)
        )
        # R1 = Rot(-w T) R0  =>  w T = -rotvec(R1 R0^T).
        wt = -(end * self._start().inv()).as_rotvec()
        angle = float(np.linalg.norm(wt))
        return (wt / angle if angle > 0 else np.array([1.0, 0, 0])), angle

    @property
    def duration_s(self) -> float:
        """Time the slew takes (inf without an end, or at rate 0), s."""
        _, angle = self._geometry()
        if angle == 0:
            return 0.0
        return angle / math.radians(self.rate_deg_per_s) if self.rate_deg_per_s > 0 else math.inf

    def _own(self, t_s: NDArray) -> tuple[Rotation, NDArray]:
        axis, angle = self._geometry()
        w = math.radians(self.rate_deg_per_s)
        tau = np.clip(t_s - float(self.start_s), 0.0, self.duration_s)
        turned = np.minimum(w * tau, angle)
        rot = Rotation.from_rotvec(-turned[:, None] * axis) * self._start()
        moving = (t_s >= float(self.start_s)) & (t_s < float(self.start_s) + self.duration_s)
        rate = np.where(moving[:, None], w * axis, 0.0)
        return rot, rate


@dataclass(frozen=True, kw_only=True)
class NadirLaw(AttitudeLaw):
    """LVLH: body +z to the Earth's centre, +x along the velocity, +y = -orbit normal."""

    def body_attitude(self, t_s: NDArray, ctx: LawContext) -> Rotation:
        state = ctx.orbit(np.atleast_1d(t_s))
        return Rotation.from_matrix(lvlh_from_state(state.position_km, state.velocity_km_s))


@dataclass(frozen=True, kw_only=True)
class SunPointingLaw(AttitudeLaw):
    """``sun_axis_body`` at the Sun, ``secondary_axis_body`` toward ``secondary_target``.

    ``secondary_target``: ``ecliptic_north`` (default; never parallel to the
    Sun seen from Earth), ``celestial_north`` or ``orbit_normal``.
    """

    sun_axis_body: tuple[float, float, float] = (0.0, 0.0, 1.0)
    secondary_axis_body: tuple[float, float, float] = (1.0, 0.0, 0.0)
    secondary_target: str = "ecliptic_north"

    def __post_init__(self) -> None:
        a = _unit(self.sun_axis_body, "sun_axis_body")
        b = _unit(self.secondary_axis_body, "secondary_axis_body")
        if np.linalg.norm(np.cross(a, b)) < 1e-6:
            raise ConfigError(
                "attitude sun_axis_body and secondary_axis_body must not be parallel"
            )
        object.__setattr__(self, "sun_axis_body", tuple(a))
        object.__setattr__(self, "secondary_axis_body", tuple(b))
        allowed = (*_TARGETS, "orbit_normal")
        if self.secondary_target not in allowed:
            raise ConfigError(
                f"attitude secondary_target {self.secondary_target!r} unknown; "
                f"allowed: {', '.join(allowed)}"
            )

    def body_attitude(self, t_s: NDArray, ctx: LawContext) -> Rotation:
        if ctx.sun_direction is None:
            raise ConfigError("attitude law sun-pointing needs the Sun's direction")
        t = np.atleast_1d(t_s)
        sun = np.asarray(ctx.sun_direction, dtype=np.float64).reshape(-1, 3)
        if len(sun) != t.size:  # the rate's +-h evaluations reuse the frame-time Sun
            sun = np.broadcast_to(sun[0], (t.size, 3)) if len(sun) == 1 else sun
        if self.secondary_target == "orbit_normal":
            state = ctx.orbit(t)
            target = np.cross(state.position_km, state.velocity_km_s)
        else:
            target = np.broadcast_to(_TARGETS[self.secondary_target], (t.size, 3))
        a, b = np.asarray(self.sun_axis_body), np.asarray(self.secondary_axis_body)
        mat = triad(a, b, sun, target)
        return Rotation.from_matrix(mat)


@dataclass(frozen=True, kw_only=True)
class FileLaw(AttitudeLaw):
    """Attitudes from a table: times (s from the start) and scalar-last quaternions.

    The quaternions are ``q_cam_from_icrs_xyzw`` (``frame = "sensor"``) or
    the body's ``R_body_from_icrs`` (``frame = "body"``); between rows the
    attitude is interpolated by ``Slerp``.
    """

    t_s: tuple[float, ...] = field(repr=False, default=())
    q_xyzw: tuple[tuple[float, float, float, float], ...] = field(repr=False, default=())
    frame: str = "sensor"
    path: str = ""

    def __post_init__(self) -> None:
        _frame_check(self.frame)
        t = np.asarray(self.t_s, dtype=np.float64)
        q = np.asarray(self.q_xyzw, dtype=np.float64)
        where = f"attitude file {self.path}" if self.path else "attitude file"
        if t.ndim != 1 or t.size < 2 or q.shape != (t.size, 4):
            raise ConfigError(f"{where}: needs >= 2 rows of time and a quaternion qx, qy, qz, qw")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))) or np.any(np.diff(t) <= 0):
            raise ConfigError(f"{where}: times must be finite and increasing, quaternions finite")
        if np.any(np.linalg.norm(q, axis=1) < 1e-9):
            raise ConfigError(f"{where}: a quaternion is zero")

    def covers(self, t_s: NDArray) -> bool:
        return bool(np.min(t_s) >= self.t_s[0] and np.max(t_s) <= self.t_s[-1])

    def _own(self, t_s: NDArray) -> Rotation:
        from scipy.spatial.transform import Slerp

        t = np.clip(np.atleast_1d(t_s), self.t_s[0], self.t_s[-1])
        return Slerp(np.asarray(self.t_s), Rotation.from_quat(np.asarray(self.q_xyzw)))(t)

    def body_attitude(self, t_s: NDArray, ctx: LawContext) -> Rotation:
        own = self._own(t_s)
        return ctx.r_body_from_sensor * own if self.frame == "sensor" else own
