"""Fraunhofer diffraction of a pupil: intensity PSF, its pixel integral, encircled energy.

The pupil (unit radius, central obstruction ``eps``) carries a wavefront
error ``W(rho; H)`` in waves at a reference wavelength, Hopkins' Seidel
expansion in the pupil vector ``rho`` and the normalised field vector ``H``:

    W = W020 rho^2 + W040 rho^4 + W131 (H.rho) rho^2 + W222 (H.rho)^2 + W220 |H|^2 rho^2

(defocus, spherical, coma, astigmatism, field curvature; distortion ``W311``
is the camera model's).  The geometric ray aberration is
``eps_xy = -2 N grad W`` (``N`` the f-number, ``W`` in length), the sign
convention of Mahajan (*Optical Imaging and Aberrations*, 1998): positive
coma moves the light toward the optical axis.

Numerics (one field point, a list of wavelengths):

* the focal plane is periodic with period ``L`` px, sampled at ``h = L / n``
  px, with ``h <= lambda N / 2`` (the intensity's Nyquist rate);
* at wavelength ``lambda`` the pupil spans ``D = L / (lambda N / p)``
  samples (``p`` the pixel pitch), so one inverse FFT of the ``n x n``
  pupil function gives the amplitude on that grid; edges are area-weighted
  (first order in the distance to the edge), which suppresses the
  staircase's aliases;
* the band's intensities (each of unit flux) are summed with their weights;
  the sum is a trigonometric polynomial, so its DFT gives its exact Fourier
  coefficients: the OTF;
* the pixel integral is the OTF times the pixel's transfer function
  ``sinc(f_x) sinc(f_y)`` (cycles/px), transformed back: exact samples of
  the effective PSF on the same grid (not a quadrature);
* encircled energy from the OTF: ``EE(r) = sum_k a_k r J1(2 pi f_k r) / f_k``
  (the disc's Fourier transform), exact for the periodic model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft
from numpy.typing import ArrayLike, NDArray
from scipy.special import j1

__all__ = ["DiffractionGrid", "OpticalNode", "SeidelWaves", "diffraction_grid", "optical_node"]


@dataclass(frozen=True)
class SeidelWaves:
    """Wavefront coefficients at one field point, waves at the reference wavelength.

    ``defocus`` is W020 + W220 |H|^2 (field curvature folded in); ``coma`` and
    ``astigmatism`` are W131 |H| and W222 |H|^2, along the field direction
    ``(hx, hy)`` (a unit vector, or (1, 0) on the axis).
    """

    defocus: float = 0.0
    spherical: float = 0.0
    coma: float = 0.0
    astigmatism: float = 0.0
    hx: float = 1.0
    hy: float = 0.0

    def opd(self, px: NDArray, py: NDArray) -> NDArray:
        """W at pupil points ``(px, py)`` (unit pupil radius), waves."""
        r2 = px * px + py * py
        t = self.hx * px + self.hy * py  # rho along the field direction
        return (
            self.defocus * r2
            + self.spherical * r2 * r2
            + self.coma * t * r2
            + self.astigmatism * t * t
        )

    def max_slope(self) -> float:
        """An upper bound of |grad W| over the pupil (unit radius), waves."""
        return (
            2 * abs(self.defocus)
            + 4 * abs(self.spherical)
            + 3 * abs(self.coma)
            + 2 * abs(self.astigmatism)
        )


@dataclass(frozen=True)
class DiffractionGrid:
    """The periodic focal-plane grid shared by a PSF's nodes.

    Attributes
    ----------
    n : int
        Samples per axis (even).
    period_px : float
        Period ``L`` of the focal plane, px.
    step : int
        Fine samples per effective-PSF sample (the output keeps every
        ``step``-th sample): ``h = 1 / (oversampling * step)`` px.
    oversampling : int
        Effective-PSF samples per pixel.
    """

    n: int
    period_px: float
    step: int
    oversampling: int

    @property
    def h_px(self) -> float:
        """Fine sample spacing, px."""
        return self.period_px / self.n


def diffraction_grid(
    *,
    lam_f_px: ArrayLike,
    oversampling: int,
    half_size_px: float,
    pupil_samples: int,
) -> DiffractionGrid:
    """The grid for wavelengths of ``lambda N`` = ``lam_f_px`` px.

    Fine spacing ``<= min(lambda N) / 2`` and a multiple of the output's
    ``1 / oversampling``; period ``>= 2.5 half_size_px`` (the wings wrapped in
    from the neighbouring periods stay far from the stamp) and large enough
    for ``pupil_samples`` across the pupil at the longest wavelength.
    """
    lf = np.atleast_1d(np.asarray(lam_f_px, float))
    step = max(1, math.ceil(2.0 / (oversampling * float(lf.min())) - 1e-9))
    per_px = oversampling * step
    period = max(2.5 * half_size_px, pupil_samples * float(lf.max()), 8.0)
    n = scipy.fft.next_fast_len(math.ceil(period * per_px), real=False)
    n += n % 2
    while (n // 2) % step:  # the centre sample must be one the output keeps
        n = scipy.fft.next_fast_len(n + 2, real=False)
        n += n % 2
    return DiffractionGrid(n=n, period_px=n / per_px, step=step, oversampling=int(oversampling))


def _aperture(grid: DiffractionGrid, lam_f_px: float, obstruction: float):
    """Area-weighted annular aperture on the sub-array holding it, and its pupil coordinates."""
    d_samples = grid.period_px / lam_f_px  # pupil diameter in samples
    drho = 2.0 / d_samples
    half = min(grid.n // 2, math.ceil(d_samples / 2) + 2)
    idx = np.arange(-half, half)
    px, py = np.meshgrid(idx * drho, idx * drho)
    rho = np.hypot(px, py)
    # Coverage to first order in the distance to each edge (in samples).
    amp = np.clip((1.0 - rho) / drho + 0.5, 0.0, 1.0)
    if obstruction > 0:
        amp *= np.clip((rho - obstruction) / drho + 0.5, 0.0, 1.0)
    return amp, px, py, half


@dataclass(frozen=True)
class OpticalNode:
    """The diffraction PSF at one field point on a :class:`DiffractionGrid`.

    Attributes
    ----------
    grid : DiffractionGrid
    otf : ndarray, shape (n, n // 2 + 1)
        Fourier coefficients (``rfft2``) of the intensity, origin at sample 0.
    """

    grid: DiffractionGrid
    otf: NDArray[np.complex128]

    def _freqs(self) -> tuple[NDArray, NDArray]:
        g = self.grid
        return scipy.fft.fftfreq(g.n, d=g.h_px), scipy.fft.rfftfreq(g.n, d=g.h_px)

    def effective_psf(self, half_samples: int) -> NDArray[np.float64]:
        """Pixel-integrated PSF at ``1/oversampling`` px, ``2 half_samples + 1`` per side.

        Value at offset ``d``: the flux fraction of a pixel centred at ``d``.
        """
        g = self.grid
        fy, fx = self._freqs()
        box = np.sinc(fy)[:, None] * np.sinc(fx)[None, :]
        fine = scipy.fft.irfft2(self.otf * box, s=(g.n, g.n), workers=1)
        fine = np.fft.fftshift(fine) / g.h_px**2  # flux per px^2 of the pixel-averaged density
        c = g.n // 2
        sel = c + g.step * np.arange(-half_samples, half_samples + 1)
        return fine[np.ix_(sel, sel)]

    def intensity_grid(self, x_px: ArrayLike, y_px: ArrayLike) -> NDArray[np.float64]:
        """Optical intensity (before pixel integration), px^-2, on the grid ``y_px x x_px``.

        Exact trigonometric interpolation of the periodic model.
        """
        g = self.grid
        x = np.atleast_1d(np.asarray(x_px, float))
        y = np.atleast_1d(np.asarray(y_px, float))
        coef = scipy.fft.fft2(scipy.fft.irfft2(self.otf, s=(g.n, g.n)), workers=1)
        k = scipy.fft.fftfreq(g.n, d=g.h_px)  # cycles/px
        ex = np.exp(2j * np.pi * np.outer(x, k))
        ey = np.exp(2j * np.pi * np.outer(y, k))
        vals = (ey @ coef @ ex.T).real / (g.n * g.n)
        return vals / g.h_px**2

    def encircled_energy(self, radius_px: ArrayLike) -> NDArray[np.float64]:
        """Fraction of the flux within ``radius_px`` of the reference point (optical PSF)."""
        g = self.grid
        r = np.atleast_1d(np.asarray(radius_px, float))
        fy, fx = self._freqs()
        f = np.hypot(fy[:, None], fx[None, :])
        # rfft2 holds half the spectrum: double every column but 0 (and n/2).
        mult = np.full(fx.shape, 2.0)
        mult[0] = 1.0
        if g.n % 2 == 0:
            mult[-1] = 1.0
        # Fourier-series coefficients of the density (px^-2): DFT / (n h)^2.
        a = (self.otf * mult[None, :]).real / g.period_px**2
        out = np.empty(r.shape)
        for i, ri in enumerate(r.ravel()):
            arg = 2.0 * np.pi * f * ri
            with np.errstate(invalid="ignore", divide="ignore"):
                disc = np.where(f > 0, ri * j1(arg) / np.where(f > 0, f, 1.0), np.pi * ri * ri)
            out.flat[i] = float(np.sum(a * disc))
        return out.reshape(np.shape(radius_px))


def optical_node(
    grid: DiffractionGrid,
    *,
    lam_f_px: ArrayLike,
    weights: ArrayLike,
    phase_scale: ArrayLike,
    waves: SeidelWaves,
    obstruction: float,
) -> OpticalNode:
    """The band's intensity PSF at one field point, as its OTF on ``grid``.

    Parameters
    ----------
    grid : DiffractionGrid
    lam_f_px : array_like
        ``lambda N / p`` of each wavelength, px.
    weights : array_like
        Weight of each wavelength (photon fraction; normalised here).
    phase_scale : array_like
        ``lambda_ref / lambda`` of each wavelength (the wavefront, in waves
        at the reference, is a fixed length).
    waves : SeidelWaves
    obstruction : float
        Central obstruction, fraction of the pupil radius.
    """
    n = grid.n
    wts = np.asarray(weights, float)
    wts = wts / wts.sum()
    total = np.zeros((n, n))
    for lf, wt, scale in zip(
        np.atleast_1d(lam_f_px), wts, np.atleast_1d(phase_scale), strict=True
    ):
        amp, px, py, half = _aperture(grid, float(lf), obstruction)
        pupil = np.zeros((n, n), np.complex128)
        phase = 2.0 * np.pi * float(scale) * waves.opd(px, py)  # rad
        # Each sample is the mean of the pupil function over its cell: the
        # aperture by its area coverage, the phase factor by the mean of
        # e^{i phi} over a cell where phi is locally linear (sinc of the
        # phase step per sample).  Then the whole sampled pupil is a box
        # average, and its transform the pupil's times sinc(xi / L) per axis.
        gy, gx = np.gradient(phase)  # rad per sample
        sub = amp * np.exp(1j * phase) * np.sinc(gx / (2 * np.pi)) * np.sinc(gy / (2 * np.pi))
        c = n // 2
        pupil[c - half : c + half, c - half : c + half] = sub
        # e^{+i k.x} (inverse FFT): the geometric limit is eps = -2 N grad W.
        field = scipy.fft.ifft2(np.fft.ifftshift(pupil), workers=1)
        inten = field.real**2 + field.imag**2
        # Normalised by the pupil's area, not by the sum of the intensity: the
        # area-weighted edge scatters less far than a sharp one (its energy is
        # short by ~2/(3 D) of the area), and the flux a sharp edge puts in the
        # far wings lies outside the period anyway.  The samples are scaled to
        # the exact area of the annulus (the edge cells' coverage misses the
        # circle's curvature, ~1e-5 of the area), so the on-axis amplitude,
        # i.e. the core, is the continuous pupil's.
        area = math.pi * (0.5 * grid.period_px / lf) ** 2 * (1.0 - obstruction**2)
        total += wt * inten * (n * n * area / amp.sum() ** 2)
    # The samples are box averages of the pupil function: their transform is
    # the pupil's times sinc(xi / L) per axis (L the period), a smooth loss
    # toward the period's edge that is divided out here.
    xi = scipy.fft.fftfreq(n, d=1.0 / n) / n  # sample offsets over the period, in (-1/2, 1/2]
    box = np.sinc(xi) ** 2
    total /= box[:, None] * box[None, :]
    otf = scipy.fft.rfft2(total, workers=1)  # origin at sample 0 (not shifted)
    return OpticalNode(grid=grid, otf=otf)
