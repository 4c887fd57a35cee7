"""Serial cameras: the wire protocol, the host client and an emulator.

Wire format: ``protocol`` (packet framing, command codes), ``payloads``
(INFO, FRAME header, windows, centroids), ``pixels`` (8/12/16-bit packing).
Host: ``link`` (port, packets, one request at a time), ``transfer`` (the
fault-tolerant windowed READ of an image), ``chunks`` (the chunk length from
the measured loss), ``camera`` (:class:`SerialCamera`,
one method per command), ``capture`` (:class:`SerialCameraSource`).
Camera side: ``emulator`` (:class:`CameraEmulator`, the state machine),
``sensor`` (exposures from a frame source), ``faults`` (fault injection),
``transport`` (the serve loop, line pacing, :class:`PtyEmulator`).
Specification: ``docs/serial-protocol.md``.
"""

from startrack.hardware.serial.camera import SerialCamera
from startrack.hardware.serial.capture import SerialCameraSource
from startrack.hardware.serial.emulator import CameraEmulator, EmulatorConfig
from startrack.hardware.serial.faults import FaultConfig
from startrack.hardware.serial.link import LinkStats
from startrack.hardware.serial.payloads import CameraInfo, FrameHeader
from startrack.hardware.serial.protocol import Command, NakCode
from startrack.hardware.serial.transfer import TransferStats
from startrack.hardware.serial.transport import PtyEmulator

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
    "TransferStats",
]
