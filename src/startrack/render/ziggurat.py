"""Compiled standard normal float32 variates: the ziggurat method on SFC64.

Marsaglia & Tsang (2000), "The Ziggurat Method for Generating Random
Variables", J. Stat. Softw. 5(8): 256 layers; a 32-bit word gives the layer
(8 bits), the sign (1 bit) and a 23-bit abscissa; 99 % of the variates are
one table look-up and a multiply, the rest are decided by the exact wedge
test ``f(x) > y`` or drawn from the exact tail beyond ``r = 3.654`` (no cut).
The layout of the word and the tables are those of numpy's float32
ziggurat (``Generator.standard_normal(dtype=float32)``), computed here by
Marsaglia & Tsang's recursion; the slow paths draw 53-bit uniforms.  Written
for numba with the generator state in registers and a branch-free sign, it
costs about a third of numpy's (which calls its bit generator through a
function pointer per variate).

The bit generator is numpy's SFC64 (Chris Doty-Humphrey's Small Fast
Chaotic PRNG) ported to numba, its state a ``uint64`` array
``(a, b, c, counter)``: :func:`sfc64_state` seeds it as numpy does, so it
gives numpy's ``SFC64`` stream word for word (tested).  Kernels are
``njit(cache=True, nogil=True)``: callers run them on threads, one state per
thread.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["fill_normals_f32", "sfc64_next", "sfc64_state", "standard_normal_f32"]

_LAYERS = 256
_R = 3.6541528853610088  # right edge of the base layer (Marsaglia & Tsang, 256 layers)
_V = 0.00492867323399  # area of every layer


def _tables() -> tuple[NDArray[np.uint32], NDArray[np.float32], NDArray[np.float32]]:
    """``ki`` (acceptance bounds of the 23-bit abscissa), ``wi`` (scales), ``fi`` (f(x_i))."""
    m = float(1 << 23)
    ki = np.zeros(_LAYERS, np.float64)
    wi = np.zeros(_LAYERS, np.float64)
    fi = np.zeros(_LAYERS, np.float64)
    dn = tn = _R
    q = _V / math.exp(-0.5 * dn * dn)
    ki[0] = (dn / q) * m
    ki[1] = 0.0
    wi[0] = q / m
    wi[-1] = dn / m
    fi[0] = 1.0
    fi[-1] = math.exp(-0.5 * dn * dn)
    for i in range(_LAYERS - 2, 0, -1):
        dn = math.sqrt(-2.0 * math.log(_V / dn + math.exp(-0.5 * dn * dn)))
        ki[i + 1] = (dn / tn) * m
        tn = dn
        fi[i] = math.exp(-0.5 * dn * dn)
        wi[i] = dn / m
    return ki.astype(np.uint32), wi.astype(np.float32), fi.astype(np.float32)


_KI, _WI, _FI = _tables()
_INV_R = 1.0 / _R
_U53 = 1.0 / 9007199254740992.0


def sfc64_state(seed: np.random.SeedSequence) -> NDArray[np.uint64]:
    """The state ``(a, b, c, counter)`` of numpy's ``SFC64(seed)`` (same seeding, same stream)."""
    return np.array(np.random.SFC64(seed).state["state"]["state"], np.uint64)


@numba.njit(cache=True, nogil=True)
def sfc64_next(s):
    """Next 64-bit word of SFC64 (numpy's rotation 24, shifts 11 and 3)."""
    tmp = s[0] + s[1] + s[3]
    s[3] += numba.uint64(1)
    s[0] = s[1] ^ (s[1] >> numba.uint64(11))
    s[1] = s[2] + (s[2] << numba.uint64(3))
    s[2] = ((s[2] << numba.uint64(24)) | (s[2] >> numba.uint64(40))) + tmp
    return tmp


@numba.njit(cache=True, nogil=True)
def _next_float(s):
    """A float64 uniform in [0, 1) with 53 random bits (slow paths only)."""
    return float(sfc64_next(s) >> numba.uint64(11)) * _U53


@numba.njit(cache=True, nogil=True)
def _slow_path(s, idx, rabs, x):
    """Whether the draw outside the layer's rectangle is accepted, and its value."""
    if idx == 0:
        # The tail beyond r (Marsaglia 1964), exact (no cut): x = r + E1 / r with
        # E2 > (E1 / r)^2 / 2 for exponential E1, E2.
        while True:
            xx = -_INV_R * math.log1p(-_next_float(s))
            yy = -math.log1p(-_next_float(s))
            if yy + yy > xx * xx:
                t = numba.float32(_R + xx)
                return True, (-t if x < 0 else t)
    # The wedge between the rectangle and the density: accept if f(x) > y.
    xf = float(x)
    y = (float(_FI[idx - 1]) - float(_FI[idx])) * _next_float(s) + float(_FI[idx])
    return y < math.exp(-0.5 * xf * xf), x


@numba.njit(cache=True, nogil=True)
def fill_normals_f32(s, out):
    """Fill the 1-D float32 array ``out`` with N(0, 1) variates from the state ``s``.

    Each 64-bit SFC64 word gives two 32-bit draws (low half, then high half);
    a draw is the layer index (8 bits), the sign (1 bit) and a 23-bit abscissa
    ``rabs`` scaled by the layer's width.  The state lives in registers in the
    fast path and is written back around the rare slow path.
    """
    ki, wi = _KI, _WI
    a, b, c, cnt = s[0], s[1], s[2], s[3]
    n = out.size
    i = 0
    one = numba.uint64(1)
    while i < n:
        word = a + b + cnt
        cnt += one
        a = b ^ (b >> numba.uint64(11))
        b = c + (c << numba.uint64(3))
        c = ((c << numba.uint64(24)) | (c >> numba.uint64(40))) + word
        for half in range(2):
            r = numba.int64(word & numba.uint64(0xFFFFFFFF))
            if half == 1:
                r = numba.int64(word >> numba.uint64(32))
            idx = r & 0xFF
            rabs = (r >> 9) & 0x7FFFFF
            # Sign by arithmetic, not a branch (a random branch mispredicts half the time).
            x = numba.float32((1 - 2 * ((r >> 8) & 1)) * rabs) * wi[idx]
            if rabs < ki[idx]:
                out[i] = x
                i += 1
            else:
                s[0], s[1], s[2], s[3] = a, b, c, cnt
                ok, v = _slow_path(s, idx, rabs, x)
                a, b, c, cnt = s[0], s[1], s[2], s[3]
                if ok:
                    out[i] = v
                    i += 1
            if i == n:
                break
    s[0], s[1], s[2], s[3] = a, b, c, cnt


def standard_normal_f32(state: NDArray[np.uint64], size: int) -> NDArray[np.float32]:
    """``size`` N(0, 1) float32 variates drawn from ``state`` (advanced in place)."""
    out = np.empty(int(size), np.float32)
    fill_normals_f32(state, out)
    return out
