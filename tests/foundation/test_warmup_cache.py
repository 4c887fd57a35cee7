"""``clear_kernel_cache``: numba's cached kernels go, sources and byte code stay."""

from __future__ import annotations

import hashlib
import os

import numba.core.config

from startrack.warmup import clear_kernel_cache


def _tree(root):
    files = {
        "pkg/mod.py": "x = 1\n",
        "pkg/sub/deep.py": "y = 2\n",
        "pkg/__pycache__/mod.cpython-311.pyc": "",
        "pkg/__pycache__/mod.kernel-12.py311.nbi": "",
        "pkg/__pycache__/mod.kernel-12.py311.1.nbc": "",
        "pkg/sub/__pycache__/deep.k-3.py311.2.nbc": "",
    }
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root / "pkg"


def test_clear_kernel_cache_deletes_only_numba_files(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.core.config, "CACHE_DIR", "")
    pkg = _tree(tmp_path)
    assert clear_kernel_cache(root=pkg) == 3
    left = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    assert left == ["pkg/__pycache__/mod.cpython-311.pyc", "pkg/mod.py", "pkg/sub/deep.py"]
    assert clear_kernel_cache(root=pkg) == 0


def test_clear_kernel_cache_follows_numba_cache_dir(tmp_path, monkeypatch):
    pkg = _tree(tmp_path / "src")
    cache = tmp_path / "cache"
    # numba's documented layout below NUMBA_CACHE_DIR: one folder per module
    # directory, named by the directory and the SHA-1 of its absolute path.
    folder = os.path.abspath(pkg / "sub")
    mirrored = cache / f"sub_{hashlib.sha1(folder.encode()).hexdigest()}"
    mirrored.mkdir(parents=True)
    (mirrored / "deep.k-3.py311.nbi").write_text("")
    other = cache / "elsewhere_0123" / "other.k-1.py311.nbi"  # another package's: kept
    other.parent.mkdir(parents=True)
    other.write_text("")
    monkeypatch.setattr(numba.core.config, "CACHE_DIR", str(cache))
    assert clear_kernel_cache(root=pkg) == 4
    assert other.exists()
    assert not any(mirrored.iterdir())
