"""Tracking through a frame sequence: lost-in-space once, then from the propagated prior.

A :class:`Tracker` identifies frames in time order.  The first frame (and
any frame without a usable prior) is identified lost-in-space; after an
identified frame the next prior is the last attitude propagated by the body
rate, ``R_prior = Rot(-w dt) R_last`` (``w`` in the sensor frame, the
renderer's convention), with ``w`` the mean of the last and the current
rates given (a gyro's measured or the law's commanded rate), else the rate
estimated from the last two solutions, else zero.  Its uncertainty is
``prior_sigma_deg + rate_sigma_deg_per_s * dt``; past ``max_gap_s`` without
an attitude the prior is dropped.  :func:`startrack.identify.identify`
tracks from the prior and falls back to lost-in-space itself when tracking
fails; :attr:`TrackStep.mode` says which path gave the answer.

Tracking runs in chunks of ``chunk_frames`` frames, each starting
lost-in-space: the chunks are the parallel tasks, and because they are fixed
by the configuration (never by the worker count) a run gives the same
answers on one worker or many.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.errors import ConfigError
from startrack.identify import identify
from startrack.identify.numerics import matrix_rotvec, propagate_prior, rotvec_matrix

__all__ = ["MODES", "TrackStep", "Tracker", "TrackingConfig", "chunk_bounds"]

#: Identification modes a frame is counted under.
MODES = ("tracking", "lost_in_space")
# The axis of an injected prior fault (any fixed direction off the boresight).
_FAULT_AXIS = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
_ZERO_RATE = np.zeros(3)


@dataclass(frozen=True, kw_only=True)
class TrackingConfig:
    """How a sequence is tracked (immutable).

    Parameters
    ----------
    enabled : bool
        Track from the previous attitude (False: every frame lost-in-space).
    chunk_frames : int
        Frames per tracking chunk; each chunk starts lost-in-space.
    prior_sigma_deg : float
        1-sigma of a propagated prior one step after a solution, deg.
    rate_sigma_deg_per_s : float
        Growth of that sigma per second of propagation, deg/s.
    max_gap_s : float
        Longest propagation without an attitude before the prior is dropped, s.
    fault_frames : tuple of int
        Frames whose prior is replaced by one ``fault_prior_error_deg`` off
        (fault injection: a corrupted on-board prior must be recovered
        lost-in-space).
    fault_prior_error_deg : float
    """

    enabled: bool = True
    chunk_frames: int = 500
    prior_sigma_deg: float = 0.1
    rate_sigma_deg_per_s: float = 0.01
    max_gap_s: float = 60.0
    fault_frames: tuple[int, ...] = ()
    fault_prior_error_deg: float = 10.0

    def __post_init__(self) -> None:
        if isinstance(self.chunk_frames, bool) or int(self.chunk_frames) != self.chunk_frames:
            raise ConfigError(f"chunk_frames must be an integer, got {self.chunk_frames!r}")
        if self.chunk_frames < 1:
            raise ConfigError(f"chunk_frames must be >= 1, got {self.chunk_frames}")
        for name in ("prior_sigma_deg", "fault_prior_error_deg"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("rate_sigma_deg_per_s", "max_gap_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        object.__setattr__(self, "chunk_frames", int(self.chunk_frames))
        object.__setattr__(self, "fault_frames", tuple(int(i) for i in self.fault_frames))


def chunk_bounds(first: int, n_frames: int, chunk_frames: int) -> list[tuple[int, int]]:
    """``[(lo, hi), ...]`` frame ranges of the tracking chunks (fixed by ``chunk_frames``)."""
    edges = [*range(first, first + n_frames, chunk_frames), first + n_frames]
    return list(itertools.pairwise(edges))


@dataclass(frozen=True, kw_only=True, eq=False)
class TrackStep:
    """One frame's identification within a tracked sequence.

    Attributes
    ----------
    identification : Identification
    mode : str
        ``tracking`` or ``lost_in_space`` (the path that produced the answer).
    time_ms : float
        Wall time of the identification call, ms.
    prior_matrix : ndarray (3, 3) or None
        The prior ``R_cam_from_icrs`` it was given (None: lost-in-space from the start).
    prior_sigma_deg : float
    """

    identification: Any
    mode: str
    time_ms: float
    prior_matrix: NDArray[np.float64] | None = None
    prior_sigma_deg: float = math.nan

    @property
    def prior(self) -> Rotation | None:
        """:attr:`prior_matrix` as a scipy rotation (made on access)."""
        if self.prior_matrix is None:
            return None
        return Rotation.from_matrix(self.prior_matrix)


@dataclass
class Tracker:
    """Sequential identification with a propagated prior (one tracking chunk).

    Parameters
    ----------
    camera : CameraModel
        The camera identification uses.
    config : TrackingConfig
    database : PairDatabase, optional
        Default :func:`startrack.identify.default_database` of ``camera``.
    identify_config : IdentifyConfig, optional
    identify_options : dict
        Further keywords of :func:`startrack.identify.identify`.
    """

    camera: Any
    config: TrackingConfig = field(default_factory=TrackingConfig)
    database: Any = None
    identify_config: Any = None
    identify_options: dict = field(default_factory=dict)
    # The last attitude (R_cam_from_icrs matrix), its time and rate; small
    # matrices, not scipy rotations: this is the per-frame path.
    _last: NDArray | None = None
    _last_t: float = math.nan
    _last_rate: NDArray | None = None
    # The last two solutions at distinct times ``(newer, older, dt)``: the rate
    # estimated from them is computed only when a prior needs it (no rate given).
    _pair: tuple | None = None

    def reset(self) -> None:
        """Forget the prior (the next frame is lost-in-space)."""
        self._last, self._last_t, self._last_rate, self._pair = None, math.nan, None, None

    @property
    def _estimated_rate(self) -> NDArray | None:
        """Sensor-frame rate from the last two solutions, rad/s (None without two)."""
        if self._pair is None:
            return None
        newer, older, dt = self._pair
        return -matrix_rotvec(newer @ older.T) / dt

    def prior_matrix(
        self, t_s: float, rate_rad_s: NDArray | None = None
    ) -> tuple[NDArray | None, float]:
        """The propagated prior ``R_cam_from_icrs`` at ``t_s`` and its 1-sigma (deg)."""
        cfg = self.config
        if not cfg.enabled or self._last is None:
            return None, math.nan
        dt = float(t_s) - self._last_t
        if not math.isfinite(dt) or abs(dt) > cfg.max_gap_s:
            return None, math.nan
        last_rate = self._last_rate
        if last_rate is not None or rate_rad_s is not None:
            # The mean of the two rates when both are known (one compiled call).
            prior = propagate_prior(
                self._last,
                _ZERO_RATE if last_rate is None else last_rate,
                _ZERO_RATE if rate_rad_s is None else rate_rad_s,
                (last_rate is not None) + (rate_rad_s is not None),
                dt,
            )
        else:
            w = self._estimated_rate
            prior = propagate_prior(self._last, _ZERO_RATE if w is None else w, _ZERO_RATE, 1, dt)
        return prior, cfg.prior_sigma_deg + cfg.rate_sigma_deg_per_s * abs(dt)

    def prior(
        self, t_s: float, rate_rad_s: NDArray | None = None
    ) -> tuple[Rotation | None, float]:
        """The propagated prior for a frame at ``t_s`` (a rotation) and its 1-sigma (deg)."""
        rate = None if rate_rad_s is None else np.asarray(rate_rad_s, dtype=np.float64)
        m, sigma = self.prior_matrix(t_s, rate)
        return (None if m is None else Rotation.from_matrix(m)), sigma

    def step(
        self,
        centroids: Any,
        *,
        index: int,
        t_s: float,
        rate_rad_s: NDArray | None = None,
        observer: Any = None,
        observer_frame: int | None = None,
    ) -> TrackStep:
        """Identify one frame (tracking when a prior is known) and update the prior.

        Parameters
        ----------
        centroids : table, mapping or array
            What :func:`startrack.identify.identify` takes.
        index : int
            Frame number (for fault injection).
        t_s : float
            Frame time, s (any origin, increasing).
        rate_rad_s : array_like of 3, optional
            Body rate in the sensor frame at this frame, rad/s.
        observer : startrack.sky.Observer, optional
            The frame's time and observer: match against apparent directions
            (:func:`startrack.identify.identify`); default catalog directions.
        observer_frame : int, optional
            This frame's entry of ``observer`` when it holds one state per
            frame (a sequence's observer, made once).
        """
        rate = None if rate_rad_s is None else np.asarray(rate_rad_s, dtype=np.float64)
        prior, sigma = self.prior_matrix(t_s, rate)
        if prior is not None and int(index) in self.config.fault_frames:
            error = math.radians(self.config.fault_prior_error_deg)
            prior = rotvec_matrix(error * _FAULT_AXIS) @ prior
        t0 = time.perf_counter()
        ident = identify(
            centroids,
            self.camera,
            database=self.database,
            prior=prior,
            prior_sigma_deg=None if prior is None else sigma,
            config=self.identify_config,
            observer=observer,
            observer_frame=observer_frame,
            **self.identify_options,
        )
        time_ms = (time.perf_counter() - t0) * 1e3
        mode = "tracking" if ident.identified and ident.mode == "tracking" else "lost_in_space"
        m = ident.attitude_matrix
        if ident.identified and m is not None:
            if self._last is not None and math.isfinite(self._last_t) and t_s != self._last_t:
                self._pair = (m, self._last, float(t_s) - self._last_t)
            self._last, self._last_t, self._last_rate = m, float(t_s), rate
        return TrackStep(
            identification=ident,
            mode=mode,
            time_ms=time_ms,
            prior_matrix=prior,
            prior_sigma_deg=sigma,
        )
