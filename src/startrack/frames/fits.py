"""FITS frames: the image in the primary HDU, truth in the header, ``STARS`` and ``SIDECAR`` HDUs.

The header holds the camera (``HIERARCH CAM <KEY>``; list parameters such as
a polynomial camera's coefficients as ``HIERARCH CAM KX <k>``), the attitude
(``HIERARCH ATT ...``), ``EXPTIME``, ``DATE-OBS``, ``GAIN`` and a celestial TAN
(-SIP) WCS from :func:`startrack.camera.camera_wcs`, so that
:class:`astropy.wcs.WCS` maps pixels to ICRS.  A binary table ``STARS`` holds
the truth stars and an image HDU ``SIDECAR`` the whole JSON sidecar as UTF-8
bytes, so that a lone FITS file round-trips.  FITS is 1-based:
``CRPIX = x_px + 1``.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from startrack.camera import camera_from_dict, camera_wcs
from startrack.errors import CameraError, FrameFormatError
from startrack.frames.frame import UNITS, Frame
from startrack.frames.sidecar import attitude_dict, stars_records

__all__ = ["header_cards", "read", "sidecar_from_header", "write"]


def _date_obs(frame: Frame) -> str | None:
    if frame.timestamp:
        return str(frame.timestamp).rstrip("Z")
    if frame.epoch_jyear is not None:
        from astropy.time import Time

        return Time(frame.epoch_jyear, format="jyear").utc.isot
    return None


def header_cards(frame: Frame) -> list[tuple[str, Any, str]]:
    """``(keyword, value, comment)`` of the primary header (WCS aside)."""
    cards: list[tuple[str, Any, str]] = [("BUNIT", frame.units, "image unit")]
    if frame.exposure_s is not None:
        cards.append(("EXPTIME", frame.exposure_s, "[s] exposure time"))
    date_obs = _date_obs(frame)
    if date_obs is not None:
        cards.append(("DATE-OBS", date_obs, "mid-exposure time (UTC)"))
    if frame.epoch_jyear is not None:
        cards.append(("HIERARCH EPOCH_JYEAR", frame.epoch_jyear, "catalog epoch (Julian yr)"))
    if frame.gain_e_per_adu is not None:
        cards.append(("GAIN", frame.gain_e_per_adu, "[e-/ADU] conversion gain"))
    if frame.bias_adu is not None:
        cards.append(("HIERARCH BIAS_ADU", frame.bias_adu, "[ADU] bias level"))
    if frame.camera is not None:
        for key, value in frame.camera.to_dict().items():
            if isinstance(value, (list, tuple)):
                for k, item in enumerate(value):
                    cards.append((f"HIERARCH CAM {key.upper()} {k}", item, "camera model"))
            else:
                cards.append((f"HIERARCH CAM {key.upper()}", value, "camera model"))
    att = attitude_dict(frame.attitude)
    if att is not None:
        cards.append(("HIERARCH ATT RA_DEG", att["ra_deg"], "[deg] boresight RA (ICRS)"))
        cards.append(("HIERARCH ATT DEC_DEG", att["dec_deg"], "[deg] boresight Dec"))
        cards.append(("HIERARCH ATT ROLL_DEG", att["roll_deg"], "[deg] roll"))
        for name, value in zip("XYZW", att["q_cam_from_icrs_xyzw"], strict=True):
            cards.append((f"HIERARCH ATT Q{name}", value, "q_cam_from_icrs (scalar last)"))
    return cards


def write(frame: Frame, fh: BinaryIO, sidecar: dict) -> None:
    """Write ``frame`` as FITS to the open binary file ``fh``."""
    from astropy.io import fits
    from astropy.table import Table

    primary = fits.PrimaryHDU(data=frame.image)
    header = primary.header
    for key, value, comment in header_cards(frame):
        header[key] = (value, comment)
    if frame.camera is not None and frame.attitude is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            header.extend(
                camera_wcs(frame.camera, frame.attitude).to_header(relax=True), update=True
            )
    hdus = [primary]
    if frame.stars is not None:
        stars = Table(frame.stars, copy=False)
        hdu = fits.table_to_hdu(stars)
        hdu.name = "STARS"
        hdus.append(hdu)
    # The full sidecar (meta included) rides along so a lone FITS file round-trips.
    # As UTF-8 bytes in an image HDU: a one-cell string column of a few hundred
    # kB costs astropy about 0.4 s to write (it strips every character).
    payload = np.frombuffer(json.dumps(sidecar).encode("utf-8"), dtype=np.uint8)
    side = fits.ImageHDU(data=payload, name="SIDECAR")
    side.header["CONTENT"] = ("application/json", "startrack sidecar, UTF-8 bytes")
    hdus.append(side)
    fits.HDUList(hdus).writeto(fh)


def _camera_from_header(header) -> dict[str, Any] | None:
    """The ``CAM`` cards as a camera dict (``CAM KX 3`` -> ``kx[3]``), or None."""
    cam: dict[str, Any] = {}
    lists: dict[str, dict[int, Any]] = {}
    for key in header:
        parts = str(key).split()
        if len(parts) == 2 and parts[0] == "CAM":
            cam[parts[1].lower()] = header[key]
        elif len(parts) == 3 and parts[0] == "CAM" and parts[2].isdigit():
            lists.setdefault(parts[1].lower(), {})[int(parts[2])] = header[key]
    for name, items in lists.items():
        cam[name] = [items[k] for k in sorted(items)]
    return cam or None


def sidecar_from_header(header) -> dict[str, Any]:
    """A sidecar dict from what a FITS header holds (files without a ``SIDECAR`` HDU)."""
    att = None
    if all(f"ATT Q{n}" in header for n in "XYZW"):
        att = {"q_cam_from_icrs_xyzw": [header[f"ATT Q{n}"] for n in "XYZW"]}
    side: dict[str, Any] = {
        "camera": _camera_from_header(header),
        "attitude": att,
        "exposure_s": header.get("EXPTIME"),
        "epoch_jyear": header.get("EPOCH_JYEAR"),
        "timestamp": header.get("DATE-OBS"),
        "units": header.get("BUNIT") if header.get("BUNIT") in UNITS else None,
        "gain_e_per_adu": header.get("GAIN"),
        "bias_adu": header.get("BIAS_ADU"),
    }
    if side["camera"] is not None:
        # A foreign file's CAM cards need not describe a startrack camera:
        # keep the pixels, say why the camera was dropped.
        try:
            camera_from_dict(side["camera"], source="FITS header")
        except CameraError as exc:
            side["camera"] = None
            side["meta"] = {"camera_error": str(exc)}
    return side


def read(path: Path) -> tuple[NDArray, dict | None]:
    """Pixels and sidecar of a FITS file (the first HDU holding a 2-D image)."""
    from astropy.io import fits

    try:
        return _read_hdus(path)
    except fits.VerifyError as exc:  # an unparsable header card (not a ValueError)
        raise FrameFormatError(f"{path}: malformed FITS header ({exc})") from None


def _image_data(hdu) -> NDArray | None:
    """The HDU's 2-D image array, or None (astropy's ``_CorruptedHDU`` has no data)."""
    if not hdu.is_image:
        return None
    data = getattr(hdu, "data", None)
    return data if data is not None and data.ndim >= 2 else None


def _read_hdus(path: Path) -> tuple[NDArray, dict | None]:
    from astropy.io import fits
    from astropy.table import Table

    with fits.open(path, memmap=False) as hdul:
        hdu = next((h for h in hdul if _image_data(h) is not None), None)
        if hdu is None:
            raise FrameFormatError(f"{path}: no FITS HDU holds a 2-D image")
        image = np.array(hdu.data)
        if image.dtype.byteorder not in ("=", "|"):
            image = image.astype(image.dtype.newbyteorder("="))
        if "SIDECAR" in hdul:
            data = getattr(hdul["SIDECAR"], "data", None)
            if isinstance(data, np.ndarray) and data.dtype == np.uint8:
                side = json.loads(data.tobytes().decode("utf-8"))
            else:  # files written before the byte layout: a one-cell table
                side = json.loads(data["JSON"][0])
        else:
            side = sidecar_from_header(hdu.header)
            if "STARS" in hdul:
                side["stars"] = stars_records(Table.read(hdul["STARS"]))
    return image, side
