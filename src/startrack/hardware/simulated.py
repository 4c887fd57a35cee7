"""Rendered frames as a source (``sim`` specs): the renderer over an attitude profile.

:class:`SimulatedSource` renders frame after frame with
:class:`startrack.render.Renderer` while the attitude follows an
:class:`AttitudeProfile`: fixed, random (uniform over SO(3), a new attitude
per frame), or slewing at a constant angular rate in the camera frame.  The
slew uses the renderer's own convention
(:func:`startrack.render.attitude_at`: ``R(t) = Rot(-w t) R(0)``) and passes the
same rate to the renderer, so each frame is smeared along the path it moves.

Randomness is keyed by frame index: frame ``i`` draws its attitude from
``SeedSequence(seed, spawn_key=(i, 0))`` and its noise from
``SeedSequence(seed, spawn_key=(i, 1))``, so a frame's pixels do not depend
on how many frames came before it.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from startrack.errors import ConfigError
from startrack.hardware._frame import iso_utc
from startrack.hardware.source import (
    BaseSource,
    opt_bool,
    opt_float,
    opt_floats,
    opt_int,
    take_options,
)

__all__ = ["PROFILE_KINDS", "AttitudeProfile", "SimulatedSource"]

PROFILE_KINDS = ("fixed", "random", "slew")
_JULIAN_YEAR_S = 365.25 * 86400.0


@dataclass(frozen=True, kw_only=True)
class AttitudeProfile:
    """How the boresight moves from frame to frame.

    Attributes
    ----------
    kind : {"fixed", "random", "slew"}
    ra_deg, dec_deg, roll_deg : float
        The attitude (fixed) or the starting attitude (slew); default Orion's belt.
    rate_deg_per_s : (3,) floats
        Angular rate in the camera frame (slew only), deg/s.
    """

    kind: str = "fixed"
    ra_deg: float = 83.8
    dec_deg: float = -1.2
    roll_deg: float = 0.0
    rate_deg_per_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in PROFILE_KINDS:
            raise ConfigError(
                f"attitude profile {self.kind!r} unknown; allowed: {', '.join(PROFILE_KINDS)}"
            )
        rate = tuple(float(v) for v in self.rate_deg_per_s)
        if len(rate) != 3 or not all(np.isfinite(rate)):
            raise ConfigError(f"rate_deg_per_s must be 3 finite numbers, got {rate}")
        object.__setattr__(self, "rate_deg_per_s", rate)
        if not -90.0 <= self.dec_deg <= 90.0:
            raise ConfigError(f"dec_deg must be in [-90, 90], got {self.dec_deg}")

    def attitude(self, t_s: float, *, rng: np.random.Generator | int | None = None):
        """``R_cam_from_icrs`` at ``t_s`` seconds after the first frame."""
        from startrack.attitude import from_radec_roll, random_attitudes

        if self.kind == "random":
            return random_attitudes(1, rng=rng)[0]
        start = from_radec_roll(self.ra_deg, self.dec_deg, self.roll_deg)
        if self.kind == "fixed":
            return start
        from startrack.render import attitude_at

        return attitude_at(start, np.radians(self.rate_deg_per_s), float(t_s))


class SimulatedSource(BaseSource):
    """Rendered frames over an attitude profile.

    Parameters
    ----------
    camera : Camera, optional
        Default: the seed sensor (:meth:`Camera.seed_default`).
    profile : AttitudeProfile, optional
        Default: fixed, pointing at Orion's belt.
    count : int, optional
        Number of frames (default: endless).
    interval_s : float
        Time between frames (drives the slew and the timestamps), s.
    exposure_s : float
        Exposure, s (default 0.1).
    epoch_jyear : float, optional
        Epoch of the first frame (default J2026.0).
    noiseless : bool
        Render without noise or fixed pattern.
    config : RenderConfig, optional
        Renderer settings (overrides ``exposure_s``).
    catalog : Catalog, optional
    rng : int, SeedSequence or None
        Seed of the whole sequence.

    Spec options (``sim?key=value&...``): ``profile, ra_deg, dec_deg, roll_deg,
    rate_deg_per_s=WX,WY,WZ, interval_s, exposure_s, epoch_jyear, noiseless,
    count, seed``.
    """

    name = "sim"

    def __init__(
        self,
        camera: Any = None,
        *,
        profile: AttitudeProfile | None = None,
        count: int | None = None,
        interval_s: float = 1.0,
        exposure_s: float = 0.1,
        epoch_jyear: float | None = None,
        noiseless: bool = False,
        config: Any = None,
        catalog: Any = None,
        rng: int | np.random.SeedSequence | None = None,
    ) -> None:
        super().__init__(count=count)
        from startrack.camera import Camera

        self.camera = Camera.seed_default() if camera is None else camera
        self.profile = AttitudeProfile() if profile is None else profile
        if not (interval_s >= 0 and np.isfinite(interval_s)):
            raise ConfigError(f"interval_s must be finite and >= 0, got {interval_s}")
        self.interval_s = float(interval_s)
        self.exposure_s = float(exposure_s)
        self.epoch_jyear = 2026.0 if epoch_jyear is None else float(epoch_jyear)
        self.noiseless = bool(noiseless)
        self._config = config
        self._catalog = catalog
        self._renderer: Any = None
        if isinstance(rng, np.random.SeedSequence):
            self._seed = rng
        else:
            if isinstance(rng, np.random.Generator):
                raise ConfigError(
                    "SimulatedSource needs an int seed or SeedSequence, not a Generator"
                )
            self._seed = np.random.SeedSequence(rng)
        self.name = f"sim:{self.profile.kind}"

    @classmethod
    def from_options(
        cls, target: str, options: Mapping[str, Any], *, camera: Any = None, rng: Any = None
    ) -> SimulatedSource:
        """Build from a spec's ``key=value`` options."""
        opts = take_options(
            "sim",
            options,
            {
                "profile": str,
                "ra_deg": opt_float,
                "dec_deg": opt_float,
                "roll_deg": opt_float,
                "rate_deg_per_s": opt_floats(3),
                "interval_s": opt_float,
                "exposure_s": opt_float,
                "epoch_jyear": opt_float,
                "noiseless": opt_bool,
                "count": opt_int,
                "seed": opt_int,
            },
        )
        profile_keys = {"ra_deg", "dec_deg", "roll_deg", "rate_deg_per_s"}
        profile_kw = {k: opts.pop(k) for k in list(opts) if k in profile_keys}
        kind = opts.pop("profile", "slew" if "rate_deg_per_s" in profile_kw else "fixed")
        seed = opts.pop("seed", rng)
        return cls(camera, profile=AttitudeProfile(kind=kind, **profile_kw), rng=seed, **opts)

    def renderer(self) -> Any:
        """The :class:`startrack.render.Renderer` (built on first use)."""
        if self._renderer is None:
            from startrack.render import RenderConfig, Renderer

            config = self._config or RenderConfig(exposure_s=self.exposure_s)
            self._renderer = Renderer(self.camera, config, catalog=self._catalog)
        return self._renderer

    def frame(self, index: int) -> Any:
        """Frame ``index`` of the sequence (independent of any other frame)."""
        i = int(index)
        seed = self._seed
        att_rng = np.random.default_rng(
            np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, i, 0))
        )
        noise_rng = np.random.default_rng(
            np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, i, 1))
        )
        t_s = i * self.interval_s
        attitude = self.profile.attitude(t_s, rng=att_rng)
        epoch = self.epoch_jyear + t_s / _JULIAN_YEAR_S
        unix_s = self._start_unix_s() + t_s
        rate = self.profile.rate_deg_per_s if self.profile.kind == "slew" else None
        frame = self.renderer().render(
            attitude,
            epoch_jyear=epoch,
            rate_deg_per_s=rate,
            noiseless=self.noiseless,
            rng=noise_rng,
            timestamp=iso_utc(unix_s),
        )
        meta = dict(frame.meta)
        meta.update({"source": "sim", "index": i, "profile": self.profile.kind, "t_s": t_s})
        return frame.replace(meta=meta)

    def _start_unix_s(self) -> float:
        """UTC of the first frame: the epoch (a TT Julian year) converted by astropy."""
        from astropy.time import Time

        return float(Time(self.epoch_jyear, format="jyear", scale="tt").utc.unix)

    def _frames(self) -> Iterator[Any]:
        i = 0
        while True:
            yield self.frame(i)
            i += 1
