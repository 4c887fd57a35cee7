"""The analogue-to-digital converter: charge (e-) to output codes.

``DN = floor(Q / gain + bias + 1/2)`` clipped to ``[0, 2^bits - 1]``, i.e.
rounding to the nearest code; without an ADC (``adc_bits=None``) the output
is float32 electrons.  The read-out works in *output units*
``out = Q * scale + offset`` and truncates at the end (truncation of a
non-negative value is ``floor``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from startrack.render.detector import Detector

__all__ = ["AdcTransfer"]


@dataclass(frozen=True)
class AdcTransfer:
    """Charge to output units, ``out = Q * scale + offset``, and the digitisation.

    Attributes
    ----------
    scale : float
        Output units per electron (``1 / gain``; 1 without ADC).
    offset : float
        ``bias + 1/2`` ADU (the half makes truncation round); 0 without ADC.
    max_code : int or None
        Largest output code ``2^bits - 1``; None without ADC.
    dtype : numpy.dtype
        Output type: uint8 (<= 8 bits), uint16, or float32 without ADC.
    """

    scale: float
    offset: float
    max_code: int | None
    dtype: np.dtype

    @classmethod
    def of(cls, detector: Detector) -> AdcTransfer:
        """The transfer of a detector's gain, bias and ADC resolution."""
        if detector.adc_bits is None:
            return cls(1.0, 0.0, None, np.dtype(np.float32))
        return cls(
            1.0 / detector.gain_e_per_adu,
            detector.bias_adu + 0.5,
            (1 << detector.adc_bits) - 1,
            np.dtype(np.uint8 if detector.adc_bits <= 8 else np.uint16),
        )

    @property
    def digital(self) -> bool:
        """Whether the output is ADU codes (else float32 electrons)."""
        return self.max_code is not None

    @property
    def units(self) -> str:
        return "adu" if self.digital else "electron"

    def level(self, charge_e: float | None) -> np.float32 | None:
        """A charge level (e.g. the full well) in output units, float32 (None passes)."""
        return None if charge_e is None else np.float32(charge_e * self.scale + self.offset)

    def digitise(self, out: NDArray[np.float32]) -> NDArray:
        """Output-unit values (modified in place) to the output image."""
        if not self.digital:
            return out
        np.clip(out, 0, self.max_code, out=out)
        return out.astype(self.dtype)

    def digitise_into(self, values: NDArray[np.float32], out: NDArray) -> None:
        """Output-unit values written into ``out`` (a block of the output image)."""
        if self.digital:
            np.clip(values, 0, self.max_code, out=out, casting="unsafe")  # truncation = floor
        else:
            out[...] = values

    def codes(self, values: NDArray[np.float64]) -> NDArray[np.float64]:
        """Output-unit values to codes (float64 ``floor``), for single pixels."""
        return np.floor(np.clip(values, 0, self.max_code)) if self.digital else values
