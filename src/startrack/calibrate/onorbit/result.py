"""The result of an on-orbit calibration: camera, covariance and per-frame history."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.camera import Camera

__all__ = ["CalibrationResult"]


@dataclass(frozen=True, kw_only=True)
class CalibrationResult:
    """What every on-orbit calibrator returns.

    Attributes
    ----------
    method : str
        ``"lse"``, ``"paper-ekf"``, ``"ekf"`` or ``"batch"``.
    camera : Camera
        The calibrated camera (the input camera with the estimated parameters set).
    names : tuple of str
        Estimated parameters (camera field names), the order of the arrays below.
    estimate : ndarray, shape (p,)
        Final estimate, physical units (mm, mm^-2, mm^-4).
    covariance : ndarray, shape (p, p)
        Its covariance (filter P, or the batch's inverse normal matrix; for
        ``lse`` the scatter of the per-frame estimates divided by their number).
    frame_ids : ndarray, shape (n,)
        Frames in processing order.
    history : ndarray, shape (n, p)
        Recursive estimators: the estimate after each frame; ``lse``: each
        frame's own estimate (NaN when it failed); ``batch``: the final estimate.
    history_sigma : ndarray, shape (n, p)
        1-sigma of ``history`` (sqrt of the filter's diag P), NaN where unknown.
    rejected_rows : ndarray of int
        Rows of the input :class:`Matches` rejected by gating.
    rejected_frames : ndarray of int
        Frames rejected whole (gating, too few stars, or a failed fit).
    seconds : float
        Wall time of the estimator.
    info : dict
        Method-specific extras (settings, chi-square, iterations).
    """

    method: str
    camera: Camera
    names: tuple[str, ...]
    estimate: NDArray[np.float64]
    covariance: NDArray[np.float64]
    frame_ids: NDArray[np.int64]
    history: NDArray[np.float64]
    history_sigma: NDArray[np.float64]
    rejected_rows: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    rejected_frames: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def sigma(self) -> NDArray[np.float64]:
        """1-sigma of the final estimate, physical units."""
        return np.sqrt(np.diag(self.covariance))

    def errors(self, truth: Camera) -> dict[str, float]:
        """Final error against a true camera: ``x0_err_px, y0_err_px, f_err_mm`` (+ k's)."""
        out = {}
        for name, value in zip(self.names, self.estimate, strict=True):
            err = float(value - getattr(truth, name))
            if name in ("x0_mm", "y0_mm"):
                out[name[:2] + "_err_px"] = err / truth.pitch_mm
            elif name == "f_mm":
                out["f_err_mm"] = err
            else:
                out[name.replace("_per_", "_err_per_")] = err
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (no per-frame history)."""
        est = dict(zip(self.names, self.estimate.tolist(), strict=True))
        sig = dict(zip(self.names, self.sigma.tolist(), strict=True))
        pitch = self.camera.pitch_mm
        out: dict[str, Any] = {
            "method": self.method,
            "camera": self.camera.to_dict(),
            "estimate": est,
            "sigma": sig,
            "frames": int(self.frame_ids.size),
            "rejected_stars": int(self.rejected_rows.size),
            "rejected_frames": int(self.rejected_frames.size),
            "seconds": float(self.seconds),
        }
        if "x0_mm" in est:
            out["x0_px_sigma"] = sig["x0_mm"] / pitch
        if "y0_mm" in est:
            out["y0_px_sigma"] = sig["y0_mm"] / pitch
        out["principal_point_px"] = list(self.camera.principal_point_px)
        out.update({k: v for k, v in self.info.items() if isinstance(v, (int, float, str))})
        return out
