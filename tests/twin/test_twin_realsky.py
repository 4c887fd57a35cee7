"""Digital twins of the 8 ESA frames (../shared/realsky): the issue's must-show numbers.

Each frame's twin (camera from ``calibrate sky`` on the 8 frames, gain by
photon transfer over them) is measured as the frame is; the references are
the frame's own measurements.  The issue asks: detected stars within 15 %,
zero point within 0.2 mag, PSF FWHM within 10 %, background level and noise
within 10 %.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytestmark = [pytest.mark.realsky, pytest.mark.xdist_group("twin_realsky")]

NOMINAL = """model = "pinhole-radial"
width_px = 1024
height_px = 768
pitch_mm = 0.0069
f_mm = 35.0
"""
#: Fields this close to the galactic plane, deg: there Hipparcos's survey limit is lowest
#: and most of the twin's detected stars beyond it are the faint-star model's.
MILKY_WAY_B_DEG = 10.0


@pytest.fixture(scope="module")
def esa_twins(realsky_dir):
    """The calibrated camera, photon transfer, and a twin of each frame (library API)."""
    from startrack.calibrate.sky import calibrate_sky, load_sky_frames
    from startrack.camera import Camera
    from startrack.frames import read_frame
    from startrack.twin import digital_twin, photon_transfer_of_images

    paths = sorted(realsky_dir.glob("*.tiff"))
    nominal = Camera(width_px=1024, height_px=768, pitch_mm=0.0069, f_mm=35.0)
    camera = calibrate_sky(load_sky_frames(paths, nominal), nominal).camera
    frames = [read_frame(p) for p in paths]
    ptc = photon_transfer_of_images([f.image for f in frames])
    twins = [
        digital_twin(f, camera, photon_transfer=ptc, name=p.name)
        for p, f in zip(paths, frames, strict=True)
    ]
    return camera, ptc, twins


@pytest.fixture(scope="module")
def esa_model_twins(realsky_dir, esa_twins):
    """A twin of each frame with the statistical faint stars (``faint_source="model"``)."""
    from startrack.frames import read_frame
    from startrack.twin import TwinConfig, digital_twin

    camera, ptc, _ = esa_twins
    config = TwinConfig(faint_source="model")
    return [
        digital_twin(read_frame(p), camera, photon_transfer=ptc, config=config, name=p.name)
        for p in sorted(realsky_dir.glob("*.tiff"))
    ]


def test_photon_transfer_of_the_esa_frames(esa_twins):
    """The 8 backgrounds (2000-6400 ADU) lie on one line var = c0 + level / g."""
    _, ptc, _ = esa_twins
    assert ptc.n_frames == 8
    # 16-bit values of a 12-bit ADC (steps of 16 ADU): 0.17 e-/ADU is 2.7 e- per 12-bit step.
    assert 0.1 < ptc.gain_e_per_adu < 0.3
    assert ptc.gain_sigma_e_per_adu < 0.02 * ptc.gain_e_per_adu


def test_twin_photometry_psf_and_background(esa_twins):
    """Zero point within 0.2 mag, FWHM within 10 %, background level and noise within 10 %."""
    _, _, twins = esa_twins
    for twin in twins:
        c = twin.comparison()
        assert abs(c["zero_point_mag"]["difference"]) < 0.2, twin.name
        assert abs(c["fwhm_px"]["relative"]) < 0.10, twin.name
        assert abs(c["background_adu"]["relative"]) < 0.10, twin.name
        assert abs(c["noise_adu"]["relative"]) < 0.10, twin.name
        # The colour term is rendered too: the twin's comes back within 0.15 mag/mag
        # (each is fitted to 20-150 stars to +-0.02-0.05).
        assert abs(c["colour_term"]["difference"]) < 0.15, twin.name
        # A silicon sensor is redder than Hp: red stars give more electrons (c < 0).
        assert twin.real.zero_point.colour_term < -0.1, twin.name
        # The frame's photometry is a fit over tens of stars, not a guess.
        assert twin.real.zero_point.n_stars >= 20, twin.name
        assert twin.real.zero_point.zero_point_sigma_mag < 0.05, twin.name


def _galactic_latitude_deg(twin) -> float:
    from astropy import units as u
    from astropy.coordinates import SkyCoord

    ident = twin.real.identification
    return float(SkyCoord(ra=ident.ra_deg * u.deg, dec=ident.dec_deg * u.deg).galactic.b.deg)


def test_twin_detected_counts_all_within_15_percent(esa_twins):
    """The default twin (the frame's own stars beyond the catalog): every frame within 15 %.

    The twin copies the frame's detections that match no catalog star; its
    count then tests the rendering and detection chain.  Over seeds 0-9 the
    twin's count scatters by 1.4-4.5 % a frame (the near-threshold stars'
    noise) about a median 4-10 % short (copies of stars detected near the
    threshold are detected again only 56-89 % of the time, docs/twin.md): 78
    of the 80 frame-seeds are within 15 % (Alt40 Azi-135 seed 8 at -16.5 %,
    Alt60 Azi-135 seed 6 at -15.8 %; 8 of 10 seeds have all 8).  The test's
    seed is fixed (0): it is deterministic.
    """
    _, _, twins = esa_twins
    for twin in twins:
        assert twin.faint_source == "frame"
        # Copied: the frame's unmatched detections off the catalog's stars, no more.
        assert 0 <= twin.n_faint_stars <= twin.real.n_detected - twin.real.n_identified
    rel = np.array([t.comparison()["n_detected"]["relative"] for t in twins])
    assert np.all(np.abs(rel) < 0.15), np.round(rel, 3)


def test_twin_detected_counts_model(esa_model_twins):
    """The statistical faint stars: within 15 % (plus 3 sigma of the draw), and together.

    The faint stars follow Hipparcos's survey limit at each field's latitude
    and colour (docs/twin.md).  Such a twin is one draw of its noise, its
    faint stars' positions and the rounding of their numbers: its count
    scatters by 2-6 % between seeds, so a single frame is held to 15 % plus
    3 sigma of sqrt(N_twin), and the 8 frames together (~1300 stars, 3 %
    scatter), and the three within 10 deg of the galactic plane together
    (~700 stars, 4 %), to 15 % flat.  The model's numbers are 1.35-1.5x short
    of the frames' own non-catalog detections in the plane: its fields there
    are 9-13 % short (median over seeds 0-9).
    """
    real_all = twin_all = real_plane = twin_plane = 0.0
    for twin in esa_model_twins:
        assert twin.faint_source == "model"
        counts = twin.comparison()["n_detected"]
        poisson = np.sqrt(max(counts["twin"], 1.0)) / counts["real"]
        assert abs(counts["relative"]) < 0.15 + 3.0 * poisson, (twin.name, counts)
        assert twin.n_faint_stars > 0
        faint = twin.faint_stars
        assert faint.galactic_b_deg == pytest.approx(_galactic_latitude_deg(twin), abs=0.5)
        real_all += counts["real"]
        twin_all += counts["twin"]
        if abs(faint.galactic_b_deg) < MILKY_WAY_B_DEG:
            real_plane += counts["real"]
            twin_plane += counts["twin"]
    assert real_plane > 0
    assert abs(twin_all / real_all - 1.0) < 0.15, (twin_all, real_all)
    assert abs(twin_plane / real_plane - 1.0) < 0.15, (twin_plane, real_plane)


def test_twin_tuning_does_not_depend_on_the_seed(realsky_dir, esa_twins):
    """The rendered PSF width and zero point are tuned on a noise of their own.

    On Alt40 Azi-45 (19 PSF stars, a median FWHM good to ~5 %) the tuning on
    each seed's own noise rendered zero points 0.125 mag apart for seeds 0
    and 1, and 45 or 53 detected stars of the frame's 46 (docs/twin.md).
    """
    from startrack.frames import read_frame
    from startrack.twin import TwinConfig, digital_twin

    camera, ptc, twins = esa_twins
    path = sorted(realsky_dir.glob("*Alt40_Azi-45_*.tiff"))[0]
    first = next(t for t in twins if t.name == path.name)
    # The tuning acts here: the undersampled Gaussian's centroider flux is ~8 % high.
    assert abs(first.rendered_zero_point_mag - first.real.zero_point.zero_point_mag) > 0.05
    other = digital_twin(
        read_frame(path), camera, photon_transfer=ptc, config=TwinConfig(seed=1), name=path.name
    )
    assert other.rendered_zero_point_mag == first.rendered_zero_point_mag
    assert other.psf == first.psf
    assert not np.array_equal(other.twin_frame.image, first.twin_frame.image)


def test_twin_cli_writes_fits_png_json(realsky_dir, tmp_path, esa_twins):
    """``startrack twin`` on one frame: twin.fits (the frame's size), comparison.png, JSON keys."""
    import contextlib
    import io

    from astropy.io import fits

    from startrack.cli.main import main

    camera, _, _ = esa_twins
    camera.to_toml(tmp_path / "cal.toml")
    frame = sorted(realsky_dir.glob("*Alt60_Azi45*.tiff"))[0]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(
            [
                "twin", str(frame),
                "--camera", str(tmp_path / "cal.toml"),
                "--photon-transfer", *map(str, sorted(realsky_dir.glob("*.tiff"))),
                "--out", str(tmp_path / "out"),
                "--json",
            ]
        )  # fmt: skip
    assert code == 0
    d = json.loads(buf.getvalue())
    for key in ("sensor", "photometry", "psf", "attitude", "real", "twin", "comparison"):
        assert key in d
    assert d["sensor"]["gain_source"] == "photon transfer"
    assert set(d["comparison"]) == {
        "n_detected", "zero_point_mag", "colour_term", "fwhm_px", "background_adu", "noise_adu"
    }  # fmt: skip
    data = fits.getdata(tmp_path / "out" / "twin.fits")
    assert data.shape == (768, 1024)
    # The twin's truth sidecar (twin.json) stays beside it: it reads back as a frame.
    from startrack.frames import read_frame

    back = read_frame(tmp_path / "out" / "twin.fits")
    assert back.stars is not None and len(back.stars) > 100
    assert (tmp_path / "out" / "comparison.png").stat().st_size > 50_000
    on_disk = json.loads((tmp_path / "out" / "comparison.json").read_text())
    assert on_disk["comparison"] == d["comparison"]
