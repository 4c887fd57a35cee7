"""The paper's ground-calibration procedures as runnable steps, and the full sequence.

:class:`GroundConfig` holds one campaign's settings (truth sensor, noise,
positions, frames, pointings ...).  Each ``run_*`` function simulates one
procedure and returns a :class:`Step` (method name, estimate, truth and the
objects needed for plots); :func:`run_all` chains them in the paper's order
(principal point first, then focal length, tilt, distortion) and builds the
calibrated camera.  Every step draws from its own child of
``np.random.SeedSequence(seed)``, so a step's numbers do not depend on which
other steps ran.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from startrack.calibrate.ground.coefficient import fit_coefficients
from startrack.calibrate.ground.distortion import corner_distortion_px, fit_distortion
from startrack.calibrate.ground.equipment import (
    ImageMeasure,
    LabSetup,
    Measure,
    Mounting,
    PointMeasure,
    StarSimulator,
    Turntable,
    seed_truth_camera,
)
from startrack.calibrate.ground.field import (
    FieldObservation,
    FieldSite,
    field_calibration,
    observe_field,
)
from startrack.calibrate.ground.focal_length import fit_focal_length
from startrack.calibrate.ground.principal_point import (
    principal_point_circle,
    principal_point_shrinking,
)
from startrack.calibrate.ground.sky import SkyObservations, observe_night_sky
from startrack.calibrate.ground.tilt import tilt_from_circle, tilt_from_star_pair
from startrack.camera import Camera
from startrack.checks import check_choice
from startrack.errors import ConfigError

__all__ = [
    "METHODS",
    "GroundConfig",
    "Step",
    "combined_tilt",
    "run_all",
    "run_coefficient",
    "run_distortion",
    "run_field",
    "run_focal_length",
    "run_method",
    "run_principal_point",
    "run_tilt",
]

METHODS = ("coefficient", "principal-point", "focal-length", "tilt", "distortion", "field", "all")
_STEP_KEYS = {m: i for i, m in enumerate(METHODS)}


@dataclass(frozen=True, kw_only=True)
class GroundConfig:
    """Settings of a simulated ground-calibration campaign.

    Parameters
    ----------
    truth : Camera
        The simulated sensor (default: seed camera, k1 giving 2 px at the corner).
    initial : Camera, optional
        The uncalibrated design values (default: the truth with the seed
        paper's initial f = 41 mm, principal point (45, 15) um, no distortion).
    sigma_px : float
        Per-frame centroid noise of the point-level sensor, px.
    image_level : bool
        Render and centroid frames instead of the point-level sensor.
    magnitude_mag : float
        Star-simulator magnitude (image level).
    n_positions : int
        Roll positions per 360 deg revolution.
    n_frames : int
        Frames averaged per position / pointing.
    cone_angles_deg : tuple of float
        Star-simulator angles from the roll axis for the circle fit, deg.
    n_grid : int
        Coefficient-method grid per axis.
    order : int
        Coefficient-method polynomial order.
    surface : str
        Coefficient-method surface (``direction`` = eq. 2, or ``tangent``).
    n_pointings : int
        Night-sky pointings (focal length, distortion).
    mag_limit : float
        Faintest catalog star used on the night sky, mag.
    angle_error_arcsec, wobble_arcsec : float
        Turntable errors (1 sigma), arcsec.
    misalignment_arcsec : float
        Boresight-to-roll-axis misalignment of the mounting (1 sigma per axis), arcsec.
    focal_radius_px : float
        Pairs for the focal length lie within this distance of the principal point.
    central_radius_px : float
        Central star of a distortion pair lies within this distance.
    clock_jitter_s, clock_offset_s : float
        Field observation timestamp errors, s.
    seed : int
        Master seed.
    progress : bool
        Show progress bars.
    """

    truth: Camera = field(default_factory=seed_truth_camera)
    initial: Camera | None = None
    sigma_px: float = 0.1
    image_level: bool = False
    magnitude_mag: float = 4.0
    n_positions: int = 36
    n_frames: int = 10
    cone_angles_deg: tuple[float, ...] = (5.0,)
    n_grid: int = 15
    order: int = 2
    surface: str = "direction"
    n_pointings: int = 100
    mag_limit: float = 6.5
    angle_error_arcsec: float = 1.0
    wobble_arcsec: float = 0.5
    misalignment_arcsec: float = 0.5
    focal_radius_px: float = 100.0
    central_radius_px: float = 120.0
    clock_jitter_s: float = 0.01
    clock_offset_s: float = 0.0
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if self.n_positions < 3:
            raise ConfigError(f"n_positions must be >= 3, got {self.n_positions}")
        if self.n_frames < 1:
            raise ConfigError(f"n_frames must be >= 1, got {self.n_frames}")
        if self.n_pointings < 1:
            raise ConfigError(f"n_pointings must be >= 1, got {self.n_pointings}")
        if self.surface not in ("direction", "tangent"):
            raise ConfigError(f"surface must be direction or tangent, got {self.surface!r}")

    @property
    def initial_camera(self) -> Camera:
        if self.initial is not None:
            return self.initial
        # The paper's design values on the truth's detector.
        geometry = ("width_px", "height_px", "pitch_mm")
        return Camera.seed_initial_guess().replace(**{k: getattr(self.truth, k) for k in geometry})

    def rng(self, method: str, given: np.random.Generator | None = None) -> np.random.Generator:
        """``given`` if not None, else the step's own generator (independent of the others)."""
        if given is not None:
            return given
        child = np.random.SeedSequence(self.seed).spawn(len(METHODS))[_STEP_KEYS[method]]
        return np.random.default_rng(child)

    def measure(self) -> Measure:
        if self.image_level:
            return ImageMeasure(camera=self.truth, magnitude_mag=self.magnitude_mag)
        return PointMeasure(camera=self.truth, sigma_px=self.sigma_px)

    def lab(self, rng: np.random.Generator) -> LabSetup:
        return LabSetup(
            measure=self.measure(),
            turntable=Turntable(
                angle_error_arcsec=self.angle_error_arcsec, wobble_arcsec=self.wobble_arcsec
            ),
            simulator=StarSimulator(magnitude_mag=self.magnitude_mag),
            mounting=Mounting.random(misalignment_arcsec=self.misalignment_arcsec, rng=rng),
        )


@dataclass
class Step:
    """One procedure's outcome: ``method``, ``estimate`` and ``truth`` (JSON-ready dicts)."""

    method: str
    estimate: dict[str, Any]
    truth: dict[str, Any]
    camera: Any = None
    artifacts: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "estimate": self.estimate, "truth": self.truth}


def _catalog(mag_limit: float):
    from startrack.catalog import Catalog

    return Catalog.load(mag_limit=mag_limit)


def _truth_pp(cam: Camera) -> dict[str, float]:
    x, y = cam.principal_point_px
    return {"x0_mm": cam.x0_mm, "y0_mm": cam.y0_mm, "x_px": x, "y_px": y}


def run_principal_point(cfg: GroundConfig, *, rng=None) -> Step:
    """Methods 1 (shrinking circle) and 2 (circle fit) on the turntable; method 2 is adopted."""
    rng = cfg.rng("principal-point", rng)
    setup = cfg.lab(rng)
    circle = principal_point_circle(
        setup,
        cone_angles_deg=cfg.cone_angles_deg,
        n_positions=cfg.n_positions,
        n_frames=cfg.n_frames,
        rng=rng,
    )
    shrink = principal_point_shrinking(setup, n_frames=cfg.n_frames, rng=rng)
    est = circle.to_dict()
    est["shrinking"] = shrink.to_dict()
    cam = cfg.initial_camera.replace(x0_mm=circle.x0_mm, y0_mm=circle.y0_mm)
    return Step(
        "principal-point",
        est,
        _truth_pp(cfg.truth),
        camera=cam,
        artifacts={"circle": circle, "shrinking": shrink, "setup": setup},
    )


def _observe_sky(cfg: GroundConfig, rng) -> SkyObservations:
    """The night-sky observations of ``cfg`` (pointings x frames, averaged centroids)."""
    return observe_night_sky(
        cfg.measure(),
        _catalog(cfg.mag_limit),
        n_pointings=cfg.n_pointings,
        n_frames=cfg.n_frames,
        mag_limit=cfg.mag_limit,
        progress=cfg.progress,
        rng=rng,
    )


def run_focal_length(
    cfg: GroundConfig, *, camera: Camera | None = None, rng=None, fit_principal_point: bool = False
) -> Step:
    """Night-sky pairs near the principal point, eq. (6)."""
    rng = cfg.rng("focal-length", rng)
    start = camera or cfg.initial_camera.replace(x0_mm=cfg.truth.x0_mm, y0_mm=cfg.truth.y0_mm)
    obs = _observe_sky(cfg, rng)
    res = fit_focal_length(
        obs,
        camera=start,
        max_radius_px=cfg.focal_radius_px,
        fit_principal_point=fit_principal_point,
    )
    truth = {"f_mm": cfg.truth.f_mm}
    if fit_principal_point:
        truth.update(x0_mm=cfg.truth.x0_mm, y0_mm=cfg.truth.y0_mm)
    return Step(
        "focal-length",
        {**res.to_dict(), "n_stars": len(obs)},
        truth,
        camera=res.camera,
        artifacts={"sky": obs, "result": res},
    )


def run_tilt(cfg: GroundConfig, *, camera: Camera | None = None, rng=None) -> Step:
    """Method i (circle residuals about the principal point) and method ii (star pair)."""
    rng = cfg.rng("tilt", rng)
    cam = camera or cfg.truth.replace(tilt_rad=0.0, tilt_azimuth_rad=0.0)
    setup = cfg.lab(rng)
    # Principal point unaffected by tilt: the small-circle limit (method 1).
    pp = principal_point_shrinking(setup, n_frames=cfg.n_frames, rng=rng)
    big = principal_point_circle(
        setup, cone_angles_deg=8.0, n_positions=cfg.n_positions, n_frames=cfg.n_frames, rng=rng
    )
    obs = big.observations[0]
    t1 = tilt_from_circle(
        obs.x_px,
        obs.y_px,
        principal_point_px=(pp.x_px, pp.y_px),
        camera=cam,
        principal_point_sigma_px=max(pp.sigma_px),
    )
    t2 = tilt_from_star_pair(
        cfg.measure(),
        camera=cam,
        separation_deg=9.0,
        n_positions=cfg.n_positions,
        n_frames=cfg.n_frames,
        rng=rng,
    )
    truth_az = (cfg.truth.tilt_azimuth_rad - cfg.truth.rotation_rad) % (2 * math.pi)
    if cfg.truth.tilt_rad < 0:
        truth_az = (truth_az + math.pi) % (2 * math.pi)
    est = {**t1.to_dict(), "star_pair": t2.to_dict()}
    truth = {
        "tilt_deg": abs(math.degrees(cfg.truth.tilt_rad)),
        "tilt_azimuth_deg": math.degrees(truth_az),
    }
    return Step("tilt", est, truth, camera=cam, artifacts={"circle": t1, "star_pair": t2})


def run_distortion(
    cfg: GroundConfig, *, camera: Camera | None = None, rng=None, refine_focal_length: bool = True
) -> Step:
    """Night-sky pairs with one star near the principal point, eq. (7) (+ refined f)."""
    rng = cfg.rng("distortion", rng)
    start = camera or cfg.truth.replace(k1_per_mm2=0.0, k2_per_mm4=0.0)
    obs = _observe_sky(cfg, rng)
    res = fit_distortion(
        obs,
        camera=start,
        central_radius_px=cfg.central_radius_px,
        fit_focal_length=refine_focal_length,
    )
    truth = {
        "k1_per_mm2": cfg.truth.k1_per_mm2,
        "k2_per_mm4": cfg.truth.k2_per_mm4,
        "corner_distortion_px": corner_distortion_px(cfg.truth),
    }
    est = res.to_dict()
    if refine_focal_length:
        est["f_mm"] = res.camera.f_mm
        truth["f_mm"] = cfg.truth.f_mm
    return Step(
        "distortion",
        est,
        truth,
        camera=res.camera,
        artifacts={"sky": obs, "result": res, "start": start},
    )


def run_coefficient(cfg: GroundConfig, *, rng=None, orders: tuple[int, ...] | None = None) -> Step:
    """Eq. (2) fitted on a turntable grid; residual RMS by radius (and for other orders)."""
    rng = cfg.rng("coefficient", rng)
    setup = cfg.lab(rng)
    main = fit_coefficients(
        setup,
        order=cfg.order,
        n_grid=cfg.n_grid,
        n_frames=cfg.n_frames,
        surface=cfg.surface,
        rng=rng,
    )
    others = []
    for order in orders or ():
        if order != cfg.order:
            others.append(
                fit_coefficients(
                    setup, order=order, surface=cfg.surface, observation=main.observation
                )
            )
    est = main.to_dict()
    if others:
        est["other_orders"] = [
            {
                k: r.to_dict()[k]
                for k in ("order", "rms_px", "central_rms_px", "edge_rms_px", "validation_rms_px")
            }
            for r in others
        ]
    noise = math.sqrt(2.0 / cfg.n_frames) * cfg.sigma_px if not cfg.image_level else math.nan
    truth = {"noise_floor_px": noise, "fov_deg": cfg.truth.fov_deg}
    return Step(
        "coefficient", est, truth, camera=main.model, artifacts={"results": [main, *others]}
    )


def run_field(cfg: GroundConfig, *, rng=None, order: int = 3) -> Step:
    """Zenith field observation at Beijing: refraction ignored vs modelled."""
    rng = cfg.rng("field", rng)
    mag_limit = min(cfg.mag_limit, 6.5)
    cat = _catalog(mag_limit)

    def observe(site: FieldSite, rng: np.random.Generator) -> FieldObservation:
        return observe_field(
            cfg.measure(),
            cat,
            site=site,
            clock_jitter_s=cfg.clock_jitter_s,
            clock_offset_s=cfg.clock_offset_s,
            mag_limit=mag_limit,
            rng=rng,
        )

    obs = observe(FieldSite(), rng)
    ignored = field_calibration(obs, truth=cfg.truth, order=order, model_refraction=False)
    modelled = field_calibration(obs, truth=cfg.truth, order=order, model_refraction=True)
    est = {
        "refraction_ignored": ignored.to_dict(),
        "refraction_modelled": modelled.to_dict(),
        "bias_px": ignored.error_rms_px,
        "modelled_px": modelled.error_rms_px,
    }
    # Reference: the same run in vacuum (what the noise alone allows).
    vac = observe(FieldSite(pressure_hpa=0.0), cfg.rng("field"))
    base = field_calibration(vac, truth=cfg.truth, order=order, model_refraction=False)
    truth = {"vacuum_error_rms_px": base.error_rms_px}
    return Step(
        "field",
        est,
        truth,
        camera=modelled.model,
        artifacts={"ignored": ignored, "modelled": modelled, "vacuum": base},
    )


def combined_tilt(step: Step) -> tuple[float, float, float]:
    """Inverse-variance mean of methods i and ii: ``(tilt_rad, azimuth_rad, sigma_rad)``."""
    vec, weight = np.zeros(2), 0.0
    for r in (step.artifacts["circle"], step.artifacts["star_pair"]):
        w = 1.0 / max(r.tilt_sigma_rad, 1e-12) ** 2
        vec += (
            w * r.tilt_rad * np.array([math.cos(r.tilt_azimuth_rad), math.sin(r.tilt_azimuth_rad)])
        )
        weight += w
    vec /= weight
    return (
        float(np.hypot(*vec)),
        float(math.atan2(vec[1], vec[0]) % (2 * math.pi)),
        float(1.0 / math.sqrt(weight)),
    )


def run_all(cfg: GroundConfig, *, apply_tilt: bool = True) -> tuple[list[Step], Camera]:
    """The paper's sequence: principal point, focal length, tilt, distortion.

    The principal point uses two cone angles (2 and 8 deg) extrapolated to
    zero radius, so a detector tilt does not bias it.  The paper only assesses
    the tilt; here, when it is significant (> 3 sigma) and ``apply_tilt``, it
    is put into the camera before the distortion step (an unmodelled 0.5 deg
    tilt biases k1 by ~5 %).  The distortion step refines f jointly (pairs
    spanning the field fix the scale that central pairs leave correlated with
    the uncorrected k1).  Returns the steps and the calibrated camera.
    """
    pp_cfg = _replace(cfg, cone_angles_deg=(2.0, 8.0))
    pp = run_principal_point(pp_cfg, rng=cfg.rng("principal-point"))
    fl = run_focal_length(cfg, camera=pp.camera)
    tl = run_tilt(cfg, camera=fl.camera)
    tilt, azimuth, sigma = combined_tilt(tl)
    tl.estimate["combined"] = {
        "tilt_deg": math.degrees(tilt),
        "tilt_azimuth_deg": math.degrees(azimuth),
        "tilt_sigma_deg": math.degrees(sigma),
    }
    start = fl.camera
    if apply_tilt and tilt > 3 * sigma:
        start = start.replace(tilt_rad=tilt, tilt_azimuth_rad=azimuth)
    tl.estimate["applied"] = start.tilt_rad != 0.0
    ds = run_distortion(cfg, camera=start)
    return [pp, fl, tl, ds], ds.camera


def _replace(cfg: GroundConfig, **kw) -> GroundConfig:
    import dataclasses

    return dataclasses.replace(cfg, **kw)


def run_method(cfg: GroundConfig, method: str) -> tuple[list[Step], Any]:
    """Run one METHOD (or ``all``); returns the steps and the calibrated camera/model."""
    check_choice("method", method, METHODS)
    if method == "all":
        return run_all(cfg)
    runner = {
        "coefficient": lambda: run_coefficient(cfg, orders=(2, 3, 4, 5)),
        "principal-point": lambda: run_principal_point(cfg),
        "focal-length": lambda: run_focal_length(cfg),
        "tilt": lambda: run_tilt(cfg),
        "distortion": lambda: run_distortion(cfg),
        "field": lambda: run_field(cfg),
    }[method]
    step = runner()
    return [step], step.camera
