"""Digital twin of a real frame (``startrack twin``): measure it, render it again, compare.

:func:`digital_twin` (:mod:`.build`) measures a real frame's sensor from its
background (:mod:`.sensor`: gain by photon transfer, bias and read noise,
sky, gradient and vignetting), its stars (:mod:`.measure`: attitude,
identified stars, zero point and colour term, PSF width), renders the same
field with those parameters (the catalog to its limit, plus the stars
beyond it: the frame's own unmatched detections, :mod:`.scene`, or stars
fainter than its completeness from :mod:`.faint` with the counts and the
Hipparcos survey limits of :mod:`.starcounts`) and measures the twin the
same way; :mod:`.plots` draws the side-by-side comparison.  See ``docs/twin.md``.
"""

from startrack.twin.build import DEFAULT_EXPOSURE_S, Twin, TwinConfig, digital_twin
from startrack.twin.measure import FrameMeasurement, ZeroPoint, fit_zero_point, measure_frame
from startrack.twin.sensor import (
    BackgroundShape,
    NoiseModel,
    PhotonTransfer,
    fit_background_shape,
    noise_model,
    photon_transfer,
    photon_transfer_of_images,
)

__all__ = [
    "DEFAULT_EXPOSURE_S",
    "BackgroundShape",
    "FrameMeasurement",
    "NoiseModel",
    "PhotonTransfer",
    "Twin",
    "TwinConfig",
    "ZeroPoint",
    "digital_twin",
    "fit_background_shape",
    "fit_zero_point",
    "measure_frame",
    "noise_model",
    "photon_transfer",
    "photon_transfer_of_images",
]
