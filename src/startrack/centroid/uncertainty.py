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

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from startrack.centroid.deblend_kernels import subtract_models
from startrack.centroid.methods import MethodConfig
from startrack.centroid.stamps import MethodResult, Stamps
from startrack.centroid.uncertainty_kernels import (
    _REFERENCE_MIN,
    _VALUE_ROWS,
    combine_terms,
    nearest_medians,
    reference_stars,
    star_terms_kernel,
)
from startrack.errors import ConfigError

__all__ = [
    "ALL_TERMS",
    "COMPANION_CHI2",
    "RESIDUAL_Z",
    "SigmaModel",
    "StarTerms",
    "honest_sigma",
    "star_terms",
]

#: One-sided normal quantile of the residual test (3 sigma: 0.135 % false alarms).
RESIDUAL_Z = 3.0
#: Chi-square (3 dof) beyond which a star's excess second moments are a companion
#: (p = 0.27 %, the two-sided 3-sigma level).
COMPANION_CHI2 = 14.156
#: Every term of :func:`honest_sigma`.
ALL_TERMS = ("prnu", "residual", "companion", "floor")

# How many nearest reference stars set the local PSF anisotropy.
_REFERENCE_K = 9
# Up to this many star x reference pairs a compiled loop over them beats a k-d tree.
_BRUTE_FORCE_PAIRS = 200_000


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
    return StarTerms(_terms_array(stamps, res, config, model, pairs))


def _terms_array(
    stamps: Stamps,
    res: MethodResult,
    config: MethodConfig,
    model: SigmaModel,
    pairs: NDArray[np.int64] | None = None,
) -> NDArray[np.float64]:
    """The per-star terms array (15, N) of :func:`star_terms`."""
    n = len(stamps)
    data = np.ascontiguousarray(stamps.data, dtype=np.float64)
    # Only the stamps with a neighbour are copied (into ``sub``, star k's at
    # ``sub_of[k]``, -1 for none): a copy of every stamp is a fresh block of
    # some hundred kB, paid again in page faults.
    sub_of = np.full(n, -1)
    sub = data[:0]
    if pairs is not None and pairs.size:
        x = stamps.x_px + res.dx_px
        y = stamps.y_px + res.dy_px
        a = np.concatenate([pairs[:, 0], pairs[:, 1]])
        b = np.concatenate([pairs[:, 1], pairs[:, 0]])
        use = np.isfinite(x[b]) & np.isfinite(y[b]) & (res.flux_adu[b] > 0)
        a, b = a[use], b[use]
        sub_of[a] = 0
        touched = np.flatnonzero(sub_of == 0)
        sub_of[touched] = np.arange(touched.size)
        sub = data[touched]
        cx, cy = stamps.x_px.astype(np.float64), stamps.y_px.astype(np.float64)
        width = np.full(a.size, config.psf_sigma_px)
        flux = res.flux_adu[b]
        subtract_models(sub, sub_of[a], stamps.valid, a, cx, cy, x[b], y[b], flux, width)
    out = np.empty((15, n))
    star_terms_kernel(
        data,
        sub,
        sub_of,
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
    return out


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
        # A few hundred stars: a compiled loop over the pairs beats a tree
        # (positionless references count as infinitely far).
        nearest_medians(x, y, values, idx, good, k, out)
        return out
    _, nn = cKDTree(np.column_stack([x[idx], y[idx]])).query(
        np.column_stack([x[good], y[good]]), k=k
    )
    nn = idx[np.asarray(nn).reshape(good.size, k)]
    srt = np.sort(values[:, nn], axis=2)  # a sort of 9 beats np.median's overhead
    out[:, good] = 0.5 * (srt[..., (k - 1) // 2] + srt[..., k // 2])
    return out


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
    t = _terms_array(stamps, res, config, model, pairs)
    n = len(stamps)
    local = np.zeros((3, n))
    ref = np.zeros(n, dtype=bool)
    if "companion" in model.terms:
        # The companion test's local reference: the median of (trace, e1, e2)
        # over the nearest bright, clean stars (the PSF's own width and
        # anisotropy across the field).
        everyone = np.ones(n, dtype=bool) if reference is None else reference
        reference_stars(t, np.ascontiguousarray(everyone, dtype=np.bool_), ref)
        x = stamps.x_px + res.dx_px
        y = stamps.y_px + res.dy_px
        local = _local_reference(x, y, t[list(_VALUE_ROWS)], ref)
    out = np.empty((3, n))
    combine_terms(
        t,
        np.ascontiguousarray(res.sigma_x_px, dtype=np.float64),
        np.ascontiguousarray(res.sigma_y_px, dtype=np.float64),
        np.ascontiguousarray(stamps.saturated),
        local,
        ref,
        tuple(name in model.terms for name in ("prnu", "residual", "companion", "floor")),
        RESIDUAL_Z,
        COMPANION_CHI2,
        out,
    )
    return res.select(slice(None), sigma_x_px=out[0], sigma_y_px=out[1], sigma_px=out[2])
