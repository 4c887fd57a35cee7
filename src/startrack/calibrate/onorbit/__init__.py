"""On-orbit calibration of principal point and focal length from inter-star angles.

Seed paper sections 4-5 (eqs. 5-10): the cosine of the angle between two
identified stars does not depend on the attitude, so (x0, y0, f) and
optionally radial distortion (k1, k2) follow from many frames of matches.

Estimators: :func:`lse` (per frame, the paper's baseline), :func:`paper_ekf`
(eq. 8 as written), :func:`ekf` (correlated pair noise, gating, drift),
:func:`batch` (all frames, robust least squares), all four by name in
:data:`ESTIMATORS` (:func:`run_method`), and the Cramer-Rao bound :func:`crb`.
:func:`simulate_matches` and :func:`reproduce_paper` reproduce the paper's
simulation.  See ``docs/calibrate-onorbit.md``.
"""

from .angles import (
    ALL_PARAMETERS,
    DEFAULT_PARAMETERS,
    FrameStack,
    ParameterSpace,
    inter_star_cosines,
    linearize,
)
from .batch import batch, noise_scale
from .crb import crb, crb_centroid_space, fisher_per_frame
from .ekf import DEFAULT_P0_SIGMA, PAPER_R_NOISE, ekf, paper_ekf
from .estimators import (
    ESTIMATORS,
    METHODS,
    Estimator,
    estimators_accepting,
    get_estimator,
    run_method,
)
from .gating import gate_frames, innovation_chi2
from .lse import lse, lse_frame
from .matches import MATCH_COLUMNS, Matches
from .reproduce import PAPER_RESULTS, format_markdown, reproduce_paper
from .result import CalibrationResult
from .simulate import PAPER_MAG_LIMIT, SimulatedRun, simulate_matches

__all__ = [
    "ALL_PARAMETERS",
    "DEFAULT_P0_SIGMA",
    "DEFAULT_PARAMETERS",
    "ESTIMATORS",
    "MATCH_COLUMNS",
    "METHODS",
    "PAPER_MAG_LIMIT",
    "PAPER_RESULTS",
    "PAPER_R_NOISE",
    "CalibrationResult",
    "Estimator",
    "FrameStack",
    "Matches",
    "ParameterSpace",
    "SimulatedRun",
    "batch",
    "crb",
    "crb_centroid_space",
    "ekf",
    "estimators_accepting",
    "fisher_per_frame",
    "format_markdown",
    "gate_frames",
    "get_estimator",
    "innovation_chi2",
    "inter_star_cosines",
    "linearize",
    "lse",
    "lse_frame",
    "noise_scale",
    "paper_ekf",
    "reproduce_paper",
    "run_method",
    "simulate_matches",
]
