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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.checks import check_finite
from startrack.errors import CalibrationError
from startrack.fileio import atomic_path, read_table
from startrack.identified import ICRS_COLUMNS, IdentifiedStars, per_star

__all__ = ["APPARENT_COLUMNS", "MATCH_COLUMNS", "Matches"]

#: Columns of the "matches" contract, in file order.
MATCH_COLUMNS = ("frame", "hip", "x_px", "y_px", "sigma_px", *ICRS_COLUMNS)
#: Apparent-direction columns, after the contract's when the observer is known.
APPARENT_COLUMNS = ("ux_app", "uy_app", "uz_app")


@dataclass(frozen=True, kw_only=True)
class Matches(IdentifiedStars):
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

    The table type, its validation and its builders (``from_arrays``,
    ``from_table``, ``to_table``, ``concatenate``) are
    :class:`startrack.identified.IdentifiedStars`'s.
    """

    u_icrs: NDArray[np.float64] = field(metadata=per_star("unit", columns=ICRS_COLUMNS))
    u_app: NDArray[np.float64] | None = field(
        default=None, metadata=per_star("unit", columns=APPARENT_COLUMNS)
    )

    what: ClassVar[str] = "matches"
    default_sigma_px: ClassVar[float] = 0.1
    sort_by_frame: ClassVar[bool] = True

    # ------------------------------------------------------------------ basics
    def __repr__(self) -> str:
        return f"Matches({len(self)} stars in {self.n_frames} frames)"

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
        if len({p.has_apparent for p in parts}) > 1:
            raise CalibrationError(
                "some matches have apparent directions (ux_app...) and some do not: give every "
                "frame's time and observer, or none"
            )
        return super().concatenate(parts)

    # ------------------------------------------------------------------ files
    def write(self, path: str | Path) -> None:
        """Write an ECSV file atomically (temporary file + ``os.replace``)."""
        with atomic_path(path) as tmp:
            self.to_table().write(tmp, format="ascii.ecsv", overwrite=True)

    @classmethod
    def read(cls, path: str | Path) -> Matches:
        """Read an ECSV (or CSV) matches file."""
        return cls.from_table(read_table(path, what="matches", error=CalibrationError))
