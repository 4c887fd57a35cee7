"""Frame sources: one protocol for rendered, recorded and live frames.

Every stage that takes frames takes a :class:`FrameSource`, so real frames
(from disk or a serial camera) can stand in for rendered ones.  A source is an
iterable of :class:`startrack.frames.Frame` objects and a context manager
that releases its files or ports.  :func:`open_source` builds one from a
source spec string, the form the command line uses:

``sim[?OPTIONS]``
    :class:`~startrack.hardware.simulated.SimulatedSource` (the renderer).
``dir:PATH[?OPTIONS]``
    :class:`~startrack.hardware.directory.DirectorySource`; a bare path to an
    existing directory means the same.
``serial:DEVICE[?OPTIONS]``
    :class:`~startrack.hardware.serial.capture.SerialCameraSource`; ``DEVICE`` is
    a port (``/dev/ttyACM0``, ``COM3``) or any pyserial URL (``loop://``,
    ``socket://HOST:PORT``, ``rfc2217://HOST:PORT``).
``opencv:TARGET[?OPTIONS]``
    :class:`~startrack.hardware.opencv.OpenCVSource`: a camera index (``0``),
    a device (``/dev/video0``) or a video file, through OpenCV.
``scenario:FILE.toml[?OPTIONS]``
    :class:`~startrack.scenario.source.ScenarioSource`: the rendered frames of
    a mission scenario (orbit, attitude law, mount; ``docs/scenario.md``).

``OPTIONS`` is ``key=value`` pairs joined by ``&`` (each source documents its
keys; an unknown key is an error that lists the allowed ones), for example
``serial:/dev/ttyUSB0?baud=921600&bits=12``.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from startrack.errors import ConfigError

__all__ = [
    "ArraySource",
    "BaseSource",
    "FrameSource",
    "SourceSpec",
    "open_source",
    "option_schema",
    "parse_options",
    "parse_source_spec",
]


@runtime_checkable
class FrameSource(Protocol):
    """What every frame source provides.

    Iterating yields :class:`startrack.frames.Frame` objects (``image`` (H, W)
    array, ``exposure_s``, ``timestamp``, ``meta``, and truth fields when the
    source knows them).  ``len_hint`` is the number of frames when known, else
    ``None`` (an endless camera or simulation).  ``with source: ...`` closes it.
    """

    name: str
    len_hint: int | None

    def __iter__(self) -> Iterator[Any]: ...

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc: object) -> None: ...

    def close(self) -> None: ...


class BaseSource:
    """Context-manager plumbing shared by the sources.

    Subclasses implement ``_frames()`` (a generator of frames) and may override
    :meth:`close`.  ``count`` (``None``: all / endless) caps the iteration.
    A source a spec names (``KIND:TARGET?key=value``, ``KIND`` its class's
    ``name``) lists the options it takes in ``spec_options`` (an
    :func:`option_schema`) and gets :meth:`from_options`.
    """

    name = "source"
    #: The spec options the source takes: name -> converter of the option's text.
    spec_options: ClassVar[Mapping[str, Callable[[Any], Any]]] = MappingProxyType({})

    def __init__(self, *, count: int | None = None) -> None:
        if count is not None and (int(count) != count or count < 0):
            raise ConfigError(f"count must be a non-negative integer or None, got {count!r}")
        self.count = None if count is None else int(count)
        self.closed = False

    @classmethod
    def from_options(
        cls, target: str, options: Mapping[str, Any], *, camera: Any = None, rng: Any = None
    ) -> Any:
        """Build from a spec's target and ``key=value`` options (see ``spec_options``)."""
        opts = take_options(f"{cls.name}:{target}", options, cls.spec_options)
        return cls(target, camera=camera, **cls._spec_keywords(opts, rng=rng))

    @classmethod
    def _spec_keywords(cls, opts: dict[str, Any], *, rng: Any) -> dict[str, Any]:
        """The constructor's keywords from converted spec options (``rng`` unused here)."""
        return opts

    @property
    def len_hint(self) -> int | None:
        return self.count

    def _capped_len(self, n_items: int, *, loop: bool) -> int | None:
        """``len_hint`` of a source of ``n_items`` (endless when it loops), capped by ``count``."""
        if loop:
            return self.count
        return n_items if self.count is None else min(n_items, self.count)

    def _frames(self) -> Iterator[Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def __iter__(self) -> Iterator[Any]:
        if self.closed:
            raise ConfigError(f"{self.name}: source is closed")
        frames = self._frames()
        if self.count is not None:
            frames = itertools.islice(frames, self.count)
        return iter(frames)

    def take(self, n: int) -> list[Any]:
        """The next ``n`` frames (fewer if the source runs out)."""
        return list(itertools.islice(iter(self), int(n)))

    def close(self) -> None:
        """Release files and ports; idempotent."""
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        if self.len_hint is None:
            raise TypeError(f"{self.name}: the number of frames is not known")
        return self.len_hint

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


class ArraySource(BaseSource):
    """Frames from images held in memory (tests, notebooks, the emulator).

    Parameters
    ----------
    images : iterable of (H, W) arrays or Frames
        Arrays are wrapped in frames with ``exposure_s`` and ``timestamp``.
    exposure_s : float or None
    loop : bool
        Start again at the first image when the end is reached (endless).
    """

    name = "array"

    def __init__(
        self,
        images: Iterable[Any],
        *,
        exposure_s: float | None = None,
        loop: bool = False,
        count: int | None = None,
    ) -> None:
        super().__init__(count=count)
        self._items = list(images)
        if not self._items:
            raise ConfigError("ArraySource needs at least one image")
        self.exposure_s = exposure_s
        self.loop = bool(loop)

    @property
    def len_hint(self) -> int | None:
        return self._capped_len(len(self._items), loop=self.loop)

    def _frames(self) -> Iterator[Any]:
        from startrack.hardware._frame import make_frame

        items = itertools.cycle(self._items) if self.loop else self._items
        for i, item in enumerate(items):
            if isinstance(item, np.ndarray):
                yield make_frame(
                    image=item,
                    units="adu",
                    exposure_s=self.exposure_s,
                    meta={"source": "array", "index": i},
                )
            else:
                yield item


# --------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class SourceSpec:
    """A parsed source spec: ``kind`` (one of ``_KINDS``), ``target`` and ``options``."""

    kind: str
    target: str
    options: Mapping[str, str] = field(default_factory=dict)


_KINDS = ("sim", "dir", "serial", "opencv", "scenario")


def parse_options(query: str) -> dict[str, str]:
    """``a=1&b=x`` -> ``{"a": "1", "b": "x"}`` (a bare key means ``"1"``)."""
    options: dict[str, str] = {}
    for part in filter(None, query.split("&")):
        key, sep, value = part.partition("=")
        key = key.strip()
        if not key:
            raise ConfigError(f"empty option name in {query!r}")
        options[key] = value.strip() if sep else "1"
    return options


def parse_source_spec(spec: str) -> SourceSpec:
    """Split a source spec string (see the module docstring).

    Raises
    ------
    ConfigError
        For an unknown kind or an empty target, naming the allowed forms.
    """
    from pathlib import Path

    text = str(spec).strip()
    allowed = (
        "allowed: sim, dir:PATH, serial:DEVICE[?baud=921600], opencv:CAMERA|FILE, "
        "scenario:FILE.toml"
    )
    if not text:
        raise ConfigError(f"empty source spec; {allowed}")
    kind, sep, rest = text.partition(":")
    if kind == "sim" or text.startswith("sim?"):
        kind, rest = "sim", text[3:].lstrip(":")
        target, _, query = rest.partition("?")
        if target:
            raise ConfigError(f"source spec {spec!r}: 'sim' takes options only (sim?key=value)")
        return SourceSpec("sim", "", parse_options(query))
    # Windows drive letters (C:\frames) and bare directories mean dir:.
    if kind not in _KINDS or not sep:
        if Path(text).is_dir():
            return SourceSpec("dir", text, {})
        raise ConfigError(f"unknown source spec {spec!r}; {allowed}")
    target, _, query = rest.partition("?")
    if not target:
        what = "device" if kind == "serial" else "path"
        raise ConfigError(f"source spec {spec!r} names no {what}")
    return SourceSpec(kind, target, parse_options(query))


def open_source(
    spec: str | SourceSpec,
    *,
    camera: Any = None,
    count: int | None = None,
    rng: np.random.Generator | int | None = None,
    **options: Any,
) -> FrameSource:
    """Open a frame source from a spec string.

    Parameters
    ----------
    spec : str or SourceSpec
        ``sim[?...]``, ``dir:PATH[?...]`` or ``serial:DEVICE[?...]``.
    camera : Camera, optional
        The camera model: what ``sim`` renders with, and what ``dir`` and
        ``serial`` attach to frames of matching shape that carry none.
    count : int, optional
        Stop after this many frames (default: all files; endless for sim and
        serial unless the spec says ``count=``).
    rng : Generator, int or None
        Seed of ``sim`` (ignored by the others).
    **options
        Override spec options (Python values, e.g. ``baud=115200``).

    Returns
    -------
    FrameSource
        Use it as ``with open_source(spec) as src: for frame in src: ...``.

    Raises
    ------
    ConfigError
        Unknown kind or option (the message lists the allowed ones).
    FrameIOError, CameraDisconnected
        When the directory or port cannot be opened.
    """
    parsed = spec if isinstance(spec, SourceSpec) else parse_source_spec(spec)
    merged: dict[str, Any] = dict(parsed.options)
    merged.update(options)
    if count is not None:
        merged["count"] = count
    factory = _factory(parsed.kind)
    return factory(parsed.target, merged, camera=camera, rng=rng)


def _factory(kind: str) -> Callable[..., FrameSource]:
    if kind == "sim":
        from startrack.hardware.simulated import SimulatedSource

        return SimulatedSource.from_options
    if kind == "dir":
        from startrack.hardware.directory import DirectorySource

        return DirectorySource.from_options
    if kind == "serial":
        from startrack.hardware.serial.capture import SerialCameraSource

        return SerialCameraSource.from_options
    if kind == "opencv":
        from startrack.hardware.opencv import OpenCVSource

        return OpenCVSource.from_options
    if kind == "scenario":
        from startrack.scenario.source import ScenarioSource

        return ScenarioSource.from_options
    raise ConfigError(f"unknown source kind {kind!r}; allowed: {', '.join(_KINDS)}")


# --------------------------------------------------------------------------- option parsing


def option_schema(
    *groups: tuple[Callable[[Any], Any], str],
) -> Mapping[str, Callable[[Any], Any]]:
    """The schema of :func:`take_options` from ``(converter, "name name ...")`` groups.

    >>> sorted(option_schema((opt_int, "count bits"), (opt_bool, "loop")))
    ['bits', 'count', 'loop']
    """
    schema = {name: convert for convert, names in groups for name in names.split()}
    return MappingProxyType(schema)


def take_options(
    where: str,
    options: Mapping[str, Any],
    schema: Mapping[str, Callable[[Any], Any]],
    *,
    allowed: str | None = None,
) -> dict[str, Any]:
    """Convert ``options`` with ``schema`` (name -> converter); reject unknown names.

    ``allowed`` replaces the sorted list of names in the error message.
    """
    unknown = sorted(set(options) - set(schema))
    if unknown:
        raise ConfigError(
            f"{where}: unknown option(s) {', '.join(unknown)}; "
            f"allowed: {allowed or ', '.join(sorted(schema))}"
        )
    out: dict[str, Any] = {}
    for key, value in options.items():
        try:
            out[key] = schema[key](value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: bad value {value!r} for option {key!r}: {exc}") from None
    return out


def opt_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ValueError("expected one of 1/0, true/false, yes/no, on/off")


def opt_floats(n: int) -> Callable[[Any], tuple[float, ...]]:
    def convert(value: Any) -> tuple[float, ...]:
        if isinstance(value, str):
            parts = [p for p in re.split(r"[,\s]+", value.strip()) if p]
        else:
            parts = list(value)
        if len(parts) != n:
            raise ValueError(f"expected {n} comma-separated numbers")
        out = tuple(float(p) for p in parts)
        if not all(np.isfinite(out)):
            raise ValueError("numbers must be finite")
        return out

    return convert


def opt_ints(n: int) -> Callable[[Any], tuple[int, ...]]:
    floats = opt_floats(n)

    def convert(value: Any) -> tuple[int, ...]:
        vals = floats(value)
        if any(v != int(v) for v in vals):
            raise ValueError(f"expected {n} integers")
        return tuple(int(v) for v in vals)

    return convert


def opt_float(value: Any) -> float:
    out = float(value)
    if not np.isfinite(out):
        raise ValueError("must be finite")
    return out


def opt_int(value: Any) -> int:
    f = float(value)
    if f != int(f):
        raise ValueError("must be an integer")
    return int(f)
