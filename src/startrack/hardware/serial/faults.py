"""Fault injection on the emulated camera's link: lost, altered and extra bytes.

:class:`FaultConfig` says what goes wrong; :class:`FaultInjector` applies it to
the byte streams of one emulator.  Byte losses are a Bernoulli process over
the stream (each byte lost with probability ``drop_rate``), drawn as geometric
gaps between losses, so a clean stretch costs nothing per byte; corruption and
garbage are drawn once per answer packet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.checks import check_finite
from startrack.errors import ConfigError

__all__ = ["FaultConfig", "FaultInjector"]


@dataclass(frozen=True, kw_only=True)
class FaultConfig:
    """Faults the emulator injects on its link.

    Attributes
    ----------
    drop_rate : float
        Probability that each byte the camera transmits is lost.
    rx_drop_rate : float
        Probability that each byte the camera receives is lost.
    corrupt_rate : float
        Probability that an answer packet (e.g. one READ chunk) has one byte
        altered.
    garbage_rate : float
        Probability that an answer is preceded by 1-32 random bytes.
    delay_ms : float
        Delay before every answer (the camera's processing time), ms.
    disconnect_after : int or None
        Serve this many CAPTUREs per connection, then hang up when asked for
        the next one (the pty closes; a reconnect finds a fresh line).
    """

    drop_rate: float = 0.0
    rx_drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    garbage_rate: float = 0.0
    delay_ms: float = 0.0
    disconnect_after: int | None = None

    def __post_init__(self) -> None:
        for name in ("drop_rate", "rx_drop_rate", "corrupt_rate", "garbage_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"{name} must be a probability in [0, 1], got {value}")
        check_finite("delay_ms", self.delay_ms, low=0.0)
        if self.disconnect_after is not None and self.disconnect_after < 0:
            raise ConfigError(f"disconnect_after must be >= 0, got {self.disconnect_after}")

    @property
    def any(self) -> bool:
        return bool(
            self.drop_rate
            or self.rx_drop_rate
            or self.corrupt_rate
            or self.garbage_rate
            or self.delay_ms
        )


class _Losses:
    """Bernoulli byte losses over a stream, as geometric gaps between lost bytes."""

    def __init__(self, rate: float, rng: np.random.Generator) -> None:
        self.rate = float(rate)
        self.rng = rng
        # Bytes up to and including the next lost one (>= 1).
        self._gap = int(rng.geometric(rate)) if rate > 0 else 0
        self.lost = 0

    def apply(self, data: bytes) -> bytes:
        if not self.rate or not data:
            return data
        n = len(data)
        if self._gap > n:
            self._gap -= n
            return data
        out = bytearray()
        pos = 0
        while self._gap <= n - pos:
            i = pos + self._gap - 1
            out += data[pos:i]
            pos = i + 1
            self.lost += 1
            self._gap = int(self.rng.geometric(self.rate))
        out += data[pos:]
        self._gap -= n - pos
        return bytes(out)


class FaultInjector:
    """Applies a :class:`FaultConfig` to one emulator's traffic.

    Parameters
    ----------
    faults : FaultConfig
    rng : Generator
        Shared with nothing else, so a seed reproduces the same faults.
    """

    def __init__(self, faults: FaultConfig, rng: np.random.Generator) -> None:
        self.faults = faults
        self.rng = rng
        self._tx = _Losses(faults.drop_rate, rng)
        self._rx = _Losses(faults.rx_drop_rate, rng)
        self.corrupted = 0
        self.garbage_bursts = 0

    @property
    def dropped_bytes(self) -> int:
        """Transmitted bytes lost so far."""
        return self._tx.lost

    @property
    def rx_dropped_bytes(self) -> int:
        """Received bytes lost so far."""
        return self._rx.lost

    def incoming(self, data: bytes) -> bytes:
        """What the camera's receiver gets of ``data``."""
        return self._rx.apply(data)

    def outgoing(self, packets: list[bytes]) -> bytes:
        """The bytes that leave the camera for these answer packets, in order."""
        f = self.faults
        rng = self.rng
        parts = []
        for packet in packets:
            out = packet
            if f.corrupt_rate and rng.random() < f.corrupt_rate:
                arr = bytearray(out)
                arr[int(rng.integers(len(arr)))] ^= int(rng.integers(1, 256))
                out = bytes(arr)
                self.corrupted += 1
            if f.garbage_rate and rng.random() < f.garbage_rate:
                self.garbage_bursts += 1
                parts.append(
                    rng.integers(0, 256, int(rng.integers(1, 33)), dtype=np.uint8).tobytes()
                )
            parts.append(out)
        return self._tx.apply(b"".join(parts))
