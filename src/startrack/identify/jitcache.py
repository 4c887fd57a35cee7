"""Keep numba's on-disk cache of the identification kernels consistent with their sources.

numba (``cache=True``) keys a cached function on its own source file only,
but the machine code of a kernel also holds every function it calls from
other modules: after a change to :mod:`startrack.identify.verify` alone, the
cached :func:`~startrack.identify.triangle.triangle_search` would still run
the old verification.  So the cache entries of these modules are stamped with
a hash of all their sources (and the numba version) and deleted when the
stamp differs; the next call then compiles afresh (see
:func:`startrack.identify.warmup`).
"""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path
from types import ModuleType

__all__ = ["invalidate_stale_cache"]

_STAMP_NAME = "startrack-identify-kernels.stamp"


def _sources_digest(modules: list[ModuleType]) -> str:
    import numba

    h = hashlib.blake2b(digest_size=16)
    h.update(numba.__version__.encode())
    for mod in sorted(modules, key=lambda m: m.__name__):
        h.update(mod.__name__.encode())
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()


def invalidate_stale_cache(modules: list[ModuleType], probe) -> bool:
    """Delete the cached kernels of ``modules`` if any of their sources changed.

    Parameters
    ----------
    modules : list of module
        Every module holding compiled kernels that call one another.
    probe : numba dispatcher
        One of their kernels (``cache=True``): its cache directory is theirs.

    Returns
    -------
    bool
        True when stale entries were removed.  Failures (a read-only or
        unusual cache location) are ignored: caching then works as numba's own.
    """
    with contextlib.suppress(Exception):
        cache_path = Path(probe._cache._cache_path)
        stamp = cache_path / _STAMP_NAME
        digest = _sources_digest(modules)
        if stamp.is_file() and stamp.read_text().strip() == digest:
            return False
        removed = False
        if cache_path.is_dir():
            stems = {m.__name__.rsplit(".", 1)[-1] for m in modules}
            for entry in cache_path.iterdir():
                if entry.suffix in (".nbi", ".nbc") and entry.name.split(".", 1)[0] in stems:
                    entry.unlink(missing_ok=True)
                    removed = True
        cache_path.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest + "\n")
        return removed
    return False
