"""The result of a star identification: status, attitude, matched pairs."""

from __future__ import annotations

import json
import math
from dataclasses import MISSING, dataclass, field, fields
from functools import cached_property, lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from startrack.attitude import matrix_to_radec_roll

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

__all__ = ["MATCH_ARRAYS", "STATUSES", "Identification"]

#: Possible values of :attr:`Identification.status`.
STATUSES = ("identified", "too_few_stars", "no_match", "ambiguous", "excluded")

#: The per-match array fields, which a per-frame result may hold packed (see
#: :meth:`Identification._fast`) and slice on first read.
MATCH_ARRAYS = frozenset(
    {
        "centroid_index",
        "hip",
        "x_px",
        "y_px",
        "sigma_px",
        "icrs_vectors",
        "cam_vectors",
        "residual_arcsec",
        "apparent_vectors",
    }
)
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
    attitude_matrix : ndarray (3, 3) or None
        ``R_cam_from_icrs`` refined with all matches (weighted Wahba).
    attitude : Rotation or None
        The same as a ``scipy`` rotation (made on first access).
    ra_deg, dec_deg, roll_deg : float
        Boresight angles of :attr:`attitude`, deg (NaN when not identified;
        computed on first access).
    centroid_index : ndarray of int64
        Row of each matched centroid in the input list.
    hip : ndarray of int64
        HIP number of the matched catalog star.
    x_px, y_px, sigma_px : ndarray
        Measured position and its uncertainty, px.
    icrs_vectors : ndarray, shape (M, 3)
        Catalog ICRS unit vectors (at the database epoch; at the observer's
        epoch when an observer was given).
    apparent_vectors : ndarray, shape (M, 3)
        Apparent directions of the same stars (ICRS axes) the attitude was
        fitted to, when an observer with a time was given; else empty.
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
    observer : Observer or None
        The observer whose apparent directions were matched (None: catalog
        directions).
    observer_frame : int or None
        The entry of :attr:`observer` this image was taken at, when it holds
        one state per frame (``identify(observer_frame=...)``); else None.
    """

    status: str
    attitude_matrix: NDArray[np.float64] | None = None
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
    apparent_vectors: NDArray[np.float64] = field(default_factory=lambda: _EMPTY_V)
    observer: Any = None
    observer_frame: int | None = None

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {', '.join(STATUSES)}, got {self.status!r}")

    @classmethod
    def _fast(cls, values: dict[str, Any], packed: tuple | None = None) -> Identification:
        """The constructor of the per-frame path: the same object as ``cls(**values)``.

        A frozen dataclass sets each of its 21 fields through
        ``object.__setattr__``, which costs more than a tracking solve's
        kernels; filling the instance dictionary from one dict does not.
        ``values`` may also hold ``_radec_roll_cache``, the boresight angles
        (deg) of ``attitude_matrix`` when the caller has them.  With ``packed =
        (function, args)``, the per-match arrays (:data:`MATCH_ARRAYS`) are
        ``function(*args)``, a dict of all of them, made on the first read of
        one (a frame loop that reads the attitude does not pay for ten slices).
        """
        if values.get("status") not in STATUSES:
            values.pop("_radec_roll_cache", None)
            return cls(**values)  # the usual error
        obj = object.__new__(cls)
        d = obj.__dict__
        if packed is None:
            d.update(_defaults())
        else:
            d.update(_scalar_defaults())
            d["_packed"] = packed
        d.update(values)
        return obj

    def __getattr__(self, name: str) -> Any:
        # Called only for a name the instance does not hold: the per-match
        # arrays of a packed result (:meth:`_fast`), unpacked all at once.
        d = self.__dict__
        packed = d.get("_packed")
        if packed is None or name not in MATCH_ARRAYS:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        arrays = packed[0](*packed[1])
        for key in MATCH_ARRAYS:
            d.setdefault(key, arrays[key])
        d.pop("_packed", None)
        return d[name]

    @cached_property
    def attitude(self) -> Rotation | None:
        if self.attitude_matrix is None:
            return None
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self.attitude_matrix, assume_valid=True)

    @property
    def _radec_roll(self) -> tuple[float, float, float]:
        # Kept in the instance dictionary on first use (a cached_property's
        # lock costs more than the formulas).
        hit = self.__dict__.get("_radec_roll_cache")
        if hit is None:
            if self.attitude_matrix is None:
                hit = (math.nan, math.nan, math.nan)
            else:
                ra, dec, roll = matrix_to_radec_roll(self.attitude_matrix)
                hit = (float(ra), float(dec), float(roll))
            self.__dict__["_radec_roll_cache"] = hit
        return hit

    @property
    def ra_deg(self) -> float:
        return self._radec_roll[0]

    @property
    def dec_deg(self) -> float:
        return self._radec_roll[1]

    @property
    def roll_deg(self) -> float:
        return self._radec_roll[2]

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

    def _star_columns(self) -> dict[str, NDArray]:
        """Columns every pair table holds: HIP, position, sigma, ICRS vector."""
        return {
            "hip": self.hip,
            "x_px": self.x_px,
            "y_px": self.y_px,
            "sigma_px": self.sigma_px,
            "ux_icrs": self.icrs_vectors[:, 0],
            "uy_icrs": self.icrs_vectors[:, 1],
            "uz_icrs": self.icrs_vectors[:, 2],
        }

    @cached_property
    def pairs(self):
        """Matched pairs as an astropy Table (built on first access)."""
        from astropy.table import Table

        cols = {"centroid_index": self.centroid_index, **self._star_columns()}
        cols.update(
            cx_cam=self.cam_vectors[:, 0],
            cy_cam=self.cam_vectors[:, 1],
            cz_cam=self.cam_vectors[:, 2],
            residual_arcsec=self.residual_arcsec,
        )
        return Table(cols)

    def to_matches(self, *, frame: int | str = 0):
        """The calibration "matches" table of this frame.

        Columns ``frame, hip, x_px, y_px, sigma_px, ux_icrs, uy_icrs, uz_icrs``,
        and ``ux_app, uy_app, uz_app`` when matched against apparent directions.
        """
        from astropy.table import Table

        return Table(self.match_columns(frame=frame))

    def match_columns(self, *, frame: int | str = 0) -> dict[str, NDArray]:
        """The columns of :meth:`to_matches` as plain arrays (cheap to make and to ship)."""
        cols = {"frame": np.full(self.n_matches, frame), **self._star_columns()}
        if self.observer is not None:
            app = self.apparent_vectors
            cols.update(ux_app=app[:, 0], uy_app=app[:, 1], uz_app=app[:, 2])
        return cols

    @property
    def q_cam_from_icrs_xyzw(self) -> list[float] | None:
        """Attitude quaternion, scalar last (scipy order)."""
        if self.attitude_matrix is None:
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
            **self._observer_keys(),
        }

    def _observer_keys(self) -> dict[str, Any]:
        """The frame sidecar's observer keys and ``timestamp`` (what was matched against)."""
        from startrack.frames.sidecar import OBSERVER_KEYS

        if self.observer is None:
            return {"timestamp": None, **dict.fromkeys(OBSERVER_KEYS), "aberration": False}
        seen = self.observer
        if self.observer_frame is not None:
            seen = seen.frame(self.observer_frame)
        return {"timestamp": seen.iso_utc, **seen.sidecar_record()}

    def to_json(self, *, indent: int | None = 2) -> str:
        """Strict JSON (NaN -> null) of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)


@lru_cache(maxsize=1)
def _defaults() -> dict[str, Any]:
    """Default values of the fields of :class:`Identification` (factories called once)."""
    out = {}
    for f in fields(Identification):
        if f.default is not MISSING:
            out[f.name] = f.default
        elif f.default_factory is not MISSING:
            out[f.name] = f.default_factory()
    return out


@lru_cache(maxsize=1)
def _scalar_defaults() -> dict[str, Any]:
    """:func:`_defaults` without the per-match arrays (a packed result's)."""
    return {k: v for k, v in _defaults().items() if k not in MATCH_ARRAYS}


def _num(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None
