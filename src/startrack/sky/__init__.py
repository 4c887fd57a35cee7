"""The sky as the sensor sees it: catalog -> apparent directions -> camera pixels.

One projector serves every simulator and the renderer: :func:`project_stars`
(one frame or many frames in one vectorised call) returns a
:class:`ProjectedStars` of parallel arrays; :func:`apparent_directions` turns
catalog directions into what an :class:`Observer` sees (the one place for
parallax, light deflection and aberration); :func:`noisy_centroids` is the
point-level centroid noise.  See ``docs/conventions.md`` ("Directions").
"""

from startrack.sky.apparent import apparent_directions, star_directions
from startrack.sky.noise import noisy_centroids
from startrack.sky.observer import Observer
from startrack.sky.projection import ProjectedStars, field_radius_rad, project_stars

__all__ = [
    "Observer",
    "ProjectedStars",
    "apparent_directions",
    "field_radius_rad",
    "noisy_centroids",
    "project_stars",
    "star_directions",
]
