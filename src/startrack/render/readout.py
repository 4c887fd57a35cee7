"""Gaussian-mode read-out in fixed row blocks, on parallel threads.

A frame's normal variates come in :data:`NOISE_BLOCKS` row blocks (64 rows
for 1024), each from its own SFC64 stream seeded by a child of the frame
rng's SeedSequence, each read out by one compiled pass
(:mod:`~startrack.render.readout_kernel`, GIL released) on parallel
threads.  The block count is fixed, so the pixels do not depend on the
number of cores or threads.

Threads per read-out: ``STARTRACK_RENDER_THREADS`` (default 4, at most the
CPU count), read at every read-out; ``1`` avoids oversubscription when many
processes render at once (the pixels do not change).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError
from startrack.render.adc import AdcTransfer
from startrack.render.noise import BackgroundModel, exact_charge
from startrack.render.readout_kernel import read_out_rows
from startrack.render.ziggurat import sfc64_state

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


def _block_seeds(rng: np.random.Generator) -> list[np.random.SeedSequence]:
    seed_seq = getattr(rng.bit_generator, "seed_seq", None)
    if isinstance(seed_seq, np.random.SeedSequence):
        return seed_seq.spawn(NOISE_BLOCKS)
    # A generator without a SeedSequence: seed the children from its stream.
    return [np.random.SeedSequence(int(v)) for v in rng.integers(2**63, size=NOISE_BLOCKS)]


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


def block_read_out(
    det: Detector,
    signal: NDArray[np.float32],
    bg: BackgroundModel,
    rng: np.random.Generator,
    cosmic: list[dict[str, Any]],
    *,
    threshold: float,
    noisy: bool,
    row_offsets_e: NDArray[np.float32] | None = None,
    col_offsets_e: NDArray[np.float32] | None = None,
) -> NDArray:
    """Gaussian-mode (or noiseless) read-out in row blocks processed in parallel.

    Per block, one compiled pass (:func:`~startrack.render.readout_kernel.read_out_rows`):
    star signal through the PRNU, its shot variance added to the
    background's, one normal per pixel (the block's own SFC64 stream through
    the compiled ziggurat, or numpy's ``standard_normal`` with
    ``fast_normals=False``) scaled and shifted, the row and column offsets
    (e-, ``row_offsets_e`` (H,), ``col_offsets_e`` (W,)), ADC.  Afterwards pixels
    above ``threshold`` e- of star signal (they may reach the full well) and
    cosmic-ray pixels are redrawn exactly, each with a fresh normal for its
    read noise.
    """
    h, w = signal.shape
    adc = AdcTransfer.of(det)
    full = adc.level(det.full_well_e)
    image = np.empty((h, w), adc.dtype)
    bounds = np.linspace(0, h, NOISE_BLOCKS + 1).astype(int)
    seeds = _block_seeds(rng) if noisy else None
    f_scale = np.float32(adc.scale)
    star_var = f_scale if det.shot_noise else np.float32(0.0)
    no_normals = np.zeros((0, 0), np.float32)
    col = np.zeros(w, np.float32) if col_offsets_e is None else col_offsets_e * f_scale
    row = np.zeros(h, np.float32) if row_offsets_e is None else row_offsets_e * f_scale
    col, row = col.astype(np.float32), row.astype(np.float32)
    exact: list[NDArray] = [np.zeros(0, np.intp)] * NOISE_BLOCKS
    limit = np.float32(min(threshold, np.finfo(np.float32).max))
    inf = np.float32(np.inf)
    top = inf if full is None or noisy else np.float32(full)
    lo, hi = (np.float32(0), np.float32(adc.max_code)) if adc.digital else (-inf, inf)

    def work(i: int) -> None:
        r0, r1 = int(bounds[i]), int(bounds[i + 1])
        if r1 <= r0:
            return
        sig = signal[r0:r1]
        state = np.zeros(4, np.uint64)
        given = no_normals
        if noisy:
            if det.fast_normals:
                state = sfc64_state(seeds[i])
            else:
                gen = np.random.Generator(np.random.SFC64(seeds[i]))
                given = gen.standard_normal((r1 - r0, w), dtype=np.float32)
        n_above = read_out_rows(
            sig, bg.prnu_scaled[r0:r1], bg.mean_out[r0:r1], bg.var_out[r0:r1], row[r0:r1], col,
            star_var, noisy, state, given, limit, top, lo, hi, np.empty(w, np.float32),
            image[r0:r1],
        )  # fmt: skip
        if n_above:
            exact[i] = np.flatnonzero(sig > threshold) + r0 * w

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
        rows_ex, cols_ex = np.divmod(ex, w)
        if row_offsets_e is not None:
            charge = charge + row_offsets_e[rows_ex]
        if col_offsets_e is not None:
            charge = charge + col_offsets_e[cols_ex]
        image.ravel()[ex] = adc.codes(charge * adc.scale + adc.offset).astype(image.dtype)
    return image
