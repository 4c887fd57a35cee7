"""The result of a night-sky calibration: camera, uncertainties, per-frame solutions, residuals.

:meth:`SkyCalibration.to_dict` is the ``calibrate sky --json`` contract:
``camera`` (the TOML keys), ``parameter_sigma`` (1-sigma of each fitted
camera parameter, same keys), ``residual_rms_px`` and ``residual_rms_arcsec``
(radial: the root of the mean of ``dx^2 + dy^2`` over all fitted stars),
``n_stars``, ``n_frames``, ``frames`` (per frame: ``name``, ``status``,
``n_stars``, ``rms_px``) and ``refraction`` (``"modelled"``, ``"absorbed"``
or ``"off"``), plus the per-axis residuals, correlations, refraction terms,
pixel phase and variance components.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.calibrate.sky.bundle import BundleResult
from startrack.calibrate.sky.directions import FrameSky
from startrack.calibrate.sky.model import SkyStars
from startrack.camera import Camera

__all__ = ["FrameSolution", "SkyCalibration"]


def _rms(a: NDArray) -> float:
    a = np.asarray(a, float)
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


@dataclass(frozen=True, kw_only=True, eq=False)
class FrameSolution:
    """One frame's outcome.

    Attributes
    ----------
    name : str
    status : str
        ``"calibrated"`` (in the fit), or why not: the identification status
        (``"no_match"``...), ``"too_few_stars"`` or ``"error"``.
    n_stars : int
        Stars of this frame in the fit (after the gate).
    rms_px, rms_x_px, rms_y_px : float
        Radial and per-axis residual RMS of those stars, px.
    attitude : Rotation or None
        ``R_cam_from_icrs`` (nearest rotation; exact mapping: the WCS).
    attitude_world : Rotation or None
        ``R_cam_from_world`` as fitted.
    world_from_icrs : Rotation or None
    axes : str
        World axes of the fit (``icrs``, ``apparent``, ``observed``).
    sky : FrameSky
    refraction_scale, refraction_scale_sigma : float
        Absorbed compression and 1-sigma (0 when not absorbed).
    refraction_angle_deg : float
        Its image direction from +x toward +y, deg in [0, 180).
    message : str
    """

    name: str
    status: str
    n_stars: int = 0
    rms_px: float = math.nan
    rms_x_px: float = math.nan
    rms_y_px: float = math.nan
    attitude: Rotation | None = None
    attitude_world: Rotation | None = None
    world_from_icrs: Rotation | None = None
    axes: str = "icrs"
    sky: FrameSky = field(default_factory=FrameSky)
    refraction_scale: float = 0.0
    refraction_scale_sigma: float = 0.0
    refraction_angle_deg: float = math.nan
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "status": self.status,
            "n_stars": self.n_stars,
            "rms_px": self.rms_px,
            "rms_x_px": self.rms_x_px,
            "rms_y_px": self.rms_y_px,
            "time": self.sky.time,
            "time_source": self.sky.time_source,
            "world_axes": self.axes,
            "refraction_scale": self.refraction_scale,
            "refraction_scale_sigma": self.refraction_scale_sigma,
            "refraction_angle_deg": self.refraction_angle_deg,
            "message": self.message,
        }
        if self.attitude is not None:
            from startrack.attitude import to_radec_roll

            ra, dec, roll = to_radec_roll(self.attitude)
            out.update(
                ra_deg=ra,
                dec_deg=dec,
                roll_deg=roll,
                q_cam_from_icrs_xyzw=[float(v) for v in self.attitude.as_quat()],
            )
        return out


@dataclass(frozen=True, kw_only=True, eq=False)
class SkyCalibration:
    """A camera calibrated from night-sky frames.

    Attributes
    ----------
    camera : Camera
        The calibrated camera.
    nominal : Camera
        The camera the frames were identified with.
    bundle : BundleResult
        The final fit (covariance, variance components, pixel phase...).
    stars : SkyStars
        Every star of the final fit (``stars.frame`` indexes :attr:`fitted`).
    u_icrs : ndarray (N, 3)
        Their catalog (ICRS) unit vectors at the epoch of the fit.
    fitted : list of int
        Position in :attr:`frames` of each bundle frame.
    frames : list of FrameSolution
        Every input frame, in input order.
    refraction : str
        ``"modelled"``, ``"absorbed"`` or ``"off"``.
    model : str
        ``"radial"`` or ``"brown"``.
    seconds : float
        Wall time of the calibration (after identification), s.
    """

    camera: Camera
    nominal: Camera
    bundle: BundleResult
    stars: SkyStars
    u_icrs: NDArray[np.float64]
    fitted: list[int]
    frames: list[FrameSolution]
    refraction: str
    model: str
    seconds: float = 0.0

    # ------------------------------------------------------------------ building
    @classmethod
    def build(
        cls,
        *,
        frames,
        nominal: Camera,
        bundle: BundleResult,
        stars: SkyStars,
        u_icrs: NDArray,
        order: list[int],
        world_from_icrs: dict,
        refraction: str,
        config,
        seconds: float,
    ) -> SkyCalibration:
        """Assemble the result from the last bundle (``order``: run index of each bundle frame)."""
        by_index = {f.result.index: pos for pos, f in enumerate(frames)}
        model_refraction = refraction == "modelled"
        solutions: list[FrameSolution | None] = [None] * len(frames)
        inl = bundle.inlier
        for k, index in enumerate(order):
            f = frames[by_index[index]]
            sel = (stars.frame == k) & inl
            att_w = bundle.attitudes[k]
            solutions[by_index[index]] = FrameSolution(
                name=f.name,
                status="calibrated",
                n_stars=int(np.count_nonzero(sel)),
                rms_px=_rms(np.hypot(bundle.dx_px[sel], bundle.dy_px[sel])),
                rms_x_px=_rms(bundle.dx_px[sel]),
                rms_y_px=_rms(bundle.dy_px[sel]),
                attitude=att_w * world_from_icrs[index],
                attitude_world=att_w,
                world_from_icrs=world_from_icrs[index],
                axes=f.sky.axes(model_refraction=model_refraction),
                sky=f.sky,
                refraction_scale=float(bundle.refraction_scale[k]),
                refraction_scale_sigma=float(bundle.refraction_scale_sigma[k]),
                refraction_angle_deg=float(np.degrees(bundle.refraction_angle_rad[k]))
                if refraction == "absorbed"
                else math.nan,
            )
        for pos, f in enumerate(frames):
            if solutions[pos] is None:
                r = f.result
                status = r.status if not r.identified else "too_few_stars"
                message = r.message or (
                    "too few stars identified for the bundle" if r.identified else ""
                )
                solutions[pos] = FrameSolution(
                    name=f.name, status=status, sky=f.sky, n_stars=0, message=message
                )
        return cls(
            camera=bundle.camera,
            nominal=nominal,
            bundle=bundle,
            stars=stars,
            u_icrs=np.asarray(u_icrs, float),
            fitted=[by_index[i] for i in order],
            frames=solutions,  # type: ignore[arg-type]
            refraction=refraction,
            model=config.model,
            seconds=seconds,
        )

    # ------------------------------------------------------------------ numbers
    @property
    def inlier(self) -> NDArray[np.bool_]:
        return self.bundle.inlier

    @property
    def n_stars(self) -> int:
        return int(np.count_nonzero(self.inlier))

    @property
    def n_frames(self) -> int:
        return len(self.fitted)

    @property
    def arcsec_per_px(self) -> float:
        return self.camera.plate_scale_arcsec_per_px

    def residual_rms_px(self) -> dict[str, float]:
        """``radial``, ``x``, ``y`` RMS over the fitted stars, px."""
        dx, dy = self.bundle.dx_px[self.inlier], self.bundle.dy_px[self.inlier]
        return {"radial": _rms(np.hypot(dx, dy)), "x": _rms(dx), "y": _rms(dy)}

    def parameter_sigma(self) -> dict[str, float]:
        """1-sigma of each fitted camera parameter (TOML keys)."""
        return self.bundle.camera_sigma

    def aberration(self) -> str:
        timed = [f.sky.time is not None for f in (self.frames[p] for p in self.fitted)]
        if all(timed):
            return "modelled"
        return "partly modelled" if any(timed) else "off (no time)"

    def to_dict(self) -> dict[str, Any]:
        """The JSON contract (module docstring)."""
        rms = self.residual_rms_px()
        scale = self.arcsec_per_px
        names = list(self.bundle.names)
        b = self.bundle
        return {
            "camera": self.camera.toml_keys(),
            "parameter_sigma": self.parameter_sigma(),
            "parameter_correlation": {
                "names": names,
                "matrix": np.round(b.camera_correlation, 6).tolist(),
            },
            "residual_rms_px": rms["radial"],
            "residual_rms_arcsec": rms["radial"] * scale,
            "residual_rms_x_px": rms["x"],
            "residual_rms_y_px": rms["y"],
            "residual_rms_x_arcsec": rms["x"] * scale,
            "residual_rms_y_arcsec": rms["y"] * scale,
            "n_stars": self.n_stars,
            "n_rejected": int(np.count_nonzero(~self.inlier)),
            "n_frames": self.n_frames,
            "frames": [f.to_dict() for f in self.frames],
            "refraction": self.refraction,
            "aberration": self.aberration(),
            "model": self.model,
            "pixel_phase_px": {
                "x": float(b.pixel_phase_px[0]),
                "y": float(b.pixel_phase_px[1]),
                "x_sigma": float(b.pixel_phase_sigma_px[0]),
                "y_sigma": float(b.pixel_phase_sigma_px[1]),
            },
            "sigma_scale": b.sigma_scale,
            "model_sigma_px": b.model_sigma_px,
            "nominal_camera": self.nominal.toml_keys(),
            "seconds": self.seconds,
        }

    def summary(self) -> str:
        """A few lines for the terminal."""
        rms = self.residual_rms_px()
        scale = self.arcsec_per_px
        sig = self.parameter_sigma()
        lines = [
            f"calibrated {self.n_frames} of {len(self.frames)} frames, {self.n_stars} stars "
            f"({int(np.count_nonzero(~self.inlier))} rejected); refraction {self.refraction}, "
            f"aberration {self.aberration()}",
            f"  residual RMS {rms['radial']:.4f} px radial ({rms['radial'] * scale:.2f} arcsec), "
            f"x {rms['x']:.4f} px, y {rms['y']:.4f} px",
        ]
        for name in self.bundle.names:
            value = getattr(self.camera, name)
            s = sig[name]
            if name in ("x0_mm", "y0_mm"):
                p = self.camera.pitch_mm
                lines.append(
                    f"  {name:<11} {value: .6f} +- {s:.6f}  ({value / p:+.2f} +- {s / p:.2f} px)"
                )
            else:
                lines.append(f"  {name:<11} {value: .8g} +- {s:.3g}")
        ph = self.bundle.pixel_phase_px
        if np.any(ph):
            lines.append(f"  pixel phase {ph[0]:+.4f}, {ph[1]:+.4f} px (x, y)")
        for f in self.frames:
            extra = ""
            if self.refraction == "absorbed" and f.status == "calibrated":
                extra = (
                    f", compression {f.refraction_scale * 1e4:.2f} +- "
                    f"{f.refraction_scale_sigma * 1e4:.2f} e-4 at {f.refraction_angle_deg:.0f} deg"
                )
            lines.append(
                f"  {f.name}: {f.status}, {f.n_stars} stars, {f.rms_px:.4f} px{extra}"
                if f.status == "calibrated"
                else f"  {f.name}: {f.status} {f.message}".rstrip()
            )
        return "\n".join(lines)

    def stars_table(self):
        """Every star of the fit as an astropy Table.

        Columns: ``frame`` (the frame's name), ``hip``, ``mag``, ``ra_deg``,
        ``dec_deg`` (catalog, at the fit's epoch), ``x_px, y_px`` (measured),
        ``sigma_px`` (reported), ``sigma_fit_px`` (what the fit used),
        ``phase_x_px, phase_y_px`` (the pixel-phase bias removed), ``dx_px,
        dy_px`` (residual) and ``inlier``.
        """
        from astropy.table import Table

        from startrack.catalog import vectors_to_radec

        s, b = self.stars, self.bundle
        names = np.array([self.frames[self.fitted[k]].name for k in s.frame])
        ra, dec = vectors_to_radec(self.u_icrs)
        bx, by = s.phase_bias(b.pixel_phase_px)
        return Table(
            {
                "frame": names,
                "hip": s.hip,
                "mag": s.mag,
                "ra_deg": np.degrees(ra),
                "dec_deg": np.degrees(dec),
                "x_px": s.x_px,
                "y_px": s.y_px,
                "sigma_px": s.sigma_px,
                "sigma_fit_px": b.sigma_px(s.sigma_px),
                "phase_x_px": bx,
                "phase_y_px": by,
                "dx_px": b.dx_px,
                "dy_px": b.dy_px,
                "inlier": self.inlier,
            }
        )

    # ------------------------------------------------------------------ files
    def write_wcs(self, directory: str | Path) -> list[Path]:
        """One FITS header (``<frame>.wcs.fits``, TAN-SIP) per calibrated frame."""
        from startrack.calibrate.sky.wcs import write_frame_wcs

        return write_frame_wcs(self, directory)
