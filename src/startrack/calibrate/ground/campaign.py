"""Campaign planning: accuracy of each procedure against positions, frames and method.

Monte Carlo over independent trials (point-level sensor by default) so an
engineer can see, before touching hardware, what a campaign of so many
positions x frames buys.  Each row also carries the analytic expectation
where one exists (circle centre: :func:`expected_centre_sigma_px`, radial
RMS = sqrt(2) x per axis).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from startrack.calibrate.ground.principal_point import (
    principal_point_circle,
    principal_point_shrinking,
)
from startrack.calibrate.ground.sequence import GroundConfig

__all__ = ["expected_centre_sigma_px", "focal_length_campaign", "principal_point_campaign"]


def expected_centre_sigma_px(
    cfg: GroundConfig, *, n_positions: int, n_frames: int, cone_angle_deg: float = 5.0
) -> float:
    """Expected per-axis error of the circle-fit centre, px.

    Per point and axis: centroid noise ``sigma^2 / K`` plus the turntable's
    per-position errors (roll-axis wobble ``f w / p`` on both axes, azimuth
    error ``f e / p`` radially and roll error ``R e`` tangentially, half of
    each per axis); a circle's centre then has ``s * sqrt(2 / N)``.  The
    mounting misalignment ``m`` (boresight vs roll axis) adds a fixed
    ``f tan(m) / p`` that no averaging removes.
    """
    scale = cfg.truth.f_mm / cfg.truth.pitch_mm / 206264.806
    radius_px = cfg.truth.f_mm * math.tan(math.radians(cone_angle_deg)) / cfg.truth.pitch_mm
    per_point = (
        cfg.sigma_px**2 / n_frames
        + (scale * cfg.wobble_arcsec) ** 2
        + 0.5 * (scale * cfg.angle_error_arcsec) ** 2
        + 0.5 * (radius_px * cfg.angle_error_arcsec / 206264.806) ** 2
    )
    return math.sqrt(per_point * 2.0 / n_positions + (scale * cfg.misalignment_arcsec) ** 2)


def _progress(iterable, *, total: int, enabled: bool, desc: str):
    if not enabled:
        return iterable
    import sys

    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, disable=not sys.stderr.isatty())


def principal_point_campaign(
    cfg: GroundConfig,
    *,
    n_positions: Sequence[int] = (8, 12, 18, 36, 72),
    n_frames: Sequence[int] = (1, 3, 10, 30),
    trials: int = 20,
    methods: Sequence[str] = ("circle", "shrinking"),
) -> list[dict]:
    """RMS principal-point error (px, radial) per method, positions and frames.

    Parameters
    ----------
    cfg : GroundConfig
        Truth, noise and turntable settings (``seed`` seeds the trials).
    n_positions, n_frames : sequence of int
        Grid of campaign sizes (the shrinking circle uses 4 positions per
        revolution whatever ``n_positions`` says; it is run once per ``n_frames``).
    trials : int
        Monte Carlo trials per cell.
    methods : sequence of str
        ``"circle"`` and/or ``"shrinking"``.
    """
    truth = np.array(cfg.truth.principal_point_px)
    rows = []
    cells = [
        (m, n, k)
        for m in methods
        for k in n_frames
        for n in (n_positions if m == "circle" else (4,))
    ]
    seeds = np.random.SeedSequence(cfg.seed).spawn(len(cells))
    for (method, n, k), ss in _progress(
        zip(cells, seeds, strict=True),
        total=len(cells),
        enabled=cfg.progress,
        desc="principal point",
    ):
        errs, images = [], []
        for child in ss.spawn(trials):
            rng = np.random.default_rng(child)
            setup = cfg.lab(rng)
            if method == "circle":
                r = principal_point_circle(
                    setup, cone_angles_deg=cfg.cone_angles_deg, n_positions=n, n_frames=k, rng=rng
                )
            else:
                r = principal_point_shrinking(setup, n_frames=k, rng=rng)
            errs.append(np.hypot(r.x_px - truth[0], r.y_px - truth[1]))
            images.append(r.n_images)
        predicted = (
            math.sqrt(2.0)
            * expected_centre_sigma_px(
                cfg, n_positions=n, n_frames=k, cone_angle_deg=cfg.cone_angles_deg[0]
            )
            if method == "circle"
            else math.nan
        )
        rows.append(
            {
                "method": method,
                "positions": n,
                "frames": k,
                "images": float(np.median(images)),
                "rms_error_px": float(np.sqrt(np.mean(np.square(errs)))),
                "predicted_px": predicted,
            }
        )
    return rows


def focal_length_campaign(
    cfg: GroundConfig,
    *,
    n_pointings: Sequence[int] = (10, 25, 50, 100),
    n_frames: Sequence[int] = (1, 10),
    trials: int = 8,
) -> list[dict]:
    """RMS focal-length error (mm) against night-sky pointings and frames per pointing."""
    from startrack.calibrate.ground.equipment import PointMeasure
    from startrack.calibrate.ground.focal_length import fit_focal_length
    from startrack.calibrate.ground.sky import observe_night_sky
    from startrack.catalog import Catalog

    cat = Catalog.load(mag_limit=cfg.mag_limit)
    start = cfg.initial_camera.replace(x0_mm=cfg.truth.x0_mm, y0_mm=cfg.truth.y0_mm)
    rows = []
    cells = [(p, k) for k in n_frames for p in n_pointings]
    seeds = np.random.SeedSequence(cfg.seed + 1).spawn(len(cells))
    for (p, k), ss in _progress(
        zip(cells, seeds, strict=True), total=len(cells), enabled=cfg.progress, desc="focal length"
    ):
        errs, sig = [], []
        for child in ss.spawn(trials):
            rng = np.random.default_rng(child)
            obs = observe_night_sky(
                PointMeasure(camera=cfg.truth, sigma_px=cfg.sigma_px),
                cat,
                n_pointings=p,
                n_frames=k,
                mag_limit=cfg.mag_limit,
                rng=rng,
            )
            res = fit_focal_length(obs, camera=start, max_radius_px=cfg.focal_radius_px)
            errs.append(res.f_mm - cfg.truth.f_mm)
            sig.append(res.sigma["f_mm"])
        rows.append(
            {
                "pointings": p,
                "frames": k,
                "rms_error_mm": float(np.sqrt(np.mean(np.square(errs)))),
                "mean_error_mm": float(np.mean(errs)),
                "median_sigma_mm": float(np.median(sig)),
            }
        )
    return rows


def with_noise(cfg: GroundConfig, sigma_px: float) -> GroundConfig:
    """A copy of ``cfg`` with another centroid noise."""
    return dataclasses.replace(cfg, sigma_px=sigma_px)
