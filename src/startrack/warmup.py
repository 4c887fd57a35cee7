"""Compile the numba kernels ahead of first use, and say how long it took.

numba compiles a kernel on its first call for each set of argument types
and, with ``cache=True``, stores the machine code on disk (next to the
module, or under ``NUMBA_CACHE_DIR``), so only the first run after an
install or an upgrade pays for it.  :func:`warm_up` calls every stage's
kernels on small synthetic inputs of the types the stages use (8- and
16-bit integer and float32 frames), so that the first real frame runs at
full speed; ``startrack warmup`` (which ``make demo`` runs first) reports
the time on stderr.

numba keys each cached kernel to its own source file only: a kernel that
inlines a compiled function from another module keeps the old machine code
when only that other module changes.  :func:`clear_kernel_cache` (``startrack
warmup --fresh``) deletes startrack's cached kernels, for a checkout whose
kernels were edited or an upgrade over an old install.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

__all__ = ["STAGES", "clear_kernel_cache", "kernel_cache_dirs", "warm_up"]


def _synthetic_frame(rng: np.random.Generator) -> np.ndarray:
    """A 128 x 128 float frame with stars (a close pair, a saturated one), a hot pixel."""
    h = w = 128
    yy, xx = np.mgrid[:h, :w]
    img = 100.0 + rng.normal(0.0, 3.0, (h, w))
    stars = [(30.3, 40.6, 3e4), (70.2, 90.4, 2e4), (95.7, 30.1, 1.5e4), (60.0, 60.0, 1e4)]
    stars += [(64.5, 61.8, 3e3), (20.4, 100.2, 2e5), (110.0, 110.0, 800.0)]
    for x, y, flux in stars:
        img += flux / (2 * np.pi) * np.exp(-0.5 * ((xx - x) ** 2 + (yy - y) ** 2))
    img[80, 20] += 3000.0  # a hot pixel: the sharpness kernels
    return np.minimum(img, 4000.0)


def _centroid() -> None:
    from startrack.centroid import find_stars, measure_stars

    img = _synthetic_frame(np.random.default_rng(0))
    frames = [
        np.rint(img).astype(np.uint16),
        np.rint(img * 16.0).astype(np.uint16),  # 16-bit pixels: int32 sums in the detection
        np.rint(img / 16.0).astype(np.uint8),
        img.astype(np.float32),
    ]
    for frame in frames:
        find_stars(frame)
    for method in ("cog", "wcog", "gauss"):
        find_stars(frames[0], method=method)
    measure_stars(frames[2], [30.0, 70.0], [40.0, 90.0])


def _render() -> None:
    from startrack.camera import Camera
    from startrack.render import render_frame
    from startrack.sky import Observer

    camera = Camera.seed_default()
    render_frame(camera, (83.8, -1.2, 0.0), rng=0)  # star drawing, full-noise read-out
    # With a time: the apparent place and the bodies' kernels.
    render_frame(camera, (83.8, -1.2, 0.0), rng=0, observer=Observer(time="2027-03-21T00:00:00"))


def _identify() -> None:
    from startrack.camera import Camera
    from startrack.centroid import find_stars
    from startrack.identify import identify
    from startrack.render import render_frame

    camera = Camera.seed_default()
    stars = find_stars(render_frame(camera, (83.8, -1.2, 0.0), rng=0))
    lost = identify(stars, camera)  # lost in space, verification, refinement
    if lost.identified:
        identify(stars, camera, prior=lost.attitude, prior_sigma_deg=0.2)  # tracking
    identify(stars, Camera.seed_initial_guess())  # focal-length search


#: Stage name -> function that calls that stage's kernels once.
STAGES: dict[str, Callable[[], None]] = {
    "centroid": _centroid,
    "render": _render,
    "identify": _identify,
}


def warm_up(stages: Sequence[str] | None = None) -> dict[str, float]:
    """Compile (or load from the disk cache) the kernels of ``stages`` (default all).

    Returns
    -------
    dict
        Seconds spent per stage (compilation, or loading the cached code).
    """
    names = list(STAGES) if stages is None else list(stages)
    unknown = sorted(set(names) - set(STAGES))
    if unknown:
        from startrack.errors import ConfigError

        raise ConfigError(f"unknown warm-up stage(s) {unknown}; known: {sorted(STAGES)}")
    seconds = {}
    for name in names:
        t0 = time.perf_counter()
        STAGES[name]()
        seconds[name] = time.perf_counter() - t0
    return seconds


def _probe() -> None:  # a function for numba's cache locators to place
    pass


def kernel_cache_dirs(*, root: str | os.PathLike | None = None) -> list[Path]:
    """The directories where numba may keep cached kernels of the package under ``root``.

    Each module directory's ``__pycache__``, and numba's own places for it
    below ``NUMBA_CACHE_DIR`` (when set) and below the user-wide cache (used
    when the package directory is not writable), as numba's cache locators
    name them.
    """
    from numba.core import config
    from numba.core.caching import UserProvidedCacheLocator, UserWideCacheLocator

    package = Path(root) if root is not None else Path(__file__).resolve().parent
    dirs: list[Path] = []
    for folder in sorted({p.parent for p in package.rglob("*.py")}):
        probe = str(folder / "__init__.py")
        dirs.append(folder / "__pycache__")
        locators = [UserWideCacheLocator]
        if config.CACHE_DIR:
            locators.append(UserProvidedCacheLocator)
        for locator in locators:
            dirs.append(Path(locator(_probe, probe).get_cache_path()))
    return dirs


def clear_kernel_cache(*, root: str | os.PathLike | None = None) -> int:
    """Delete the numba kernels cached on disk for the package under ``root``.

    The ``*.nbi`` (index) and ``*.nbc`` (machine code) files in every place
    :func:`kernel_cache_dirs` names; byte code and sources are kept.

    Parameters
    ----------
    root : path-like, optional
        The package directory (default: the installed ``startrack``).

    Returns
    -------
    int
        Number of cache files deleted.

    Raises
    ------
    FrameIOError
        When a cache file cannot be deleted (the files before it are gone).
    """
    n = 0
    for folder in kernel_cache_dirs(root=root):
        if folder.is_dir():
            for path in folder.glob("*.nb[ic]"):
                try:
                    path.unlink()
                except OSError as exc:
                    from startrack.errors import FrameIOError

                    raise FrameIOError(
                        f"cannot delete the cached kernel {path} ({exc.strerror}); "
                        "delete it by hand or set NUMBA_CACHE_DIR to a writable directory"
                    ) from None
                n += 1
    return n
