"""The per-frame matches container: measured centroids paired with catalog stars.

A :class:`Matches` holds, for every identified star of every frame, the
measured (distorted) pixel position, its 1-sigma centroid noise, the catalog
ICRS unit vector and, when the frame time and observer are known, the
apparent unit vector (where the observer saw the star: parallax, the Sun's
light deflection, aberration; :func:`startrack.sky.apparent_directions`).
On disk it is an ECSV table with the columns of the cross-stage contract:
``frame, hip, x_px, y_px, sigma_px, ux_icrs, uy_icrs, uz_icrs`` and, when
known, ``ux_app, uy_app, uz_app``.  Other extra columns are ignored when
reading.

The calibrators never look at attitudes: the inter-star cosines of the
observed directions (:attr:`Matches.u_observed`: apparent when known, else
catalog) are the observations (seed paper eqs. 5-6).  Aberration compresses
the field toward the apex by up to v/c = 1e-4, a focal-length scale: with
catalog vectors alone the focal length comes out biased by ``-f v/c cos``
(angle of the boresight from the apex).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.checks import check_finite
from startrack.errors import CalibrationError
from startrack.fileio import atomic_path, read_table

__all__ = ["APPARENT_COLUMNS", "MATCH_COLUMNS", "Matches"]

#: Columns of the "matches" contract, in file order.
MATCH_COLUMNS = ("frame", "hip", "x_px", "y_px", "sigma_px", "ux_icrs", "uy_icrs", "uz_icrs")
#: Apparent-direction columns, after the contract's when the observer is known.
APPARENT_COLUMNS = ("ux_app", "uy_app", "uz_app")


def _unit_rows(u: NDArray, name: str) -> NDArray:
    norm = np.linalg.norm(u, axis=1)
    if not np.all(np.isfinite(norm)) or np.any(np.abs(norm - 1.0) > 1e-6):
        raise CalibrationError(f"matches {name} must be unit vectors")
    return u / norm[:, None]


@dataclass(frozen=True, kw_only=True)
class Matches:
    """Identified stars of many frames, as flat arrays sorted by frame.

    Parameters
    ----------
    frame : ndarray of int, shape (N,)
        Frame number of each match (any integers; order of frames is their
        numeric order, which is the order recursive estimators process them).
    hip : ndarray of int, shape (N,)
        Catalog (HIP) number, -1 when unknown.
    x_px, y_px : ndarray, shape (N,)
        Measured centroid (column, row), px.
    sigma_px : ndarray, shape (N,)
        1-sigma centroid noise per axis, px.
    u_icrs : ndarray, shape (N, 3)
        Catalog unit vectors (ICRS at the epoch) of the matched stars.
    u_app : ndarray, shape (N, 3), optional
        Apparent unit vectors (ICRS axes) of the same stars for each frame's
        observer; None when the frame times are unknown (the calibrators then
        use ``u_icrs``, and aberration biases the focal length).
    """

    frame: NDArray[np.int64]
    hip: NDArray[np.int64]
    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    u_icrs: NDArray[np.float64]
    u_app: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        frame = np.asarray(self.frame).astype(np.int64, copy=False).ravel()
        n = frame.size
        hip = np.asarray(self.hip).astype(np.int64, copy=False).ravel()
        x = np.asarray(self.x_px, dtype=np.float64).ravel()
        y = np.asarray(self.y_px, dtype=np.float64).ravel()
        s = np.broadcast_to(np.asarray(self.sigma_px, dtype=np.float64), (n,)).copy()
        u = np.asarray(self.u_icrs, dtype=np.float64).reshape(-1, 3)
        app = None if self.u_app is None else np.asarray(self.u_app, np.float64).reshape(-1, 3)
        columns = [("hip", hip), ("x_px", x), ("y_px", y), ("u_icrs", u)]
        for name, arr in columns + ([("u_app", app)] if app is not None else []):
            if len(arr) != n:
                raise CalibrationError(f"matches column {name} has {len(arr)} rows, frame has {n}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise CalibrationError("matches x_px, y_px must be finite (drop failed centroids)")
        check_finite(
            "matches sigma_px", s, low=0.0, strict=True, array=True, error=CalibrationError
        )
        u = _unit_rows(u, "ux_icrs, uy_icrs, uz_icrs")
        order = np.argsort(frame, kind="stable")
        for name, arr in (("frame", frame), ("hip", hip), ("x_px", x), ("y_px", y)):
            object.__setattr__(self, name, arr[order])
        object.__setattr__(self, "sigma_px", s[order])
        object.__setattr__(self, "u_icrs", u[order])
        if app is not None:
            object.__setattr__(self, "u_app", _unit_rows(app, "ux_app, uy_app, uz_app")[order])

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return int(self.frame.size)

    def __repr__(self) -> str:
        return f"Matches({len(self)} stars in {self.n_frames} frames)"

    @property
    def frame_ids(self) -> NDArray[np.int64]:
        """Distinct frame numbers, ascending."""
        return np.unique(self.frame)

    @property
    def n_frames(self) -> int:
        return int(self.frame_ids.size)

    @property
    def has_apparent(self) -> bool:
        """Whether apparent directions are known (:attr:`u_app` is not None)."""
        return self.u_app is not None

    @property
    def u_observed(self) -> NDArray[np.float64]:
        """The directions the calibrators fit: :attr:`u_app` when known, else :attr:`u_icrs`.

        The sensor images apparent directions, so only these make the
        inter-star angles free of aberration's scale (up to v/c = 1e-4).
        """
        return self.u_icrs if self.u_app is None else self.u_app

    def stars_per_frame(self) -> NDArray[np.int64]:
        """Number of matched stars in each frame of :attr:`frame_ids`."""
        return np.unique(self.frame, return_counts=True)[1]

    def __getitem__(self, index: ArrayLike) -> Matches:
        idx = np.asarray(index)
        return Matches(**{k: None if v is None else v[idx] for k, v in self._columns().items()})

    def _columns(self) -> dict[str, NDArray | None]:
        """Every per-star array, by field name (all of them are per star)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def with_sigma_scale(self, scale: float) -> Matches:
        """A copy with every ``sigma_px`` multiplied by ``scale`` (> 0)."""
        check_finite("sigma scale", scale, low=0.0, strict=True, error=CalibrationError)
        return dataclasses.replace(self, sigma_px=self.sigma_px * scale)

    def with_apparent(self, u_app: ArrayLike | None) -> Matches:
        """A copy with these apparent directions (None: catalog directions only)."""
        return dataclasses.replace(self, u_app=u_app)

    def first_frames(self, n: int) -> Matches:
        """The matches of the first ``n`` frames (in frame order)."""
        ids = self.frame_ids[: int(n)]
        return self[np.isin(self.frame, ids)]

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_arrays(
        cls,
        *,
        frame: ArrayLike,
        x_px: ArrayLike,
        y_px: ArrayLike,
        u_icrs: ArrayLike,
        sigma_px: ArrayLike = 0.1,
        hip: ArrayLike | None = None,
        u_app: ArrayLike | None = None,
    ) -> Matches:
        """Build from arrays; ``sigma_px`` may be a scalar, ``hip`` defaults to -1."""
        frame = np.asarray(frame)
        if hip is None:
            hip = np.full(frame.shape, -1)
        return cls(
            frame=frame,
            hip=hip,
            x_px=x_px,
            y_px=y_px,
            sigma_px=sigma_px,
            u_icrs=u_icrs,
            u_app=u_app,
        )

    @classmethod
    def from_table(cls, table: Any, *, default_sigma_px: float = 0.1) -> Matches:
        """Build from an astropy Table, a dict of columns or a pandas-like mapping.

        Needs ``frame, x_px, y_px, ux_icrs, uy_icrs, uz_icrs``; ``hip`` and
        ``sigma_px`` are optional (-1 and ``default_sigma_px``), and so are
        the apparent directions ``ux_app, uy_app, uz_app`` (all three or none).
        """
        names = list(table.colnames) if hasattr(table, "colnames") else list(table.keys())
        required = ("frame", "x_px", "y_px", "ux_icrs", "uy_icrs", "uz_icrs")
        missing = [c for c in required if c not in names]
        if missing:
            raise CalibrationError(
                f"matches table lacks column(s) {', '.join(missing)}; "
                f"required: {', '.join(required)}"
            )

        def col(name: str) -> NDArray:
            return np.asarray(table[name])

        u = np.stack([col("ux_icrs"), col("uy_icrs"), col("uz_icrs")], axis=-1)
        app = [c for c in APPARENT_COLUMNS if c in names]
        if app and len(app) != len(APPARENT_COLUMNS):
            raise CalibrationError(
                f"matches table has {', '.join(app)} but not all of {', '.join(APPARENT_COLUMNS)}"
            )
        n = len(col("frame"))
        return cls(
            frame=col("frame"),
            hip=col("hip") if "hip" in names else np.full(n, -1),
            x_px=col("x_px"),
            y_px=col("y_px"),
            sigma_px=col("sigma_px") if "sigma_px" in names else default_sigma_px,
            u_icrs=u,
            u_app=np.stack([col(c) for c in APPARENT_COLUMNS], axis=-1) if app else None,
        )

    @classmethod
    def from_identifications(
        cls, identifications: Iterable[Any], *, frames: Iterable[int] | None = None
    ) -> Matches:
        """Build from ``startrack.identify.Identification`` objects (one per frame).

        Each one's ``to_matches(frame=k)`` (or, failing that, its ``pairs``
        table) gives the stars; unsuccessful identifications (no pairs) are
        skipped.  ``frames`` numbers them (default 0, 1, ...).
        """
        tables = []
        ids = list(identifications)
        numbers = list(range(len(ids))) if frames is None else list(frames)
        for number, ident in zip(numbers, ids, strict=True):
            if hasattr(ident, "to_matches"):
                table = ident.to_matches(frame=number)
            else:
                table = getattr(ident, "pairs", None)
                if table is not None and len(table):
                    table = table.copy()
                    table["frame"] = np.full(len(table), number)
            if table is None or len(table) == 0:
                continue
            tables.append(cls.from_table(table))
        if not tables:
            raise CalibrationError("no identified frames: nothing to calibrate")
        return cls.concatenate(tables)

    @classmethod
    def concatenate(cls, parts: Iterable[Matches]) -> Matches:
        """One :class:`Matches` of all ``parts`` (all with apparent directions, or none)."""
        parts = list(parts)
        if not parts:
            raise CalibrationError("no matches to concatenate")
        with_app = {p.has_apparent for p in parts}
        if len(with_app) > 1:
            raise CalibrationError(
                "some matches have apparent directions (ux_app...) and some do not: give every "
                "frame's time and observer, or none"
            )
        columns = [p._columns() for p in parts]
        return cls(
            **{
                k: None if v is None else np.concatenate([c[k] for c in columns])
                for k, v in columns[0].items()
            }
        )

    # ------------------------------------------------------------------ files
    def to_table(self):
        """An astropy Table with the contract columns (and the apparent ones when known)."""
        from astropy.table import Table

        values = [self.frame, self.hip, self.x_px, self.y_px, self.sigma_px, *self.u_icrs.T]
        table = Table(dict(zip(MATCH_COLUMNS, values, strict=True)))
        if self.u_app is not None:
            for k, name in enumerate(APPARENT_COLUMNS):
                table[name] = self.u_app[:, k]
        return table

    def write(self, path: str | Path) -> None:
        """Write an ECSV file atomically (temporary file + ``os.replace``)."""
        with atomic_path(path) as tmp:
            self.to_table().write(tmp, format="ascii.ecsv", overwrite=True)

    @classmethod
    def read(cls, path: str | Path) -> Matches:
        """Read an ECSV (or CSV) matches file."""
        return cls.from_table(read_table(path, what="matches", error=CalibrationError))
