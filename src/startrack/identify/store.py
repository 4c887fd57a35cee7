"""What the identification databases share: their star set, ``.npz`` files and the cache.

:class:`StoredDatabase` is the base of :class:`~startrack.identify.PairDatabase`
and :class:`~startrack.identify.PatternDatabase`: the catalog stars (brightest
first), the file format (arrays plus a vector of scalars, a format version and
the catalog hash), atomic writes, and "load from the cache or build and cache".
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from startrack.catalog import Catalog, cache_dir
from startrack.errors import IdentificationError
from startrack.fileio import atomic_path

__all__ = ["StoredDatabase", "bright_stars", "catalog_digest"]


def catalog_digest(catalog: Catalog) -> str:
    """Hash of a catalog's arrays (HIP, position, magnitude): a cache key part."""
    h = hashlib.blake2b(digest_size=8)
    for arr in (catalog.hip, catalog.ra_rad, catalog.dec_rad, catalog.mag):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def bright_stars(catalog: Catalog, mag_limit: float, *, need: int) -> Catalog:
    """Stars with ``mag <= mag_limit``, brightest first (stable); at least ``need`` of them."""
    sub = catalog.brighter_than(mag_limit)
    sub = sub[np.argsort(sub.mag, kind="stable")]
    if len(sub) < need:
        raise IdentificationError(
            f"only {len(sub)} catalog stars are brighter than {mag_limit:g} mag; need >= {need}"
        )
    return sub


@dataclass(frozen=True, kw_only=True, eq=False)
class StoredDatabase:
    """Catalog stars of a database and its storage (base class).

    Attributes
    ----------
    hip : ndarray of int64, shape (S,)
        HIP numbers of the database stars (brightest first).
    vectors : ndarray, shape (S, 3)
        ICRS unit vectors at :attr:`epoch_jyear` (any direction array: the
        space-environment stage may pass apparent directions).
    mag : ndarray, shape (S,)
        Catalog magnitudes, mag.
    mag_limit : float
        Faintest magnitude included, mag.
    epoch_jyear : float
        Epoch of the star positions (Julian year).
    catalog_key : str
        Hash of the catalog arrays the database was built from.
    build_time_s : float
        Wall time of the build (0 when loaded), s.
    """

    #: Kind (file-name prefix), format version, array and scalar fields of a subclass.
    KIND: ClassVar[str] = ""
    FORMAT_VERSION: ClassVar[int] = 0
    ARRAYS: ClassVar[tuple[str, ...]] = ("hip", "vectors", "mag")
    SCALARS: ClassVar[tuple[str, ...]] = ("mag_limit", "epoch_jyear")
    INT_SCALARS: ClassVar[tuple[str, ...]] = ()

    hip: NDArray[np.int64]
    vectors: NDArray[np.float64]
    mag: NDArray[np.float64]
    mag_limit: float
    epoch_jyear: float
    catalog_key: str
    build_time_s: float = 0.0

    @property
    def n_stars(self) -> int:
        return int(self.hip.shape[0])

    @property
    def size_bytes(self) -> int:
        """Memory held by the arrays, bytes."""
        return int(sum(getattr(self, name).nbytes for name in self.ARRAYS))

    def _disk_arrays(self) -> dict[str, NDArray]:
        """Arrays as written (subclasses may store them more compactly)."""
        return {name: getattr(self, name) for name in self.ARRAYS}

    @classmethod
    def _memory_arrays(cls, arrays: dict[str, NDArray]) -> dict[str, NDArray]:
        """Arrays as read back (the inverse of :meth:`_disk_arrays`)."""
        return arrays

    def save(self, path: str | Path) -> None:
        """Write the database as ``.npz`` atomically (tmp file + ``os.replace``)."""
        scalars = np.array([float(getattr(self, name)) for name in self.SCALARS])
        with atomic_path(path, mkdir=True) as tmp, open(tmp, "wb") as fh:
            np.savez(
                fh,
                format_version=np.int64(self.FORMAT_VERSION),
                scalars=scalars,
                catalog_key=np.array(self.catalog_key),
                **self._disk_arrays(),
            )

    @classmethod
    def load(cls, path: str | Path) -> Any:
        """Read a database written by :meth:`save`."""
        with np.load(Path(path)) as data:
            version = int(data["format_version"])
            if version != cls.FORMAT_VERSION:
                raise ValueError(f"{path}: {cls.KIND} database format {version}")
            arrays = cls._memory_arrays({name: data[name] for name in cls.ARRAYS})
            scalars = {
                name: int(v) if name in cls.INT_SCALARS else float(v)
                for name, v in zip(cls.SCALARS, data["scalars"], strict=True)
            }
            return cls(catalog_key=str(data["catalog_key"]), **arrays, **scalars)

    @classmethod
    def cached(cls, name: str, build: Callable[[], Any], *, use_cache: bool) -> Any:
        """``cache_dir()/identify/<KIND>-<name>-v<version>.npz``, or ``build()`` and save it there.

        A corrupt file is rebuilt; a read-only cache does not stop identification.
        """
        path = cache_dir() / "identify" / f"{cls.KIND}-{name}-v{cls.FORMAT_VERSION}.npz"
        if use_cache and path.is_file():
            with contextlib.suppress(OSError, ValueError, KeyError):
                return cls.load(path)
        db = build()
        if use_cache:
            with contextlib.suppress(OSError):
                db.save(path)
        return db
