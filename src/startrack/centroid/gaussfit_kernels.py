"""Compiled Levenberg-Marquardt fit of pixel-integrated Gaussian stars (numba).

:func:`fit_stamps` fits ``F E(v - y, s) E(u - x, s) + B`` to every stamp of
a frame in one compiled loop over the stars (the profile ``E`` and its
derivatives: :func:`startrack.pixel_gaussian.fill_fractions_and_derivatives`,
the exact integral).  Per star it accumulates the weighted normal equations
``A = J^T J``, ``g = J^T r`` and ``chi2 = r^T r`` pixel by pixel (the residual
vector and the Jacobian are never stored) and iterates

    (A + mu D^2) h = -g

-- Levenberg-Marquardt with More's (1978) scaling: ``D`` the running maximum
of the Jacobian's column norms, as MINPACK's ``lmder`` with ``mode=1``.  The
damping ``mu`` follows Madsen, Nielsen & Tingleff (2004, eq. 3.16, Nielsen's
update): a step of gain ratio ``rho > 0`` is taken and ``mu`` multiplied by
``max(1/3, 1 - (2 rho - 1)^3)``; a rejected step multiplies ``mu`` by ``nu``
and doubles ``nu``.  A plain damped LM instead of MINPACK's trust region
(which finds ``mu`` for a step radius by an inner iteration): a 5-parameter
fit from a good start (IWCoG) converges in a few steps either way, to the
same minimum within the stopping tolerances, and the damped form needs one
5x5 Cholesky solve per step.

The stopping tests are MINPACK's, with its meaning of ``ftol``, ``xtol``,
``gtol`` and the evaluation budget: converged when the actual and the
predicted relative reductions of ``chi2`` are both ``<= ftol``, when the
scaled step ``|D h| <= xtol |D p|``, or when the cosine between the residual
and every Jacobian column is ``<= gtol``; not converged when ``max_nfev``
evaluations are spent first.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from startrack.pixel_gaussian import fill_fractions_and_derivatives

__all__ = ["FIT_CONVERGED", "FIT_FAILED", "FIT_NOT_CONVERGED", "fit_stamps"]

#: Status codes of :func:`fit_stamps`.
FIT_FAILED = 0
FIT_CONVERGED = 1
FIT_NOT_CONVERGED = 2

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
_N_PAR = 5


@numba.njit(**_JIT)
def _normal_equations(data, inv, edges, p, prof, a, g):  # pragma: no cover - compiled
    """``chi2`` at ``p``, and ``A = J^T J``, ``g = J^T r`` into ``a``, ``g``.

    ``prof`` (6, S) is scratch for the x and y profiles and their derivatives.
    Pixels of zero weight are left out.
    """
    sig = abs(p[3]) + 1e-9
    sgn = 1.0 if p[3] > 0.0 else (-1.0 if p[3] < 0.0 else 0.0)
    ex, dex, dsx, ey, dey, dsy = prof[0], prof[1], prof[2], prof[3], prof[4], prof[5]
    fill_fractions_and_derivatives(edges, p[0], sig, ex, dex, dsx)
    fill_fractions_and_derivatives(edges, p[1], sig, ey, dey, dsy)
    a[:, :] = 0.0
    g[:] = 0.0
    chi2 = 0.0
    f, b = p[2], p[4]
    row = np.empty(_N_PAR)
    n_side = ex.size
    for i in range(n_side):
        for j in range(n_side):
            w = inv[i, j]
            if w == 0.0:
                continue
            r = (f * ey[i] * ex[j] + b - data[i, j]) * w
            row[0] = f * ey[i] * dex[j] * w
            row[1] = f * dey[i] * ex[j] * w
            row[2] = ey[i] * ex[j] * w
            row[3] = f * sgn * (dsy[i] * ex[j] + ey[i] * dsx[j]) * w
            row[4] = w
            chi2 += r * r
            for m in range(_N_PAR):
                g[m] += row[m] * r
                for q in range(m + 1):
                    a[m, q] += row[m] * row[q]
    for m in range(_N_PAR):
        for q in range(m):
            a[q, m] = a[m, q]
    return chi2


@numba.njit(**_JIT)
def _damped_step(a, g, d2, mu, h, chol):  # pragma: no cover - compiled
    """Solve ``(A + mu diag(d2)) h = -g`` by Cholesky; False if not positive definite."""
    n = g.size
    for i in range(n):
        for j in range(i + 1):
            s = a[i, j] + (mu * d2[i] if i == j else 0.0)
            for k in range(j):
                s -= chol[i, k] * chol[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                chol[i, i] = math.sqrt(s)
            else:
                chol[i, j] = s / chol[j, j]
    for i in range(n):  # L z = -g
        s = -g[i]
        for k in range(i):
            s -= chol[i, k] * h[k]
        h[i] = s / chol[i, i]
    for i in range(n - 1, -1, -1):  # L^T h = z
        s = h[i]
        for k in range(i + 1, n):
            s -= chol[k, i] * h[k]
        h[i] = s / chol[i, i]
    return True


@numba.njit(**_JIT)
def _fit_one(data, inv, edges, p, a, max_nfev, ftol, xtol, gtol):  # pragma: no cover
    """Fit one stamp from ``p`` (updated in place); ``a`` receives ``J^T J`` at the
    solution.  Returns (status, evaluations)."""
    n_side = edges.size - 1
    prof = np.empty((6, n_side))
    g = np.empty(_N_PAR)
    a_new = np.empty((_N_PAR, _N_PAR))
    g_new = np.empty(_N_PAR)
    d2 = np.zeros(_N_PAR)
    h = np.empty(_N_PAR)
    trial = np.empty(_N_PAR)
    chol = np.zeros((_N_PAR, _N_PAR))
    chi2 = _normal_equations(data, inv, edges, p, prof, a, g)
    nfev = 1
    if not math.isfinite(chi2):
        return FIT_FAILED, nfev
    mu, nu = 1e-3, 2.0
    while True:
        for m in range(_N_PAR):
            d2[m] = max(d2[m], a[m, m])
            if d2[m] == 0.0:
                d2[m] = 1.0  # MINPACK: a zero column gets unit scale
        # gtol: cosine between the residual and each Jacobian column.
        if chi2 == 0.0:
            return FIT_CONVERGED, nfev
        gnorm = 0.0
        for m in range(_N_PAR):
            if a[m, m] > 0.0:
                gnorm = max(gnorm, abs(g[m]) / math.sqrt(a[m, m] * chi2))
        if gnorm <= gtol:
            return FIT_CONVERGED, nfev
        if not _damped_step(a, g, d2, mu, h, chol):
            mu *= nu
            nu *= 2.0
            if not math.isfinite(mu):
                return FIT_FAILED, nfev
            continue
        pnorm, xnorm, jh2 = 0.0, 0.0, 0.0
        for m in range(_N_PAR):
            pnorm += d2[m] * h[m] * h[m]
            xnorm += d2[m] * p[m] * p[m]
            trial[m] = p[m] + h[m]
            for q in range(_N_PAR):
                jh2 += h[m] * a[m, q] * h[q]
        chi2_new = _normal_equations(data, inv, edges, trial, prof, a_new, g_new)
        nfev += 1
        # Relative reductions of chi2, actual and predicted (MINPACK's actred, prered).
        actred = 1.0 - chi2_new / chi2 if math.isfinite(chi2_new) else -1.0
        prered = (jh2 + 2.0 * mu * pnorm) / chi2
        ratio = actred / prered if prered > 0.0 else 0.0
        if ratio > 0.0:
            p[:] = trial
            a[:, :] = a_new
            g[:] = g_new
            chi2 = chi2_new
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
            nu = 2.0
        else:
            mu *= nu
            nu *= 2.0
        if abs(actred) <= ftol and prered <= ftol and 0.5 * ratio <= 1.0:
            return FIT_CONVERGED, nfev
        if math.sqrt(pnorm) <= xtol * math.sqrt(xnorm):
            return FIT_CONVERGED, nfev
        if nfev >= max_nfev:
            return FIT_NOT_CONVERGED, nfev


@numba.njit(**_JIT)
def fit_stamps(data, inv, edges, p0, usable, max_nfev, ftol, xtol, gtol):  # pragma: no cover
    """Levenberg-Marquardt fits of ``F E(v - y) E(u - x) + B`` to every usable stamp.

    Parameters
    ----------
    data, inv : ndarray, shape (N, S, S)
        Stamp pixels (background-subtracted, ADU) and their weights
        ``1 / sigma`` (0 leaves a pixel out).
    edges : ndarray, shape (S + 1,)
        Pixel edges of the stamp offsets (:func:`~startrack.pixel_gaussian.pixel_edges`).
    p0 : ndarray, shape (N, 5)
        Starting ``(x_px, y_px, flux_adu, sigma_px, background_adu)``.
    usable : ndarray of bool, shape (N,)
        Stamps to fit (the others keep status ``FIT_FAILED``).
    max_nfev : int
        Model evaluations allowed per star.
    ftol, xtol, gtol : float
        MINPACK's stopping tolerances (see the module docstring).

    Returns
    -------
    params : ndarray, shape (N, 5)
        The fitted parameters (NaN where the fit failed; the width may be negative:
        the model uses ``|s|``).
    fisher : ndarray, shape (N, 5, 5)
        ``J^T J`` of the weighted residuals at the solution (NaN where failed).
    status : ndarray of int64, shape (N,)
        ``FIT_CONVERGED``, ``FIT_NOT_CONVERGED`` or ``FIT_FAILED``.
    nfev : ndarray of int64, shape (N,)
        Model evaluations spent.
    """
    n = p0.shape[0]
    params = np.full((n, _N_PAR), np.nan)
    fisher = np.full((n, _N_PAR, _N_PAR), np.nan)
    status = np.zeros(n, dtype=np.int64)
    nfev = np.zeros(n, dtype=np.int64)
    p = np.empty(_N_PAR)
    a = np.empty((_N_PAR, _N_PAR))
    for k in range(n):
        if not usable[k]:
            continue
        p[:] = p0[k]
        status[k], nfev[k] = _fit_one(data[k], inv[k], edges, p, a, max_nfev, ftol, xtol, gtol)
        if status[k] != FIT_FAILED:
            params[k] = p
            fisher[k] = a
    return params, fisher, status, nfev
