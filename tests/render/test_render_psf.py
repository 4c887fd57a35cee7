"""PSFs: exact pixel integration, normalisation, immutability and repr."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate

from startrack.errors import ConfigError
from startrack.render import GaussianPSF, MoffatPSF


def _dense_pixel_integral(f, x_lo, x_hi, y_lo, y_hi):
    # dblquad integrates f(y, x) over x in [x_lo, x_hi] (outer), y in [y_lo, y_hi].
    val, _ = integrate.dblquad(f, x_lo, x_hi, y_lo, y_hi, epsabs=0, epsrel=1e-12)
    return val


@pytest.mark.parametrize("sigma", [0.5, 0.8, 1.7])
def test_gaussian_pixels_match_dense_integration(sigma):
    psf = GaussianPSF(sigma_px=sigma)
    xc, yc = 3.3172, 2.861
    nx = ny = 7
    stamp = psf.draw([xc], [yc], x0_px=[0], y0_px=[0], nx=nx, ny=ny)[0]

    # Independent reference: the 2-D Gaussian written out, integrated numerically.
    def g(y, x):
        return math.exp(-((x - xc) ** 2 + (y - yc) ** 2) / (2 * sigma**2)) / (
            2 * math.pi * sigma**2
        )

    rng = np.random.default_rng(0)
    pixels = [(3, 3), (2, 3), (0, 0), (6, 6), (1, 5)] + [
        tuple(v) for v in rng.integers(0, 7, (3, 2))
    ]
    for r, c in pixels:
        ref = _dense_pixel_integral(g, c - 0.5, c + 0.5, r - 0.5, r + 0.5)
        assert stamp[r, c] == pytest.approx(ref, rel=1e-6, abs=1e-300)


def test_gaussian_far_tail_keeps_relative_precision():
    psf = GaussianPSF(sigma_px=0.5)
    stamp = psf.draw([0.0], [0.0], x0_px=[-1], y0_px=[-1], nx=12, ny=1)[0]
    # Pixel 10 (centre 9 px away, 18 sigma): 1-D tail integral by erfc.
    from scipy.special import erfc

    lo, hi = 8.5 / (0.5 * math.sqrt(2)), 9.5 / (0.5 * math.sqrt(2))
    ref_x = 0.5 * (erfc(lo) - erfc(hi))
    ref_y = 0.5 * (erfc(-0.5 / (0.5 * math.sqrt(2))) - erfc(0.5 / (0.5 * math.sqrt(2))))
    assert stamp[0, 10] == pytest.approx(ref_x * ref_y, rel=1e-9)


def test_moffat_profile_normalised_and_stamp_flux():
    psf = MoffatPSF(fwhm_px=2.5, beta=3.0)
    a = float(psf.alpha_px())
    # Half maximum at r = fwhm/2 (definition), analytic.
    peak = psf.profile(0.0, 0.0)
    assert psf.profile(1.25, 0.0) == pytest.approx(peak / 2, rel=1e-12)
    # Integral over the plane (radial, numerically) is 1.
    total, _ = integrate.quad(lambda r: 2 * math.pi * r * float(psf.profile(r, 0.0)), 0, np.inf)
    assert total == pytest.approx(1.0, rel=1e-9)
    # A stamp of half-size R holds at least the analytic enclosed flux of the inscribed circle.
    radius = psf.radius_px()
    n = 2 * math.ceil(radius) + 1
    stamp = psf.draw([n // 2], [n // 2], x0_px=[0], y0_px=[0], nx=n, ny=n)[0]
    inscribed = 1 - (1 + (n / 2) ** 2 / a**2) ** (1 - psf.beta)
    assert stamp.sum() >= inscribed - 1e-4
    assert stamp.sum() <= 1.0


def test_moffat_pixels_match_dense_integration():
    psf = MoffatPSF(fwhm_px=3.0, beta=2.5, quadrature_order=6)
    xc, yc = 4.2, 3.7
    stamp = psf.draw([xc], [yc], x0_px=[0], y0_px=[0], nx=9, ny=9)[0]
    a2 = float(psf.alpha_px()) ** 2

    def m(y, x):
        return (
            (psf.beta - 1)
            / (math.pi * a2)
            * (1 + ((x - xc) ** 2 + (y - yc) ** 2) / a2) ** (-psf.beta)
        )

    for r, c in [(4, 4), (3, 4), (0, 8), (6, 2)]:
        ref = _dense_pixel_integral(m, c - 0.5, c + 0.5, r - 0.5, r + 0.5)
        assert stamp[r, c] == pytest.approx(ref, rel=1e-4)


@pytest.mark.parametrize(
    "psf",
    [GaussianPSF(sigma_px=1.3, field_slope_px_per_deg=0.05), MoffatPSF(fwhm_px=2.0, beta=4.0)],
)
def test_psf_immutable_repr_and_with(psf):
    assert eval(repr(psf)) == psf
    with pytest.raises(dataclasses.FrozenInstanceError):
        psf.beta = 2.0  # type: ignore[misc]
    wider = psf.with_field_slope(0.1)
    assert wider != psf and wider.field_slope_px_per_deg == 0.1
    # Field dependence: width grows linearly with field angle.
    assert wider.width_px(10.0) == pytest.approx(wider.base_width_px + 1.0)


def test_psf_bad_parameters():
    with pytest.raises(ConfigError, match="sigma_px"):
        GaussianPSF(sigma_px=-1)
    with pytest.raises(ConfigError, match="beta"):
        MoffatPSF(beta=1.0)
    with pytest.raises(ConfigError, match="sigma_px"):
        GaussianPSF(sigma_px=float("nan"))
