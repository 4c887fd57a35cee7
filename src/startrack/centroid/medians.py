"""The compiled medians of the centroid stage: :mod:`startrack.medians`, re-exported.

The one implementation lives below both the centroiders and identification
(which also uses it); this module keeps the names the centroid code imports.
"""

from __future__ import annotations

from startrack.medians import median, row_medians

__all__ = ["median", "row_medians"]
