"""``startrack warmup``: after it, centroiding real frames compiles nothing more."""

from __future__ import annotations

import numpy as np
import pytest
from numba.core import event

from startrack.centroid import find_stars
from startrack.cli.main import main
from startrack.errors import ConfigError
from startrack.warmup import warm_up


def test_after_warmup_find_stars_compiles_nothing(capsys, star_image):
    assert main(["warmup"]) == 0
    err = capsys.readouterr().err
    assert "compiled kernels ready in" in err and "centroid" in err
    rng = np.random.default_rng(4)
    x, y = rng.uniform(10, 190, 30), rng.uniform(10, 150, 30)
    img = star_image((160, 200), x, y, rng.uniform(300, 3e5, 30), 1.1, rng=rng)
    frames = [
        np.clip(np.rint(img), 0, 65535).astype(np.uint16),
        np.clip(np.rint(img / 64), 0, 255).astype(np.uint8),
        img.astype(np.float32),
    ]
    with event.install_recorder("numba:compile") as rec:
        for frame in frames:
            assert len(find_stars(frame)) > 10
        find_stars(frames[0], method="gauss")
    compiled = sorted({ev.data["dispatcher"].py_func.__qualname__ for _, ev in rec.buffer})
    assert compiled == []


def test_warmup_unknown_stage():
    with pytest.raises(ConfigError, match="unknown warm-up stage"):
        warm_up(["render-kernels-typo"])
