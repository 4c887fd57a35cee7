"""Serial cameras: the wire protocol, the host client and an emulator.

``protocol``: packet framing, commands, payload layouts, pixel packing.
``camera``: :class:`SerialCamera` (host client) and :class:`SerialCameraSource`.
``emulator``: :class:`CameraEmulator` and :class:`PtyEmulator` (camera side,
with fault injection).  Specification: ``docs/serial-protocol.md``.
"""

from startrack.hardware.serial.camera import LinkStats, SerialCamera, SerialCameraSource
from startrack.hardware.serial.emulator import (
    CameraEmulator,
    EmulatorConfig,
    FaultConfig,
    PtyEmulator,
)
from startrack.hardware.serial.protocol import CameraInfo, Command, FrameHeader, NakCode

__all__ = [
    "CameraEmulator",
    "CameraInfo",
    "Command",
    "EmulatorConfig",
    "FaultConfig",
    "FrameHeader",
    "LinkStats",
    "NakCode",
    "PtyEmulator",
    "SerialCamera",
    "SerialCameraSource",
]
