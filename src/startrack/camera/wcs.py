"""The FITS world coordinate system of a camera at an attitude (TAN or TAN-SIP).

Written into the header of every FITS frame that has a camera and an
attitude, so that :class:`astropy.wcs.WCS` (and any FITS viewer) maps its
pixels to ICRS without startrack.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.camera.model import CameraModel
from startrack.camera.pinhole import Camera
from startrack.camera.polynomial import PolynomialCamera

__all__ = ["camera_wcs"]

# SIP degree for a nonlinear camera: eq. (4) radial + tangential distortion
# is a polynomial of degree 5 in the pixel offsets.
_SIP_DEGREE = 5
# Central-difference step for the Jacobian at the optical axis, px: the
# cubic (distortion) error ~ step^2 is negligible.
_STEP_PX = 1e-3


def _is_linear(camera: CameraModel) -> bool:
    """A pinhole without distortion or tilt: TAN alone is exact."""
    return isinstance(camera, Camera) and not camera.has_distortion and camera.tilt_rad == 0.0


def _pixel_to_tangent_jacobian(camera: CameraModel, xp: float, yp: float) -> NDArray:
    """d(s_x/s_z, s_y/s_z) / d(x_px, y_px) at the optical axis."""
    if isinstance(camera, Camera) and camera.tilt_rad == 0.0:
        # Exact: distortion has no linear term at the principal point.
        c, s = math.cos(camera.rotation_rad), math.sin(camera.rotation_rad)
        return -(camera.pitch_mm / camera.f_mm) * np.array([[c, -s], [s, c]])
    step = _STEP_PX
    probe = camera.pixel_to_vector(
        np.array([xp + step, xp - step, xp, xp]), np.array([yp, yp, yp + step, yp - step])
    )
    tan_probe = probe[:, :2] / probe[:, 2:3]
    return np.stack(
        [
            (tan_probe[0] - tan_probe[1]) / (2 * step),
            (tan_probe[2] - tan_probe[3]) / (2 * step),
        ],
        axis=1,
    )


def camera_wcs(camera: CameraModel, attitude: Rotation, *, sip_degree: int | None = None):
    """A celestial ``astropy.wcs.WCS`` (TAN, or TAN-SIP) equivalent to a camera.

    ``CRPIX`` is the pixel that sees the optical axis (+1, FITS is 1-based),
    ``CRVAL`` the boresight, and ``CD`` maps pixel offsets to the standard
    coordinates (xi east, eta north) of the gnomonic projection, from the
    model's Jacobian there (exact for a pinhole without tilt, else central
    differences).  Distortion, detector tilt and the polynomial model's
    higher terms are absorbed in SIP polynomials (A/B forward, AP/BP inverse)
    fitted by least squares to the camera's ``pixel_to_vector`` on a grid
    covering the detector.  Eq. (4) is a polynomial of degree 5 in the pixel
    offsets, so degree 5 is exact for radial + tangential distortion; a
    ``"tangent"`` polynomial camera of order N is exact at degree N.

    Parameters
    ----------
    camera : CameraModel
    attitude : Rotation
        ``R_cam_from_icrs``.
    sip_degree : int, optional
        SIP order; default none for a pinhole without distortion or tilt,
        else 5 (and at least the order of a polynomial camera).
    """
    from astropy.wcs import WCS, Sip

    from startrack.attitude import to_radec_roll
    from startrack.catalog import radec_to_vectors

    ra_deg, dec_deg, _ = to_radec_roll(attitude)
    m = attitude.as_matrix()
    ra, dec = math.radians(ra_deg), math.radians(dec_deg)
    east = np.array([-math.sin(ra), math.cos(ra), 0.0])
    north = np.array([-math.sin(dec) * math.cos(ra), -math.sin(dec) * math.sin(ra), math.cos(dec)])
    if abs(dec_deg) > 90.0 - 1e-9:  # at a pole RA is arbitrary; to_radec_roll reports 0
        east = np.array([0.0, 1.0, 0.0])
        north = np.cross(radec_to_vectors(ra, dec), east)
    cam_x, cam_y = m[0], m[1]  # camera axes in ICRS
    # Camera tangent-plane coordinates (s_x/s_z, s_y/s_z) -> standard (xi, eta).
    to_std = np.array([[cam_x @ east, cam_y @ east], [cam_x @ north, cam_y @ north]])
    # Pixel offsets -> camera tangent coordinates (s_x/s_z, s_y/s_z).
    xp, yp = camera.principal_point_px
    pix_to_tan = _pixel_to_tangent_jacobian(camera, xp, yp)
    cd = np.degrees(to_std @ pix_to_tan)

    w = WCS(naxis=2)
    w.wcs.crpix = [xp + 1.0, yp + 1.0]
    w.wcs.crval = [ra_deg, dec_deg]
    w.wcs.cd = cd
    w.wcs.radesys = "ICRS"
    w.wcs.cunit = ["deg", "deg"]
    if sip_degree is None:
        sip_degree = 0 if _is_linear(camera) else _SIP_DEGREE
        if isinstance(camera, PolynomialCamera):
            sip_degree = max(sip_degree, camera.order)
    if sip_degree < 2:
        w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
        return w
    w.wcs.ctype = ["RA---TAN-SIP", "DEC--TAN-SIP"]
    # Fit the SIP polynomials against the camera itself.
    n = 41
    gx, gy = np.meshgrid(
        np.linspace(-0.5, camera.width_px - 0.5, n), np.linspace(-0.5, camera.height_px - 0.5, n)
    )
    gx, gy = gx.ravel(), gy.ravel()
    v_cam = camera.pixel_to_vector(gx, gy)
    tan = np.stack([v_cam[:, 0] / v_cam[:, 2], v_cam[:, 1] / v_cam[:, 2]], -1)
    ideal = tan @ np.linalg.inv(pix_to_tan).T  # undistorted pixel offsets
    u, v = gx - xp, gy - yp
    ok = np.all(np.isfinite(ideal), axis=1)
    u, v, ideal = u[ok], v[ok], ideal[ok]
    terms = [
        (p, q) for p in range(sip_degree + 1) for q in range(sip_degree + 1 - p) if p + q >= 2
    ]
    scale = 0.5 * max(camera.width_px, camera.height_px)

    def fit(x1: NDArray, y1: NDArray, target: NDArray) -> NDArray:
        a = np.stack([(x1 / scale) ** p * (y1 / scale) ** q for p, q in terms], -1)
        coef, *_ = np.linalg.lstsq(a, target, rcond=None)
        out = np.zeros((sip_degree + 1, sip_degree + 1, target.shape[1]))
        for k, (p, q) in enumerate(terms):
            out[p, q] = coef[k] / scale ** (p + q)
        return out

    fwd = fit(u, v, np.stack([ideal[:, 0] - u, ideal[:, 1] - v], -1))
    inv = fit(ideal[:, 0], ideal[:, 1], np.stack([u - ideal[:, 0], v - ideal[:, 1]], -1))
    w.sip = Sip(fwd[..., 0], fwd[..., 1], inv[..., 0], inv[..., 1], w.wcs.crpix)
    return w
