"""Circle fits: algebraic (Kasa, Pratt) and geometric (orthogonal-distance) refinement.

The geometric fit minimises ``sum (|p_i - c| - R)^2`` with
:func:`scipy.optimize.least_squares`, started from the Pratt solution.  Its
centre has a standard deviation of about ``sigma * sqrt(2 / N)`` per axis for
``N`` points evenly spread round the circle with noise ``sigma`` per axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from startrack.errors import CalibrationError

__all__ = ["CircleFit", "fit_circle", "fit_circle_algebraic"]


@dataclass(frozen=True)
class CircleFit:
    """Result of a circle fit (pixel units).

    Attributes
    ----------
    xc_px, yc_px, radius_px : float
        Centre and radius.
    residuals_px : ndarray
        Signed radial residuals ``|p_i - c| - R`` of the points used.
    rms_px : float
        RMS of the residuals.
    covariance : ndarray, shape (3, 3)
        Covariance of ``(xc, yc, R)`` from the Jacobian and the residual variance.
    method : str
        ``"kasa"``, ``"pratt"`` or ``"geometric"``.
    """

    xc_px: float
    yc_px: float
    radius_px: float
    residuals_px: NDArray[np.float64]
    rms_px: float
    covariance: NDArray[np.float64]
    method: str

    @property
    def centre_sigma_px(self) -> tuple[float, float]:
        """1-sigma uncertainty of the centre, px."""
        d = np.sqrt(np.diag(self.covariance))
        return float(d[0]), float(d[1])


def _points(x: ArrayLike, y: ArrayLike) -> tuple[NDArray, NDArray]:
    xa = np.asarray(x, dtype=float).ravel()
    ya = np.asarray(y, dtype=float).ravel()
    if xa.shape != ya.shape:
        raise CalibrationError(f"circle fit: x and y differ in size ({xa.size} vs {ya.size})")
    ok = np.isfinite(xa) & np.isfinite(ya)
    if ok.sum() < 3:
        raise CalibrationError(f"circle fit needs >= 3 finite points, got {int(ok.sum())}")
    return xa[ok], ya[ok]


def fit_circle_algebraic(
    x: ArrayLike, y: ArrayLike, *, method: str = "pratt"
) -> tuple[float, float, float]:
    """Algebraic circle fit; returns ``(xc, yc, R)``.

    ``"kasa"`` solves ``x^2 + y^2 + D x + E y + F = 0`` by linear least squares
    (biased toward small circles for short arcs); ``"pratt"`` minimises the
    algebraic distance under the constraint ``B^2 + C^2 - 4AD = 1``
    (Pratt 1987), a generalised eigenproblem, nearly unbiased.
    """
    xa, ya = _points(x, y)
    # Centre the data for conditioning.
    mx, my = xa.mean(), ya.mean()
    u, v = xa - mx, ya - my
    z = u * u + v * v
    if method == "kasa":
        a = np.stack([u, v, np.ones_like(u)], -1)
        (d, e, f), *_ = np.linalg.lstsq(a, -z, rcond=None)
        xc, yc = -d / 2, -e / 2
        r = np.sqrt(max(xc * xc + yc * yc - f, 0.0))
        return float(xc + mx), float(yc + my), float(r)
    if method == "pratt":
        from scipy.linalg import eig

        m = np.stack([z, u, v, np.ones_like(u)], -1)
        mm = m.T @ m / len(u)
        b = np.zeros((4, 4))
        b[0, 3] = b[3, 0] = -2.0
        b[1, 1] = b[2, 2] = 1.0
        w, vecs = eig(mm, b)
        w = np.real(w)
        # The solution is the eigenvector of the smallest non-negative eigenvalue.
        candidates = [i for i in range(4) if np.isfinite(w[i]) and w[i] >= -1e-12]
        if not candidates:
            raise CalibrationError("Pratt circle fit failed (no admissible eigenvalue)")
        i = min(candidates, key=lambda k: w[k])
        aa, bb, cc, dd = np.real(vecs[:, i])
        if abs(aa) < 1e-300:
            raise CalibrationError("Pratt circle fit: points are collinear")
        xc, yc = -bb / (2 * aa), -cc / (2 * aa)
        r = np.sqrt(bb * bb + cc * cc - 4 * aa * dd) / (2 * abs(aa))
        return float(xc + mx), float(yc + my), float(r)
    raise CalibrationError(f"unknown algebraic circle fit {method!r}; allowed: kasa, pratt")


def fit_circle(x: ArrayLike, y: ArrayLike, *, method: str = "geometric") -> CircleFit:
    """Fit a circle; ``method`` is ``"kasa"``, ``"pratt"`` or ``"geometric"`` (default).

    The geometric fit starts from Pratt and refines the orthogonal distances
    with :func:`scipy.optimize.least_squares`.
    """
    xa, ya = _points(x, y)
    if method == "geometric":
        start = fit_circle_algebraic(xa, ya, method="pratt")

        def resid(p: NDArray) -> NDArray:
            return np.hypot(xa - p[0], ya - p[1]) - p[2]

        sol = least_squares(resid, np.asarray(start), method="lm", xtol=1e-14, ftol=1e-14)
        xc, yc, r = (float(v) for v in sol.x)
        jac = sol.jac
    else:
        xc, yc, r = fit_circle_algebraic(xa, ya, method=method)
        d = np.hypot(xa - xc, ya - yc)
        jac = np.stack([-(xa - xc) / d, -(ya - yc) / d, -np.ones_like(d)], -1)
    res = np.hypot(xa - xc, ya - yc) - r
    dof = max(len(xa) - 3, 1)
    s2 = float(res @ res) / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    return CircleFit(
        xc_px=xc,
        yc_px=yc,
        radius_px=r,
        residuals_px=res,
        rms_px=float(np.sqrt(np.mean(res * res))),
        covariance=cov,
        method=method,
    )
