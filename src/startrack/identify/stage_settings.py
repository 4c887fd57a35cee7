"""The identification kernels' settings arrays of a configuration and stage, memoised.

A sequence passes the same configuration objects frame after frame: each
array is built once per configuration (an ``lru_cache``) and the last call's
arguments are compared first (:func:`last_call`), cheaper than hashing a
frozen dataclass of twenty fields.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from startrack.identify.config import IdentifyConfig
from startrack.identify.solution import CameraGeometry, Stage
from startrack.identify.tracking import tracking_params

__all__ = [
    "cfg_array",
    "final_settings",
    "last_call",
    "stages",
    "track_params",
]


def last_call(fn):
    """``fn`` memoised for its last arguments (before its own ``lru_cache``).

    A sequence passes the same configuration objects frame after frame;
    hashing a frozen dataclass of twenty fields costs more than the call,
    comparing the argument tuple (identity first, element by element) does not.
    """
    last: list = [None, None]

    def call(*args):
        if args == last[0]:
            return last[1]
        out = fn(*args)
        last[0], last[1] = args, out
        return out

    call.__doc__ = fn.__doc__
    return call


@last_call
@lru_cache(maxsize=32)
def stages(cfg: IdentifyConfig, has_focal_length: bool) -> tuple[Stage, Stage]:
    """The calibrated (triangle) and plate-scale (pattern) stages of a configuration."""
    fit_tight = cfg.fit_focal if cfg.fit_focal is not None else cfg.focal_uncertainty > 0.002
    tight = Stage(
        cfg.focal_uncertainty, 0.0, cfg.model_error_px, bool(fit_tight and has_focal_length)
    )
    eps = cfg.fallback_focal_uncertainty if has_focal_length else 0.0
    wide = Stage(eps, cfg.fallback_principal_point_px, cfg.fallback_model_error_px, True)
    return tight, wide


@last_call
@lru_cache(maxsize=32)
def cfg_array(cfg: IdentifyConfig) -> np.ndarray:
    """The kernels' settings array of a configuration (memoised: do not modify)."""
    arr = np.array(
        [
            cfg.n_sigma,
            cfg.max_candidates_per_triangle,
            cfg.max_verifications_per_triangle,
            cfg.max_hypotheses,
            cfg.min_verified_stars,
            cfg.max_false_match_probability,
            cfg.final_gate_sigma,
            cfg.mag_tolerance_mag,
            cfg.tracking_gate_sigma,
        ],
        dtype=np.float64,
    )
    return arr


@last_call
@lru_cache(maxsize=32)
def final_settings(stage: Stage, cfg: IdentifyConfig) -> np.ndarray:
    """:func:`finalize_kernel`'s settings array (memoised: do not modify)."""
    return np.array(
        [stage.model_error_px, cfg.n_sigma, cfg.final_gate_sigma, cfg.mag_tolerance_mag]
    )


# The geometry, configuration, stage and apparent flag of the last tracking call
# and their parameter array: a sequence asks for the same frame after frame.
_LAST_PARAMS: list = [None, None, None, None, None]


def track_params(geo: CameraGeometry, cfg: IdentifyConfig, stage: Stage, apparent: bool):
    """:func:`~startrack.identify.tracking.tracking_params` of a call (memoised by identity)."""
    last = _LAST_PARAMS
    if last[0] is geo and last[1] is cfg and last[2] is stage and last[3] is apparent:
        return last[4]
    params = tracking_params(
        geo.kernel_arrays, stage.array(), cfg_array(cfg), final_settings(stage, cfg),
        fit_focal=stage.fit_focal, n_search=int(cfg.max_search_centroids),
        default_sigma_px=float(cfg.default_sigma_px), want_apparent=apparent,
    )  # fmt: skip
    last[:] = [geo, cfg, stage, apparent, params]
    return params
