"""The startrack exception hierarchy.

Every class also inherits the builtin it refines, so callers that already
catch ``ValueError`` or ``OSError`` keep working, and callers that want to
catch everything startrack raises catch :class:`StartrackError`.  Messages
say what was wrong and what is allowed.
"""

from __future__ import annotations

__all__ = [
    "AttitudeError",
    "CalibrationError",
    "CameraDisconnected",
    "CameraError",
    "CameraTimeout",
    "CatalogError",
    "ConfigError",
    "DatasetError",
    "FrameFormatError",
    "FrameIOError",
    "HardwareError",
    "IdentificationError",
    "ProtocolError",
    "SchedulerError",
    "StartrackError",
]


class StartrackError(Exception):
    """Base class of every error raised by startrack."""


class ConfigError(StartrackError, ValueError):
    """A configuration value (CLI flag, TOML key, keyword) is invalid."""


class CameraError(ConfigError):
    """A camera model is invalid or cannot be read."""


class CatalogError(StartrackError, ValueError):
    """A catalog is missing, malformed, or queried with invalid arguments."""


class AttitudeError(StartrackError, ValueError):
    """Attitude angles or vectors are invalid (e.g. dec outside [-90, 90] deg)."""


class FrameFormatError(StartrackError, ValueError):
    """A frame file has an unsupported or malformed format."""


class FrameIOError(StartrackError, OSError):
    """A frame file cannot be read or written."""


class IdentificationError(StartrackError, RuntimeError):
    """Star identification was called with unusable input."""


class CalibrationError(StartrackError, RuntimeError):
    """A calibration solver was given unusable input or diverged."""


class DatasetError(StartrackError, RuntimeError):
    """A dataset directory is inconsistent with its manifest."""


class HardwareError(StartrackError, OSError):
    """Communication with a camera failed."""


class CameraTimeout(HardwareError, TimeoutError):
    """The camera did not answer within the timeout (after retries)."""


class CameraDisconnected(HardwareError, ConnectionError):
    """The camera's serial link went away."""


class ProtocolError(HardwareError):
    """The camera answered with a malformed or unexpected packet."""


class SchedulerError(StartrackError, ConnectionError):
    """A Dask scheduler cannot be reached (wrong address, not running, firewalled)."""
