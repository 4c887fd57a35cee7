"""The spec options of the dir, serial and opencv sources (one ``BaseSource.from_options``)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from startrack.errors import ConfigError
from startrack.frames import Frame, write_frame
from startrack.hardware import open_source
from startrack.hardware.source import opt_bool, opt_int, option_schema

# The options docs/hardware.md documents for each kind ("### dir options"...).
_DOCUMENTED = {
    "dir": "pattern dark flat loop count",
    "serial": "baud timeout_s gap_s retries damaged_retries chunk_bytes window frame_timeout_s "
    "bits roi exposure_s gain count reconnects reconnect_wait_s skip_failed centroids "
    "window_px overlap prefetch",
    "opencv": "count start exposure_s gain width_px height_px loop",
}


def _allowed(spec: str) -> tuple[str, set[str]]:
    """The source named in the unknown-option error of ``spec`` and the names it allows."""
    with pytest.raises(ConfigError) as info:
        open_source(spec)
    message = str(info.value)
    assert "\n" not in message
    match = re.fullmatch(r"(\S+): unknown option\(s\) colour; allowed: (.*)", message)
    assert match is not None, message
    return match[1], set(match[2].split(", "))


@pytest.mark.parametrize("kind", ["dir", "serial", "opencv"])
def test_unknown_option_names_the_source_and_every_documented_option(kind, tmp_path):
    # The option check comes before anything is opened: no port, camera or file needed.
    target = {"dir": str(tmp_path), "serial": "loop://", "opencv": str(tmp_path / "v.mkv")}[kind]
    where, allowed = _allowed(f"{kind}:{target}?colour=red")
    assert where == f"{kind}:{target}"
    assert allowed == set(_DOCUMENTED[kind].split())


def test_bad_option_value_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"dir:.*: bad value 'x' for option 'count'"):
        open_source(f"dir:{tmp_path}?count=x")


def test_dir_options_convert_and_reach_the_source(tmp_path):
    for i in range(2):
        write_frame(Frame(image=np.full((4, 5), i, np.uint16)), tmp_path / f"f{i}.npz")
    (tmp_path / "skip.npz").write_bytes(b"")  # not matched by the pattern
    with open_source(f"dir:{tmp_path}?pattern=f*&loop=yes&count=5") as src:
        values = [int(f.image[0, 0]) for f in src]
    assert values == [0, 1, 0, 1, 0]  # loop=yes -> True, count=5 -> 5, pattern applied


def test_option_schema_maps_each_name_to_its_converter():
    schema = option_schema((opt_int, "count bits"), (opt_bool, "loop"))
    assert dict(schema) == {"count": opt_int, "bits": opt_int, "loop": opt_bool}
    with pytest.raises(TypeError):
        schema["count"] = str  # read-only: the class attribute is shared by every instance
