"""Rendered frames as a source (``sim`` specs): the one simulated-frame source.

:class:`SimulatedSource` renders frame after frame with
:func:`startrack.render.render_frame` while the attitude follows an
:class:`AttitudeProfile`: random (uniform over SO(3), a new attitude per
frame), fixed, slewing at a constant angular rate in the camera frame, or
read from a table.  The slew uses the renderer's own convention
(:func:`startrack.render.attitude_at`: ``R(t) = Rot(-w t) R(0)``) and passes
the same rate to the renderer, so each frame is smeared along the path it
moves.  ``startrack run --source sim``, ``startrack dataset`` and the camera
emulator all take their frames from it; its options are those of
:mod:`startrack.hardware.sim_options`.

Randomness is keyed by frame index (``docs/conventions.md``): frame ``i``'s
stream is ``SeedSequence(seed, spawn_key=(i,))`` (equal to
``SeedSequence(seed).spawn(n)[i]``), spawned into three children in this
order: attitude, varied parameters, pixel noise.  The sensor's fixed pattern
comes from ``seed`` alone.  A frame's pixels therefore do not depend on the
worker count, the order frames are made in, or on resumption:
``source.frame(i)`` is the same however many frames came before.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from startrack.checks import check_finite
from startrack.errors import ConfigError
from startrack.hardware.sim_options import (
    OBSERVER_OPTIONS,
    PROFILE_OPTIONS,
    camera_field_names,
    check_vary,
    convert_sim_options,
    render_config,
)
from startrack.hardware.source import BaseSource

__all__ = [
    "PROFILE_KINDS",
    "AttitudeProfile",
    "FramePlan",
    "SimulatedSource",
    "load_attitudes",
]

PROFILE_KINDS = ("random", "fixed", "slew", "table")
_JULIAN_YEAR_S = 365.25 * 86400.0
_DEFAULT_EPOCH_JYEAR = 2026.0
# Child streams of a frame's SeedSequence, in spawn order.
_STREAMS = ("attitude", "vary", "noise")


@dataclass(frozen=True, kw_only=True)
class AttitudeProfile:
    """How the boresight moves from frame to frame.

    Attributes
    ----------
    kind : {"random", "fixed", "slew", "table"}
        ``random``: uniform over SO(3), drawn per frame (default); ``fixed``:
        ``ra_deg, dec_deg, roll_deg``; ``slew``: from there at
        ``rate_deg_per_s``; ``table``: row ``i`` of ``table`` for frame ``i``.
    ra_deg, dec_deg, roll_deg : float
        The attitude (fixed) or the starting attitude (slew); default Orion's belt.
    rate_deg_per_s : (3,) floats
        Angular rate in the camera frame (slew only), deg/s.
    table : tuple of (ra_deg, dec_deg, roll_deg), optional
        One attitude per frame (``table`` only; see :func:`load_attitudes`).
    """

    kind: str = "random"
    ra_deg: float = 83.8
    dec_deg: float = -1.2
    roll_deg: float = 0.0
    rate_deg_per_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    table: tuple[tuple[float, float, float], ...] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in PROFILE_KINDS:
            raise ConfigError(
                f"attitude profile {self.kind!r} unknown; allowed: {', '.join(PROFILE_KINDS)}"
            )
        rate = tuple(float(v) for v in self.rate_deg_per_s)
        if len(rate) != 3 or not all(np.isfinite(rate)):
            raise ConfigError(f"rate_deg_per_s must be 3 finite numbers, got {rate}")
        object.__setattr__(self, "rate_deg_per_s", rate)
        if not -90.0 <= self.dec_deg <= 90.0:
            raise ConfigError(f"dec_deg must be in [-90, 90], got {self.dec_deg}")
        if (self.kind == "table") != (self.table is not None):
            raise ConfigError("an attitude table goes with profile 'table' (attitudes=FILE)")
        if self.table is not None:
            rows = tuple(tuple(float(v) for v in row) for row in self.table)
            if not rows or any(len(r) != 3 for r in rows):
                raise ConfigError("an attitude table needs rows of (ra_deg, dec_deg, roll_deg)")
            object.__setattr__(self, "table", rows)

    def attitude(
        self, t_s: float, *, index: int = 0, rng: np.random.Generator | int | None = None
    ) -> Rotation:
        """``R_cam_from_icrs`` of frame ``index``, ``t_s`` seconds after the first frame."""
        from startrack.attitude import from_radec_roll

        if self.kind == "random":
            return Rotation.random(rng=np.random.default_rng(rng))
        if self.kind == "table":
            if not 0 <= index < len(self.table):
                raise ConfigError(f"frame {index}: the attitude table has {len(self.table)} rows")
            return from_radec_roll(*self.table[index])
        start = from_radec_roll(self.ra_deg, self.dec_deg, self.roll_deg)
        if self.kind == "fixed":
            return start
        from startrack.render import attitude_at

        return attitude_at(start, np.radians(self.rate_deg_per_s), float(t_s))

    @property
    def smear_rate_deg_per_s(self) -> tuple[float, float, float] | None:
        """The rate that smears each frame (the slew's), or None."""
        return self.rate_deg_per_s if self.kind == "slew" else None


@dataclass(frozen=True, kw_only=True, eq=False)
class FramePlan:
    """What frame ``index`` of a simulated sequence is, before it is rendered.

    Attributes
    ----------
    index : int
    t_s : float
        Time after the first frame, s.
    camera : Camera
        The camera of this frame (with the ``vary`` draws applied).
    attitude : Rotation
        ``R_cam_from_icrs`` at mid-exposure.
    settings : dict
        Flat render settings of this frame (with the ``vary`` draws applied).
    vary : dict
        The values drawn for the varied parameters.
    noise_seed : numpy.random.SeedSequence
        The stream of the frame's pixel noise.
    observer : Observer or None
        The frame's observer (time ``time + t_s`` and the spacecraft's state)
        when the sequence has a ``time``; None: catalog directions.
    """

    index: int
    t_s: float
    camera: Any
    attitude: Rotation
    settings: dict[str, Any]
    vary: dict[str, float]
    noise_seed: np.random.SeedSequence
    observer: Any = None


class SimulatedSource(BaseSource):
    """Rendered frames over an attitude profile (``sim[?options]``).

    Parameters
    ----------
    camera : Camera, optional
        The true camera (default: the seed sensor, :meth:`Camera.seed_default`).
    profile : AttitudeProfile, optional
        Default: random attitudes.
    count : int, optional
        Number of frames (default: endless).
    interval_s : float
        Time between frames (drives the slew, the epochs and timestamps), s (default 1).
    exposure_s, epoch_jyear, noiseless : optional
        Shorthands for the render settings of the same names (default 0.1 s,
        J2026.0 for the first frame, False).
    settings : mapping, optional
        Flat render settings (:func:`~startrack.hardware.sim_options.render_setting_names`).
    vary : sequence of (name, lo, hi)
        Camera fields or render settings drawn uniformly in ``[lo, hi]`` per frame.
    catalog : Catalog, optional
        Default: Hipparcos-2 to the magnitude limit.
    rng : int, SeedSequence or None
        Seed of the whole sequence (``seed`` in specs).
    sensor_seed : int, optional
        Which physical sensor (fixed pattern); default the seed when it is an
        int, else 0.
    time : str or astropy.time.Time, optional
        Mid-exposure UTC of frame 0; frame ``i`` is at ``time + i *
        interval_s``.  With it stars are drawn at their apparent directions
        (aberration) and the frames' timestamps are these times.
    observer_velocity_km_s, observer_position_km : (3,) floats, optional
        Spacecraft velocity (km/s) and position (km) relative to Earth's
        centre, GCRS axes, the same for every frame (they need ``time``).

    Spec options: see :mod:`startrack.hardware.sim_options`.
    """

    name = "sim"

    def __init__(
        self,
        camera: Any = None,
        *,
        profile: AttitudeProfile | None = None,
        count: int | None = None,
        interval_s: float = 1.0,
        exposure_s: float | None = None,
        epoch_jyear: float | None = None,
        noiseless: bool | None = None,
        settings: Mapping[str, Any] | None = None,
        vary: Sequence[tuple[str, float, float]] = (),
        catalog: Any = None,
        rng: int | np.random.SeedSequence | None = None,
        sensor_seed: int | None = None,
        time: Any = None,
        observer_velocity_km_s: Sequence[float] | None = None,
        observer_position_km: Sequence[float] | None = None,
    ) -> None:
        super().__init__(count=count)
        from startrack.sky import Observer

        # Frame 0's observer (checked now); frame i's is at time + i * interval_s.
        self.observer = Observer(
            time=time,
            gcrs_position_km=observer_position_km,
            gcrs_velocity_km_s=observer_velocity_km_s,
        )
        if self.observer.n_frames is not None:
            raise ConfigError("the simulated source takes one time, position and velocity")
        from startrack.camera import Camera

        self.camera = Camera.seed_default() if camera is None else camera
        self.profile = AttitudeProfile() if profile is None else profile
        self.interval_s = check_finite("interval_s", interval_s, low=0.0)
        merged = dict(settings or {})
        for key, value in (
            ("exposure_s", exposure_s),
            ("epoch_jyear", epoch_jyear),
            ("noiseless", noiseless),
        ):
            if value is not None:
                merged[key] = value
        self.settings = merged
        self.vary = check_vary(vary, self.camera)
        smear = [f"rate_{a}_deg_per_s" for a in "xyz" if f"rate_{a}_deg_per_s" in merged]
        smear += [n for n, _, _ in self.vary if n.startswith("rate_")]
        if self.profile.kind == "slew" and smear:
            raise ConfigError(
                f"{smear[0]} smears frames without moving them; a slew's rate is "
                "rate_deg_per_s=WX,WY,WZ (it moves and smears): give one of the two"
            )
        self._catalog = catalog
        if isinstance(rng, np.random.Generator):
            raise ConfigError("SimulatedSource needs an int seed or SeedSequence, not a Generator")
        seed_seq = rng if isinstance(rng, np.random.SeedSequence) else np.random.SeedSequence(rng)
        self._seed = seed_seq
        if sensor_seed is None:
            sensor_seed = int(rng) if isinstance(rng, (int, np.integer)) else 0
        self.sensor_seed = int(sensor_seed)
        # The base configuration, built (and validated) once; frames with
        # varied render settings build their own.
        self._base = render_config(self.camera, merged, sensor_seed=self.sensor_seed)
        self._start_unix: dict[float, float] = {}
        self.name = f"sim:{self.profile.kind}"

    @property
    def exposure_s(self) -> float:
        """Exposure of the frames (before ``vary``), s."""
        return float(self._base[0].exposure_s)

    @property
    def gain_e_per_adu(self) -> float:
        """Conversion gain of the frames (before ``vary``), e-/ADU."""
        return float(self._base[0].detector.gain_e_per_adu)

    @property
    def epoch_jyear(self) -> float:
        """Epoch of the first frame (before ``vary``), Julian year (the ``time``'s with one)."""
        epoch = self.settings.get("epoch_jyear")
        if epoch is None and self.observer.has_time:
            return float(self.observer.epoch_jyear)
        return _DEFAULT_EPOCH_JYEAR if epoch is None else float(epoch)

    @classmethod
    def from_options(
        cls,
        target: str,
        options: Mapping[str, Any],
        *,
        camera: Any = None,
        rng: Any = None,
        vary: Sequence[tuple[str, float, float]] = (),
        catalog: Any = None,
        attitude_table: Sequence[tuple[float, float, float]] | None = None,
    ) -> SimulatedSource:
        """Build from ``key=value`` options (a ``sim?...`` spec, ``--set``, a manifest).

        ``profile`` defaults to ``slew`` when a rate is given, ``table`` with
        ``attitudes=FILE`` (or ``attitude_table``, rows already read),
        ``fixed`` when ``ra_deg``, ``dec_deg`` or ``roll_deg`` is given, else
        ``random``.  ``seed`` overrides ``rng``.
        """
        opts = convert_sim_options(options)
        profile_kw = {k: opts.pop(k) for k in list(opts) if k in PROFILE_OPTIONS}
        seed = opts.pop("seed", rng)
        timing = {"count": opts.pop("count", None), "interval_s": profile_kw.pop("interval_s", 1)}
        observer_kw = {k: opts.pop(k) for k in list(opts) if k in OBSERVER_OPTIONS}
        if attitude_table is not None:
            if "attitudes" in profile_kw:
                raise ConfigError("sim: attitudes=FILE and an attitude table: give one")
            profile_kw["attitude_table"] = attitude_table
        kw = {"settings": opts, "vary": vary, "catalog": catalog, "rng": seed}
        return cls(camera, profile=_profile(profile_kw), **timing, **observer_kw, **kw)

    def with_settings(self, **overrides: Any) -> SimulatedSource:
        """The same sequence rendered with other render settings.

        The copy keeps the camera, attitude profile, count, interval,
        ``vary``, catalog, seed and sensor, so frame ``i`` of the copy has
        the attitude, varied draws and noise stream of frame ``i`` here; only
        the settings named change (e.g. ``exposure_s``, ``gain_e_per_adu``:
        what a camera's SET_EXPOSURE and SET_GAIN change).

        Parameters
        ----------
        **overrides
            Flat render settings
            (:func:`~startrack.hardware.sim_options.render_setting_names`).

        Returns
        -------
        SimulatedSource

        Raises
        ------
        ConfigError
            An unknown setting, a bad value, or a setting that ``vary`` draws
            per frame (it would not be the value asked for).
        """
        varied = sorted(set(overrides) & {name for name, _, _ in self.vary})
        if varied:
            raise ConfigError(
                f"{', '.join(varied)} is drawn per frame (vary); it cannot be overridden"
            )
        return SimulatedSource(
            self.camera,
            profile=self.profile,
            count=self.count,
            interval_s=self.interval_s,
            settings={**self.settings, **overrides},
            vary=self.vary,
            catalog=self._catalog,
            rng=self._seed,
            sensor_seed=self.sensor_seed,
        )

    # ------------------------------------------------------------------ frames
    def plan(self, index: int) -> FramePlan:
        """Camera, attitude, settings and noise stream of frame ``index`` (a pure function)."""
        i = int(index)
        if i < 0:
            raise ConfigError(f"frame index must be >= 0, got {index}")
        base = self._seed
        att_ss, vary_ss, noise_ss = (
            np.random.SeedSequence(base.entropy, spawn_key=(*base.spawn_key, i, k))
            for k in range(len(_STREAMS))
        )
        t_s = i * self.interval_s
        attitude = self.profile.attitude(t_s, index=i, rng=np.random.default_rng(att_ss))
        vary_rng = np.random.default_rng(vary_ss)
        drawn = {name: float(vary_rng.uniform(lo, hi)) for name, lo, hi in self.vary}
        cam_fields = camera_field_names(self.camera)
        cam_changes = {k: v for k, v in drawn.items() if k in cam_fields}
        camera = self.camera.replace(**cam_changes) if cam_changes else self.camera
        settings = dict(self.settings)
        settings.update({k: v for k, v in drawn.items() if k not in cam_fields})
        return FramePlan(
            index=i,
            t_s=t_s,
            camera=camera,
            attitude=attitude,
            settings=settings,
            vary=drawn,
            noise_seed=noise_ss,
            observer=self._observer(t_s),
        )

    def _observer(self, t_s: float) -> Any:
        """The observer of the frame ``t_s`` after frame 0 (None without a time)."""
        return self.observer.later(t_s) if self.observer.has_time else None

    def render(self, plan: FramePlan) -> Any:
        """Render a :class:`FramePlan` (see :meth:`frame`)."""
        from startrack.render import render_frame

        if plan.vary or plan.camera is not self.camera:
            config, keywords = render_config(
                plan.camera, plan.settings, sensor_seed=self.sensor_seed
            )
        else:
            config, keywords = self._base
        epoch0 = keywords["epoch_jyear"]
        smear = self.profile.smear_rate_deg_per_s or keywords["rate_deg_per_s"]
        if plan.observer is not None:
            # The frame time gives the timestamp and (unless set) the epoch.
            epoch = None if epoch0 is None else float(epoch0) + plan.t_s / _JULIAN_YEAR_S
            timing = {"epoch_jyear": epoch, "observer": plan.observer}
        else:
            epoch0 = _DEFAULT_EPOCH_JYEAR if epoch0 is None else float(epoch0)
            timing = {
                "epoch_jyear": epoch0 + plan.t_s / _JULIAN_YEAR_S,
                "timestamp": self._timestamp(epoch0, plan.t_s),
            }
        frame = render_frame(
            plan.camera,
            plan.attitude,
            config=config,
            catalog=self._catalog,
            rate_deg_per_s=smear,
            noiseless=keywords["noiseless"],
            rng=np.random.default_rng(plan.noise_seed),
            **timing,
        )
        meta = dict(frame.meta)
        meta.update(
            {"source": "sim", "index": plan.index, "profile": self.profile.kind, "t_s": plan.t_s}
        )
        if plan.vary:
            meta["vary"] = dict(plan.vary)
        return frame.replace(meta=meta)

    def frame(self, index: int) -> Any:
        """Frame ``index`` of the sequence (independent of any other frame)."""
        return self.render(self.plan(index))

    def _timestamp(self, epoch0: float, t_s: float) -> str:
        """Mid-exposure UTC: the first frame's epoch (TT Julian year, by astropy) + ``t_s``."""
        from astropy.time import Time

        from startrack.hardware._frame import iso_utc

        start = self._start_unix.get(epoch0)
        if start is None:
            start = float(Time(epoch0, format="jyear", scale="tt").utc.unix)
            if epoch0 == self.epoch_jyear:  # cache the sequence's own epoch only
                self._start_unix[epoch0] = start
        return iso_utc(start + t_s)

    def _frames(self) -> Iterator[Any]:
        i = 0
        while True:
            yield self.frame(i)
            i += 1


def _profile(kw: dict[str, Any]) -> AttitudeProfile:
    """The profile named by spec options (see :meth:`SimulatedSource.from_options`)."""
    table = kw.pop("attitude_table", None)
    if "attitudes" in kw:
        table = load_attitudes(kw.pop("attitudes"))
    if "profile" in kw:
        kind = kw.pop("profile")
    elif "rate_deg_per_s" in kw:
        kind = "slew"
    elif table is not None:
        kind = "table"
    elif kw:
        kind = "fixed"
    else:
        kind = "random"
    takes = {
        "random": set(),
        "fixed": {"ra_deg", "dec_deg", "roll_deg"},
        "slew": {"ra_deg", "dec_deg", "roll_deg", "rate_deg_per_s"},
        "table": set(),
    }.get(kind, set(kw))
    extra = sorted(set(kw) - takes)
    if extra:
        raise ConfigError(
            f"sim: profile={kind} takes no {', '.join(extra)} "
            "(ra_deg/dec_deg/roll_deg: fixed or slew; rate_deg_per_s: slew)"
        )
    if (kind == "table") != (table is not None):
        raise ConfigError("sim: attitudes=FILE goes with profile=table (the default with it)")
    return AttitudeProfile(kind=kind, table=table, **kw)


def load_attitudes(path: str | Path) -> tuple[tuple[float, float, float], ...]:
    """Read attitudes (one per frame) from a CSV/ECSV table or a JSON file.

    A table needs columns ``ra_deg, dec_deg`` (``roll_deg`` optional, default
    0) or ``qx, qy, qz, qw``; JSON is a list of objects with ``ra_deg,
    dec_deg[, roll_deg]`` or ``q_cam_from_icrs_xyzw`` (optionally under an
    ``"attitudes"`` key).

    Returns
    -------
    tuple of (ra_deg, dec_deg, roll_deg)

    Raises
    ------
    ConfigError
        A missing or malformed file, or an attitude out of range.
    """
    from startrack.attitude import from_radec_roll

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"attitude file not found: {path}")
    try:
        rows = _json_attitudes(path) if path.suffix.lower() == ".json" else _table_attitudes(path)
    except ConfigError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: malformed attitude file ({exc})") from None
    if not rows:
        raise ConfigError(f"{path}: no attitudes in the file")
    # Validate every row now (dec range, finiteness) rather than in a worker.
    for row in rows:
        from_radec_roll(*row)
    return tuple((float(a), float(b), float(c)) for a, b, c in rows)


def _json_attitudes(path: Path) -> list[tuple[float, float, float]]:
    from startrack.attitude import to_radec_roll

    data = json.loads(path.read_text(encoding="utf-8"))
    if isinstance(data, dict):
        data = data.get("attitudes", data.get("frames"))
    if not isinstance(data, list):
        raise ConfigError(f"{path}: expected a JSON list of attitudes")
    rows = []
    for rec in data:
        if "q_cam_from_icrs_xyzw" in rec:
            rows.append(to_radec_roll(Rotation.from_quat(np.asarray(rec["q_cam_from_icrs_xyzw"]))))
        else:
            rows.append(
                (float(rec["ra_deg"]), float(rec["dec_deg"]), float(rec.get("roll_deg", 0)))
            )
    return rows


def _table_attitudes(path: Path) -> list[tuple[float, float, float]]:
    from astropy.table import Table

    from startrack.attitude import to_radec_roll

    fmt = "ascii.ecsv" if path.suffix.lower() == ".ecsv" else "ascii.csv"
    table = Table.read(path, format=fmt)
    names = set(table.colnames)
    if {"ra_deg", "dec_deg"} <= names:
        roll = table["roll_deg"] if "roll_deg" in names else np.zeros(len(table))
        return [
            (float(r), float(d), float(o))
            for r, d, o in zip(table["ra_deg"], table["dec_deg"], roll, strict=True)
        ]
    if {"qx", "qy", "qz", "qw"} <= names:
        q = np.stack([np.asarray(table[c], float) for c in ("qx", "qy", "qz", "qw")], -1)
        ra, dec, roll = (np.atleast_1d(v) for v in to_radec_roll(Rotation.from_quat(q)))
        return list(zip(ra, dec, roll, strict=True))
    raise ConfigError(
        f"{path}: needs columns ra_deg, dec_deg[, roll_deg] or qx, qy, qz, qw; "
        f"found {', '.join(table.colnames)}"
    )
