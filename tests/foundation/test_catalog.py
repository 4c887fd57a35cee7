"""Catalog: size, cache, cone search, proper motion against astropy."""

from __future__ import annotations

import astropy.units as u
import numpy as np
import pytest
from astropy.coordinates import Distance, SkyCoord
from astropy.time import Time

from startrack.catalog import CATALOG_EPOCH_JYEAR, Catalog, radec_to_vectors
from startrack.errors import CatalogError


@pytest.fixture(scope="module")
def raw_catalog():
    return Catalog.load(epoch_jyear=CATALOG_EPOCH_JYEAR)


def test_hipparcos2_size_and_columns(raw_catalog):
    cat = raw_catalog
    assert len(cat) == 117_955
    assert cat.vectors.shape == (117_955, 3)
    np.testing.assert_allclose(np.linalg.norm(cat.vectors, axis=1), 1.0, atol=1e-15)
    # Known stars (I/311): HIP 32349 Sirius, Hp about -1.09; HIP 1 at RA 0.0009 deg.
    sirius = cat.index_of([32349])[0]
    assert cat.mag[sirius] == pytest.approx(-1.0876, abs=1e-4)
    assert np.degrees(cat.ra_rad[sirius]) == pytest.approx(101.2885, abs=1e-3)
    assert np.degrees(cat.dec_rad[sirius]) == pytest.approx(-16.7131, abs=1e-3)
    assert cat.index_of([999_999])[0] == -1


def test_cached_load_is_identical(tmp_path, monkeypatch, raw_catalog):
    # Load speed is measured in benchmarks/catalog.py, not here.
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    first = Catalog.load(epoch_jyear=CATALOG_EPOCH_JYEAR)  # parses and writes the cache
    assert list(tmp_path.glob("hip2-*.npz"))
    again = Catalog.load(epoch_jyear=CATALOG_EPOCH_JYEAR)
    np.testing.assert_array_equal(again.ra_rad, first.ra_rad)
    np.testing.assert_array_equal(again.hip, raw_catalog.hip)


def test_corrupt_cache_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    Catalog.load(epoch_jyear=CATALOG_EPOCH_JYEAR)
    (cache_file,) = tmp_path.glob("hip2-*.npz")
    cache_file.write_bytes(b"garbage")
    assert len(Catalog.load(epoch_jyear=CATALOG_EPOCH_JYEAR)) == 117_955


def test_mag_limit(raw_catalog):
    bright = Catalog.load(mag_limit=5.0, epoch_jyear=CATALOG_EPOCH_JYEAR)
    assert len(bright) == int(np.sum(raw_catalog.mag <= 5.0))
    assert bright.mag.max() <= 5.0


def test_cone_search_equals_brute_force(catalog):
    rng = np.random.default_rng(7)
    for _ in range(25):
        centre = rng.normal(size=3)
        centre /= np.linalg.norm(centre)
        radius = rng.uniform(0.1, 15.0)
        got = catalog.cone_indices(centre, np.radians(radius))
        ang = np.degrees(np.arccos(np.clip(catalog.vectors @ centre, -1, 1)))
        expected = np.flatnonzero(ang <= radius)
        assert set(got.tolist()) == set(expected.tolist())
        assert np.all(np.diff(catalog.mag[got]) >= 0)  # brightest first


def test_cone_by_radec_validates():
    cat = Catalog.load(mag_limit=4.0)
    orion = cat.cone(ra_deg=83.8, dec_deg=-1.2, radius_deg=2.0)
    assert {26311, 26727, 25930} <= set(orion.hip.tolist())  # the belt
    with pytest.raises(CatalogError, match=r"dec_deg must be within \[-90, 90\]"):
        cat.cone(ra_deg=0, dec_deg=91, radius_deg=1)
    with pytest.raises(CatalogError, match="radius"):
        cat.cone(ra_deg=0, dec_deg=0, radius_deg=-1)


def test_proper_motion_matches_astropy(raw_catalog):
    rng = np.random.default_rng(11)
    sample = raw_catalog[rng.choice(len(raw_catalog), 100, replace=False)]
    # Include the fastest stars too (Barnard's star HIP 87937, Kapteyn's HIP 24186).
    sample_hip = np.concatenate([sample.hip, [87937, 24186]])
    sample = raw_catalog[raw_catalog.index_of(sample_hip)]
    t0, t1 = CATALOG_EPOCH_JYEAR, CATALOG_EPOCH_JYEAR + 35.0
    parallax = np.clip(sample.parallax_mas, 0.1, None)  # astropy needs a distance
    coords = SkyCoord(
        ra=sample.ra_rad * u.rad,
        dec=sample.dec_rad * u.rad,
        pm_ra_cosdec=sample.pm_ra_mas_per_yr * u.mas / u.yr,
        pm_dec=sample.pm_dec_mas_per_yr * u.mas / u.yr,
        distance=Distance(parallax=parallax * u.mas),
        radial_velocity=0 * u.km / u.s,
        obstime=Time(t0, format="jyear"),
    )
    moved = coords.apply_space_motion(new_obstime=Time(t1, format="jyear"))
    ours = sample.at_epoch(t1)
    assert ours.epoch_jyear == t1
    sep = SkyCoord(ra=ours.ra_rad * u.rad, dec=ours.dec_rad * u.rad).separation(
        SkyCoord(ra=moved.ra, dec=moved.dec)
    )
    assert np.max(sep.to_value(u.mas)) <= 1.0
    # And the motion itself is real: Barnard's star moves about 10.4 arcsec/yr.
    barnard = np.flatnonzero(sample.hip == 87937)[0]
    moved_arcsec = np.degrees(np.arccos(sample.vectors[barnard] @ ours.vectors[barnard])) * 3600
    assert moved_arcsec == pytest.approx(10.39 * 35, rel=0.01)


def test_epoch_accepts_astropy_time(raw_catalog):
    a = raw_catalog[np.arange(50)].at_epoch(Time("J2026.0"))
    b = raw_catalog[np.arange(50)].at_epoch(2026.0)
    np.testing.assert_allclose(a.vectors, b.vectors, atol=1e-15)
    with pytest.raises(CatalogError, match="Julian year"):
        raw_catalog.at_epoch("tomorrow")


def test_from_arrays_and_csv_reader(tmp_path):
    cat = Catalog.from_arrays(
        hip=[1, 2, 3],
        ra_rad=np.radians([10, 20, 30]),
        dec_rad=np.radians([0, 45, -45]),
        mag=[1.0, 2.0, 3.0],
    )
    np.testing.assert_allclose(cat.vectors[1], radec_to_vectors(np.radians(20), np.radians(45)))
    path = tmp_path / "stars.csv"
    path.write_text("id,ra_deg,dec_deg,mag\n7,10.0,5.0,2.5\n8,11.0,-5.0,3.5\n")
    user = Catalog.read(path)
    assert user.hip.tolist() == [7, 8]
    assert np.degrees(user.dec_rad[1]) == pytest.approx(-5.0)
    bad = tmp_path / "bad.csv"
    bad.write_text("name,ra\nx,1\n")
    with pytest.raises(CatalogError, match="needs columns"):
        Catalog.read(bad)
