"""Build :class:`startrack.frames.Frame` objects from what a source knows.

``startrack.frames`` owns the ``Frame`` type.  Sources build frames through
:func:`make_frame`, which passes the fields that ``Frame`` declares and puts
anything else into ``meta``; and the time helpers convert between the
protocol's Unix microseconds, ISO-8601 strings and Julian epochs.
"""

from __future__ import annotations

import dataclasses
import math
from datetime import datetime, timezone
from typing import Any

__all__ = ["iso_utc", "jyear_from_unix", "make_frame", "unix_from_iso"]


def make_frame(**fields: Any):
    """A ``Frame`` with the given fields; fields the class lacks go into ``meta``."""
    from startrack.frames import Frame as cls

    names = {f.name for f in dataclasses.fields(cls)}
    meta = dict(fields.pop("meta", None) or {})
    kwargs = {}
    for key, value in fields.items():
        if key in names:
            kwargs[key] = value
        elif value is not None:
            meta[key] = value
    if "meta" in names:
        kwargs["meta"] = meta
    return cls(**kwargs)


def iso_utc(unix_s: float) -> str:
    """ISO-8601 UTC with microseconds and a ``Z``, from seconds since 1970."""
    dt = datetime.fromtimestamp(unix_s, tz=timezone.utc)
    return dt.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def jyear_from_unix(unix_s: float) -> float:
    """Julian epoch of a UTC instant.

    ``J = 2000 + (JD - 2451545) / 365.25``; the UTC-TT offset (69 s) is ignored:
    2e-6 yr, far below what proper motion can resolve.
    """
    if not math.isfinite(unix_s):
        raise ValueError(f"timestamp must be finite, got {unix_s}")
    jd = unix_s / 86400.0 + 2440587.5
    return 2000.0 + (jd - 2451545.0) / 365.25


def unix_from_iso(text: str) -> float:
    """Seconds since 1970 of an ISO-8601 string (UTC when no offset is given)."""
    t = text.strip()
    if t.endswith("Z"):
        t = t[:-1] + "+00:00"
    dt = datetime.fromisoformat(t)
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()
