"""Inter-star cosines g_ij(x0, y0, f[, k1, k2]) of measured centroids (seed paper eq. 6).

The observable of on-orbit calibration is the cosine of the angle between two
stars, which does not depend on the attitude.  For measured (distorted)
focal-plane points ``(a_i, b_i)`` (mm from the detector centre) the camera
model of ``docs/conventions.md`` gives the camera-frame direction

    dx = a - x0,  dy = b - y0,  rho^2 = dx^2 + dy^2,  D = 1 + k1 rho^2 + k2 rho^4,
    w = (-dx D, -dy D, f),  u = w / |w|,

(eqs. 3-4, identical to :meth:`startrack.camera.Camera.focal_to_vector`, which
the tests check) and ``g_ij = u_i . u_j``.  The catalog gives ``d_ij = v_i . v_j``
(eq. 5), and the residual ``d_ij - g_ij`` is linear in the parameter
correction to first order (eq. 10) with ``H = dg/d(x0, y0, f, ...)``.

Noise model
-----------
Centroid noise ``sigma_i`` (per axis) reaches the pair cosines through the
centroid Jacobian ``J = dg/d(a, b)``: ``C = J Sigma J^T``.  Pairs that share a
star are correlated, and with ``n`` stars the ``n(n-1)/2`` cosines carry only
``2n - 3`` independent numbers (the shape of the star field; the other three
centroid directions are a rotation, which changes no angle).  ``C`` is
therefore singular and its pseudo-inverse is the correct weight: with
``Jt = J Sigma^(1/2)`` and ``Jt^T Jt = V diag(s^2) V^T``, the whitened residual
is ``e = diag(1/s^2) V^T Jt^T (d - g)`` over the ``2n - 3`` non-zero ``s``, and
one frame contributes the information ``A = Hw^T Hw`` with ``Hw = de/dtheta``.

Parameters are handled in scaled internal units (mm for x0, y0, f;
``k1 r_ref^2`` and ``k2 r_ref^4`` in mm/mm with ``r_ref`` the half diagonal of
the detector) so that the normal matrices are well conditioned.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.camera import Camera
from startrack.errors import CalibrationError

from .matches import Matches

__all__ = [
    "ALL_PARAMETERS",
    "DEFAULT_PARAMETERS",
    "FrameGroup",
    "FrameStack",
    "Linearization",
    "ParameterSpace",
    "inter_star_cosines",
    "linearize",
    "prepare",
]

#: Every parameter the on-orbit calibrators can estimate, in state order.
ALL_PARAMETERS = ("x0_mm", "y0_mm", "f_mm", "k1_per_mm2", "k2_per_mm4")
#: What they estimate unless told otherwise: the seed paper's x0, y0, f.
DEFAULT_PARAMETERS = ("x0_mm", "y0_mm", "f_mm")
# Sub-batch size: frames * pairs * 2 stars-coordinates kept below this many floats.
_MAX_BLOCK_FLOATS = 3_000_000


@dataclass(frozen=True)
class ParameterSpace:
    """Which camera parameters are estimated, and their internal scaling.

    Parameters
    ----------
    camera : Camera
        Supplies the detector geometry and the values of the parameters that
        are held fixed.
    names : sequence of str
        Estimated parameters, a subset of :data:`ALL_PARAMETERS` (kept in that order).
    """

    camera: Camera
    names: tuple[str, ...] = DEFAULT_PARAMETERS
    index: NDArray[np.int64] = field(init=False, repr=False)
    scale: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        names = tuple(self.names)
        unknown = [n for n in names if n not in ALL_PARAMETERS]
        if unknown or not names:
            raise CalibrationError(
                f"unknown parameter(s) {unknown or names}; allowed: {', '.join(ALL_PARAMETERS)}"
            )
        names = tuple(n for n in ALL_PARAMETERS if n in names)
        cam = self.camera
        if cam.tilt_rad or cam.p1 or cam.p2:
            # Image rotation changes no angle; tilt and tangential terms do, and
            # the on-orbit model (eqs. 3-4) does not have them.
            warnings.warn(
                "on-orbit calibration ignores the camera's tilt and tangential distortion "
                "(p1, p2); they are kept at their given values",
                stacklevel=3,
            )
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "index", np.array([ALL_PARAMETERS.index(n) for n in names]))
        r_ref = 0.5 * np.hypot(self.camera.width_px, self.camera.height_px) * self.camera.pitch_mm
        full_scale = np.array([1.0, 1.0, 1.0, r_ref**-2, r_ref**-4])
        object.__setattr__(self, "scale", full_scale)

    @property
    def size(self) -> int:
        return len(self.names)

    def full_vector(self, camera: Camera | None = None) -> NDArray[np.float64]:
        """All five parameters of ``camera`` (default: the base camera), internal units."""
        cam = self.camera if camera is None else camera
        phys = np.array([cam.x0_mm, cam.y0_mm, cam.f_mm, cam.k1_per_mm2, cam.k2_per_mm4])
        return phys / self.scale

    def vector(self, camera: Camera | None = None) -> NDArray[np.float64]:
        """The estimated parameters of ``camera``, internal units."""
        return self.full_vector(camera)[self.index]

    def expand(self, theta: ArrayLike) -> NDArray[np.float64]:
        """Estimated parameters (..., p) -> all five (..., 5), fixed ones from the camera."""
        theta = np.asarray(theta, dtype=np.float64)
        full = np.broadcast_to(self.full_vector(), (*theta.shape[:-1], 5)).copy()
        full[..., self.index] = theta
        return full

    def to_physical(self, theta: ArrayLike) -> NDArray[np.float64]:
        """Internal units -> physical units (mm, mm^-2, mm^-4) of the estimated parameters."""
        return np.asarray(theta, dtype=np.float64) * self.scale[self.index]

    def covariance_to_physical(self, cov: ArrayLike) -> NDArray[np.float64]:
        s = self.scale[self.index]
        return np.asarray(cov, dtype=np.float64) * np.outer(s, s)

    def camera_from(self, theta: ArrayLike) -> Camera:
        """The base camera with the estimated parameters set to ``theta`` (internal units)."""
        phys = self.to_physical(theta)
        return self.camera.replace(**{n: float(v) for n, v in zip(self.names, phys, strict=True)})


@dataclass(frozen=True)
class FrameGroup:
    """All frames with the same number ``n`` of stars, as dense arrays."""

    n: int
    position: NDArray[np.int64]  # (F,) place of each frame in processing order
    a_mm: NDArray[np.float64]  # (F, n) measured focal-plane x, mm from the detector centre
    b_mm: NDArray[np.float64]  # (F, n)
    sigma_mm: NDArray[np.float64]  # (F, n) centroid noise per axis, mm
    d_obs: NDArray[np.float64]  # (F, m) observed cosines v_i . v_j (Matches.u_observed)
    rows: NDArray[np.int64]  # (F, n) row of each star in the source Matches

    @property
    def pairs(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        return np.triu_indices(self.n, 1)

    def take(self, sel: ArrayLike | slice) -> FrameGroup:
        if not isinstance(sel, slice):
            sel = np.asarray(sel)
        return FrameGroup(
            self.n,
            self.position[sel],
            self.a_mm[sel],
            self.b_mm[sel],
            self.sigma_mm[sel],
            self.d_obs[sel],
            self.rows[sel],
        )

    def drop_star(self, star: ArrayLike) -> FrameGroup:
        """One frame per entry with star ``star[k]`` of frame ``k`` removed (n -> n-1)."""
        star = np.asarray(star)
        nf = len(self.position)
        keep = np.ones((nf, self.n), bool)
        keep[np.arange(nf), star] = False
        idx = np.nonzero(keep)[1].reshape(nf, self.n - 1)
        rows_f = np.arange(nf)[:, None]
        iu, ju = self.pairs
        pair_of = np.full((self.n, self.n), -1)
        pair_of[iu, ju] = np.arange(iu.size)
        niu, nju = np.triu_indices(self.n - 1, 1)
        p = pair_of[idx[:, niu], idx[:, nju]]
        return FrameGroup(
            self.n - 1,
            self.position,
            self.a_mm[rows_f, idx],
            self.b_mm[rows_f, idx],
            self.sigma_mm[rows_f, idx],
            np.take_along_axis(self.d_obs, p, axis=1),
            self.rows[rows_f, idx],
        )

    def leave_one_out(self) -> FrameGroup:
        """Every frame repeated ``n`` times, each copy missing one star (n -> n-1)."""
        nf = len(self.position)
        rep = self.take(np.repeat(np.arange(nf), self.n))
        return rep.drop_star(np.tile(np.arange(self.n), nf))


@dataclass(frozen=True)
class FrameStack:
    """Matches regrouped by star count for vectorised linearisation.

    Frames with fewer than ``min_stars`` stars are left out (recorded in
    :attr:`skipped_frames`).  ``frame_ids[k]`` is the frame processed ``k``-th.
    """

    groups: tuple[FrameGroup, ...]
    frame_ids: NDArray[np.int64]
    skipped_frames: NDArray[np.int64]
    pitch_mm: float

    @property
    def n_frames(self) -> int:
        return int(self.frame_ids.size)

    @classmethod
    def build(cls, matches: Matches, camera: Camera, *, min_stars: int = 3) -> FrameStack:
        """Group ``matches`` by frame and star count; pixels are converted with ``camera``."""
        if min_stars < 3:
            raise CalibrationError(f"min_stars must be >= 3, got {min_stars}")
        ids, start, counts = np.unique(matches.frame, return_index=True, return_counts=True)
        ok = counts >= min_stars
        if not np.any(ok):
            raise CalibrationError(
                f"no frame has >= {min_stars} matched stars (most: {counts.max(initial=0)})"
            )
        a_all, b_all = camera.pixel_to_focal(matches.x_px, matches.y_px)
        s_all = matches.sigma_px * camera.pitch_mm
        kept_ids = ids[ok]
        positions = np.arange(kept_ids.size)
        groups = []
        for n in np.unique(counts[ok]):
            sel = np.nonzero(counts[ok] == n)[0]
            rows = start[ok][sel][:, None] + np.arange(n)[None, :]
            u = matches.u_observed[rows]  # (F, n, 3): apparent directions when known
            iu, ju = np.triu_indices(int(n), 1)
            d_obs = np.einsum("fmk,fmk->fm", u[:, iu], u[:, ju])
            groups.append(
                FrameGroup(
                    int(n), positions[sel], a_all[rows], b_all[rows], s_all[rows], d_obs, rows
                )
            )
        return cls(tuple(groups), kept_ids, ids[~ok], float(camera.pitch_mm))

    def select(self, lo: int, hi: int) -> list[FrameGroup]:
        """Groups restricted to processing positions ``lo <= k < hi``."""
        out = []
        for g in self.groups:
            i0, i1 = np.searchsorted(g.position, [lo, hi])
            if i1 > i0:
                out.append(g.take(slice(i0, i1)))
        return out


def prepare(
    matches: Matches | Any, initial: Camera, *, names: Sequence[str], min_stars: int
) -> tuple[Matches, ParameterSpace, FrameStack]:
    """What every estimator starts from: the matches, the parameter space and the frame stack.

    ``matches`` may be a :class:`Matches` or a table (:meth:`Matches.from_table`).
    """
    if not isinstance(matches, Matches):
        matches = Matches.from_table(matches)
    space = ParameterSpace(initial, tuple(names))
    stack = FrameStack.build(matches, initial, min_stars=min_stars)
    return matches, space, stack


@dataclass
class Linearization:
    """Per-frame normal-equation pieces at one linearisation point.

    ``A`` (F, p, p) information, ``b`` (F, p) whitened ``H^T W r``, ``c`` (F,)
    whitened ``r^T W r`` and ``dof`` (F,) rank of the frame's pair covariance
    (``2n - 3`` for correlated weighting, ``m`` for diagonal).  ``e`` and
    ``Hw`` (whitened residual and Jacobian) are kept when asked for.
    """

    position: NDArray[np.int64]
    A: NDArray[np.float64]
    b: NDArray[np.float64]
    c: NDArray[np.float64]
    dof: NDArray[np.int64]
    e: list[NDArray[np.float64]] | None = None
    Hw: list[NDArray[np.float64]] | None = None

    @classmethod
    def concatenate(cls, parts: Sequence[Linearization], n_total: int | None = None):
        """Join parts and sort by position."""
        pos = np.concatenate([p.position for p in parts])
        order = np.argsort(pos, kind="stable")

        def cat(name: str) -> NDArray:
            return np.concatenate([getattr(p, name) for p in parts])[order]

        return cls(pos[order], cat("A"), cat("b"), cat("c"), cat("dof"))


def _directions(a, b, full):
    """Unit vectors u (F,n,3), du/dtheta (F,n,3,5) and du/d(a,b) (F,n,3,2) (physical units)."""
    x0, y0, f, k1, k2 = (full[..., i][..., None] for i in range(5))
    dx, dy = a - x0, b - y0
    rho2 = dx * dx + dy * dy
    d = 1.0 + k1 * rho2 + k2 * rho2 * rho2
    dp = k1 + 2.0 * k2 * rho2
    f_b = np.broadcast_to(f, dx.shape)
    w = np.stack([-dx * d, -dy * d, f_b], axis=-1)
    nw = np.linalg.norm(w, axis=-1)
    u = w / nw[..., None]
    z = np.zeros_like(dx)
    # dw/dtheta, columns x0, y0, f, k1, k2 (the measured point is held fixed).
    dw_x0 = np.stack([d + 2 * dx * dx * dp, 2 * dx * dy * dp, z], -1)
    dw_y0 = np.stack([2 * dx * dy * dp, d + 2 * dy * dy * dp, z], -1)
    dw_f = np.stack([z, z, np.ones_like(dx)], -1)
    dw_k1 = np.stack([-dx * rho2, -dy * rho2, z], -1)
    dw_k2 = np.stack([-dx * rho2 * rho2, -dy * rho2 * rho2, z], -1)
    dw = np.stack([dw_x0, dw_y0, dw_f, dw_k1, dw_k2], -1)  # (F,n,3,5)
    # The measured point enters as (a - x0): its derivative is minus that of x0.
    dwc = -dw[..., :2]

    def proj(m):
        return (m - u[..., None] * np.einsum("...k,...kj->...j", u, m)[..., None, :]) / nw[
            ..., None, None
        ]

    return u, proj(dw), proj(dwc)


def inter_star_cosines(camera: Camera, x_px: ArrayLike, y_px: ArrayLike) -> NDArray[np.float64]:
    """Eq. (6): the matrix of cosines ``g_ij`` between measured centroids, (n, n)."""
    ps = ParameterSpace(camera)
    a, b = camera.pixel_to_focal(np.atleast_1d(x_px), np.atleast_1d(y_px))
    u, _, _ = _directions(a[None], b[None], (ps.full_vector() * ps.scale)[None])
    return u[0] @ u[0].T


def _dot_last(m: NDArray, u: NDArray) -> NDArray:
    """``out[f, i, j, p] = sum_k m[f, i, k, p] u[f, j, k]`` by batched matmul."""
    nf, n, _, p = m.shape
    prod = m.transpose(0, 1, 3, 2).reshape(nf, n * p, 3) @ u.transpose(0, 2, 1)
    return prod.reshape(nf, n, p, n).transpose(0, 1, 3, 2)


def _linearize_block(g: FrameGroup, full_phys, space, weighting, r_noise, keep_whitened):
    # Dense symmetric (n, n) layout of the pairs: entry (i, j) is pair {i, j};
    # the diagonal is inert (du_i is orthogonal to u_i, and D_ii = 1).
    n = g.n
    iu, ju = g.pairs
    nf = len(g.position)
    u, du, duc = _directions(g.a_mm, g.b_mm, full_phys)
    d = np.ones((nf, n, n))
    d[:, iu, ju] = g.d_obs
    d[:, ju, iu] = g.d_obs
    resid = d - u @ u.transpose(0, 2, 1)
    resid[:, np.arange(n), np.arange(n)] = 0.0
    du = du[..., space.index] * space.scale[space.index]
    # half[f, i, j, p] = du_i/dtheta . u_j ; H_ij = half_ij + half_ji
    half = _dot_last(du, u)
    h = half + half.transpose(0, 2, 1, 3)
    if weighting == "diagonal":
        w = 0.5 / r_noise**2  # every pair appears twice in the dense layout
        hf = h.reshape(nf, n * n, -1)
        rf = resid.reshape(nf, n * n)
        out = {
            "A": hf.transpose(0, 2, 1) @ hf * w,
            "b": np.einsum("fmp,fm->fp", hf, rf) * w,
            "c": np.einsum("fm,fm->f", rf, rf) * w,
            "dof": np.full(nf, n * (n - 1) // 2),
        }
        if keep_whitened:
            out["e"] = g.d_obs - (u[:, iu] * u[:, ju]).sum(-1)
            out["e"] = out["e"] / r_noise
            out["Hw"] = h[:, iu, ju] / r_noise
        return out
    # Centroid Jacobian, sigma-scaled: k[f, i, j, c] = d g_ij / d c_i * sigma_i.
    ducs = duc * g.sigma_mm[..., None, None]
    k = _dot_last(ducs, u)
    # M = Jt^T Jt in (star, coordinate) blocks: M_ii = sum_j k_ij k_ij^T,
    # M_ij = k_ij k_ji^T (one pair per star pair).
    kt = k.transpose(0, 2, 1, 3)
    mblk = (k[..., :, None] * kt[..., None, :]).transpose(0, 1, 3, 2, 4)
    diag = k.transpose(0, 1, 3, 2) @ k
    ar = np.arange(n)
    mblk[:, ar, :, ar, :] = diag.transpose(1, 0, 2, 3)
    mtm = mblk.reshape(nf, 2 * n, 2 * n)
    # The null space of Jt^T Jt is known: the three rotations of the star field
    # (they change no angle).  Its centroid directions come from du/d(a, b);
    # adding them back with a positive weight makes the matrix invertible and
    # leaves M^+ y unchanged for every y = Jt^T r (which is orthogonal to them).
    spin = np.cross(np.eye(3)[None, None, :, :], u[:, :, None, :])  # (F,n,omega,3)
    gram = ducs.transpose(0, 1, 3, 2) @ ducs
    rhs = ducs.transpose(0, 1, 3, 2) @ spin.transpose(0, 1, 3, 2)
    null = np.linalg.solve(gram, rhs).reshape(nf, 2 * n, 3)
    null, _ = np.linalg.qr(null)
    alpha = np.trace(mtm, axis1=1, axis2=2) / (2 * n)
    mreg = mtm + alpha[:, None, None] * (null @ null.transpose(0, 2, 1))
    # y = Jt^T r and Y = Jt^T H together, then M^+ [y, Y] by one solve.
    # M^+ y = Jt^+ r is the least (in sigma units) centroid displacement that
    # explains the pair residuals: the frame's whitened residual.
    rh = np.concatenate([resid[..., None], h], axis=-1)
    yy = (k.transpose(0, 1, 3, 2) @ rh).reshape(nf, 2 * n, -1)
    proj = np.linalg.solve(mreg, yy)
    e = proj[..., 0]
    hw = proj[..., 1:]
    gram_all = proj.transpose(0, 2, 1) @ proj  # [e, Hw]^T [e, Hw]
    out = {
        "A": gram_all[:, 1:, 1:],
        "b": gram_all[:, 1:, 0],
        "c": gram_all[:, 0, 0],
        "dof": np.full(nf, 2 * n - 3),
    }
    if keep_whitened:
        out["e"] = e
        out["Hw"] = hw
    return out


def linearize(
    groups: Sequence[FrameGroup],
    theta: ArrayLike,
    space: ParameterSpace,
    *,
    weighting: str = "correlated",
    r_noise: float | None = None,
    keep_whitened: bool = False,
) -> Linearization:
    """Residuals and Jacobians of every frame at ``theta``, reduced to normal equations.

    Parameters
    ----------
    groups : sequence of FrameGroup
        Frames to linearise.
    theta : array_like, shape (p,) or (n_frames_total, p)
        Estimated parameters (internal units); a 2-D array gives one
        linearisation point per frame, indexed by the frame's position.
    space : ParameterSpace
    weighting : {"correlated", "diagonal"}
        ``"correlated"``: pseudo-inverse of the pair covariance propagated from
        the centroid noise; ``"diagonal"``: ``R_noise = r_noise^2 I`` as in the
        paper's EKF (and unit weights for the LSE with ``r_noise=1``).
    keep_whitened : bool
        Also return the whitened residual and Jacobian of each group (for
        :func:`scipy.optimize.least_squares`).
    """
    if weighting not in ("correlated", "diagonal"):
        raise CalibrationError(f"weighting must be 'correlated' or 'diagonal', got {weighting!r}")
    if weighting == "diagonal" and (r_noise is None or not r_noise > 0):
        raise CalibrationError("diagonal weighting needs r_noise > 0")
    theta = np.asarray(theta, dtype=np.float64)
    parts, es, hws = [], [], []
    p = space.size
    for g in groups:
        step = max(1, _MAX_BLOCK_FLOATS // (4 * g.n * g.n * (space.size + 1)))
        for i0 in range(0, len(g.position), step):
            blk = g.take(slice(i0, i0 + step))
            th = theta if theta.ndim == 1 else theta[blk.position]
            full = space.expand(th) * space.scale
            full = full if full.ndim == 2 else full[None]
            out = _linearize_block(blk, full, space, weighting, r_noise, keep_whitened)
            parts.append(Linearization(blk.position, out["A"], out["b"], out["c"], out["dof"]))
            if keep_whitened:
                es.append(out["e"])
                hws.append(out["Hw"])
    if not parts:
        empty = np.zeros((0, p))
        return Linearization(
            np.zeros(0, np.int64), np.zeros((0, p, p)), empty, np.zeros(0), np.zeros(0, np.int64)
        )
    lin = Linearization.concatenate(parts)
    if keep_whitened:
        lin.e, lin.Hw = es, hws  # in group/block order, not sorted
    return lin
