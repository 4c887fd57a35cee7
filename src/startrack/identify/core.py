"""Entry points: :func:`identify` (tracking, triangles, patterns) and :func:`identify_blind`."""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from startrack.camera import Camera, is_camera
from startrack.errors import IdentificationError
from startrack.identify.apparent import apparent_catalog, check_observer, default_catalog
from startrack.identify.centroid_field import CentroidField, centroid_columns
from startrack.identify.config import IdentifyConfig
from startrack.identify.database import (
    PairDatabase,
    default_max_separation_deg,
    field_of_view_deg,
)
from startrack.identify.pattern_search import pattern_order, pattern_search, scale_steps
from startrack.identify.patterns import PatternDatabase
from startrack.identify.result import Identification
from startrack.identify.solution import (
    CameraGeometry,
    Stage,
    camera_geometry,
    identified_packed,
    image_context,
    raw_ideal_pixels,
    to_identification,
)
from startrack.identify.stage_settings import cfg_array, final_settings, stages, track_params
from startrack.identify.tracking import _H_CODE, _HEADER, track_frame, tracked_arrays
from startrack.identify.triangle import triangle_order, triangle_search
from startrack.identify.verify import finalize_kernel

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

    from startrack.catalog import Catalog
    from startrack.sky import Observer

__all__ = ["default_database", "default_pattern_database", "identify"]

_DB_CACHE: dict[tuple, PairDatabase] = {}
_PATTERN_CACHE: dict[tuple, PatternDatabase] = {}
# Triangles of the calibrated-camera stage tried before the plate-scale stage:
# a calibrated camera is solved within them almost always.
_TIGHT_FIRST_TRIANGLES = 8
# Triangles / patterns per kernel call between wall-time checks.
_CHUNK = 64
# A calibrated-stage solution matching fewer than this fraction of the stars
# it predicts (or of the centroids, if fewer) is held back for the wide stage.
_MIN_MATCH_FRACTION = 0.3
_EMPTY_I = np.zeros(0, dtype=np.int64)
_EMPTY_F = np.zeros(0)
_F64 = np.dtype(np.float64)
_NO_Q = np.zeros((0, 2))
_NO_V = np.zeros((0, 3))
# Pattern databases cover fields of view on this geometric ladder (deg).
_FOV_LADDER = 1.05
_DEFAULT_CONFIG = IdentifyConfig()


def default_database(
    camera, *, mag_limit: float | None = None, epoch_jyear: float | None = None
) -> PairDatabase:
    """The cached :meth:`PairDatabase.for_camera` database (kept in memory per process)."""
    key = (default_max_separation_deg(camera), mag_limit, epoch_jyear, field_of_view_deg(camera))
    db = _DB_CACHE.get(key)
    if db is None:
        db = PairDatabase.for_camera(camera, mag_limit=mag_limit, epoch_jyear=epoch_jyear)
        if len(_DB_CACHE) > 8:
            _DB_CACHE.clear()
        _DB_CACHE[key] = db
    return db


def default_pattern_database(
    min_fov_deg: float, max_fov_deg: float, *, epoch_jyear: float | None = None
) -> PatternDatabase:
    """The cached :meth:`PatternDatabase.for_fov_range` database (kept in memory per process)."""
    key = (round(min_fov_deg, 1), round(max_fov_deg, 1), epoch_jyear)
    db = _PATTERN_CACHE.get(key)
    if db is None:
        db = PatternDatabase.for_fov_range(min_fov_deg, max_fov_deg, epoch_jyear=epoch_jyear)
        if len(_PATTERN_CACHE) > 4:
            _PATTERN_CACHE.clear()
        _PATTERN_CACHE[key] = db
    return db


def _ladder_range(geo: CameraGeometry, k_range: tuple[float, float]) -> tuple[float, float]:
    """Field-of-view range of a camera's plate-scale stage on a 5 % geometric ladder.

    Widened to the nearest points of ``1.05**n`` deg, so that cameras a few
    percent apart share one pattern database.
    """
    step = math.log(_FOV_LADDER)
    lo = _FOV_LADDER ** math.floor(math.log(geo.fov_deg(k_range[0])) / step + 1e-9)
    hi = _FOV_LADDER ** math.ceil(math.log(geo.fov_deg(k_range[1])) / step - 1e-9)
    return lo, hi


class _Search:
    """State of one identification call shared by its stages."""

    def __init__(
        self, field, camera, geo: CameraGeometry, cfg: IdentifyConfig, t0: float, n_given: int
    ):
        self.field = field
        self.n_given = n_given
        self.camera = camera
        self.geo = geo
        self.cfg = cfg
        self.t0 = t0
        self.img = image_context(field, camera, geo)
        self.cfg_arr = cfg_array(cfg)
        # n_hypotheses, best rejected matches, best rejected fmp, weak matches
        self.state = np.array([0.0, 0.0, 1.0, 0.0])
        self.weak: tuple | None = None
        self.weak_fmp = 1.0

    @classmethod
    def start(cls, field, camera, geo: CameraGeometry, cfg: IdentifyConfig, t0: float):
        """A search over the ``cfg.max_search_centroids`` brightest centroids of ``field``."""
        n_search = cfg.max_search_centroids
        sub = field.brightest(n_search) if n_search and field.n > n_search else field
        return cls(sub, camera, geo, cfg, t0, field.n)

    def out_of_time(self) -> bool:
        return time.perf_counter() - self.t0 > self.cfg.max_time_s

    def finalize(self, cat: tuple, hyp: tuple, stage: Stage, mag_cut: float = np.inf) -> tuple:
        """Refine a verified hypothesis ``(M, k, radius, pair stars, pair centroids, fmp)``."""
        m, k, radius, p_star, p_cen, _ = hyp
        settings = final_settings(stage, self.cfg)
        return finalize_kernel(
            cat, self.img, m, k, radius, p_star, p_cen, stage.fit_focal, settings, mag_cut
        )

    def _weak(self, fin: tuple, fmp: float, stage: Stage) -> bool:
        """Keep a calibrated-stage solution that few expected stars confirm as a last resort.

        Few of the predicted stars agreeing is typical of a wrong plate scale
        matching near the triangle only: the plate-scale stage should look.
        """
        n = fin[3].shape[0]
        if stage.fit_focal or n >= _MIN_MATCH_FRACTION * min(self.field.n, fin[6]):
            return False
        if self.weak is None or n > self.weak[3].shape[0]:
            self.weak, self.weak_fmp = fin, fmp
        return True

    def triangles(self, db: PairDatabase, stage: Stage, start: int, stop: int | None):
        pairs, cat = db.kernel_arrays
        n_pat = min(self.cfg.n_pattern_stars, self.field.n)
        order = triangle_order(n_pat)
        stop = order.shape[0] if stop is None else min(stop, order.shape[0])
        s, skip = start, 0
        st = stage.array()
        while s < stop:
            e = min(stop, s + _CHUNK)
            code, hyp, ti, rank = triangle_search(
                pairs, cat, self.img, n_pat, order, s, e, skip, st, self.cfg_arr, self.state,
                np.inf,
            )  # fmt: skip
            if code == 1:
                fin = self.finalize(cat, hyp, stage)
                if fin[0] and not self._weak(fin, hyp[5], stage):
                    return fin, hyp[5]
                s, skip = ti, rank + 1
                continue
            if code == 2 or self.out_of_time():
                return None
            s, skip = e, 0
        return None

    def patterns(self, pdb: PatternDatabase, cat: tuple, stage: Stage, k_range, *, mag_auto: bool):
        pat, _ = pdb.kernel_arrays
        n_img = min(self.cfg.n_pattern_stars, self.field.n)
        if n_img < 4:
            return None
        combos = pattern_order(n_img)
        steps = scale_steps(k_range[0], k_range[1], self.geo.t_max)
        k_arr = np.array(k_range, dtype=np.float64)
        st = stage.array()
        per_call = max(1, _CHUNK // max(1, steps.shape[0] // 4))
        s, resume = 0, (0, 0)
        while s < combos.shape[0]:
            e = min(combos.shape[0], s + per_call)
            code, hyp, cut, where = pattern_search(
                pat, cat, self.img, n_img, combos, s, resume, e, steps, k_arr, st,
                self.cfg_arr, self.state, mag_auto, np.inf,
            )  # fmt: skip
            if code == 1:
                fin = self.finalize(cat, hyp, stage, cut)
                if fin[0]:
                    return fin, hyp[5], cut
                s, resume = where[0], (where[1], where[2])
                continue
            if code == 2 or self.out_of_time():
                return None
            s, resume = e, (0, 0)
        return None

    def failure(self) -> Identification:
        cfg = self.cfg
        status = "ambiguous" if self.state[1] >= cfg.min_verified_stars else "no_match"
        return Identification(
            status=status,
            n_centroids=self.n_given,
            message=(
                f"no attitude reached false-match probability <= "
                f"{cfg.max_false_match_probability:g} after {int(self.state[0])} "
                "catalog hypotheses"
            ),
            time_ms=(time.perf_counter() - self.t0) * 1e3,
            false_match_probability=float(self.state[2]),
        )


def _track(
    cols: tuple,
    camera,
    geo: CameraGeometry,
    cfg: IdentifyConfig,
    database: PairDatabase,
    prior_m: NDArray,
    sigma_rad: float,
    sky: tuple | None,
    stage: Stage,
    t0: float,
) -> tuple[Identification | None, NDArray | None]:
    """Tracking from the prior, one compiled call: ``(result or None, search state)``.

    :func:`~startrack.identify.tracking.track_frame` on the input columns;
    None when tracking failed (the state then carries its hypotheses) or the
    field has fewer than 3 centroids.
    """  # fmt: skip
    on = None
    if sky is not None:
        # The prior says where the field is: track on the apparent
        # directions of the stars around it (no second refinement), in the
        # tracking catalog's order of stars.
        reach = math.atan(geo.t_max) + cfg.tracking_gate_sigma * sigma_rad
        t_cat, t_hip = database.tracking_stars
        on = apparent_catalog(t_cat, t_hip, prior_m, reach, *sky[:2], frame=sky[2])
    x, y, sigma, flux = cols
    params = track_params(geo, cfg, stage, on is not None)
    q_raw = _NO_Q if geo.inv_aff is not None else raw_ideal_pixels(camera, x, y, geo)
    cat_f, cat_i = database.tracking_catalog
    f = track_frame(
        x, y, _EMPTY_F if sigma is None else sigma, _EMPTY_F if flux is None else flux, q_raw,
        params, prior_m, sigma_rad, _NO_V if on is None else on[0][0],
        _NO_V if on is None else on[1], cat_f, cat_i,
    )  # fmt: skip
    head = f[:_HEADER].tolist()  # Python floats in one call
    if head[_H_CODE] != 1.0:
        return None, (f[:4] if head[_H_CODE] == 2.0 else None)
    return identified_packed(
        m=f[9:18].reshape(3, 3), k=head[5], fmp=head[4],
        packed=(tracked_arrays, (f, on is not None)), n_predicted=int(head[6]),
        n_centroids=int(head[7]), geo=geo, mode="tracking", t0=t0,
        observer=None if on is None else sky[0], observer_frame=None if on is None else sky[2],
        radec_roll=(head[18], head[19], head[20]),
    ), None  # fmt: skip


def _too_few(field: CentroidField, need: int, what: str, t0: float) -> Identification:
    return Identification(
        status="too_few_stars",
        n_centroids=field.n,
        message=f"{field.n} usable centroids; {what} needs at least {need}",
        time_ms=(time.perf_counter() - t0) * 1e3,
    )


def _check_camera(camera) -> None:
    if not is_camera(camera):
        raise IdentificationError(
            f"camera must be a startrack camera model, got {type(camera).__name__}"
        )


# The camera, configuration, database and magnitude limit of the last call and
# their plan: a sequence passes the same objects frame after frame (comparing
# them is cheaper than the checks and lookups they stand for).
_LAST_PLAN: list = [None]


def _plan(camera, cfg: IdentifyConfig, database: PairDatabase | None, mag_limit) -> tuple:
    """``(database, geometry, tight stage, wide stage, database load time s)`` of a call.

    The camera and configuration checks of :func:`identify` run here, once
    per combination (memoised for the last call's objects, by identity).
    """
    # One tuple, read and replaced whole (another thread may call at the same time).
    last = _LAST_PLAN[0]
    if (
        last is not None
        and last[0] is camera
        and last[1] is cfg
        and last[2] is database
        and last[3] == mag_limit
    ):
        return last[4]
    _check_camera(camera)
    if cfg.fit_focal and not isinstance(camera, Camera):
        # Fitting the plate scale changes f_mm, a parameter of the pinhole only:
        # any other model (eq. 2 coefficients) is taken as calibrated.
        raise IdentificationError(
            f"fit_focal needs a 'pinhole-radial' camera (it searches the focal length), "
            f"got a {camera.model!r} one (used at its own scale: fit_focal=None)"
        )
    db, load_s = database, 0.0
    if db is None:
        t_db = time.perf_counter()
        db = default_database(camera, mag_limit=mag_limit)
        load_s = time.perf_counter() - t_db
    geo = camera_geometry(camera)
    tight, wide = stages(cfg, geo.has_focal_length)
    plan = (db, geo, tight, wide, load_s)
    # The next call with the same objects reuses the database loaded here:
    # no load time to discount then.
    _LAST_PLAN[0] = (camera, cfg, database, mag_limit, (db, geo, tight, wide, 0.0))
    return plan


def _prior_matrix(prior) -> NDArray[np.float64]:
    """A prior rotation or (3, 3) matrix as a C-contiguous float64 matrix."""
    if type(prior) is np.ndarray and prior.dtype is _F64 and prior.flags.c_contiguous:
        prior_m = prior
    else:
        prior_m = prior.as_matrix() if hasattr(prior, "as_matrix") else prior
        prior_m = np.ascontiguousarray(prior_m, dtype=np.float64)
    if prior_m.shape != (3, 3):
        raise IdentificationError(
            f"prior must be a Rotation or a (3, 3) matrix, got shape {prior_m.shape}"
        )
    return prior_m


def identify(
    centroids: Any,
    camera,
    *,
    database: PairDatabase | None = None,
    patterns: PatternDatabase | None = None,
    prior: Rotation | NDArray | None = None,
    prior_sigma_deg: float | None = None,
    rng: np.random.Generator | int | None = None,
    config: IdentifyConfig | None = None,
    mag_limit: float | None = None,
    observer: Observer | None = None,
    catalog: Catalog | None = None,
    observer_frame: int | None = None,
) -> Identification:
    """Identify the stars of one image and solve its attitude.

    Parameters
    ----------
    centroids : astropy.table.Table, mapping or array_like
        Columns ``x_px, y_px`` (and optionally ``sigma_px`` in px, ``flux``), or
        an (N, 2) array of ``(x_px, y_px)`` brightest first (an optional third
        column is flux).  With ``flux`` the list is sorted brightest first.
    camera : CameraModel
        Camera model.  A ``Camera`` (pinhole-radial) may be uncalibrated
        (focal length within ``config.fallback_focal_uncertainty``, principal
        point tens of px off): the plate scale is then found by the pattern
        hash and returned as :attr:`Identification.focal_scale`.  Any other
        model (e.g. a ``PolynomialCamera``) is taken as calibrated: no
        plate-scale fit and no plate-scale stage.
    database : PairDatabase, optional
        Pair database; default :func:`default_database` for ``camera``.
    patterns : PatternDatabase, optional
        Pattern database of the plate-scale stage; default
        :func:`default_pattern_database` over the camera's field of view
        +- the fallback focal uncertainty (built on first need).
    prior : Rotation or array_like (3, 3), optional
        Prior ``R_cam_from_icrs`` for tracking (a rotation or its matrix);
        lost-in-space follows on failure.
    prior_sigma_deg : float, optional
        Uncertainty of ``prior``, deg (default 1 deg).
    rng : Generator or int, optional
        Accepted for API uniformity; the search is deterministic.
    config : IdentifyConfig, optional
        Tolerances and limits.
    mag_limit : float, optional
        Magnitude limit of the default database, mag.
    observer : Observer, optional
        When (and from where, moving how) the image was taken: the stars are
        matched against their apparent directions (aberration, parallax,
        light deflection; :mod:`startrack.identify.apparent`) and the attitude
        is reported in ICRS.  Without one, or without its time, catalog
        directions are matched (an attitude off by up to ``v / c``, ~25 arcsec).
    catalog : Catalog, optional
        The databases' source catalog, for the apparent directions (proper
        motion to the observer's epoch, parallax); default Hipparcos-2.
    observer_frame : int, optional
        The entry of ``observer`` this image was taken at, when the observer
        holds one state per frame (a sequence's observer, made once: its
        ephemeris is evaluated for all frames in one call).

    Returns
    -------
    Identification
        ``status`` is ``identified``, ``too_few_stars``, ``no_match`` or ``ambiguous``.
    """
    t0 = time.perf_counter()
    del rng  # deterministic search
    cfg = config if config is not None else _DEFAULT_CONFIG
    cols = centroid_columns(centroids)
    prior_m = None
    if prior is not None:
        sigma_deg = 1.0 if prior_sigma_deg is None else float(prior_sigma_deg)
        if not (math.isfinite(sigma_deg) and sigma_deg > 0):
            raise IdentificationError(f"prior_sigma_deg must be > 0, got {prior_sigma_deg!r}")
        prior_m = _prior_matrix(prior)
    plan = _plan(camera, cfg, database, mag_limit)
    database, geo, tight, wide = plan[0], plan[1], plan[2], plan[3]
    t0 += plan[4]  # loading (or building) the database is a one-time cost: not timed
    if observer is not None or observer_frame is not None:
        observer = check_observer(observer, frame=observer_frame)
    if observer is not None and catalog is None:
        t_cat = time.perf_counter()
        catalog = default_catalog()  # loaded once per process: not timed
        t0 += time.perf_counter() - t_cat
    sky = None if observer is None else (observer, catalog, observer_frame)
    state = None
    if prior_m is not None:
        tracked, state = _track(
            cols, camera, geo, cfg, database, prior_m, math.radians(sigma_deg), sky, tight, t0
        )
        if tracked is not None:
            return tracked
    _, cat = database.kernel_arrays
    field = CentroidField.from_columns(*cols, default_sigma_px=cfg.default_sigma_px)
    if field.n < 3:
        return _too_few(field, 3, "identification", t0)
    search = _Search.start(field, camera, geo, cfg, t0)
    if state is not None:
        # The tracking attempt's hypotheses count against lost-in-space's answer.
        search.state[:] = state
    full_field, field = field, search.field

    def done(fin, fmp, mode, stage, found_on=None) -> Identification:
        """The result; ``found_on = (apparent kernel catalog, its ICRS vectors)`` if so found."""
        on, vectors, seen = cat, cat[0], None
        if found_on is not None:
            on, vectors, seen = found_on[0], found_on[1], observer
        result = to_identification(
            fin, fmp=fmp, field=field, hip=database.hip, vectors=vectors, geo=geo, mode=mode,
            t0=search.t0, n_centroids=full_field.n, apparent=None if seen is None else on[0],
            observer=seen, observer_frame=None if seen is None else observer_frame,
        )  # fmt: skip
        matched = field
        if full_field.n > field.n:
            full = _rematch(
                result, full_field, camera, geo, on, database.hip, stage, cfg, search.t0,
                vectors=vectors,
            )  # fmt: skip
            matched, result = (full_field if full is not result else field), full
        if sky is not None and found_on is None:
            result = _rematch(
                result, matched, camera, geo, cat, database.hip, stage, cfg, search.t0, sky=sky
            )
        return result

    # A calibrated camera is usually solved within the first few triangles; if
    # not, the plate-scale (pattern) stage runs before the rest of the
    # triangles, so a wrong focal length costs little.
    found = search.triangles(database, tight, 0, _TIGHT_FIRST_TRIANGLES)
    if found is not None:
        return done(*found, "lost_in_space", tight)
    eps = wide.focal_uncertainty
    if eps > 0 and not search.out_of_time():
        k_range = (1.0 / (1.0 + eps), 1.0 / (1.0 - eps))
        pdb = patterns
        if pdb is None:
            t_db = time.perf_counter()
            pdb = default_pattern_database(*_ladder_range(geo, k_range))
            search.t0 += time.perf_counter() - t_db
        found = search.patterns(pdb, cat, wide, k_range, mag_auto=False)
        if found is not None:
            return done(found[0], found[1], "lost_in_space", wide)
    if not search.out_of_time() and search.state[0] < cfg.max_hypotheses:
        found = search.triangles(database, tight, _TIGHT_FIRST_TRIANGLES, None)
        if found is not None:
            return done(*found, "lost_in_space", tight)
    if search.weak is not None:
        return done(search.weak, search.weak_fmp, "lost_in_space", tight)
    return search.failure()


def _rematch(
    result: Identification,
    full_field: CentroidField,
    camera,
    geo: CameraGeometry,
    cat: tuple,
    hip: NDArray[np.int64],
    stage: Stage,
    cfg: IdentifyConfig,
    t0: float,
    mag_cut: float = np.inf,
    *,
    vectors: NDArray[np.float64] | None = None,
    sky: tuple | None = None,
) -> Identification:
    """Re-match and refine an attitude against every centroid of ``full_field``.

    ``cat`` is the kernel catalog the result was found on: catalog
    directions, or apparent ones when ``result`` has an observer (then
    ``vectors`` are the same stars' ICRS directions).  Without ``sky``: the attitude was
    found on the brightest centroids, and the faint ones join (the search's
    answer is kept if they lose pairs).  With ``sky = (observer, catalog,
    frame)``: the same against the apparent directions of the database stars
    (:func:`startrack.identify.apparent.apparent_catalog`).
    """
    vectors = cat[0] if vectors is None else vectors
    observer, frame = result.observer, result.observer_frame
    apparent = None if observer is None else cat[0]
    if sky is not None:
        observer, catalog, frame = sky
        cat, vectors = apparent_catalog(
            cat, hip, result.attitude_matrix, math.atan(geo.t_max / result.focal_scale),
            observer, catalog, frame=frame,
        )  # fmt: skip
        apparent = cat[0]
    img = image_context(full_field, camera, geo)
    radius = cfg.n_sigma * math.hypot(float(img[4][4]), stage.model_error_px / cfg.n_sigma)
    settings = final_settings(stage, cfg)
    final = finalize_kernel(
        cat, img, result.attitude_matrix, 1.0 / result.focal_scale, max(radius, 1.0),
        _EMPTY_I, _EMPTY_I, stage.fit_focal, settings, mag_cut,
    )  # fmt: skip
    if sky is None and (not final[0] or final[3].shape[0] < result.n_matches):
        return result
    if not final[0]:
        # A shift of arcseconds cannot lose a solution matched at pixel gates;
        # should it happen, say so rather than report catalog directions as ICRS.
        raise IdentificationError(
            "the solution found on catalog directions did not survive matching at "
            "apparent directions (observer time or velocity wrong?)"
        )
    return to_identification(
        final, fmp=result.false_match_probability, field=full_field, hip=hip,
        vectors=vectors, geo=geo, mode=result.mode, t0=t0, apparent=apparent,
        observer=observer, observer_frame=frame, n_centroids=result.n_centroids,
    )  # fmt: skip
