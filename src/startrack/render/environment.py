"""What a real sky adds to a rendered frame besides stars (frames with an observer time).

Per frame, from the frame's :class:`~startrack.sky.Observer` (time, and the
spacecraft's GCRS position and velocity when given) and the true attitude:

* **exclusion** -- the boresight's angles to the Sun, the Moon and the
  Earth's limb against the sensor's :class:`~startrack.sky.exclusion.ExclusionAngles`;
  the truth's ``meta["excluded"]`` lists the bodies violated
  (:func:`startrack.sky.exclusion.excluded_by` is the same test for the pipeline);
* **planets** -- point sources appended to the scene's stars
  (:mod:`startrack.render.bodies`), truth rows with ``body`` set and ``hip = -1``;
* **the Moon, the Sun and the Earth** -- extended images added to the
  expected electrons before the detector (:mod:`startrack.render.extended`);
  stars and planets behind them are not drawn (``meta["environment"]["n_occulted"]``);
* **stray light** -- outside the field, each bright body adds background
  through the baffle's point-source transmittance at its off-axis angle
  (:func:`~startrack.sky.stray_light.stray_light_e_per_px_s`; the sunlit Earth by
  :func:`~startrack.sky.stray_light.earth_stray_light_e_per_px_s`), with the
  linear gradient across the frame its PST slope gives
  (:func:`~startrack.sky.stray_light.stray_light_gradient`).  Both are fed to the
  detector's own ``sky_e_per_px_per_s`` and ``sky_gradient`` for that frame:
  ``sky = S0 + sum S_i`` and ``gradient = (S0 g0 + sum S_i g_i) / sky``.

Earthshine (``Environment.earthshine``): the Moon's unlit part has the
surface brightness of the full Moon times the ratio of the Earth's light on
the Moon to the Sun's, ``10^(-0.4 (V_earth,moon - V_sun,moon))`` with the
Earth's magnitude seen from the Moon (Mallama & Hilton 2018 eq. 5 at the
Earth's phase there); the earthlit Moon is seen at zero phase from the
Earth, as the full Moon is from the Sun, so the full Moon's surface
brightness is the right scale.  Near new Moon it gives ~13 mag/arcsec^2, the
measured earthshine (Danjon's and later photometry: 12.5-13.5).

Bodies come from :func:`startrack.sky.body_states.frame_bodies` (one cached
ephemeris evaluation per frame time; :func:`startrack.sky.body_states.prepare_frames`
does a whole sequence's frame times in one vectorised call).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.errors import ConfigError
from startrack.render.bodies import BODY_BV_MAG, PLANETS, append_rows, planet_rows
from startrack.render.extended import Disk, EarthView, add_disk, add_earth, occulted
from startrack.sky import Observer, ProjectedStars, field_radius_rad
from startrack.sky.apparent_place import angle_between_rad
from startrack.sky.bodies import (
    EARTH_RADIUS_KM,
    MOON_RADIUS_KM,
    SUN_RADIUS_KM,
    angular_radius_rad,
    bright_limb_position_angle_rad,
    earth_limb,
    illuminated_fraction,
    raised_limb_angle_rad,
)
from startrack.sky.body_states import FrameBodies, frame_bodies
from startrack.sky.exclusion import ExclusionAngles, excluded_bodies
from startrack.sky.stray_light import (
    EARTH_ALBEDO,
    PointSourceTransmittance,
    earth_stray_light_e_per_px_s,
    stray_light_e_per_px_s,
    stray_light_gradient,
)

__all__ = ["Environment", "FrameEnvironment", "frame_environment"]

_POINT_STRAY = ("sun", "moon", *PLANETS)


@dataclass(frozen=True, kw_only=True)
class Environment:
    """What the renderer adds to frames with an observer time (immutable).

    Parameters
    ----------
    bodies : bool
        Draw the planets, the Moon, the Sun and the Earth (default True).
    stray_light : bool
        Add the bright bodies' stray light to the background (default True).
    exclusion : ExclusionAngles
        The sensor's exclusion half-angles (default Sun 45, Earth limb 25,
        Moon 15 deg: typical of current star trackers).
    pst : PointSourceTransmittance
        The baffle's point-source transmittance (default: a generic two-stage
        baffle, table in :mod:`startrack.sky.exclusion`).
    earth_albedo : float
        Lambertian albedo of the Earth's day side, for its image and its
        stray light (default 0.3).
    earthshine : bool
        Light the Moon's dark part by the Earth (default True).
    ephemeris : str, optional
        JPL kernel path, ``"de421"`` or ``"builtin"`` (default: DE421 from
        ``skyfield-data``).
    """

    bodies: bool = True
    stray_light: bool = True
    exclusion: ExclusionAngles = field(default_factory=ExclusionAngles)
    pst: PointSourceTransmittance = field(default_factory=PointSourceTransmittance)
    earth_albedo: float = EARTH_ALBEDO
    earthshine: bool = True
    ephemeris: str | None = None

    def __post_init__(self) -> None:
        for name in ("bodies", "stray_light", "earthshine"):
            object.__setattr__(self, name, bool(getattr(self, name)))
        albedo = float(self.earth_albedo)
        if not 0.0 <= albedo <= 1.0:
            raise ConfigError(f"earth_albedo must be within [0, 1], got {self.earth_albedo!r}")
        object.__setattr__(self, "earth_albedo", albedo)
        if not isinstance(self.exclusion, ExclusionAngles):
            raise ConfigError("exclusion must be an ExclusionAngles")
        if not isinstance(self.pst, PointSourceTransmittance):
            raise ConfigError("pst must be a PointSourceTransmittance")
        if self.ephemeris is not None:
            object.__setattr__(self, "ephemeris", str(self.ephemeris))

    def replace(self, **changes: Any) -> Environment:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


def _unit(v: NDArray) -> NDArray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass
class FrameEnvironment:
    """The environment of one frame: what the renderer's hooks apply (see the module doc)."""

    config: Environment
    bodies: FrameBodies
    excluded: tuple[str, ...]
    angles_deg: dict[str, float]
    stray_e_per_px_s: dict[str, float]
    stray_gradients: dict[str, tuple[float, float]]
    planets: ProjectedStars | None
    planet_names: tuple[str, ...]
    disks: list[Disk]
    earth: EarthView | None
    body_info: dict[str, dict[str, Any]]
    colour: bool
    n_occulted: int = 0
    extended_e: dict[str, float] = field(default_factory=dict)
    _extended: NDArray | None = None

    # ------------------------------------------------------------- hooks
    def detector(self, detector):
        """The frame's detector: its sky plus the stray light, and their gradient."""
        if not self.stray_e_per_px_s:
            return detector
        s0 = detector.sky_e_per_px_per_s
        g0 = np.asarray(detector.sky_gradient, float)
        total = s0 + sum(self.stray_e_per_px_s.values())
        if total <= 0:
            return detector
        grad = s0 * g0
        for name, s in self.stray_e_per_px_s.items():
            grad = grad + s * np.asarray(self.stray_gradients[name], float)
        # Gradients below 1e-4 across the frame (< 0.001 e- per pixel) are none:
        # a uniform sky keeps the detector's scalar fast path.
        grad = np.round(np.clip(grad / total, -2.0, 2.0), 4)
        # 4 significant digits (0.1 %, far below the zodiacal light's own uncertainty):
        # frames of a sequence then share the detector's cached background model.
        total = round(total, 3 - math.floor(math.log10(total)))
        return _with_sky(detector, float(total), (float(grad[0]), float(grad[1])))

    def scene(self, stars: ProjectedStars) -> tuple[ProjectedStars, NDArray[np.str_]]:
        """Stars not hidden by the Moon/Sun/Earth, then the planets; and each row's body name."""
        if self.disks or self.earth is not None:
            hidden = occulted(stars.s_cam, self.disks, self.earth)
            self.n_occulted = int(hidden.sum())
            if self.n_occulted:
                stars = stars[np.flatnonzero(~hidden)]
        names = np.full(len(stars), "", dtype="<U7")
        if self.planets is not None and len(self.planets):
            keep = ~occulted(self.planets.s_cam, self.disks, self.earth)
            planets = self.planets[np.flatnonzero(keep)]
            kept = tuple(n for n, k in zip(self.planet_names, keep, strict=True) if k)
            stars = append_rows(stars, planets)
            names = np.concatenate([names, np.array(kept, dtype="<U7")])
        return stars, names

    def draw(self, signal: NDArray[np.float32], camera, psf) -> None:
        """Add the Moon, the Sun and the Earth to the expected electrons ``signal``."""
        if not (self.disks or self.earth is not None):
            return
        canvas = np.zeros_like(signal)
        for disk in self.disks:
            self.extended_e[disk.name] = add_disk(canvas, disk, camera, psf)
        if self.earth is not None:
            self.extended_e["earth"] = add_earth(canvas, self.earth, camera, psf)
        if any(self.extended_e.values()):
            signal += canvas
            self._extended = canvas

    def truth(
        self,
        table: dict[str, NDArray],
        names: NDArray[np.str_],
        bv_mag: NDArray[np.float64],
        *,
        detector,
        exposure_s: float,
    ) -> None:
        """Add the ``body`` and ``bv_mag`` columns to the truth columns (before the
        table is built); stars on a bright extended body are flagged saturated."""
        table["body"] = names
        table["bv_mag"] = bv_mag
        saturation_e = detector.saturation_e
        bg_e = (detector.sky_e_per_px_per_s + detector.dark_current_e_per_s) * exposure_s
        if self._extended is not None and len(table):
            h, w = self._extended.shape
            r = np.clip(np.rint(np.asarray(table["y_px"], float)), 0, h - 1).astype(np.intp)
            c = np.clip(np.rint(np.asarray(table["x_px"], float)), 0, w - 1).astype(np.intp)
            under = self._extended[r, c] + np.asarray(table["peak_e"]) + bg_e
            table["saturated"] = np.asarray(table["saturated"]) | (under >= saturation_e)

    def meta(self) -> dict[str, Any]:
        """The frame's environment truth (``meta["excluded"]`` and ``meta["environment"]``)."""
        cfg = self.config
        info = {
            "bodies": cfg.bodies,
            "stray_light": cfg.stray_light,
            "colour": self.colour,
            "exclusion_angles_deg": {
                "sun": cfg.exclusion.sun_deg,
                "earth_limb": cfg.exclusion.earth_limb_deg,
                "moon": cfg.exclusion.moon_deg,
            },
            "earth_limb_altitude_km": cfg.exclusion.earth_limb_altitude_km,
            "boresight_angles_deg": self.angles_deg,
            "stray_light_e_per_px_s": self.stray_e_per_px_s,
            "n_occulted": self.n_occulted,
            "extended_e": self.extended_e,
            "earth_albedo": cfg.earth_albedo,
            **self.body_info,
        }
        return {"excluded": list(self.excluded), "environment": info}


def _with_sky(detector, sky_e_per_px_per_s: float, sky_gradient: tuple[float, float]):
    """``detector`` with this sky and gradient (remembered: the frames of a sequence share
    the rounded values, and a detector's construction validates every field)."""
    try:
        return _with_sky_cached(detector, sky_e_per_px_per_s, sky_gradient)
    except TypeError:  # a detector holding an unhashable field
        return detector.replace(sky_e_per_px_per_s=sky_e_per_px_per_s, sky_gradient=sky_gradient)


@functools.lru_cache(maxsize=64)
def _with_sky_cached(detector, sky_e_per_px_per_s: float, sky_gradient: tuple[float, float]):
    return detector.replace(sky_e_per_px_per_s=sky_e_per_px_per_s, sky_gradient=sky_gradient)


def frame_environment(
    camera, attitude: Rotation, observer: Observer | None, render_config, *, margin_px: float
) -> FrameEnvironment | None:
    """The environment of one frame (None without an observer time).

    Parameters
    ----------
    camera : camera model
    attitude : Rotation
        The true ``R_cam_from_icrs``.
    observer : Observer or None
        The frame's observer (one frame).
    render_config : RenderConfig
        Its ``environment``, ``photometry`` (the bodies' magnitudes become
        electrons as the stars' do) and ``exposure_s``.
    margin_px : float
        The stars' drawing margin (PSF stamp, smear), px.
    """
    if observer is None or not observer.has_time:
        return None
    config = render_config.environment
    photometry = render_config.photometry
    exposure_s = render_config.exposure_s
    field_radius = field_radius_rad(camera)
    fb = frame_bodies(observer, ephemeris=config.ephemeris)
    mat = attitude.as_matrix()
    boresight = mat[2]
    ang = config.exclusion
    # Every point body's off-axis angle in one evaluation (exclusion, stray
    # light and what is in the field share them).
    dirs = np.stack([fb.direction(n) for n in _POINT_STRAY])
    off = angle_between_rad(dirs, boresight)
    off_rad = dict(zip(_POINT_STRAY, off.tolist(), strict=True))
    # The Earth's limb nearest the boresight (stray light and truth share it);
    # the exclusion's limb is ``earth_limb_altitude_km`` higher: same nadir
    # angle, a larger disk.
    pos = fb.observer_position_km
    limb = None if pos is None else earth_limb(pos, boresight)
    earth_rad = math.nan
    if limb is not None:
        earth_rad = float(
            raised_limb_angle_rad(
                pos, limb[2], limb[0], limb_altitude_km=ang.earth_limb_altitude_km
            )
        )
    excluded = excluded_bodies(off_rad["sun"], earth_rad, off_rad["moon"], angles=ang)[0]
    angles_deg = {
        "sun": math.degrees(off_rad["sun"]),
        "moon": math.degrees(off_rad["moon"]),
        "earth_limb": math.degrees(earth_rad),
    }
    colour = photometry.uses_colour(real_sky=True)
    f_mm = camera.f_mm
    env = FrameEnvironment(
        config=config,
        bodies=fb,
        excluded=excluded,
        angles_deg=angles_deg,
        stray_e_per_px_s={},
        stray_gradients={},
        planets=None,
        planet_names=(),
        disks=[],
        earth=None,
        body_info={},
        colour=colour,
    )
    if config.stray_light:
        _stray_light(env, camera, mat, photometry, limb, dirs, off)
    reach = field_radius + margin_px * camera.pitch_mm / camera.f_mm
    _bodies(env, camera, mat, photometry, exposure_s, margin_px, reach, f_mm, limb, off_rad)
    return env


@functools.lru_cache(maxsize=16)
def _band_factors(photometry, bv_mag: tuple[float, ...]) -> NDArray:
    """``photometry.band_factor`` of fixed B-V values (the bodies'), computed once."""
    out = photometry.band_factor(np.array(bv_mag), real_sky=True)
    out.flags.writeable = False
    return out


def _band_mag(photometry, v_mag: NDArray, bv: tuple[float, ...]) -> NDArray:
    """The magnitude that, with the photometry's scalar QE, gives a V source's electrons."""
    factor = _band_factors(photometry, bv) / photometry.quantum_efficiency
    return np.asarray(v_mag, float) - 2.5 * np.log10(factor)


def _stray_light(
    env: FrameEnvironment, camera, mat: NDArray, photometry, limb, dirs: NDArray, off: NDArray
) -> None:
    """Stray light of the bodies ``_POINT_STRAY`` (directions ``dirs``, off-axis ``off`` rad)
    and, with an observer position, the Earth."""
    fb, cfg = env.bodies, env.config
    names = list(_POINT_STRAY)
    v = np.array([fb.v_mag[n] for n in names])
    bv = tuple(BODY_BV_MAG[n] for n in names)
    boresight = mat[2]
    rate = stray_light_e_per_px_s(
        off,
        _band_mag(photometry, v, bv),
        pixel_pitch_mm=camera.pitch_mm,
        quantum_efficiency=photometry.quantum_efficiency,
        pst=cfg.pst,
    )
    cam_dirs = dirs @ mat.T
    if fb.observer_position_km is not None:
        pos = fb.observer_position_km
        rate_e = earth_stray_light_e_per_px_s(
            boresight,
            pos,
            fb.direction("sun"),
            pixel_pitch_mm=camera.pitch_mm,
            quantum_efficiency=float(_band_factors(photometry, (BODY_BV_MAG["earth"],))[0]),
            pst=cfg.pst,
            sun_distance_au=fb.states["sun"].distance_km[0] / 1.495978707e8,
            albedo=cfg.earth_albedo,
        )
        names.append("earth")
        rate = np.append(rate, rate_e)
        cam_dirs = np.vstack([cam_dirs, limb[1] @ mat.T])
    grads = stray_light_gradient(cam_dirs, camera=camera, pst=cfg.pst)
    for k, name in enumerate(names):
        env.stray_e_per_px_s[name] = float(rate[k])
        env.stray_gradients[name] = (float(grads[k, 0]), float(grads[k, 1]))


def _bodies(
    env, camera, mat, photometry, exposure_s, margin_px, reach, f_mm, limb, off_rad
) -> None:
    """Truth of the Moon, Sun and Earth (always); what is drawn (with ``config.bodies``).

    ``off_rad``: each body's angle from the boresight, rad."""
    fb = env.bodies
    draw = env.config.bodies
    info = env.body_info
    epoch = fb.year
    # Planets: point sources.
    names = list(PLANETS) if draw else []
    rows, kept = planet_rows(
        camera,
        mat,
        names=names,
        apparent=np.array([fb.direction(n) for n in names]).reshape(-1, 3),
        astrometric=np.array([fb.states[n].astrometric_direction[0] for n in names]).reshape(
            -1, 3
        ),
        v_mag=np.array([fb.v_mag[n] for n in names]),
        margin_px=margin_px,
        epoch_jyear=epoch,
    )
    env.planets, env.planet_names = rows, kept

    def electrons(v_mag: float, bv: float) -> float:
        return float(photometry.v_source_electrons(v_mag, bv, f_mm=f_mm, exposure_s=exposure_s))

    sun_dir = fb.direction("sun")
    pix = camera.pitch_mm / camera.f_mm
    extended = (("moon", MOON_RADIUS_KM), ("sun", SUN_RADIUS_KM))
    xs, ys, _ = camera.vector_to_pixel(np.stack([mat @ fb.direction(n) for n, _ in extended]))
    for j, (name, radius_km) in enumerate(extended):
        st = fb.states[name]
        d = fb.direction(name)
        radius = float(angular_radius_rad(radius_km, st.distance_km[0]))
        phase = float(st.phase_angle_rad[0])
        k = float(illuminated_fraction(phase))
        entry = {
            "x_px": float(xs[j]),
            "y_px": float(ys[j]),
            "radius_px": radius / pix,
            "v_mag": fb.v_mag[name],
            "distance_km": float(st.distance_km[0]),
            "in_view": False,
        }
        if name == "moon":
            entry.update(
                phase_angle_deg=math.degrees(phase),
                illuminated_fraction=k,
                bright_limb_position_angle_deg=math.degrees(
                    float(bright_limb_position_angle_rad(d, sun_dir))
                ),
            )
        info[name] = entry
        if off_rad[name] >= reach + radius:
            continue
        entry["in_view"] = True
        if not draw:
            continue
        omega = 2.0 * math.pi * (1.0 - math.cos(radius))
        bv = BODY_BV_MAG[name]
        lit = electrons(fb.v_mag[name], bv) / (max(k, 1e-9) * omega)
        dark = 0.0
        if name == "moon" and env.config.earthshine:
            dark = electrons(fb.moon_full_v_mag, bv) / omega * 10.0 ** (-0.4 * fb.earthshine_mag)
        limb = sun_dir - (sun_dir @ d) * d
        norm = float(np.linalg.norm(limb))
        limb = limb / norm if norm > 1e-12 else np.cross(d, [0.0, 0.0, 1.0])
        env.disks.append(
            Disk(
                name=name,
                direction_cam=mat @ d,
                radius_rad=radius,
                bright_limb_cam=_unit(mat @ limb),
                phase_angle_rad=phase if name == "moon" else 0.0,
                lit_e_per_sr=lit,
                dark_e_per_sr=dark,
            )
        )
    if fb.observer_position_km is None:
        return
    pos = fb.observer_position_km
    rho, _, limb_angle = limb
    info["earth"] = {
        "angular_radius_deg": math.degrees(float(rho)),
        "limb_angle_deg": math.degrees(float(limb_angle)),
        "in_view": False,
    }
    if float(limb_angle) >= reach:
        return
    info["earth"]["in_view"] = True
    if not draw:
        return
    sun_v = fb.v_mag["sun"]
    # Radiance of a Lambertian surface under a zenith Sun, A E_sun / pi, as a magnitude per sr.
    normal_v_per_sr = sun_v - 2.5 * math.log10(env.config.earth_albedo / math.pi + 1e-300)
    env.earth = EarthView(
        position_cam_km=mat @ pos,
        sun_cam=mat @ sun_dir,
        radius_km=EARTH_RADIUS_KM,
        normal_e_per_sr=electrons(normal_v_per_sr, BODY_BV_MAG["earth"]),
    )
