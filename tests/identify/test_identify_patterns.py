"""Scale-free pattern database, the plate-scale search and blind identification."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from startrack.attitude import random_attitudes
from startrack.camera import Camera, PolynomialCamera
from startrack.errors import IdentificationError
from startrack.identify import IdentifyConfig, PatternDatabase, identify, identify_blind
from startrack.identify.simulate import FieldConfig, simulate_field

CLEAN = FieldConfig(mag_limit=6.0, sigma_px=0.1)


@pytest.fixture(scope="module")
def seed_patterns(seed_camera, catalog) -> PatternDatabase:
    """Patterns for 14-26 deg fields (the seed sensor's 20.1 deg +- 25 %)."""
    return PatternDatabase.for_fov_range(14.0, 26.0, catalog=catalog)


def _ratios(vectors: np.ndarray) -> np.ndarray:
    ang = sorted(
        math.acos(float(np.clip(vectors[a] @ vectors[b], -1, 1)))
        for a, b in itertools.combinations(range(4), 2)
    )
    return np.array(ang[:5]) / ang[5]


def test_pattern_keys_and_hash_against_numpy(seed_patterns):
    """Each stored key is the binned edge ratios (recomputed here) and the hash finds it."""
    from startrack.identify.patterns import pattern_hash

    db = seed_patterns
    rng = np.random.default_rng(1)
    bits = round(math.log2(db.table.size))
    for pid in rng.choice(db.n_patterns, 300, replace=False):
        r = _ratios(db.vectors[db.patterns[pid]])
        bins = np.minimum(255, (r / db.bin_width).astype(int))
        key = int(sum(int(b) << (8 * (4 - t)) for t, b in enumerate(bins)))
        assert int(db.keys[pid]) == key
        slot = pattern_hash(np.int64(key), bits)
        seen = []
        while db.table[slot] >= 0:
            seen.append(int(db.table[slot]))
            slot = (slot + 1) % db.table.size
        assert pid in seen


def test_patterns_are_the_brightest_of_a_field(seed_patterns):
    """Every pattern fits in the largest field and uses stars among the database's."""
    db = seed_patterns
    assert np.all(np.diff(db.mag) >= 0)  # brightest first
    rng = np.random.default_rng(2)
    largest_rad = 2.0 * math.radians(db.max_fov_deg) * 0.6
    for pid in rng.choice(db.n_patterns, 200, replace=False):
        v = db.vectors[db.patterns[pid]]
        assert np.all(np.diff(db.patterns[pid]) > 0)
        assert math.acos(float(np.min(np.clip(v @ v.T, -1, 1)))) <= largest_rad + 1e-9


def test_pattern_database_save_load(seed_patterns, tmp_path):
    path = tmp_path / "p.npz"
    seed_patterns.save(path)
    back = PatternDatabase.load(path)
    np.testing.assert_array_equal(back.patterns, seed_patterns.patterns)
    np.testing.assert_array_equal(back.table, seed_patterns.table)
    assert back.bin_width == seed_patterns.bin_width
    assert back.min_fov_deg == seed_patterns.min_fov_deg


def test_focal_length_20_percent_off_is_found(catalog, seed_camera, seed_db, seed_patterns):
    """A focal length up to 20 % off: the pattern stage finds it (one of 24 may fail)."""
    rots = random_attitudes(24, rng=40)
    cfg = IdentifyConfig(fallback_focal_uncertainty=0.25)
    ok = 0
    for i, rel in enumerate(np.linspace(-0.2, 0.2, 24)):
        guess = seed_camera.replace(f_mm=seed_camera.f_mm * (1 + rel))
        field = simulate_field(catalog, seed_camera, rots[i], config=CLEAN, rng=i)
        r = identify(field.to_table(), guess, database=seed_db, patterns=seed_patterns, config=cfg)
        if r.identified:
            assert np.all(field.hip[r.centroid_index] == r.hip)
            # ~30 stars at 0.1 px fix the scale to ~1e-4.
            assert guess.f_mm * r.focal_scale == pytest.approx(seed_camera.f_mm, rel=1e-3)
            ok += 1
    assert ok >= 23


def test_blind_identification_recovers_the_field_of_view(catalog, seed_camera, seed_patterns):
    """Blind over 14-26 deg: the fitted FOV is the true 20.1 deg to the scale's precision."""
    rots = random_attitudes(20, rng=41)
    fov_true = seed_camera.fov_deg
    ok = 0
    for i in range(20):
        field = simulate_field(catalog, seed_camera, rots[i], config=CLEAN, rng=100 + i)
        r = identify_blind(
            field.to_table(), width_px=1024, height_px=1024, fov_range_deg=(14, 26),
            patterns=seed_patterns,
        )  # fmt: skip
        if r.identified:
            assert np.all(field.hip[r.centroid_index] == r.hip)
            # The seed sensor's principal point is 5 px off centre: the pinhole fitted
            # about the centre differs from the truth by << 1e-3.
            assert r.fov_deg == pytest.approx(fov_true, rel=1e-3)
            ok += 1
    assert ok >= 19


def test_unidentifiable_frame_fails(seed_camera, seed_db, seed_patterns):
    """2,000 random centroids: no_match (the search uses the brightest few dozen)."""
    rng = np.random.default_rng(7)
    xy = rng.uniform(0, 1023, (2000, 2))
    table = {"x_px": xy[:, 0], "y_px": xy[:, 1], "flux": rng.exponential(1.0, 2000)}
    r = identify(table, seed_camera, database=seed_db, patterns=seed_patterns)
    assert r.status in ("no_match", "ambiguous")
    assert r.n_centroids == 2000
    b = identify_blind(table, width_px=1024, height_px=1024, fov_range_deg=(14, 26),
                       patterns=seed_patterns)  # fmt: skip
    assert not b.identified


def test_polynomial_camera_uses_its_own_scale(catalog, seed_camera, seed_db):
    """An eq. 2 camera identifies at its own scale and refuses a focal-length search."""
    gx, gy = np.meshgrid(np.linspace(0, 1023, 12), np.linspace(0, 1023, 12))
    poly = PolynomialCamera.fit(
        gx.ravel(), gy.ravel(), seed_camera.pixel_to_vector(gx.ravel(), gy.ravel()),
        order=3, width_px=1024, height_px=1024, pitch_mm=seed_camera.pitch_mm,
    )  # fmt: skip
    field = simulate_field(
        catalog, seed_camera, random_attitudes(1, rng=3)[0], config=CLEAN, rng=3
    )
    r = identify(field.to_table(), poly, database=seed_db)
    assert r.identified and np.all(field.hip[r.centroid_index] == r.hip)
    assert r.focal_scale == 1.0
    with pytest.raises(IdentificationError, match="focal length"):
        identify(field.to_table(), poly, database=seed_db, config=IdentifyConfig(fit_focal=True))


def test_blind_input_errors():
    with pytest.raises(IdentificationError, match="fov_range_deg"):
        identify_blind(np.zeros((5, 2)), width_px=100, height_px=100, fov_range_deg=(30, 5))
    r = identify_blind(np.zeros((3, 2)), width_px=100, height_px=100, fov_range_deg=(5, 30))
    assert r.status == "too_few_stars"


def test_sky_grid_cone_query_against_brute_force(catalog):
    from startrack.identify.database import sky_cell_deg
    from startrack.identify.skygrid import build_sky_grid, cone_query

    v = catalog[catalog.mag <= 6.5].vectors
    grid = build_sky_grid(v, cell_deg=sky_cell_deg(len(v)))
    buf = np.empty(len(v), dtype=np.int64)
    rng = np.random.default_rng(5)
    centres = [*rng.normal(size=(200, 3)), np.array([0, 0, 1.0]), np.array([0, 0, -1.0])]
    for c in centres:
        c = c / np.linalg.norm(c)
        r = rng.uniform(1e-3, 0.6)
        n = cone_query(grid, v, c[0], c[1], c[2], r, buf)
        assert sorted(buf[:n]) == sorted(np.flatnonzero(v @ c >= math.cos(r)))


def test_plane_grid_nearest_against_brute_force():
    from startrack.identify.skygrid import build_plane_grid, nearest_in_plane

    rng = np.random.default_rng(6)
    xy = rng.uniform(0, 1000, (300, 2))
    grid = build_plane_grid(xy, 8.0)
    for x, y in rng.uniform(-20, 1020, (500, 2)):
        d = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
        i, dist = nearest_in_plane(grid, xy, x, y, 15.0)
        if d.min() <= 15.0:
            assert i == int(np.argmin(d)) and dist == pytest.approx(d.min())
        else:
            assert i == -1


def test_camera_geometry_maps_ideal_to_measured_pixels(seed_camera):
    """The affine map of the kernels reproduces Camera.vector_to_pixel (pinhole: exactly)."""
    from startrack.identify.solution import camera_geometry

    cam = Camera(
        width_px=800, height_px=600, pitch_mm=0.005, f_mm=25.0, x0_mm=0.04, y0_mm=-0.02,
        rotation_rad=0.01,
    )  # fmt: skip
    geo = camera_geometry(cam)
    rng = np.random.default_rng(8)
    x, y = rng.uniform(0, 799, 50), rng.uniform(0, 599, 50)
    v = cam.pixel_to_vector(x, y)
    q = geo.f_px * v[:, :2] / v[:, 2:3]
    back = q @ geo.aff[:, :2].T + geo.aff[:, 2]
    np.testing.assert_allclose(back, np.column_stack([x, y]), atol=1e-6)
