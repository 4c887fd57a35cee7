"""One frame through the pipeline: centroid, identify, and comparison with the truth.

:func:`process_frame` turns a :class:`startrack.frames.Frame` into a
:class:`FrameResult`; :func:`process_simulated_frame` renders frame ``i`` of a
:class:`~startrack.hardware.simulated.SimulatedSource` first (what a worker
does, so only results travel).  A stage failure on a frame is a result with
``status="error"``, never an exception.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.errors import StartrackError

__all__ = [
    "FrameResult",
    "count_wrong",
    "frame_observer",
    "frame_rate_rad_s",
    "frame_time_s",
    "process_frame",
    "process_simulated_frame",
    "rms",
]

# Truth matching radius for centroid errors, px (far below the star spacing).
_TRUTH_RADIUS_PX = 1.5
# Where FrameResult keeps the Tables it made of its columns (not pickled).
_TABLE_CACHE_KEYS = ("_star_columns_table", "_match_columns_table")


@dataclass(frozen=True, kw_only=True, eq=False)
class FrameResult:
    """What the pipeline measured on one frame.

    Attributes
    ----------
    index : int
        Frame number in the run.
    name : str
        Source name (file name, ``sim:<i>``, ``serial:<seq>``).
    status : str
        Identification status (``identified``, ``too_few_stars``...), or
        ``error`` when a stage raised (``message`` says why).
    n_stars : int
        Centroids found.
    n_matches : int
        Identified stars.
    n_truth_in_frame : int or None
        Truth stars whose centre is on the detector (None without truth).
    ra_deg, dec_deg, roll_deg : float
        Identified boresight, deg (NaN when not identified).
    focal_scale : float
        Plate-scale factor identification found (1 when not estimated).
    false_match_probability : float
    cross_err_arcsec, roll_err_arcsec : float
        Attitude error against the truth (NaN without truth or identification).
    n_wrong : int or None
        Matched stars whose HIP differs from the truth star at that centroid.
    timings_ms : dict
        ``source`` (render or read), ``centroid``, ``identify`` wall time, ms.
    centroid_mag : ndarray
        Truth magnitude of each centroid matched to a truth star, mag.
    centroid_dx_px, centroid_dy_px : ndarray
        Measured minus truth position of those centroids, px.
    centroid_sigma_px : ndarray
        The centroider's own 1-sigma of those centroids, px.
    star_columns : dict of ndarray or None
        The centroid table's columns ``x_px, y_px, flux, sigma_px, snr, flags``
        (those it has; kept for re-identification after calibration).  Plain
        arrays travel between processes at a fraction of a Table's cost;
        :attr:`stars` is the same as a Table.
    truth_hip : ndarray of int64 or None
        Truth HIP at each centroid (-1: none within 1.5 px); None without truth.
    match_columns : dict of ndarray or None
        The columns of this frame's calibration "matches"
        (``Identification.match_columns``); :attr:`matches` is the Table.
    attitude_true : Rotation or None
    image : ndarray or None
        Pixels, kept only for :attr:`RunConfig.keep_frame`.
    truth_xy_mag : ndarray, shape (n, 3) or None
        Truth ``x_px, y_px, mag`` of in-frame stars (kept with ``image``).
    matched_xy_hip : ndarray, shape (m, 3) or None
        Identified ``x_px, y_px, hip`` (kept with ``image``).
    message : str
    mode : str
        ``tracking`` or ``lost_in_space`` (the identification path that gave
        the answer); ``""`` when identification did not run.
    t_s : float
        Frame time used by tracking, s (NaN when unknown).
    attitude : Rotation or None
        The identified ``R_cam_from_icrs``.
    """

    index: int
    name: str
    status: str
    n_stars: int = 0
    n_matches: int = 0
    n_truth_in_frame: int | None = None
    ra_deg: float = math.nan
    dec_deg: float = math.nan
    roll_deg: float = math.nan
    focal_scale: float = math.nan
    false_match_probability: float = math.nan
    cross_err_arcsec: float = math.nan
    roll_err_arcsec: float = math.nan
    n_wrong: int | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    centroid_mag: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    centroid_dx_px: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    centroid_dy_px: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    centroid_sigma_px: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    star_columns: dict[str, NDArray] | None = None
    truth_hip: NDArray[np.int64] | None = None
    match_columns: dict[str, NDArray] | None = None
    attitude_true: Rotation | None = None
    image: NDArray | None = None
    truth_xy_mag: NDArray | None = None
    matched_xy_hip: NDArray | None = None
    message: str = ""
    mode: str = ""
    t_s: float = math.nan
    attitude: Rotation | None = None

    @property
    def identified(self) -> bool:
        return self.status == "identified"

    @property
    def stars(self) -> Any:
        """The centroid table (:attr:`star_columns` as an astropy Table, made on first use)."""
        return self._table("star_columns")

    @property
    def matches(self) -> Any:
        """The calibration "matches" table (:attr:`match_columns` as an astropy Table)."""
        return self._table("match_columns")

    def _table(self, name: str) -> Any:
        # Kept in the instance dictionary, and left out of the pickled state:
        # only the arrays travel.
        key = f"_{name}_table"
        table = self.__dict__.get(key)
        if table is None and getattr(self, name) is not None:
            from astropy.table import Table

            table = self.__dict__[key] = Table(getattr(self, name), copy=False)
        return table

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in _TABLE_CACHE_KEYS}

    @property
    def correct(self) -> bool | None:
        """Identified with every HIP right (None without truth).

        The attitude error is reported beside it, not folded in: with an
        uncalibrated camera the attitude is biased by the model error (a
        principal point 2 px off moves the boresight by ~2 px) although every
        star is right.
        """
        if self.n_wrong is None:
            return None
        return self.identified and self.n_wrong == 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready per-frame record (no arrays)."""
        return {
            "index": self.index,
            "name": self.name,
            "status": self.status,
            "n_stars": self.n_stars,
            "n_matches": self.n_matches,
            "n_truth_in_frame": self.n_truth_in_frame,
            "ra_deg": self.ra_deg,
            "dec_deg": self.dec_deg,
            "roll_deg": self.roll_deg,
            "focal_scale": self.focal_scale,
            "false_match_probability": self.false_match_probability,
            "cross_err_arcsec": self.cross_err_arcsec,
            "roll_err_arcsec": self.roll_err_arcsec,
            "n_wrong": self.n_wrong,
            "correct": self.correct,
            "centroid_rms_err_px": rms(np.hypot(self.centroid_dx_px, self.centroid_dy_px))
            if self.centroid_dx_px.size
            else math.nan,
            "timings_ms": dict(self.timings_ms),
            "message": self.message,
            "mode": self.mode,
            "t_s": self.t_s,
        }


def frame_observer(frame: Any) -> Any:
    """The observer a frame records (its time and state when ``meta["aberration"]``), else None.

    A frame rendered with a time (``render --time``, ``sim?time=...``) is
    identified against apparent directions; a timestamp alone never switches
    aberration on (:meth:`startrack.sky.Observer.from_sidecar`).
    """
    meta = getattr(frame, "meta", None) or {}
    if not meta.get("aberration"):
        return None
    from startrack.sky import Observer

    return Observer.from_sidecar({"timestamp": getattr(frame, "timestamp", None), **meta})


def rms(x: NDArray) -> float:
    """Root mean square of ``x`` (NaN when empty)."""
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


# ---------------------------------------------------------------------- one frame
def process_frame(
    frame: Any,
    camera: Camera | None,
    *,
    index: int,
    name: str,
    centroid_options: Mapping[str, Any] | None = None,
    identify_options: Mapping[str, Any] | None = None,
    keep_image: bool = False,
    source_ms: float = math.nan,
    tracker: Any = None,
) -> FrameResult:
    """Centroid and identify one frame and compare with its truth.

    Parameters
    ----------
    frame : startrack.frames.Frame
    camera : Camera, optional
        Camera used to identify; default ``frame.camera``.
    index, name : int, str
        Where the frame came from (for the record).
    centroid_options : dict, optional
        Passed to :func:`startrack.centroid.find_stars`.
    identify_options : dict, optional
        Passed to :func:`startrack.identify.identify` (``config``, ``database``...).
    keep_image : bool
        Keep the pixels and the labels in the result (for the report's picture).
    source_ms : float
        Time it took to render or read the frame, ms.
    tracker : Tracker, optional
        Identify through this :class:`~startrack.pipeline.run.tracking.Tracker`
        (tracking from the previous frames; the frame's time and rate from
        :func:`frame_time_s` and :func:`frame_rate_rad_s`); default lost-in-space.

    Returns
    -------
    FrameResult
        A stage failure (bad pixels, no camera) gives ``status="error"`` and
        a message, never an exception: one bad frame does not stop a run.
    """
    from startrack.pipeline import stage_calls

    timings = {"source": float(source_ms)}
    cam = camera if camera is not None else frame.camera
    if cam is None:
        return FrameResult(
            index=index,
            name=name,
            status="error",
            timings_ms=timings,
            message="frame carries no camera model: pass --camera F.toml",
        )
    try:
        t0 = time.perf_counter()
        stars = stage_calls.find_stars(frame, **dict(centroid_options or {}))
        t1 = time.perf_counter()
        t_s = frame_time_s(frame)
        observer = frame_observer(frame)
        if tracker is None:
            options = {"observer": observer, **dict(identify_options or {})}
            ident = stage_calls.identify(stars, cam, **options)
            mode = ident.mode
        else:
            # The tracker holds its own identification options.
            step = tracker.step(
                stars,
                index=index,
                t_s=t_s,
                rate_rad_s=frame_rate_rad_s(frame),
                observer=observer,
            )
            ident, mode = step.identification, step.mode
        t2 = time.perf_counter()
    except (StartrackError, ValueError) as exc:
        return FrameResult(
            index=index,
            name=name,
            status="error",
            timings_ms=timings,
            message=f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
        )
    timings["centroid"] = (t1 - t0) * 1e3
    timings["identify"] = (t2 - t1) * 1e3
    out: dict[str, Any] = {
        "index": index,
        "name": name,
        "status": ident.status,
        "n_stars": len(stars),
        "n_matches": ident.n_matches,
        "ra_deg": float(ident.ra_deg),
        "dec_deg": float(ident.dec_deg),
        "roll_deg": float(ident.roll_deg),
        "focal_scale": float(ident.focal_scale),
        "false_match_probability": float(ident.false_match_probability),
        "timings_ms": timings,
        "star_columns": _star_columns(stars),
        "match_columns": ident.match_columns(frame=index) if ident.identified else None,
        "attitude_true": frame.attitude,
        "message": ident.message,
        "mode": mode,
        "t_s": t_s,
        "attitude": ident.attitude if ident.identified else None,
    }
    truth = frame.star_columns  # no Table of the truth is made
    if frame.attitude is not None and ident.attitude is not None:
        from startrack.attitude import attitude_error

        cross, roll = attitude_error(frame.attitude, ident.attitude)
        out["cross_err_arcsec"], out["roll_err_arcsec"] = float(cross), float(roll)
    if truth is not None and len(truth["hip"]) > 0:
        out.update(_truth_comparison(stars, truth, ident))
    elif truth is not None:
        out["n_truth_in_frame"] = 0
        out["truth_hip"] = np.full(len(stars), -1, dtype=np.int64)
        out["n_wrong"] = ident.n_matches
    if keep_image:
        out["image"] = np.asarray(frame.image)
        if truth is not None and len(truth["hip"]):
            inside = np.asarray(truth["in_frame"], bool)
            out["truth_xy_mag"] = np.stack(
                [np.asarray(truth[c], float)[inside] for c in ("x_px", "y_px", "mag")], -1
            )
        out["matched_xy_hip"] = (
            np.stack([ident.x_px, ident.y_px, ident.hip.astype(float)], -1)
            if ident.n_matches
            else np.zeros((0, 3))
        )
    return FrameResult(**out)


def frame_time_s(frame: Any) -> float:
    """A frame's time for tracking, s: ``meta["t_s"]``, else its timestamp (Unix s), else NaN."""
    t = frame.meta.get("t_s")
    if t is not None:
        return float(t)
    if frame.timestamp:
        from startrack.hardware._frame import unix_from_iso

        try:
            return unix_from_iso(frame.timestamp)
        except ValueError:
            return math.nan
    return math.nan


def frame_rate_rad_s(frame: Any) -> NDArray[np.float64] | None:
    """The body rate (sensor axes) that propagates a tracking prior, rad/s, or None.

    ``meta["tracking_rate_deg_per_s"]`` (what a scenario chose: the gyro's
    measured or the law's commanded rate), else
    ``meta["rate_measured_deg_per_s"]`` (a gyro), else the rate the frame was
    rendered with (``meta["rate_deg_per_s"]``, the slew of a ``sim``
    source); None when the frame says nothing (the tracker then estimates the
    rate from its last two solutions).
    """
    keys = ["tracking_rate_deg_per_s", "rate_measured_deg_per_s"]
    if frame.meta.get("profile", "slew") == "slew":  # a fixed sim frame's smear does not move it
        keys.append("rate_deg_per_s")
    for key in keys:
        value = frame.meta.get(key)
        if value is not None:
            rate = np.radians(np.asarray(value, dtype=np.float64))
            if rate.shape == (3,) and np.all(np.isfinite(rate)):
                return rate
    return None


#: Centroid columns a result keeps (re-identification needs positions, flux and sigma).
_KEPT_STAR_COLUMNS = ("x_px", "y_px", "flux", "sigma_px", "snr", "flags")


def _star_columns(stars: Any) -> dict[str, NDArray]:
    return {c: np.asarray(stars[c]) for c in _KEPT_STAR_COLUMNS if c in stars.colnames}


def _truth_comparison(stars: Any, truth: Any, ident: Any) -> dict[str, Any]:
    from startrack.centroid.match import match_pairs

    inside = np.asarray(truth["in_frame"], bool)
    out: dict[str, Any] = {"n_truth_in_frame": int(np.count_nonzero(inside))}
    if len(stars) == 0:
        out["n_wrong"] = 0
        return out
    cx, cy = (np.asarray(stars[c], float) for c in ("x_px", "y_px"))
    tx, ty = (np.asarray(truth[c], float) for c in ("x_px", "y_px"))
    ci, ti, _ = match_pairs(cx, cy, tx, ty, _TRUTH_RADIUS_PX)
    out["centroid_mag"] = np.asarray(truth["mag"], float)[ti]
    out["centroid_dx_px"] = cx[ci] - tx[ti]
    out["centroid_dy_px"] = cy[ci] - ty[ti]
    sig = np.asarray(stars["sigma_px"], float) if "sigma_px" in stars.colnames else None
    out["centroid_sigma_px"] = sig[ci] if sig is not None else np.full(ci.size, np.nan)
    # Truth HIP of every centroid (-1: no truth star within the radius).
    truth_hip = np.full(len(stars), -1, dtype=np.int64)
    truth_hip[ci] = np.asarray(truth["hip"], np.int64)[ti]
    out["truth_hip"] = truth_hip
    out["n_wrong"] = count_wrong(truth_hip, ident)
    return out


def count_wrong(truth_hip: NDArray[np.int64], ident: Any) -> int:
    """Matched stars whose HIP is not the truth star at that centroid."""
    if ident.n_matches == 0:
        return 0
    return int(np.count_nonzero(truth_hip[ident.centroid_index] != ident.hip))


def process_simulated_frame(
    source: Any,
    index: int,
    camera: Camera | None,
    *,
    centroid_options: Mapping[str, Any] | None = None,
    keep_image: bool = False,
) -> FrameResult:
    """Render frame ``index`` of a ``SimulatedSource`` and :func:`process_frame` it.

    ``camera`` identifies (None: the frame's true camera); the render time is
    the result's ``source`` timing.
    """
    t0 = time.perf_counter()
    frame = source.frame(index)
    source_ms = (time.perf_counter() - t0) * 1e3
    return process_frame(
        frame,
        camera,
        index=index,
        name=f"sim:{index}",
        centroid_options=centroid_options,
        keep_image=keep_image,
        source_ms=source_ms,
    )
