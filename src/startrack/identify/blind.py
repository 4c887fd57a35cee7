"""Blind identification: a field of view known only to lie in a range.

The plate scale comes from the pattern hash of :mod:`startrack.identify.patterns`;
the search, verification and re-matching are those of :func:`startrack.identify.identify`.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

from startrack.errors import IdentificationError
from startrack.identify.apparent import check_observer, default_catalog
from startrack.identify.centroid_field import CentroidField
from startrack.identify.config import IdentifyConfig
from startrack.identify.core import (
    _DEFAULT_CONFIG,
    _rematch,
    _Search,
    _too_few,
    default_pattern_database,
)
from startrack.identify.patterns import PatternDatabase
from startrack.identify.result import Identification
from startrack.identify.solution import Stage, camera_geometry, to_identification

if TYPE_CHECKING:
    from startrack.catalog import Catalog
    from startrack.sky import Observer

__all__ = ["identify_blind"]


def identify_blind(
    centroids: Any,
    *,
    width_px: int,
    height_px: int,
    fov_range_deg: tuple[float, float],
    patterns: PatternDatabase | None = None,
    config: IdentifyConfig | None = None,
    observer: Observer | None = None,
    catalog: Catalog | None = None,
) -> Identification:
    """Identify an image whose field of view is known only to lie in a range.

    Square pixels and the principal point at the image centre are assumed; the
    pattern hash finds the plate scale, verification uses the catalog stars
    expected in a field of that size (about 35), and the focal length is
    fitted with the attitude.

    Parameters
    ----------
    centroids : astropy.table.Table, mapping or array_like
        As for :func:`identify`.
    width_px, height_px : int
        Image size, px.
    fov_range_deg : (float, float)
        Horizontal field-of-view range, deg (within 0.5-90).
    patterns : PatternDatabase, optional
        Default :func:`default_pattern_database` of the range (built once and cached).
    config : IdentifyConfig, optional
        Tolerances and limits (the plate-scale stage uses its ``fallback_*``
        principal-point and model errors).
    observer, catalog : optional
        As for :func:`identify` (matching against apparent directions).

    Returns
    -------
    Identification
        ``fov_deg`` is the fitted horizontal field of view; ``focal_scale`` is
        relative to the range's geometric-mean field.
    """
    from startrack.camera import Camera

    t0 = time.perf_counter()
    cfg = config if config is not None else _DEFAULT_CONFIG
    lo, hi = (float(v) for v in fov_range_deg)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.5 <= lo <= hi <= 90.0):
        raise IdentificationError(
            f"fov_range_deg must satisfy 0.5 <= LO <= HI <= 90, got {lo:g} {hi:g}"
        )
    field = CentroidField.from_input(centroids, default_sigma_px=cfg.default_sigma_px)
    if field.n < 4:
        return _too_few(field, 4, "a blind solve", t0)
    observer = check_observer(observer)
    t_db = time.perf_counter()
    pdb = patterns if patterns is not None else default_pattern_database(lo, hi)
    if observer is not None and catalog is None:
        catalog = default_catalog()
    t0 += time.perf_counter() - t_db  # one-time loads: not timed
    mid = math.sqrt(lo * hi)
    camera = Camera.from_fov(fov_deg=mid, width_px=width_px, height_px=height_px, pitch_mm=1.0)
    geo = camera_geometry(camera)
    search = _Search.start(field, camera, geo, cfg, t0)
    full_field, field = field, search.field
    tan_mid = math.tan(math.radians(mid) / 2.0)
    k_range = (
        math.tan(math.radians(lo) / 2.0) / tan_mid,
        math.tan(math.radians(hi) / 2.0) / tan_mid,
    )
    stage = Stage(0.0, cfg.fallback_principal_point_px, cfg.fallback_model_error_px, True)
    _, cat = pdb.kernel_arrays
    found = search.patterns(pdb, cat, stage, k_range, mag_auto=True)
    if found is None:
        return search.failure()
    fin, fmp, mag_cut = found
    result = to_identification(
        fin, fmp=fmp, field=field, hip=pdb.hip, vectors=cat[0], geo=geo,
        mode="lost_in_space", t0=search.t0, n_centroids=full_field.n,
    )  # fmt: skip
    matched = field
    if full_field.n > field.n:
        full = _rematch(
            result, full_field, camera, geo, cat, pdb.hip, stage, cfg, search.t0, mag_cut
        )
        matched, result = (full_field if full is not result else field), full
    if observer is not None:
        result = _rematch(
            result, matched, camera, geo, cat, pdb.hip, stage, cfg, search.t0, mag_cut,
            sky=(observer, catalog, None),
        )  # fmt: skip
    return result
