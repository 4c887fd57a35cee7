"""Frames: an image plus its truth, and reading/writing them in common formats.

* :class:`Frame` (:mod:`startrack.frames.frame`): the pixels, the exposure,
  the camera model and attitude when known, and a truth star table;
* the JSON sidecar (:mod:`startrack.frames.sidecar`), whose layout is a
  contract read by datasets and outside scripts;
* :func:`write_frame` and :func:`read_frame` (:mod:`startrack.frames.io`):
  FITS, 16-bit (or 8-bit) PNG, TIFF, OpenEXR (float32) or NPZ written
  atomically with a sidecar of the same stem (``frame.fits`` ->
  ``frame.json``); reading also takes plain camera PNG/JPEG/TIFF files, colour
  reduced to one channel by :func:`to_gray` (BT.709 luminance);
* one codec module per format: :mod:`~startrack.frames.fits` (header keys and
  the celestial WCS of :func:`startrack.camera.camera_wcs`),
  :mod:`~startrack.frames.png`, :mod:`~startrack.frames.tiff`,
  :mod:`~startrack.frames.exr`, :mod:`~startrack.frames.npz`,
  :mod:`~startrack.frames.jpeg` (read only).
"""

from startrack.camera.wcs import camera_wcs
from startrack.frames.formats import FRAME_FORMATS, READ_ONLY_FORMATS, resolve_frame_format
from startrack.frames.frame import STAR_COLUMNS, UNITS, Frame
from startrack.frames.gray import to_gray
from startrack.frames.io import read_frame, write_frame
from startrack.frames.sidecar import (
    SIDECAR_FORMAT,
    SIDECAR_VERSION,
    frame_from_sidecar,
    frame_to_sidecar,
    sidecar_path,
)

__all__ = [
    "FRAME_FORMATS",
    "READ_ONLY_FORMATS",
    "SIDECAR_FORMAT",
    "SIDECAR_VERSION",
    "STAR_COLUMNS",
    "UNITS",
    "Frame",
    "camera_wcs",
    "frame_from_sidecar",
    "frame_to_sidecar",
    "read_frame",
    "resolve_frame_format",
    "sidecar_path",
    "to_gray",
    "write_frame",
]
