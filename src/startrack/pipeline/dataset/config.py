"""What determines a dataset's pixels: :class:`DatasetConfig`, ``--vary`` and the frame plan.

A dataset is the frames of one
:class:`~startrack.hardware.simulated.SimulatedSource` (:meth:`DatasetConfig.source`)
written to disk, so its frames are those ``startrack run --source sim`` sees
with the same options and seed.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from startrack.camera import Camera, camera_from_dict, is_camera
from startrack.errors import ConfigError
from startrack.hardware.sim_options import check_vary, convert_sim_options
from startrack.hardware.simulated import FramePlan, load_attitudes

__all__ = [
    "DATASET_FORMATS",
    "MANIFEST_NAME",
    "DatasetConfig",
    "frame_plan",
    "load_attitudes",
    "parse_vary",
]

#: The manifest's file name inside a dataset directory.
MANIFEST_NAME = "dataset.json"
#: Image formats a dataset can be written in, and their file suffixes.
DATASET_FORMATS = {"fits": ".fits", "png": ".png", "tiff": ".tiff", "exr": ".exr"}


def _jsonable(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


@dataclass(frozen=True, kw_only=True)
class DatasetConfig:
    """Everything that determines a dataset's pixels (immutable).

    Parameters
    ----------
    n_frames : int
        Number of frames (>= 1).
    seed : int
        Master seed (>= 0) of all frames and of the sensor's fixed pattern.
    format : {"fits", "png", "tiff", "exr"}
        Image file format.
    camera : Camera
        The camera every frame is rendered with (before ``vary``).
    attitudes : str
        ``"random"`` (uniform over SO(3), drawn per frame, unless ``render``
        names another profile) or the name of the attitude file (kept for the
        record; the attitudes themselves are in :attr:`attitude_table`).
    attitude_table : tuple of (ra_deg, dec_deg, roll_deg), optional
        One attitude per frame when ``attitudes`` is a file.
    vary : tuple of (name, lo, hi)
        Parameters drawn uniformly in ``[lo, hi]`` per frame: any numeric
        :class:`Camera` field (``f_mm``, ``x0_mm``, ``k1_per_mm2``...) or
        render setting (``exposure_s``...; see :func:`parse_vary`).
    render : dict
        Options of the simulated source (``--set NAME=VALUE``): render
        settings (``exposure_s``, ``read_noise_e``...) and the attitude
        profile (``profile``, ``ra_deg``, ``dec_deg``, ``roll_deg``,
        ``rate_deg_per_s``, ``interval_s``); see
        :mod:`startrack.hardware.sim_options`.
    """

    n_frames: int
    seed: int = 0
    format: str = "fits"
    camera: Camera = field(default_factory=Camera.seed_default)
    attitudes: str = "random"
    attitude_table: tuple[tuple[float, float, float], ...] | None = None
    vary: tuple[tuple[str, float, float], ...] = ()
    render: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.n_frames, bool) or not isinstance(self.n_frames, (int, np.integer)):
            raise ConfigError(f"n_frames must be an integer, got {self.n_frames!r}")
        if self.n_frames < 1:
            raise ConfigError(f"n_frames must be >= 1, got {self.n_frames}")
        object.__setattr__(self, "n_frames", int(self.n_frames))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed}")
        object.__setattr__(self, "seed", int(self.seed))
        if self.format not in DATASET_FORMATS:
            raise ConfigError(
                f"unknown dataset format {self.format!r}; allowed: {', '.join(DATASET_FORMATS)}"
            )
        if not is_camera(self.camera):
            raise ConfigError(f"camera must be a camera model, got {type(self.camera).__name__}")
        if self.attitudes != "random":
            if self.attitude_table is None:
                raise ConfigError("attitudes from a file need attitude_table (see load_attitudes)")
            if len(self.attitude_table) < self.n_frames:
                raise ConfigError(
                    f"attitude file {self.attitudes} has {len(self.attitude_table)} attitudes, "
                    f"fewer than the {self.n_frames} frames asked for"
                )
            table = tuple(
                tuple(float(v) for v in row) for row in self.attitude_table[: self.n_frames]
            )
            object.__setattr__(self, "attitude_table", table)
        object.__setattr__(self, "vary", check_vary(self.vary, self.camera))
        if "attitudes" in self.render:
            raise ConfigError("--set attitudes: use --attitudes FILE")
        render = convert_sim_options(self.render, where="--set", allow_sequence=False)
        # JSON values (lists, not tuples), so a manifest read back compares equal.
        object.__setattr__(self, "render", {k: _jsonable(v) for k, v in render.items()})
        self.source()  # every option is checked now, not on a worker

    def source(self):
        """The :class:`~startrack.hardware.simulated.SimulatedSource` of these frames."""
        from startrack.hardware.simulated import SimulatedSource

        return SimulatedSource.from_options(
            "",
            {**self.render, "count": self.n_frames},
            camera=self.camera,
            rng=self.seed,
            vary=self.vary,
            attitude_table=self.attitude_table,
        )

    def to_dict(self) -> dict[str, Any]:
        """The configuration as JSON values (what the manifest stores and compares)."""
        return {
            "n_frames": self.n_frames,
            "seed": self.seed,
            "format": self.format,
            "camera": self.camera.to_dict(),
            "attitudes": self.attitudes,
            "attitude_table": None
            if self.attitude_table is None
            else [list(row) for row in self.attitude_table],
            "vary": {name: [lo, hi] for name, lo, hi in self.vary},
            "render": dict(self.render),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DatasetConfig:
        """Inverse of :meth:`to_dict`."""
        table = data.get("attitude_table")
        return cls(
            n_frames=data["n_frames"],
            seed=data["seed"],
            format=data["format"],
            camera=camera_from_dict(data["camera"], source=MANIFEST_NAME),
            attitudes=data.get("attitudes", "random"),
            attitude_table=None if table is None else tuple(tuple(r) for r in table),
            vary=tuple((n, lo, hi) for n, (lo, hi) in dict(data.get("vary") or {}).items()),
            render=dict(data.get("render") or {}),
        )

    def image_name(self, index: int) -> str:
        """File name of frame ``index``'s image."""
        return f"frame_{index:06d}{DATASET_FORMATS[self.format]}"

    @staticmethod
    def truth_name(index: int) -> str:
        """File name of frame ``index``'s JSON truth sidecar."""
        return f"frame_{index:06d}.json"


def parse_vary(specs: Iterable[str]) -> tuple[tuple[str, float, float], ...]:
    """Parse ``NAME=LO:HI`` strings (the ``--vary`` flag) into ``(name, lo, hi)``.

    Names are checked against the default camera's fields and the render
    settings (:class:`DatasetConfig` checks them again against its camera).

    Raises
    ------
    ConfigError
        For a malformed spec or an unknown name (the message lists the allowed ones).
    """
    out = []
    for spec in specs:
        name, sep, rng_text = str(spec).partition("=")
        lo_text, sep2, hi_text = rng_text.partition(":")
        if not sep or not sep2 or not name.strip():
            raise ConfigError(f"--vary expects NAME=LO:HI (e.g. f_mm=43.0:43.6), got {spec!r}")
        try:
            lo, hi = float(lo_text), float(hi_text)
        except ValueError:
            raise ConfigError(f"--vary {spec!r}: LO and HI must be numbers") from None
        out.append((name.strip(), lo, hi))
    # Names only here (LO > HI is the configuration's to reject, with its camera).
    check_vary([(n, 0.0, 0.0) for n, _, _ in out], Camera.seed_default())
    return tuple(out)


def frame_plan(config: DatasetConfig, index: int) -> FramePlan:
    """What frame ``index`` of a dataset is: camera, attitude, settings, noise stream.

    Pure function of ``(config, index)`` (:meth:`SimulatedSource.plan
    <startrack.hardware.simulated.SimulatedSource.plan>`): the frame's
    ``SeedSequence`` is ``SeedSequence(seed, spawn_key=(index,))``, identical
    to ``SeedSequence(seed).spawn(n)[index]``.
    """
    if not 0 <= index < config.n_frames:
        raise ConfigError(f"frame index {index} outside 0..{config.n_frames - 1}")
    return config.source().plan(index)
