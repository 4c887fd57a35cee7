"""The stages called one at a time: in memory, or with file hand-offs between them.

In memory, the pipeline talks to each stage only through :func:`render_frame`
(from flat render settings), :func:`find_stars`, :func:`identify` and
:func:`calibrate` (any estimator of
:data:`startrack.calibrate.onorbit.ESTIMATORS`), so a change of a stage's
signature is absorbed here.

With files, one file per step (each step is also a CLI command)::

    render_to_file     -> frame.fits (+ frame.json truth)     startrack render
    centroid_file      -> stars.ecsv                          startrack centroid
    identify_file      -> id.json                             startrack identify
    matches_from_files -> matches.ecsv (many frames)          startrack matches
    calibrate_file     -> camera.toml                         startrack calibrate onorbit

The identification JSON carries, per matched star, ``centroid_index, hip,
x_px, y_px``; :func:`matches_from_files` turns a set of them into the
calibration's matches table, taking ``sigma_px`` from the stars file
(``centroid_index`` row) and the ICRS unit vector of each HIP from the catalog
at the identification database's epoch (J2026.0 unless told otherwise, or the
frames' time), the same vectors identification used.  When each frame's time
and observer are known (its sidecar's ``timestamp`` and observer keys, the
identification JSON's, or one observer for all), the table also gets the
apparent directions ``ux_app, uy_app, uz_app`` that on-orbit calibration fits.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.catalog import CATALOG_EPOCH_JYEAR, DEFAULT_EPOCH_JYEAR
from startrack.errors import CatalogError, ConfigError, IdentificationError

__all__ = [
    "calibrate",
    "calibrate_file",
    "centroid_file",
    "find_stars",
    "identification_database",
    "identify",
    "identify_file",
    "matches_from_files",
    "render_frame",
    "render_to_file",
]


# ---------------------------------------------------------------------- in memory
def render_frame(
    camera: Camera,
    attitude: Rotation,
    *,
    rng: np.random.Generator | int | None = None,
    sensor_seed: int = 0,
    settings: Mapping[str, Any] | None = None,
):
    """Render one frame (:func:`startrack.render.render_frame`) from flat settings.

    ``settings`` are the flat render settings of
    :func:`startrack.hardware.sim_options.render_setting_names`.
    """
    from startrack.hardware.sim_options import render_config
    from startrack.render import render_frame as _render_frame

    config, keywords = render_config(camera, settings, sensor_seed=sensor_seed)
    return _render_frame(
        camera, attitude, config=config, rng=np.random.default_rng(rng), **keywords
    )


def find_stars(frame_or_image: Any, **options: Any):
    """Centroids of a frame, brightest first, whatever the source sent.

    A full frame goes to :func:`startrack.centroid.find_stars` whole (the
    centroider takes its gain and saturation level from it); a window read-out
    (``meta["windows"]``) is centroided per window in sensor pixels, and
    on-board centroids (``meta["centroids"]``) are used as sent, through
    :func:`startrack.hardware.windows.frame_stars`.
    """
    from startrack.hardware.windows import frame_stars

    return frame_stars(frame_or_image, **options)


def identification_database(camera: Camera) -> Any:
    """The pair database for a camera (kept in memory per process by the stage)."""
    from startrack.identify import default_database

    return default_database(camera)


def identify(stars: Any, camera: Camera, **options: Any):
    """Identify centroids (:func:`startrack.identify.identify`)."""
    from startrack.identify import identify as _identify

    return _identify(stars, camera, **options)


def calibrate(matches: Any, initial: Camera, *, method: str = "ekf", **options: Any):
    """On-orbit calibration of ``matches`` by the estimator called ``method``.

    ``method`` is a name of :data:`startrack.calibrate.onorbit.ESTIMATORS`
    (``ekf``, ``batch``, ``paper-ekf``, ``lse``); ``options`` are that
    estimator's keyword options.  Returns its ``CalibrationResult``.
    """
    from startrack.calibrate.onorbit.estimators import run_method

    return run_method(method, matches, initial, **options)


# ---------------------------------------------------------------------- with files


def render_to_file(
    camera: Camera,
    attitude: Rotation,
    path: str | os.PathLike[str],
    *,
    rng: np.random.Generator | int | None = None,
    sensor_seed: int = 0,
    settings: Mapping[str, Any] | None = None,
):
    """Render one frame and write it (any frame format) with its JSON truth sidecar.

    Returns
    -------
    Frame
        The frame written.
    """
    from startrack.frames import write_frame

    frame = render_frame(camera, attitude, rng=rng, sensor_seed=sensor_seed, settings=settings)
    write_frame(frame, path)
    return frame


def centroid_file(
    frame_path: str | os.PathLike[str], stars_path: str | os.PathLike[str], **options: Any
):
    """Read a frame file, find its stars and write them (ECSV, CSV or FITS table).

    Returns
    -------
    astropy.table.Table
    """
    from startrack.centroid import write_stars
    from startrack.frames import read_frame

    stars = find_stars(read_frame(frame_path), **options)
    write_stars(stars, stars_path)
    return stars


def identify_file(
    stars_path: str | os.PathLike[str],
    camera: Camera,
    out_path: str | os.PathLike[str],
    **options: Any,
):
    """Identify the stars of a stars file and write the identification JSON.

    Returns
    -------
    Identification
    """
    from startrack.centroid import read_stars
    from startrack.fileio import atomic_write_text

    ident = identify(read_stars(stars_path), camera, **options)
    atomic_write_text(out_path, ident.to_json() + "\n")
    return ident


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what} file not found: {path}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: malformed {what} JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: {what} JSON must be an object")
    return data


def _file_observer(identification: Mapping[str, Any], sidecar: Path | None):
    """The observer a frame records: its sidecar's keys, else the identification's."""
    from startrack.frames import sidecar_path
    from startrack.sky import Observer

    if sidecar is not None:
        path = sidecar if sidecar.suffix.lower() == ".json" else sidecar_path(sidecar)
        return Observer.from_sidecar(_read_json(path, "frame sidecar"))
    return Observer.from_sidecar(identification)


def _matches_observer(observers: list, n_rows: Sequence[int]):
    """One observer for all used files (one state per file) and each row's file index."""
    from startrack.sky import Observer

    timed = {o.has_time for o in observers}
    if timed == {False}:
        return None, None
    if len(timed) > 1:
        raise ConfigError(
            "some frames record a time and observer (aberration: true) and some do not: "
            "give every frame's, or --time for all"
        )
    return Observer.stack(observers), np.repeat(np.arange(len(observers)), n_rows)


def matches_from_files(
    identifications: Sequence[str | os.PathLike[str]],
    *,
    stars: Sequence[str | os.PathLike[str]] | None = None,
    frames: Sequence[int] | None = None,
    default_sigma_px: float = 0.1,
    epoch_jyear: float | None = None,
    sidecars: Sequence[str | os.PathLike[str]] | None = None,
    observer: Any = None,
    out_path: str | os.PathLike[str] | None = None,
):
    """Build the calibration matches table from identification JSON files.

    Parameters
    ----------
    identifications : sequence of path
        ``id.json`` files (one per frame, in frame order); frames that were
        not identified contribute nothing.
    stars : sequence of path, optional
        The stars file each identification was made from (same order), for
        ``sigma_px``; without it every star gets ``default_sigma_px``.
    frames : sequence of int, optional
        Frame number of each file (default 0, 1, 2...).
    default_sigma_px : float
        Centroid sigma when no stars file gives one, px.
    epoch_jyear : float, optional
        Epoch of the catalog vectors (default: the frames' time, the
        mid-point of all, when known; else J2026.0, identification's default).
    sidecars : sequence of path, optional
        The frame each identification was made from (its JSON sidecar, or
        the image beside it; same order), for its time and observer
        (``timestamp`` and the ``aberration``/``observer_*`` keys).  Without
        it the identification JSON's own keys are used when present.
    observer : Observer, optional
        One observer for every frame (the command's ``--time``...); it
        overrides what the files record.
    out_path : path, optional
        Also write the table here (ECSV, atomically).

    Returns
    -------
    Matches
        With apparent directions (``u_app``) when every frame's time is known
        (or ``observer`` has one), else catalog directions only.
    """
    from startrack.calibrate.onorbit.matches import Matches
    from startrack.catalog import Catalog
    from startrack.centroid import read_stars
    from startrack.sky import star_directions

    ids = [Path(p) for p in identifications]
    for name, given in (("stars", stars), ("frame sidecar", sidecars)):
        if given is not None and len(given) != len(ids):
            raise ConfigError(
                f"got {len(ids)} identification files but {len(given)} {name} files; "
                f"give one {name} file per identification (or none)"
            )
    numbers = list(range(len(ids))) if frames is None else [int(f) for f in frames]
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("frame", "hip", "x", "y", "s")}
    observers = []
    for k, path in enumerate(ids):
        data = _read_json(path, "identification")
        if data.get("status") != "identified" or not data.get("matches"):
            continue
        if observer is None:
            observers.append(_file_observer(data, None if sidecars is None else Path(sidecars[k])))
        rows = data["matches"]
        hip = np.array([int(r["hip"]) for r in rows], np.int64)
        ci = np.array([int(r["centroid_index"]) for r in rows], np.int64)
        sig = np.full(hip.size, float(default_sigma_px))
        if stars is not None:
            table = read_stars(stars[k])
            if "sigma_px" in table.colnames:
                sig = np.asarray(table["sigma_px"], float)[ci]
        parts["frame"].append(np.full(hip.size, numbers[k]))
        parts["hip"].append(hip)
        parts["x"].append(np.array([float(r["x_px"]) for r in rows]))
        parts["y"].append(np.array([float(r["y_px"]) for r in rows]))
        parts["s"].append(sig)
    if not parts["hip"]:
        raise IdentificationError("no identified frame among the files: nothing to calibrate")
    hip = np.concatenate(parts["hip"])
    row_file = None
    if observer is None:
        observer, row_file = _matches_observer(observers, [p.size for p in parts["hip"]])
    has_time = observer is not None and observer.has_time
    if epoch_jyear is None and not has_time:
        epoch_jyear = DEFAULT_EPOCH_JYEAR
    try:
        # At its own epoch: one propagation, to the frames' (as identification's database).
        catalog = Catalog.load(epoch_jyear=CATALOG_EPOCH_JYEAR)
        u_icrs, u_app = star_directions(
            catalog, hip, observer=observer, frame=row_file, epoch_jyear=epoch_jyear
        )
    except CatalogError as exc:
        raise IdentificationError(str(exc)) from None
    matches = Matches(
        frame=np.concatenate(parts["frame"]),
        hip=hip,
        x_px=np.concatenate(parts["x"]),
        y_px=np.concatenate(parts["y"]),
        sigma_px=np.concatenate(parts["s"]),
        u_icrs=u_icrs,
        u_app=u_app if has_time else None,
    )
    if out_path is not None:
        matches.write(out_path)
    return matches


def calibrate_file(
    matches_path: str | os.PathLike[str],
    initial: Camera,
    out_path: str | os.PathLike[str],
    *,
    method: str = "ekf",
    **options: Any,
):
    """Calibrate on orbit from a matches file and write the camera TOML.

    Returns
    -------
    CalibrationResult
    """
    from startrack.calibrate.onorbit.matches import Matches

    result = calibrate(Matches.read(matches_path), initial, method=method, **options)
    result.camera.to_toml(out_path)
    return result
