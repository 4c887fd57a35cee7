"""Camera models side by side: the eq. (2) coefficient camera, TOML by ``model``, the loader.

References: the analytic pinhole of docs/conventions.md, polynomials evaluated
by hand, and the ground coefficient procedure's own fit (round trip).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.calibrate.ground.coefficient import fit_coefficients
from startrack.calibrate.ground.equipment import (
    LabSetup,
    Mounting,
    PointMeasure,
    Turntable,
    seed_truth_camera,
)
from startrack.camera import (
    CAMERA_MODELS,
    Camera,
    PolynomialCamera,
    camera_from_dict,
    load_camera,
    polynomial_terms,
    read_camera,
    require_model,
)
from startrack.errors import CameraError, IdentificationError

W = H = 1024
PITCH_MM = 0.015


def _pinhole_vectors(x_px, y_px, *, f_mm, x0_mm, y0_mm):
    """docs/conventions.md: s = (-(x - x0), -(y - y0), f) / norm, x from the detector centre."""
    x_mm = (np.asarray(x_px) - (W - 1) / 2) * PITCH_MM
    y_mm = (np.asarray(y_px) - (H - 1) / 2) * PITCH_MM
    v = np.stack([-(x_mm - x0_mm), -(y_mm - y0_mm), np.full_like(x_mm, f_mm)], -1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _grid(n: int, lo: float = -0.5, hi: float = W - 0.5):
    g = np.linspace(lo, hi, n)
    x, y = np.meshgrid(g, g)
    return x.ravel(), y.ravel()


# ---------------------------------------------------------------------- the ground fit
@pytest.mark.parametrize(
    ("order", "surface"), [(2, "direction"), (4, "direction"), (3, "tangent")]
)
def test_ground_coefficient_camera_round_trips_over_its_field(order, surface, tmp_path):
    setup = LabSetup(
        measure=PointMeasure(camera=seed_truth_camera(), sigma_px=0.1),
        turntable=Turntable(angle_error_arcsec=1.0, wobble_arcsec=0.5),
        mounting=Mounting.random(rng=2),
    )
    result = fit_coefficients(setup, order=order, surface=surface, rng=4)
    cam = result.model
    assert isinstance(cam, PolynomialCamera) and cam.surface == surface
    # The field it was fitted on: the bounding box of the calibration points.
    rng = np.random.default_rng(0)
    gx, gy = _grid(201)
    lo_x, hi_x = result.x_px.min(), result.x_px.max()
    lo_y, hi_y = result.y_px.min(), result.y_px.max()
    x = np.concatenate([lo_x + (gx + 0.5) / W * (hi_x - lo_x), rng.uniform(lo_x, hi_x, 20000)])
    y = np.concatenate([lo_y + (gy + 0.5) / H * (hi_y - lo_y), rng.uniform(lo_y, hi_y, 20000)])
    xr, yr, inside = cam.vector_to_pixel(cam.pixel_to_vector(x, y))
    assert np.all(np.isfinite(xr)) and inside.all()
    assert np.max(np.hypot(xr - x, yr - y)) <= 1e-6
    # The TOML it is written to reads back as the same camera.
    cam.to_toml(tmp_path / "poly.toml")
    assert load_camera(tmp_path / "poly.toml") == cam


# ---------------------------------------------------------------------- independent references
def test_tangent_surface_of_a_pinhole_is_the_pinhole():
    f_mm, x0_mm, y0_mm = 43.3, 0.075, 0.045
    x, y = _grid(41)
    v = _pinhole_vectors(x, y, f_mm=f_mm, x0_mm=x0_mm, y0_mm=y0_mm)
    cam = PolynomialCamera.fit(
        x, y, v, order=1, width_px=W, height_px=H, pitch_mm=PITCH_MM, surface="tangent"
    )
    xt, yt = np.random.default_rng(1).uniform(-0.5, W - 0.5, (2, 500))
    truth = _pinhole_vectors(xt, yt, f_mm=f_mm, x0_mm=x0_mm, y0_mm=y0_mm)
    np.testing.assert_allclose(cam.pixel_to_vector(xt, yt), truth, atol=1e-14)
    # A pinhole's tangent plane is linear: eq. (2) of order 1 is exact, and its
    # derived optics are the pinhole's.
    assert cam.f_mm == pytest.approx(f_mm, rel=1e-12)
    px, py = cam.principal_point_px
    assert px == pytest.approx((W - 1) / 2 + x0_mm / PITCH_MM, abs=1e-9)
    assert py == pytest.approx((H - 1) / 2 + y0_mm / PITCH_MM, abs=1e-9)
    assert cam.plate_scale_arcsec_per_px == pytest.approx(
        math.degrees(math.atan(PITCH_MM / f_mm)) * 3600, rel=1e-12
    )


def test_direction_surface_evaluated_by_hand():
    # order 1 terms: x, y, 1.  s_x = a u + b v + c, s_y = d u + e v + g, u = x_mm / scale.
    a, b, c, d, e, g = -0.2, 0.01, 0.003, -0.004, -0.19, -0.002
    scale = 7.68
    cam = PolynomialCamera(
        width_px=W,
        height_px=H,
        pitch_mm=PITCH_MM,
        order=1,
        kx=(a, b, c),
        ky=(d, e, g),
        scale_mm=scale,
    )
    assert polynomial_terms(1) == [(1, 0), (0, 1), (0, 0)]
    x_px, y_px = np.array([0.0, 200.0, 900.0]), np.array([1000.0, 511.5, 3.0])
    u = (x_px - 511.5) * PITCH_MM / scale
    v = (y_px - 511.5) * PITCH_MM / scale
    sx, sy = a * u + b * v + c, d * u + e * v + g
    expected = np.stack([sx, sy, np.sqrt(1 - sx**2 - sy**2)], -1)
    np.testing.assert_allclose(cam.pixel_to_vector(x_px, y_px), expected, rtol=0, atol=1e-15)
    # Optical axis: the (u, v) where s_x = s_y = 0, by Cramer's rule.
    det = a * e - b * d
    u0, v0 = (-c * e + b * g) / det, (-a * g + c * d) / det
    px, py = cam.principal_point_px
    assert px == pytest.approx(511.5 + u0 * scale / PITCH_MM, abs=1e-9)
    assert py == pytest.approx(511.5 + v0 * scale / PITCH_MM, abs=1e-9)
    # Equivalent focal length: 1 / sqrt(|det J|), J in direction cosines per mm.
    assert cam.f_mm == pytest.approx(scale / math.sqrt(abs(det)), rel=1e-12)


# ---------------------------------------------------------------------- the Newton inverse
def _folding_camera() -> PolynomialCamera:
    """s_x = -a u + c u^3 (s_y likewise in v): folds at u_f = sqrt(a / 3c) = 1.6 half-widths.

    Along the x axis no point sees a direction with |s_x| > (2/3) a u_f = 0.1867
    (10.8 deg); between the frame edge (8.7 deg) and there, directions image
    outside the detector.
    """
    a = 0.175
    c = a / (3 * 1.6**2)
    terms = polynomial_terms(3)
    kx = [0.0] * len(terms)
    ky = [0.0] * len(terms)
    kx[terms.index((3, 0))], kx[terms.index((1, 0))] = c, -a
    ky[terms.index((0, 3))], ky[terms.index((0, 1))] = c, -a
    return PolynomialCamera(
        width_px=W,
        height_px=H,
        pitch_mm=PITCH_MM,
        order=3,
        kx=tuple(kx),
        ky=tuple(ky),
        scale_mm=0.5 * W * PITCH_MM,
    )


def test_newton_inverse_is_per_point_and_nan_where_nothing_images():
    cam = _folding_camera()
    theta = np.radians(np.linspace(0.5, 20.0, 80))
    v = np.stack([-np.sin(theta), np.zeros_like(theta), np.cos(theta)], -1)  # along +x_px
    x, y, _ = cam.vector_to_pixel(v)
    reachable = np.sin(theta) < (2 / 3) * 0.175 * 1.6 - 1e-6
    # Where a root exists on the fold's near side it is found; beyond, NaN, never a pixel.
    assert np.all(np.isfinite(x[reachable])) and np.all(np.isnan(x[~reachable]))
    assert (~reachable).sum() > 20 and (x[reachable] > W - 0.5).sum() > 5
    back = cam.pixel_to_vector(x[reachable], y[reachable])
    np.testing.assert_allclose(back, v[reachable], atol=1e-12)
    # Each point converges on its own: mixing in hopeless directions changes nothing.
    alone = cam.vector_to_pixel(v[reachable])[0]
    np.testing.assert_array_equal(alone, x[reachable])


def test_newton_inverse_refuses_the_far_side_of_a_fold():
    cam = _folding_camera()
    # A pixel beyond the fold (u = 1.9 > 1.6) sees a direction that also images
    # on the near side; the inverse must give the near-side pixel, not this one.
    x_far = (W - 1) / 2 + 1.9 * 0.5 * W
    v = cam.pixel_to_vector(x_far, (H - 1) / 2)
    x, _, _ = cam.vector_to_pixel(v)
    u = (float(x) - (W - 1) / 2) / (0.5 * W)
    assert u < 1.6 and np.allclose(cam.pixel_to_vector(x, (H - 1) / 2), v, atol=1e-12)


def test_behind_the_camera_is_nan():
    cam = _folding_camera()
    x, y, inside = cam.vector_to_pixel(np.array([[0.01, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert np.isnan(x[0]) and np.isnan(y[0]) and not inside[0] and inside[1]


# ---------------------------------------------------------------------- files, loader, refusals
@pytest.fixture
def poly() -> PolynomialCamera:
    x, y = _grid(31)
    v = seed_truth_camera().pixel_to_vector(x, y)
    return PolynomialCamera.fit(x, y, v, order=3, width_px=W, height_px=H, pitch_mm=PITCH_MM)


def test_toml_model_key_picks_the_class(poly, tmp_path):
    poly.to_toml(tmp_path / "p.toml")
    Camera.seed_default().to_toml(tmp_path / "c.toml")
    text = (tmp_path / "p.toml").read_text()
    assert '\nmodel = "polynomial"\nsurface = "direction"\n' in text
    assert read_camera(tmp_path / "p.toml") == poly
    assert load_camera(str(tmp_path / "c.toml")) == Camera.seed_default()
    # A file without a model key is the pinhole (files written before the key).
    old = "width_px = 64\nheight_px = 48\npitch_mm = 0.01\nf_mm = 5\n"
    (tmp_path / "old.toml").write_text(old)
    assert isinstance(load_camera(tmp_path / "old.toml"), Camera)
    assert set(CAMERA_MODELS) == {"pinhole-radial", "polynomial"}
    # The dicts of sidecars and manifests go through the same dispatch.
    assert camera_from_dict(poly.to_dict()) == poly
    assert camera_from_dict(Camera.seed_default().to_dict()) == Camera.seed_default()


def test_named_cameras():
    assert load_camera("seed") == Camera.seed_default()
    assert load_camera(None, default="seed-initial") == Camera.seed_initial_guess()
    assert load_camera(Camera.seed_default()) is not None
    with pytest.raises(CameraError, match=r"^unknown default camera 'nope'; allowed: seed, "):
        load_camera(None, default="nope")


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ('model = "fisheye"\nwidth_px = 3\n', "unknown camera model 'fisheye'"),
        ('model = "polynomial"\nwidth_px = 8\n', "missing required camera key"),
        (
            'model = "polynomial"\nwidth_px = 8\nheight_px = 8\npitch_mm = 0.01\norder = 1\n'
            "kx = [1.0, 0.0]\nky = [0.0, 1.0, 0.0]\n",
            "order 1 needs 3 coefficients",
        ),
        (
            'model = "polynomial"\nsurface = "sphere"\nwidth_px = 8\nheight_px = 8\n'
            "pitch_mm = 0.01\norder = 1\nkx = [-1.0, 0.0, 0.0]\nky = [0.0, -1.0, 0.0]\n",
            "surface must be one of direction, tangent",
        ),
        (
            'model = "polynomial"\nwidth_px = 8\nheight_px = 8\npitch_mm = 0.01\norder = 1\n'
            'kx = "abc"\nky = [0.0, 1.0, 0.0]\n',
            "kx must be a list of numbers",
        ),
        (
            'model = "polynomial"\nwidth_px = 8\nheight_px = 8\npitch_mm = 0.01\norder = 1\n'
            "kx = [0.0, 0.0, 0.0]\nky = [0.0, 0.0, 0.0]\n",
            "no point of the focal plane sees the optical axis",
        ),
        ('model = "polynomial"\nf_mm = 3\n', "unknown camera key(s) f_mm"),
    ],
)
def test_bad_polynomial_toml_names_the_problem(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(CameraError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        load_camera(path)


def test_pinhole_reader_points_to_the_loader(poly, tmp_path):
    poly.to_toml(tmp_path / "p.toml")
    with pytest.raises(CameraError, match=r"'polynomial' camera model.*load_camera"):
        Camera.from_toml(tmp_path / "p.toml")


def test_polynomial_has_no_focal_length_to_set(poly):
    with pytest.raises(CameraError, match="no parameter f_mm"):
        poly.replace(f_mm=40.0)
    with pytest.raises(CameraError, match="needs a 'pinhole-radial' camera; got a 'polynomial'"):
        require_model(poly, what="the test")
    assert require_model(Camera.seed_default(), what="the test") == Camera.seed_default()


def test_identify_refuses_a_plate_scale_fit_without_a_focal_length(poly):
    from startrack.identify import IdentifyConfig, identify

    xy = np.array([[100.0, 100.0], [500.0, 300.0], [800.0, 900.0], [200.0, 700.0]])
    with pytest.raises(IdentificationError, match="fit_focal needs a 'pinhole-radial'"):
        identify(xy, poly, config=IdentifyConfig(fit_focal=True))
