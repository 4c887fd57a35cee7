"""Each frame's "world" axes: where its catalog stars are, as the camera sees them.

The bundle adjustment rotates world directions into the camera; which world
depends on what is known about the frame (:class:`FrameSky`):

* ``"icrs"`` (no time): catalog directions at the epoch;
* ``"apparent"`` (a time, no site or refraction not modelled): apparent
  directions of a geocentric observer (annual aberration, light deflection:
  :func:`startrack.sky.apparent_place.apparent_place`), whose differential
  part (a scale change of up to 1e-4 across a field) would otherwise be
  fitted as focal length frame by frame;
* ``"observed"`` (a time and a site, refraction modelled): topocentric
  East-North-Up directions from astropy's ``AltAz`` without refraction, raised
  by the site's refraction with
  :func:`startrack.calibrate.ground.field.apply_refraction` (ERFA's ``refco``
  law, the one astropy applies, solved in the observed zenith distance).

:func:`icrs_directions` inverts each (for WCS headers) and
:func:`world_from_icrs` gives the rotation that turns a frame's fitted
``R_cam_from_world`` into the reported ``R_cam_from_icrs``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from startrack.calibrate.ground.field import (
    FieldSite,
    apply_refraction,
    enu_directions,
    icrs_from_enu,
    remove_refraction,
)
from startrack.checks import check_choice
from startrack.errors import ConfigError

__all__ = [
    "WORLD_AXES",
    "FrameSky",
    "icrs_directions",
    "world_directions",
    "world_from_icrs",
]

#: The possible world axes of a frame.
WORLD_AXES = ("icrs", "apparent", "observed")


@dataclass(frozen=True, kw_only=True)
class FrameSky:
    """When and where one frame was taken.

    Attributes
    ----------
    time : str or None
        Mid-exposure time, ISO 8601 UTC.
    time_source : str
        Where the time came from (``"--time"``, ``"DATE-OBS"``, ``"EXIF"``...; "" if none).
    site : FieldSite or None
        Observing site and weather.
    """

    time: str | None = None
    time_source: str = ""
    site: FieldSite | None = None

    def axes(self, *, model_refraction: bool) -> str:
        """The world axes this frame's stars are given in."""
        if self.time is None:
            return "icrs"
        if model_refraction and self.site is not None:
            return "observed"
        return "apparent"

    @property
    def epoch_jyear(self) -> float | None:
        """The time as a Julian year (TT), or None."""
        if self.time is None:
            return None
        from astropy.time import Time

        return float(Time(self.time, scale="utc").tt.jyear)


def _observer(time: str):
    from startrack.sky.ephemeris import observer_state

    return observer_state(time)


def world_directions(u_icrs: NDArray, sky: FrameSky, axes: str) -> NDArray[np.float64]:
    """World unit vectors ``(N, 3)`` of catalog directions ``u_icrs`` for one frame."""
    check_choice("world axes", axes, WORLD_AXES)
    u = np.asarray(u_icrs, float)
    if axes == "icrs":
        return u.copy()
    if sky.time is None:
        raise ConfigError(f"{axes!r} world axes need the frame's time")
    if axes == "apparent":
        from startrack.sky.apparent_place import apparent_place

        return apparent_place(u, observer=_observer(sky.time))
    if sky.site is None:
        raise ConfigError("'observed' world axes need the site")
    vacuum = enu_directions(u, sky.time, sky.site, refraction=False)
    return apply_refraction(vacuum, sky.site)


def icrs_directions(world: NDArray, sky: FrameSky, axes: str) -> NDArray[np.float64]:
    """Catalog (ICRS) unit vectors of world directions: the inverse of :func:`world_directions`."""
    check_choice("world axes", axes, WORLD_AXES)
    w = np.asarray(world, float)
    if axes == "icrs":
        return w.copy()
    if axes == "apparent":
        from startrack.sky.apparent_place import catalog_place

        return catalog_place(w, observer=_observer(sky.time))
    return icrs_from_enu(remove_refraction(w, sky.site), sky.time, sky.site)


def world_from_icrs(u_icrs: NDArray, world: NDArray) -> Rotation:
    """The rotation nearest to ICRS -> world for these star pairs (``R_world_from_icrs``).

    Identity-like for ``icrs`` and ``apparent`` axes (aberration is not a
    rotation; its mean over the field is a 20 arcsec shift); for ``observed``
    axes the topocentric frame's orientation (with refraction's mean lift).
    Then ``R_cam_from_icrs = R_cam_from_world * R_world_from_icrs``.
    """
    from startrack.attitude import wahba_svd

    return wahba_svd(np.asarray(world, float), np.asarray(u_icrs, float))
