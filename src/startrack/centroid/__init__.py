"""Star detection and sub-pixel centroiding (``startrack.centroid``).

Entry point: :func:`find_stars` (background -> detection -> centroids), which
returns an astropy Table sorted by flux with columns ``x_px, y_px, flux,
background, width_px, snr, sigma_px, flags, peak_adu, area_px``.  ``flags`` is
a bitmask of the ``FLAG_*`` constants.  Also: the building blocks
(:func:`estimate_background`, :func:`detect_sources`, the four methods),
:func:`measure_stars` at known positions, the Cramer-Rao bound
:func:`crb_position` and :func:`match_to_truth` for tests and benchmarks.
See ``docs/centroid.md``.
"""

from startrack.centroid import flags
from startrack.centroid.background import Background, apply_dark_flat, estimate_background
from startrack.centroid.core import COLUMNS, empty_table, find_stars, measure_stars, to_luminance
from startrack.centroid.crb import crb_position, thompson_sigma_px
from startrack.centroid.detect import Detections, detect_sources
from startrack.centroid.flags import *  # noqa: F403  (every FLAG_* and flag_names)
from startrack.centroid.io import read_image, read_stars, write_stars
from startrack.centroid.match import TruthMatch, match_to_truth, truth_snr
from startrack.centroid.methods import METHODS

__all__ = [
    *flags.__all__,
    "COLUMNS",
    "METHODS",
    "Background",
    "Detections",
    "TruthMatch",
    "apply_dark_flat",
    "crb_position",
    "detect_sources",
    "empty_table",
    "estimate_background",
    "find_stars",
    "match_to_truth",
    "measure_stars",
    "read_image",
    "read_stars",
    "thompson_sigma_px",
    "to_luminance",
    "truth_snr",
    "write_stars",
]
