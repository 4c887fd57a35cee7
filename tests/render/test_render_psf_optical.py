"""The optical PSF against diffraction theory: Airy core, encircled energy, pixel integral."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, optimize, special

from startrack.errors import ConfigError
from startrack.render import OpticalPSF, RenderConfig, Renderer

# 1.22 lambda/D: the first zero of J1(pi x) (j_{1,1} / pi), in units of lambda N.
FIRST_ZERO = special.jn_zeros(1, 1)[0] / math.pi


def _airy(obstruction: float = 0.0) -> OpticalPSF:
    # Monochromatic, aberration-free: lambda N / p = 0.6 um * 4 / 5 um = 0.48 px.
    return OpticalPSF(
        f_number=4.0,
        pitch_um=5.0,
        band_nm=None,
        wavelength_nm=600.0,
        defocus_waves=0.0,
        coma_waves=0.0,
        astigmatism_waves=0.0,
        field_curvature_waves=0.0,
        obstruction=obstruction,
        field_nodes=1,
    )


def _first_minimum(node, lam_f_px: float, lo: float, hi: float) -> float:
    def profile(r):
        return float(node.intensity_grid([r], [0.0])[0, 0])

    res = optimize.minimize_scalar(
        profile, bounds=(lo * lam_f_px, hi * lam_f_px), method="bounded", options={"xatol": 1e-8}
    )
    return res.x / lam_f_px


@pytest.mark.parametrize("obstruction", [0.0, 0.3])
def test_airy_core_first_zero(obstruction):
    psf = _airy(obstruction)
    lam_f = float(psf.lam_f_px()[0])
    node = psf.node()
    r0 = _first_minimum(node, lam_f, 0.9, 1.4)
    if obstruction == 0:
        ref = FIRST_ZERO  # 1.2197 lambda N (= 1.22 lambda f / D)
    else:
        # Annulus: the amplitude is J1(v)/v - eps^2 J1(eps v)/(eps v), zero where
        # J1(v) = eps J1(eps v) (Mahajan 1998), v = pi r / (lambda N).
        eps = obstruction
        root = optimize.brentq(lambda v: special.j1(v) - eps * special.j1(eps * v), 2.5, 3.9)
        ref = root / math.pi
    # The pupil is sampled with >= 128 samples across; its area-weighted edge
    # leaves a scale error of order 1 / 128^2: 1e-4 is ~10x that margin.
    assert r0 == pytest.approx(ref, rel=1e-4)


@pytest.mark.parametrize("obstruction", [0.0, 0.3])
def test_peak_and_encircled_energy_match_analytic(obstruction):
    psf = _airy(obstruction)
    lam_f = float(psf.lam_f_px()[0])
    node = psf.node()
    eps = obstruction
    # Flux normalisation: a unit-flux annular pupil's peak is pi (1 - eps^2) / (4 (lambda N)^2).
    peak = float(node.intensity_grid([0.0], [0.0])[0, 0])
    assert peak == pytest.approx(math.pi * (1 - eps**2) / (4 * lam_f**2), rel=1e-6)

    def ee_analytic(v):
        # Encircled energy of an annulus (Mahajan 1998, eq. for EE(r; eps)).
        full = 1 - special.j0(v) ** 2 - special.j1(v) ** 2
        if eps == 0:
            return full
        inner = 1 - special.j0(eps * v) ** 2 - special.j1(eps * v) ** 2
        cross = integrate.quad(lambda t: special.j1(t) * special.j1(eps * t) / t, 0, v, limit=400)[
            0
        ]
        return (full + eps**2 * inner - 4 * eps * cross) / (1 - eps**2)

    radii = np.array([0.5, 1.0, 1.22, 1.6, 2.23, 3.0, 5.0, 10.0]) * lam_f
    ee = node.encircled_energy(radii)
    ref = np.array([ee_analytic(math.pi * r / lam_f) for r in radii])
    assert np.all(np.abs(ee - ref) <= 0.01 * ref)  # the 1 %


@pytest.mark.parametrize(("obstruction", "defocus"), [(0.0, 0.0), (0.3, 2.0)])
def test_effective_psf_is_the_pixel_integral(obstruction, defocus):
    psf = _airy(obstruction).replace(defocus_waves=defocus)
    node = psf.node()
    os_ = psf.oversampling
    half = 3 * os_
    eff = node.effective_psf(half)
    # Independent: Gauss-Legendre quadrature of the intensity over each pixel
    # (the intensity is band-limited at 1/(lambda N) = 2 cycles/px: 48 nodes
    # are exact to rounding).
    nodes, weights = np.polynomial.legendre.leggauss(48)
    for ix, iy in [(0, 0), (3, 2), (8, -5), (-13, 7), (24, 24)]:
        cx, cy = ix / os_, iy / os_
        inten = node.intensity_grid(cx + 0.5 * nodes, cy + 0.5 * nodes)
        ref = 0.25 * float((weights[:, None] * weights[None, :] * inten).sum())
        assert abs(eff[half + iy, half + ix] - ref) <= 1e-6 * eff.max()


def test_renderer_stamps_hold_the_sampled_flux(seed_camera):
    # Field-dependent default optics bound to the seed camera: every drawn
    # stamp holds the flux of its nodes (the stamps are cropped at >= 99.5 %
    # of the flux).  The crop's square edge is not band-limited, so the sum
    # over a pixel lattice varies with the sub-pixel phase by ~1e-4: bounded
    # at 5e-4, a tenth of the flux the crop leaves out.
    sampled = OpticalPSF().for_camera(seed_camera)
    assert np.all(sampled.flux >= 0.995) and np.all(sampled.flux <= 1.0)
    rng = np.random.default_rng(3)
    n = 12
    x = 30 + rng.uniform(-0.5, 0.5, n)
    y = 30 + rng.uniform(-0.5, 0.5, n)
    from startrack.render.psf import FieldPositions

    angle = np.zeros(n)
    field = FieldPositions(angle, angle, angle, x, y)
    stamps = sampled.draw(
        x, y, x0_px=np.zeros(n, int), y0_px=np.zeros(n, int), nx=61, ny=61, field=field
    )
    centre = sampled.flux.reshape(sampled.shape_nodes)[2, 2]
    assert np.all(np.abs(stamps.sum(axis=(1, 2)) - centre) <= 5e-4)


def test_optical_psf_renders_and_grows_off_axis(seed_camera):
    renderer = Renderer(seed_camera, RenderConfig(psf=OpticalPSF()))
    frame = renderer.render((10.0, 20.0, 0.0), rng=1)
    stars = frame.stars
    assert len(stars) > 50
    width = np.asarray(stars["psf_width_px"])
    angle = np.asarray(stars["field_angle_deg"])
    # Field curvature and astigmatism (W220, W222 ~ |H|^2) broaden the spot off axis.
    assert np.corrcoef(angle, width)[0, 1] > 0.9


def test_optical_psf_bad_parameters():
    with pytest.raises(ConfigError, match="obstruction"):
        OpticalPSF(obstruction=1.0)
    with pytest.raises(ConfigError, match="band_nm"):
        OpticalPSF(band_nm=(900.0, 400.0))
    with pytest.raises(ConfigError, match="pitch_um and f_number"):
        OpticalPSF(
            field_nodes=1, coma_waves=0, astigmatism_waves=0, field_curvature_waves=0
        ).grid()


def test_general_crb_matches_the_gaussian_bound():
    # The general-PSF bound (drawn stamps, numerical derivatives) against the
    # centroid package's Gaussian bound (analytic erf derivatives), same model.
    from startrack.centroid import crb_position
    from startrack.render import GaussianPSF
    from startrack.render.psf.crb import crb_position_psf

    phase = np.array([0.0, 0.17, -0.31, 0.5])
    for sigma, flux in ((0.7, 500.0), (1.3, 20000.0)):
        sx, sy = crb_position_psf(
            GaussianPSF(sigma_px=sigma),
            flux,
            20.0,
            5.0,
            x_px=10 + phase,
            y_px=20 - phase,
            half_px=8,
        )
        ref_x, ref_y = crb_position(
            flux, sigma, 20.0, 5.0, x_px=phase, y_px=-phase, half_px=8, fit_width=False
        )
        np.testing.assert_allclose(sx, ref_x, rtol=1e-5)
        np.testing.assert_allclose(sy, ref_y, rtol=1e-5)


def test_moon_disk_is_blurred_by_the_bound_optical_psf(seed_camera):
    # The Moon's disk is convolved with the renderer's PSF bound to the camera
    # (an unbound OpticalPSF has no field radius): flux kept, shape changed.
    import dataclasses

    from startrack.catalog import vectors_to_radec
    from startrack.render import Detector, GaussianPSF
    from startrack.render.environment import Environment
    from startrack.sky import Observer
    from startrack.sky.body_states import frame_bodies

    observer = Observer(time="2026-01-10T00:00:00")
    ra, dec = np.degrees(vectors_to_radec(frame_bodies(observer).direction("moon")))
    cfg = RenderConfig(
        psf=OpticalPSF(),
        detector=Detector.ideal(),
        environment=Environment(stray_light=False, earthshine=False),
        mag_limit_mag=-30.0,  # the Moon alone
    )
    att = (float(ra), float(dec), 0.0)
    optical = Renderer(seed_camera, cfg).render(att, observer=observer).image
    gauss_cfg = dataclasses.replace(cfg, psf=GaussianPSF())
    gauss = Renderer(seed_camera, gauss_cfg).render(att, observer=observer).image
    assert float(optical.sum()) == pytest.approx(float(gauss.sum()), rel=1e-4)
    assert np.max(np.abs(optical - gauss)) > 1e-3 * float(optical.max())
