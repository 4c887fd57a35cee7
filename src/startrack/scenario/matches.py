"""The identified stars of a scenario's frames, for on-orbit calibration.

The calibrators' own :class:`~startrack.calibrate.onorbit.Matches`, gathered
chunk by chunk (with the apparent directions identification matched when
the frames had an observer) and joined.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["concat_matches", "matches_of"]


def matches_of(rows: list[tuple[int, Any]]) -> Any:
    """Calibration :class:`~startrack.calibrate.onorbit.Matches` of ``(frame, Identification)``.

    With the apparent directions the identification matched, when it had an
    observer (the calibrators then fit those).  None for no rows.
    """
    from startrack.calibrate.onorbit import Matches

    rows = [(i, r) for i, r in rows if r.n_matches]
    if not rows:
        return None
    apparent = all(r.observer is not None for _, r in rows)
    return Matches(
        frame=np.concatenate([np.full(r.n_matches, i, np.int64) for i, r in rows]),
        hip=np.concatenate([r.hip for _, r in rows]),
        x_px=np.concatenate([r.x_px for _, r in rows]),
        y_px=np.concatenate([r.y_px for _, r in rows]),
        sigma_px=np.maximum(np.concatenate([r.sigma_px for _, r in rows]), 1e-6),
        u_icrs=np.concatenate([r.icrs_vectors for _, r in rows]),
        u_app=np.concatenate([r.apparent_vectors for _, r in rows]) if apparent else None,
    )


def concat_matches(parts: list[Any]) -> Any:
    """One :class:`~startrack.calibrate.onorbit.Matches` of the chunks' (None: none at all)."""
    from startrack.calibrate.onorbit import Matches

    parts = [p for p in parts if p is not None and len(p)]
    return Matches.concatenate(parts) if parts else None
