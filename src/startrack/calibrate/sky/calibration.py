"""Night-sky calibration of a real camera from its frames: identify, re-match, bundle-adjust.

:func:`calibrate_sky` takes frames already identified with the nominal
camera (:func:`startrack.calibrate.sky.frames.load_sky_frames`) and runs the
loop of :func:`startrack.pipeline.run.calibration.debiased_matches` with the
bundle adjustment as its calibrator: fit camera and attitudes to the matches,
identify every frame again from its fitted attitude with the improved camera
against every catalog star to the faint limit and a wide gate (the bundle's
own gate rejects outliers), and fit again.  A final fit on the last matches
gives the calibration.

Refraction (``refraction``): ``"auto"`` models it when every frame has a time
and the site is known (world axes ``"observed"``), else absorbs its
first-order effect per frame; ``"model"`` insists on modelling, ``"absorb"``
and ``"off"`` choose.  With a time, aberration is always modelled (world axes
``"apparent"`` or ``"observed"``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from startrack.calibrate.sky.bundle import BundleResult, bundle_adjust
from startrack.calibrate.sky.directions import world_directions, world_from_icrs
from startrack.calibrate.sky.frames import SkyFrame, faint_database
from startrack.calibrate.sky.model import CAMERA_PARAMETERS, SkyStars
from startrack.calibrate.sky.result import SkyCalibration
from startrack.camera import Camera
from startrack.checks import check_choice
from startrack.errors import CalibrationError, ConfigError

__all__ = ["REFRACTION_MODES", "SkyCalibrationConfig", "calibrate_sky"]

#: Values of ``SkyCalibrationConfig.refraction`` (CLI ``--refraction``).
REFRACTION_MODES = ("auto", "model", "absorb", "off")
# Stars a frame needs to enter the bundle (its 5 parameters and some to spare).
_MIN_FRAME_STARS = 8


@dataclass(frozen=True, kw_only=True)
class SkyCalibrationConfig:
    """Settings of :func:`calibrate_sky`.

    Parameters
    ----------
    model : {"radial", "brown"}
        Camera parameters fitted: ``f, x0, y0, k1, k2`` (radial) plus ``p1, p2`` (brown).
    refraction : {"auto", "model", "absorb", "off"}
        How refraction is handled (module docstring).
    pixel_phase : bool
        Fit the centroider's pixel-phase bias (undersampled stars).
    mag_limit : float
        Faintest catalog star re-matched, mag (inf: the whole catalog).
    passes : int
        Bundle -> re-match passes before the final fit.
    gate_sigma : float
        Re-matching gate, in the identification's sigmas.
    prior_sigma_deg : float
        Attitude uncertainty re-matching tracks with, deg.
    """

    model: str = "radial"
    refraction: str = "auto"
    pixel_phase: bool = True
    mag_limit: float = math.inf
    passes: int = 1
    gate_sigma: float = 5.0
    prior_sigma_deg: float = 0.05

    def __post_init__(self) -> None:
        check_choice("--model", self.model, CAMERA_PARAMETERS)
        check_choice("--refraction", self.refraction, REFRACTION_MODES)
        if self.passes < 1:
            raise ConfigError(f"passes must be >= 1, got {self.passes}")
        if not (self.gate_sigma > 0 and self.prior_sigma_deg > 0):
            raise ConfigError("gate_sigma and prior_sigma_deg must be > 0")


def _refraction_mode(frames: Sequence[SkyFrame], mode: str) -> str:
    """``"modelled"``, ``"absorbed"`` or ``"off"`` for these frames."""
    known = all(f.sky.time is not None and f.sky.site is not None for f in frames)
    if mode == "model" and not known:
        missing = "the site (--site)" if frames[0].sky.site is None else "a time for every frame"
        raise ConfigError(f"--refraction model needs {missing}; or use --refraction absorb")
    if mode in ("model", "auto") and known:
        return "modelled"
    return "absorbed" if mode in ("auto", "absorb") else "off"


class _Fitter:
    """The calibrator :func:`debiased_matches` calls: matches -> bundle -> (camera, priors)."""

    def __init__(self, frames: Sequence[SkyFrame], config: SkyCalibrationConfig, refraction: str):
        self.frames = {f.result.index: f for f in frames}
        self.config = config
        self.refraction = refraction
        self.last: tuple[BundleResult, SkyStars, list[int], dict, np.ndarray] | None = None
        self.database = None

    def stars(self, matches) -> tuple[SkyStars, list[int], dict, np.ndarray]:
        """World directions of the matches; frames in fit order; R_world_from_icrs of each;
        the catalog (ICRS) vectors."""
        db = self.database
        mag_of = dict(zip(db.hip.tolist(), db.mag.tolist(), strict=True)) if db else {}
        model = self.refraction == "modelled"
        order, parts, to_icrs, icrs = [], [], {}, []
        for index in matches.frame_ids:
            rows = np.flatnonzero(matches.frame == index)
            if rows.size < _MIN_FRAME_STARS or index not in self.frames:
                continue
            sky = self.frames[int(index)].sky
            axes = sky.axes(model_refraction=model)
            u = matches.u_icrs[rows]
            world = world_directions(u, sky, axes)
            to_icrs[int(index)] = world_from_icrs(u, world)
            icrs.append(u)
            hip = matches.hip[rows]
            parts.append(
                SkyStars(
                    frame=np.full(rows.size, len(order)),
                    x_px=matches.x_px[rows],
                    y_px=matches.y_px[rows],
                    sigma_px=matches.sigma_px[rows],
                    world=world,
                    mag=np.array([mag_of.get(int(h), math.nan) for h in hip]),
                    hip=hip,
                )
            )
            order.append(int(index))
        if not order:
            raise CalibrationError(
                f"no frame has {_MIN_FRAME_STARS} identified stars: nothing to calibrate"
            )
        return SkyStars.concatenate(parts), order, to_icrs, np.concatenate(icrs)

    @property
    def epoch(self) -> float:
        from startrack.catalog import DEFAULT_EPOCH_JYEAR

        epochs = [f.sky.epoch_jyear for f in self.frames.values() if f.sky.time is not None]
        return round(float(np.mean(epochs)), 3) if epochs else DEFAULT_EPOCH_JYEAR

    def __call__(self, matches, initial: Camera):
        from startrack.attitude import wahba_svd

        stars, order, to_icrs, icrs = self.stars(matches)
        camera = initial if self.last is None else self.last[0].camera
        # Start attitudes: each frame's stars through the current camera.
        atts = []
        for k in range(len(order)):
            sel = stars.frame == k
            atts.append(
                wahba_svd(
                    camera.pixel_to_vector(stars.x_px[sel], stars.y_px[sel]), stars.world[sel]
                )
            )
        warm: dict = {}
        if self.last is not None and self.last[2] == order:
            # The frames of the last fit: start from its refraction terms and phase.
            prev = self.last[0]
            warm = {
                "refraction0": np.column_stack([prev.refraction_scale, prev.refraction_angle_rad]),
                "phase0": prev.pixel_phase_px,
            }
        result = bundle_adjust(
            stars,
            camera,
            Rotation.concatenate(atts),
            model=self.config.model,
            absorb_refraction=self.refraction == "absorbed",
            pixel_phase=self.config.pixel_phase,
            **warm,
        )
        self.last = (result, stars, order, to_icrs, icrs)
        priors = {index: result.attitudes[k] * to_icrs[index] for k, index in enumerate(order)}
        return result.camera, priors


def calibrate_sky(
    frames: Sequence[SkyFrame],
    camera: Camera,
    *,
    config: SkyCalibrationConfig | None = None,
) -> SkyCalibration:
    """Calibrate one camera from identified night-sky frames.

    Parameters
    ----------
    frames : sequence of SkyFrame
        From :func:`startrack.calibrate.sky.frames.load_sky_frames`.
    camera : Camera
        The nominal camera the frames were identified with.
    config : SkyCalibrationConfig, optional

    Returns
    -------
    SkyCalibration

    Raises
    ------
    CalibrationError
        No frame was identified, or the fit failed.
    """
    from startrack.pipeline.run.calibration import debiased_matches

    t0 = time.perf_counter()
    cfg = config if config is not None else SkyCalibrationConfig()
    identified = [f.result for f in frames if f.result.identified]
    if not identified:
        raise CalibrationError(
            "no frame was identified with the nominal camera: nothing to calibrate"
        )
    refraction = _refraction_mode(frames, cfg.refraction)
    # The search found the plate scale of each frame: start from their median.
    scale = float(np.median([r.focal_scale for r in identified if math.isfinite(r.focal_scale)]))
    start = camera.replace(f_mm=camera.f_mm * scale)
    fitter = _Fitter(frames, cfg, refraction)
    from startrack.attitude import boresight_icrs, from_radec_roll

    boresights = [
        boresight_icrs(from_radec_roll(r.ra_deg, r.dec_deg, r.roll_deg)) for r in identified
    ]
    radius_deg = 0.5 * camera.fov_diagonal_deg * 1.1 + 0.5
    fitter.database = faint_database(
        boresights, radius_deg, epoch_jyear=fitter.epoch, mag_limit=cfg.mag_limit
    )
    matches = debiased_matches(
        identified,
        start,
        passes=cfg.passes,
        gate_sigma=cfg.gate_sigma,
        calibrate=fitter,
        identify_options={"database": fitter.database},
        prior_sigma_deg=cfg.prior_sigma_deg,
    )
    fitter(matches, start)
    result, _, order, to_icrs, icrs = fitter.last
    return SkyCalibration.build(
        frames=list(frames),
        nominal=camera,
        bundle=result,
        stars=result.stars,
        u_icrs=icrs,
        order=order,
        world_from_icrs=to_icrs,
        refraction=refraction,
        config=cfg,
        seconds=time.perf_counter() - t0,
    )
