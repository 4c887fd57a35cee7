"""The coefficient camera model ``"polynomial"``: the seed paper's eq. (2).

Two polynomial surfaces of total degree N map a measured focal-plane point
straight to a direction: ``t_x = sum_k kx[k] u^i v^j``, ``t_y = sum_k ky[k] u^i v^j``
with ``(u, v) = (x_mm, y_mm) / scale_mm`` (focal-plane mm from the detector
centre, scaled for conditioning) and ``(i, j)`` the exponents of
:func:`polynomial_terms`.  On the ``"direction"`` surface (eq. 2 as written)
``t`` are the direction cosines ``s_x, s_y`` and ``s_z = sqrt(1 - s_x^2 - s_y^2)``;
on the ``"tangent"`` surface ``t = (s_x/s_z, s_y/s_z)``, so a pinhole is
exactly linear and only distortion and tilt need the higher terms.

The inverse (direction -> pixel) solves the two surfaces for ``(u, v)`` by a
damped 2-D Newton iteration, point by point (see :meth:`PolynomialCamera.vector_to_focal`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.polynomial import polynomial as npoly
from numpy.typing import ArrayLike, NDArray

from startrack.camera.model import DetectorGeometry, as_vectors, as_xy, check_int
from startrack.camera.toml import format_toml
from startrack.checks import check_finite
from startrack.errors import CameraError

__all__ = ["SURFACES", "PolynomialCamera", "polynomial_terms"]

#: What the two polynomials predict: direction cosines (eq. 2) or tangent-plane coordinates.
SURFACES = ("direction", "tangent")

# Newton inverse: a point has converged when its Newton step, the residual
# mapped back to the detector, is below this (px): far below the 1e-6 px
# round-trip contract and well above the rounding floor (~1e-11 px).
_NEWTON_TOL_PX = 1e-9
_NEWTON_MAX_ITER = 60
# Step halvings tried when a full Newton step does not reduce the residual.
_MAX_HALVINGS = 12
# Iterates further than this many half-detector widths from the centre have
# diverged (the polynomial is meaningless so far outside the field it was fitted on).
_MAX_RADIUS_SCALE = 50.0


def polynomial_terms(order: int) -> list[tuple[int, int]]:
    """Exponents ``(i, j)`` of the monomials ``x^i y^j`` of total degree <= order.

    Sorted from high to low degree as the paper writes them:
    order 2 gives x^2, xy, y^2, x, y, 1.
    """
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise CameraError(f"polynomial order must be an integer >= 1, got {order!r}")
    terms = []
    for degree in range(int(order), -1, -1):
        for j in range(degree + 1):
            terms.append((degree - j, j))
    return terms


def _design(u: NDArray, v: NDArray, order: int) -> NDArray[np.float64]:
    """Monomials ``u^i v^j`` in :func:`polynomial_terms` order, shape (..., n_terms)."""
    vander = npoly.polyvander2d(u, v, [order, order])  # column i * (order + 1) + j
    cols = [i * (order + 1) + j for i, j in polynomial_terms(order)]
    return vander[..., cols]


def _matrix(coef: Sequence[float], order: int) -> NDArray[np.float64]:
    """Coefficients as the ``c[i, j]`` matrix of :func:`numpy.polynomial.polynomial.polyval2d`."""
    c = np.zeros((order + 1, order + 1))
    for (i, j), value in zip(polynomial_terms(order), coef, strict=True):
        c[i, j] = value
    return c


@dataclass(frozen=True, kw_only=True)
class PolynomialCamera(DetectorGeometry):
    """The coefficient ("to-be-determined coefficients") model of eq. (2).

    Parameters
    ----------
    width_px, height_px : int
        Detector size, px.
    pitch_mm : float
        Pixel pitch, mm.
    order : int
        Total polynomial degree N; ``(N + 1)(N + 2)/2`` coefficients per axis
        (N = 2: the paper's 12 coefficients).
    kx, ky : tuple of float
        Coefficients in the order of :func:`polynomial_terms`.
    scale_mm : float
        Normalisation length of the polynomial variable, mm (the fit uses half
        the detector width).
    surface : {"direction", "tangent"}
        What the polynomials predict: ``s_x, s_y`` (eq. 2) or ``s_x/s_z, s_y/s_z``.

    Notes
    -----
    The camera frame is the frame the coefficients were fitted in (for the
    ground coefficient method, the turntable's).  There is no focal length
    parameter: :attr:`f_mm` is the equivalent focal length at the optical axis,
    derived from the coefficients, and cannot be changed with :meth:`replace`.
    """

    width_px: int
    height_px: int
    pitch_mm: float
    order: int
    kx: tuple[float, ...]
    ky: tuple[float, ...]
    scale_mm: float = 1.0
    surface: str = "direction"
    model: ClassVar[str] = "polynomial"
    required: ClassVar[tuple[str, ...]] = (
        "width_px",
        "height_px",
        "pitch_mm",
        "order",
        "kx",
        "ky",
    )
    _cx: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _cy: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _stack: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _axis_uv: tuple[float, float] = field(init=False, repr=False, compare=False)
    _f_mm: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            object.__setattr__(self, name, check_int(name, getattr(self, name)))
        for name in ("pitch_mm", "scale_mm"):
            value = check_finite(
                name, getattr(self, name), low=0.0, strict=True, error=CameraError
            )
            object.__setattr__(self, name, value)
        object.__setattr__(self, "order", check_int("order", self.order))
        if self.surface not in SURFACES:
            raise CameraError(
                f"surface must be one of {', '.join(SURFACES)}, got {self.surface!r}"
            )
        n = len(polynomial_terms(self.order))
        for name in ("kx", "ky"):
            values = getattr(self, name)
            if isinstance(values, (str, bytes)) or not hasattr(values, "__len__"):
                raise CameraError(f"{name} must be a list of {n} numbers, got {values!r}")
            if len(values) != n:
                raise CameraError(
                    f"order {self.order} needs {n} coefficients per axis, "
                    f"got {len(self.kx)} and {len(self.ky)}"
                )
            coef = tuple(
                check_finite(f"{name}[{k}]", v, error=CameraError) for k, v in enumerate(values)
            )
            object.__setattr__(self, name, coef)
        cx, cy = _matrix(self.kx, self.order), _matrix(self.ky, self.order)
        object.__setattr__(self, "_cx", cx)
        object.__setattr__(self, "_cy", cy)
        # t_x, t_y and their four derivatives as columns against the
        # polyvander2d monomials: one matrix product evaluates all six.
        size = (self.order + 1, self.order + 1)
        cols = [cx, cy]
        for c in (cx, cy):
            for axis in (0, 1):
                d = np.zeros(size)
                der = npoly.polyder(c, axis=axis)
                d[: der.shape[0], : der.shape[1]] = der
                cols.append(d)
        object.__setattr__(self, "_stack", np.stack([c.ravel() for c in cols], axis=1))
        self._find_axis()

    def _find_axis(self) -> None:
        """Locate the optical axis (the point that sees (0, 0, 1)) and the focal length there."""
        c = np.array([self._cx[0, 0], self._cy[0, 0]])
        lin = np.array([[self._cx[1, 0], self._cx[0, 1]], [self._cy[1, 0], self._cy[0, 1]]])
        start = -np.linalg.solve(lin, c) if abs(np.linalg.det(lin)) > 0 else np.zeros(2)
        u, v = self._solve(np.zeros(1), np.zeros(1), start[:1], start[1:])
        j11, j12, j21, j22 = self._jacobian(u, v)
        det = float((j11 * j22 - j12 * j21)[0]) / self.scale_mm**2
        if not (np.isfinite(u[0]) and np.isfinite(v[0]) and det != 0 and math.isfinite(det)):
            raise CameraError(
                "polynomial camera: no point of the focal plane sees the optical axis "
                "(coefficients singular or not a camera)"
            )
        object.__setattr__(self, "_axis_uv", (float(u[0]), float(v[0])))
        object.__setattr__(self, "_f_mm", 1.0 / math.sqrt(abs(det)))

    # ------------------------------------------------------------------ derived
    @property
    def n_coefficients(self) -> int:
        """Number of coefficients of both surfaces together."""
        return 2 * len(self.kx)

    @property
    def f_mm(self) -> float:
        """Equivalent focal length at the optical axis, mm: ``1 / sqrt(|det J|)``.

        ``J`` is the Jacobian of the surface ``(t_x, t_y)`` with respect to the
        focal-plane mm at the optical axis; a pinhole of focal length f has
        ``|det J| = 1 / f^2`` on either surface.
        """
        return self._f_mm

    @property
    def principal_point_px(self) -> tuple[float, float]:
        """Pixel where the optical axis ``(0, 0, 1)`` images."""
        u, v = self._axis_uv
        x, y = self.focal_to_pixel(u * self.scale_mm, v * self.scale_mm)
        return (float(x), float(y))

    # ------------------------------------------------------------------ the surfaces
    def _evaluate(self, u: NDArray, v: NDArray, n: int) -> NDArray[np.float64]:
        """The first ``n`` of ``t_x, t_y, dt_x/du, dt_x/dv, dt_y/du, dt_y/dv``, shape (n, ...)."""
        u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
        vander = npoly.polyvander2d(u.ravel(), v.ravel(), [self.order, self.order])
        return (vander @ self._stack[:, :n]).T.reshape((n, *u.shape))

    def _surface(self, u: NDArray, v: NDArray) -> tuple[NDArray, NDArray]:
        tx, ty = self._evaluate(u, v, 2)
        return tx, ty

    def _jacobian(self, u: NDArray, v: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """``d(t_x, t_y) / d(u, v)`` (per scaled unit)."""
        _, _, j11, j12, j21, j22 = self._evaluate(u, v, 6)
        return j11, j12, j21, j22

    def _solve(
        self, tx: NDArray, ty: NDArray, u0: NDArray, v0: NDArray
    ) -> tuple[NDArray, NDArray]:
        """Solve the surfaces for ``(u, v)`` point by point; NaN where that fails.

        Damped Newton: a step that does not reduce the residual is halved (up
        to 12 times).  Each point stops when its own Newton step is below
        1e-9 px; points that do not get there in 60 iterations, run off
        beyond 50 half-widths, or meet a singular Jacobian give NaN.
        """
        u = np.array(u0, dtype=np.float64, copy=True)
        v = np.array(v0, dtype=np.float64, copy=True)
        tol_u = _NEWTON_TOL_PX * self.pitch_mm / self.scale_mm
        limit = _MAX_RADIUS_SCALE * 0.5 * self.width_px * self.pitch_mm / self.scale_mm
        active = np.isfinite(u) & np.isfinite(v) & np.isfinite(tx) & np.isfinite(ty)
        converged = np.zeros(u.shape, dtype=bool)
        with np.errstate(all="ignore"):
            for _ in range(_NEWTON_MAX_ITER):
                idx = np.flatnonzero(active & ~converged)
                if idx.size == 0:
                    break
                ua, va, txa, tya = u.flat[idx], v.flat[idx], tx.flat[idx], ty.flat[idx]
                fx, fy, j11, j12, j21, j22 = self._evaluate(ua, va, 6)
                rx, ry = fx - txa, fy - tya
                det = j11 * j22 - j12 * j21
                du = (j22 * rx - j12 * ry) / det
                dv = (-j21 * rx + j11 * ry) / det
                ok = np.isfinite(du) & np.isfinite(dv) & (det != 0)
                done = ok & (np.hypot(du, dv) < tol_u)
                # Backtracking: halve the step until the residual decreases.
                r0 = np.hypot(rx, ry)
                lam = np.ones_like(du)
                nu, nv = ua - du, va - dv
                for _ in range(_MAX_HALVINGS):
                    gx, gy = self._surface(nu, nv)
                    worse = ok & ~done & ~(np.hypot(gx - txa, gy - tya) < r0)
                    if not worse.any():
                        break
                    lam = np.where(worse, 0.5 * lam, lam)
                    nu = np.where(worse, ua - lam * du, nu)
                    nv = np.where(worse, va - lam * dv, nv)
                nu = np.where(ok, nu, np.nan)
                nv = np.where(ok, nv, np.nan)
                u.flat[idx], v.flat[idx] = nu, nv
                converged.flat[idx] = done
                gone = ~ok | ~(np.hypot(nu, nv) < limit)
                active.flat[idx] = ~(gone & ~done)
        bad = ~converged
        return np.where(bad, np.nan, u), np.where(bad, np.nan, v)

    # ------------------------------------------------------------------ projections
    def focal_to_vector(self, x_mm: ArrayLike, y_mm: ArrayLike) -> NDArray[np.float64]:
        """Measured focal-plane mm -> unit vectors (eq. 2); NaN where ``|s_xy| > 1``."""
        x, y = as_xy(x_mm, y_mm)
        tx, ty = self._surface(x / self.scale_mm, y / self.scale_mm)
        with np.errstate(invalid="ignore"):
            if self.surface == "direction":
                sz = np.sqrt(1.0 - tx * tx - ty * ty)
                return np.stack([tx, ty, sz], axis=-1)
            v = np.stack([tx, ty, np.ones_like(tx)], axis=-1)
            return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def pixel_to_vector(self, x_px: ArrayLike, y_px: ArrayLike) -> NDArray[np.float64]:
        """Measured pixel coordinates -> unit vectors in the camera frame, shape (..., 3)."""
        return self.focal_to_vector(*self.pixel_to_focal(x_px, y_px))

    def vector_to_focal(self, s: ArrayLike) -> tuple[NDArray, NDArray]:
        """Camera-frame vectors (any norm) -> measured focal-plane mm.

        Inverts the two surfaces by damped Newton iteration from the linear
        model at the optical axis, each point on its own: it stops when its
        step is below 1e-9 px and is NaN where it does not converge, where the
        Jacobian at the root has the opposite sign to the one at the optical
        axis (a fold of the polynomial, not an image point), and for
        directions with ``s_z <= 0``.
        """
        v = as_vectors(s)
        with np.errstate(invalid="ignore", divide="ignore"):
            v = v / np.linalg.norm(v, axis=-1, keepdims=True)
            front = v[..., 2] > 0
            if self.surface == "direction":
                tx, ty = v[..., 0], v[..., 1]
            else:
                tx, ty = v[..., 0] / v[..., 2], v[..., 1] / v[..., 2]
        tx = np.where(front, tx, np.nan)
        ty = np.where(front, ty, np.nan)
        ua, va = self._axis_uv
        j11, j12, j21, j22 = (float(j[0]) for j in self._jacobian(np.array([ua]), np.array([va])))
        det0 = j11 * j22 - j12 * j21
        # Start from the linear model at the optical axis (where t = 0).
        u0 = ua + (j22 * tx - j12 * ty) / det0
        v0 = va + (-j21 * tx + j11 * ty) / det0
        u, w = self._solve(tx, ty, u0, v0)
        k11, k12, k21, k22 = self._jacobian(u, w)
        with np.errstate(invalid="ignore"):
            fold = ~((k11 * k22 - k12 * k21) * det0 > 0)
        u = np.where(fold, np.nan, u)
        w = np.where(fold, np.nan, w)
        return u * self.scale_mm, w * self.scale_mm

    def vector_to_pixel(self, s: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Camera-frame vectors -> ``(x_px, y_px, in_frame)``; NaN where not imaged."""
        x, y = self.focal_to_pixel(*self.vector_to_focal(s))
        return x, y, self.in_frame(x, y)

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(
        cls,
        x_px: ArrayLike,
        y_px: ArrayLike,
        vectors: ArrayLike,
        *,
        order: int,
        width_px: int,
        height_px: int,
        pitch_mm: float,
        surface: str = "direction",
        weights: ArrayLike | None = None,
    ) -> PolynomialCamera:
        """Fit the coefficients by linear least squares from measured points and true vectors.

        Parameters
        ----------
        x_px, y_px : array_like
            Measured image points, px.
        vectors : array_like, shape (N, 3)
            True unit directions in the camera frame.
        order : int
            Total polynomial degree.
        width_px, height_px, pitch_mm
            Detector geometry (px, px, mm).
        surface : {"direction", "tangent"}
            Fit the direction cosines (eq. 2) or the tangent-plane coordinates.
        weights : array_like, optional
            Per-point weights (1/sigma).
        """
        if surface not in SURFACES:
            raise CameraError(f"surface must be one of {', '.join(SURFACES)}, got {surface!r}")
        x, y = as_xy(x_px, y_px)
        v = as_vectors(vectors).reshape(-1, 3)
        n_terms = len(polynomial_terms(order))
        if x.size < n_terms:
            raise CameraError(f"order {order} needs at least {n_terms} points, got {x.size}")
        if v.shape[0] != x.size:
            raise CameraError(f"{x.size} points but {v.shape[0]} vectors")
        scale = 0.5 * width_px * pitch_mm
        cx, cy = (width_px - 1) / 2.0, (height_px - 1) / 2.0
        u = (x.ravel() - cx) * pitch_mm / scale
        w = (y.ravel() - cy) * pitch_mm / scale
        a = _design(u, w, order)
        if surface == "direction":
            b = v[:, :2] / np.linalg.norm(v, axis=1, keepdims=True)
        else:
            if np.any(v[:, 2] <= 0):
                raise CameraError("the tangent surface needs vectors with s_z > 0")
            b = v[:, :2] / v[:, 2:3]
        if weights is not None:
            wt = np.asarray(weights, dtype=float).ravel()
            a = a * wt[:, None]
            b = b * wt[:, None]
        # Column scaling keeps high orders well conditioned.
        norms = np.linalg.norm(a, axis=0)
        norms[norms == 0] = 1.0
        coef, *_ = np.linalg.lstsq(a / norms, b, rcond=None)
        coef = coef / norms[:, None]
        return cls(
            width_px=width_px,
            height_px=height_px,
            pitch_mm=pitch_mm,
            order=order,
            kx=tuple(coef[:, 0]),
            ky=tuple(coef[:, 1]),
            scale_mm=scale,
            surface=surface,
        )

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict[str, Any]:
        """Parameters as a JSON-ready dict, ``model = "polynomial"`` first."""
        return {
            "model": self.model,
            "surface": self.surface,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "pitch_mm": self.pitch_mm,
            "order": self.order,
            "scale_mm": self.scale_mm,
            "kx": list(self.kx),
            "ky": list(self.ky),
        }

    @classmethod
    def check_value(cls, key: str, value: Any, source: str = "camera") -> None:
        """A file value of the right type: numbers, ``kx``/``ky`` lists, ``surface`` a string."""
        if key in ("kx", "ky"):
            ok = isinstance(value, (list, tuple)) and all(
                isinstance(c, (int, float)) and not isinstance(c, bool) for c in value
            )
            if not ok:
                raise CameraError(f"{source}: {key} must be a list of numbers, got {value!r}")
        elif key == "surface":
            if not isinstance(value, str):
                raise CameraError(f"{source}: surface must be a string, got {value!r}")
        else:
            super().check_value(key, value, source)

    def to_toml_string(self) -> str:
        """TOML text with ``model = "polynomial"``, the surface, geometry and coefficients."""
        params = self.toml_keys()
        del params["model"]
        return format_toml(
            self.model,
            params,
            comments=[
                "startrack eq. (2) coefficient model: t_x = sum kx[k] u^i v^j, "
                "u = x_mm / scale_mm (see docs/conventions.md)",
                f"terms (i, j) in order: {polynomial_terms(self.order)}",
            ],
        )
