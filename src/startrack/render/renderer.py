"""The renderer: camera + attitude + catalog -> a :class:`~startrack.frames.Frame`.

One frozen :class:`RenderConfig` holds the settings (exposure, magnitude limit,
PSF, detector, photometry); a :class:`Renderer` binds it to a camera and a
catalog and renders frames for attitudes; :func:`render_frame` is the
one-call convenience.  Per frame:

1. :func:`~startrack.render.scene.select_stars`: catalog cone, epoch, projection;
2. :mod:`~startrack.render.photometry`: magnitudes -> electrons;
3. :mod:`~startrack.render.smear`: sub-exposure positions along each streak;
4. :class:`~startrack.render.psf.PSF` (``for_camera``): one stamp per star, added
   into the canvas by a compiled kernel (stars just off the detector spill in);
5. :class:`~startrack.render.detector.Detector`: noise, fixed pattern, ADC.

With an :class:`~startrack.sky.Observer` time, :mod:`~startrack.render.environment`
adds planets, the Moon, the Sun, the Earth, stray light, exclusion and colours.

The truth table lists every star whose stamp touches the detector, with its
mid-exposure position (``in_frame`` False when its centre is off the detector).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from startrack.camera import Camera, is_camera
from startrack.catalog import CATALOG_EPOCH_JYEAR, DEFAULT_EPOCH_JYEAR, Catalog
from startrack.checks import check_finite
from startrack.errors import AttitudeError, ConfigError
from startrack.frames import Frame
from startrack.render.detector import Detector
from startrack.render.environment import Environment, frame_environment
from startrack.render.photometry import Photometry
from startrack.render.psf import PSF, GaussianPSF, field_positions
from startrack.render.scene import SceneStars, field_radius_rad, select_stars
from startrack.render.smear import as_rate_rad_per_s, path_vectors, sample_times_s
from startrack.sky import Observer

__all__ = ["DEFAULT_MAG_LIMIT_MAG", "RenderConfig", "Renderer", "default_catalog", "render_frame"]

#: Stars are rendered down to this magnitude (fainter than a tracker detects,
#: so the faint-star background is realistic).
DEFAULT_MAG_LIMIT_MAG = 8.0
# Sub-exposure samples along a streak are at most this far apart (px), and at
# most half the PSF width: the ripple of a sampled Gaussian streak relative to
# the continuous one is exp(-2 pi^2 sigma^2 / step^2) <= exp(-79) at step =
# sigma / 2, i.e. the sum is the continuous streak.
_SMEAR_STEP_PX = 0.5


@functools.lru_cache(maxsize=4)
def default_catalog(mag_limit_mag: float = DEFAULT_MAG_LIMIT_MAG) -> Catalog:
    """Hipparcos-2 to ``mag_limit_mag`` at its own epoch (loaded once per process)."""
    return Catalog.load(mag_limit=mag_limit_mag, epoch_jyear=CATALOG_EPOCH_JYEAR)


@functools.lru_cache(maxsize=64)
def _timestamp(epoch_jyear: float) -> str:
    from astropy.time import Time

    return Time(epoch_jyear, format="jyear", scale="tt").utc.isot + "Z"


def _check_epoch(epoch_jyear: Any, observer: Observer | None = None) -> float:
    if epoch_jyear is None and observer is not None and observer.has_time:
        return float(observer.epoch_jyear)  # proper motion to the frame time
    if epoch_jyear is None:
        return DEFAULT_EPOCH_JYEAR
    try:
        value = float(epoch_jyear)
    except (TypeError, ValueError):
        raise ConfigError(f"epoch_jyear must be a Julian year, got {epoch_jyear!r}") from None
    if not math.isfinite(value) or not 1000.0 <= value <= 3000.0:
        raise ConfigError(f"epoch_jyear must be within 1000-3000, got {epoch_jyear!r}")
    return value


def as_attitude(attitude: Rotation | ArrayLike) -> Rotation:
    """A single finite ``R_cam_from_icrs`` from a Rotation or ``(ra_deg, dec_deg, roll_deg)``."""
    if isinstance(attitude, Rotation):
        if not attitude.single:
            raise AttitudeError("attitude must be a single rotation, got a stack")
        q = attitude.as_quat()
        if not np.all(np.isfinite(q)):
            raise AttitudeError("attitude quaternion must be finite (got NaN or inf)")
        return attitude
    values = np.asarray(attitude, dtype=float)
    if values.shape != (3,):
        raise AttitudeError(
            "attitude must be a scipy Rotation or (ra_deg, dec_deg, roll_deg), "
            f"got shape {values.shape}"
        )
    from startrack.attitude import from_radec_roll

    return from_radec_roll(*values)


__all__ += ["as_attitude"]


@dataclass(frozen=True)
class _Paths:
    """Sub-exposure star positions (N, K) and streak ends (N, 2), px."""

    x: NDArray
    y: NDArray
    ends_x: NDArray
    ends_y: NDArray

    @property
    def n_samples(self) -> int:
        return int(self.x.shape[1])


@dataclass(frozen=True, kw_only=True)
class RenderConfig:
    """Settings of a rendered frame (immutable; ``replace`` for variants).

    Parameters
    ----------
    exposure_s : float
        Exposure time, s (default 0.1, the seed sensor's).
    mag_limit_mag : float
        Render stars down to this magnitude (default 8.0).
    psf : PSF
        Point-spread function (default ``GaussianPSF(sigma_px=1.0)``).
    detector : Detector
        Detector and noise model (default :class:`Detector` defaults).
    photometry : Photometry
        Zero point, f-number, QE, transmission (default f/2, QE 0.6, T 0.8).
    smear_step_px : float
        Largest spacing of sub-exposure positions along a streak, px (default
        0.5; never more than half the PSF width).
    environment : Environment
        Bodies, stray light and exclusion of frames with an observer time
        (default :class:`~startrack.render.environment.Environment`: all on).
    """

    exposure_s: float = 0.1
    mag_limit_mag: float = DEFAULT_MAG_LIMIT_MAG
    psf: PSF = field(default_factory=GaussianPSF)
    detector: Detector = field(default_factory=Detector)
    photometry: Photometry = field(default_factory=Photometry)
    smear_step_px: float = _SMEAR_STEP_PX
    environment: Environment = field(default_factory=Environment)

    def __post_init__(self) -> None:
        for name, low in (("exposure_s", 0.0), ("mag_limit_mag", None)):
            object.__setattr__(self, name, check_finite(name, getattr(self, name), low=low))
        if not isinstance(self.psf, PSF):
            raise ConfigError(f"psf must be a PSF object, got {type(self.psf).__name__}")
        if not isinstance(self.detector, Detector):
            raise ConfigError(f"detector must be a Detector, got {type(self.detector).__name__}")
        if not isinstance(self.photometry, Photometry):
            raise ConfigError(
                f"photometry must be a Photometry, got {type(self.photometry).__name__}"
            )
        step = float(self.smear_step_px)
        if not 0 < step <= 1:
            raise ConfigError(f"smear_step_px must be within (0, 1], got {self.smear_step_px!r}")
        object.__setattr__(self, "smear_step_px", step)
        if not isinstance(self.environment, Environment):
            raise ConfigError(f"environment must be an Environment, got {self.environment!r}")

    def replace(self, **changes: Any) -> RenderConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


class Renderer:
    """Renders frames of one camera with one configuration.

    Parameters
    ----------
    camera : Camera
    config : RenderConfig, optional
    catalog : Catalog, optional
        Default: Hipparcos-2 to ``config.mag_limit_mag`` (:func:`default_catalog`).

    Examples
    --------
    >>> r = Renderer(Camera.seed_default())
    >>> frame = r.render((83.8, -5.4, 0.0), rng=1)   # doctest: +SKIP
    """

    def __init__(
        self,
        camera: Camera,
        config: RenderConfig | None = None,
        *,
        catalog: Catalog | None = None,
    ) -> None:
        if not is_camera(camera):
            raise ConfigError(f"camera must be a camera model, got {type(camera).__name__}")
        self.camera = camera
        self.config = RenderConfig() if config is None else config
        if not isinstance(self.config, RenderConfig):
            raise ConfigError(f"config must be a RenderConfig, got {type(config).__name__}")
        self.catalog = default_catalog(self.config.mag_limit_mag) if catalog is None else catalog
        half_field_deg = math.degrees(field_radius_rad(camera))
        #: The PSF bound to this camera (an optical or file PSF sampled over the field once).
        self.psf = self.config.psf.for_camera(camera, f_number=self.config.photometry.f_number)
        self._psf_radius_px = float(self.psf.radius_px(half_field_deg * 1.1))
        self._rad_per_px = camera.pitch_mm / camera.f_mm
        self._radius_cache: dict[float, float] = {}
        self._local = threading.local()

    def __repr__(self) -> str:
        return f"Renderer({self.camera!r}, {self.config!r}, catalog={self.catalog!r})"

    # ------------------------------------------------------------------ scene
    def _margin_px(self, smear_rad: float) -> float:
        # Distortion can stretch the pixel scale near the edge; 1.5x covers it.
        return self._psf_radius_px + 1.5 * smear_rad / self._rad_per_px + 2.0

    def scene(
        self,
        attitude: Rotation | ArrayLike,
        *,
        epoch_jyear: float | None = None,
        rate_deg_per_s: ArrayLike | None = None,
        observer: Observer | None = None,
    ) -> SceneStars:
        """Stars near the field at mid-exposure (before any drawing), at their
        apparent directions for ``observer`` (catalog directions without a time)."""
        att = as_attitude(attitude)
        epoch = _check_epoch(epoch_jyear, observer)
        rate = as_rate_rad_per_s(rate_deg_per_s)
        smear = float(np.linalg.norm(rate)) * self.config.exposure_s
        margin = self._margin_px(smear)
        key = round(margin, 3)
        if key not in self._radius_cache:
            self._radius_cache[key] = field_radius_rad(self.camera, margin_px=margin)
        return select_stars(
            self.camera,
            att,
            self.catalog,
            epoch_jyear=epoch,
            margin_px=margin,
            extra_radius_rad=0.5 * smear,
            radius_rad=self._radius_cache[key],
            mag_limit_mag=self.config.mag_limit_mag,
            observer=observer,
        )

    # ------------------------------------------------------------------ render
    def render(
        self,
        attitude: Rotation | ArrayLike,
        *,
        epoch_jyear: float | None = None,
        rate_deg_per_s: ArrayLike | None = None,
        noiseless: bool = False,
        rng: np.random.Generator | int | None = None,
        timestamp: str | None = None,
        observer: Observer | None = None,
    ) -> Frame:
        """Render one frame.

        Parameters
        ----------
        attitude : Rotation or (ra_deg, dec_deg, roll_deg)
            ``R_cam_from_icrs`` at mid-exposure.
        epoch_jyear : float, optional
            Observation epoch (Julian year), default J2026.0.
        rate_deg_per_s : array_like of 3, optional
            Camera angular velocity in the camera frame, deg/s (smear).
        noiseless : bool
            Use :meth:`Detector.noiseless` (no random noise, no fixed pattern).
        rng : Generator, int or None
            Source of the frame's noise (``np.random.default_rng(rng)``); the
            fixed pattern comes from ``detector.sensor_seed`` instead.
        timestamp : str, optional
            ISO-8601 UTC mid-exposure time (default: the observer's time, else
            the epoch's); a timestamp alone never switches aberration on.
        observer : Observer, optional
            When and from where (:class:`startrack.sky.Observer`, one frame):
            with a time, stars are drawn at their apparent directions
            (parallax, the Sun's deflection, aberration), the real sky
                (:attr:`RenderConfig.environment`, colours), and the frame's
            timestamp and epoch are the observer's; the frame's meta records
            it (``aberration``, ``observer_bcrs_velocity_km_s``, ...).

        Returns
        -------
        Frame
        """
        cfg = self.config
        cam = self.camera
        att = as_attitude(attitude)
        observer = Observer() if observer is None else observer
        if observer.has_time and timestamp is not None:
            raise ConfigError("give a timestamp or an observer with a time, not both")
        timestamp = observer.iso_utc if timestamp is None else timestamp
        epoch = _check_epoch(epoch_jyear, observer)
        rate = as_rate_rad_per_s(rate_deg_per_s)
        gen = np.random.default_rng(rng)
        detector = cfg.detector.noiseless() if noiseless else cfg.detector
        t_exp = cfg.exposure_s
        stars = self.scene(
            att, epoch_jyear=epoch, rate_deg_per_s=np.degrees(rate), observer=observer
        )
        margin = self._margin_px(float(np.linalg.norm(rate)) * t_exp)
        env = frame_environment(cam, att, observer, cfg, margin_px=margin)
        if env is not None:
            stars, body = env.scene(stars)  # occulted stars out, planets in
            detector = env.detector(detector)  # plus stray light
        real_sky = env is not None
        electrons = cfg.photometry.electrons(
            stars.mag, f_mm=cam.f_mm, exposure_s=t_exp, bv_mag=stars.bv_mag, real_sky=real_sky
        )
        paths = self._paths(stars, rate, t_exp)
        signal, sel, peak_e = self._draw(stars, paths, electrons)
        if env is not None:
            env.draw(signal, cam, self.psf)  # the Moon, the Sun, the Earth
        readout = detector.read_out(signal, exposure_s=t_exp, rng=gen)
        saturated = self._saturated(stars, peak_e, detector, t_exp)
        columns = self._truth_columns(stars, sel, electrons, saturated, peak_e, paths)
        if env is not None:
            env.truth(columns, body[sel], stars.bv_mag[sel], detector=detector, exposure_s=t_exp)
        meta = {
            "renderer": "startrack.render",
            "psf": repr(cfg.psf),
            "detector": detector.to_dict(),
            "photometry": dataclasses.asdict(cfg.photometry),
            "mag_limit_mag": cfg.mag_limit_mag,
            "rate_deg_per_s": [float(v) for v in np.degrees(rate)],
            "noiseless": bool(noiseless),
            "n_smear_samples": int(paths.n_samples),
            "sensor_seed": detector.sensor_seed,
            "noise_mode": readout.noise_mode,
            "cosmic_rays": readout.cosmic_rays,
            "catalog": getattr(self.catalog, "name", "custom"),
            **observer.sidecar_record(),
            **({} if env is None else env.meta()),
        }
        adc = readout.units == "adu"
        return Frame(
            image=readout.image,
            units=readout.units,
            exposure_s=t_exp,
            timestamp=timestamp if timestamp is not None else _timestamp(epoch),
            epoch_jyear=epoch,
            camera=cam,
            attitude=att,
            stars=columns,  # the Frame makes its Table on first access (~1.5 ms)
            gain_e_per_adu=detector.gain_e_per_adu if adc else None,
            bias_adu=detector.bias_adu if adc else None,
            meta=meta,
        )

    # ------------------------------------------------------------------ steps
    def _paths(self, stars: SceneStars, rate: NDArray, t_exp: float) -> _Paths:
        """Sub-exposure positions (N, K) and streak ends (-T/2, +T/2) of every star."""
        cam, psf = self.camera, self.psf
        n = len(stars)
        if not (np.any(rate) and t_exp > 0 and n):
            x, y = stars.x_px[:, None], stars.y_px[:, None]
            return _Paths(x=x, y=y, ends_x=np.repeat(x, 2, 1), ends_y=np.repeat(y, 2, 1))
        ends = path_vectors(stars.s_cam, rate, np.array([-0.5 * t_exp, 0.5 * t_exp]))
        ex, ey, _ = cam.vector_to_pixel(ends.reshape(-1, 3))
        ends_x, ends_y = ex.reshape(n, 2), ey.reshape(n, 2)
        length = np.hypot(ends_x[:, 1] - ends_x[:, 0], ends_y[:, 1] - ends_y[:, 0])
        max_len = float(np.nanmax(length, initial=0.0))
        width = float(np.min(psf.width_px(stars.field_angle_deg), initial=psf.base_width_px))
        step = min(self.config.smear_step_px, 0.5 * width)
        k = max(1, math.ceil(max_len / step))
        if k == 1:
            x, y = stars.x_px[:, None], stars.y_px[:, None]
        else:
            pv = path_vectors(stars.s_cam, rate, sample_times_s(t_exp, k))
            x, y, _ = cam.vector_to_pixel(pv.reshape(-1, 3))
            x, y = x.reshape(n, k), y.reshape(n, k)
        return _Paths(x=x, y=y, ends_x=ends_x, ends_y=ends_y)

    def _draw(
        self, stars: SceneStars, paths: _Paths, electrons: NDArray
    ) -> tuple[NDArray[np.float32], NDArray[np.intp], NDArray]:
        """Expected star electrons per pixel; indices of the stars drawn; their peaks."""
        psf = self.psf
        h, w = self.camera.shape
        px, py = paths.x, paths.y
        n = px.shape[0]
        ok = np.all(np.isfinite(px), axis=1) & np.all(np.isfinite(py), axis=1)
        # One stamp size for all stars (batched drawing): widest PSF + longest streak.
        widest = float(np.max(psf.width_px(stars.field_angle_deg), initial=psf.base_width_px))
        radius = psf.radius_for_width(widest)
        with np.errstate(invalid="ignore"):
            xmin, xmax = np.min(px, axis=1), np.max(px, axis=1)
            ymin, ymax = np.min(py, axis=1), np.max(py, axis=1)
        span_x = float(np.max(xmax - xmin, initial=0.0, where=ok))
        span_y = float(np.max(ymax - ymin, initial=0.0, where=ok))
        nx = 2 * math.ceil(radius + 0.5 * span_x) + 2
        ny = 2 * math.ceil(radius + 0.5 * span_y) + 2
        cx = np.where(ok, 0.5 * (xmin + xmax), 0.0)
        cy = np.where(ok, 0.5 * (ymin + ymax), 0.0)
        x0 = np.floor(cx + 0.5).astype(np.int64) - nx // 2
        y0 = np.floor(cy + 0.5).astype(np.int64) - ny // 2
        # A star is drawn (and listed) when its stamp touches the detector.
        sel = np.flatnonzero(ok & (x0 + nx > 0) & (x0 < w) & (y0 + ny > 0) & (y0 < h))
        signal = self._signal_buffer()
        peak_e = np.zeros(n)
        if sel.size:
            field = field_positions(
                stars.s_cam[sel],
                stars.x_px[sel],
                stars.y_px[sel],
                angle_deg=stars.field_angle_deg[sel],
            )
            # The kernel adds star by star, in order: the canvas is a pure
            # function of the stars (no reordering, no threads).
            peak_e[sel] = psf.add_to_canvas(
                signal,
                px[sel],
                py[sel],
                x0_px=x0[sel],
                y0_px=y0[sel],
                nx=nx,
                ny=ny,
                electrons=electrons[sel],
                field=field,
            )
        return signal, sel, peak_e

    def _signal_buffer(self) -> NDArray[np.float32]:
        """A zeroed (H, W) float32 canvas, reused per thread: zeroing 4 MB in place
        is cheaper than faulting in fresh pages for every frame."""
        buf = getattr(self._local, "signal", None)
        if buf is None or buf.shape != self.camera.shape:
            buf = np.zeros(self.camera.shape, np.float32)
            self._local.signal = buf
        else:
            buf.fill(0.0)
        return buf

    def _saturated(
        self, stars: SceneStars, peak_e: NDArray, detector: Detector, t_exp: float
    ) -> NDArray[np.bool_]:
        """Whether the expected charge of a star's brightest pixel (its own peak
        plus the background there) reaches the full well or the ADC top."""
        h, w = self.camera.shape
        bg_mean = detector.background_mean_e((h, w), t_exp)
        if np.ndim(bg_mean):
            rr = np.clip(np.rint(stars.y_px), 0, h - 1).astype(np.intp)
            cc = np.clip(np.rint(stars.x_px), 0, w - 1).astype(np.intp)
            bg_at = np.asarray(bg_mean)[rr, cc]
        else:
            bg_at = float(bg_mean)
        return peak_e + bg_at >= detector.saturation_e

    def _truth_columns(
        self,
        stars: SceneStars,
        sel: NDArray,
        electrons: NDArray,
        saturated: NDArray,
        peak_e: NDArray,
        paths: _Paths,
    ) -> dict[str, NDArray]:
        """The truth table's columns, in order (``Frame.stars``)."""
        widths = np.broadcast_to(self.psf.width_px(stars.field_angle_deg), (len(stars),))
        return {
            "hip": stars.hip[sel],
            "mag": stars.mag[sel],
            "x_px": stars.x_px[sel],
            "y_px": stars.y_px[sel],
            "electrons": electrons[sel],
            "in_frame": stars.in_frame[sel],
            "saturated": saturated[sel],
            "ra_deg": stars.ra_deg[sel],
            "dec_deg": stars.dec_deg[sel],
            "peak_e": peak_e[sel],
            "psf_width_px": np.asarray(widths)[sel],
            "field_angle_deg": stars.field_angle_deg[sel],
            "x_start_px": paths.ends_x[sel, 0],
            "y_start_px": paths.ends_y[sel, 0],
            "x_end_px": paths.ends_x[sel, 1],
            "y_end_px": paths.ends_y[sel, 1],
        }


# Renderers reused by render_frame, keyed by (camera, config, catalog identity);
# the entry holds the catalog, so its id cannot be reused while cached.
_RENDERERS: dict[tuple, Renderer] = {}
_MAX_RENDERERS = 8


def _renderer_for(camera: Camera, config: RenderConfig, catalog: Catalog | None) -> Renderer:
    key = (camera, config, None if catalog is None else id(catalog))
    renderer = _RENDERERS.get(key)
    if renderer is None or (catalog is not None and renderer.catalog is not catalog):
        renderer = Renderer(camera, config, catalog=catalog)
        if len(_RENDERERS) >= _MAX_RENDERERS:
            _RENDERERS.pop(next(iter(_RENDERERS)))
        _RENDERERS[key] = renderer
    return renderer


def render_frame(
    camera: Camera,
    attitude: Rotation | ArrayLike,
    *,
    catalog: Catalog | None = None,
    exposure_s: float = 0.1,
    epoch_jyear: float | None = None,
    rate_deg_per_s: ArrayLike | None = None,
    psf: PSF | None = None,
    detector: Detector | None = None,
    photometry: Photometry | None = None,
    mag_limit_mag: float = DEFAULT_MAG_LIMIT_MAG,
    noiseless: bool = False,
    rng: np.random.Generator | int | None = None,
    sensor_seed: int | None = None,
    timestamp: str | None = None,
    config: RenderConfig | None = None,
    observer: Observer | None = None,
) -> Frame:
    """Render one frame (the one-call form of :class:`Renderer`).

    Parameters
    ----------
    camera : Camera
    attitude : Rotation or (ra_deg, dec_deg, roll_deg)
        ``R_cam_from_icrs`` at mid-exposure.
    catalog : Catalog, optional
        Default: Hipparcos-2 (cached per process).
    exposure_s : float
        Exposure, s (default 0.1).
    epoch_jyear : float, optional
        Observation epoch, default J2026.0.
    rate_deg_per_s : array_like of 3, optional
        Angular rate in the camera frame, deg/s.
    psf, detector, photometry : optional
        Defaults of :class:`RenderConfig`.
    mag_limit_mag : float
        Faintest magnitude drawn (default 8.0).
    noiseless : bool
        No random noise or fixed pattern.
    rng : Generator, int or None
        Frame noise source.
    sensor_seed : int, optional
        Fixed-pattern (PRNU/DSNU/hot pixel) seed, i.e. which physical sensor;
        overrides ``detector.sensor_seed`` (default 0).
    timestamp : str, optional
        ISO-8601 UTC mid-exposure time (default: from the epoch).
    config : RenderConfig, optional
        Use these settings instead of the individual keywords above.
    observer : Observer, optional
        Frame time and spacecraft state for apparent directions and the
        real sky (:meth:`Renderer.render`); default none (catalog directions).

    Returns
    -------
    Frame
    """
    if config is None:
        config = RenderConfig(
            exposure_s=exposure_s,
            mag_limit_mag=mag_limit_mag,
            psf=GaussianPSF() if psf is None else psf,
            detector=Detector() if detector is None else detector,
            photometry=Photometry() if photometry is None else photometry,
        )
    if sensor_seed is not None:
        config = config.replace(detector=config.detector.replace(sensor_seed=sensor_seed))
    renderer = _renderer_for(camera, config, catalog)
    return renderer.render(
        attitude,
        epoch_jyear=epoch_jyear,
        rate_deg_per_s=rate_deg_per_s,
        noiseless=noiseless,
        rng=rng,
        timestamp=timestamp,
        observer=observer,
    )
