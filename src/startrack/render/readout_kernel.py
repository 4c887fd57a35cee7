"""The compiled read-out of one row block: signal -> noise -> offsets -> ADC, per pixel.

One pass over the block's pixels with no full-size temporaries: per row, the
row's normal variates are drawn into a small buffer (L1 cache,
:func:`~startrack.render.ziggurat.fill_normals_f32`; zeros when noiseless),
then every pixel is

``v = sqrt(star * k + var) * z + star + mean + (row_off + col_off)``, with
``star = signal * prnu`` (all in output units; ``k`` the output units per
electron when the stars have shot noise, else 0), then ``min(v, full)``
(the full well, noiseless read-outs only; +inf otherwise) and
``clip(v, lo, hi)`` (the ADC's code range, or +-inf for float32 electrons);
integer outputs are truncated (the mean holds the half-code offset, so
truncation rounds).  float32 arithmetic, in the order of the numpy
expressions it replaced; the pixel loop has no branches, so it vectorises.
"""

from __future__ import annotations

import numba
import numpy as np

from startrack.render.ziggurat import fill_normals_f32

__all__ = ["read_out_rows"]


@numba.njit(cache=True, nogil=True)
def read_out_rows(
    signal, prnu, mean, var, row_off, col_off, k, noisy, state, given, threshold, full, lo, hi,
    buf, out,
):  # fmt: skip
    """Read out the rows ``signal`` (star e-, (R, W)) into ``out`` (R, W); see the module.

    ``prnu``, ``mean``, ``var`` (R, W) and ``row_off`` (R,), ``col_off`` (W,) are
    in output units; ``state`` is the block's SFC64 state (advanced in place);
    ``given`` (R, W) normals replace it when ``given.shape[0] > 0``; ``buf`` (W,)
    float32 scratch.  Returns the number of pixels with star signal above
    ``threshold`` e-.
    """
    rows, w = signal.shape
    use_given = given.shape[0] > 0
    if not noisy:
        buf[:] = 0.0
    n_above = 0
    for r in range(rows):
        if noisy:
            if use_given:
                buf[:] = given[r]
            else:
                fill_normals_f32(state, buf)
        roff = row_off[r]
        for c in range(w):
            s = signal[r, c]
            n_above += s > threshold
            star = s * prnu[r, c]
            v = np.sqrt(star * k + var[r, c]) * buf[c] + star
            v = v + mean[r, c]
            v = v + (roff + col_off[c])
            v = min(v, full)
            v = min(max(v, lo), hi)
            out[r, c] = v
    return n_above
