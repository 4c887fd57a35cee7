"""Photometry: star magnitude -> expected photoelectrons in one exposure.

``electrons = F0 * 10^(-0.4 m) * A * t * QE * T`` with

* ``F0`` the zero point, photons s^-1 m^-2 delivered by a magnitude-0 star over
  a silicon detector's band (``docs/conventions.md``: 1.9e10, Liebe 2002's
  order of magnitude; V band alone is about 8.8e9);
* ``A = pi (D/2)^2`` the entrance-pupil area, ``D = f / N`` from the camera's
  focal length and the f-number ``N``;
* ``t`` the exposure, ``QE`` the detector's band-averaged quantum efficiency
  and ``T`` the optics' transmission.

For the seed sensor (f = 43.3 mm, f/2, D = 21.65 mm, A = 3.68e-4 m^2), 0.1 s,
QE 0.6 and T 0.8, a magnitude-0 star gives 3.36e5 e-, Hp 5 gives 3.4e3 e-
and Hp 8 gives 212 e-.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError

__all__ = ["ZERO_POINT_PHOTONS_PER_S_M2", "Photometry"]

#: Photons s^-1 m^-2 from a magnitude-0 star over a silicon band (conventions).
ZERO_POINT_PHOTONS_PER_S_M2 = 1.9e10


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
        front-illuminated CMOS sensor over 400-900 nm).
    transmission : float
        Throughput of the optics (lens, filter, window), in (0, 1]
        (default 0.8).
    """

    zero_point_photons_per_s_m2: float = ZERO_POINT_PHOTONS_PER_S_M2
    f_number: float = 2.0
    quantum_efficiency: float = 0.6
    transmission: float = 0.8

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

    def replace(self, **changes: Any) -> Photometry:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def aperture_area_m2(self, f_mm: float) -> float:
        """Entrance-pupil area ``pi (f / 2N)^2`` for a focal length ``f_mm``, m^2."""
        diameter_m = f_mm / self.f_number * 1e-3
        return math.pi * diameter_m**2 / 4.0

    def electrons(self, mag: ArrayLike, *, f_mm: float, exposure_s: float) -> NDArray:
        """Expected photoelectrons of stars of magnitude ``mag`` in one exposure.

        Parameters
        ----------
        mag : array_like
            Magnitudes (Hp), mag.
        f_mm : float
            Focal length, mm (with :attr:`f_number` it sets the aperture).
        exposure_s : float
            Exposure time, s (>= 0).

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
        return rate * exposure_s * 10.0 ** (-0.4 * np.asarray(mag, dtype=np.float64))
