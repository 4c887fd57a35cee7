"""The space environment of a scenario's frames: the stray light of the Sun, Moon and Earth.

:func:`stray_light_e_per_px_s` is the background the Sun, the Moon and the
sunlit Earth add through the baffle at each frame
(:mod:`startrack.sky.exclusion`'s point-source transmittance), for the image level.

Aberration (``[environment] aberration``, default true): each frame sees the
apparent sky of the spacecraft (:meth:`Timeline.observer
<startrack.scenario.timeline.Timeline.observer>`: parallax, the Sun's light
deflection and aberration for Earth's plus the orbital velocity, up to
~25 arcsec), at point level through :func:`startrack.sky.project_stars` and at
image level through the renderer; identification is given the same observer
(:func:`startrack.identify.identify`'s ``observer``), so the attitude it
reports is that of the ICRS axes.  ``"aberration": true`` in ``report.json``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["stray_light_e_per_px_s"]


def stray_light_e_per_px_s(scenario: Any, timeline: Any) -> NDArray[np.float64]:
    """Background from the Sun, the Moon and the sunlit Earth at each frame, e-/px/s.

    Uses the photometry's quantum efficiency and the default point-source
    transmittance of :mod:`startrack.sky.exclusion`.
    """
    from startrack.sky import stray_light as ex

    if not scenario.environment.stray_light or len(timeline) == 0:
        return np.zeros(len(timeline))
    from startrack.hardware.sim_options import render_config

    config, _ = render_config(scenario.sensor.camera, scenario.sensor.render)
    kw = {
        "pixel_pitch_mm": float(scenario.sensor.camera.pitch_mm),
        "quantum_efficiency": float(config.photometry.quantum_efficiency),
    }
    sun = ex.stray_light_e_per_px_s(np.radians(timeline.sun_angle_deg), timeline.sun_mag, **kw)
    moon = ex.stray_light_e_per_px_s(np.radians(timeline.moon_angle_deg), timeline.moon_mag, **kw)
    earth = ex.earth_stray_light_e_per_px_s(
        timeline.boresight, timeline.position_km, timeline.sun_direction, **kw
    )
    return np.nan_to_num(sun + moon + earth)
