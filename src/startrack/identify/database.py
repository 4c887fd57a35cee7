"""Star-pair database with a Mortari k-vector for constant-time angle range search.

The database holds every pair of catalog stars (brighter than a magnitude
limit) whose angular separation lies within ``[min_separation, max_separation]``,
sorted by separation.  A k-vector (Mortari 1997; Mortari & Neta 2000) turns a
range query ``theta in [lo, hi]`` into two multiplications and two table
look-ups: with the straight line ``z(k) = m k + q`` through the first and last
sorted angles (slightly widened), ``K[k]`` counts the angles ``<= z(k)``, so
every angle in ``[lo, hi]`` has a sorted index in
``[K[floor((lo - q)/m)], K[ceil((hi - q)/m)])``; the few extra entries at the
two ends are trimmed by a comparison.

Databases are cached as ``.npz`` in :func:`startrack.catalog.cache_dir` under a
key made of a hash of the catalog arrays (so a different catalog version or
epoch gives a different file), the epoch, the magnitude limit and the
separation range.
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
from startrack.identify.skygrid import build_sky_grid
from startrack.identify.store import StoredDatabase, bright_stars, catalog_digest
from startrack.identify.tracking import _unpack_catalog, tracking_catalog

__all__ = [
    "STARS_PER_FIELD",
    "PairDatabase",
    "default_mag_limit",
    "default_max_separation_deg",
    "field_mag_limit",
    "field_of_view_deg",
    "kvector_range",
    "sky_cell_deg",
]

# Expected catalog stars per field for the default magnitude limit: enough
# that a triangle plus a dozen verification stars are in view almost always.
STARS_PER_FIELD = 35.0
# The separation range covers the field diagonal enlarged by the widest focal
# scale tolerance, so an uncalibrated camera's sides are still in range.
_SEPARATION_MARGIN = 1.12


def field_of_view_deg(camera) -> tuple[float, float, float]:
    """Horizontal, vertical and diagonal field of view of any camera model, deg.

    The model's own ``fov_deg``, ``fov_y_deg``, ``fov_diagonal_deg`` when it
    has them, else the angles between edge midpoints (corners) through its
    ``pixel_to_vector``.
    """
    if all(hasattr(camera, a) for a in ("fov_deg", "fov_y_deg", "fov_diagonal_deg")):
        return float(camera.fov_deg), float(camera.fov_y_deg), float(camera.fov_diagonal_deg)
    w, h = float(camera.width_px), float(camera.height_px)
    cx, cy = 0.5 * (w - 1.0), 0.5 * (h - 1.0)
    xs = np.array([-0.5, w - 0.5, cx, cx, -0.5, w - 0.5])
    ys = np.array([cy, cy, -0.5, h - 0.5, -0.5, h - 0.5])
    v = np.asarray(camera.pixel_to_vector(xs, ys), dtype=np.float64)
    ang = [math.degrees(math.acos(float(np.clip(v[i] @ v[i + 1], -1.0, 1.0)))) for i in (0, 2, 4)]
    return ang[0], ang[1], ang[2]


def default_max_separation_deg(camera) -> float:
    """Largest pair separation needed for ``camera`` (deg), rounded up to 0.5 deg.

    The field diagonal times 1.12, so that a focal length wrong by up to ~10 %
    still finds every in-field pair.  Rounding lets similar cameras share a
    cached database.
    """
    return math.ceil(field_of_view_deg(camera)[2] * _SEPARATION_MARGIN * 2.0) / 2.0


def default_mag_limit(camera, catalog: Catalog | None = None) -> float:
    """Magnitude limit (rounded to 0.1 mag) giving about 35 catalog stars per field.

    Parameters
    ----------
    camera : Camera
        Its field of view (solid angle of the detector) sets the star count.
    catalog : Catalog, optional
        The catalog to count in; default Hipparcos-2.

    Returns
    -------
    float
        Magnitude limit, mag, clipped to [4.0, 9.0].
    """
    cat = catalog if catalog is not None else Catalog.load()
    fov_x, fov_y, _ = field_of_view_deg(camera)
    return field_mag_limit(fov_x, fov_y, cat, clip=(4.0, 9.0))


def field_mag_limit(
    fov_x_deg: float, fov_y_deg: float, catalog: Catalog, *, clip: tuple[float, float]
) -> float:
    """Magnitude (rounded up to 0.1 mag) with about 35 catalog stars in a field, mag.

    The field is a rectangular pyramid of full angles ``fov_x_deg`` by
    ``fov_y_deg``; the result is clipped to ``clip``.
    """
    fx = math.radians(fov_x_deg)
    fy = math.radians(fov_y_deg)
    omega_sr = 4.0 * math.asin(math.sin(fx / 2) * math.sin(fy / 2))
    n_needed = STARS_PER_FIELD * 4.0 * math.pi / omega_sr
    mags = np.sort(catalog.mag[np.isfinite(catalog.mag)])
    k = min(math.ceil(n_needed), len(mags) - 1)
    return float(np.clip(math.ceil(mags[k] * 10.0) / 10.0, *clip))


@dataclass(frozen=True, kw_only=True, eq=False)
class PairDatabase(StoredDatabase):
    """Catalog stars and their pairs sorted by angular separation, with a k-vector.

    Attributes
    ----------
    hip, vectors, mag, mag_limit, epoch_jyear, catalog_key, build_time_s
        The stars (brightest first) and provenance; see :class:`StoredDatabase`.
    pair_star : ndarray of uint16 (int32 beyond 65535 stars), shape (P, 2)
        Star indices of each pair (``pair_star[:, 0] < pair_star[:, 1]``).
    pair_angle_rad : ndarray of float32, shape (P,)
        Pair separations, rad, ascending.
    kvector : ndarray of int32, shape (P + 1,)
        Mortari k-vector: ``kvector[k]`` = number of angles ``<= slope * k + intercept``.
    kvector_slope_rad, kvector_intercept_rad : float
        The k-vector line, rad.
    min_separation_rad, max_separation_rad : float
        Separation range of the pairs, rad.
    """

    KIND: ClassVar[str] = "pairs"
    FORMAT_VERSION: ClassVar[int] = 2
    ARRAYS: ClassVar[tuple[str, ...]] = (
        *StoredDatabase.ARRAYS,
        "pair_star",
        "pair_angle_rad",
        "kvector",
    )
    SCALARS: ClassVar[tuple[str, ...]] = (
        "kvector_slope_rad",
        "kvector_intercept_rad",
        "mag_limit",
        "min_separation_rad",
        "max_separation_rad",
        "epoch_jyear",
    )

    pair_star: NDArray[np.integer]
    pair_angle_rad: NDArray[np.float32]
    kvector: NDArray[np.int32]
    kvector_slope_rad: float
    kvector_intercept_rad: float
    min_separation_rad: float
    max_separation_rad: float

    # ------------------------------------------------------------------ building
    @classmethod
    def build(
        cls,
        catalog: Catalog | None = None,
        *,
        mag_limit: float,
        max_separation_deg: float,
        min_separation_deg: float = 0.0,
        epoch_jyear: float | None = None,
    ) -> PairDatabase:
        """Build the pair database from a catalog.

        Parameters
        ----------
        catalog : Catalog, optional
            Source catalog (its own epoch is used); default Hipparcos-2 at
            ``epoch_jyear``.
        mag_limit : float
            Keep stars with ``mag <= mag_limit``, mag.
        max_separation_deg, min_separation_deg : float
            Keep pairs whose separation is in this range, deg.
        epoch_jyear : float, optional
            Epoch used when ``catalog`` is None (default J2026.0).
        """
        t0 = time.perf_counter()
        if not 0.0 <= min_separation_deg < max_separation_deg <= 90.0:
            raise IdentificationError(
                "separation range must satisfy 0 <= min < max <= 90 deg, got "
                f"[{min_separation_deg:g}, {max_separation_deg:g}]"
            )
        if not math.isfinite(mag_limit):
            raise IdentificationError(f"mag_limit must be finite, got {mag_limit!r}")
        cat = catalog if catalog is not None else Catalog.load(epoch_jyear=epoch_jyear)
        key = catalog_digest(cat)
        sub = bright_stars(cat, mag_limit, need=3)
        from scipy.spatial import cKDTree

        vec = sub.vectors
        max_rad = math.radians(max_separation_deg)
        min_rad = math.radians(min_separation_deg)
        chord = 2.0 * math.sin(max_rad / 2.0)
        pairs = cKDTree(vec).query_pairs(chord, output_type="ndarray").astype(np.int32)
        pairs.sort(axis=1)
        dots = np.einsum("ij,ij->i", vec[pairs[:, 0]], vec[pairs[:, 1]])
        # arctan2 of |cross| and dot is accurate at small angles, unlike arccos.
        cross = np.linalg.norm(np.cross(vec[pairs[:, 0]], vec[pairs[:, 1]]), axis=1)
        angle = np.arctan2(cross, dots)
        keep = (angle >= min_rad) & (angle <= max_rad)
        pairs, angle = pairs[keep], angle[keep]
        order = np.argsort(angle, kind="stable")
        pairs, angle = pairs[order], angle[order]
        kvec, slope, intercept = _build_kvector(angle)
        # Compact storage: 16-bit star indices when they fit, 32-bit angles
        # (3e-8 relative, ~1 mas at 10 deg) and k-vector.
        index_dtype = np.uint16 if len(sub) < 65536 else np.int32
        pairs = np.ascontiguousarray(pairs, dtype=index_dtype)
        angle = angle.astype(np.float32)
        kvec = kvec.astype(np.int32)
        return cls(
            hip=sub.hip.copy(),
            vectors=vec.copy(),
            mag=sub.mag.copy(),
            pair_star=pairs,
            pair_angle_rad=angle,
            kvector=kvec,
            kvector_slope_rad=slope,
            kvector_intercept_rad=intercept,
            mag_limit=float(mag_limit),
            min_separation_rad=min_rad,
            max_separation_rad=max_rad,
            epoch_jyear=float(cat.epoch_jyear),
            catalog_key=key,
            build_time_s=time.perf_counter() - t0,
        )

    @classmethod
    def for_camera(
        cls,
        camera,
        *,
        mag_limit: float | None = None,
        catalog: Catalog | None = None,
        epoch_jyear: float | None = None,
        max_separation_deg: float | None = None,
        use_cache: bool = True,
    ) -> PairDatabase:
        """The database suited to ``camera`` (loaded from the cache or built and cached).

        Parameters
        ----------
        camera : Camera
            Sets the default separation range (:func:`default_max_separation_deg`)
            and magnitude limit (:func:`default_mag_limit`).
        mag_limit : float, optional
            Faintest magnitude, mag.
        catalog : Catalog, optional
            Source catalog; default Hipparcos-2 at ``epoch_jyear`` (J2026.0).
        max_separation_deg : float, optional
            Largest pair separation, deg.
        use_cache : bool
            Read and write the on-disk cache.
        """
        cat = catalog if catalog is not None else Catalog.load(epoch_jyear=epoch_jyear)
        if mag_limit is None:
            mag_limit = default_mag_limit(camera, cat)
        if max_separation_deg is None:
            max_separation_deg = default_max_separation_deg(camera)
        name = (
            f"{catalog_digest(cat)}-J{cat.epoch_jyear:.3f}-m{mag_limit:.2f}"
            f"-s0.000-{max_separation_deg:.3f}"
        )
        return cls.cached(
            name,
            lambda: cls.build(cat, mag_limit=mag_limit, max_separation_deg=max_separation_deg),
            use_cache=use_cache,
        )

    # ------------------------------------------------------------------ queries
    @property
    def n_pairs(self) -> int:
        return int(self.pair_angle_rad.shape[0])

    @cached_property
    def sky_grid(self) -> tuple:
        """Sky grid of the star vectors for compiled cone queries (built on first use)."""
        return build_sky_grid(self.vectors, cell_deg=sky_cell_deg(self.n_stars))

    @cached_property
    def kernel_arrays(self) -> tuple[tuple, tuple]:
        """``(pairs, catalog)`` tuples for the compiled kernels (built on first use).

        ``pairs = (pair_star int32 (P, 2), pair_angle_rad float32, kvector int64,
        [slope, intercept, max_separation_rad])``; ``catalog = (vectors, mag, sky grid)``.
        """
        pairs = (
            np.ascontiguousarray(self.pair_star, dtype=np.int32),
            np.ascontiguousarray(self.pair_angle_rad, dtype=np.float32),
            np.ascontiguousarray(self.kvector, dtype=np.int64),
            np.array(
                [self.kvector_slope_rad, self.kvector_intercept_rad, self.max_separation_rad]
            ),
        )
        cat = (
            np.ascontiguousarray(self.vectors, dtype=np.float64),
            np.ascontiguousarray(self.mag, dtype=np.float64),
            self.sky_grid,
        )
        return pairs, cat

    @cached_property
    def tracking_catalog(self) -> tuple[np.ndarray, np.ndarray]:
        """The tracking kernel's database arrays (built on first use).

        :func:`startrack.identify.tracking.tracking_catalog` of
        :attr:`kernel_arrays`' catalog and the HIP numbers.
        """
        return tracking_catalog(self.kernel_arrays[1], self.hip)

    @cached_property
    def tracking_stars(self) -> tuple[tuple, np.ndarray]:
        """``(kernel catalog, hip)`` of :attr:`tracking_catalog`: its stars' order, as views."""
        return _unpack_catalog(*self.tracking_catalog)

    def range_indices(self, lo_rad: float, hi_rad: float) -> tuple[int, int]:
        """Sorted-pair index range ``[start, stop)`` of separations within ``[lo, hi]`` rad.

        Constant time: the k-vector gives a slightly wider range, whose ends
        are trimmed by comparing at most a few angles.
        """
        start, stop = kvector_range(
            self.kvector,
            self.pair_angle_rad,
            self.kvector_slope_rad,
            self.kvector_intercept_rad,
            float(lo_rad),
            float(hi_rad),
        )
        return int(start), int(stop)

    def pairs_in_range(self, lo_rad: float, hi_rad: float) -> NDArray[np.integer]:
        """Star-index pairs (K, 2) whose separation is within ``[lo, hi]`` rad."""
        start, stop = self.range_indices(lo_rad, hi_rad)
        return self.pair_star[start:stop]

    def summary(self) -> str:
        """One line: stars, pairs, size, limits."""
        return (
            f"{self.n_stars} stars (Hp <= {self.mag_limit:g}), {self.n_pairs} pairs "
            f"{math.degrees(self.min_separation_rad):g}-"
            f"{math.degrees(self.max_separation_rad):g} deg, "
            f"{self.size_bytes / 1e6:.1f} MB"
        )


def _build_kvector(angle: NDArray[np.float64]) -> tuple[NDArray[np.int64], float, float]:
    """Mortari's k-vector of the sorted array ``angle``: (K, slope, intercept)."""
    n = angle.shape[0]
    eps = 2.2e-16 * max(abs(float(angle[-1])), 1.0) * 10 if n else 1e-15
    lo = float(angle[0]) - eps if n else 0.0
    hi = float(angle[-1]) + eps if n else 1.0
    steps = max(n - 1, 1)
    slope = (hi - lo) / steps
    intercept = lo
    z = slope * np.arange(n + 1) + intercept
    kvec = np.searchsorted(angle, z, side="right").astype(np.int64)
    return kvec, slope, intercept


def sky_cell_deg(n_stars: int) -> float:
    """Sky-grid cell size for ``n_stars`` over the sphere: a few stars per cell, deg."""
    return float(np.clip(math.sqrt(4.0 * 41253.0 / max(n_stars, 1)), 0.5, 6.0))


@njit(cache=True, nogil=True)
def kvector_range(kvec, angle, slope, intercept, lo_rad, hi_rad):
    """Index range ``[start, stop)`` of the sorted ``angle`` within ``[lo, hi]`` (k-vector)."""
    n = angle.shape[0]
    jb = math.floor((lo_rad - intercept) / slope)
    jt = math.ceil((hi_rad - intercept) / slope)
    # Empty ranges beyond either end, placed where a binary search puts them.
    if jt < 0:
        return 0, 0
    if jb > n:
        return n, n
    jb = min(max(jb, 0), n)
    jt = min(max(jt, 0), n)
    start = int(kvec[jb])
    stop = int(kvec[jt])
    while start < stop and angle[start] < lo_rad:
        start += 1
    while stop > start and angle[stop - 1] > hi_rad:
        stop -= 1
    return start, stop
