"""Image-level calibration data: render -> centroid -> identify with the initial camera.

Each frame is rendered through the *true* camera at a random attitude
(:func:`startrack.render.render_frame`), its stars are found and measured by
:func:`startrack.centroid.find_stars`, and identified by
:func:`startrack.identify.identify` with the *initial* (uncalibrated)
camera, exactly as on orbit.  The identified pairs become the matches.  The
centroid noise then comes from the image (photon, read noise, PSF sampling),
not from an assumed 0.1 px; its ``sigma_px`` column is the centroider's own
estimate.

With an :class:`~startrack.sky.Observer` that has a time the frames are
rendered at the stars' apparent directions (aberration) and the matches
carry the matched stars' apparent directions for each frame's observer
(:func:`startrack.sky.star_directions`, catalog and apparent at the frames'
epoch), as ``startrack matches`` builds them from the frames' sidecars;
identification itself matches catalog vectors (aberration, <= 26 arcsec and
a 1e-4 scale, is far inside its tolerances).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.centroid import find_stars
from startrack.errors import CalibrationError
from startrack.identify import default_database, identify
from startrack.render import default_catalog, render_frame
from startrack.sky import Observer, star_directions

from .matches import Matches

__all__ = ["simulate_image_matches"]


def simulate_image_matches(
    n_frames: int,
    *,
    camera: Camera | None = None,
    initial: Camera | None = None,
    exposure_s: float = 0.1,
    mag_limit_mag: float = 6.0,
    max_stars: int = 30,
    min_stars: int = 4,
    observer: Observer | None = None,
    attitudes: Rotation | None = None,
    rng: np.random.Generator | int | None = None,
    progress: bool = True,
) -> tuple[Matches, dict]:
    """Render, centroid and identify ``n_frames`` random-attitude frames.

    Parameters
    ----------
    n_frames : int
        Frames to render.
    camera : Camera, optional
        True camera (default :meth:`Camera.seed_default`).
    initial : Camera, optional
        Camera used by identification (default :meth:`Camera.seed_initial_guess`).
    exposure_s : float
        Exposure of every frame, s.
    mag_limit_mag : float
        Faintest star rendered (default Hp 6: the paper's Mv 5 sensor sees the
        brightest ~15-30; fainter ones only add background here).
    max_stars : int
        Brightest centroids handed to identification.
    min_stars : int
        Identified frames with fewer stars are dropped.
    observer : Observer, optional
        Frame time(s) and spacecraft state, one for all frames or one per
        frame: with a time the frames show apparent directions and the
        matches carry ``u_app``.
    attitudes : Rotation, optional
        True attitudes of the ``n_frames`` frames (default uniformly random).
    rng : Generator, int or None
        Seed of the attitudes and of every frame's noise.

    Returns
    -------
    matches : Matches
    stats : dict
        ``frames``, ``identified``, ``stars_per_frame``, ``seconds``.
    """
    t0 = time.perf_counter()
    truth = Camera.seed_default() if camera is None else camera
    guess = Camera.seed_initial_guess() if initial is None else initial
    seq = np.random.SeedSequence(np.random.default_rng(rng).integers(2**63))
    children = seq.spawn(n_frames + 1)
    if attitudes is None:
        attitudes = random_attitudes(n_frames, rng=np.random.default_rng(children[-1]))
    observer = Observer() if observer is None else observer
    database = default_database(guess)
    tables, observers = [], []
    n_ok = 0
    for k in tqdm(
        range(n_frames),
        desc="render+identify",
        disable=not (progress and sys.stderr.isatty()),
    ):
        frame_rng = np.random.default_rng(children[k])
        frame_observer = observer.frame(k)
        frame = render_frame(
            truth,
            attitudes[k],
            exposure_s=exposure_s,
            mag_limit_mag=mag_limit_mag,
            rng=frame_rng,
            observer=frame_observer,
        )
        stars = find_stars(frame.image, max_stars=max_stars)
        if len(stars) < min_stars:
            continue
        ident = identify(stars, guess, database=database)
        if not ident.identified or ident.n_matches < min_stars:
            continue
        n_ok += 1
        tables.append(ident.to_matches(frame=k))
        observers.append(frame_observer)
    if not tables:
        raise CalibrationError("no rendered frame was identified")
    from astropy.table import vstack

    matches = Matches.from_table(vstack(tables))
    if observer.has_time:
        # Frame order is kept (k ascending), so row i belongs to observers[frame_pos[i]].
        frame_pos = np.repeat(np.arange(len(tables)), [len(t) for t in tables])
        # The rendered catalog at the frames' epoch: the directions the frames show.
        u_icrs, u_app = star_directions(
            default_catalog(mag_limit_mag),
            matches.hip,
            observer=Observer.stack(observers),
            frame=frame_pos,
        )
        matches = dataclasses.replace(matches, u_icrs=u_icrs, u_app=u_app)
    stats = {
        "frames": n_frames,
        "identified": n_ok,
        "stars_per_frame": float(len(matches) / max(1, n_ok)),
        "median_sigma_px": float(np.median(matches.sigma_px)),
        "seconds": time.perf_counter() - t0,
    }
    return matches, stats
