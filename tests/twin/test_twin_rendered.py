"""The twin of a rendered frame recovers the parameters the frame was rendered with.

A "real" frame is rendered with a known detector (gain, bias, read noise,
sky, vignetting), photometry and Gaussian PSF; its twin must find them
again.  The references are those rendering parameters.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.render import GaussianPSF, Photometry, RenderConfig, Renderer
from startrack.render.fixed_pattern import relative_illumination
from startrack.twin import TwinConfig, digital_twin

GAIN, BIAS, READ_E, SKY_E_PER_S = 2.0, 100.0, 5.0, 2000.0
VIGNETTING = (-0.25, 0.0)
SIGMA_PX = 1.0
EXPOSURE_S = 0.2
ATTITUDE = (83.8, -5.4, 20.0)  # Orion: bright and faint stars


def _detector(make, camera, *, vignetting=()):
    """The "real" frames' detector (``known_detector`` of conftest.py) of this module's values."""
    return make(
        camera, gain=GAIN, bias=BIAS, read_e=READ_E, sky_e_per_s=SKY_E_PER_S, vignetting=vignetting
    )


@pytest.fixture(scope="module")
def rendered(seed_camera, known_detector):
    det = _detector(known_detector, seed_camera, vignetting=VIGNETTING)
    config = RenderConfig(
        exposure_s=EXPOSURE_S,
        mag_limit_mag=12.0,
        psf=GaussianPSF(sigma_px=SIGMA_PX),
        detector=det,
        photometry=Photometry(colour=False),
    )
    frame = Renderer(seed_camera, config).render(ATTITUDE, rng=4)
    twin = digital_twin(
        frame, seed_camera, config=TwinConfig(bias_adu=BIAS, faint_stars=False), name="rendered"
    )
    return frame, twin


def test_sensor_recovered(rendered):
    """Gain from the frame, read noise from the background variance, vignetting from its shape."""
    _, twin = rendered
    assert twin.gain_source == "frame"
    assert twin.noise.gain_e_per_adu == GAIN
    # var = (sky e + read^2) / g^2: read noise is its small part.  1 % of the variance
    # (the light of the faint stars between the detected ones, quantisation) is
    # 0.4 e- of read noise under this 400 e- sky.
    assert twin.noise.read_noise_e == pytest.approx(READ_E, rel=0.12)
    shape = (1024, 1024)
    fitted = relative_illumination(shape, twin.background_shape.vignetting)
    assert np.max(np.abs(fitted / relative_illumination(shape, VIGNETTING) - 1.0)) < 0.01
    assert twin.background_shape.sky_adu == pytest.approx(
        SKY_E_PER_S * EXPOSURE_S / GAIN, rel=0.01
    )


def test_photometry_and_psf_recovered(rendered, seed_camera):
    """The twin renders with the frame's zero point and PSF width.

    True zero point: a magnitude ``ZP`` star gives 1 ADU, so ``ZP = 2.5 log10(e(0) / g)``
    with ``e(0)`` the photometry's electrons of a magnitude-0 star.
    """
    _, twin = rendered
    e0 = float(
        Photometry(colour=False).electrons(0.0, f_mm=seed_camera.f_mm, exposure_s=EXPOSURE_S)
    )
    zp_true = 2.5 * math.log10(e0 / GAIN)
    zp = twin.real.zero_point
    # Colour-free photometry: no colour term (within 4 sigma).
    assert abs(zp.colour_term) < 4 * zp.colour_term_sigma + 0.01
    # The centroider's flux of a sigma = 1 px star is biased by a few percent;
    # the twin, measured the same way, renders with the true zero point.
    assert twin.rendered_zero_point_mag == pytest.approx(zp_true, abs=0.03)
    assert twin.psf.sigma_px == pytest.approx(SIGMA_PX, rel=0.05)
    assert twin.psf.field_slope_px_per_deg < 0.02


def test_twin_measures_like_the_frame(rendered):
    _, twin = rendered
    c = twin.comparison()
    # Same stars, independent noise: the detected counts agree to a few stars.
    n = c["n_detected"]["real"]
    assert abs(c["n_detected"]["twin"] - n) <= 3 * math.sqrt(0.1 * n) + 2
    assert abs(c["zero_point_mag"]["difference"]) < 0.03
    assert abs(c["fwhm_px"]["relative"]) < 0.03
    assert abs(c["background_adu"]["relative"]) < 0.005
    assert abs(c["noise_adu"]["relative"]) < 0.02


def test_twin_cli_renders_with_a_fitted_psf_file(seed_camera, known_detector, tmp_path, capsys):
    """``startrack psf fit FRAME`` then ``startrack twin FRAME --psf psf.fits``.

    The frame's stars are Moffats (beta 3): the centroider's flux of them is
    13 % (0.13 mag) short of their total, so the frame's measured zero point is
    0.13 mag below the truth.  A twin rendered with the frame's own PSF needs
    no width tuning (none is done for a given PSF) and renders the true zero
    point, to the fitted PSF's flux normalisation (measured +0.034 mag: the
    31 px cutout's wing pedestal, docs/twin.md).
    """
    import json

    from startrack.cli.main import main
    from startrack.frames import write_frame
    from startrack.render import MoffatPSF

    det = _detector(known_detector, seed_camera)
    config = RenderConfig(
        exposure_s=EXPOSURE_S,
        mag_limit_mag=12.0,
        psf=MoffatPSF(fwhm_px=2.8, beta=3.0),
        detector=det,
        photometry=Photometry(colour=False),
    )
    frame_path = write_frame(
        Renderer(seed_camera, config).render(ATTITUDE, rng=5), tmp_path / "frame.fits"
    )
    psf_path = tmp_path / "psf.fits"
    fit = ["psf", "fit", str(frame_path), "--out", str(psf_path), "--no-progress"]
    assert main(fit) == 0
    capsys.readouterr()
    common = ["twin", str(frame_path), "--camera", "seed", "--bias-adu", str(BIAS)]
    common += ["--no-faint-stars", "--json"]
    code = main([*common, "--psf", str(psf_path), "--out", str(tmp_path / "out")])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    assert str(psf_path) in d["psf"] and (tmp_path / "out" / "twin.fits").is_file()
    e0 = float(
        Photometry(colour=False).electrons(0.0, f_mm=seed_camera.f_mm, exposure_s=EXPOSURE_S)
    )
    zp_true = 2.5 * math.log10(e0 / GAIN)
    # Widths agree to the ~1 % scatter of a median over ~100 stars (3 sigma).
    assert abs(d["comparison"]["fwhm_px"]["relative"]) < 0.03
    # The measured zero point is biased by the Moffat's wings; the rendered one
    # is not, to the fitted PSF's normalisation (a few percent of its flux).
    assert abs(d["photometry"]["zero_point_mag"] - zp_true) > 0.1
    assert d["rendered_zero_point_mag"] == pytest.approx(zp_true, abs=0.05)
