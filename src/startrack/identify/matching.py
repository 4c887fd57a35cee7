"""Shared machinery: centroid input, catalog prediction, verification and refinement.

Verification and the false-match bound
--------------------------------------
Given a hypothesised attitude, the catalog stars of the database are projected
into the image and each is paired with the nearest centroid within ``r`` px.
If the hypothesis were wrong, the other ``n`` centroids (those not used to
form it) would sit at positions unrelated to the projected stars, and each
would land within ``r`` of one of the ``n_pred`` projected stars with
probability at most

    p = min(1, n_pred * pi * r**2 / (W * H)).

The chance of ``m`` or more such coincidences is the binomial tail
``P(X >= m | n, p)``.  A search that examined ``H`` hypotheses before accepting
one is bounded by the union bound

    P_false <= H * P(X >= m | n, p),

which is the ``false_match_probability`` reported and compared with
:attr:`IdentifyConfig.max_false_match_probability`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import bdtrc

from startrack.camera import Camera
from startrack.errors import IdentificationError

__all__ = [
    "CentroidField",
    "cone_stars",
    "false_match_probability",
    "fast_wahba_matrix",
    "half_diagonal_rad",
    "match_predictions",
    "predict_catalog",
    "project_stars",
]

_RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0


def false_match_probability(
    *,
    n_trials: int,
    n_matched: int,
    n_predicted: int,
    radius_px: float,
    area_px2: float,
    n_hypotheses: int = 1,
) -> float:
    """Union bound on a chance alignment: ``H * P(X >= m)``, ``X ~ Binomial(n, p)``.

    ``p = min(1, n_predicted * pi * radius_px**2 / area_px2)``; see the module docstring.
    """
    if n_matched <= 0:
        return 1.0
    if n_trials <= 0:
        return 1.0
    p = min(1.0, n_predicted * math.pi * radius_px**2 / area_px2)
    tail = float(bdtrc(n_matched - 1, n_trials, p))
    return min(1.0, max(1, n_hypotheses) * tail)


def fast_wahba_matrix(
    b: NDArray[np.float64], r: NDArray[np.float64], w: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """Matrix ``M`` minimising ``sum w |b - M r|^2`` (Markley's SVD), for inner loops.

    The public, validated solver is :func:`startrack.attitude.wahba_svd`; this is
    the same SVD without input checks or a ``Rotation`` object.
    """
    bm = (b * w[:, None]).T @ r if w is not None else b.T @ r
    u, _, vt = np.linalg.svd(bm)
    # det(U) det(V^T) = sign(det B); a scalar 3x3 determinant is cheaper than
    # two numpy det calls in this hot path.
    (a, b_, c), (d, e, f), (g, h, i) = bm.tolist()
    det_b = a * (e * i - f * h) - b_ * (d * i - f * g) + c * (d * h - e * g)
    if det_b < 0.0:
        u = u * np.array([1.0, 1.0, -1.0])
    return u @ vt


@dataclass
class CentroidField:
    """Centroids of one image prepared for identification (internal).

    Attributes
    ----------
    x_px, y_px, sigma_px : ndarray
        Positions and their uncertainty, px.
    flux : ndarray or None
        Brightness (any unit), used for the magnitude check.
    order : ndarray of int
        Input rows sorted brightest first (the input order when no flux is given).
    """

    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    flux: NDArray[np.float64] | None
    order: NDArray[np.int64]
    _tree: object = None

    @classmethod
    def from_input(cls, centroids, *, default_sigma_px: float) -> CentroidField:
        """Accept an astropy Table / mapping with ``x_px, y_px`` or an (N, 2) array."""
        flux = None
        sigma = None
        if hasattr(centroids, "colnames") or isinstance(centroids, Mapping):
            names = centroids.colnames if hasattr(centroids, "colnames") else list(centroids)
            if "x_px" not in names or "y_px" not in names:
                raise IdentificationError(
                    f"centroids need columns x_px and y_px; found {', '.join(map(str, names))}"
                )
            x = np.asarray(centroids["x_px"], dtype=np.float64)
            y = np.asarray(centroids["y_px"], dtype=np.float64)
            if "sigma_px" in names:
                sigma = np.asarray(centroids["sigma_px"], dtype=np.float64)
            if "flux" in names:
                flux = np.asarray(centroids["flux"], dtype=np.float64)
        else:
            arr = np.asarray(centroids, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] not in (2, 3):
                raise IdentificationError(
                    "centroids must be a table with x_px, y_px or an (N, 2) array of "
                    f"(x_px, y_px) (optionally a 3rd flux column), got shape {arr.shape}"
                )
            x, y = arr[:, 0].copy(), arr[:, 1].copy()
            if arr.shape[1] == 3:
                flux = arr[:, 2].copy()
        if x.shape != y.shape or x.ndim != 1:
            raise IdentificationError("x_px and y_px must be 1-D arrays of the same length")
        if sigma is None:
            sigma = np.full(x.shape, default_sigma_px)
        sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, default_sigma_px)
        good = np.isfinite(x) & np.isfinite(y)
        if flux is not None:
            good &= np.isfinite(flux)
        idx = np.flatnonzero(good)
        if flux is not None:
            # Brightest first: a stable sort keeps the input order among ties.
            idx = idx[np.argsort(-flux[idx], kind="stable")]
        return cls(
            x_px=x[idx],
            y_px=y[idx],
            sigma_px=sigma[idx],
            flux=None if flux is None else flux[idx],
            order=idx.astype(np.int64),
        )

    @property
    def n(self) -> int:
        return int(self.x_px.shape[0])

    @property
    def tree(self):
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(np.column_stack([self.x_px, self.y_px]))
        return self._tree


def cone_stars(
    db, matrix: NDArray[np.float64], camera: Camera, *, margin_px: float = 0.0
) -> NDArray[np.int64]:
    """Database stars within the half diagonal (+0.5 deg + margin) of the boresight."""
    radius = half_diagonal_rad(camera) + math.radians(0.5)
    radius += margin_px * camera.pitch_mm / camera.f_mm
    chord = 2.0 * math.sin(min(radius, math.pi) / 2.0)
    return np.asarray(db.tree.query_ball_point(matrix[2], chord), dtype=np.int64)


def project_stars(
    db,
    star: NDArray[np.int64],
    matrix: NDArray[np.float64],
    camera: Camera,
    *,
    margin_px: float = 0.0,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Pixel positions of database stars ``star`` at attitude ``matrix``; in-image only."""
    if star.size == 0:
        return star, np.zeros(0), np.zeros(0)
    cam = db.vectors[star] @ matrix.T
    x, y, _ = camera.vector_to_pixel(cam)
    m = margin_px
    inside = (
        (x >= -0.5 - m)
        & (x <= camera.width_px - 0.5 + m)
        & (y >= -0.5 - m)
        & (y <= camera.height_px - 0.5 + m)
    )
    return star[inside], x[inside], y[inside]


def predict_catalog(
    db, matrix: NDArray[np.float64], camera: Camera, *, margin_px: float = 0.0
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Database stars that fall in the image at attitude ``matrix`` (R_cam_from_icrs).

    Returns
    -------
    star, x_px, y_px : ndarray
        Database star index and predicted pixel position (within the image
        extended by ``margin_px``).
    """
    star = cone_stars(db, matrix, camera, margin_px=margin_px)
    return project_stars(db, star, matrix, camera, margin_px=margin_px)


_HALF_DIAG_CACHE: dict[tuple, float] = {}


def half_diagonal_rad(camera: Camera) -> float:
    """Half the field diagonal, rad (memoised: the exact value costs two projections)."""
    key = (camera.width_px, camera.height_px, camera.pitch_mm, camera.f_mm)
    value = _HALF_DIAG_CACHE.get(key)
    if value is None:
        value = math.radians(camera.fov_diagonal_deg) / 2.0
        if len(_HALF_DIAG_CACHE) > 256:
            _HALF_DIAG_CACHE.clear()
        _HALF_DIAG_CACHE[key] = value
    return value


def match_predictions(
    field: CentroidField,
    x_px: NDArray[np.float64],
    y_px: NDArray[np.float64],
    radius_px: float | NDArray[np.float64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """One-to-one pairs of predicted positions and centroids within ``radius_px``.

    Each prediction takes its nearest centroid; a centroid claimed twice keeps
    the closer prediction.  ``radius_px`` may be per centroid (array of length
    ``field.n``), in which case a pair is kept when its distance is within the
    centroid's radius.

    Returns
    -------
    pred, centroid, dist_px : ndarray
        Indices into the predictions and into the field, and the distance, px.
    """
    if x_px.size == 0 or field.n == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros(0)
    per_centroid = np.ndim(radius_px) > 0
    r_max = float(np.max(radius_px)) if per_centroid else float(radius_px)
    dist, cen = field.tree.query(np.column_stack([x_px, y_px]), k=1, distance_upper_bound=r_max)
    ok = np.isfinite(dist)
    pred = np.flatnonzero(ok)
    cen = cen[ok].astype(np.int64)
    dist = dist[ok]
    if per_centroid and pred.size:
        keep = dist <= np.asarray(radius_px)[cen]
        pred, cen, dist = pred[keep], cen[keep], dist[keep]
    if pred.size > 1:
        order = np.lexsort((dist, cen))
        pred, cen, dist = pred[order], cen[order], dist[order]
        first = np.ones(cen.shape, dtype=bool)
        first[1:] = cen[1:] != cen[:-1]
        pred, cen, dist = pred[first], cen[first], dist[first]
    return pred, cen, dist
