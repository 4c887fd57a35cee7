"""Star identification: centroids -> catalog stars -> attitude.

Lost-in-space by the triangle method over a k-vector pair database (with a
pyramid check, verification and a bounded false-match probability), tracking
from a prior attitude, and support for an uncalibrated camera (the plate scale
is estimated).  See ``docs/identify.md``.
"""

from startrack.identify.config import IdentifyConfig
from startrack.identify.core import default_database, identify
from startrack.identify.database import PairDatabase, default_mag_limit, default_max_separation_deg
from startrack.identify.matching import false_match_probability
from startrack.identify.result import STATUSES, Identification

__all__ = [
    "STATUSES",
    "Identification",
    "IdentifyConfig",
    "PairDatabase",
    "default_database",
    "default_mag_limit",
    "default_max_separation_deg",
    "false_match_probability",
    "identify",
]
