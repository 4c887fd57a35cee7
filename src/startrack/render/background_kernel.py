"""The compiled background maps of one detector, sky and exposure: one pass per frame.

:func:`~startrack.render.noise.background_model` needs, per pixel, the mean
background charge ``sky * prnu + dark`` (e-) and its mean and variance in
output units.  The sky changes from frame to frame in a scenario (stray
light, the Earth), so these maps are rebuilt per frame; as numpy expressions
that was about twenty passes over the frame, here it is one (the extremes
are numpy reductions of the maps it writes).

The arithmetic is that of the numpy expressions it replaced, operation by
operation: float32 for the maps (a uniform quantity rounded to float32 first,
as numpy does with a Python float beside a float32 array), float64 for the
variance when the read noise is one number (numpy's ``square`` of a Python
float is a float64 scalar, which promotes).  So the maps are bit for bit
what numpy gave.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["background_maps"]


@numba.njit(cache=True, nogil=True)
def background_maps(
    sky_map, sky_value, prnu, dark_map, dark_value, read_map, read_sq, shot_photo, shot_dark,
    shot_value, scale, offset, mean_e, mean_out, var_out, shot_out, var_e_out,
):  # fmt: skip
    """Fill the (H, W) float32 maps ``mean_e``, ``mean_out``, ``var_out``.

    Each of ``sky_map``, ``prnu``, ``dark_map``, ``read_map`` is an (H, W)
    float32 map, or empty (0, 0) when uniform: then ``sky_value``,
    1, ``dark_value`` (float32) and ``read_sq`` (the read variance, float64)
    hold it.  ``shot_photo``, ``shot_dark``: whether the photo and the dark
    charge have shot noise; ``shot_value`` (float64) is the shot variance
    when it is one number (no noisy charge is a map), else NaN.  ``scale``,
    ``offset`` (float64): the ADC's ``Q * scale + offset`` (rounded to
    float32 for float32 maps).  ``shot_out`` gets the shot variance (e-)
    unless it is empty (it equals ``mean_e`` with both shot noises), and
    ``var_e_out`` the variance (e-) when the read noise is a map.
    """
    h, w = mean_e.shape
    scale32, offset32 = np.float32(scale), np.float32(offset)
    shot_is_scalar = not np.isnan(shot_value)
    # Branch-free pixel loops (they vectorise): a uniform quantity is a row
    # of its value; x * 1 and x + 0 are exact, so the shot-noise switches
    # are factors of 1 or 0, and a uniform shot variance is added to zero.
    sky_row = np.full(w, sky_value, np.float32)
    prnu_row = np.ones(w, np.float32)
    dark_row = np.full(w, dark_value, np.float32)
    scratch = np.empty(w, np.float32)
    f_photo = np.float32(1.0 if shot_photo and not shot_is_scalar else 0.0)
    f_dark = np.float32(1.0 if shot_dark and not shot_is_scalar else 0.0)
    shot32 = np.float32(shot_value) if shot_is_scalar else np.float32(0.0)
    shot64 = shot_value if shot_is_scalar else 0.0
    for r in range(h):
        sk = sky_map[r] if sky_map.shape[0] > 0 else sky_row
        pr = prnu[r] if prnu.shape[0] > 0 else prnu_row
        dk = dark_map[r] if dark_map.shape[0] > 0 else dark_row
        so = shot_out[r] if shot_out.shape[0] > 0 else scratch
        me, mo, vo = mean_e[r], mean_out[r], var_out[r]
        if read_map.shape[0] > 0:
            rd, ve = read_map[r], var_e_out[r]
            for c in range(w):
                photo = sk[c] * pr[c]
                m = photo + dk[c]
                shot = (photo * f_photo + dk[c] * f_dark) + shot32
                me[c] = m
                mo[c] = m * scale32 + offset32
                so[c] = shot
                vf = shot + rd[c] * rd[c]
                ve[c] = vf
                vo[c] = vf * scale32 * scale32
        else:
            for c in range(w):
                photo = sk[c] * pr[c]
                m = photo + dk[c]
                base = photo * f_photo + dk[c] * f_dark
                me[c] = m
                mo[c] = m * scale32 + offset32
                so[c] = base + shot32
                v = (np.float64(base) + shot64) + read_sq
                vo[c] = np.float32(v * scale * scale)
