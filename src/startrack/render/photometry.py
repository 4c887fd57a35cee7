"""Photometry: star magnitude (and colour) -> expected photoelectrons in one exposure.

``electrons = F0 * 10^(-0.4 m) * A * t * QE * T * 10^(-0.4 c(B-V))`` with

* ``F0`` the zero point, photons s^-1 m^-2 delivered by a magnitude-0 star over
  a silicon detector's band (``docs/conventions.md``: 1.9e10, Liebe 2002's
  order of magnitude; V band alone is about 8.8e9);
* ``A = pi (D/2)^2`` the entrance-pupil area, ``D = f / N`` from the camera's
  focal length and the f-number ``N``;
* ``t`` the exposure, ``QE`` the detector's band-averaged quantum efficiency
  and ``T`` the optics' transmission;
* ``c(B-V)`` the colour term (instrumental - Hp) of a blackbody of the star's
  B-V through the QE table :attr:`Photometry.qe_curve` and the Hp passband
  (:mod:`startrack.render.colour`), zero at B-V = 0, so ``QE`` keeps its
  meaning as the scale of an A0 star.  Hp-only photometry (today's
  behaviour, ``colour=False``) leaves it out.

Colour default (``colour="auto"``): on for frames with an observer time (the
real sky: the renderer then also draws the planets, the Moon, stray light),
off otherwise, so frames rendered without a time keep their bytes.
``colour=True`` or ``False`` forces it either way.

Sources given in V (planets, the Moon, the Sun, the Earth) are put on the Hp
scale first, ``Hp = V + (Hp - V)(B-V)`` (:func:`~startrack.render.colour.hp_from_v_mag`).

For the seed sensor (f = 43.3 mm, f/2, D = 21.65 mm, A = 3.68e-4 m^2), 0.1 s,
QE 0.6 and T 0.8, a magnitude-0 star gives 3.36e5 e-, Hp 5 gives 3.4e3 e-
and Hp 8 gives 212 e-; with colour a B-V = 1.0 star of the same Hp gives
1.33x that (c = -0.31 mag through the default QE).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.render.colour import QuantumEfficiency, electron_factor, hp_from_v_mag

__all__ = ["COLOUR_MODES", "ZERO_POINT_PHOTONS_PER_S_M2", "Photometry"]

#: Photons s^-1 m^-2 from a magnitude-0 star over a silicon band (conventions).
ZERO_POINT_PHOTONS_PER_S_M2 = 1.9e10
#: Values of :attr:`Photometry.colour`.
COLOUR_MODES = ("auto", True, False)


@dataclass(frozen=True, kw_only=True)
class Photometry:
    """Photometric model of the optics + detector (immutable).

    Parameters
    ----------
    zero_point_photons_per_s_m2 : float
        Photon flux of a magnitude-0 star, photons s^-1 m^-2 (default 1.9e10,
        the project convention for a silicon band).
    f_number : float
        Focal ratio N; the aperture diameter is ``f_mm / N`` (default 2.0,
        the seed sensor's f/2 lens).
    quantum_efficiency : float
        Band-averaged QE of the detector, in (0, 1] (default 0.6, typical of a
        front-illuminated CMOS sensor over 400-900 nm): the scale of an A0
        (B-V = 0) star.
    transmission : float
        Throughput of the optics (lens, filter, window), in (0, 1]
        (default 0.8).
    colour : {"auto", True, False}
        Star colours through :attr:`qe_curve`: True always, False never
        (Hp-only photometry), ``"auto"`` (default) when the frame has an
        observer time.
    qe_curve : QuantumEfficiency
        QE against wavelength (default
        :meth:`QuantumEfficiency.front_illuminated_cmos`); only its shape
        matters (the colour term is zero at B-V = 0).
    """

    zero_point_photons_per_s_m2: float = ZERO_POINT_PHOTONS_PER_S_M2
    f_number: float = 2.0
    quantum_efficiency: float = 0.6
    transmission: float = 0.8
    colour: bool | str = "auto"
    qe_curve: QuantumEfficiency = field(default_factory=QuantumEfficiency)

    def __post_init__(self) -> None:
        for name in ("zero_point_photons_per_s_m2", "f_number"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value <= 0:
                raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")
            object.__setattr__(self, name, value)
        for name in ("quantum_efficiency", "transmission"):
            value = float(getattr(self, name))
            if not 0 < value <= 1:
                raise ConfigError(f"{name} must be within (0, 1], got {value!r}")
            object.__setattr__(self, name, value)
        if isinstance(self.colour, (bool, np.bool_)):
            object.__setattr__(self, "colour", bool(self.colour))
        elif self.colour != "auto":
            raise ConfigError(f"colour must be 'auto', True or False, got {self.colour!r}")
        if not isinstance(self.qe_curve, QuantumEfficiency):
            raise ConfigError(
                f"qe_curve must be a QuantumEfficiency, got {type(self.qe_curve).__name__}"
            )

    def replace(self, **changes: Any) -> Photometry:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def uses_colour(self, *, real_sky: bool) -> bool:
        """Whether star colours apply, for a frame with (``real_sky``) or without a time."""
        return real_sky if self.colour == "auto" else bool(self.colour)

    def aperture_area_m2(self, f_mm: float) -> float:
        """Entrance-pupil area ``pi (f / 2N)^2`` for a focal length ``f_mm``, m^2."""
        diameter_m = f_mm / self.f_number * 1e-3
        return math.pi * diameter_m**2 / 4.0

    def electrons(
        self,
        mag: ArrayLike,
        *,
        f_mm: float,
        exposure_s: float,
        bv_mag: ArrayLike | None = None,
        real_sky: bool = False,
    ) -> NDArray:
        """Expected photoelectrons of stars of magnitude ``mag`` in one exposure.

        Parameters
        ----------
        mag : array_like
            Magnitudes (Hp), mag.
        f_mm : float
            Focal length, mm (with :attr:`f_number` it sets the aperture).
        exposure_s : float
            Exposure time, s (>= 0).
        bv_mag : array_like, optional
            B-V of each star, mag (NaN: unknown, no colour term).  Without
            it, or when :meth:`uses_colour` is False, Hp-only photometry.
        real_sky : bool
            The frame has an observer time (turns ``colour="auto"`` on).

        Returns
        -------
        ndarray
            Electrons (e-), same shape as ``mag``.
        """
        if not math.isfinite(exposure_s) or exposure_s < 0:
            raise ConfigError(f"exposure_s must be finite and >= 0, got {exposure_s!r}")
        rate = (
            self.zero_point_photons_per_s_m2
            * self.aperture_area_m2(f_mm)
            * self.quantum_efficiency
            * self.transmission
        )
        out = rate * exposure_s * 10.0 ** (-0.4 * np.asarray(mag, dtype=np.float64))
        if bv_mag is not None and self.uses_colour(real_sky=real_sky):
            out = out * electron_factor(bv_mag, qe=self.qe_curve)
        return out

    def v_source_electrons(
        self,
        v_mag: ArrayLike,
        bv_mag: ArrayLike,
        *,
        f_mm: float,
        exposure_s: float,
        real_sky: bool = True,
    ) -> NDArray:
        """Electrons of sources given by their V magnitude and B-V (planets, Moon, Earth)."""
        hp = hp_from_v_mag(v_mag, bv_mag)
        return self.electrons(
            hp, f_mm=f_mm, exposure_s=exposure_s, bv_mag=bv_mag, real_sky=real_sky
        )

    def band_factor(self, bv_mag: ArrayLike, *, real_sky: bool = True) -> NDArray:
        """Electrons per photon of a V-band source relative to the zero point's photons.

        ``10^(-0.4 ((Hp - V) + c))`` times ``QE`` (``c`` only with colour):
        multiply a V-band photon irradiance (``F0 10^(-0.4 V)``) by it and by
        an area and time to get electrons.  The stray light uses it.
        """
        hp_minus_v = hp_from_v_mag(0.0, bv_mag)
        factor = 10.0 ** (-0.4 * hp_minus_v) * self.quantum_efficiency
        if self.uses_colour(real_sky=real_sky):
            factor = factor * electron_factor(bv_mag, qe=self.qe_curve)
        return np.asarray(factor, dtype=np.float64)
