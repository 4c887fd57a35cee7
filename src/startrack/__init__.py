"""startrack: an image-level star tracker simulator and calibration pipeline.

Stages, in the order data flows through them::

    render (or hardware) -> centroid -> identify -> calibrate

Shared models live at the top level: :mod:`startrack.camera`,
:mod:`startrack.catalog`, :mod:`startrack.attitude`, :mod:`startrack.frames`
and :mod:`startrack.errors`.  Conventions: ``docs/conventions.md``.
"""

from startrack._version import __version__
from startrack.camera import Camera, PolynomialCamera
from startrack.catalog import Catalog

__all__ = ["Camera", "Catalog", "PolynomialCamera", "__version__"]
