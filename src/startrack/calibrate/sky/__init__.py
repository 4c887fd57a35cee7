"""Night-sky calibration of a real camera from its frames (``startrack calibrate sky``).

Frames are identified with the nominal camera (:mod:`.frames`), every star
to the faint limit is matched from the solved attitudes, and one camera is
fitted with every frame's attitude by a robust bundle adjustment
(:mod:`.bundle` on the model of :mod:`.model`), with refraction modelled
from the site and time or absorbed per frame (:mod:`.directions`).
:func:`calibrate_sky` runs it (:mod:`.calibration`) and returns a
:class:`SkyCalibration` (:mod:`.result`) with WCS headers (:mod:`.wcs`) and
residual plots (:mod:`.plots`).  See ``docs/calibrate-sky.md``.

Not to be confused with :mod:`startrack.calibrate.ground.sky`, the seed
paper's simulated night-sky procedure (a tracking mount and star pairs).
"""

from startrack.calibrate.sky.bundle import (
    GATE_PROBABILITY,
    BundleResult,
    bundle_adjust,
    bundle_crb,
)
from startrack.calibrate.sky.calibration import (
    REFRACTION_MODES,
    SkyCalibrationConfig,
    calibrate_sky,
)
from startrack.calibrate.sky.directions import WORLD_AXES, FrameSky
from startrack.calibrate.sky.frames import SkyFrame, faint_database, frame_time, load_sky_frames
from startrack.calibrate.sky.model import CAMERA_PARAMETERS, SkyStars, predict_pixels
from startrack.calibrate.sky.result import FrameSolution, SkyCalibration

__all__ = [
    "CAMERA_PARAMETERS",
    "GATE_PROBABILITY",
    "REFRACTION_MODES",
    "WORLD_AXES",
    "BundleResult",
    "FrameSky",
    "FrameSolution",
    "SkyCalibration",
    "SkyCalibrationConfig",
    "SkyFrame",
    "SkyStars",
    "bundle_adjust",
    "bundle_crb",
    "calibrate_sky",
    "faint_database",
    "frame_time",
    "load_sky_frames",
    "predict_pixels",
]
