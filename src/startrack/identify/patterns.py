"""Scale-free 4-star pattern database over a range of fields of view (tetra-style hash).

What it holds
-------------
Catalog stars to a magnitude limit (brightest first) and 4-star *patterns*: at
each of several field radii ``R`` (a geometric ladder spanning the field of
view range), the sky is covered by a Fibonacci lattice of cones of radius
``R`` spaced about ``R`` apart, and every 4-subset of the ``stars_per_field``
brightest stars of each cone is a pattern (duplicates merged).  This follows
the published design of Tetra (Brown & Stubis 2017) and tetra3/cedar-solve:
an image's brightest stars are, with high probability, among the brightest
few of some lattice cone the size of the image.

Key
---
A pattern's six separations sorted, divided by the largest ``L``: five ratios
in (0, 1] that do not depend on the plate scale.  They are quantised in bins
of ``bin_width`` and hashed (open addressing, linear probing) to the pattern
index.  A query probes every bin combination within its tolerance, compares
the precise ratios (recomputed from the star vectors), and the catalog's ``L``
divided by the image's gives the plate scale: the focal length is found from
the pattern itself, so an unknown field of view costs a few more hash probes,
not a wider search.  See :mod:`startrack.identify.pattern_search`.

The database is built once per field-of-view range and cached as ``.npz`` in
:func:`startrack.catalog.cache_dir` (``identify/`` subdirectory).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np
from numba import njit
from numpy.typing import NDArray

from startrack.catalog import Catalog
from startrack.errors import IdentificationError
from startrack.identify.database import field_mag_limit, sky_cell_deg
from startrack.identify.numerics import angle_between, sort_small
from startrack.identify.skygrid import build_sky_grid, cone_query
from startrack.identify.store import StoredDatabase, bright_stars, catalog_digest

__all__ = ["PatternDatabase", "bin_key", "pattern_edges", "pattern_hash", "pattern_mag_limit"]

_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
# Ladder of pattern-cone radii: consecutive radii differ by this factor.
_LEVEL_RATIO = 1.35
# Cone radius range per field of view: an image's inscribed circle (a 4:3
# frame: 0.375 FOV) up to its half diagonal (a square frame: 0.71 FOV).
_R_LO_PER_FOV = 0.33
_R_HI_PER_FOV = 0.6


def pattern_mag_limit(min_fov_deg: float, catalog: Catalog) -> float:
    """Magnitude limit giving ~35 catalog stars in a square field of ``min_fov_deg``, mag.

    Clipped to [5.0, 9.5] (Hipparcos is complete to about Hp 8-9).
    """
    return field_mag_limit(min_fov_deg, min_fov_deg, catalog, clip=(5.0, 9.5))


def _level_radii_rad(min_fov_deg: float, max_fov_deg: float) -> NDArray[np.float64]:
    lo = math.radians(min_fov_deg) * _R_LO_PER_FOV
    hi = math.radians(max_fov_deg) * _R_HI_PER_FOV
    n = max(1, math.ceil(math.log(hi / lo) / math.log(_LEVEL_RATIO)) + 1)
    return lo * np.exp(np.linspace(0.0, math.log(hi / lo), n))


@njit(cache=True, nogil=True)
def pattern_edges(vectors, s0, s1, s2, s3, out):
    """The six separations of a 4-star pattern (rad), sorted ascending, into ``out``."""
    idx = (s0, s1, s2, s3)
    t = 0
    for a in range(4):
        for b in range(a + 1, 4):
            ia = idx[a]
            ib = idx[b]
            out[t] = angle_between(
                vectors[ia, 0],
                vectors[ia, 1],
                vectors[ia, 2],
                vectors[ib, 0],
                vectors[ib, 1],
                vectors[ib, 2],
            )
            t += 1
    sort_small(out)


@njit(cache=True, nogil=True)
def _lattice_patterns(vectors, grid, radius_rad, n_fields, per_field):
    """4-subsets (sorted star indices) of the brightest stars of each lattice cone."""
    n_comb = per_field * (per_field - 1) * (per_field - 2) * (per_field - 3) // 24
    out = np.empty((n_fields * n_comb, 4), dtype=np.int32)
    buf = np.empty(vectors.shape[0], dtype=np.int64)
    cnt = 0
    for f in range(n_fields):
        z = 1.0 - (2.0 * f + 1.0) / n_fields
        rxy = math.sqrt(max(0.0, 1.0 - z * z))
        phi = f * _GOLDEN_ANGLE
        n = cone_query(grid, vectors, rxy * math.cos(phi), rxy * math.sin(phi), z, radius_rad, buf)
        if n < 4:
            continue
        # Star index order is brightness order: the per_field smallest indices.
        m = min(per_field, n)
        top = np.empty(m, dtype=np.int64)
        for t in range(m):
            best = t
            for u in range(t + 1, n):
                if buf[u] < buf[best]:
                    best = u
            buf[t], buf[best] = buf[best], buf[t]
            top[t] = buf[t]
        for a in range(m):
            for b in range(a + 1, m):
                for c in range(b + 1, m):
                    for d in range(c + 1, m):
                        out[cnt, 0] = top[a]
                        out[cnt, 1] = top[b]
                        out[cnt, 2] = top[c]
                        out[cnt, 3] = top[d]
                        cnt += 1
    return out[:cnt]


@njit(cache=True, nogil=True)
def pattern_hash(key: np.int64, bits: int) -> int:
    """Slot of a bin key in a table of ``2**bits`` slots (Fibonacci hashing)."""
    h = np.uint64(key) * np.uint64(11400714819323198485)
    return np.int64(h >> np.uint64(64 - bits))


@njit(cache=True, nogil=True)
def bin_key(ratios, bin_width) -> np.int64:
    """The hash key (five 8-bit bins) of five edge ratios."""
    key = np.int64(0)
    for t in range(5):
        b = min(255, int(ratios[t] / bin_width))
        key = key * np.int64(256) + np.int64(b)
    return key


@njit(cache=True, nogil=True)
def _keys_and_table(vectors, patterns, bin_width):
    n = patterns.shape[0]
    keys = np.empty(n, dtype=np.int64)
    edges = np.empty(6)
    ratios = np.empty(5)
    for p in range(n):
        pattern_edges(
            vectors, patterns[p, 0], patterns[p, 1], patterns[p, 2], patterns[p, 3], edges
        )
        for t in range(5):
            ratios[t] = edges[t] / edges[5]
        keys[p] = bin_key(ratios, bin_width)
    n_slots = 2
    bits = 1
    while n_slots < 2 * n + 2:
        n_slots *= 2
        bits += 1
    table = np.full(n_slots, -1, dtype=np.int32)
    mask = n_slots - 1
    for p in range(n):
        s = pattern_hash(keys[p], bits)
        while table[s] >= 0:
            s = (s + 1) & mask
        table[s] = p
    return keys, table


def _unique_rows(rows: NDArray[np.int32]) -> NDArray[np.int32]:
    """Distinct rows of sorted 4-star index tuples, in lexicographic order."""
    if rows.size and int(rows.max()) < 65536:
        # Four 16-bit indices pack into one 64-bit key: a 1-D unique is much faster.
        r = rows.astype(np.uint64)
        key = (r[:, 0] << 48) | (r[:, 1] << 32) | (r[:, 2] << 16) | r[:, 3]
        key = np.unique(key)
        mask = np.uint64(0xFFFF)
        out = np.column_stack([(key >> np.uint64(s)) & mask for s in (48, 32, 16, 0)])
        return out.astype(np.int32)
    return np.unique(rows, axis=0).astype(np.int32)


@dataclass(frozen=True, kw_only=True, eq=False)
class PatternDatabase(StoredDatabase):
    """Stars and scale-free 4-star patterns for a field-of-view range.

    Attributes
    ----------
    hip, vectors, mag, mag_limit, epoch_jyear, catalog_key, build_time_s
        The stars (brightest first) and provenance; see :class:`StoredDatabase`.
    patterns : ndarray of int32, shape (P, 4)
        Star indices of each pattern (ascending).
    keys : ndarray of int64, shape (P,)
        Bin key of each pattern (:func:`bin_key` of its five edge ratios).
    table : ndarray of int32
        Open-addressing hash table of pattern indices (-1: empty).
    bin_width : float
        Ratio bin width of the key.
    min_fov_deg, max_fov_deg : float
        Horizontal field-of-view range the patterns serve, deg.
    stars_per_field : int
        Brightest stars per lattice cone that form patterns.
    """

    KIND: ClassVar[str] = "patterns"
    FORMAT_VERSION: ClassVar[int] = 3
    ARRAYS: ClassVar[tuple[str, ...]] = (*StoredDatabase.ARRAYS, "patterns", "keys", "table")
    SCALARS: ClassVar[tuple[str, ...]] = (
        "bin_width",
        "min_fov_deg",
        "max_fov_deg",
        "stars_per_field",
        "mag_limit",
        "epoch_jyear",
    )
    INT_SCALARS: ClassVar[tuple[str, ...]] = ("stars_per_field",)

    patterns: NDArray[np.int32]
    keys: NDArray[np.int64]
    table: NDArray[np.int32]
    bin_width: float
    min_fov_deg: float
    max_fov_deg: float
    stars_per_field: int

    # ------------------------------------------------------------------ building
    @classmethod
    def build(
        cls,
        catalog: Catalog | None = None,
        *,
        min_fov_deg: float,
        max_fov_deg: float,
        mag_limit: float | None = None,
        stars_per_field: int = 8,
        bin_width: float = 0.01,
        epoch_jyear: float | None = None,
    ) -> PatternDatabase:
        """Build the patterns of a field-of-view range (see the module docstring).

        Parameters
        ----------
        catalog : Catalog, optional
            Source catalog; default Hipparcos-2 at ``epoch_jyear`` (J2026.0).
        min_fov_deg, max_fov_deg : float
            Horizontal field-of-view range, deg (0.5 to 90).
        mag_limit : float, optional
            Faintest star, mag; default :func:`pattern_mag_limit` of the smallest field.
        stars_per_field : int
            Brightest stars per lattice cone forming patterns (5 to 14).
        bin_width : float
            Ratio bin of the hash key (0.001 to 0.05).
        """
        t0 = time.perf_counter()
        if not (0.5 <= min_fov_deg <= max_fov_deg <= 90.0):
            raise IdentificationError(
                "field-of-view range must satisfy 0.5 <= min <= max <= 90 deg, got "
                f"[{min_fov_deg:g}, {max_fov_deg:g}]"
            )
        if not 5 <= stars_per_field <= 14:
            raise IdentificationError(
                f"stars_per_field must be within 5-14, got {stars_per_field}"
            )
        if not 0.001 <= bin_width <= 0.05:
            raise IdentificationError(f"bin_width must be within 0.001-0.05, got {bin_width}")
        cat = catalog if catalog is not None else Catalog.load(epoch_jyear=epoch_jyear)
        if mag_limit is None:
            mag_limit = pattern_mag_limit(min_fov_deg, cat)
        sub = bright_stars(cat, mag_limit, need=4)
        vec = np.ascontiguousarray(sub.vectors, dtype=np.float64)
        grid = build_sky_grid(vec, cell_deg=sky_cell_deg(len(sub)))
        chunks = []
        for radius in _level_radii_rad(min_fov_deg, max_fov_deg):
            n_fields = max(12, int(4.0 * math.pi / radius**2))
            chunks.append(_lattice_patterns(vec, grid, float(radius), n_fields, stars_per_field))
        patterns = _unique_rows(np.concatenate(chunks))
        keys, table = _keys_and_table(vec, patterns, float(bin_width))
        return cls(
            hip=sub.hip.copy(),
            vectors=vec,
            mag=sub.mag.copy(),
            patterns=patterns,
            keys=keys,
            table=table,
            bin_width=float(bin_width),
            min_fov_deg=float(min_fov_deg),
            max_fov_deg=float(max_fov_deg),
            stars_per_field=int(stars_per_field),
            mag_limit=float(mag_limit),
            epoch_jyear=float(cat.epoch_jyear),
            catalog_key=catalog_digest(cat),
            build_time_s=time.perf_counter() - t0,
        )

    @classmethod
    def for_fov_range(
        cls,
        min_fov_deg: float,
        max_fov_deg: float,
        *,
        catalog: Catalog | None = None,
        epoch_jyear: float | None = None,
        mag_limit: float | None = None,
        use_cache: bool = True,
    ) -> PatternDatabase:
        """The database of a field-of-view range, loaded from the cache or built and cached.

        The range is widened to whole 0.1-deg steps (down and up) so that
        close requests share one file.
        """
        lo = math.floor(min_fov_deg * 10.0 + 1e-9) / 10.0
        hi = math.ceil(max_fov_deg * 10.0 - 1e-9) / 10.0
        lo = max(lo, 0.5)
        cat = catalog if catalog is not None else Catalog.load(epoch_jyear=epoch_jyear)
        if mag_limit is None:
            mag_limit = pattern_mag_limit(lo, cat)
        name = f"{catalog_digest(cat)}-J{cat.epoch_jyear:.3f}-m{mag_limit:.2f}-f{lo:.1f}-{hi:.1f}"
        return cls.cached(
            name,
            lambda: cls.build(cat, min_fov_deg=lo, max_fov_deg=hi, mag_limit=mag_limit),
            use_cache=use_cache,
        )

    def _disk_arrays(self) -> dict[str, NDArray]:
        arrays = super()._disk_arrays()
        if self.n_stars < 65536:
            # 16-bit star indices on disk when they fit (32-bit in memory).
            arrays["patterns"] = self.patterns.astype(np.uint16)
        return arrays

    @classmethod
    def _memory_arrays(cls, arrays: dict[str, NDArray]) -> dict[str, NDArray]:
        arrays["patterns"] = np.ascontiguousarray(arrays["patterns"], dtype=np.int32)
        return arrays

    # ------------------------------------------------------------------ queries
    @property
    def n_patterns(self) -> int:
        return int(self.patterns.shape[0])

    @cached_property
    def kernel_arrays(self) -> tuple[tuple, tuple]:
        """``(patterns, catalog)`` tuples for the compiled kernels (built on first use).

        ``patterns = (vectors, patterns, keys, table, [bin_width])``;
        ``catalog = (vectors, mag, sky grid)`` (the verification star set).
        """
        vec = np.ascontiguousarray(self.vectors, dtype=np.float64)
        pat = (
            vec,
            np.ascontiguousarray(self.patterns, dtype=np.int32),
            np.ascontiguousarray(self.keys, dtype=np.int64),
            np.ascontiguousarray(self.table, dtype=np.int32),
            np.array([self.bin_width]),
        )
        cat = (
            vec,
            np.ascontiguousarray(self.mag, dtype=np.float64),
            build_sky_grid(vec, cell_deg=sky_cell_deg(self.n_stars)),
        )
        return pat, cat

    def summary(self) -> str:
        """One line: stars, patterns, size, range."""
        return (
            f"{self.n_stars} stars (Hp <= {self.mag_limit:g}), {self.n_patterns} patterns for "
            f"{self.min_fov_deg:g}-{self.max_fov_deg:g} deg fields, {self.size_bytes / 1e6:.1f} MB"
        )
