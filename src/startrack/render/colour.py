"""Star colours: Hipparcos B-V -> blackbody through the sensor's QE -> a colour term to Hp.

The project's photometry (``render/photometry.py``, ``docs/conventions.md``)
turns a magnitude into electrons with one band-averaged QE, as if every star
had the spectrum of the zero point's reference star.  A real silicon sensor
is redder than the Hipparcos ``Hp`` band, so red stars give more electrons
than their ``Hp`` says and blue stars fewer.  This module computes the
*colour term*

    c(B-V) = m_inst - Hp = -2.5 log10( [N_QE(T) / N_Hp(T)] / [N_QE(T0) / N_Hp(T0)] )

with ``N_X(T) = integral n_T(lambda) X(lambda) d lambda`` the photon rate of a
blackbody of temperature ``T`` through the response ``X`` (photon-counting),
``T = T(B-V)`` and ``T0 = T(reference B-V)`` (default B-V = 0, the A0 stars
that define magnitude zero, so ``c(0) = 0`` and the zero point keeps its
meaning).  The renderer multiplies a star's electrons by
``10^(-0.4 c(B-V))`` (:func:`electron_factor`).

* **B-V -> T_eff**: Ballesteros (2012), EPL 97, 34008:
  ``T = 4600 K (1/(0.92 (B-V) + 1.7) + 1/(0.92 (B-V) + 0.62))``; B-V is
  clipped to [-0.4, 2.0] (21,700 K to 3,170 K), the range of normal stars.
  Stars without B-V (NaN) get ``c = 0`` (Hp-only photometry).
* **Spectrum**: Planck's law in photons, ``n(lambda) ~ lambda^-4 /
  (exp(hc / lambda k T) - 1)`` (a blackbody; line blanketing of cool stars
  is ignored, ~0.1 mag for M stars).
* **Hp passband**: Bessell (2000), PASP 112, 961, Table 3, tabulated there as
  ``lambda R(lambda)`` (normalised to 1 at 480 nm) with ``R`` the response per
  photon; :data:`HP_PASSBAND_LAMBDA_R` holds it as published and the code
  divides by ``lambda``.
* **V passband** (for sources given in V, the planets, the Moon, the Sun and
  the Earth): Bessell (1990), PASP 102, 1181, Table 2, the Johnson V
  response published per unit energy (normalised to 1 at 530 nm);
  :data:`V_PASSBAND` holds it as published and the code divides by
  ``lambda`` for the per-photon response, as for Hp.
  :func:`hp_minus_v_mag` is the synthetic ``Hp - V`` of the same blackbodies
  (zero at B-V = 0); it follows Bessell (2000) Table 2's empirical ``V - Hp``
  of real stars within 0.03 mag over B-V 0-1.3 (``tests/render/test_render_colour.py``).
* **QE**: a :class:`QuantumEfficiency` table.  The default,
  :meth:`QuantumEfficiency.front_illuminated_cmos`, is a representative
  front-illuminated CMOS sensor with microlenses (peak 0.60 at 550 nm, ~0.3 at
  400 and 800 nm, 0.04 at 1000 nm, zero at silicon's 1.1 um cut-off), not a
  particular device: give the sensor's datasheet curve where it matters.

Integrals are trapezoid sums on a 1 nm grid from 300 to 1100 nm, tabulated
once per QE curve on a 0.005 mag B-V grid and interpolated (error < 1e-5 mag).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.checks import check_table
from startrack.errors import ConfigError

__all__ = [
    "BV_RANGE_MAG",
    "HP_PASSBAND_LAMBDA_R",
    "HP_PASSBAND_NM",
    "V_PASSBAND",
    "QuantumEfficiency",
    "bv_to_teff_k",
    "colour_term_mag",
    "electron_factor",
    "hp_from_v_mag",
    "hp_minus_v_mag",
    "photon_spectrum",
]

#: B-V range of the temperature relation; values outside are clipped, mag.
BV_RANGE_MAG = (-0.4, 2.0)
#: Wavelengths of Bessell (2000) Table 3's Hp passband, nm.
HP_PASSBAND_NM = tuple(float(x) for x in range(340, 890, 10))
#: Bessell (2000) Table 3: Hp as lambda * R(lambda), normalised to 1 at 480 nm.
HP_PASSBAND_LAMBDA_R = (
    0.000, 0.015, 0.032, 0.052, 0.103, 0.155, 0.227, 0.300, 0.400, 0.530, 0.700,
    0.845, 0.928, 0.970, 1.000, 0.997, 0.988, 0.973, 0.956, 0.935, 0.911, 0.887,
    0.858, 0.825, 0.789, 0.752, 0.714, 0.675, 0.637, 0.599, 0.562, 0.525, 0.487,
    0.449, 0.411, 0.372, 0.335, 0.299, 0.264, 0.232, 0.203, 0.176, 0.152, 0.131,
    0.112, 0.093, 0.074, 0.057, 0.043, 0.033, 0.026, 0.020, 0.013, 0.005, 0.000,
)  # fmt: skip

#: Bessell (1990) Table 2: Johnson V, (wavelength nm, response per unit energy).
V_PASSBAND = (
    (470.0, 0.000), (480.0, 0.030), (490.0, 0.163), (500.0, 0.458), (510.0, 0.780),
    (520.0, 0.967), (530.0, 1.000), (540.0, 0.973), (550.0, 0.898), (560.0, 0.792),
    (570.0, 0.684), (580.0, 0.574), (590.0, 0.461), (600.0, 0.359), (610.0, 0.270),
    (620.0, 0.197), (630.0, 0.135), (640.0, 0.081), (650.0, 0.045), (660.0, 0.025),
    (670.0, 0.017), (680.0, 0.013), (690.0, 0.009), (700.0, 0.000),
)  # fmt: skip

_HC_OVER_K_NM_K = 1.438776877e7  # h c / k_B, nm K
_GRID_NM = np.arange(300.0, 1101.0, 1.0)
_BV_STEP = 0.005

# The default QE table (see the module docstring), nm and fraction.
_FSI_CMOS_NM = tuple(float(x) for x in range(300, 1101, 50))
_FSI_CMOS_QE = (
    0.0, 0.05, 0.28, 0.45, 0.55, 0.60, 0.58, 0.53, 0.46,
    0.38, 0.30, 0.22, 0.15, 0.09, 0.04, 0.015, 0.0,
)  # fmt: skip


@dataclass(frozen=True)
class QuantumEfficiency:
    """A detector's quantum efficiency against wavelength (immutable table).

    Parameters
    ----------
    wavelength_nm : tuple of float
        Increasing wavelengths, nm.
    qe : tuple of float
        QE at those wavelengths, within [0, 1]; linear in between, 0 outside.
    """

    wavelength_nm: tuple[float, ...] = field(default=_FSI_CMOS_NM)
    qe: tuple[float, ...] = field(default=_FSI_CMOS_QE)

    def __post_init__(self) -> None:
        wl, qe = check_table(
            "wavelength_nm", self.wavelength_nm, "qe", self.qe, x_low=0.0, strict=True
        )
        if not all(0.0 <= q <= 1.0 for q in qe) or max(qe) == 0:
            raise ConfigError(f"qe values must lie within [0, 1] and not all be 0, got {qe}")
        object.__setattr__(self, "wavelength_nm", wl)
        object.__setattr__(self, "qe", qe)

    @classmethod
    def front_illuminated_cmos(cls) -> QuantumEfficiency:
        """The documented default: a representative front-illuminated CMOS sensor."""
        return cls()

    def __call__(self, wavelength_nm: ArrayLike) -> NDArray[np.float64]:
        """QE at ``wavelength_nm`` (0 outside the table)."""
        return np.interp(wavelength_nm, self.wavelength_nm, self.qe, left=0.0, right=0.0)

    def band_average(self, lo_nm: float = 400.0, hi_nm: float = 900.0) -> float:
        """Mean QE over ``[lo_nm, hi_nm]`` (flat photon spectrum)."""
        wl = np.linspace(lo_nm, hi_nm, 501)
        return float(np.trapezoid(self(wl), wl) / (hi_nm - lo_nm))


def bv_to_teff_k(bv_mag: ArrayLike) -> NDArray[np.float64]:
    """Effective temperature from B-V (Ballesteros 2012), K.

    B-V (mag) is clipped to :data:`BV_RANGE_MAG` first.
    """
    bv = np.clip(np.asarray(bv_mag, dtype=np.float64), *BV_RANGE_MAG)
    return 4600.0 * (1.0 / (0.92 * bv + 1.7) + 1.0 / (0.92 * bv + 0.62))


def photon_spectrum(wavelength_nm: ArrayLike, teff_k: ArrayLike) -> NDArray[np.float64]:
    """Blackbody photon radiance per unit wavelength, up to a constant (Planck's law).

    ``lambda^-4 / (exp(hc / (lambda k T)) - 1)`` with ``lambda`` in um; broadcasts.
    """
    lam = np.asarray(wavelength_nm, dtype=np.float64)
    t = np.asarray(teff_k, dtype=np.float64)
    return (lam * 1e-3) ** -4 / np.expm1(_HC_OVER_K_NM_K / (lam * t))


def _hp_response(wavelength_nm: NDArray) -> NDArray:
    # Published as lambda R(lambda); the response per photon is R = (lambda R) / lambda.
    lam_r = np.interp(wavelength_nm, HP_PASSBAND_NM, HP_PASSBAND_LAMBDA_R, left=0.0, right=0.0)
    return lam_r / wavelength_nm


def _v_response(wavelength_nm: NDArray) -> NDArray:
    # Published per unit energy; a photon of wavelength lambda carries energy ~ 1 / lambda.
    nm, r = np.array(V_PASSBAND).T
    return np.interp(wavelength_nm, nm, r, left=0.0, right=0.0) / wavelength_nm


def _bv_grid() -> NDArray:
    return np.arange(BV_RANGE_MAG[0], BV_RANGE_MAG[1] + _BV_STEP / 2, _BV_STEP)


def _log_counts(response: NDArray) -> NDArray:
    """ln N(T(B-V)) through a response sampled on the 1 nm grid, on the B-V grid."""
    spec = photon_spectrum(_GRID_NM[None, :], bv_to_teff_k(_bv_grid())[:, None])
    return np.log(np.trapezoid(spec * response[None, :], _GRID_NM, axis=1))


@functools.lru_cache(maxsize=16)
def _colour_table(qe: QuantumEfficiency) -> tuple[NDArray, NDArray]:
    """ln(N_QE / N_Hp) on a B-V grid for one QE curve."""
    return _bv_grid(), _log_counts(qe(_GRID_NM)) - _hp_table()


@functools.cache
def _hp_table() -> NDArray:
    return _log_counts(_hp_response(_GRID_NM))


@functools.cache
def _hp_minus_v_table() -> NDArray:
    return -2.5 / np.log(10.0) * (_hp_table() - _log_counts(_v_response(_GRID_NM)))


def hp_minus_v_mag(bv_mag: ArrayLike) -> NDArray[np.float64]:
    """Synthetic ``Hp - V`` of a blackbody of colour ``bv_mag``, zero at B-V = 0, mag.

    Converts a V magnitude (planets, Moon, Sun, Earth) to the Hp scale the
    photometry starts from: ``Hp = V + hp_minus_v_mag(B-V)``.  NaN gives 0.

    Parameters
    ----------
    bv_mag : array_like
        Johnson B-V, mag (clipped to :data:`BV_RANGE_MAG`).
    """
    bv = np.asarray(bv_mag, dtype=np.float64)
    value = np.interp(np.clip(bv, *BV_RANGE_MAG), _bv_grid(), _hp_minus_v_table())
    zero = np.interp(0.0, _bv_grid(), _hp_minus_v_table())
    return np.where(np.isfinite(bv), value - zero, 0.0)


def colour_term_mag(
    bv_mag: ArrayLike,
    *,
    qe: QuantumEfficiency | None = None,
    reference_bv_mag: float = 0.0,
) -> NDArray[np.float64]:
    """Instrumental-minus-Hp magnitude of stars of colour ``bv_mag``, mag.

    Parameters
    ----------
    bv_mag : array_like
        Johnson B-V (Hipparcos ``B-V``), mag; NaN gives 0 (no colour known).
    qe : QuantumEfficiency, optional
        Default :meth:`QuantumEfficiency.front_illuminated_cmos`.
    reference_bv_mag : float
        Colour at which the term is zero (default 0: the zero point's A0 star).

    Returns
    -------
    ndarray
        ``m_inst - Hp``, mag: negative for stars redder than the reference
        on a sensor redder than Hp.
    """
    if not math.isfinite(reference_bv_mag):
        raise ConfigError(f"reference_bv_mag must be finite, got {reference_bv_mag!r}")
    grid, table = _colour_table(QuantumEfficiency() if qe is None else qe)
    bv = np.asarray(bv_mag, dtype=np.float64)
    ref = np.interp(np.clip(reference_bv_mag, *BV_RANGE_MAG), grid, table)
    value = -2.5 / np.log(10.0) * (np.interp(np.clip(bv, *BV_RANGE_MAG), grid, table) - ref)
    return np.where(np.isfinite(bv), value, 0.0)


def electron_factor(
    bv_mag: ArrayLike, *, qe: QuantumEfficiency | None = None, reference_bv_mag: float = 0.0
) -> NDArray[np.float64]:
    """Factor on the Hp-based electrons of each star, ``10^(-0.4 c(B-V))``."""
    return 10.0 ** (-0.4 * colour_term_mag(bv_mag, qe=qe, reference_bv_mag=reference_bv_mag))


def hp_from_v_mag(v_mag: ArrayLike, bv_mag: ArrayLike) -> NDArray[np.float64]:
    """Hp magnitude of a source given in V (planets, Moon, Sun, Earth): ``V + (Hp - V)``, mag."""
    return np.asarray(v_mag, dtype=np.float64) + hp_minus_v_mag(bv_mag)
