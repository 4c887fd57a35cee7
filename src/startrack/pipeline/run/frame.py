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

__all__ = ["FrameResult", "count_wrong", "process_frame", "process_simulated_frame", "rms"]

# Truth matching radius for centroid errors, px (far below the star spacing).
_TRUTH_RADIUS_PX = 1.5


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
    stars : astropy.table.Table or None
        The centroid table (kept for re-identification after calibration).
    truth_hip : ndarray of int64 or None
        Truth HIP at each centroid (-1: none within 1.5 px); None without truth.
    matches : astropy.table.Table or None
        The calibration "matches" of this frame (``Identification.to_matches``).
    attitude_true : Rotation or None
    image : ndarray or None
        Pixels, kept only for :attr:`RunConfig.keep_frame`.
    truth_xy_mag : ndarray, shape (n, 3) or None
        Truth ``x_px, y_px, mag`` of in-frame stars (kept with ``image``).
    matched_xy_hip : ndarray, shape (m, 3) or None
        Identified ``x_px, y_px, hip`` (kept with ``image``).
    message : str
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
    stars: Any = None
    truth_hip: NDArray[np.int64] | None = None
    matches: Any = None
    attitude_true: Rotation | None = None
    image: NDArray | None = None
    truth_xy_mag: NDArray | None = None
    matched_xy_hip: NDArray | None = None
    message: str = ""

    @property
    def identified(self) -> bool:
        return self.status == "identified"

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
        }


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
        ident = stage_calls.identify(stars, cam, **dict(identify_options or {}))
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
        "stars": _slim_stars(stars),
        "matches": ident.to_matches(frame=index) if ident.identified else None,
        "attitude_true": frame.attitude,
        "message": ident.message,
    }
    truth = frame.stars
    if frame.attitude is not None and ident.attitude is not None:
        from startrack.attitude import attitude_error

        cross, roll = attitude_error(frame.attitude, ident.attitude)
        out["cross_err_arcsec"], out["roll_err_arcsec"] = float(cross), float(roll)
    if truth is not None and len(truth) > 0:
        out.update(_truth_comparison(stars, truth, ident))
    elif truth is not None:
        out["n_truth_in_frame"] = 0
        out["truth_hip"] = np.full(len(stars), -1, dtype=np.int64)
        out["n_wrong"] = ident.n_matches
    if keep_image:
        out["image"] = np.asarray(frame.image)
        if truth is not None and len(truth):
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


def _slim_stars(stars: Any) -> Any:
    keep = [c for c in ("x_px", "y_px", "flux", "sigma_px", "snr", "flags") if c in stars.colnames]
    slim = stars[keep]
    slim.meta = {}
    return slim


def _truth_comparison(stars: Any, truth: Any, ident: Any) -> dict[str, Any]:
    from startrack.centroid import match_to_truth

    inside = np.asarray(truth["in_frame"], bool)
    out: dict[str, Any] = {"n_truth_in_frame": int(np.count_nonzero(inside))}
    if len(stars) == 0:
        out["n_wrong"] = 0
        return out
    tm = match_to_truth(stars, truth, _TRUTH_RADIUS_PX)
    ci = np.asarray(tm.pairs["centroid_index"], int)
    ti = np.asarray(tm.pairs["truth_index"], int)
    mags = np.asarray(truth["mag"], float)
    out["centroid_mag"] = mags[ti]
    out["centroid_dx_px"] = np.asarray(tm.pairs["dx_px"], float)
    out["centroid_dy_px"] = np.asarray(tm.pairs["dy_px"], float)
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
