"""The digital twin of a real frame: measure it, render the same field with what was measured.

:func:`digital_twin` runs, for one real frame and its calibrated camera:

1. the sensor from the background (:mod:`startrack.twin.sensor`): gain
   (given, the frame's, or photon transfer over several frames), bias and
   read noise, sky level, gradient and vignetting;
2. the frame's stars (:func:`startrack.twin.measure.measure_frame`): its
   attitude, every identified star, the zero point and colour term, the PSF
   width;
3. the twin: :class:`startrack.render.Renderer` at the solved attitude with
   a :class:`~startrack.render.Detector` of those parameters (dark current,
   PRNU, hot pixels off: the sky term carries the dark signal), a
   :class:`~startrack.render.Photometry` whose zero point gives the measured
   ADU per magnitude, and every catalog star around the field to the
   catalog's limit with its instrumental magnitude ``Hp + c (B-V)`` (stars
   without a B-V get the field's median); optionally (default on) the stars
   fainter than the catalog's completeness (:mod:`startrack.twin.faint`);
4. the PSF: a Gaussian (or a Moffat, ``psf_model``) whose FWHM grows
   linearly with the field angle as the frame's stars' do (least squares on
   the PSF stars, slope >= 0: :attr:`startrack.render.PSF.field_slope_px_per_deg`);
5. the twin measured by the same procedure as the frame; then, up to
   ``iterations`` times, re-rendered with the PSF width scaled by the ratio
   of the frame's measured FWHM to the twin's and the zero point moved by
   the difference of their zero points (the twin's stars against the frame's
   photometric relation, its colour term held), until they agree to 2 % and
   0.02 mag.  These tuning renders draw a fixed noise of their own, so the
   width and zero point rendered do not depend on the seed; the twin is then
   rendered once more with the seed's noise.  This is forward modelling: a
   real PSF is not a Gaussian (the ESA frames' has wings), so the
   centroider's width and flux of a real star are not those of the Gaussian
   that gives the same measurements; the twin is the model that measures
   like the frame.  The zero point rendered is
   reported beside the measured one (``rendered_zero_point_mag``); a
   ``psf`` given (e.g. a Moffat) is used as is.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from startrack.camera import Camera
from startrack.checks import check_choice
from startrack.errors import ConfigError
from startrack.render import (
    PSF,
    Detector,
    GaussianPSF,
    MoffatPSF,
    Photometry,
    RenderConfig,
    Renderer,
)
from startrack.twin.faint import FaintStars, add_faint_stars
from startrack.twin.measure import (
    FWHM_PER_SIGMA,
    FrameMeasurement,
    measure_frame,
    photometric_offset_mag,
)
from startrack.twin.scene import frame_stars
from startrack.twin.sensor import (
    BackgroundShape,
    NoiseModel,
    PhotonTransfer,
    difference_noise_adu,
    fit_background_shape,
    noise_model,
)

__all__ = [
    "DEFAULT_EXPOSURE_S",
    "FAINT_SOURCES",
    "PSF_MODELS",
    "Twin",
    "TwinConfig",
    "digital_twin",
    "field_angles_deg",
]

#: Profiles of the PSF fitted to a frame.
PSF_MODELS = ("gaussian", "moffat")
#: Where the stars beyond the catalog come from: the star-count model, or the frame.
FAINT_SOURCES = ("frame", "model")

#: Exposure assumed when the frame does not say (the zero point is per exposure anyway).
DEFAULT_EXPOSURE_S = 1.0
# The twin's PSF is rescaled until its measured FWHM is within this of the frame's.
_PSF_TOLERANCE = 0.02
# ... and its measured zero point within this of the frame's, mag.
_ZP_TOLERANCE_MAG = 0.02
# The faint stars' random stream, apart from the render's noise (same seed).
_FAINT_STREAM = 0xFA1
# The tuning renders' noise (a fixed stream, apart from every seed's).
_TUNING_STREAM = (0x7E57, 0)


@dataclass(frozen=True, kw_only=True)
class TwinConfig:
    """Settings of a digital twin (immutable).

    Parameters
    ----------
    gain_e_per_adu : float, optional
        Detector gain; default the photon-transfer estimate, else the frame's.
    bias_adu : float, optional
        Bias (black level); default the smallest the background allows.
    exposure_s : float, optional
        Exposure; default the frame's, else :data:`DEFAULT_EXPOSURE_S`.
    psf : PSF, optional
        The twin's PSF as is; default one of ``psf_model`` fitted to the frame.
    psf_model : {"gaussian", "moffat"}
        Profile of the fitted PSF (default gaussian; a Moffat of ``moffat_beta``).
    moffat_beta : float
        Moffat wing exponent (default 3).
    iterations : int
        Re-renders that rescale the default PSF's width and the zero point so
        that the twin measures as the frame does (default 2; 0: the frame's
        measurements as they are).
    faint_stars : bool
        Add stars beyond the catalog (default True).
    faint_source : {"frame", "model"}
        Where they come from: ``"frame"`` (default), the frame's own
        detections that match no catalog star, at their positions and
        measured brightness (:mod:`startrack.twin.scene`): the twin of this
        frame's scene; ``"model"``, stars fainter than the catalog's
        completeness from the field's star counts at random positions
        (:mod:`startrack.twin.faint`): a statistical sky, for a field without
        a frame's detections to copy.  docs/twin.md has both on the ESA frames.
    seed : int
        Seed of the twin's noise and faint stars.
    """

    gain_e_per_adu: float | None = None
    bias_adu: float | None = None
    exposure_s: float | None = None
    psf: PSF | None = None
    psf_model: str = "gaussian"
    moffat_beta: float = 3.0
    iterations: int = 2
    faint_stars: bool = True
    faint_source: str = "frame"
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("gain_e_per_adu", "exposure_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")
        if self.bias_adu is not None and not (math.isfinite(self.bias_adu) and self.bias_adu >= 0):
            raise ConfigError(f"bias_adu must be a finite number >= 0, got {self.bias_adu!r}")
        if self.psf is not None and not isinstance(self.psf, PSF):
            raise ConfigError(f"psf must be a PSF, got {type(self.psf).__name__}")
        check_choice("psf_model", self.psf_model, PSF_MODELS)
        check_choice("faint_source", self.faint_source, FAINT_SOURCES)
        if not (math.isfinite(self.moffat_beta) and self.moffat_beta > 1):
            raise ConfigError(f"moffat_beta must be > 1, got {self.moffat_beta!r}")
        if int(self.iterations) != self.iterations or self.iterations < 0:
            raise ConfigError(f"iterations must be an integer >= 0, got {self.iterations!r}")


@dataclass(frozen=True, kw_only=True, eq=False)
class Twin:
    """A real frame, its twin, and what was measured on both.

    Attributes
    ----------
    name : str
    frame, twin_frame : startrack.frames.Frame
        The real frame and the rendered twin.
    real, twin : FrameMeasurement
        The same measurements on each.
    noise : NoiseModel
    background_shape : BackgroundShape
    photon_transfer : PhotonTransfer or None
    gain_source : str
        ``"given"``, ``"photon transfer"`` or ``"frame"``.
    exposure_s : float
    exposure_source : str
    epoch_jyear : float
    psf : PSF
        The PSF the twin was rendered with.
    rendered_zero_point_mag : float
        The zero point the twin was rendered with, mag.
    n_faint_stars : int
        Stars added beyond the catalog (by the model or from the frame).
    seconds : float
    faint_stars : startrack.twin.faint.FaintStars or None
        The faint-star model of the field (None unless the model added them).
    faint_source : str
        ``"model"``, ``"frame"`` or ``"off"``.
    """

    name: str
    frame: Any
    twin_frame: Any
    real: FrameMeasurement
    twin: FrameMeasurement
    noise: NoiseModel
    background_shape: BackgroundShape
    photon_transfer: PhotonTransfer | None
    gain_source: str
    exposure_s: float
    exposure_source: str
    epoch_jyear: float
    psf: PSF
    rendered_zero_point_mag: float
    n_faint_stars: int
    seconds: float
    faint_stars: FaintStars | None = None
    faint_source: str = "frame"

    def comparison(self) -> dict[str, dict[str, float]]:
        """Real, twin and their difference (relative or in mag) for each compared quantity."""
        r, t = self.real, self.twin
        out = {}
        for key, a, b, rel in (
            ("n_detected", r.n_detected, t.n_detected, True),
            ("zero_point_mag", r.zero_point.zero_point_mag, t.zero_point.zero_point_mag, False),
            ("colour_term", r.zero_point.colour_term, t.zero_point.colour_term, False),
            ("fwhm_px", r.median_fwhm_px, t.median_fwhm_px, True),
            ("background_adu", r.background.level_adu, t.background.level_adu, True),
            ("noise_adu", r.background.noise_adu, t.background.noise_adu, True),
        ):
            diff = (b - a) / a if rel else b - a
            out[key] = {
                "real": float(a),
                "twin": float(b),
                "relative" if rel else "difference": diff,
            }
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record: the sensor, the photometry, the comparison."""
        n = self.noise
        ptc = self.photon_transfer
        return {
            "name": self.name,
            "sensor": {
                "gain_e_per_adu": n.gain_e_per_adu,
                "gain_source": self.gain_source,
                "photon_transfer": None if ptc is None else dataclasses.asdict(ptc),
                "bias_adu": n.bias_adu,
                "bias_source": n.bias_source,
                "read_noise_e": n.read_noise_e,
                "sky_adu": self.background_shape.sky_adu,
                "sky_gradient": list(self.background_shape.gradient),
                "vignetting": list(self.background_shape.vignetting),
                "background_fit_rms_adu": self.background_shape.rms_adu,
                "exposure_s": self.exposure_s,
                "exposure_source": self.exposure_source,
            },
            "photometry": dataclasses.asdict(self.real.zero_point),
            "rendered_zero_point_mag": self.rendered_zero_point_mag,
            "psf": repr(self.psf),
            "attitude": {
                "ra_deg": float(self.real.identification.ra_deg),
                "dec_deg": float(self.real.identification.dec_deg),
                "roll_deg": float(self.real.identification.roll_deg),
                "focal_scale": self.real.focal_scale,
            },
            "epoch_jyear": self.epoch_jyear,
            "n_faint_stars": self.n_faint_stars,
            "faint_source": self.faint_source,
            "faint_stars": None
            if self.faint_stars is None
            else dataclasses.asdict(self.faint_stars),
            "real": self.real.to_dict(),
            "twin": self.twin.to_dict(),
            "comparison": self.comparison(),
            "seconds": self.seconds,
        }


def _adc_bits(image: np.ndarray) -> int:
    """The ADC resolution the twin writes: the frame's integer width (8-16 bits)."""
    if np.issubdtype(image.dtype, np.integer):
        return int(min(max(8 * image.dtype.itemsize, 8), 16))
    return 16


def _twin_photometry(zero_point_mag: float, *, gain: float, f_mm: float, t_s: float) -> Photometry:
    """Hp-only photometry: ``10^(-0.4 (m - ZP))`` ADU at magnitude ``m`` (colour is in ``m``)."""
    base = Photometry(colour=False)
    per_mag0_e = float(base.electrons(0.0, f_mm=f_mm, exposure_s=t_s))
    wanted_e = gain * 10.0 ** (0.4 * zero_point_mag)
    return base.replace(
        zero_point_photons_per_s_m2=base.zero_point_photons_per_s_m2 * wanted_e / per_mag0_e
    )


def field_angles_deg(camera: Camera, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
    """Angle of pixel positions from the boresight (the camera's +z axis), deg."""
    v = camera.pixel_to_vector(x_px, y_px)
    return np.degrees(np.arccos(np.clip(v[:, 2] / np.linalg.norm(v, axis=1), -1.0, 1.0)))


def _fitted_psf(real: FrameMeasurement, camera: Camera, cfg: TwinConfig) -> PSF:
    """The frame's PSF: FWHM ``a + b theta`` (least squares, b >= 0) as a Gaussian or Moffat."""
    fwhm = real.fwhm_px
    base, slope = real.median_fwhm_px, 0.0
    if fwhm.size >= 5:
        stars = real.stars[real.psf_rows]
        theta = field_angles_deg(camera, np.asarray(stars["x_px"]), np.asarray(stars["y_px"]))
        coef = np.polyfit(theta, fwhm, 1)
        if coef[0] > 0:
            base, slope = float(coef[1]), float(coef[0])
    if cfg.psf_model == "moffat":
        return MoffatPSF(fwhm_px=base, beta=cfg.moffat_beta, field_slope_px_per_deg=slope)
    return GaussianPSF(
        sigma_px=base / FWHM_PER_SIGMA, field_slope_px_per_deg=slope / FWHM_PER_SIGMA
    )


def _scaled(psf: PSF, ratio: float) -> PSF:
    """The PSF with its width (on axis and its growth over the field) times ``ratio``."""
    width = "sigma_px" if isinstance(psf, GaussianPSF) else "fwhm_px"
    return dataclasses.replace(
        psf,
        **{width: getattr(psf, width) * ratio},
        field_slope_px_per_deg=psf.field_slope_px_per_deg * ratio,
    )


def _field_catalog(real: FrameMeasurement, camera: Camera, epoch_jyear: float):
    """Catalog stars around the field (Hp, B-V), the cone's axis and radius."""
    from startrack.attitude import boresight_icrs
    from startrack.calibrate.sky.frames import catalog_at_epoch

    full = catalog_at_epoch(epoch_jyear)
    axis = boresight_icrs(real.attitude)
    radius = math.radians(0.5 * camera.fov_diagonal_deg * 1.1 + 0.5)
    return full[full.cone_indices(axis, radius)], axis, radius


def _instrumental(catalog, colour_term: float):
    """The catalog at instrumental magnitudes ``Hp + c (B-V)`` (the median B-V where none)."""
    from startrack.catalog import Catalog

    bv = catalog.bv_mag.copy()
    bv[~np.isfinite(bv)] = float(np.nanmedian(bv)) if np.any(np.isfinite(bv)) else 0.0
    return Catalog.from_arrays(
        hip=catalog.hip,
        ra_rad=catalog.ra_rad,
        dec_rad=catalog.dec_rad,
        mag=catalog.mag + colour_term * bv,
        pm_ra_mas_per_yr=catalog.pm_ra_mas_per_yr,
        pm_dec_mas_per_yr=catalog.pm_dec_mas_per_yr,
        parallax_mas=catalog.parallax_mas,
        bv_mag=catalog.bv_mag,
        epoch_jyear=catalog.epoch_jyear,
        name="twin",
    )


def digital_twin(
    frame: Any,
    camera: Camera,
    *,
    config: TwinConfig | None = None,
    photon_transfer: PhotonTransfer | None = None,
    time_utc: str | None = None,
    name: str = "frame",
) -> Twin:
    """Build the digital twin of one real frame (see the module docstring).

    Parameters
    ----------
    frame : startrack.frames.Frame
        The real frame (ADU).
    camera : Camera
        Its calibrated camera (``startrack calibrate sky``).
    config : TwinConfig, optional
    photon_transfer : PhotonTransfer, optional
        Gain from several frames (:func:`startrack.twin.sensor.photon_transfer`).
    time_utc : str, optional
        Mid-exposure time (ISO UTC): the catalog epoch; default the frame's,
        else the catalog's default epoch.
    name : str

    Raises
    ------
    ConfigError
        No gain known; an image that does not fit the camera.
    IdentificationError
        The frame is not identified.
    """
    from startrack.catalog import DEFAULT_EPOCH_JYEAR
    from startrack.centroid import estimate_background

    t0 = time.perf_counter()
    cfg = TwinConfig() if config is None else config
    image = np.asarray(frame.image)
    if image.shape[:2] != camera.shape:
        raise ConfigError(
            f"{name}: image is {image.shape[1]}x{image.shape[0]} px, the camera "
            f"{camera.width_px}x{camera.height_px} px"
        )
    if cfg.gain_e_per_adu is not None:
        gain, gain_source = cfg.gain_e_per_adu, "given"
    elif photon_transfer is not None:
        gain, gain_source = photon_transfer.gain_e_per_adu, "photon transfer"
    elif frame.gain_e_per_adu:
        gain, gain_source = float(frame.gain_e_per_adu), "frame"
    else:
        raise ConfigError(
            f"{name}: the gain is unknown: give --gain-e-per-adu, or --photon-transfer "
            "with frames of this camera at different background levels"
        )
    if frame.exposure_s:
        exposure, exposure_source = float(frame.exposure_s), "frame"
    else:
        exposure, exposure_source = DEFAULT_EXPOSURE_S, "assumed (the frame does not say)"
    if cfg.exposure_s is not None:
        exposure, exposure_source = cfg.exposure_s, "given"
    stamp = time_utc or (str(frame.timestamp).rstrip("Z") if frame.timestamp else None)
    if stamp:
        from astropy.time import Time

        epoch = float(Time(stamp, scale="utc").tt.jyear)
    else:
        epoch = DEFAULT_EPOCH_JYEAR
    background = estimate_background(image.astype(float))
    noise = noise_model(
        background.level_adu,
        difference_noise_adu(image),
        gain_e_per_adu=gain,
        bias_adu=cfg.bias_adu,
    )
    shape = fit_background_shape(image, bias_adu=noise.bias_adu)
    real = measure_frame(
        frame, camera, gain_e_per_adu=gain, epoch_jyear=epoch, vignetting=shape.vignetting
    )
    detector = Detector(
        full_well_e=None,
        dark_current_e_per_s=0.0,
        read_noise_e=noise.read_noise_e,
        prnu_rms=0.0,
        dsnu_rms=0.0,
        hot_pixel_fraction=0.0,
        bias_adu=noise.bias_adu,
        gain_e_per_adu=gain,
        adc_bits=_adc_bits(image),
        sky_e_per_px_per_s=shape.sky_adu * gain / exposure,
        sky_gradient=shape.gradient,
        vignetting=shape.vignetting,
        pitch_mm=camera.pitch_mm,
    )
    field, axis, radius = _field_catalog(real, camera, epoch)
    colour_term = real.zero_point.colour_term
    faint = None
    if cfg.faint_stars and cfg.faint_source == "model":
        # Stars to where their flux is twice the background noise: far below detection.
        faint_limit = real.zero_point.zero_point_mag - 2.5 * math.log10(
            max(2.0 * background.noise_adu, 1e-9)
        )
        field, faint = add_faint_stars(
            field,
            axis_icrs=axis,
            radius_rad=radius,
            faint_limit_mag=faint_limit,
            colour_term=colour_term,
            rng=np.random.default_rng((cfg.seed, _FAINT_STREAM)),
        )
    catalog = _instrumental(field, colour_term)
    n_added = 0 if faint is None else faint.n_added
    if cfg.faint_stars and cfg.faint_source == "frame":
        catalog, n_added = frame_stars(real, catalog, camera, vignetting=shape.vignetting)
    tuned_psf = cfg.psf is None
    psf = cfg.psf or _fitted_psf(real, camera, cfg)
    zero_point = real.zero_point.zero_point_mag

    def render_and_measure(p: PSF, zp_mag: float, seed):
        render = RenderConfig(
            exposure_s=exposure,
            mag_limit_mag=float(np.max(catalog.mag)) + 0.01,
            psf=p,
            detector=detector,
            photometry=_twin_photometry(zp_mag, gain=gain, f_mm=camera.f_mm, t_s=exposure),
        )
        out = Renderer(camera, render, catalog=catalog).render(
            real.attitude, epoch_jyear=epoch, rng=np.random.default_rng(seed)
        )
        measured = measure_frame(
            out,
            camera,
            gain_e_per_adu=gain,
            epoch_jyear=epoch,
            vignetting=shape.vignetting,
            attitude=real.attitude,
            psf_sigma_px=float(real.stars.meta["psf_sigma_px"]),
        )
        return out, measured

    # The tuning renders draw one fixed noise of their own, whatever the seed: tuned on the
    # seed's noise, the rendered width and zero point chased it (the median FWHM of 20 PSF
    # stars scatters by ~5 %), and the twin's detected count with them.
    tuning = cfg.seed if cfg.iterations == 0 else _TUNING_STREAM
    twin_frame, twin = render_and_measure(psf, zero_point, tuning)
    for _ in range(cfg.iterations):
        ratio = real.median_fwhm_px / twin.median_fwhm_px
        # Against the frame's own relation (its colour term held): a refitted colour term's
        # noise would move the rendered zero point by ~0.1 mag from seed to seed.
        offset = photometric_offset_mag(twin, real.zero_point)
        offset = offset if math.isfinite(offset) else 0.0
        redo_psf = tuned_psf and math.isfinite(ratio) and abs(ratio - 1.0) > _PSF_TOLERANCE
        if not redo_psf and abs(offset) <= _ZP_TOLERANCE_MAG:
            break
        if redo_psf:
            psf = _scaled(psf, ratio)
        zero_point -= offset
        twin_frame, twin = render_and_measure(psf, zero_point, tuning)
    if cfg.iterations:
        twin_frame, twin = render_and_measure(psf, zero_point, cfg.seed)
    return Twin(
        name=name,
        frame=frame,
        twin_frame=twin_frame,
        real=real,
        twin=twin,
        noise=noise,
        background_shape=shape,
        photon_transfer=photon_transfer,
        gain_source=gain_source,
        exposure_s=exposure,
        exposure_source=exposure_source,
        epoch_jyear=epoch,
        psf=psf,
        rendered_zero_point_mag=zero_point,
        n_faint_stars=n_added,
        faint_stars=faint,
        faint_source=cfg.faint_source if cfg.faint_stars else "off",
        seconds=time.perf_counter() - t0,
    )
