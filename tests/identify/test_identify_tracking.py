"""Tracking from a prior attitude (issue 5: >= 99.9 % with a 1 deg prior error)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from startrack.attitude import from_radec_roll
from startrack.identify import identify
from startrack.identify.simulate import FieldConfig, simulate_field

CLEAN = FieldConfig(mag_limit=5.5, sigma_px=0.1)


def test_tracking_one_degree_prior(catalog, seed_camera, seed_db, monte_carlo, failures_allowed):
    n = 300
    counts = monte_carlo(catalog, seed_camera, seed_db, CLEAN, n, seed=700, prior_error_deg=1.0)
    assert counts["wrong"] == 0, counts
    assert counts["failed"] <= failures_allowed(n, 0.999), counts


def test_tracking_uses_the_prior_and_falls_back(catalog, seed_camera, seed_db):
    truth = from_radec_roll(120.0, -30.0, 10.0)
    field = simulate_field(catalog, seed_camera, truth, config=CLEAN, rng=3)
    near = Rotation.from_rotvec(np.radians(0.7) * np.array([0.6, 0.8, 0.0])) * truth
    r = identify(field.to_table(), seed_camera, database=seed_db, prior=near, prior_sigma_deg=1)
    assert r.identified and r.mode == "tracking"
    assert np.all(field.hip[r.centroid_index] == r.hip)
    # A prior 40 deg off finds nothing near it: lost-in-space takes over.
    far = Rotation.from_rotvec(np.radians(40.0) * np.array([1.0, 0.0, 0.0])) * truth
    r = identify(field.to_table(), seed_camera, database=seed_db, prior=far, prior_sigma_deg=1)
    assert r.identified and r.mode == "lost_in_space"
    assert np.all(field.hip[r.centroid_index] == r.hip)


def test_bad_prior_sigma(seed_camera, seed_db):
    from startrack.errors import IdentificationError

    with pytest.raises(IdentificationError, match="prior_sigma_deg"):
        identify(
            np.zeros((5, 2)) + np.arange(5)[:, None] * 100,
            seed_camera,
            database=seed_db,
            prior=Rotation.identity(),
            prior_sigma_deg=-1,
        )


@pytest.mark.slow
def test_tracking_full_2000(catalog, seed_camera, seed_db, monte_carlo):
    n = 2000
    counts = monte_carlo(catalog, seed_camera, seed_db, CLEAN, n, seed=701, prior_error_deg=1.0)
    assert counts["correct"] >= 0.999 * n, counts


def test_rotation_kernels_match_scipy():
    """The tracker's compiled rotation helpers against scipy's Rotation (the reference)."""
    from startrack.identify.numerics import matrix_quat, matrix_rotvec, rotvec_matrix

    rng = np.random.default_rng(3)
    vecs = [np.zeros(3), np.array([1e-9, 0, 0]), np.array([2e-5, -1e-5, 3e-6])]
    vecs += [*rng.normal(size=(50, 3)), np.array([0.0, 0.0, np.pi - 1e-6])]
    for v in vecs:
        ref = Rotation.from_rotvec(v)
        m = ref.as_matrix()
        assert np.allclose(rotvec_matrix(v), m, atol=1e-14)
        q = ref.as_quat()
        assert np.allclose(matrix_quat(m), q if q[3] >= 0 else -q, atol=1e-12)
        assert np.allclose(matrix_rotvec(m), ref.as_rotvec(), atol=1e-9)


def test_tracking_rematch_distorted_camera(catalog, seed_camera, seed_db):
    """Tracking on the 15 brightest, then every centroid joins (distortion: no affine shortcut).

    Truth from the simulation: every reported HIP is the star at that
    centroid, and stars beyond the 15 searched are matched too.
    """
    from startrack.identify import IdentifyConfig

    camera = seed_camera.replace(k1_per_mm2=2e-4)
    truth = from_radec_roll(250.0, 36.0, 10.0)
    field = simulate_field(catalog, camera, truth, config=CLEAN, rng=11)
    assert field.x_px.size > 20
    near = Rotation.from_rotvec(np.radians(0.5) * np.array([0.0, 0.6, 0.8])) * truth
    cfg = IdentifyConfig(max_search_centroids=15)
    r = identify(
        field.to_table(), camera, database=seed_db, prior=near, prior_sigma_deg=1, config=cfg
    )
    assert r.identified and r.mode == "tracking"
    assert r.n_centroids == field.x_px.size
    assert np.all(field.hip[r.centroid_index] == r.hip)
    assert r.n_matches > 15


def test_radec_roll_kernel_inverts_the_attitude_convention():
    """The tracker's compiled boresight angles against the analytic convention and astropy.

    ``from_radec_roll`` builds ``R_cam_from_icrs`` from the Euler chain of the
    convention (docs/conventions.md); its third row is the boresight, whose
    right ascension and declination astropy gives independently.  Near the
    pole, at ra 0/360 and roll +-180 the wrap-arounds are exercised.
    """
    from astropy.coordinates import CartesianRepresentation, SkyCoord

    from startrack.identify.tracking import radec_roll_deg

    rng = np.random.default_rng(5)
    cases = [(0.0, 0.0, 0.0), (359.9999, 45.0, 179.9999), (1e-7, -89.999, -179.9)]
    cases += [(200.0, 89.99, 0.0)]
    draws = rng.uniform([0.0, -89.0, -180.0], [360.0, 89.0, 180.0], size=(40, 3))
    cases += [tuple(d) for d in draws]
    for ra, dec, roll in cases:
        m = from_radec_roll(ra, dec, roll).as_matrix()
        got = radec_roll_deg(m)
        sky = SkyCoord(CartesianRepresentation(*m[2]), frame="icrs")
        # Angles compared on the circle (359.9999 and -1e-4 are the same ra).
        for a, b in ((got[0], ra), (got[0], sky.ra.deg), (got[2], roll)):
            assert abs((a - b + 180.0) % 360.0 - 180.0) < 1e-8, (ra, dec, roll, got)
        assert abs(got[1] - dec) < 1e-8 and abs(got[1] - sky.dec.deg) < 1e-8
        # ra of a boresight at -1e-16 rad wraps to 360.0, as matrix_to_radec_roll does.
        assert 0.0 <= got[0] <= 360.0 and -180.0 < got[2] <= 180.0


def test_tracking_angles_near_the_truth(catalog, seed_camera, seed_db):
    """A tracked result's ra/dec/roll against the simulated attitude.

    0.1 px noise on ~20 stars at 71 arcsec/px: the boresight is good to
    ~2 arcsec per axis and the roll (lever ~350 px) to ~15 arcsec, 1 sigma;
    the bounds are ~4 sigma.
    """
    truth = from_radec_roll(300.0, 52.0, -120.0)
    field = simulate_field(catalog, seed_camera, truth, config=CLEAN, rng=8)
    near = Rotation.from_rotvec(np.radians(0.9) * np.array([0.0, 0.8, -0.6])) * truth
    r = identify(field.to_table(), seed_camera, database=seed_db, prior=near, prior_sigma_deg=1)
    assert r.identified and r.mode == "tracking"
    cos_dec = np.cos(np.radians(52.0))
    assert abs(r.ra_deg - 300.0) * cos_dec * 3600.0 < 10.0, r.ra_deg
    assert abs(r.dec_deg - 52.0) * 3600.0 < 10.0, r.dec_deg
    assert abs(r.roll_deg + 120.0) * 3600.0 < 60.0, r.roll_deg


def test_tracking_catalog_layout_cone_queries_match_brute_force(seed_db):
    """The tracker's packed database arrays, unpacked in compiled code, against brute force.

    Every star comes back once with its own HIP number, direction and
    magnitude (the database's, matched by HIP), the stars of each sky cell
    contiguous (that is the layout's point), and a cone query through the
    unpacked sky grid returns exactly the HIP numbers that a dot product over
    the database's whole catalog puts inside the cone.
    """
    from startrack.identify.skygrid import cone_query
    from startrack.identify.tracking import _unpack_catalog

    vectors = np.asarray(seed_db.vectors, dtype=np.float64)
    (vec, mag, grid), hip = _unpack_catalog(*seed_db.tracking_catalog)
    row = {int(h): i for i, h in enumerate(seed_db.hip)}
    src = np.array([row[int(h)] for h in hip])
    assert np.array_equal(np.sort(src), np.arange(seed_db.n_stars))
    assert np.array_equal(vec, vectors[src]) and np.array_equal(mag, seed_db.mag[src])
    assert np.array_equal(grid[1], np.arange(seed_db.n_stars))
    rng = np.random.default_rng(9)
    buf = np.empty(vec.shape[0], dtype=np.int64)
    centres = rng.normal(size=(30, 3))
    centres = np.vstack([centres, [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]])
    for c, r_deg in zip(centres, rng.uniform(2.0, 20.0, centres.shape[0]), strict=True):
        c = c / np.linalg.norm(c)
        n = cone_query(grid, vec, c[0], c[1], c[2], np.radians(r_deg), buf)
        brute = np.flatnonzero(vectors @ c >= np.cos(np.radians(r_deg)))
        assert np.array_equal(np.sort(hip[buf[:n]]), np.sort(seed_db.hip[brute])), r_deg


def test_centroid_columns_any_numeric_dtype_reads_as_float64():
    """Integer, float32 and big-endian table columns read as the same float64 values."""
    from astropy.table import Table

    from startrack.identify.centroid_field import centroid_columns

    ref = np.array([3.0, 400.25, 1023.5])
    table = Table(
        {
            "x_px": ref.astype(">f8"),
            "y_px": np.array([1, 2, 3], dtype=np.int32),
            "sigma_px": ref.astype(np.float32),
            "flux": ref,
        }
    )
    x, y, sigma, flux = centroid_columns(table)
    for got in (x, y, sigma, flux):
        assert got.dtype == np.dtype(np.float64) and got.dtype.isnative
    assert np.array_equal(x, ref) and np.array_equal(y, [1.0, 2.0, 3.0])
    assert np.array_equal(sigma, ref.astype(np.float32).astype(np.float64))
    assert np.shares_memory(flux, table["flux"])  # float64 input: a view, not a copy


def test_centroid_columns_read_through_each_mappings_own_lookup():
    """A Table's columns, a dict subclass that computes its values and a read-only mapping.

    The Table's columns are the ones ``table[name]`` gives (astropy, the
    reference); a dict subclass whose ``__getitem__`` converts stored values
    (here from mm to px) must be read through its own lookup, not the dict's
    storage; a missing ``flux``/``sigma_px`` reads as None, a missing ``y_px``
    is the one-line error.
    """
    from types import MappingProxyType

    from astropy.table import Table

    from startrack.errors import IdentificationError
    from startrack.identify.centroid_field import centroid_columns

    rng = np.random.default_rng(4)
    table = Table({k: rng.uniform(0, 1023, 7) for k in ("x_px", "y_px", "sigma_px", "flux")})
    got = centroid_columns(table)
    for name, col in zip(("x_px", "y_px", "sigma_px", "flux"), got, strict=True):
        assert np.array_equal(col, np.asarray(table[name]))

    class MillimetreColumns(dict):
        """Stores mm, reads px (15 um pixels)."""

        def __getitem__(self, key):
            return np.asarray(dict.__getitem__(self, key)) / 0.015

    mm = MillimetreColumns(x_px=[1.5, 3.0], y_px=[0.15, 0.3])
    x, y, sigma, flux = centroid_columns(mm)
    assert np.allclose(x, [100.0, 200.0]) and np.allclose(y, [10.0, 20.0])
    assert sigma is None and flux is None
    x, _, _, flux = centroid_columns(MappingProxyType({"x_px": [1.0], "y_px": [2.0], "flux": [5]}))
    assert np.array_equal(x, [1.0]) and np.array_equal(flux, [5.0])
    with pytest.raises(IdentificationError, match="x_px and y_px"):
        centroid_columns({"x_px": [1.0, 2.0]})


def test_tracked_result_arrays_agree_with_the_input_and_the_catalog(catalog, seed_camera, seed_db):
    """A tracked result's per-match arrays (made on first read) against their sources.

    Positions are the input rows named by ``centroid_index``, HIP numbers the
    simulated stars there, ICRS vectors the database's for those HIP numbers,
    camera vectors the camera's own ``pixel_to_vector`` of the positions, and
    each residual the angle between the camera vector and the attitude-rotated
    ICRS vector; the same after a pickle round trip and ``dataclasses.replace``.
    """
    import dataclasses
    import pickle

    truth = from_radec_roll(33.0, 61.0, 75.0)
    field = simulate_field(catalog, seed_camera, truth, config=CLEAN, rng=21)
    table = field.to_table()
    near = Rotation.from_rotvec(np.radians(0.8) * np.array([0.0, 0.6, 0.8])) * truth
    fresh = identify(table, seed_camera, database=seed_db, prior=near, prior_sigma_deg=1)
    assert fresh.identified and fresh.mode == "tracking" and fresh.n_matches >= 8
    row = {int(h): i for i, h in enumerate(seed_db.hip)}
    for r in (fresh, pickle.loads(pickle.dumps(fresh)), dataclasses.replace(fresh, mode="x")):
        i = r.centroid_index
        assert np.array_equal(r.x_px, np.asarray(table["x_px"])[i])
        assert np.array_equal(r.y_px, np.asarray(table["y_px"])[i])
        assert np.array_equal(r.hip, field.hip[i])
        icrs = np.asarray(seed_db.vectors)[[row[int(h)] for h in r.hip]]
        assert np.array_equal(r.icrs_vectors, icrs)
        cam = np.asarray(seed_camera.pixel_to_vector(r.x_px, r.y_px)).reshape(-1, 3)
        assert np.allclose(r.cam_vectors, cam, atol=1e-12, rtol=0)
        rotated = icrs @ r.attitude_matrix.T
        angle = np.arctan2(np.linalg.norm(np.cross(cam, rotated), axis=1), (cam * rotated).sum(1))
        assert np.allclose(r.residual_arcsec, np.degrees(angle) * 3600.0, atol=1e-6, rtol=0)
        assert r.sigma_px.shape == r.hip.shape and np.all(r.sigma_px > 0)
        assert r.apparent_vectors.shape == (0, 3) and r.observer is None


def test_a_changed_camera_is_not_solved_with_the_last_calls_geometry(
    catalog, seed_camera, seed_db
):
    # identify memoises the last call's camera checks and geometry: a call with
    # another camera (the principal point 0.5 mm off, 91 px on this pitch) must
    # use its own, or the stars land 91 px from where the solve puts them.
    import dataclasses

    shifted = dataclasses.replace(seed_camera, x0_mm=seed_camera.x0_mm + 0.5)
    truth = from_radec_roll(210.0, 15.0, 40.0)
    for camera in (seed_camera, shifted, seed_camera, shifted):
        field = simulate_field(catalog, camera, truth, config=CLEAN, rng=5)
        prior = Rotation.from_rotvec(np.radians(0.5) * np.array([0.0, 0.6, 0.8])) * truth
        r = identify(field.to_table(), camera, database=seed_db, prior=prior, prior_sigma_deg=1)
        assert r.identified and np.all(field.hip[r.centroid_index] == r.hip)
        # 0.1 px centroids of >= 10 stars: the boresight within a few arcsec;
        # the other camera's geometry would put it ~1.2 deg away.
        err_arcsec = np.degrees((r.attitude * truth.inv()).magnitude()) * 3600
        assert err_arcsec < 30, (camera.x0_mm, err_arcsec)
