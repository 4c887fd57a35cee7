"""Camera TOML files: reading a file into a key mapping, and the one TOML formatter.

A camera TOML holds the model's parameters as top-level keys (or in a
``[camera]`` table) and a ``model`` key naming the model
(``"pinhole-radial"`` when absent: files written before the key existed).
Each model writes its own keys with :func:`format_toml` and checks them with
:func:`check_keys`; :func:`startrack.camera.load_camera` dispatches on ``model``.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from startrack.errors import CameraError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["DEFAULT_MODEL", "check_keys", "format_toml", "model_name", "read_toml"]

#: The model of a camera file or dict without a ``model`` key.
DEFAULT_MODEL = "pinhole-radial"


def read_toml(path: str | Path) -> dict[str, Any]:
    """The camera keys of a TOML file: its top level, or its ``[camera]`` table.

    Raises
    ------
    CameraError
        The file is missing, unreadable, not UTF-8 or not valid TOML.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CameraError(f"camera file not found: {path}") from None
    except OSError as exc:
        raise CameraError(f"cannot read camera file {path}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise CameraError(f"camera file {path} is not UTF-8 text ({exc.reason})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CameraError(f"malformed TOML in {path}: {exc}") from None
    if "camera" in data and isinstance(data["camera"], dict):
        data = data["camera"]
    return data


def model_name(data: Mapping[str, Any], *, source: str = "camera") -> str:
    """The ``model`` key of a camera mapping (``"pinhole-radial"`` when absent)."""
    name = data.get("model", DEFAULT_MODEL)
    if not isinstance(name, str):
        raise CameraError(f"{source}: model must be a string, got {name!r}")
    return name


def check_keys(
    data: Mapping[str, Any],
    *,
    allowed: Sequence[str],
    required: Iterable[str],
    source: str = "camera",
) -> dict[str, Any]:
    """The parameters of a camera mapping without ``model``: unknown or missing keys are errors."""
    params = {k: v for k, v in data.items() if k != "model"}
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise CameraError(
            f"{source}: unknown camera key(s) {', '.join(unknown)}; allowed: {', '.join(allowed)}"
        )
    missing = [k for k in required if k not in params]
    if missing:
        raise CameraError(f"{source}: missing required camera key(s) {', '.join(missing)}")
    return params


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(float(value))  # shortest repr that round-trips exactly
    return repr(value)


def format_toml(model: str, params: Mapping[str, Any], *, comments: Sequence[str] = ()) -> str:
    """TOML text: ``# comments``, ``model = "..."``, then one ``key = value`` per parameter."""
    lines = [f"# {c}" for c in comments]
    lines.append(f"model = {_toml_value(model)}")
    lines += [f"{key} = {_toml_value(value)}" for key, value in params.items()]
    return "\n".join(lines) + "\n"
