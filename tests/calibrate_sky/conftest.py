"""Fixtures of the night-sky calibration tests: rendered frames of a refracted sky.

The renderer projects catalog directions; it does not refract.  Each frame
here is rendered from a custom catalog that holds, for every star around the
field, its *observed* direction from the site at the frame's time (astropy's
``AltAz`` with the site's pressure and temperature: aberration, precession-
nutation and refraction), written as RA/Dec in East-North-Up axes.  The
attitude handed to the renderer is then ``R_cam_from_enu``, and the pixels are
those of a camera looking at the refracted sky.  Truth refraction comes from
astropy's own ERFA path, independent of the calibration's model (vacuum
``AltAz`` + :func:`startrack.calibrate.ground.field.apply_refraction`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from startrack.calibrate.ground.field import FieldSite, enu_directions, icrs_from_enu
from startrack.camera import Camera
from startrack.catalog import Catalog, vectors_to_radec

#: A camera like the ESA frames' (FLIR Blackfly S binned, 35 mm lens), with distortion.
ESA_LIKE_CAMERA = Camera(
    width_px=1024,
    height_px=768,
    pitch_mm=0.0069,
    f_mm=35.3,
    x0_mm=0.04,
    y0_mm=-0.025,
    k1_per_mm2=-8.0e-5,
)
#: (altitude, azimuth) of the boresights, deg: the ESA frames' pattern.
POINTINGS = [(alt, az) for alt in (40.0, 60.0) for az in (-135.0, -45.0, 45.0, 135.0)]
#: A sea-level site and night.
SITE = FieldSite(
    latitude_deg=52.2, longitude_deg=4.4, height_m=0.0, pressure_hpa=1013.0, temperature_c=12.0
)
TIME = "2024-03-10T22:00:00"


@dataclass(frozen=True)
class RefractedSet:
    """Rendered frames and their truth."""

    frames: list
    attitudes_enu: Rotation  # R_cam_from_enu of each frame
    camera: Camera


def _attitude(alt_deg: float, az_deg: float) -> Rotation:
    """R_cam_from_enu with the boresight at (alt, az) and image rows horizontal (zenith up)."""
    alt, az = math.radians(alt_deg), math.radians(az_deg)
    z = np.array([math.cos(alt) * math.sin(az), math.cos(alt) * math.cos(az), math.sin(alt)])
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # toward the zenith, i.e. image rows decrease upward
    return Rotation.from_matrix(np.stack([-x, -y, z]))


def render_refracted(
    *,
    rng_seed: int,
    camera: Camera = ESA_LIKE_CAMERA,
    site: FieldSite = SITE,
    time: str = TIME,
    mag_limit: float = 8.5,
    refraction: bool = True,
) -> RefractedSet:
    """Render the eight frames of :data:`POINTINGS` (independent noise per ``rng_seed``)."""
    from astropy.time import Time

    from startrack.render import RenderConfig, Renderer
    from startrack.render.psf import GaussianPSF

    epoch = float(Time(time, scale="utc").tt.jyear)
    catalog = Catalog.load(epoch_jyear=epoch, mag_limit=mag_limit)
    config = RenderConfig(exposure_s=0.2, mag_limit_mag=mag_limit, psf=GaussianPSF(sigma_px=1.0))
    radius = math.radians(0.5 * camera.fov_diagonal_deg + 1.0)
    frames, atts = [], []
    gen = np.random.SeedSequence(rng_seed).spawn(len(POINTINGS))
    for k, (alt, az) in enumerate(POINTINGS):
        att = _attitude(alt, az)
        bore_enu = att.inv().apply([0.0, 0.0, 1.0])[None, :]
        bore_icrs = icrs_from_enu(bore_enu, time, site)[0]
        idx = catalog.cone_indices(bore_icrs, radius)
        sub = catalog[idx]
        enu = enu_directions(sub.vectors, time, site, refraction=refraction)
        ra, dec = vectors_to_radec(enu)
        local = Catalog(
            hip=sub.hip, ra_rad=ra, dec_rad=dec, mag=sub.mag, bv_mag=sub.bv_mag, epoch_jyear=epoch
        )
        renderer = Renderer(camera, config, catalog=local)
        frames.append(
            renderer.render(
                att, epoch_jyear=epoch, rng=np.random.default_rng(gen[k]), timestamp=time
            )
        )
        atts.append(att)
    return RefractedSet(frames=frames, attitudes_enu=Rotation.concatenate(atts), camera=camera)


@pytest.fixture(scope="session")
def sky_truth():
    """The rendered set's truth and the renderer: ``camera, pointings, site, time, render``."""
    from types import SimpleNamespace

    return SimpleNamespace(
        camera=ESA_LIKE_CAMERA, pointings=POINTINGS, site=SITE, time=TIME, render=render_refracted
    )
