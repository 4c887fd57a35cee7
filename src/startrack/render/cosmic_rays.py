"""Cosmic-ray hits: straight tracks of deposited charge, Poisson in number.

Hits arrive at ``rate * area * exposure`` (Poisson), start uniformly over the
detector, run in a uniform direction for an exponentially distributed
projected length, and deposit ``cosmic_ray_e_per_px`` per pixel of track
(by 0.25 px steps: charge ~ path length inside each pixel).  The deposits
are added without shot noise and saturate at the full well.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from startrack.render.detector import Detector

__all__ = ["cosmic_rays", "public_records"]


def cosmic_rays(
    det: Detector, shape: tuple[int, int], exposure_s: float, rng: np.random.Generator
) -> list[dict[str, Any]]:
    """The hits of one exposure: track records, with the private ``_idx`` (flat
    pixel indices) and ``_e`` (electrons per pixel) the read-out adds."""
    rate = det.cosmic_ray_rate_per_cm2_per_s
    if rate <= 0:
        return []
    h, w = shape
    area_cm2 = h * w * (det.pitch_mm * 0.1) ** 2
    n_hits = int(rng.poisson(rate * area_cm2 * exposure_s))
    hits = []
    for _ in range(n_hits):
        x0, y0 = rng.uniform(-0.5, w - 0.5), rng.uniform(-0.5, h - 0.5)
        length = rng.exponential(det.cosmic_ray_mean_length_px)
        angle = rng.uniform(0, 2 * math.pi)
        n_steps = max(1, math.ceil(length / 0.25))
        t = (np.arange(n_steps) + 0.5) / n_steps * length
        xs = np.clip(np.rint(x0 + t * math.cos(angle)), 0, w - 1).astype(np.intp)
        ys = np.clip(np.rint(y0 + t * math.sin(angle)), 0, h - 1).astype(np.intp)
        flat = ys * w + xs
        # Charge per pixel ~ path length inside it (0.25 px steps), at least
        # one pixel's worth for a track that stops in its first pixel.
        uniq, counts = np.unique(flat, return_counts=True)
        e = counts * (max(length, 1.0) / n_steps) * det.cosmic_ray_e_per_px
        hits.append(
            {
                "x_px": float(x0),
                "y_px": float(y0),
                "length_px": float(length),
                "angle_deg": math.degrees(angle),
                "electrons": float(e.sum()),
                "_idx": uniq,
                "_e": e,
            }
        )
    return hits


def public_records(hits: list[dict[str, Any]]) -> list[dict[str, float]]:
    """The hits without their private pixel arrays (for the frame's metadata)."""
    return [{k: v for k, v in c.items() if not k.startswith("_")} for c in hits]
