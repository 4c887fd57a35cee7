"""Real night-sky frames in: read, time, centroid, identify with the nominal camera.

Each frame goes through :func:`startrack.pipeline.run.frame.process_frame`
(the pipeline's one centroid -> identify step) with the focal length searched
(``IdentifyConfig(focal_uncertainty=0.02, fit_focal=True)``, as
``startrack solve --fov-deg`` does), so a nominal lens a few percent off is
solved.  Centroids below the calibration's SNR limit are dropped first: they
carry little weight in the fit and most of the chance matches.

The times come from ``--time`` (one for all frames or one per frame), else
the frame itself: a FITS ``DATE-OBS`` or a startrack sidecar (both read into
``Frame.timestamp``), or an image's EXIF ``DateTimeOriginal`` (with
``OffsetTimeOriginal`` when present; without it the time is taken as UTC
and the source says so).

:func:`faint_database` is the star list re-matching uses: every Hipparcos
star to the faint limit, at the frames' epoch, with (almost) no pairs,
since tracking from a known attitude needs the stars only, and only those
around the frames.
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from startrack.calibrate.ground.field import FieldSite
from startrack.calibrate.sky.directions import FrameSky
from startrack.camera import Camera
from startrack.errors import ConfigError

__all__ = [
    "DEFAULT_MIN_SNR",
    "IDENTIFY_FOCAL_UNCERTAINTY",
    "IDENTIFY_MAX_TIME_S",
    "SkyFrame",
    "catalog_at_epoch",
    "faint_database",
    "frame_time",
    "load_sky_frames",
]

#: Centroids fainter than this SNR are left out: marginal detections, whose
#: weight beside the per-star systematic floor is small (on the ESA frames the
#: 1-sigma of the camera parameters is the same from an SNR limit of 5 to 15,
#: docs/calibrate-sky.md) and which hold most chance matches.
DEFAULT_MIN_SNR = 10.0
#: Relative focal-length uncertainty identification searches over (nominal lens).
IDENTIFY_FOCAL_UNCERTAINTY = 0.02
#: Wall-time guard of each identification, s.  The search's work bound
#: (``max_hypotheses``) is what limits it; the default 5 s guard, meant for
#: hopeless inputs in real time, cuts real frames short on a loaded machine
#: (an ESA frame needs ~2000 hypotheses), which would make an offline
#: calibration depend on the machine's load.
IDENTIFY_MAX_TIME_S = 120.0
# Pairs of the faint database: tracking needs none; a tiny range keeps it small.
_FAINT_MAX_SEPARATION_DEG = 0.01


@dataclass(frozen=True, kw_only=True, eq=False)
class SkyFrame:
    """One input frame after centroiding and identification.

    Attributes
    ----------
    name : str
        File name (or the name given).
    result : startrack.pipeline.run.frame.FrameResult
        Centroids (``result.stars``), identification status and attitude.
    sky : FrameSky
        Its time and site.
    shape : tuple of int
        Image shape ``(height, width)``.
    """

    name: str
    result: Any
    sky: FrameSky
    shape: tuple[int, int]


def _exif_time(path: Path) -> tuple[str | None, str]:
    """EXIF ``DateTimeOriginal`` (or ``DateTime``) of an image as ISO UTC, and its source."""
    try:
        from PIL import Image

        with Image.open(path) as img:
            exif = img.getexif()
            sub = exif.get_ifd(0x8769) if exif else {}
    except (OSError, ValueError):
        return None, ""
    text = sub.get(36867) or exif.get(306) if exif else None
    if not text:
        return None, ""
    from astropy.time import Time, TimeDelta

    try:
        stamp = Time(str(text).strip().replace(":", "-", 2).replace(" ", "T"), scale="utc")
    except ValueError:
        return None, ""
    offset = sub.get(36881)
    if offset:
        sign = -1.0 if str(offset).startswith("-") else 1.0
        hh, mm = str(offset).lstrip("+-").split(":")[:2]
        stamp = stamp - TimeDelta(sign * (int(hh) * 3600 + int(mm) * 60), format="sec")
        return stamp.isot, "EXIF"
    return stamp.isot, "EXIF (no UTC offset: taken as UTC)"


def frame_time(path: str | Path, frame: Any) -> tuple[str | None, str]:
    """The mid-exposure time of a frame (ISO UTC) and where it came from ("" if none)."""
    path = Path(path)
    if frame.timestamp:
        source = "DATE-OBS" if path.suffix.lower() in (".fits", ".fit", ".fts") else "sidecar"
        return str(frame.timestamp).rstrip("Z"), source
    if path.suffix.lower() in (".jpg", ".jpeg", ".tif", ".tiff"):
        return _exif_time(path)
    return None, ""


def _check_time(text: str) -> str:
    from astropy.time import Time

    try:
        return Time(text, scale="utc").isot
    except ValueError:
        raise ConfigError(
            f"--time {text!r} is not an ISO 8601 time (e.g. 2019-07-29T18:47:26)"
        ) from None


def load_sky_frames(
    paths: Sequence[str | Path],
    camera: Camera,
    *,
    times: Sequence[str] | None = None,
    site: FieldSite | None = None,
    min_snr: float = DEFAULT_MIN_SNR,
    centroid_options: dict | None = None,
    progress: bool = False,
) -> list[SkyFrame]:
    """Read, time, centroid and identify the frames (one failing frame does not stop the rest).

    Parameters
    ----------
    paths : sequence of path or Frame
        Frame files (any format :func:`startrack.frames.read_frame` reads),
        or :class:`startrack.frames.Frame` objects (named ``frame<i>``).
    camera : Camera
        The nominal camera (detector size must match the frames).
    times : sequence of str, optional
        One ISO UTC time for every frame, or one per frame (overrides the files').
    site : FieldSite, optional
        Where the frames were taken.
    min_snr : float
        Keep centroids with at least this SNR (0: all); flagged ones
        (saturated, edge, failed, sharp) are left out whatever their SNR.
    centroid_options : dict, optional
        Passed to :func:`startrack.centroid.find_stars`.
    progress : bool
        Show a tqdm bar (only on a terminal).
    """
    from startrack.frames import Frame, read_frame
    from startrack.identify import IdentifyConfig
    from startrack.pipeline.run.frame import process_frame

    paths = [p if isinstance(p, Frame) else Path(p) for p in paths]
    if not paths:
        raise ConfigError("give at least one frame")
    if times is not None and len(times) not in (1, len(paths)):
        raise ConfigError(
            f"--time needs one time for all frames or one per frame ({len(paths)}), "
            f"got {len(times)}"
        )
    checked = [_check_time(t) for t in times] if times else None
    config = IdentifyConfig(
        focal_uncertainty=IDENTIFY_FOCAL_UNCERTAINTY,
        fit_focal=True,
        max_time_s=IDENTIFY_MAX_TIME_S,
    )
    out = []
    items: Any = list(enumerate(paths))
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="identify frames", disable=not sys.stderr.isatty())
    for index, path in items:
        if isinstance(path, Frame):
            frame, name = path, f"frame{index}"
        else:
            frame, name = read_frame(path), path.name
        shape = tuple(int(v) for v in frame.image.shape[:2])
        if shape != camera.shape:
            raise ConfigError(
                f"{name}: image is {shape[1]}x{shape[0]} px, the camera "
                f"{camera.width_px}x{camera.height_px} px"
            )
        if checked:
            time, source = checked[0 if len(checked) == 1 else index], "--time"
        elif isinstance(path, Frame):
            time = str(frame.timestamp).rstrip("Z") if frame.timestamp else None
            source = "frame" if time else ""
        else:
            time, source = frame_time(path, frame)
        options = dict(centroid_options or {})
        result = process_frame(
            frame,
            camera,
            index=index,
            name=name,
            centroid_options=options,
            identify_options={"config": config},
        )
        result = _keep_snr(result, min_snr)
        sky = FrameSky(time=time, time_source=source, site=site)
        out.append(SkyFrame(name=name, result=result, sky=sky, shape=shape))
    return out


def _keep_snr(result: Any, min_snr: float) -> Any:
    """The frame result with only the centroids to calibrate with.

    Those of SNR >= ``min_snr`` that the centroider does not flag as
    untrustworthy: saturated (a clipped core moves the centroid by a tenth of
    a pixel on the ESA frames, far beyond its reported sigma), cut by the
    image edge, failed, or sharper than the PSF.
    """
    import dataclasses

    from startrack.centroid import FLAG_EDGE, FLAG_FAILED, FLAG_SATURATED, FLAG_SHARP

    stars = result.star_columns
    if stars is None:
        return result
    keep = np.ones(len(stars["x_px"]), bool)
    if min_snr > 0 and "snr" in stars:
        keep &= np.asarray(stars["snr"], float) >= min_snr
    if "flags" in stars:
        bad = FLAG_EDGE | FLAG_SATURATED | FLAG_FAILED | FLAG_SHARP
        keep &= (np.asarray(stars["flags"], np.int64) & bad) == 0
    return dataclasses.replace(result, star_columns={k: v[keep] for k, v in stars.items()})


def faint_database(
    boresights_icrs, radius_deg: float, *, epoch_jyear: float, mag_limit: float = math.inf
):
    """Every catalog star to ``mag_limit`` within ``radius_deg`` of the boresights, for tracking.

    A :class:`startrack.identify.PairDatabase` of the stars around the
    frames (at ``epoch_jyear``) whose pairs are only those closer than 0.01
    deg: identification from a prior attitude projects the stars and never
    searches pairs.  Restricting it to the frames' cones makes it a few
    thousand stars, built in milliseconds.

    Parameters
    ----------
    boresights_icrs : array_like (K, 3)
        Unit vectors of the frames' boresights.
    radius_deg : float
        Cone radius (half the field diagonal plus a margin), deg.
    epoch_jyear : float
    mag_limit : float
        Faintest star, mag (inf: all).
    """
    from startrack.identify import PairDatabase

    catalog = catalog_at_epoch(epoch_jyear)
    idx = np.unique(
        np.concatenate(
            [
                catalog.cone_indices(b, math.radians(radius_deg))
                for b in np.atleast_2d(boresights_icrs)
            ]
        )
    )
    sub = catalog[idx]
    limit = float(mag_limit) if math.isfinite(mag_limit) else float(np.nanmax(sub.mag)) + 1.0
    return PairDatabase.build(sub, mag_limit=limit, max_separation_deg=_FAINT_MAX_SEPARATION_DEG)


def catalog_at_epoch(epoch_jyear: float):
    """The whole Hipparcos catalog at an epoch (rounded to 0.001 yr; cached per process)."""
    return _catalog(round(float(epoch_jyear), 3))


@functools.lru_cache(maxsize=2)
def _catalog(epoch_jyear: float):
    from startrack.catalog import Catalog

    return Catalog.load(epoch_jyear=epoch_jyear)
