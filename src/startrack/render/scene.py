"""Scene: which catalog stars fall on (or near) the detector, and where.

A cone around the boresight, wide enough for every star whose PSF stamp or
smear streak can touch the detector, is taken from the catalog, propagated to
the observation epoch by proper motion, rotated into the camera frame and
projected through the camera model (distortion, tilt and image rotation
included) with :meth:`startrack.camera.Camera.vector_to_pixel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.attitude import boresight_icrs
from startrack.camera import Camera
from startrack.catalog import Catalog, vectors_to_radec

__all__ = ["SceneStars", "field_radius_rad", "select_stars"]

# Proper motion moves no Hipparcos star more than ~10 arcsec/yr: 0.05 deg covers
# a catalog epoch up to ~18 yr away from the cone's before propagation.
_PM_MARGIN_RAD = math.radians(0.05)


def field_radius_rad(camera: Camera, *, margin_px: float = 0.0) -> float:
    """Largest angle (rad) between the optical axis and the detector grown by ``margin_px``.

    The boundary of the rectangle ``[-0.5 - m, W - 0.5 + m] x [-0.5 - m, H - 0.5 + m]``
    is sampled densely and mapped through :meth:`Camera.pixel_to_vector`, so the
    principal-point offset and distortion are accounted for.
    """
    m = float(margin_px)
    n = 129
    xs = np.linspace(-0.5 - m, camera.width_px - 0.5 + m, n)
    ys = np.linspace(-0.5 - m, camera.height_px - 0.5 + m, n)
    bx = np.concatenate([xs, xs, np.full(n, xs[0]), np.full(n, xs[-1])])
    by = np.concatenate([np.full(n, ys[0]), np.full(n, ys[-1]), ys, ys])
    v = camera.pixel_to_vector(bx, by)
    cos_angle = np.clip(v[:, 2], -1.0, 1.0)
    # Barrel distortion makes the boundary the extreme; a small factor covers
    # the curvature between samples.
    return float(np.arccos(np.nanmin(cos_angle))) * 1.002


@dataclass(frozen=True, kw_only=True)
class SceneStars:
    """Stars near the field at mid-exposure (arrays of length N, brightest first).

    Attributes
    ----------
    hip : ndarray of int64
    mag : ndarray
        Magnitude, mag.
    ra_deg, dec_deg : ndarray
        ICRS position at the observation epoch, deg.
    s_cam : ndarray, shape (N, 3)
        Unit directions in the camera frame.
    x_px, y_px : ndarray
        Projected (distorted) pixel position, px.
    in_frame : ndarray of bool
        Centre on the detector.
    field_angle_deg : ndarray
        Angle from the optical axis, deg.
    """

    hip: NDArray[np.int64]
    mag: NDArray[np.float64]
    ra_deg: NDArray[np.float64]
    dec_deg: NDArray[np.float64]
    s_cam: NDArray[np.float64]
    x_px: NDArray[np.float64]
    y_px: NDArray[np.float64]
    in_frame: NDArray[np.bool_]
    field_angle_deg: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.hip.shape[0])


def select_stars(
    camera: Camera,
    attitude: Rotation,
    catalog: Catalog,
    *,
    epoch_jyear: float,
    margin_px: float,
    extra_radius_rad: float = 0.0,
    radius_rad: float | None = None,
    mag_limit_mag: float | None = None,
) -> SceneStars:
    """Catalog stars within the (grown) field of view, projected to pixels.

    Parameters
    ----------
    camera : Camera
    attitude : Rotation
        ``R_cam_from_icrs`` at mid-exposure.
    catalog : Catalog
        Any epoch; the cone is propagated to ``epoch_jyear``.
    epoch_jyear : float
        Observation epoch, Julian year.
    margin_px : float
        Grow the detector by this many pixels (PSF stamp radius + streak).
    extra_radius_rad : float
        Further cone margin (e.g. half the smear angle), rad.
    radius_rad : float, optional
        Precomputed :func:`field_radius_rad` for ``margin_px`` (speed).
    mag_limit_mag : float, optional
        Keep stars with ``mag <= mag_limit_mag``.

    Returns
    -------
    SceneStars
        Stars in front of the camera whose position lies within the grown
        detector (``in_frame`` tells which are on the detector itself).
    """
    if radius_rad is None:
        radius_rad = field_radius_rad(camera, margin_px=margin_px)
    radius = min(radius_rad + extra_radius_rad + _PM_MARGIN_RAD, math.pi)
    idx = catalog.cone_indices(boresight_icrs(attitude), radius)
    if mag_limit_mag is not None:
        idx = idx[catalog.mag[idx] <= mag_limit_mag]
    sub = catalog[idx]
    if sub.epoch_jyear != epoch_jyear and len(sub):
        sub = sub.at_epoch(epoch_jyear)
    s_cam = attitude.apply(sub.vectors) if len(sub) else np.zeros((0, 3))
    x, y, in_frame = camera.vector_to_pixel(s_cam)
    m = float(margin_px)
    with np.errstate(invalid="ignore"):
        keep = (
            np.isfinite(x)
            & np.isfinite(y)
            & (x >= -0.5 - m)
            & (x <= camera.width_px - 0.5 + m)
            & (y >= -0.5 - m)
            & (y <= camera.height_px - 0.5 + m)
        )
    ra, dec = vectors_to_radec(sub.vectors[keep])
    s = s_cam[keep]
    return SceneStars(
        hip=sub.hip[keep],
        mag=sub.mag[keep],
        ra_deg=np.degrees(ra),
        dec_deg=np.degrees(dec),
        s_cam=s,
        x_px=x[keep],
        y_px=y[keep],
        in_frame=np.asarray(in_frame)[keep],
        field_angle_deg=np.degrees(np.arccos(np.clip(s[:, 2], -1.0, 1.0))),
    )
