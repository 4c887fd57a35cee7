"""Pair database: completeness, angles, k-vector range search, cache."""

from __future__ import annotations

import numpy as np
import pytest
from astropy.coordinates import SkyCoord
from scipy.spatial.distance import pdist

from startrack.identify import PairDatabase, default_mag_limit, default_max_separation_deg


@pytest.fixture(scope="module")
def small_db(catalog) -> PairDatabase:
    return PairDatabase.build(catalog, mag_limit=3.5, max_separation_deg=20.0)


def test_pairs_complete_against_brute_force(small_db, catalog):
    sub = catalog[catalog.mag <= 3.5]
    # Brute force over all star pairs: angle from the chord length.
    chord = pdist(sub.vectors)
    angle = 2.0 * np.arcsin(chord / 2.0)
    assert small_db.n_pairs == int(np.count_nonzero(angle <= np.radians(20.0)))
    assert small_db.n_stars == len(sub)


def test_pair_angles_match_astropy(small_db):
    rng = np.random.default_rng(3)
    pick = rng.choice(small_db.n_pairs, 200, replace=False)
    a, b = small_db.pair_star[pick, 0], small_db.pair_star[pick, 1]
    va, vb = small_db.vectors[a], small_db.vectors[b]
    ca = SkyCoord(x=va[:, 0], y=va[:, 1], z=va[:, 2], representation_type="cartesian")
    cb = SkyCoord(x=vb[:, 0], y=vb[:, 1], z=vb[:, 2], representation_type="cartesian")
    sep = ca.separation(cb).rad
    # float32 storage: 3e-8 relative.
    np.testing.assert_allclose(small_db.pair_angle_rad[pick], sep, rtol=1e-7, atol=1e-9)
    assert np.all(np.diff(small_db.pair_angle_rad) >= 0)


def test_kvector_range_equals_binary_search(small_db):
    rng = np.random.default_rng(4)
    angles = small_db.pair_angle_rad
    for _ in range(300):
        lo = rng.uniform(-0.01, 0.36)
        hi = lo + rng.exponential(0.002)
        start, stop = small_db.range_indices(lo, hi)
        ref_start = np.searchsorted(angles, lo, side="left")
        ref_stop = np.searchsorted(angles, hi, side="right")
        assert (start, stop) == (ref_start, ref_stop)
    assert small_db.range_indices(1.0, 2.0) == (small_db.n_pairs, small_db.n_pairs)
    assert small_db.range_indices(-2.0, -1.0) == (0, 0)


def test_save_load_roundtrip(small_db, tmp_path):
    path = tmp_path / "db.npz"
    small_db.save(path)
    loaded = PairDatabase.load(path)
    np.testing.assert_array_equal(loaded.pair_star, small_db.pair_star)
    np.testing.assert_array_equal(loaded.pair_angle_rad, small_db.pair_angle_rad)
    np.testing.assert_array_equal(loaded.hip, small_db.hip)
    assert loaded.catalog_key == small_db.catalog_key
    assert loaded.range_indices(0.1, 0.11) == small_db.range_indices(0.1, 0.11)


def test_seed_database_cached_once(seed_camera, catalog, tmp_path, monkeypatch):
    """The seed database: its magnitude limit and span, written to the cache once."""
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    mag = default_mag_limit(seed_camera, catalog)
    db = PairDatabase.for_camera(seed_camera, catalog=catalog)
    again = PairDatabase.for_camera(seed_camera, catalog=catalog)
    assert db.mag_limit == mag
    assert 5.3 <= mag <= 6.0  # ~35 stars in a 20 deg field
    assert db.max_separation_rad == pytest.approx(
        np.radians(default_max_separation_deg(seed_camera))
    )
    assert np.degrees(db.max_separation_rad) >= seed_camera.fov_diagonal_deg
    assert again.n_pairs == db.n_pairs
    assert len(list(tmp_path.rglob("pairs-*.npz"))) == 1
