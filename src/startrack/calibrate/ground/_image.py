"""Image-level measurement: windowed rendering with startrack.render, then centroiding.

Each star is rendered into its own read-out window (``window_px`` square, as
a star tracker reads regions of interest) by a :class:`startrack.camera.Camera`
that is the truth camera cut to the window: same optics, principal point moved
by the window's offset, so distortion, tilt and rotation are exact.  The frame
is centroided with :func:`startrack.centroid.find_stars` and the detection
nearest the predicted position is kept; centroids of ``n_frames`` frames are
averaged (NaN when a star was never detected).  Neighbouring stars are not
drawn into each other's windows (the sky simulations drop close pairs).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import Camera

__all__ = ["measure_image", "window_camera"]

_WINDOW_PX = 32


def window_camera(camera: Camera, col0: int, row0: int, size_px: int) -> Camera:
    """The truth camera restricted to the window whose top-left pixel is ``(col0, row0)``.

    A window pixel ``(u, v)`` is detector pixel ``(u + col0, v + row0)``; the
    principal point is re-expressed from the window's centre.
    """
    cx, cy = camera.centre_px
    wc = (size_px - 1) / 2.0
    dx_mm = (col0 + wc - cx) * camera.pitch_mm
    dy_mm = (row0 + wc - cy) * camera.pitch_mm
    return camera.replace(
        width_px=size_px, height_px=size_px, x0_mm=camera.x0_mm - dx_mm, y0_mm=camera.y0_mm - dy_mm
    )


def measure_image(
    spec,
    s_cam: NDArray,
    *,
    n_frames: int,
    rng: np.random.Generator,
    together: bool,
    magnitudes_mag=None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centroids of the directions ``s_cam`` from rendered frames (see module doc)."""
    from startrack.catalog import Catalog, vectors_to_radec
    from startrack.centroid import find_stars
    from startrack.render import RenderConfig, Renderer

    cam: Camera = spec.camera
    s = np.atleast_2d(np.asarray(s_cam, dtype=float))
    x_t, y_t, inside = cam.vector_to_pixel(s)
    size = int(spec.render_options.get("window_px", _WINDOW_PX))
    opts = {k: v for k, v in spec.render_options.items() if k != "window_px"}
    config = RenderConfig(exposure_s=spec.exposure_s, mag_limit_mag=30.0, **opts)
    mag = spec.magnitude_mag if magnitudes_mag is None else magnitudes_mag
    mags = np.broadcast_to(np.asarray(mag, dtype=float), (s.shape[0],))
    x_out = np.full(s.shape[0], np.nan)
    y_out = np.full(s.shape[0], np.nan)
    identity = Rotation.identity()
    for k in np.flatnonzero(inside):
        col0 = math.floor(x_t[k] + 0.5) - size // 2
        row0 = math.floor(y_t[k] + 0.5) - size // 2
        wcam = window_camera(cam, col0, row0, size)
        ra, dec = vectors_to_radec(s[k : k + 1])
        star = Catalog.from_arrays(hip=[k + 1], ra_rad=ra, dec_rad=dec, mag=[mags[k]])
        renderer = Renderer(wcam, config, catalog=star)
        xs, ys = [], []
        for _ in range(n_frames):
            frame = renderer.render(identity, rng=rng)
            found = find_stars(frame, box_px=size)
            if len(found) == 0:
                continue
            u = x_t[k] - col0
            v = y_t[k] - row0
            d = np.hypot(np.asarray(found["x_px"]) - u, np.asarray(found["y_px"]) - v)
            j = int(np.argmin(d))
            if d[j] <= spec.match_radius_px:
                xs.append(float(found["x_px"][j]) + col0)
                ys.append(float(found["y_px"][j]) + row0)
        if xs:
            x_out[k] = float(np.mean(xs))
            y_out[k] = float(np.mean(ys))
    return x_out, y_out
