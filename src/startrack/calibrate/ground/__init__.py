"""Ground calibration of a star sensor, simulated at point or image level (seed paper ss. 2-3).

Equipment (:mod:`.equipment`): two-axis turntable, single-star simulator,
mounted sensor, and the ``measure`` callables (point level: truth projection +
centroid noise; image level: render + centroid).  Procedures:

* :mod:`.coefficient` -- eq. (2) polynomial surfaces from a turntable grid;
* :mod:`.principal_point` -- 3.2.1 methods 1 (shrinking circle) and 2 (circle fit);
* :mod:`.focal_length` -- 3.2.2, night-sky pairs near the principal point, eq. (6);
* :mod:`.tilt` -- 3.2.3 methods i (circle residuals) and ii (star pair);
* :mod:`.distortion` -- 3.2.4, pairs with one central star: the paper's linear eq. (7)
  and the general nonlinear fit;
* :mod:`.field` -- 3.1 field observation with Earth rotation and refraction;
* :mod:`.sequence` -- runnable steps and the paper's full sequence;
* :mod:`.campaign` -- accuracy against positions, frames and method.
"""

from startrack.calibrate.ground import equipment
from startrack.calibrate.ground.circle import CircleFit, fit_circle, fit_circle_algebraic
from startrack.calibrate.ground.coefficient import (
    CoefficientResult,
    coefficient_grid,
    fit_coefficients,
)
from startrack.calibrate.ground.distortion import (
    DistortionResult,
    corner_distortion_px,
    distortion_map,
    fit_distortion,
    fit_distortion_eq7,
)
from startrack.calibrate.ground.equipment import *  # noqa: F403  (the bench and its measures)
from startrack.calibrate.ground.field import (
    FieldResult,
    FieldSite,
    field_calibration,
    observe_field,
)
from startrack.calibrate.ground.focal_length import FocalLengthResult, fit_focal_length
from startrack.calibrate.ground.principal_point import (
    PrincipalPointResult,
    principal_point_circle,
    principal_point_shrinking,
)
from startrack.calibrate.ground.sequence import GroundConfig, Step, run_all, run_method
from startrack.calibrate.ground.sky import SkyObservations, observe_night_sky
from startrack.calibrate.ground.tilt import TiltResult, tilt_from_circle, tilt_from_star_pair

__all__ = [
    *equipment.__all__,
    "CircleFit",
    "CoefficientResult",
    "DistortionResult",
    "FieldResult",
    "FieldSite",
    "FocalLengthResult",
    "GroundConfig",
    "PrincipalPointResult",
    "SkyObservations",
    "Step",
    "TiltResult",
    "coefficient_grid",
    "corner_distortion_px",
    "distortion_map",
    "field_calibration",
    "fit_circle",
    "fit_circle_algebraic",
    "fit_coefficients",
    "fit_distortion",
    "fit_distortion_eq7",
    "fit_focal_length",
    "observe_field",
    "observe_night_sky",
    "principal_point_circle",
    "principal_point_shrinking",
    "run_all",
    "run_method",
    "tilt_from_circle",
    "tilt_from_star_pair",
]
