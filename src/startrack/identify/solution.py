"""From a hypothesised attitude to an accepted, refined identification.

Both search paths (lost-in-space triangles and tracking) produce attitude
hypotheses; this module verifies one (counts catalog stars landing on other
centroids and bounds the false-match probability), then matches every
centroid it can and refines attitude and plate scale with weighted Wahba.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.attitude import to_radec_roll
from startrack.camera import Camera
from startrack.identify.config import IdentifyConfig
from startrack.identify.database import PairDatabase
from startrack.identify.matching import (
    CentroidField,
    cone_stars,
    false_match_probability,
    fast_wahba_matrix,
    match_predictions,
    project_stars,
)
from startrack.identify.result import Identification

__all__ = ["Problem", "Stage", "Verified", "finalize", "verify_hypothesis"]

_RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0


@dataclass(frozen=True)
class Stage:
    """Camera uncertainty assumed in one search stage.

    Attributes
    ----------
    focal_uncertainty : float
        Relative focal-length uncertainty (scale of all angles).
    principal_point_px : float
        Principal-point uncertainty, px.
    model_error_px : float
        Other camera-model errors (distortion), px.
    fit_focal : bool
        Estimate the plate scale.
    """

    focal_uncertainty: float
    principal_point_px: float
    model_error_px: float
    fit_focal: bool


@dataclass
class Problem:
    """One identification call: centroids, camera, database, settings (internal)."""

    field: CentroidField
    camera: Camera
    db: PairDatabase
    config: IdentifyConfig
    t0: float
    n_hypotheses: int = 0
    weak: Identification | None = None
    best_rejected_matches: int = 0
    best_rejected_fmp: float = 1.0
    rad_per_px: float = 0.0
    area_px2: float = 0.0
    median_sigma_px: float = 0.0
    _vectors: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rad_per_px = self.camera.pitch_mm / self.camera.f_mm
        sig = self.field.sigma_px
        self.median_sigma_px = _median(sig) if sig.size else 0.0
        self.area_px2 = float(self.camera.width_px * self.camera.height_px)

    def vectors(self, camera: Camera) -> NDArray[np.float64]:
        """Observed camera-frame vectors of all centroids through ``camera`` (cached)."""
        key = camera.f_mm
        v = self._vectors.get(key)
        if v is None:
            v = camera.pixel_to_vector(self.field.x_px, self.field.y_px)
            if len(self._vectors) > 64:
                self._vectors.clear()
            self._vectors[key] = v
        return v


@dataclass
class Verified:
    """An attitude hypothesis that passed verification."""

    matrix: NDArray[np.float64]
    camera: Camera
    n_matched: int
    false_match_probability: float
    radius_px: float
    near: NDArray[np.int64] | None = None
    pairs: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None


def verify_hypothesis(
    prob: Problem,
    matrix: NDArray[np.float64],
    camera: Camera,
    *,
    used: NDArray[np.int64],
    radius_px: float,
    near: NDArray[np.int64] | None = None,
) -> Verified | None:
    """Count catalog stars landing on centroids other than ``used``; accept or not.

    Parameters
    ----------
    matrix : ndarray (3, 3)
        Hypothesised ``R_cam_from_icrs``.
    camera : Camera
        Camera (with the hypothesis's plate scale).
    used : ndarray of int
        Field indices of the centroids that formed the hypothesis.
    radius_px : float
        Match radius, px.
    near : ndarray of int, optional
        Database stars that cover the field at ``matrix`` (default: a cone query).
    """
    if near is None:
        near = cone_stars(prob.db, matrix, camera)
    star, px, py = project_stars(prob.db, near, matrix, camera)
    pred, cen, _ = match_predictions(prob.field, px, py, radius_px)
    is_used = np.zeros(prob.field.n, dtype=bool)
    is_used[used] = True
    others = ~is_used[cen]
    m = int(np.count_nonzero(others))
    n_trials = prob.field.n - used.size
    fmp = false_match_probability(
        n_trials=n_trials,
        n_matched=m,
        n_predicted=int(star.size),
        radius_px=radius_px,
        area_px2=prob.area_px2,
        n_hypotheses=prob.n_hypotheses,
    )
    if m < prob.config.min_verified_stars or fmp > prob.config.max_false_match_probability:
        if fmp < prob.best_rejected_fmp:
            prob.best_rejected_fmp = fmp
            prob.best_rejected_matches = m
        return None
    return Verified(
        matrix=matrix,
        camera=camera,
        n_matched=m,
        false_match_probability=fmp,
        radius_px=radius_px,
        near=near,
        pairs=(star[pred], cen),
    )


def _fit_focal_mm(
    camera: Camera, matrix: NDArray, x_px: NDArray, y_px: NDArray, icrs: NDArray
) -> float:
    """Focal length that best scales catalog tangent-plane radii to the measured ones.

    Uses radii about the principal point, so a detector rotation does not
    matter: ``f = sum(|u| |a|) / sum(|a|^2)`` with ``u`` the undistorted
    focal-plane offset and ``a`` the catalog star's tangent-plane coordinates.
    """
    c = icrs @ matrix.T
    a = np.hypot(c[:, 0], c[:, 1]) / c[:, 2]
    xm, ym = camera.pixel_to_focal(x_px, y_px)
    xu, yu = camera.undistort(xm, ym)
    u = np.hypot(xu - camera.x0_mm, yu - camera.y0_mm)
    den = float(np.sum(a * a))
    if den <= 0:
        return camera.f_mm
    return float(np.sum(u * a) / den)


def finalize(prob: Problem, verified: Verified, *, stage: Stage, mode: str) -> Identification:
    """Match every centroid, refine attitude (and plate scale), build the result."""
    field_, db, cfg = prob.field, prob.db, prob.config
    matrix, camera = verified.matrix, verified.camera
    sigma = field_.sigma_px
    radius = np.full(field_.n, verified.radius_px)
    model_sigma_px = stage.model_error_px / cfg.n_sigma
    rho = camera.pitch_mm / camera.f_mm
    # The attitude moves by far less than a degree from here on: one cone query.
    near = verified.near if verified.near is not None else cone_stars(db, matrix, camera)
    n_iter = 3 if stage.fit_focal else 1
    for iteration in range(n_iter):
        if iteration == 0 and verified.pairs is not None:
            stars, cen = verified.pairs
        else:
            star, px, py = project_stars(db, near, matrix, camera)
            pred, cen, _ = match_predictions(field_, px, py, radius)
            stars = star[pred]
        if cen.size < 2:
            break
        if stage.fit_focal and cen.size >= 4:
            f_new = _fit_focal_mm(
                camera, matrix, field_.x_px[cen], field_.y_px[cen], db.vectors[stars]
            )
            if math.isfinite(f_new) and f_new > 0:
                camera = camera.replace(f_mm=f_new)
                rho = camera.pitch_mm / camera.f_mm
        b = prob.vectors(camera)[cen]
        r = db.vectors[stars]
        w = 1.0 / (sigma[cen] ** 2 + model_sigma_px**2)
        matrix = fast_wahba_matrix(b, r, w)
        if cen.size >= 10:
            # Residual scatter beyond the centroid noise is camera-model error;
            # the median of a 2-D Gaussian radius is 1.177 sigma.
            res_px = np.linalg.norm(b - r @ matrix.T, axis=1) / rho
            sigma_tot = _median(res_px) / 1.1774
            med_sigma = prob.median_sigma_px
            model_sigma_px = math.sqrt(max(0.0, sigma_tot**2 - med_sigma**2))
        radius = cfg.final_gate_sigma * np.sqrt(sigma**2 + model_sigma_px**2)
    # Final pairs: gate by residual, drop blends, then check magnitudes.
    star, px, py = project_stars(db, near, matrix, camera)
    pred, cen, _ = match_predictions(field_, px, py, radius)
    stars = star[pred]
    keep = _unblended(pred, px, py, db.mag[star], radius[cen])
    pred, cen, stars = pred[keep], cen[keep], stars[keep]
    if field_.flux is not None and cen.size >= 5 and math.isfinite(cfg.mag_tolerance_mag):
        keep = _magnitude_consistent(field_.flux[cen], db.mag[stars], cfg.mag_tolerance_mag)
        stars, cen = stars[keep], cen[keep]
    if cen.size < 2:
        return Identification(
            status="no_match",
            n_centroids=field_.n,
            mode=mode,
            message="verified attitude kept fewer than 2 pairs after refinement",
            time_ms=(time.perf_counter() - prob.t0) * 1e3,
        )
    b = prob.vectors(camera)[cen]
    r = db.vectors[stars]
    w = 1.0 / (sigma[cen] ** 2 + model_sigma_px**2)
    # The SVD solution of startrack.attitude.wahba_svd (Markley), without its
    # input validation and Rotation round trip: this is the hot path.
    # The SVD result is orthonormal to rounding: no re-orthonormalisation.
    m_final = fast_wahba_matrix(b, r, w)
    rotation = Rotation.from_matrix(m_final, assume_valid=True)
    pred_cam = r @ m_final.T
    cross = np.column_stack(
        [
            b[:, 1] * pred_cam[:, 2] - b[:, 2] * pred_cam[:, 1],
            b[:, 2] * pred_cam[:, 0] - b[:, 0] * pred_cam[:, 2],
            b[:, 0] * pred_cam[:, 1] - b[:, 1] * pred_cam[:, 0],
        ]
    )
    res = np.arctan2(np.sqrt(np.sum(cross * cross, axis=1)), np.sum(b * pred_cam, axis=1))
    ra, dec, roll = to_radec_roll(rotation)
    order = np.argsort(cen)
    cen, stars, b, r, res = cen[order], stars[order], b[order], r[order], res[order]
    elapsed = (time.perf_counter() - prob.t0) * 1e3
    return Identification(
        status="identified",
        attitude=rotation,
        ra_deg=float(ra),
        dec_deg=float(dec),
        roll_deg=float(roll),
        centroid_index=field_.order[cen],
        hip=db.hip[stars],
        x_px=field_.x_px[cen],
        y_px=field_.y_px[cen],
        sigma_px=field_.sigma_px[cen],
        icrs_vectors=r,
        cam_vectors=b,
        residual_arcsec=res * _RAD_TO_ARCSEC,
        false_match_probability=verified.false_match_probability,
        focal_scale=camera.f_mm / prob.camera.f_mm,
        time_ms=elapsed,
        mode=mode,
        n_centroids=field_.n,
        n_predicted=int(star.size),
        fov_deg=_fov_deg(camera),
    )


def _median(a: NDArray) -> float:
    """Median of a non-empty 1-D array (np.median's overhead dominates for short arrays)."""
    s = np.sort(a)
    n = s.shape[0]
    h = n // 2
    return float(s[h]) if n % 2 else 0.5 * float(s[h - 1] + s[h])


def _fov_deg(camera: Camera) -> float:
    return math.degrees(2.0 * math.atan(0.5 * camera.width_px * camera.pitch_mm / camera.f_mm))


def _magnitude_consistent(flux: NDArray, mag: NDArray, tol_mag: float) -> NDArray[np.bool_]:
    """Pairs whose catalog magnitude agrees with ``-2.5 log10(flux) + zp`` within tolerance.

    The zero point is the median over the pairs; the tolerance widens to 3
    robust standard deviations of the differences when those are larger
    (saturated stars, colour terms).
    """
    ok = flux > 0
    inst = np.where(ok, -2.5 * np.log10(np.where(ok, flux, 1.0)), np.nan)
    d = mag - inst
    good = np.isfinite(d)
    if np.count_nonzero(good) < 5:
        return np.ones(flux.shape, dtype=bool)
    zp = _median(d[good])
    spread = 1.4826 * _median(np.abs(d[good] - zp))
    tol = max(tol_mag, 3.0 * spread)
    return ~good | (np.abs(d - zp) <= tol)


# A companion this much fainter moves a blended centroid by < 10 % of the separation.
_BLEND_DMAG = 2.5


def _unblended(
    pred: NDArray[np.int64], px: NDArray, py: NDArray, mag: NDArray, radius_px: NDArray
) -> NDArray[np.bool_]:
    """False for pairs whose catalog star has a comparable neighbour within 2 gate radii.

    Such a centroid is a blend of two stars: which HIP it "is" is a matter of
    convention and its position is biased, so it is left out of the pairs.
    """
    keep = np.ones(pred.shape, dtype=bool)
    if pred.size == 0 or px.size < 2:
        return keep
    blend_px = np.maximum(2.0 * radius_px, 2.0)
    dx = px[pred][:, None] - px[None, :]
    dy = py[pred][:, None] - py[None, :]
    near = np.hypot(dx, dy) <= blend_px[:, None]
    near[np.arange(pred.size), pred] = False
    comparable = mag[None, :] - mag[pred][:, None] < _BLEND_DMAG
    return ~np.any(near & comparable, axis=1)
