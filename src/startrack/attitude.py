"""Attitude: boresight angles <-> rotations, Wahba solvers and attitude errors.

``R_cam_from_icrs`` rotates ICRS unit vectors into the camera frame,
``s_cam = R @ s_icrs``.  Boresight angles define

    R = Rz(roll) @ Rx(90 deg - dec) @ Rz(90 deg + ra)

with *frame* rotations ``Rz(a) = [[c, s, 0], [-s, c, 0], [0, 0, 1]]`` and
``Rx(b) = [[1, 0, 0], [0, c, s], [0, -s, c]]``; the boresight maps to +z and at
roll 0 camera +x points east and +y north.  See ``docs/conventions.md``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from startrack.errors import AttitudeError

__all__ = [
    "attitude_error",
    "boresight_icrs",
    "from_radec_roll",
    "matrix_to_radec_roll",
    "quest",
    "random_attitudes",
    "to_radec_roll",
    "wahba_svd",
]

_ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0


def _frame_rz(a: NDArray) -> NDArray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack(
        [np.stack([c, s, z], -1), np.stack([-s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def _frame_rx(b: NDArray) -> NDArray:
    c, s = np.cos(b), np.sin(b)
    z, o = np.zeros_like(b), np.ones_like(b)
    return np.stack(
        [np.stack([o, z, z], -1), np.stack([z, c, s], -1), np.stack([z, -s, c], -1)], -2
    )


def from_radec_roll(ra_deg: ArrayLike, dec_deg: ArrayLike, roll_deg: ArrayLike = 0.0) -> Rotation:
    """Boresight right ascension, declination and roll (deg) -> ``R_cam_from_icrs``.

    Parameters
    ----------
    ra_deg, dec_deg : float or array_like
        Boresight ICRS right ascension and declination, deg; dec in [-90, 90].
    roll_deg : float or array_like
        Rotation about the boresight, deg; 0 puts north along camera +y.

    Returns
    -------
    scipy.spatial.transform.Rotation
        A single rotation for scalar input, a stack otherwise.
    """
    ra, dec, roll = np.broadcast_arrays(
        np.asarray(ra_deg, float), np.asarray(dec_deg, float), np.asarray(roll_deg, float)
    )
    if not (np.all(np.isfinite(ra)) and np.all(np.isfinite(dec)) and np.all(np.isfinite(roll))):
        raise AttitudeError("ra_deg, dec_deg and roll_deg must be finite")
    if np.any(np.abs(dec) > 90.0):
        bad = dec[np.abs(dec) > 90.0].ravel()[0]
        raise AttitudeError(f"dec_deg must be within [-90, 90], got {bad:g}")
    m = (
        _frame_rz(np.radians(roll))
        @ _frame_rx(np.radians(90.0 - dec))
        @ _frame_rz(np.radians(90.0 + ra))
    )
    return Rotation.from_matrix(m)


def boresight_icrs(rotation: Rotation) -> NDArray[np.float64]:
    """ICRS unit vector(s) of the camera boresight (+z), ``R^T e_z``."""
    return rotation.inv().apply(np.array([0.0, 0.0, 1.0]))


def to_radec_roll(rotation: Rotation) -> tuple[NDArray, NDArray, NDArray]:
    """``R_cam_from_icrs`` -> boresight (ra_deg, dec_deg, roll_deg).

    ra is in [0, 360), dec in [-90, 90], roll in (-180, 180].  At the poles,
    where ra is undefined, ra is reported as 0 and roll absorbs the rotation.
    """
    return matrix_to_radec_roll(rotation.as_matrix())


def matrix_to_radec_roll(m: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    """:func:`to_radec_roll` of ``R_cam_from_icrs`` given as a matrix (3, 3) or stack (N, 3, 3)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape == (3, 3):
        # One attitude: the same formulas on Python floats (the identification hot path).
        (x0, x1, x2), _, (b0, b1, b2) = m.tolist()
        rxy = math.hypot(b0, b1)
        dec = math.atan2(b2, rxy)
        ra = 0.0 if rxy < 1e-12 else math.atan2(b1, b0)
        sr, cr, sd, cd = math.sin(ra), math.cos(ra), math.sin(dec), math.cos(dec)
        roll = math.atan2(-sd * cr * x0 - sd * sr * x1 + cd * x2, -sr * x0 + cr * x1)
        roll_deg = math.degrees(roll)
        if roll_deg <= -180.0:
            roll_deg += 360.0
        return math.degrees(ra) % 360.0, math.degrees(dec), roll_deg
    b = m[..., 2, :]
    dec = np.arctan2(b[..., 2], np.hypot(b[..., 0], b[..., 1]))
    at_pole = np.hypot(b[..., 0], b[..., 1]) < 1e-12
    ra = np.where(at_pole, 0.0, np.arctan2(b[..., 1], b[..., 0]))
    east = np.stack([-np.sin(ra), np.cos(ra), np.zeros_like(ra)], -1)
    north = np.stack([-np.sin(dec) * np.cos(ra), -np.sin(dec) * np.sin(ra), np.cos(dec)], -1)
    xcam = m[..., 0, :]
    roll = np.arctan2(np.sum(xcam * north, -1), np.sum(xcam * east, -1))
    ra_deg = np.degrees(ra) % 360.0
    roll_deg = np.degrees(roll)
    roll_deg = np.where(roll_deg <= -180.0, roll_deg + 360.0, roll_deg)
    if np.ndim(ra_deg) == 0:
        return float(ra_deg), float(np.degrees(dec)), float(roll_deg)
    return ra_deg, np.degrees(dec), roll_deg


def random_attitudes(n: int, *, rng: np.random.Generator | int | None = None) -> Rotation:
    """``n`` attitudes uniformly distributed over SO(3)."""
    return Rotation.random(n, rng=np.random.default_rng(rng))


def _check_pairs(
    cam: ArrayLike, icrs: ArrayLike, weights: ArrayLike | None
) -> tuple[NDArray, NDArray, NDArray]:
    b = np.atleast_2d(np.asarray(cam, float))
    r = np.atleast_2d(np.asarray(icrs, float))
    if b.shape != r.shape or b.shape[-1] != 3:
        raise AttitudeError(
            f"camera and ICRS vectors must both have shape (N, 3), got {b.shape} and {r.shape}"
        )
    if len(b) < 2:
        raise AttitudeError(f"an attitude needs at least 2 vector pairs, got {len(b)}")
    w = np.ones(len(b)) if weights is None else np.asarray(weights, float).ravel()
    if w.shape != (len(b),) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise AttitudeError("weights must be N finite non-negative numbers")
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    r = r / np.linalg.norm(r, axis=1, keepdims=True)
    return b, r, w


def wahba_svd(
    cam_vectors: ArrayLike, icrs_vectors: ArrayLike, *, weights: ArrayLike | None = None
) -> Rotation:
    """Weighted least-squares attitude (Wahba's problem) by SVD.

    Minimises ``sum_i w_i |b_i - R r_i|^2`` with ``b`` the camera-frame and
    ``r`` the ICRS unit vectors (Markley's SVD method, via
    ``Rotation.align_vectors``).  For measurement noise of ``sigma_i`` rad per
    axis, use ``w_i = 1 / sigma_i^2``.
    """
    b, r, w = _check_pairs(cam_vectors, icrs_vectors, weights)
    rotation, _ = Rotation.align_vectors(b, r, weights=w)
    return rotation


def quest(
    cam_vectors: ArrayLike, icrs_vectors: ArrayLike, *, weights: ArrayLike | None = None
) -> Rotation:
    """Weighted attitude by Shuster's QUEST algorithm.

    Solves the same problem as :func:`wahba_svd` through the largest root of
    Davenport's characteristic equation (Newton-Raphson from ``sum w``).  The
    180 deg singularity of the Gibbs vector is avoided by the method of
    sequential rotations: the problem is also solved with the reference frame
    rotated by 180 deg about each axis, and the best-conditioned solution kept.
    """
    b, r, w = _check_pairs(cam_vectors, icrs_vectors, weights)
    best = None
    for axis in (None, 0, 1, 2):
        flip = np.ones(3)
        if axis is not None:
            flip = -np.ones(3)
            flip[axis] = 1.0  # 180 deg rotation about `axis`
        q, gamma = _quest_core(b, r * flip, w)
        # |gamma| is proportional to the scalar part of the quaternion; all four
        # tries share the same scale, so the largest is the best conditioned.
        if best is None or gamma > best[1]:
            best = (q, gamma, flip)
    q, _, flip = best
    # q is Shuster's attitude quaternion (vector part, scalar) for A = R; scipy's
    # active convention is its conjugate.
    rot = Rotation.from_quat([-q[0], -q[1], -q[2], q[3]])
    return rot * Rotation.from_matrix(np.diag(flip))


def _quest_core(b: NDArray, r: NDArray, w: NDArray) -> tuple[NDArray, float]:
    # Shuster & Oh (1981); returns the unit quaternion and |gamma|.
    bmat = (w[:, None] * b).T @ r
    s = bmat + bmat.T
    z = np.array([bmat[1, 2] - bmat[2, 1], bmat[2, 0] - bmat[0, 2], bmat[0, 1] - bmat[1, 0]])
    sigma = np.trace(bmat)
    kappa = 0.5 * (np.trace(s) ** 2 - np.trace(s @ s))  # trace of adj(S)
    delta = np.linalg.det(s)
    a = sigma**2 - kappa
    bq = sigma**2 + z @ z
    c = delta + z @ s @ z
    d = z @ s @ s @ z
    lam = float(np.sum(w))
    for _ in range(50):
        f = lam**4 - (a + bq) * lam**2 - c * lam + (a * bq + c * sigma - d)
        fp = 4 * lam**3 - 2 * (a + bq) * lam - c
        step = f / fp if fp != 0 else 0.0
        lam -= step
        if abs(step) < 1e-15 * max(1.0, lam):
            break
    alpha = lam**2 - sigma**2 + kappa
    beta = lam - sigma
    gamma = (lam + sigma) * alpha - delta
    x = (alpha * np.eye(3) + beta * s + s @ s) @ z
    q = np.append(x, gamma)
    norm = np.linalg.norm(q)
    return q / norm, abs(gamma)


def attitude_error(true: Rotation, est: Rotation) -> tuple[NDArray, NDArray]:
    """Attitude error of ``est`` with respect to ``true`` (both ``R_cam_from_icrs``).

    Returns
    -------
    cross_arcsec : float or ndarray
        Angle between the true and estimated boresights, arcsec (>= 0).
    roll_arcsec : float or ndarray
        Signed rotation about the boresight of the error rotation
        ``est * true^-1`` (its twist about camera +z), arcsec.
    """
    bt = boresight_icrs(true)
    be = boresight_icrs(est)
    cross = np.arctan2(np.linalg.norm(np.cross(bt, be), axis=-1), np.sum(bt * be, axis=-1))
    dq = (est * true.inv()).as_quat()
    twist = 2.0 * np.arctan2(dq[..., 2], dq[..., 3])
    twist = (twist + np.pi) % (2 * np.pi) - np.pi
    cross_arcsec = cross * _ARCSEC_PER_RAD
    roll_arcsec = twist * _ARCSEC_PER_RAD
    if np.ndim(cross_arcsec) == 0:
        return float(cross_arcsec), float(roll_arcsec)
    return cross_arcsec, roll_arcsec
