"""READ chunk length from the measured loss of the link.

:class:`ChunkSizer` keeps the outcomes of recent READs and chooses the chunk
length that carries the most image bytes per byte on the wire under the loss
model ``P(answer survives) = (1 - q) exp(-lambda B)``: ``B`` the wire bytes of
the answer, ``q`` a per-packet and ``lambda`` a per-byte loss.  Used by
:mod:`startrack.hardware.serial.transfer`; ``docs/serial-protocol.md`` section 6.
"""

from __future__ import annotations

import math

import numpy as np

from startrack.errors import ConfigError
from startrack.hardware.serial.protocol import READ_OVERHEAD_BYTES

__all__ = ["MIN_CHUNK_BYTES", "ChunkSizer"]

# The smallest useful chunk: the retry budget is counted at this size.
MIN_CHUNK_BYTES = 16
# A failure of a chunk this large or larger refits the model at once.
_LARGE_CHUNK_BYTES = 1024
# The fit's grid: per-byte loss (0, then 6 values a decade) and per-packet loss.
_LAMBDAS = np.concatenate([[0.0], np.logspace(-9.0, 0.0, 55)])
_QS = np.array([0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.9])


class ChunkSizer:
    """READ chunk length from the measured loss (see the module docstring).

    Outcomes are kept per half-octave of chunk size with exponential
    forgetting (``half_life`` outcomes).  The loss model is fitted by maximum
    likelihood on a grid of ``(lambda, q)``, with one pseudo-success at the
    smallest chunk as prior (a link that carries nothing is discovered by the
    budget, not assumed), every 32 outcomes or after 4 failures in a row.  The
    chunk length maximising ``n exp(-lambda n) / (n + O)`` (``O`` the READ
    overhead) is ``n* = (sqrt(O^2 + 4 O / lambda) - O) / 2``; every 8th chunk
    probes twice that, so both parameters stay measured.

    Parameters
    ----------
    smallest, largest : int
        Chunk length limits, bytes.
    overhead_bytes : int
        Wire bytes per READ answer beyond its data (22).
    half_life : float
        Outcomes after which an old outcome weighs half.
    """

    def __init__(
        self,
        *,
        smallest: int = MIN_CHUNK_BYTES,
        largest: int,
        overhead_bytes: int = READ_OVERHEAD_BYTES,
        half_life: float = 128.0,
    ) -> None:
        if not 1 <= smallest <= largest:
            raise ConfigError(
                f"chunk limits must satisfy 1 <= smallest <= largest, got {smallest}, {largest}"
            )
        self.smallest = int(smallest)
        self.largest = int(largest)
        self.overhead = int(overhead_bytes)
        # Forgetting without touching every bin: new outcomes weigh more and
        # more (``_weight`` grows by 1/decay per outcome), rescaled now and then.
        self._growth = 2.0 ** (1.0 / half_life)
        self._weight = 1.0
        n_bins = self._bin(self.largest) + 1
        self._tries = [0.0] * n_bins
        self._fails = [0.0] * n_bins
        self._bytes = [0.0] * n_bins
        self._since_fit = 0
        self._fail_run = 0
        self._calls = 0
        self.loss_per_byte = 0.0
        self.loss_per_packet = 0.0
        self.best = self.largest

    def _bin(self, n: int) -> int:
        return max(0, round(2.0 * math.log2(max(n, self.smallest) / self.smallest)))

    def record(self, length: int, ok: bool) -> None:
        """One READ outcome: ``length`` data bytes, delivered or not."""
        b = min(self._bin(length), len(self._tries) - 1)
        w = self._weight = self._weight * self._growth
        self._tries[b] += w
        self._bytes[b] += w * (length + self.overhead)
        if ok:
            self._fail_run = 0
        else:
            self._fails[b] += w
            self._fail_run += 1
        self._since_fit += 1
        if w > 1e100:
            for arr in (self._tries, self._fails, self._bytes):
                arr[:] = [v / w for v in arr]
            self._weight = 1.0

    def _fit(self) -> None:
        tries = np.array(self._tries) / self._weight
        used = tries > 1e-6
        fails = np.array(self._fails)[used] / self._weight
        wire = np.array(self._bytes)[used] / self._weight / tries[used]
        # Prior: one success at the smallest chunk.
        tries = np.append(tries[used], 1.0)
        fails = np.append(fails, 0.0)
        wire = np.append(wire, self.smallest + self.overhead)
        ok = tries - fails
        lam_wire = _LAMBDAS[:, None] * wire[None, :]  # (n_lambda, n_bins)
        log_keep = np.log1p(-_QS)[None, :, None]
        log_p = log_keep - lam_wire[:, None, :]
        log_fail = np.log1p(-np.minimum(np.exp(log_p), 1.0 - 1e-15))
        loglik = (ok * log_p + fails * log_fail).sum(axis=2)
        i, j = np.unravel_index(int(np.argmax(loglik)), loglik.shape)
        self.loss_per_byte = float(_LAMBDAS[i])
        self.loss_per_packet = float(_QS[j])
        lam_hat = self.loss_per_byte
        if lam_hat <= 0.0:
            best = float(self.largest)
        else:
            o = float(self.overhead)
            best = (math.sqrt(o * o + 4.0 * o / lam_hat) - o) / 2.0
        self.best = int(min(self.largest, max(self.smallest, round(best))))
        self._since_fit = 0
        self._fail_run = 0

    def size(self) -> int:
        """The length of the next chunk, bytes."""
        # Refit every 32 outcomes, after 4 failures in a row, or after any
        # failure of a large chunk (each one wastes a kilobyte or more).
        if (
            self._since_fit >= 32
            or self._fail_run >= 4
            or (self._fail_run and self.best >= _LARGE_CHUNK_BYTES)
        ):
            self._fit()
        self._calls += 1
        if self._calls % 8 == 0 and self.best < self.largest:
            return min(self.largest, 2 * self.best)
        return self.best
