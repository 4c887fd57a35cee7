"""Camera model: projection round trips, distortion inverse, TOML, eq. (2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from startrack.camera import Camera, PolynomialCamera, polynomial_terms
from startrack.errors import CameraError

SEED = Camera.seed_default()


def _corner_distortion_px(cam: Camera) -> float:
    """Shift (px) between measured and undistorted position at the far corner."""
    xm, ym = cam.pixel_to_focal(cam.width_px - 0.5, cam.height_px - 0.5)
    ux, uy = cam.undistort(xm, ym)
    return float(np.hypot(ux - xm, uy - ym) / cam.pitch_mm)


def test_seed_cameras_match_paper():
    init = Camera.seed_initial_guess()
    assert (SEED.width_px, SEED.height_px, SEED.pitch_mm) == (1024, 1024, 0.015)
    assert (SEED.f_mm, SEED.x0_mm, SEED.y0_mm) == (43.3, 0.075, 0.045)
    assert (init.f_mm, init.x0_mm, init.y0_mm) == (41.0, 0.045, 0.015)
    # Paper: a 20 x 20 deg field. Pinhole: 2 atan(W p / 2 f), small x0 shift aside.
    expected = 2 * math.degrees(math.atan(1024 * 0.015 / 2 / 43.3))
    assert SEED.fov_deg == pytest.approx(expected, abs=1e-4)
    assert 20.0 < SEED.fov_deg < 20.3


def test_principal_point_maps_to_boresight():
    px, py = SEED.principal_point_px
    v = SEED.pixel_to_vector(px, py)
    np.testing.assert_allclose(v, [0, 0, 1], atol=1e-15)


def test_sign_convention_east_left_north_up():
    # +x_cam (east at roll 0) images at smaller x_px (left); +y_cam (north) at
    # smaller y_px (top): conventions, "north up and east left".
    x, y, _ = SEED.vector_to_pixel(np.array([[0.01, 0, 1], [0, 0.01, 1]]))
    px, py = SEED.principal_point_px
    assert x[0] < px and y[0] == pytest.approx(py)
    assert y[1] < py and x[1] == pytest.approx(px)
    # Analytic pinhole: x = x0 - f s_x / s_z.
    assert (x[0] - px) * SEED.pitch_mm == pytest.approx(-43.3 * 0.01, rel=1e-12)


distorted_cameras = st.builds(
    lambda k1, k2, p1, p2, tilt, az, rot: SEED.replace(
        k1_per_mm2=k1,
        k2_per_mm4=k2,
        p1=p1,
        p2=p2,
        tilt_rad=tilt,
        tilt_azimuth_rad=az,
        rotation_rad=rot,
    ),
    st.floats(-3e-4, 3e-4),
    st.floats(-1e-6, 1e-6),
    st.floats(-2e-5, 2e-5),
    st.floats(-2e-5, 2e-5),
    st.floats(0, 0.02),
    st.floats(-math.pi, math.pi),
    st.floats(-0.05, 0.05),
)


@settings(max_examples=60, deadline=None)
@given(cam=st.one_of(st.just(SEED), distorted_cameras), seed=st.integers(0, 2**32 - 1))
def test_pixel_vector_pixel_round_trip(cam, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, cam.width_px - 0.5, 500)
    y = rng.uniform(-0.5, cam.height_px - 0.5, 500)
    # Include the extreme corners, where distortion is largest.
    x = np.append(x, [-0.5, cam.width_px - 0.5, -0.5, cam.width_px - 0.5])
    y = np.append(y, [-0.5, -0.5, cam.height_px - 0.5, cam.height_px - 0.5])
    v = cam.pixel_to_vector(x, y)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-14)
    xr, yr, in_frame = cam.vector_to_pixel(v)
    assert np.max(np.hypot(xr - x, yr - y)) <= 1e-9
    assert in_frame[:-4].all()  # exact edge points may round either way


@pytest.mark.parametrize("target_px", [0.5, 3.0, 10.0])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_undistort_distort_inverse_up_to_10px(target_px, sign):
    # Scale k1 (with a k2 and tangential part) so the corner shift is target_px.
    base = SEED.replace(k1_per_mm2=sign * 1e-4, k2_per_mm4=sign * 2e-7, p1=3e-6, p2=-2e-6)
    scale = target_px / _corner_distortion_px(base)
    cam = base.replace(
        k1_per_mm2=base.k1_per_mm2 * scale,
        k2_per_mm4=base.k2_per_mm4 * scale,
        p1=base.p1 * scale,
        p2=base.p2 * scale,
    )
    assert _corner_distortion_px(cam) == pytest.approx(target_px, rel=0.01)
    rng = np.random.default_rng(1)
    x_mm = rng.uniform(-7.7, 7.7, 2000)
    y_mm = rng.uniform(-7.7, 7.7, 2000)
    ux, uy = cam.undistort(*cam.distort(x_mm, y_mm))
    assert np.max(np.hypot(ux - x_mm, uy - y_mm)) / cam.pitch_mm <= 1e-6
    dx, dy = cam.distort(*cam.undistort(x_mm, y_mm))
    assert np.max(np.hypot(dx - x_mm, dy - y_mm)) / cam.pitch_mm <= 1e-6


def test_radial_distortion_follows_eq4():
    cam = SEED.replace(k1_per_mm2=2e-4, k2_per_mm4=1e-7)
    xd, yd = 5.0, -3.0
    r2 = (xd - cam.x0_mm) ** 2 + (yd - cam.y0_mm) ** 2
    g = 1 + 2e-4 * r2 + 1e-7 * r2**2
    ux, uy = cam.undistort(xd, yd)
    assert ux == pytest.approx(cam.x0_mm + (xd - cam.x0_mm) * g, rel=1e-15)
    assert uy == pytest.approx(cam.y0_mm + (yd - cam.y0_mm) * g, rel=1e-15)


@pytest.mark.parametrize("tilt_deg", [0.3, 2.0])
def test_tilt_geometry_matches_hand_derivation(tilt_deg):
    # Detector tilted by t about its x axis (azimuth 0) through the principal
    # point: the detector point at offset (0, d) sits at (0, d cos t, d sin t - f)
    # relative to the lens, so it sees s = (0, -d cos t, f - d sin t).
    t = math.radians(tilt_deg)
    cam = SEED.replace(tilt_rad=t, tilt_azimuth_rad=0.0)
    d = np.array([-7.0, -2.0, 0.0, 3.0, 7.0])
    s = np.stack([np.zeros_like(d), -d * math.cos(t), cam.f_mm - d * math.sin(t)], axis=1)
    x, y, _ = cam.vector_to_pixel(s)
    px, py = cam.principal_point_px
    np.testing.assert_allclose(x, px, atol=1e-9)
    np.testing.assert_allclose((y - py) * cam.pitch_mm, d, atol=1e-10)
    # The image scale differs on the two sides of the tilt axis.
    scale = np.degrees(np.arctan2(np.abs(s[:, 1]), s[:, 2])) / np.abs(d).clip(1e-9)
    assert scale[0] != pytest.approx(scale[-1], rel=1e-4)


def test_image_rotation_rotates_about_principal_point():
    rot = math.radians(1.0)
    cam = SEED.replace(rotation_rad=rot)
    px, py = cam.principal_point_px
    # A measured offset (a, 0) is the ideal offset (a cos r, a sin r).
    a = 5.0
    v = cam.pixel_to_vector(px + a / cam.pitch_mm, py)
    ideal = SEED.pixel_to_vector(px + a * math.cos(rot) / 0.015, py + a * math.sin(rot) / 0.015)
    np.testing.assert_allclose(v, ideal, atol=1e-14)


def test_vector_behind_camera_is_nan():
    x, y, inside = SEED.vector_to_pixel(np.array([[0.1, 0.0, -1.0], [0, 0, 1]]))
    assert np.isnan(x[0]) and np.isnan(y[0]) and not inside[0]
    assert inside[1]


def test_in_frame_edges():
    x = np.array([-0.5, -0.5001, 1023.5, 1023.5001])
    v = SEED.pixel_to_vector(x, np.full(4, 500.0))
    assert SEED.vector_to_pixel(v)[2].tolist() == [True, False, True, False]


def test_toml_round_trip(tmp_path):
    cam = SEED.replace(k1_per_mm2=1.5e-4, p2=-3e-6, tilt_rad=0.002, rotation_rad=-0.001)
    path = tmp_path / "cam.toml"
    cam.to_toml(path)
    text = path.read_text()
    for key in (
        "width_px",
        "height_px",
        "pitch_mm",
        "f_mm",
        "x0_mm",
        "y0_mm",
        "k1_per_mm2",
        "k2_per_mm4",
        "p1",
        "p2",
    ):
        assert f"\n{key} = " in text
    assert Camera.from_toml(path) == cam


def test_toml_accepts_camera_table(tmp_path):
    path = tmp_path / "cam.toml"
    path.write_text("[camera]\nwidth_px = 640\nheight_px = 480\npitch_mm = 0.005\nf_mm = 25\n")
    cam = Camera.from_toml(path)
    assert cam.shape == (480, 640) and cam.f_mm == 25.0 and cam.x0_mm == 0.0


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("width_px = 1024\n", "missing required"),
        (
            "width_px = 1024\nheight_px = 1024\npitch_mm = 0.015\nf_mm = 43\nfocal = 3\n",
            "unknown camera key",
        ),
        (
            "width_px = 1024\nheight_px = 1024\npitch_mm = 0.015\nf_mm = -4\n",
            "f_mm must be finite and > 0",
        ),
        ("width_px = 1024\nheight_px = 1024\npitch_mm = 0.015\nf_mm = 'a'\n", "must be a number"),
        ("width_px = = 3\n", "malformed TOML"),
    ],
)
def test_toml_errors_name_the_problem(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(CameraError, match=fragment):
        Camera.from_toml(path)


def test_missing_toml():
    with pytest.raises(CameraError, match="not found"):
        Camera.from_toml("/nonexistent/cam.toml")
    with pytest.raises(
        ValueError, match="width_px must be a positive integer"
    ):  # the hierarchy refines builtins
        Camera(width_px=0, height_px=10, pitch_mm=0.01, f_mm=10)


def test_from_fov():
    cam = Camera.from_fov(fov_deg=11.4, width_px=1024, height_px=768, pitch_mm=0.00345)
    assert cam.fov_deg == pytest.approx(11.4, abs=1e-9)


def test_polynomial_terms_count():
    for n in range(1, 7):
        assert len(polynomial_terms(n)) == (n + 1) * (n + 2) // 2
    assert polynomial_terms(2) == [(2, 0), (1, 1), (0, 2), (1, 0), (0, 1), (0, 0)]


def test_polynomial_camera_reproduces_pinhole_and_converges_with_order():
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.5, 1023.5, 3000)
    y = rng.uniform(-0.5, 1023.5, 3000)
    cam = SEED.replace(k1_per_mm2=1e-4)
    v = cam.pixel_to_vector(x, y)
    errors = []
    for order in (1, 2, 3, 5):
        poly = PolynomialCamera.fit(
            x, y, v, order=order, width_px=1024, height_px=1024, pitch_mm=0.015
        )
        assert poly.n_coefficients == (order + 1) * (order + 2)
        cosang = np.clip(np.sum(poly.pixel_to_vector(x, y) * v, axis=1), -1, 1)
        errors.append(np.degrees(np.max(np.arccos(cosang))) * 3600)
    # A pinhole+radial field is odd in (x, y): the fit improves strongly with
    # odd orders; order 5 is sub-arcsec over a 20 deg field.
    assert errors[3] < errors[2] < errors[0]
    assert errors[3] < 0.5
    poly = PolynomialCamera.fit(x, y, v, order=5, width_px=1024, height_px=1024, pitch_mm=0.015)
    xr, yr, inside = poly.vector_to_pixel(poly.pixel_to_vector(x, y))
    assert np.max(np.hypot(xr - x, yr - y)) < 1e-9 and inside.all()


# ---------------------------------------------------------------------- eq. (2), properties
def _fitted_polynomial(cam: Camera, order: int, surface: str) -> PolynomialCamera:
    g = np.linspace(-0.5, cam.width_px - 0.5, 25)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    return PolynomialCamera.fit(
        x,
        y,
        cam.pixel_to_vector(x, y),
        order=order,
        width_px=cam.width_px,
        height_px=cam.height_px,
        pitch_mm=cam.pitch_mm,
        surface=surface,
    )


polynomial_cameras = st.builds(
    _fitted_polynomial,
    st.one_of(st.just(SEED), distorted_cameras),
    st.sampled_from([1, 2, 3, 5]),
    st.sampled_from(["direction", "tangent"]),
)


@settings(max_examples=40, deadline=None)
@given(cam=polynomial_cameras, seed=st.integers(0, 2**32 - 1))
def test_polynomial_pixel_vector_pixel_round_trip(cam, seed):
    rng = np.random.default_rng(seed)
    x = np.append(rng.uniform(-0.5, cam.width_px - 0.5, 500), [-0.5, cam.width_px - 0.5])
    y = np.append(rng.uniform(-0.5, cam.height_px - 0.5, 500), [-0.5, cam.height_px - 0.5])
    v = cam.pixel_to_vector(x, y)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-14)
    xr, yr, in_frame = cam.vector_to_pixel(v)
    assert np.max(np.hypot(xr - x, yr - y)) <= 1e-9
    assert in_frame[:-2].all()


@settings(max_examples=40, deadline=None)
@given(cam=polynomial_cameras, seed=st.integers(0, 2**32 - 1))
def test_polynomial_inverse_never_gives_a_wrong_pixel(cam, seed):
    # Directions up to 30 deg off axis (the field is 14 deg to the corner):
    # each is imaged at a pixel that sees it, or NaN; never another pixel.
    rng = np.random.default_rng(seed)
    theta = np.radians(rng.uniform(0.0, 30.0, 400))
    phi = rng.uniform(-math.pi, math.pi, 400)
    v = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    x, y, _ = cam.vector_to_pixel(v)
    ok = np.isfinite(x)
    back = cam.pixel_to_vector(x[ok], y[ok])
    angle = np.arctan2(np.linalg.norm(np.cross(back, v[ok]), axis=1), np.sum(back * v[ok], 1))
    assert np.all(angle < 1e-11)  # rad; 1e-11 rad is 3e-8 px
    # Inside the field, where the polynomial was fitted, nothing is NaN.
    inner = theta < math.radians(9.0)
    assert ok[inner].all()
