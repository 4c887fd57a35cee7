"""The result of a star identification: status, attitude, matched pairs."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

__all__ = ["STATUSES", "Identification"]

#: Possible values of :attr:`Identification.status`.
STATUSES = ("identified", "too_few_stars", "no_match", "ambiguous", "excluded")

_EMPTY_I = np.zeros(0, dtype=np.int64)
_EMPTY_F = np.zeros(0)
_EMPTY_V = np.zeros((0, 3))


@dataclass(frozen=True, kw_only=True, eq=False)
class Identification:
    """Matched centroids and the attitude they give.

    Attributes
    ----------
    status : str
        ``identified``, ``too_few_stars``, ``no_match``, ``ambiguous``, or
        ``excluded`` (not tried: the prior attitude is inside a Sun, Earth or
        Moon exclusion, :func:`startrack.sky.exclusion.excluded_by`).
    attitude : Rotation or None
        ``R_cam_from_icrs`` refined with all matches (weighted Wahba).
    ra_deg, dec_deg, roll_deg : float
        Boresight angles of :attr:`attitude`, deg (NaN when not identified).
    centroid_index : ndarray of int64
        Row of each matched centroid in the input list.
    hip : ndarray of int64
        HIP number of the matched catalog star.
    x_px, y_px, sigma_px : ndarray
        Measured position and its uncertainty, px.
    icrs_vectors : ndarray, shape (M, 3)
        Catalog ICRS unit vectors (at the database epoch).
    cam_vectors : ndarray, shape (M, 3)
        Observed camera-frame unit vectors (through the camera with
        :attr:`focal_scale` applied).
    residual_arcsec : ndarray
        Angle between each observed vector and the attitude-rotated catalog vector, arcsec.
    false_match_probability : float
        Upper bound on the probability that the accepted solution is a chance
        alignment (see ``docs/identify.md``).
    focal_scale : float
        Focal length found / focal length given (1 when not estimated).
    time_ms : float
        Wall time of the identification, ms.
    mode : str
        ``lost_in_space`` or ``tracking`` (the path that produced the result).
    n_centroids : int
        Number of centroids given.
    n_predicted : int
        Database stars predicted inside the image at the final attitude.
    message : str
        Why identification failed (empty when identified).
    """

    status: str
    attitude: Rotation | None = None
    ra_deg: float = math.nan
    dec_deg: float = math.nan
    roll_deg: float = math.nan
    centroid_index: NDArray[np.int64] = field(default_factory=lambda: _EMPTY_I)
    hip: NDArray[np.int64] = field(default_factory=lambda: _EMPTY_I)
    x_px: NDArray[np.float64] = field(default_factory=lambda: _EMPTY_F)
    y_px: NDArray[np.float64] = field(default_factory=lambda: _EMPTY_F)
    sigma_px: NDArray[np.float64] = field(default_factory=lambda: _EMPTY_F)
    icrs_vectors: NDArray[np.float64] = field(default_factory=lambda: _EMPTY_V)
    cam_vectors: NDArray[np.float64] = field(default_factory=lambda: _EMPTY_V)
    residual_arcsec: NDArray[np.float64] = field(default_factory=lambda: _EMPTY_F)
    false_match_probability: float = math.nan
    focal_scale: float = 1.0
    time_ms: float = math.nan
    mode: str = "lost_in_space"
    n_centroids: int = 0
    n_predicted: int = 0
    fov_deg: float = math.nan
    message: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {', '.join(STATUSES)}, got {self.status!r}")

    @property
    def identified(self) -> bool:
        return self.status == "identified"

    @property
    def n_matches(self) -> int:
        return int(self.hip.shape[0])

    def __bool__(self) -> bool:
        return self.identified

    def __repr__(self) -> str:
        if not self.identified:
            return f"<Identification {self.status}: {self.message}>"
        return (
            f"<Identification identified: {self.n_matches} stars, ra {self.ra_deg:.4f} "
            f"dec {self.dec_deg:.4f} roll {self.roll_deg:.4f} deg, "
            f"P_false {self.false_match_probability:.1e}, {self.time_ms:.2f} ms>"
        )

    @cached_property
    def pairs(self):
        """Matched pairs as an astropy Table (built on first access)."""
        from astropy.table import Table

        return Table(
            {
                "centroid_index": self.centroid_index,
                "hip": self.hip,
                "x_px": self.x_px,
                "y_px": self.y_px,
                "sigma_px": self.sigma_px,
                "ux_icrs": self.icrs_vectors[:, 0],
                "uy_icrs": self.icrs_vectors[:, 1],
                "uz_icrs": self.icrs_vectors[:, 2],
                "cx_cam": self.cam_vectors[:, 0],
                "cy_cam": self.cam_vectors[:, 1],
                "cz_cam": self.cam_vectors[:, 2],
                "residual_arcsec": self.residual_arcsec,
            }
        )

    def to_matches(self, *, frame: int | str = 0):
        """The calibration "matches" table of this frame.

        Columns ``frame, hip, x_px, y_px, sigma_px, ux_icrs, uy_icrs, uz_icrs``.
        """
        from astropy.table import Table

        n = self.n_matches
        return Table(
            {
                "frame": np.full(n, frame),
                "hip": self.hip,
                "x_px": self.x_px,
                "y_px": self.y_px,
                "sigma_px": self.sigma_px,
                "ux_icrs": self.icrs_vectors[:, 0],
                "uy_icrs": self.icrs_vectors[:, 1],
                "uz_icrs": self.icrs_vectors[:, 2],
            }
        )

    @property
    def q_cam_from_icrs_xyzw(self) -> list[float] | None:
        """Attitude quaternion, scalar last (scipy order)."""
        if self.attitude is None:
            return None
        return [float(v) for v in self.attitude.as_quat()]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary with the CLI's keys."""
        return {
            "status": self.status,
            "ra_deg": _num(self.ra_deg),
            "dec_deg": _num(self.dec_deg),
            "roll_deg": _num(self.roll_deg),
            "q_cam_from_icrs_xyzw": self.q_cam_from_icrs_xyzw,
            "fov_deg": _num(self.fov_deg),
            "n_matches": self.n_matches,
            "matches": [
                {"centroid_index": int(c), "hip": int(h), "x_px": float(x), "y_px": float(y)}
                for c, h, x, y in zip(
                    self.centroid_index, self.hip, self.x_px, self.y_px, strict=True
                )
            ],
            "time_ms": _num(self.time_ms),
            "false_match_probability": _num(self.false_match_probability),
            "focal_scale": _num(self.focal_scale),
            "mode": self.mode,
            "n_centroids": self.n_centroids,
            "n_predicted": self.n_predicted,
            "residual_rms_arcsec": _num(
                float(np.sqrt(np.mean(self.residual_arcsec**2))) if self.n_matches else math.nan
            ),
            "message": self.message,
        }

    def to_json(self, *, indent: int | None = 2) -> str:
        """Strict JSON (NaN -> null) of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)


def _num(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None
