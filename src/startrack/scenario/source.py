"""A scenario's rendered frames as a frame source (``--source scenario:FILE.toml``).

:class:`ScenarioSource` renders frame ``i`` of a scenario with
:func:`startrack.render.render_frame`: the true (drifting) camera, the real
sensor's attitude at mid-exposure, the smear of the frame's true body rate,
the frame's epoch and UTC timestamp, the apparent sky seen from the
spacecraft (``[environment] aberration``: the observer's keys in the
sidecar, so the pipeline corrects it), a sky background raised by the stray
light of the Sun, the Moon and the sunlit Earth (``[environment]
stray_light``), and pixel noise from frame ``i``'s own stream
(``SeedSequence(seed, spawn_key=(3, i))``), so a frame does not depend on
which worker makes it.  ``startrack run``, the camera emulator and the
scenario runner's image level take their frames from it.

Each frame's ``meta`` carries what tracking and the report need: ``t_s``,
``rate_measured_deg_per_s`` and ``rate_commanded_deg_per_s`` (sensor axes;
``tracking_rate_deg_per_s`` the one ``[tracking] rate_source`` picks),
``excluded`` (bodies inside their exclusion angle) and ``unavailable``
(``"excluded"`` or ``"rate"`` when the sensor gives no attitude), the
spacecraft's ``gcrs_position_km`` and ``gcrs_velocity_km_s`` and the
nominal-mount truth ``q_cam_nominal_xyzw``.

Spec options: ``count`` (frames, default all), ``seed`` (overrides the file's).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from startrack.errors import ConfigError
from startrack.hardware.source import BaseSource, opt_int, take_options
from startrack.scenario.timeline import Timeline, build_timeline, frame_rng

__all__ = ["ScenarioSource"]

_JULIAN_YEAR_DAYS = 365.25


class ScenarioSource(BaseSource):
    """Rendered frames of a :class:`~startrack.scenario.Scenario`.

    Parameters
    ----------
    scenario : Scenario
    count : int, optional
        Frames (default: all of the scenario).
    timeline : Timeline, optional
        The frames' truth (default: built from the scenario on first use);
        a chunk's slice when the source is a chunk (:meth:`chunk`).
    """

    name = "scenario"
    frame_prefix = "scenario"

    def __init__(
        self, scenario: Any, *, count: int | None = None, timeline: Timeline | None = None
    ) -> None:
        n = scenario.n_frames if count is None else min(int(count), scenario.n_frames)
        super().__init__(count=n)
        self.scenario = scenario
        self._timeline = timeline
        self.name = f"scenario:{scenario.name}"

    @classmethod
    def from_options(
        cls, target: str, options: Mapping[str, Any], *, camera: Any = None, rng: Any = None
    ) -> ScenarioSource:
        """Build from a ``scenario:FILE.toml?count=N&seed=S`` spec (``camera`` is not used)."""
        from startrack.scenario.config import load_scenario

        opts = take_options("scenario", options, {"count": opt_int, "seed": opt_int})
        scenario = load_scenario(target)
        seed = opts.get("seed", rng if isinstance(rng, int) else None)
        if seed is not None:
            scenario = scenario.with_value("seed", int(seed))
        return cls(scenario, count=opts.get("count"))

    # ------------------------------------------------------------------ truth
    @property
    def camera(self) -> Any:
        """The sensor's nominal (start-of-run) camera."""
        return self.scenario.sensor.camera

    @property
    def tracking_config(self) -> Any:
        return self.scenario.tracking

    @property
    def timeline(self) -> Timeline:
        if self._timeline is None:
            self._timeline = build_timeline(self.scenario, n_frames=self.count)
        return self._timeline

    def chunk(self, lo: int, hi: int) -> ScenarioSource:
        """A source holding only frames ``lo .. hi - 1`` (what a worker's task needs)."""
        tl = self.timeline
        rows = np.flatnonzero((tl.index >= lo) & (tl.index < hi))
        return ScenarioSource(self.scenario, count=self.count, timeline=tl[rows])

    def _row(self, index: int) -> int:
        tl = self.timeline
        k = int(index) - int(tl.index[0]) if len(tl) else -1
        if not 0 <= k < len(tl) or tl.index[k] != index:
            raise ConfigError(
                f"scenario frame {index} is not in this source (frames {tl.index[0]}.."
                f"{tl.index[-1]})"
            )
        return k

    # ------------------------------------------------------------------ frames
    def frame(self, index: int) -> Any:
        """Render frame ``index`` (independent of any other frame)."""
        from astropy.time import Time

        from startrack.hardware._frame import iso_utc
        from startrack.hardware.sim_options import render_config
        from startrack.render import render_frame
        from startrack.render.environment import Environment
        from startrack.scenario.environment import stray_light_e_per_px_s

        sc = self.scenario
        tl = self.timeline
        k = self._row(index)
        row = tl[k : k + 1]
        sensor = sc.sensor
        camera = sensor.camera
        if sc.thermal.active:
            camera = camera.replace(
                f_mm=float(tl.f_mm[k]), x0_mm=float(tl.x0_mm[k]), y0_mm=float(tl.y0_mm[k])
            )
        settings = dict(sensor.render)
        settings.update(exposure_s=sensor.exposure_s, psf_sigma_px=sensor.psf_sigma_px)
        config, keywords = render_config(camera, settings, sensor_seed=int(sc.seed))
        # The renderer's own environment (bodies, stray light) stays off: the
        # scenario adds its stray light below, and the point level has no bodies.
        config = config.replace(environment=Environment(bodies=False, stray_light=False))
        stray = float(stray_light_e_per_px_s(sc, row)[0])
        if stray > 0:
            det = config.detector
            config = config.replace(
                detector=det.replace(sky_e_per_px_per_s=det.sky_e_per_px_per_s + stray)
            )
        jd = float(tl.jd_tt1[k] + tl.jd_tt2[k])
        time = Time(tl.jd_tt1[k], tl.jd_tt2[k], format="jd", scale="tt")
        excluded = tl.excluded_by(k)
        rate_true = np.degrees(tl.rate_true_rad_s[k])
        # The apparent sky from the spacecraft; the sidecar records the
        # observer, so the pipeline identifies against the same one.
        observer = row.observer() if sc.environment.aberration else None
        frame = render_frame(
            camera,
            row.attitude_true[0],
            config=config,
            epoch_jyear=2000.0 + (jd - 2451545.0) / _JULIAN_YEAR_DAYS,
            rate_deg_per_s=rate_true if np.any(rate_true) else None,
            noiseless=keywords["noiseless"],
            rng=frame_rng(sc.seed, 3, int(index)),
            # With an observer, the timestamp is its time.
            timestamp=None if observer is not None else iso_utc(float(time.utc.unix)),
            observer=observer,
        )
        meta = dict(frame.meta)
        meta.update(
            {
                "source": "scenario",
                "scenario": sc.name,
                "index": int(index),
                "t_s": float(tl.t_s[k]),
                "rate_measured_deg_per_s": np.degrees(tl.rate_measured_rad_s[k]).tolist(),
                "rate_commanded_deg_per_s": np.degrees(tl.rate_commanded_rad_s[k]).tolist(),
                "excluded": excluded,
                "gcrs_position_km": tl.position_km[k].tolist(),
                "gcrs_velocity_km_s": tl.velocity_km_s[k].tolist(),
                "q_cam_nominal_xyzw": tl.q_cam_nominal[k].tolist(),
                "stray_light_e_per_px_s": stray,
            }
        )
        tracking_rate = tl.rate(sc.rate_source)
        if tracking_rate is not None:
            meta["tracking_rate_deg_per_s"] = np.degrees(tracking_rate[k]).tolist()
        if excluded:
            meta["unavailable"] = "excluded"
        elif tl.rate_exceeded[k]:
            meta["unavailable"] = "rate"
        return frame.replace(meta=meta)

    def _frames(self) -> Iterator[Any]:
        for i in self.timeline.index:
            yield self.frame(int(i))

    @property
    def len_hint(self) -> int | None:
        return self.count

    def __len__(self) -> int:
        return int(self.count)
