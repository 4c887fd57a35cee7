"""Settings of the star identification (one frozen object instead of many keywords)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from startrack.errors import ConfigError

__all__ = ["IdentifyConfig"]


@dataclass(frozen=True, kw_only=True)
class IdentifyConfig:
    """Tolerances and limits of :func:`startrack.identify.identify`.

    Parameters
    ----------
    n_pattern_stars : int
        Brightest centroids that form triangles and 4-star patterns (lost-in-space).
    max_search_centroids : int
        Brightest centroids used to find and verify an attitude; the others
        (faint stars, noise, hot pixels) are matched only once it is found.
        Verifying against hundreds of faint detections makes chance
        coincidences, and so the false-match bound, much larger (0: all).
    default_sigma_px : float
        Centroid uncertainty used when the input gives none, px.
    n_sigma : float
        Side-match and verification tolerances are ``n_sigma`` standard deviations.
    model_error_px : float
        Camera-model error (unmodelled distortion) allowed for a camera
        taken as calibrated, px.
    focal_uncertainty : float
        Relative focal-length uncertainty of a camera taken as calibrated.
    fallback_focal_uncertainty : float
        Relative focal-length uncertainty searched by the plate-scale stage
        (the scale-free pattern hash), run when the first triangles of the
        calibrated stage find nothing (0 disables it; a camera model without a
        focal length never runs it).
    fallback_principal_point_px : float
        Principal-point uncertainty of the plate-scale (and blind) stage, px.
    fallback_model_error_px : float
        Camera-model error of the plate-scale (and blind) stage, px.
    max_false_match_probability : float
        Accept a solution only if its false-match probability bound is below this.
    min_verified_stars : int
        Centroids besides the triangle that must land on catalog stars.
    final_gate_sigma : float
        Final pair gate: residual below ``final_gate_sigma`` standard deviations.
    mag_tolerance_mag : float
        Reject a pair whose catalog magnitude differs from the photometric
        estimate (zero point from the matches) by more than this floor or 3
        robust standard deviations of the differences, whichever is larger, mag
        (inf: off).
    fit_focal : bool or None
        Estimate the plate scale with the attitude; None: only in the
        plate-scale stage or when ``focal_uncertainty > 0.002``.  True is
        refused for a camera model without a focal length.
    max_candidates_per_triangle : int
        Catalog triangles verified per image triangle (best consistency first).
    max_verifications_per_triangle : int
        Candidates (most pyramid stars first) fully verified per image triangle.
    max_hypotheses : int
        Work bound: stop after this many catalog triangles (deterministic,
        unlike a timeout).
    max_time_s : float
        Wall-time guard for hopeless inputs (the work bound is the primary limit).
    tracking_gate_sigma : float
        Tracking: search radius is this many prior sigmas.
    """

    n_pattern_stars: int = 12
    max_search_centroids: int = 40
    default_sigma_px: float = 0.5
    n_sigma: float = 3.0
    model_error_px: float = 0.5
    focal_uncertainty: float = 0.001
    fallback_focal_uncertainty: float = 0.1
    fallback_principal_point_px: float = 25.0
    fallback_model_error_px: float = 2.0
    max_false_match_probability: float = 1e-6
    min_verified_stars: int = 2
    final_gate_sigma: float = 2.5
    mag_tolerance_mag: float = 0.5
    fit_focal: bool | None = None
    max_candidates_per_triangle: int = 2000
    max_verifications_per_triangle: int = 5
    max_hypotheses: int = 100_000
    max_time_s: float = 5.0
    tracking_gate_sigma: float = 3.0

    def __post_init__(self) -> None:
        if self.max_search_centroids != 0 and self.max_search_centroids < self.n_pattern_stars:
            raise ConfigError(
                f"max_search_centroids must be 0 (all) or >= n_pattern_stars "
                f"({self.n_pattern_stars}), got {self.max_search_centroids}"
            )
        if self.n_pattern_stars < 3:
            raise ConfigError(f"n_pattern_stars must be >= 3, got {self.n_pattern_stars}")
        for name in (
            "default_sigma_px",
            "n_sigma",
            "final_gate_sigma",
            "max_false_match_probability",
            "tracking_gate_sigma",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in (
            "model_error_px",
            "focal_uncertainty",
            "fallback_focal_uncertainty",
            "fallback_principal_point_px",
            "fallback_model_error_px",
        ):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.focal_uncertainty < 0.5 or not 0 <= self.fallback_focal_uncertainty < 0.5:
            raise ConfigError("focal uncertainties must be within [0, 0.5)")

    def replace(self, **changes: Any) -> IdentifyConfig:
        """A copy with some settings changed."""
        return replace(self, **changes)
