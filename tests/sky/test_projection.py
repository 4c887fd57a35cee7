"""The one projector against independent references.

References: the pinhole and attitude formulas of docs/conventions.md written
out here; a brute-force projection of every catalog star; per-frame calls for
the batched path; ``Catalog.at_epoch`` for proper motion (itself checked
against astropy's ``apply_space_motion`` in tests/foundation/test_catalog.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from startrack.attitude import from_radec_roll, random_attitudes
from startrack.camera import Camera, PolynomialCamera
from startrack.catalog import CATALOG_EPOCH_JYEAR, Catalog
from startrack.errors import ConfigError
from startrack.sky import field_radius_rad, project_stars

EPOCH = 2026.0


def _frame_rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _frame_rx(b: float) -> np.ndarray:
    c, s = math.cos(b), math.sin(b)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


@pytest.fixture(scope="module")
def raw_bright() -> Catalog:
    """Hipparcos-2 to Hp 6.5 at its own epoch J1991.25 (so propagation is exercised)."""
    return Catalog.load(mag_limit=6.5, epoch_jyear=CATALOG_EPOCH_JYEAR)


@pytest.fixture(scope="module")
def odd_camera() -> Camera:
    """A camera whose optical axis is far off the detector centre, distorted and tilted."""
    return Camera.seed_default().replace(
        x0_mm=0.6, y0_mm=-0.4, k1_per_mm2=3e-5, tilt_rad=0.01, rotation_rad=0.02
    )


@pytest.fixture(scope="module")
def poly_camera(odd_camera) -> PolynomialCamera:
    """An eq. 2 coefficient model fitted to the odd camera (a second camera model)."""
    xs, ys = np.meshgrid(np.linspace(-0.5, 1023.5, 25), np.linspace(-0.5, 1023.5, 25))
    v = odd_camera.pixel_to_vector(xs.ravel(), ys.ravel())
    return PolynomialCamera.fit(
        xs.ravel(), ys.ravel(), v, order=3, width_px=1024, height_px=1024, pitch_mm=0.015
    )


def test_known_star_lands_at_the_pinhole_pixel():
    """Stars at known RA/Dec and a known attitude: the conventions' pinhole formula."""
    cam = Camera.seed_default().replace(x0_mm=0.075, y0_mm=0.045)
    ra0, dec0, roll0 = 83.82, -5.39, 33.0  # about the Orion nebula
    offsets_deg = [(0.0, 0.0), (3.0, 2.0), (-5.0, 4.5), (6.0, -7.0), (0.5, -9.5)]
    ra = [ra0 + dra / math.cos(math.radians(dec0)) for dra, _ in offsets_deg] + [ra0 + 40]
    dec = [dec0 + ddec for _, ddec in offsets_deg] + [dec0]
    mags = [1.0, 2.0, 3.0, 4.0, 5.0, 0.5]  # the last is 40 deg away: not in view
    cat = Catalog.from_arrays(
        hip=np.arange(1, 7), ra_rad=np.radians(ra), dec_rad=np.radians(dec), mag=mags
    )
    got = project_stars(cat, cam, from_radec_roll(ra0, dec0, roll0))

    # R = Rz(roll) Rx(90 deg - dec) Rz(90 deg + ra), frame rotations.
    r = (
        _frame_rz(math.radians(roll0))
        @ _frame_rx(math.radians(90.0 - dec0))
        @ _frame_rz(math.radians(90.0 + ra0))
    )
    u = np.stack(
        [
            np.cos(np.radians(dec)) * np.cos(np.radians(ra)),
            np.cos(np.radians(dec)) * np.sin(np.radians(ra)),
            np.sin(np.radians(dec)),
        ],
        -1,
    )
    s = u @ r.T
    x_mm = cam.x0_mm - cam.f_mm * s[:, 0] / s[:, 2]
    y_mm = cam.y0_mm - cam.f_mm * s[:, 1] / s[:, 2]
    x_px = x_mm / cam.pitch_mm + (cam.width_px - 1) / 2
    y_px = y_mm / cam.pitch_mm + (cam.height_px - 1) / 2
    on = (x_px >= -0.5) & (x_px <= cam.width_px - 0.5) & (y_px >= -0.5) & (y_px <= 1023.5)
    assert on[:4].all() and not on[5]
    np.testing.assert_array_equal(got.hip, np.arange(1, 7)[on])  # brightest first
    np.testing.assert_allclose(got.x_px, x_px[on], atol=1e-9)
    np.testing.assert_allclose(got.y_px, y_px[on], atol=1e-9)
    np.testing.assert_allclose(got.s_cam, s[on], atol=1e-14)
    # The boresight star sits at the principal point.
    assert got.x_px[0] == pytest.approx(cam.principal_point_px[0], abs=1e-9)
    assert got.field_angle_deg[0] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(got.ra_deg, np.asarray(ra)[on] % 360, atol=1e-9)
    assert got.in_frame.all() and (got.frame == 0).all() and got.n_frames == 1


def _brute_force(cat: Catalog, cam, att: Rotation, epoch: float):
    """Every star of the catalog in front of the camera, propagated, rotated, projected.

    No cone.  A star counts when its pixel sees it again (``pixel_to_vector``):
    the polynomial model's inverse also returns spurious in-frame roots for
    directions 40-90 deg off axis, which no sensor images.
    """
    moved = cat.at_epoch(epoch)
    s = att.apply(moved.vectors)
    ahead = np.flatnonzero(s[:, 2] > 0)
    x, y, _ = cam.vector_to_pixel(s[ahead])
    seen = np.einsum("ij,ij->i", cam.pixel_to_vector(x, y), s[ahead]) > math.cos(1e-6)
    return ahead[seen], x[seen], y[seen], moved.vectors[ahead[seen]]


def _within(cam, x, y, margin: float):
    return (
        (x >= -0.5 - margin)
        & (x <= cam.width_px - 0.5 + margin)
        & (y >= -0.5 - margin)
        & (y <= cam.height_px - 0.5 + margin)
    )


@pytest.mark.parametrize("model", ["odd_camera", "poly_camera"])
def test_cone_selection_equals_brute_force(raw_bright, model, request):
    cam = request.getfixturevalue(model)
    atts = random_attitudes(12, rng=17)
    for k in range(len(atts)):
        rows, x, y, u = _brute_force(raw_bright, cam, atts[k], EPOCH)
        for margin in (0.0, 40.0, -25.0):
            got = project_stars(raw_bright, cam, atts[k], epoch_jyear=EPOCH, margin_px=margin)
            want = _within(cam, x, y, margin)
            order = np.argsort(got.index)
            np.testing.assert_array_equal(got.index[order], rows[want])
            np.testing.assert_allclose(got.x_px[order], x[want], atol=1e-7)
            np.testing.assert_allclose(got.y_px[order], y[want], atol=1e-7)
            # Proper motion to the epoch: the catalog's (astropy-checked) propagation.
            np.testing.assert_allclose(got.u_icrs[order], u[want], atol=1e-15)
            np.testing.assert_array_equal(got.in_frame[order], _within(cam, x, y, 0.0)[want])
            np.testing.assert_array_equal(got.hip, raw_bright.hip[got.index])
            # Brightest first, ties in catalog order.
            key = np.lexsort((got.index, got.mag))
            np.testing.assert_array_equal(key, np.arange(len(got)))


def test_fast_star_near_the_edge_is_not_lost_by_the_cone():
    """A star that proper motion carries into the field from outside the cone."""
    cam = Camera.seed_default()
    att = from_radec_roll(10.0, 0.0, 0.0)
    boresight = att.inv().apply([0.0, 0.0, 1.0])
    cone_deg = math.degrees(field_radius_rad(cam))
    # At the epoch the star is 1.5 px inside the corner, having moved inward at
    # 25 arcsec/yr for 34.75 yr: at the catalog epoch it was 0.24 deg outside.
    now = att.inv().apply(cam.pixel_to_vector(1.0, 1.0))
    ra, dec = math.atan2(now[1], now[0]), math.asin(now[2])
    east = np.array([-math.sin(ra), math.cos(ra), 0.0])
    north = np.array([-math.sin(dec) * math.cos(ra), -math.sin(dec) * math.sin(ra), math.cos(dec)])
    inward = boresight - now
    pm = np.array([inward @ east, inward @ north])
    pm_mas_per_yr = 25_000.0 * pm / np.linalg.norm(pm)
    dt = EPOCH - CATALOG_EPOCH_JYEAR
    mu_rad = (pm_mas_per_yr[0] * east + pm_mas_per_yr[1] * north) * math.radians(1.0) / 3.6e6
    then = now - dt * mu_rad
    then /= np.linalg.norm(then)
    assert math.degrees(math.acos(then @ boresight)) > cone_deg + 0.15
    cat = Catalog.from_arrays(
        hip=[7],
        ra_rad=[math.atan2(then[1], then[0])],
        dec_rad=[math.asin(then[2])],
        mag=[3.0],
        pm_ra_mas_per_yr=[pm_mas_per_yr[0]],
        pm_dec_mas_per_yr=[pm_mas_per_yr[1]],
    )
    rows, x, y, _ = _brute_force(cat, cam, att, EPOCH)
    assert rows.tolist() == [0] and _within(cam, x, y, 0.0).all()  # on the detector
    got = project_stars(cat, cam, att, epoch_jyear=EPOCH)
    assert got.hip.tolist() == [7]
    assert got.x_px[0] == pytest.approx(x[0], abs=1e-7)


def test_batched_equals_per_frame(raw_bright, odd_camera):
    atts = random_attitudes(60, rng=23)
    batch = project_stars(raw_bright, odd_camera, atts, epoch_jyear=EPOCH, margin_px=10.0)
    assert batch.n_frames == 60
    assert np.all(np.diff(batch.frame) >= 0)
    for k in range(len(atts)):
        one = project_stars(raw_bright, odd_camera, atts[k], epoch_jyear=EPOCH, margin_px=10.0)
        rows = batch.frame == k
        np.testing.assert_array_equal(batch.index[rows], one.index)
        np.testing.assert_allclose(batch.x_px[rows], one.x_px, atol=1e-9)
        np.testing.assert_allclose(batch.y_px[rows], one.y_px, atol=1e-9)
        np.testing.assert_allclose(batch.s_cam[rows], one.s_cam, atol=1e-14)
        np.testing.assert_array_equal(batch.in_frame[rows], one.in_frame)


def test_one_camera_per_frame_equals_per_frame_calls(raw_bright):
    """A drifting focal length: frame k projected by its own camera."""
    base = Camera.seed_default()
    atts = random_attitudes(30, rng=29)
    cams = [base.replace(f_mm=base.f_mm + 0.2 * k) for k in range(30)]
    batch = project_stars(raw_bright, cams, atts)
    assert len(np.unique(batch.frame)) > 20
    for k in range(len(atts)):
        one = project_stars(raw_bright, cams[k], atts[k])
        rows = batch.frame == k
        np.testing.assert_array_equal(batch.index[rows], one.index)
        np.testing.assert_allclose(batch.x_px[rows], one.x_px, atol=1e-9)
    with pytest.raises(ConfigError, match="one per frame"):
        project_stars(raw_bright, cams[:5], atts)


def test_magnitude_limit_and_row_selection(raw_bright, odd_camera):
    att = from_radec_roll(250.0, 36.0, 10.0)
    every = project_stars(raw_bright, odd_camera, att)
    faint_cut = project_stars(raw_bright, odd_camera, att, mag_limit_mag=5.0)
    np.testing.assert_array_equal(faint_cut.index, every.index[every.mag <= 5.0])
    sub = every[every.mag <= 5.0]
    np.testing.assert_array_equal(sub.index, faint_cut.index)
    np.testing.assert_allclose(sub.x_px, faint_cut.x_px)
    assert sub.n_frames == 1 and sub.epoch_jyear == every.epoch_jyear


def test_empty_catalog_and_bad_input(odd_camera):
    empty = Catalog.from_arrays(hip=[], ra_rad=[], dec_rad=[], mag=[])
    got = project_stars(empty, odd_camera, random_attitudes(3, rng=1))
    assert len(got) == 0 and got.s_cam.shape == (0, 3) and got.n_frames == 3
    with pytest.raises(ConfigError, match="scipy Rotation"):
        project_stars(empty, odd_camera, [0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="margin_px"):
        project_stars(empty, odd_camera, Rotation.identity(), margin_px=math.nan)
