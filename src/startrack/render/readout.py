"""Gaussian-mode read-out in fixed row blocks, on parallel threads.

A frame's normal variates come in :data:`NOISE_BLOCKS` row blocks (64 rows,
256 KB of float32 for 1024 columns: a block's draw, arithmetic and ADC stay
in the L2 cache), each from its own child generator, processed on parallel
threads (numpy releases the GIL).  The block count is fixed, so the pixels do
not depend on the number of cores or threads.

Threads per read-out: ``STARTRACK_RENDER_THREADS`` (default 4, at most the
CPU count), read at every read-out; ``1`` avoids oversubscription when many
processes render at once (the pixels do not change).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError
from startrack.render.adc import AdcTransfer
from startrack.render.noise import BackgroundModel, box_muller, exact_charge

if TYPE_CHECKING:
    from startrack.render.detector import Detector

__all__ = ["NOISE_BLOCKS", "block_read_out", "render_threads"]

NOISE_BLOCKS = 16
_DEFAULT_THREADS = 4
_POOL: ThreadPoolExecutor | None = None
_POOL_KEY: tuple[int, int] = (-1, 0)  # (pid, workers): a forked child must not reuse it


def render_threads() -> int:
    """Threads per read-out: ``STARTRACK_RENDER_THREADS`` (default 4), at most the CPUs."""
    raw = os.environ.get("STARTRACK_RENDER_THREADS", "").strip()
    try:
        wanted = int(raw) if raw else _DEFAULT_THREADS
    except ValueError:
        raise ConfigError(
            f"STARTRACK_RENDER_THREADS must be a whole number of threads, got {raw!r}"
        ) from None
    return max(1, min(wanted, os.cpu_count() or 1))


def _block_generators(rng: np.random.Generator) -> list[np.random.Generator]:
    seed_seq = getattr(rng.bit_generator, "seed_seq", None)
    if isinstance(seed_seq, np.random.SeedSequence):
        seeds = seed_seq.spawn(NOISE_BLOCKS)
    else:  # a generator without a SeedSequence: seed the children from its stream
        seeds = [np.random.SeedSequence(int(v)) for v in rng.integers(2**63, size=NOISE_BLOCKS)]
    # SFC64 is the fastest of numpy's bit generators (~20% over PCG64).
    return [np.random.Generator(np.random.SFC64(ss)) for ss in seeds]


def _run_blocks(work: Any) -> None:
    """``work(i)`` for every block, on the read-out threads."""
    global _POOL, _POOL_KEY
    workers = render_threads()
    if workers <= 1:
        for i in range(NOISE_BLOCKS):
            work(i)
        return
    key = (os.getpid(), workers)
    if _POOL is None or key != _POOL_KEY:
        if _POOL is not None and _POOL_KEY[0] == key[0]:
            _POOL.shutdown(wait=False)
        _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="startrack-noise")
        _POOL_KEY = key
    for future in [_POOL.submit(work, i) for i in range(NOISE_BLOCKS)]:
        future.result()


def _normals(det: Detector, gen: np.random.Generator, shape: tuple[int, int]) -> NDArray:
    if det.fast_normals:
        return box_muller(gen, shape)
    return gen.standard_normal(shape, dtype=np.float32)


def block_read_out(
    det: Detector,
    signal: NDArray[np.float32],
    bg: BackgroundModel,
    rng: np.random.Generator,
    cosmic: list[dict[str, Any]],
    *,
    threshold: float,
    noisy: bool,
    offsets_e: NDArray[np.float32] | None = None,
) -> NDArray:
    """Gaussian-mode (or noiseless) read-out in row blocks processed in parallel.

    Per block, in cache: star signal through the PRNU, its shot variance
    added to the background's, one normal per pixel scaled and shifted,
    ADC.  Afterwards pixels above ``threshold`` e- of star signal (they may
    reach the full well) and cosmic-ray pixels are redrawn exactly, each
    with a fresh normal for its read noise.  ``offsets_e`` (row and column
    offsets, e-) are added to every pixel before the ADC.
    """
    h, w = signal.shape
    adc = AdcTransfer.of(det)
    mean_out, var_out, prnu = bg.mean_out, bg.var_out, bg.prnu_scaled
    full = adc.level(det.full_well_e)
    image = np.empty((h, w), adc.dtype)
    bounds = np.linspace(0, h, NOISE_BLOCKS + 1).astype(int)
    gens = _block_generators(rng) if noisy else None
    finite = math.isfinite(threshold)
    exact: list[NDArray] = [np.zeros(0, np.intp)] * NOISE_BLOCKS
    f_scale = np.float32(adc.scale)

    def rows(a: Any, r0: int, r1: int) -> Any:
        return a[r0:r1] if np.ndim(a) else a

    def work(i: int) -> None:
        r0, r1 = int(bounds[i]), int(bounds[i + 1])
        sig = signal[r0:r1]
        if finite and sig.max() > threshold:
            exact[i] = np.flatnonzero(sig > threshold) + r0 * w
        star = sig * rows(prnu, r0, r1)  # output units
        if noisy:
            n = _normals(det, gens[i], (r1 - r0, w))
            if det.shot_noise:
                sd = star * f_scale  # star shot variance, output units^2
                sd += rows(var_out, r0, r1)
                np.sqrt(sd, out=sd)
                n *= sd
            else:
                n *= rows(bg.std_out, r0, r1)
            n += star
        else:
            n = star
        n += rows(mean_out, r0, r1)
        if offsets_e is not None:
            n += offsets_e[r0:r1] * f_scale
        if full is not None and not noisy:
            np.minimum(n, full, out=n)
        adc.digitise_into(n, image[r0:r1])

    _run_blocks(work)
    flat_sig = signal.ravel()
    ex = np.concatenate(exact)
    extra = None
    if cosmic:
        cr_idx = np.concatenate([c["_idx"] for c in cosmic])
        cr_val = np.concatenate([c["_e"] for c in cosmic])
        cr_idx, inverse = np.unique(cr_idx, return_inverse=True)
        ex = np.union1d(ex, cr_idx)
        extra = np.zeros(ex.size)
        extra[np.searchsorted(ex, cr_idx)] = np.bincount(inverse, weights=cr_val)
    if ex.size:
        ex_raw = rng.standard_normal(ex.size) if noisy else None
        ex_e = flat_sig[ex].astype(np.float64)
        charge = exact_charge(det, bg, ex, ex_e, ex_raw, rng, extra_e=extra)
        if offsets_e is not None:
            charge = charge + offsets_e.ravel()[ex]
        image.ravel()[ex] = adc.codes(charge * adc.scale + adc.offset).astype(image.dtype)
    return image
