"""Star identification: centroids -> catalog stars -> attitude.

Lost-in-space by the triangle method over a k-vector pair database (with a
pyramid check, verification and a bounded false-match probability), a
scale-free 4-star pattern hash for an unknown or uncertain focal length
(:func:`identify_blind` for a field of view known only to lie in a range), and
tracking from a prior attitude.  The search and verification are compiled
(numba).  See ``docs/identify.md``.
"""

from startrack.identify.blind import identify_blind
from startrack.identify.config import IdentifyConfig
from startrack.identify.core import default_database, default_pattern_database, identify
from startrack.identify.database import PairDatabase, default_mag_limit, default_max_separation_deg
from startrack.identify.patterns import PatternDatabase
from startrack.identify.result import STATUSES, Identification
from startrack.identify.verify import false_match_probability
from startrack.identify.warmup import warmup


def _check_kernel_cache() -> None:
    from startrack.identify import (
        centroid_field,
        database,
        numerics,
        pattern_search,
        patterns,
        skygrid,
        solution,
        tracking,
        triangle,
        verify,
    )
    from startrack.identify.jitcache import invalidate_stale_cache

    modules = [centroid_field, database, numerics, pattern_search, patterns, skygrid]
    modules += [solution, tracking, triangle, verify]
    invalidate_stale_cache(modules, numerics.wahba_matrix)


_check_kernel_cache()

__all__ = [
    "STATUSES",
    "Identification",
    "IdentifyConfig",
    "PairDatabase",
    "PatternDatabase",
    "default_database",
    "default_mag_limit",
    "default_max_separation_deg",
    "default_pattern_database",
    "false_match_probability",
    "identify",
    "identify_blind",
    "warmup",
]
