"""The JSON sidecar of a frame: its layout, and frames to and from it.

The sidecar layout is a contract read by datasets and outside scripts::

    {"format": "startrack-frame", "version": 1,
     "camera": {camera TOML keys} | null,
     "attitude": {"ra_deg", "dec_deg", "roll_deg", "q_cam_from_icrs_xyzw"} | null,
     "exposure_s", "epoch_jyear", "timestamp", "units", "gain_e_per_adu", "bias_adu",
     "aberration": true | false,                      (rendered frames)
     "observer_bcrs_velocity_km_s": [vx, vy, vz] | null,
     "observer_gcrs_position_km": [x, y, z] | null,
     "observer_gcrs_velocity_km_s": [vx, vy, vz] | null,
     "image": {"file", "format", "shape", "dtype"},
     "stars": [{"hip", "mag", "x_px", "y_px", "electrons", "in_frame", "saturated", ...}]
              | null,
     "meta": {...}}

Keys may be added, none renamed.  NaN is written as ``null`` (JSON
encoding by :func:`startrack.fileio.to_jsonable`).  The ``camera`` object is
the camera's ``to_dict()``: a ``model`` key names its model, and one without
(every sidecar written before other models existed) is ``"pinhole-radial"``.

The observer keys (:data:`OBSERVER_KEYS`, written by
:meth:`startrack.sky.Observer.sidecar_record`) say whether
the truth is apparent (``"aberration": true``: stars drawn where an observer
at ``timestamp`` with that total barycentric velocity, ICRS axes, sees them)
and from where (the spacecraft relative to Earth's centre, GCRS axes); a
frame without them has catalog-direction truth.  In memory they live in
``Frame.meta``; the sidecar holds them at its top level.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import camera_from_dict
from startrack.errors import CameraError, FrameFormatError
from startrack.fileio import to_jsonable
from startrack.frames.frame import STAR_COLUMNS, Frame

__all__ = [
    "OBSERVER_KEYS",
    "SIDECAR_FORMAT",
    "SIDECAR_VERSION",
    "attitude_dict",
    "frame_from_sidecar",
    "frame_to_sidecar",
    "is_startrack_sidecar",
    "sidecar_path",
    "stars_records",
]

#: Marker and version written in every sidecar.
SIDECAR_FORMAT = "startrack-frame"
SIDECAR_VERSION = 1
#: Top-level keys that describe the frame's observer (``Frame.meta`` in memory).
OBSERVER_KEYS = (
    "aberration",
    "observer_bcrs_velocity_km_s",
    "observer_gcrs_position_km",
    "observer_gcrs_velocity_km_s",
)


def sidecar_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of an image file: same directory and stem, suffix ``.json``."""
    return Path(path).with_suffix(".json")


def attitude_dict(rotation: Rotation | None) -> dict[str, Any] | None:
    if rotation is None:
        return None
    from startrack.attitude import to_radec_roll

    ra, dec, roll = to_radec_roll(rotation)
    return {
        "ra_deg": float(ra),
        "dec_deg": float(dec),
        "roll_deg": float(roll),
        "q_cam_from_icrs_xyzw": [float(v) for v in rotation.as_quat()],
    }


def stars_records(stars: Any) -> list[dict[str, Any]] | None:
    if stars is None:
        return None
    names = list(stars.colnames)
    columns = {n: np.asarray(stars[n]).tolist() for n in names}
    return [to_jsonable({n: columns[n][i] for n in names}) for i in range(len(stars))]


def frame_to_sidecar(
    frame: Frame, *, image_file: str | None = None, fmt: str | None = None
) -> dict[str, Any]:
    """The sidecar dict of a frame (see the module docstring for the layout)."""
    meta = dict(frame.meta)
    observer = {k: meta.pop(k) for k in OBSERVER_KEYS if k in meta}
    return to_jsonable(
        {
            "format": SIDECAR_FORMAT,
            "version": SIDECAR_VERSION,
            "camera": None if frame.camera is None else frame.camera.to_dict(),
            "attitude": attitude_dict(frame.attitude),
            "exposure_s": frame.exposure_s,
            "epoch_jyear": frame.epoch_jyear,
            "timestamp": frame.timestamp,
            **observer,
            "units": frame.units,
            "gain_e_per_adu": frame.gain_e_per_adu,
            "bias_adu": frame.bias_adu,
            "image": {
                "file": image_file,
                "format": fmt,
                "shape": list(frame.image.shape),
                "dtype": frame.image.dtype.name,
            },
            "stars": stars_records(frame.stars),
            "meta": meta,
        }
    )


def _stars_from_records(records: list[Mapping[str, Any]]):
    from astropy.table import Table

    names: list[str] = list(STAR_COLUMNS)
    for rec in records:
        for key in rec:
            if key not in names:
                names.append(key)
    table = Table()
    for name in names:
        values = [rec.get(name) for rec in records]
        present = [v for v in values if v is not None]
        if name in ("in_frame", "saturated") or (
            present and all(isinstance(v, bool) for v in present)
        ):
            col = np.array([bool(v) for v in values], dtype=bool)
        elif name == "hip" or (
            present
            and len(present) == len(values)
            and all(isinstance(v, int) and not isinstance(v, bool) for v in present)
        ):
            col = np.array([-1 if v is None else int(v) for v in values], dtype=np.int64)
        elif present and all(isinstance(v, str) for v in present):
            col = np.array(["" if v is None else v for v in values], dtype=str)
        else:
            col = np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)
        table[name] = col
    return table


def frame_from_sidecar(
    data: Mapping[str, Any], image: NDArray, *, source: str = "sidecar"
) -> Frame:
    """A :class:`Frame` from a sidecar dict and the pixels it describes."""
    if not isinstance(data, Mapping):
        raise FrameFormatError(f"{source}: sidecar must be a JSON object")
    camera = None
    if data.get("camera") is not None:
        try:
            camera = camera_from_dict(data["camera"], source=source)
        except CameraError as exc:
            raise FrameFormatError(str(exc)) from None
    attitude = None
    att = data.get("attitude")
    if att is not None:
        try:
            if att.get("q_cam_from_icrs_xyzw") is not None:
                attitude = Rotation.from_quat(np.asarray(att["q_cam_from_icrs_xyzw"], float))
            else:
                from startrack.attitude import from_radec_roll

                attitude = from_radec_roll(att["ra_deg"], att["dec_deg"], att["roll_deg"])
        except (KeyError, TypeError, ValueError) as exc:
            raise FrameFormatError(f"{source}: malformed attitude: {exc}") from None
    stars = None
    if data.get("stars") is not None:
        stars = _stars_from_records(data["stars"])
    units = data.get("units") or "adu"  # foreign files: pixel values as the camera gave them
    meta = dict(data.get("meta") or {})
    meta.update({k: data[k] for k in OBSERVER_KEYS if k in data})
    try:
        return Frame(
            image=image,
            units=units,
            exposure_s=data.get("exposure_s"),
            timestamp=data.get("timestamp"),
            epoch_jyear=data.get("epoch_jyear"),
            camera=camera,
            attitude=attitude,
            stars=stars,
            gain_e_per_adu=data.get("gain_e_per_adu"),
            bias_adu=data.get("bias_adu"),
            meta=meta,
        )
    except FrameFormatError as exc:
        raise FrameFormatError(f"{source}: {exc}") from None


def is_startrack_sidecar(data: Any) -> bool:
    """Whether a decoded JSON object is a startrack sidecar (marker, or its known keys)."""
    return isinstance(data, dict) and (
        data.get("format") == SIDECAR_FORMAT
        or {"camera", "attitude", "exposure_s", "stars"} & set(data)
    )
