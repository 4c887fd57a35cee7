"""Scene: the renderer's view of :func:`startrack.sky.project_stars`.

The renderer asks for every star whose PSF stamp or smear streak can touch
the detector: the projector's cone, epoch, apparent directions and camera
projection, with the detector grown by the stamp and streak margin.  The
stars come back as :class:`startrack.sky.ProjectedStars` (``SceneStars`` is
the same type under the renderer's older name).
"""

from __future__ import annotations

from typing import Any

from scipy.spatial.transform import Rotation

from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.errors import AttitudeError
from startrack.sky import ProjectedStars, field_radius_rad, project_stars

__all__ = ["SceneStars", "field_radius_rad", "select_stars"]

#: The renderer's name for the projector's result.
SceneStars = ProjectedStars


def select_stars(
    camera: Camera, attitude: Rotation, catalog: Catalog, **options: Any
) -> ProjectedStars:
    """Stars of one frame near the detector, brightest first, at mid-exposure.

    The renderer's argument order for :func:`startrack.sky.project_stars`,
    whose keyword options (``epoch_jyear``, ``margin_px`` for the PSF stamp
    and streak, ``extra_radius_rad``, ``radius_rad``, ``mag_limit_mag``,
    ``observer``) it passes on; ``attitude`` is one ``R_cam_from_icrs``.
    """
    if not attitude.single:
        raise AttitudeError("select_stars renders one frame: give a single rotation, not a stack")
    return project_stars(catalog, camera, attitude, **options)
