"""Hardware stage: real frames in place of rendered ones.

A :class:`FrameSource` yields :class:`startrack.frames.Frame` objects from the
renderer (:class:`SimulatedSource`), from image files
(:class:`DirectorySource`), from a camera on a serial line
(:class:`SerialCameraSource`) or from any camera or video file OpenCV opens
(:class:`OpenCVSource`); :func:`open_source` builds one from a spec string
(``sim``, ``dir:PATH``, ``serial:DEVICE?baud=921600``, ``opencv:0``).
Windowed read-outs and on-board centroids: :mod:`startrack.hardware.windows`.
The serial protocol, its host client and a camera emulator live in
:mod:`startrack.hardware.serial`.

Submodules are imported lazily, so ``import startrack.hardware`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

from startrack.hardware.source import (
    ArraySource,
    BaseSource,
    FrameSource,
    SourceSpec,
    open_source,
    parse_source_spec,
)

__all__ = [
    "ArraySource",
    "AttitudeProfile",
    "BaseSource",
    "DirectorySource",
    "FramePlan",
    "FrameSource",
    "OpenCVSource",
    "SerialCameraSource",
    "SimulatedSource",
    "SourceSpec",
    "WindowSet",
    "frame_stars",
    "load_attitudes",
    "open_source",
    "parse_source_spec",
]

_LAZY = {
    "AttitudeProfile": "startrack.hardware.simulated",
    "SimulatedSource": "startrack.hardware.simulated",
    "FramePlan": "startrack.hardware.simulated",
    "load_attitudes": "startrack.hardware.simulated",
    "DirectorySource": "startrack.hardware.directory",
    "SerialCameraSource": "startrack.hardware.serial.capture",
    "OpenCVSource": "startrack.hardware.opencv",
    "WindowSet": "startrack.hardware.windows",
    "frame_stars": "startrack.hardware.windows",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'startrack.hardware' has no attribute {name!r}")
