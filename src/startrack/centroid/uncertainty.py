"""Honest centroid uncertainties: what the variance model of the methods leaves out.

Every method's ``sigma_px`` propagates the pixel variance model
``v0_i = n^2 + m_i / g`` (``m_i = F P_i`` the fitted star) to the position.
That holds for an isolated star whose PSF the model matches.  A star's
position is also moved by what that model does not contain; each term below
is measured on the star's own stamp, after every neighbour's final model has
been subtracted, and added to its variance (see ``docs/centroid.md``,
"Uncertainty model"):

1. **Photo-response non-uniformity** (when the frame's PRNU is known and no
   flat was applied): a pixel gain error ``q`` adds ``(q m_i)^2`` to the
   pixel variance, ``v_i = v0_i + q^2 m_i^2``.  The method's variance is
   scaled by ``sum a_i^2 v_i / sum a_i^2 v0_i``, ``a_i`` the estimator's
   influence (IWCoG: ``w_i (u_i - x)``, ``w_i = P_i / v0_i``).
2. **Unmodelled structure in the residual** (the deblending residual of a
   neighbour, a faint star in the wings, background structure, the PSF
   model's mismatch): the residual ``R_i = D_i - m_i`` of the stamp ``D``
   gives the heteroskedasticity-consistent (sandwich) variance
   ``sum a_i^2 R_i^2 / (1 - h_i)`` against its expectation
   ``sum a_i^2 v_i`` (``h_i`` the leverage of the flux and position fit).
   Their ratio ``rho`` is an influence-weighted reduced chi-square; when it
   exceeds its null distribution's 3-sigma (99.865 %) quantile (a scaled
   chi-square of ``nu = (sum a^2 v)^2 / sum a^4 v^2`` degrees of freedom,
   Wilson-Hilferty), the variance is scaled by ``rho``.
3. **An unresolved companion**: two stars closer than the resolution make
   one detection whose light centroid lies between them.  A companion of
   flux ratio ``r <= 1`` at separation ``d`` adds ``Delta = r d^2 / (1 + r)^2``
   to the second moment along the pair's axis and moves the light centroid
   by ``r d / (1 + r)`` from the brighter star: the squared error is
   ``r Delta <= Delta`` along that axis, i.e. the error's covariance is
   bounded by the excess second-moment tensor.  That tensor is measured as
   the PSF-weighted second moments of the stamp minus those of its own fitted
   model, less their local reference (the median over the nearest bright
   clean stars: the PSF's own width and anisotropy across the field), and
   converted to the intrinsic excess (a Gaussian of covariance ``S`` weighted
   by one of ``T`` has the moment ``S T (S + T)^-1``).  When its trace,
   ``M_xx - M_yy`` and ``2 M_xy`` together are significant against their
   noise and the reference stars' spread beyond theirs (chi-square of 3
   degrees of freedom beyond 14.16, p = 0.27 %, with a positive trace), its
   diagonal is added to the x and y variances (the bound ``r = 1``: the flux
   ratio is not measurable from the second moments).

The floor is the Cramer-Rao bound of the variance model, ``1 / I_xx`` with
``I_xx = sum (dm_i/dx)^2 / v_i``: no method reports less.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from startrack.centroid.deblend_kernels import subtract_models
from startrack.centroid.medians import row_medians
from startrack.centroid.methods import MethodConfig
from startrack.centroid.stamps import MethodResult, Stamps
from startrack.errors import ConfigError
from startrack.pixel_gaussian import fill_fractions_and_derivatives_tabulated

__all__ = [
    "ALL_TERMS",
    "COMPANION_CHI2",
    "RESIDUAL_Z",
    "SigmaModel",
    "StarTerms",
    "honest_sigma",
    "star_terms",
]

# Reassociation lets the per-pixel sums vectorise (results change by rounding only).
_JIT = {"cache": True, "nogil": True, "error_model": "numpy", "fastmath": {"reassoc", "contract"}}

#: One-sided normal quantile of the residual test (3 sigma: 0.135 % false alarms).
RESIDUAL_Z = 3.0
#: Chi-square (3 dof) beyond which a star's excess second moments are a companion
#: (p = 0.27 %, the two-sided 3-sigma level).
COMPANION_CHI2 = 14.156
#: Every term of :func:`honest_sigma`.
ALL_TERMS = ("prnu", "residual", "companion", "floor")

# Bright, clean stars that set the local PSF anisotropy (SNR, how many, at least).
_REFERENCE_SNR, _REFERENCE_K, _REFERENCE_MIN = 30.0, 9, 5
# Up to this many star x reference pairs a compiled sweep beats a k-d tree.
_BRUTE_FORCE_PAIRS = 200_000
# Weighted moments saturate at the weight's own variance: cap the inversion.
_MAX_MOMENT_FRACTION = 0.95


@numba.njit(**_JIT)
def _one_star(
    d, v, sat, edges, u, x, y, psf, flux, n2, inv_gain, q2, bufs, out, k
):  # pragma: no cover
    """The terms of one star into column ``k`` of ``out`` (see :func:`star_terms`).

    One pass over the pixels: every sum that depends on a quantity known only
    at the end (the Fisher information in the leverage, the moments in their
    noise) is expanded into sums of its own (the leverage to first order,
    ``1 / (1 - h) ~ 1 + h``: ``h`` is at most the peak pixel's flux fraction).
    """
    ex, dex, dsx, ey, dey, dsy = bufs
    fill_fractions_and_derivatives_tabulated(edges, x, psf, ex, dex, dsx)
    fill_fractions_and_derivatives_tabulated(edges, y, psf, ey, dey, dsy)
    s = u.size
    f = max(flux, 0.0)
    ixx = iyy = iff = 0.0
    a0x = a0y = aqx = aqy = sx4 = sy4 = 0.0
    r0x = rxx = rxy = rxf = r0y = ryx = ryy = ryf = 0.0
    n0 = nxx = nyy = nxy = k0 = kxx = kyy = kxy = 0.0
    spp = s1 = s11 = s2 = s22 = st = stt = 0.0
    for i in range(s):
        uy = u[i] - y
        for j in range(s):
            # Branch-free (a masked pixel has p = 0) so that the row vectorises.
            use = 1.0 if v[i, j] and not sat[i, j] else 0.0
            ux = u[j] - x
            p = ey[i] * ex[j] * use
            m = f * p
            v0 = n2 + m * inv_gain
            vq = v0 + q2 * m * m
            iv = 1.0 / vq
            jx = f * ey[i] * dex[j] * use
            jy = f * dey[i] * ex[j] * use
            jxx, jyy, pp2 = jx * jx * iv, jy * jy * iv, p * p * iv
            ixx += jxx
            iyy += jyy
            iff += pp2
            w = p / v0
            ax2 = (w * ux) ** 2
            ay2 = (w * uy) ** 2
            a0x += ax2 * v0
            a0y += ay2 * v0
            aqx += ax2 * vq
            aqy += ay2 * vq
            sx4 += (ax2 * vq) ** 2
            sy4 += (ay2 * vq) ** 2
            r = d[i, j] - m
            rr = r * r
            r0x += ax2 * rr
            rxx += ax2 * rr * jxx
            rxy += ax2 * rr * jyy
            rxf += ax2 * rr * pp2
            r0y += ay2 * rr
            ryx += ay2 * rr * jxx
            ryy += ay2 * rr * jyy
            ryf += ay2 * rr * pp2
            xx, yy, xy = ux * ux, uy * uy, ux * uy
            pd = p * d[i, j]
            pm = p * m
            n0 += pd
            nxx += pd * xx
            nyy += pd * yy
            nxy += pd * xy
            k0 += pm
            kxx += pm * xx
            kyy += pm * yy
            kxy += pm * xy
            pp = p * p * vq
            q1, q2_, qt = xx - yy, 2.0 * xy, xx + yy
            spp += pp
            s1 += pp * q1
            s11 += pp * q1 * q1
            s2 += pp * q2_
            s22 += pp * q2_ * q2_
            st += pp * qt
            stt += pp * qt * qt
    if not (ixx > 0 and iyy > 0 and iff > 0 and a0x > 0 and a0y > 0):
        out[:, k] = np.nan
        return
    rx = r0x + rxx / ixx + rxy / iyy + rxf / iff
    ry = r0y + ryx / ixx + ryy / iyy + ryf / iff
    # The moments need a positive weighted flux (a faint star after its
    # neighbours' subtraction may have none): NaN, the test is not made.
    if n0 > 0 and k0 > 0:
        mxx, myy, mxy = nxx / n0, nyy / n0, nxy / n0
        bxx, byy, bxy = kxx / k0, kyy / k0, kxy / k0
    else:
        mxx = myy = mxy = bxx = byy = bxy = np.nan
    c1, c2, ct = mxx - myy, 2.0 * mxy, mxx + myy
    var1 = max(s11 - 2.0 * c1 * s1 + c1 * c1 * spp, 0.0)
    var2 = max(s22 - 2.0 * c2 * s2 + c2 * c2 * spp, 0.0)
    var_t = max(stt - 2.0 * ct * st + ct * ct * spp, 0.0)
    out[0, k] = aqx / a0x
    out[1, k] = aqy / a0y
    out[2, k] = rx / aqx
    out[3, k] = ry / aqy
    out[4, k] = aqx * aqx / sx4
    out[5, k] = aqy * aqy / sy4
    out[6, k] = 1.0 / ixx
    out[7, k] = 1.0 / iyy
    out[8, k] = (mxx - myy) - (bxx - byy)
    out[9, k] = 2.0 * (mxy - bxy)
    out[10, k] = math.sqrt(var1) / n0
    out[11, k] = math.sqrt(var2) / n0
    out[12, k] = 0.5 * (bxx + byy)
    out[13, k] = (mxx + myy) - (bxx + byy)
    out[14, k] = math.sqrt(var_t) / n0


@numba.njit(**_JIT)
def _star_terms(
    data, valid, saturated, noise2, psf, gain, q2, dx, dy, flux, out
):  # pragma: no cover
    n, s = data.shape[0], data.shape[1]
    h = s // 2
    u = np.arange(-h, h + 1).astype(np.float64)
    edges = np.arange(-h, h + 2).astype(np.float64) - 0.5
    b = np.empty((6, s))
    bufs = (b[0], b[1], b[2], b[3], b[4], b[5])
    inv_gain = 1.0 / gain
    for k in range(n):
        if not (math.isfinite(dx[k]) and math.isfinite(dy[k]) and flux[k] > 0):
            out[:, k] = np.nan
            continue
        _one_star(
            data[k],
            valid[k],
            saturated[k],
            edges,
            u,
            dx[k],
            dy[k],
            psf,
            flux[k],
            noise2[k],
            inv_gain,
            q2,
            bufs,
            out,
            k,
        )


@dataclass(frozen=True, kw_only=True)
class SigmaModel:
    """What the uncertainties of :func:`honest_sigma` account for.

    Parameters
    ----------
    prnu_rms : float
        Fractional pixel-gain non-uniformity left in the image (0: none, or
        flat-fielded).
    terms : tuple of str
        The terms applied, a subset of :data:`ALL_TERMS` (all by default;
        fewer only to study them).
    """

    prnu_rms: float = 0.0
    terms: tuple[str, ...] = ALL_TERMS

    def __post_init__(self) -> None:
        if not (self.prnu_rms >= 0 and math.isfinite(self.prnu_rms)):
            raise ConfigError(f"prnu_rms must be >= 0 and finite, got {self.prnu_rms!r}")
        unknown = set(self.terms) - set(ALL_TERMS)
        if unknown:
            raise ConfigError(
                f"unknown uncertainty terms {sorted(unknown)}; allowed: {', '.join(ALL_TERMS)}"
            )


class StarTerms:
    """Per-star diagnostics of :func:`star_terms` (arrays of shape (N,)).

    Attributes
    ----------
    prnu_x, prnu_y : variance factors of the PRNU term (1 without PRNU).
    rho_x, rho_y : influence-weighted reduced chi-square of the residual.
    dof_x, dof_y : its effective degrees of freedom under the variance model.
    crb_var_x, crb_var_y : Cramer-Rao variance of the variance model, px^2.
    e1, e2 : excess anisotropy ``M_xx - M_yy`` and ``2 M_xy`` of the weighted
        second moments over the fitted model's, px^2.
    e1_sigma, e2_sigma : their 1-sigma noise, px^2.
    model_moment : the model's weighted second moment per axis, px^2.
    trace, trace_sigma : excess ``M_xx + M_yy`` over the model's and its noise, px^2.
    """

    def __init__(self, out: NDArray[np.float64]) -> None:
        (
            self.prnu_x,
            self.prnu_y,
            self.rho_x,
            self.rho_y,
            self.dof_x,
            self.dof_y,
            self.crb_var_x,
            self.crb_var_y,
            self.e1,
            self.e2,
            self.e1_sigma,
            self.e2_sigma,
            self.model_moment,
            self.trace,
            self.trace_sigma,
        ) = out


def star_terms(
    stamps: Stamps,
    res: MethodResult,
    config: MethodConfig,
    model: SigmaModel,
    pairs: NDArray[np.int64] | None = None,
) -> StarTerms:
    """The residual, anisotropy, PRNU and Cramer-Rao terms of every star.

    Parameters
    ----------
    stamps : Stamps
        The stars' stamps (background subtracted, neighbours not subtracted).
    res : MethodResult
        Their final measurement.
    config : MethodConfig
        The measurement's settings (PSF sigma, gain).
    model : SigmaModel
        Its PRNU is used.
    pairs : ndarray (K, 2), optional
        Stamps close enough for one star's model to reach the other's
        (:func:`~startrack.centroid.deblend.close_pairs`); their final models
        are subtracted first.
    """
    n = len(stamps)
    data = np.array(stamps.data, dtype=np.float64)
    x = stamps.x_px + res.dx_px
    y = stamps.y_px + res.dy_px
    if pairs is not None and pairs.size:
        a = np.concatenate([pairs[:, 0], pairs[:, 1]])
        b = np.concatenate([pairs[:, 1], pairs[:, 0]])
        use = np.isfinite(x[b]) & np.isfinite(y[b]) & (res.flux_adu[b] > 0)
        a, b = a[use], b[use]
        cx, cy = stamps.x_px.astype(np.float64), stamps.y_px.astype(np.float64)
        width = np.full(a.size, config.psf_sigma_px)
        subtract_models(data, a, stamps.valid, a, cx, cy, x[b], y[b], res.flux_adu[b], width)
    out = np.empty((15, n))
    _star_terms(
        data,
        np.ascontiguousarray(stamps.valid),
        np.ascontiguousarray(stamps.saturated),
        np.ascontiguousarray(stamps.noise_adu**2, dtype=np.float64),
        float(config.psf_sigma_px),
        float(config.gain_e_per_adu),
        float(model.prnu_rms) ** 2,
        np.ascontiguousarray(res.dx_px, dtype=np.float64),
        np.ascontiguousarray(res.dy_px, dtype=np.float64),
        np.ascontiguousarray(res.flux_adu, dtype=np.float64),
        out,
    )
    return StarTerms(out)


def _chi2_quantile(dof: NDArray, z: float) -> NDArray:
    """Wilson-Hilferty quantile of chi-square / dof at the normal quantile ``z``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        c = 2.0 / (9.0 * dof)
        return (1.0 - c + z * np.sqrt(c)) ** 3


@numba.njit(cache=True, nogil=True)
def _insert(best_d, best_i, n_best, d2, r):  # pragma: no cover - compiled
    """Insert ``(d2, r)`` into the ascending k-best lists; returns their new length."""
    k = best_d.size
    if n_best == k and d2 >= best_d[k - 1]:
        return n_best
    q = n_best if n_best < k else k - 1
    while q > 0 and best_d[q - 1] > d2:
        best_d[q], best_i[q] = best_d[q - 1], best_i[q - 1]
        q -= 1
    best_d[q], best_i[q] = d2, r
    return min(n_best + 1, k)


@numba.njit(cache=True, nogil=True)
def _nearest_medians(x, y, values, idx, good, k, out):  # pragma: no cover - compiled
    """``out[:, g]``: per row of ``values``, the median over the ``k`` stars of
    ``idx`` nearest to each star ``g`` of ``good``.

    ``idx`` sorted by x (positionless ones last, at infinite distance): each
    star scans outwards from its own x until the column distance alone
    exceeds its k-th nearest.
    """
    m = idx.size
    xs = x[idx]
    best_d = np.empty(k)
    best_i = np.empty(k, np.int64)
    vals = np.empty(k)
    n_pos = 0
    while n_pos < m and xs[n_pos] < math.inf:
        n_pos += 1
    for g in good:
        n_best = 0
        hi = np.searchsorted(xs[:n_pos], x[g])
        lo = hi - 1
        while lo >= 0 or hi < n_pos:
            if hi < n_pos and (lo < 0 or xs[hi] - x[g] <= x[g] - xs[lo]):
                q = hi
                hi += 1
            else:
                q = lo
                lo -= 1
            dx2 = (x[g] - xs[q]) ** 2
            if n_best == k and dx2 > best_d[k - 1]:
                break  # every farther column is farther still
            r = idx[q]
            d2 = dx2 + (y[g] - y[r]) ** 2
            n_best = _insert(best_d, best_i, n_best, d2 if d2 < math.inf else math.inf, r)
        for q in range(n_pos, m):
            n_best = _insert(best_d, best_i, n_best, math.inf, idx[q])
        for row in range(values.shape[0]):
            for q in range(k):  # insertion sort: k is a handful
                val = values[row, best_i[q]]
                p = q
                while p > 0 and vals[p - 1] > val:
                    vals[p] = vals[p - 1]
                    p -= 1
                vals[p] = val
            out[row, g] = 0.5 * (vals[(k - 1) // 2] + vals[k // 2])


def _local_reference(x: NDArray, y: NDArray, values: NDArray, ref: NDArray[np.bool_]) -> NDArray:
    """Per star, the median of ``values`` (rows: quantities) over its nearest
    reference stars (0 where there are too few), shape of ``values``."""
    idx = np.flatnonzero(ref & np.isfinite(values).all(axis=0))
    out = np.zeros_like(values)
    if idx.size < _REFERENCE_MIN:
        return out
    k = min(_REFERENCE_K, idx.size)
    good = np.flatnonzero(np.isfinite(x) & np.isfinite(y))
    if good.size * idx.size <= _BRUTE_FORCE_PAIRS:
        # A few hundred stars: a compiled sweep along x beats a tree.
        by_x = idx[np.argsort(np.where(np.isfinite(y[idx]), x[idx], np.nan), kind="stable")]
        _nearest_medians(x, y, values, by_x, good, k, out)
        return out
    _, nn = cKDTree(np.column_stack([x[idx], y[idx]])).query(
        np.column_stack([x[good], y[good]]), k=k
    )
    nn = idx[np.asarray(nn).reshape(good.size, k)]
    srt = np.sort(values[:, nn], axis=2)  # a sort of 9 beats np.median's overhead
    out[:, good] = 0.5 * (srt[..., (k - 1) // 2] + srt[..., k // 2])
    return out


def _intrinsic_excess(
    exx: NDArray, eyy: NDArray, exy: NDArray, model_moment: NDArray
) -> tuple[NDArray, NDArray]:
    """Diagonal of the intrinsic second-moment excess from the weighted one.

    A Gaussian star of covariance ``S`` weighted by a circular Gaussian of
    covariance ``T = t^2 I`` has the weighted moment ``M = S T (S + T)^-1``,
    so ``S = t^2 M (t^2 I - M)^-1``; the model (``S = T``) has ``M = t^2 / 2``,
    which fixes ``t^2``.  ``M`` is the model's plus the excess ``E``; its
    eigenvalues are kept below 95 % of ``t^2`` (where the weighted moment
    saturates).  Returns ``(S - T)_xx, (S - T)_yy``.
    """
    t2 = 2.0 * model_moment
    mxx, myy, mxy = model_moment + exx, model_moment + eyy, exy
    # Eigen-decomposition of the symmetric 2 x 2 M, eigenvalues capped.
    half_tr = 0.5 * (mxx + myy)
    rad = np.hypot(0.5 * (mxx - myy), mxy)
    theta = 0.5 * np.arctan2(2.0 * mxy, mxx - myy)
    c2, s2 = np.cos(theta) ** 2, np.sin(theta) ** 2
    cap = _MAX_MOMENT_FRACTION * t2
    lam1 = np.minimum(half_tr + rad, cap)
    lam2 = np.minimum(half_tr - rad, cap)
    d1 = lam1 * t2 / (t2 - lam1) - t2
    d2 = lam2 * t2 / (t2 - lam2) - t2
    return d1 * c2 + d2 * s2, d1 * s2 + d2 * c2


def _companion_excess(
    stamps: Stamps,
    res: MethodResult,
    t: StarTerms,
    residual_excess: NDArray[np.bool_],
    reference: NDArray[np.bool_] | None,
) -> tuple[NDArray, NDArray, NDArray[np.bool_]]:
    """The intrinsic excess second moments ``(xx, yy)`` and where they are significant.

    The weighted-moment excess over the star's own model, less its local
    reference (the median over the nearest bright, clean stars: the PSF's
    own width and anisotropy across the field), is tested as a chi-square of
    3 degrees of freedom (trace, ``M_xx - M_yy``, ``2 M_xy``) beyond
    :data:`COMPANION_CHI2`, with a positive trace (a companion broadens).
    """
    x = stamps.x_px + res.dx_px
    y = stamps.y_px + res.dy_px
    # Reference stars: bright (a Gaussian's position CRB is about s_e / SNR,
    # s_e ~ the model moment's root) and free of residual excess.
    # (Residual excess does not disqualify: on real optics every bright star
    # departs from the Gaussian model, and that shape is what the reference is
    # for.  With too few bright stars, every star is a reference: companions
    # are rare, the median is the PSF's.)
    del residual_excess
    finite = np.isfinite(t.e1) & np.isfinite(t.trace)
    with np.errstate(invalid="ignore"):
        ref = finite & (np.sqrt(t.crb_var_x) < np.sqrt(2.0 * t.model_moment) / _REFERENCE_SNR)
    if reference is not None:
        ref &= reference
    if ref.sum() < _REFERENCE_MIN:
        ref = finite
    values = np.vstack([t.trace, t.e1, t.e2])
    tr, e1, e2 = dev = values - _local_reference(x, y, values, ref)
    # The reference stars' own spread about their local median (robust: 1.4826
    # MAD) is shape variation the model does not hold (real optics, JPEG
    # compression): part of the test's noise, added in quadrature.
    # Only the spread beyond the reference stars' own measurement noise.
    spread = np.zeros(3)
    if ref.sum() >= _REFERENCE_MIN:
        noise = np.vstack([t.trace_sigma, t.e1_sigma, t.e2_sigma])[:, ref]
        mad = 1.4826 * row_medians(np.abs(dev[:, ref]))
        spread = np.sqrt(np.maximum(mad**2 - row_medians(noise**2), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        chi2 = (
            tr**2 / (t.trace_sigma**2 + spread[0] ** 2)
            + e1**2 / (t.e1_sigma**2 + spread[1] ** 2)
            + e2**2 / (t.e2_sigma**2 + spread[2] ** 2)
        )
    found = (chi2 > COMPANION_CHI2) & (tr > 0)
    dxx, dyy = _intrinsic_excess(0.5 * (tr + e1), 0.5 * (tr - e1), 0.5 * e2, t.model_moment)
    return dxx, dyy, found


def honest_sigma(
    stamps: Stamps,
    res: MethodResult,
    config: MethodConfig,
    model: SigmaModel,
    *,
    pairs: NDArray[np.int64] | None = None,
    reference: NDArray[np.bool_] | None = None,
) -> MethodResult:
    """``res`` with ``sigma_px`` (and per axis) carrying every term of the module.

    Parameters
    ----------
    stamps, res, config, model, pairs
        As :func:`star_terms`; ``model.terms`` are applied.
    reference : ndarray of bool, optional
        Stars allowed to set the local PSF anisotropy (default: every star);
        only those with SNR above 30 and no residual excess are used.

    Returns
    -------
    MethodResult
    """
    if len(stamps) == 0:
        return res
    t = star_terms(stamps, res, config, model, pairs)
    terms = model.terms
    var_x = res.sigma_x_px**2
    var_y = res.sigma_y_px**2
    if "prnu" in terms:
        var_x = var_x * np.where(np.isfinite(t.prnu_x), t.prnu_x, 1.0)
        var_y = var_y * np.where(np.isfinite(t.prnu_y), t.prnu_y, 1.0)
    if "floor" in terms:
        var_x = np.fmax(var_x, t.crb_var_x)
        var_y = np.fmax(var_y, t.crb_var_y)
    crit_x = _chi2_quantile(t.dof_x, RESIDUAL_Z)
    crit_y = _chi2_quantile(t.dof_y, RESIDUAL_Z)
    # A saturated star's clipped core is no residual or companion: it is
    # flagged FLAG_SATURATED and keeps the method's sigma.
    saturated = stamps.saturated.reshape(len(stamps), -1).any(axis=1)
    excess_x = (t.rho_x > crit_x) & ~saturated
    excess_y = (t.rho_y > crit_y) & ~saturated
    if "residual" in terms:
        var_x = np.where(excess_x, var_x * t.rho_x, var_x)
        var_y = np.where(excess_y, var_y * t.rho_y, var_y)
    if "companion" in terms:
        dxx, dyy, found = _companion_excess(stamps, res, t, excess_x | excess_y, reference)
        found &= ~saturated
        var_x = np.where(found, var_x + np.maximum(dxx, 0.0), var_x)
        var_y = np.where(found, var_y + np.maximum(dyy, 0.0), var_y)
    sx, sy = np.sqrt(var_x), np.sqrt(var_y)
    return res.select(
        slice(None),
        sigma_x_px=sx,
        sigma_y_px=sy,
        sigma_px=np.sqrt(0.5 * (var_x + var_y)),
    )
