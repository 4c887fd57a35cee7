"""FITS WCS (TAN-SIP) headers of calibrated night-sky frames.

Each frame's pixel -> ICRS mapping under the calibrated model (camera,
attitude, absorbed compression or modelled refraction, aberration) is wrapped
as a camera model (:class:`FrameProjection`) and handed to
:func:`startrack.camera.camera_wcs`, which fits the SIP polynomials to it.
The compression is linear in the tangent plane (the CD matrix takes it);
refraction's curvature and aberration end in the SIP terms.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from startrack.calibrate.sky.directions import FrameSky, icrs_directions
from startrack.calibrate.sky.model import uncompress_tangent
from startrack.camera import Camera

__all__ = ["FrameProjection", "write_frame_wcs"]


@dataclass(frozen=True, eq=False)
class FrameProjection:
    """One frame's measured pixel -> ICRS direction, in the frame's nearest camera axes.

    It offers what :func:`startrack.camera.camera_wcs` asks of a camera model:
    ``pixel_to_vector`` returns ``R_cam_from_icrs @ u_icrs(pixel)``, so the
    WCS built at ``attitude`` maps each pixel to the ICRS direction the full
    model assigns it.

    Parameters
    ----------
    camera : Camera
    attitude_world : Rotation
        Fitted ``R_cam_from_world``.
    attitude : Rotation
        Reported ``R_cam_from_icrs``.
    sky : FrameSky
    axes : str
        World axes of the fit.
    compression : (float, float), optional
        Absorbed ``(e, phi_rad)``.
    """

    model: ClassVar[str] = "sky-frame"
    camera: Camera
    attitude_world: Rotation
    attitude: Rotation
    sky: FrameSky
    axes: str
    compression: tuple[float, float] | None = None
    # The detector geometry camera_wcs reads, the camera's.
    width_px: int = field(init=False)
    height_px: int = field(init=False)
    pitch_mm: float = field(init=False)

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px", "pitch_mm"):
            object.__setattr__(self, name, getattr(self.camera, name))

    @property
    def principal_point_px(self) -> tuple[float, float]:
        return self.camera.principal_point_px

    @property
    def f_mm(self) -> float:
        return self.camera.f_mm

    def pixel_to_vector(self, x_px: ArrayLike, y_px: ArrayLike) -> NDArray[np.float64]:
        x = np.asarray(x_px, float)
        y = np.asarray(y_px, float)
        shape = np.broadcast(x, y).shape
        s = self.camera.pixel_to_vector(x.ravel(), y.ravel()).reshape(-1, 3)
        if self.compression is not None and self.compression[0] != 0.0:
            s = uncompress_tangent(s, *self.compression)
            s /= np.linalg.norm(s, axis=1, keepdims=True)
        world = self.attitude_world.inv().apply(s)
        icrs = icrs_directions(world, self.sky, self.axes)
        return self.attitude.apply(icrs).reshape((*shape, 3))


def _projection(cal: Any, pos: int) -> FrameProjection:
    f = cal.frames[pos]
    k = cal.fitted.index(pos)
    comp = None
    if cal.refraction == "absorbed":
        comp = (
            float(cal.bundle.refraction_scale[k]),
            float(cal.bundle.refraction_angle_rad[k]),
        )
    return FrameProjection(cal.camera, f.attitude_world, f.attitude, f.sky, f.axes, comp)


def frame_wcs(cal: Any, pos: int):
    """The ``astropy.wcs.WCS`` (TAN-SIP) of frame ``pos`` of a :class:`SkyCalibration`."""
    from startrack.camera import camera_wcs

    proj = _projection(cal, pos)
    return camera_wcs(proj, proj.attitude)


def write_frame_wcs(cal: Any, directory: str | Path) -> list[Path]:
    """Write ``<frame stem>.wcs.fits`` (a header-only FITS file) for every calibrated frame.

    Returns the paths written.
    """
    from astropy.io import fits

    from startrack.fileio import atomic_path, check_writable_dir

    out_dir = Path(directory)
    check_writable_dir(out_dir)
    written = []
    for pos in cal.fitted:
        f = cal.frames[pos]
        header = frame_wcs(cal, pos).to_header(relax=True)
        header["IMAGEW"] = (cal.camera.width_px, "image width, px")
        header["IMAGEH"] = (cal.camera.height_px, "image height, px")
        header["ORIGIN"] = ("startrack calibrate sky", "software")
        header["REFRACT"] = (cal.refraction, "refraction: modelled, absorbed or off")
        if f.sky.time:
            header["DATE-OBS"] = (f.sky.time, "mid-exposure time (UTC)")
        header["HISTORY"] = f"frame {f.name}: {f.n_stars} stars, residual {f.rms_px:.4f} px RMS"
        path = out_dir / f"{Path(f.name).stem}.wcs.fits"
        with atomic_path(path) as tmp:
            fits.PrimaryHDU(header=header).writeto(tmp, overwrite=True)
        written.append(path)
    return written
