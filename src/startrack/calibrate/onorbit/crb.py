"""Cramer-Rao bound of on-orbit calibration from inter-star angles.

With Gaussian centroid noise and exact catalog vectors, the Fisher
information of the camera parameters from one frame is ``A = Hw^T Hw`` of
:mod:`.angles`: ``H^T C^+ H`` with ``C = J Sigma J^T`` the (singular) pair
covariance, pairs sharing a star correlated.  The bound for a set of frames
is ``(sum_k A_k)^-1``.

:func:`crb_centroid_space` computes the same bound independently, in
centroid space with each frame's attitude as a nuisance parameter,

    F_k = (A^T A - A^T B (B^T B)^-1 B^T A) / sigma^2,
    A = dz/dtheta,  B = dz/d(rotation),

by finite differences of :meth:`startrack.camera.Camera.vector_to_pixel`.
The two agree (tests) because the inter-star angles carry exactly the
rotation-invariant part of the centroids.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import Camera

from .angles import DEFAULT_PARAMETERS, FrameStack, ParameterSpace, linearize
from .matches import Matches

__all__ = ["crb", "crb_centroid_space", "fisher_per_frame"]


def fisher_per_frame(
    matches: Matches,
    camera: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
    min_stars: int = 3,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Frame ids and per-frame Fisher information (F, p, p), physical units."""
    space = ParameterSpace(camera, tuple(names))
    stack = FrameStack.build(matches, camera, min_stars=min_stars)
    lin = linearize(stack.groups, space.vector(), space)
    s = 1.0 / space.scale[space.index]
    return stack.frame_ids, lin.A * np.outer(s, s)


def crb(
    matches: Matches,
    camera: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
    cumulative: bool = False,
    min_stars: int = 3,
) -> NDArray[np.float64]:
    """Cramer-Rao bound of the parameters from the frames of ``matches``.

    Parameters
    ----------
    matches : Matches
        Frames (their measured centroids are used as the geometry; pass
        noise-free ones for the exact bound).
    camera : Camera
        The true camera (the bound is evaluated there).
    names : sequence of str
        Estimated parameters.
    cumulative : bool
        If True return the 1-sigma bound after each frame, shape (F, p);
        else the covariance bound (p, p) for all frames.

    Returns
    -------
    ndarray
        Physical units (mm, mm^-2, mm^-4).
    """
    _, fisher = fisher_per_frame(matches, camera, names=names, min_stars=min_stars)
    if not cumulative:
        return np.linalg.inv(fisher.sum(axis=0))
    cum = np.cumsum(fisher, axis=0)
    out = np.full((len(cum), cum.shape[1]), np.inf)
    ok = np.linalg.matrix_rank(cum) == cum.shape[1]
    out[ok] = np.sqrt(np.einsum("fii->fi", np.linalg.inv(cum[ok])))
    return out


def crb_centroid_space(
    frame: ArrayLike,
    x_true_px: ArrayLike,
    y_true_px: ArrayLike,
    sigma_px: float,
    camera: Camera,
    *,
    names: Sequence[str] = DEFAULT_PARAMETERS,
    step: dict[str, float] | None = None,
) -> NDArray[np.float64]:
    """CRB (p, p) from centroids with per-frame attitude nuisance (independent check).

    Parameters
    ----------
    frame : array_like of int, shape (N,)
        Frame of each star.
    x_true_px, y_true_px : array_like, shape (N,)
        Noise-free centroids through ``camera``.
    sigma_px : float
        Centroid noise per axis, px.
    camera : Camera
        The true camera.
    names : sequence of str
        Estimated parameters.
    step : dict, optional
        Finite-difference steps per parameter (physical units).
    """
    frame = np.asarray(frame)
    x = np.asarray(x_true_px, float)
    y = np.asarray(y_true_px, float)
    steps = {"x0_mm": 1e-4, "y0_mm": 1e-4, "f_mm": 1e-3, "k1_per_mm2": 1e-7, "k2_per_mm4": 1e-9}
    steps.update(step or {})
    s = camera.pixel_to_vector(x, y)  # true camera-frame directions
    cols = []
    for name in names:
        h = steps[name]
        v = getattr(camera, name)
        xp, yp, _ = camera.replace(**{name: v + h}).vector_to_pixel(s)
        xm, ym, _ = camera.replace(**{name: v - h}).vector_to_pixel(s)
        cols.append(np.stack([(xp - xm) / (2 * h), (yp - ym) / (2 * h)], -1))
    a = np.stack(cols, -1)  # (N, 2, p)
    rot = []
    for k in range(3):
        h = 1e-6
        rv = np.zeros(3)
        rv[k] = h
        xp, yp, _ = camera.vector_to_pixel(Rotation.from_rotvec(rv).apply(s))
        xm, ym, _ = camera.vector_to_pixel(Rotation.from_rotvec(-rv).apply(s))
        rot.append(np.stack([(xp - xm) / (2 * h), (yp - ym) / (2 * h)], -1))
    b = np.stack(rot, -1)  # (N, 2, 3)
    ids, inv = np.unique(frame, return_inverse=True)
    nf, p = len(ids), len(names)
    saa = np.zeros((nf, p, p))
    sab = np.zeros((nf, p, 3))
    sbb = np.zeros((nf, 3, 3))
    np.add.at(saa, inv, np.einsum("nci,ncj->nij", a, a))
    np.add.at(sab, inv, np.einsum("nci,ncj->nij", a, b))
    np.add.at(sbb, inv, np.einsum("nci,ncj->nij", b, b))
    counts = np.bincount(inv)
    use = counts >= 3
    fisher = saa[use] - sab[use] @ np.linalg.solve(sbb[use], sab[use].transpose(0, 2, 1))
    return np.linalg.inv(fisher.sum(axis=0)) * sigma_px**2
