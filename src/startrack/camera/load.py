"""One loader for every camera model: named cameras, TOML files and dicts, by their ``model``.

:func:`load_camera` is what every ``--camera`` flag calls.  The file's (or
dict's) ``model`` key picks the class from :data:`CAMERA_MODELS`; without one
the model is ``"pinhole-radial"``.  Code that needs one model in particular
(e.g. on-orbit calibration, which estimates the pinhole's ``f_mm, x0_mm,
y0_mm``) checks with :func:`require_model`, which refuses the others in one line.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from startrack.camera.model import CameraModel
from startrack.camera.pinhole import Camera
from startrack.camera.polynomial import PolynomialCamera
from startrack.camera.toml import model_name, read_toml
from startrack.checks import check_choice
from startrack.errors import CameraError

__all__ = [
    "CAMERA_MODELS",
    "NAMED_CAMERAS",
    "camera_from_dict",
    "is_camera",
    "load_camera",
    "read_camera",
    "require_model",
]

#: The camera classes by their TOML ``model`` key.
CAMERA_MODELS: dict[str, type] = {
    Camera.model: Camera,
    PolynomialCamera.model: PolynomialCamera,
}

#: Cameras known by name (``--camera seed``): the seed paper's sensor and its initial guess.
NAMED_CAMERAS: dict[str, Callable[[], Camera]] = {
    "seed": Camera.seed_default,
    "seed-default": Camera.seed_default,
    "seed-initial": Camera.seed_initial_guess,
    "seed-initial-guess": Camera.seed_initial_guess,
}

_CAMERA_TYPES = tuple(CAMERA_MODELS.values())


def is_camera(obj: Any) -> bool:
    """Whether ``obj`` is an instance of one of the :data:`CAMERA_MODELS`."""
    return isinstance(obj, _CAMERA_TYPES)


def camera_from_dict(data: Mapping[str, Any], *, source: str = "camera") -> CameraModel:
    """The camera a parameter mapping describes, by its ``model`` key.

    Raises
    ------
    CameraError
        Unknown model, or keys the model does not accept.
    """
    if not isinstance(data, Mapping):
        raise CameraError(f"{source}: a camera must be a table of parameters, got {data!r}")
    name = model_name(data, source=source)
    cls = CAMERA_MODELS.get(name)
    if cls is None:
        raise CameraError(
            f"{source}: unknown camera model {name!r}; allowed: {', '.join(CAMERA_MODELS)}"
        )
    return cls.from_dict(data, source=source)


def read_camera(path: str | os.PathLike) -> CameraModel:
    """Read a camera TOML of any model (its ``model`` key picks the class)."""
    return camera_from_dict(read_toml(path), source=str(path))


def load_camera(
    spec: str | os.PathLike | CameraModel | None = None, *, default: str = "seed"
) -> CameraModel:
    """The camera a ``--camera`` value names: a camera, a name, or a TOML file.

    Parameters
    ----------
    spec : str, path, camera or None
        A camera model (returned as is); one of :data:`NAMED_CAMERAS`
        (``"seed"``, ``"seed-initial"``); or the path of a camera TOML of any
        model.  None: ``default``.
    default : str
        The named camera used when ``spec`` is None.

    Raises
    ------
    CameraError
        Unknown name, missing or malformed file, unknown model or keys.
    """
    if is_camera(spec):
        return spec  # type: ignore[return-value]
    if spec is None:
        check_choice("default camera", default, NAMED_CAMERAS, error=CameraError)
        return NAMED_CAMERAS[default]()
    if isinstance(spec, str) and spec in NAMED_CAMERAS:
        return NAMED_CAMERAS[spec]()
    if not isinstance(spec, (str, os.PathLike)):
        raise CameraError(f"a camera is a name, a TOML path or a camera model, got {spec!r}")
    return read_camera(Path(spec))


def require_model(
    camera: CameraModel, model: str = Camera.model, *, what: str, source: str | None = None
) -> CameraModel:
    """``camera`` if it is the ``model`` named, else a one-line :class:`CameraError`.

    Parameters
    ----------
    camera : CameraModel
    model : str
        The model needed (a key of :data:`CAMERA_MODELS`).
    what : str
        Who needs it and why, e.g. ``"calibrate onorbit --initial (it estimates
        f_mm, x0_mm, y0_mm)"``.
    source : str, optional
        Where the camera came from (a file name), for the message.
    """
    got = getattr(camera, "model", type(camera).__name__)
    if got != model:
        where = f"{source} is" if source else "got"
        raise CameraError(f"{what} needs a {model!r} camera; {where} a {got!r} one")
    return camera
