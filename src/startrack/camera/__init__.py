"""Camera models: pixels <-> focal plane <-> unit vectors in the camera frame.

* :class:`Camera` (``model = "pinhole-radial"``): pinhole, principal point,
  eq. (4) radial + tangential distortion, detector tilt and image rotation
  (:mod:`startrack.camera.pinhole`);
* :class:`PolynomialCamera` (``model = "polynomial"``): the seed paper's eq.
  (2) coefficient model (:mod:`startrack.camera.polynomial`).

Both satisfy :class:`CameraModel` (:mod:`startrack.camera.model`), which is
all that rendering, identification and the pipeline use.
:func:`load_camera` reads any model from a TOML file (its ``model`` key) or
a name (``"seed"``, ``"seed-initial"``); :func:`camera_wcs` gives the FITS
WCS of a camera at an attitude.  Conventions: ``docs/conventions.md``.
"""

from startrack.camera.load import (
    CAMERA_MODELS,
    NAMED_CAMERAS,
    camera_from_dict,
    is_camera,
    load_camera,
    read_camera,
    require_model,
)
from startrack.camera.model import CameraModel
from startrack.camera.pinhole import Camera
from startrack.camera.polynomial import SURFACES, PolynomialCamera, polynomial_terms
from startrack.camera.wcs import camera_wcs

__all__ = [
    "CAMERA_MODELS",
    "NAMED_CAMERAS",
    "SURFACES",
    "Camera",
    "CameraModel",
    "PolynomialCamera",
    "camera_from_dict",
    "camera_wcs",
    "is_camera",
    "load_camera",
    "polynomial_terms",
    "read_camera",
    "require_model",
]
