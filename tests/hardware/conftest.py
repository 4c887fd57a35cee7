"""Fixtures of the hardware tests: small random frames and a pty emulator factory."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from startrack.hardware import ArraySource
from startrack.hardware.serial import PtyEmulator


@pytest.fixture
def make_images():
    def make(bits: int, *, n: int = 3, shape=(48, 64), seed: int = 0):
        rng = np.random.default_rng(seed)
        dtype = np.uint8 if bits == 8 else np.uint16
        return [rng.integers(0, 1 << bits, shape).astype(dtype) for _ in range(n)]

    return make


@pytest.fixture
def emulator():
    """``emulator(images, **kw)`` starts a PtyEmulator that is stopped after the test."""
    stack = contextlib.ExitStack()

    def start(images, **kw):
        emu = PtyEmulator(ArraySource(images), **kw)
        emu.emulator.keep_served = True
        stack.enter_context(emu)
        return emu

    with stack:
        yield start
