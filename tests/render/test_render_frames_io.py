"""Frame files: every format round-trips pixels and truth; FITS WCS; bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from astropy.coordinates import SkyCoord
from astropy.io import fits
from astropy.wcs import WCS

from startrack.camera import PolynomialCamera
from startrack.errors import FrameFormatError, FrameIOError
from startrack.frames import (
    STAR_COLUMNS,
    Frame,
    read_frame,
    sidecar_path,
    write_frame,
)
from startrack.render import Detector, render_frame

FORMATS = ["fits", "png", "tiff", "exr", "npz"]


@pytest.fixture(scope="module")
def frame(seed_camera, catalog):
    return render_frame(seed_camera, (83.8, -5.4, 30.0), catalog=catalog, rng=7)


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_pixels_and_truth(frame, tmp_path, fmt):
    path = write_frame(frame, tmp_path / f"frame.{fmt}")
    back = read_frame(path)
    assert back.image.dtype == frame.image.dtype
    np.testing.assert_array_equal(back.image, frame.image)
    assert back == frame  # sidecar-level equality: camera, attitude, stars, meta
    np.testing.assert_allclose(back.attitude.as_quat(), frame.attitude.as_quat(), rtol=0, atol=0)
    # The file alone (no sidecar) still carries the truth.
    sidecar_path(path).unlink()
    alone = read_frame(path)
    np.testing.assert_array_equal(alone.image, frame.image)
    assert alone.camera == frame.camera
    np.testing.assert_array_equal(alone.stars["hip"], frame.stars["hip"])
    np.testing.assert_allclose(alone.stars["x_px"], frame.stars["x_px"], rtol=1e-12)


@pytest.mark.parametrize("fmt", ["fits", "tiff", "exr", "npz"])
def test_float_electron_frames_round_trip(seed_camera, tmp_path, fmt, empty_catalog):
    f = render_frame(
        seed_camera,
        (10.0, 20.0, 0.0),
        catalog=empty_catalog,
        detector=Detector(adc_bits=None),
        rng=1,
    )
    assert f.units == "electron" and f.image.dtype == np.float32
    back = read_frame(write_frame(f, tmp_path / f"e.{fmt}"))
    np.testing.assert_array_equal(back.image, f.image)
    assert back.units == "electron"


def test_sidecar_layout_contract(frame, tmp_path):
    write_frame(frame, tmp_path / "f.png")
    data = json.loads((tmp_path / "f.json").read_text())
    for key in (
        "camera",
        "attitude",
        "exposure_s",
        "epoch_jyear",
        "gain_e_per_adu",
        "bias_adu",
        "stars",
    ):
        assert key in data
    assert set(data["attitude"]) >= {"ra_deg", "dec_deg", "roll_deg", "q_cam_from_icrs_xyzw"}
    assert data["camera"] == frame.camera.to_dict()
    assert set(data["stars"][0]) >= set(STAR_COLUMNS)
    assert data["attitude"]["ra_deg"] == pytest.approx(83.8)
    assert data["attitude"]["dec_deg"] == pytest.approx(-5.4)
    assert data["attitude"]["roll_deg"] == pytest.approx(30.0)
    assert len(data["stars"]) == len(frame.stars)


def test_plain_images_without_sidecar(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (20, 30), dtype=np.uint8)
    Image.fromarray(gray).save(tmp_path / "g.png")
    Image.fromarray(np.stack([gray] * 3, -1)).save(tmp_path / "c.jpg", quality=100)
    f = read_frame(tmp_path / "g.png")
    np.testing.assert_array_equal(f.image, gray)
    assert f.camera is None and f.stars is None and f.units == "adu"
    j = read_frame(tmp_path / "c.jpg")
    # Colour -> float32 luminance; a grey image in three channels comes back grey.
    assert j.image.shape == (20, 30) and j.image.dtype == np.float32
    assert np.abs(j.image - gray).max() <= 8  # JPEG is lossy


# ITU-R BT.709-6, item 3.2: Y = 0.2126 R + 0.7152 G + 0.0722 B (the published
# constants; skimage's 0.2125/0.7154/0.0721 round the primaries differently).
_BT709 = (0.2126, 0.7152, 0.0722)


@pytest.mark.parametrize("fmt", ["png", "tiff", "npz"])
def test_every_reader_turns_colour_grey_by_bt709(tmp_path, fmt):
    from PIL import Image

    # One pure channel per third of the image, 200 ADU: each third reads 200 w_c.
    rgb = np.zeros((6, 9, 3), np.uint8)
    for c in range(3):
        rgb[:, 3 * c : 3 * c + 3, c] = 200
    path = tmp_path / f"rgb.{fmt}"
    if fmt == "png":
        Image.fromarray(rgb).save(path)
    elif fmt == "tiff":
        import tifffile

        tifffile.imwrite(path, rgb, photometric="rgb")
    else:
        np.savez(path, image=rgb)
    img = read_frame(path).image
    assert img.shape == (6, 9)
    for c, weight in enumerate(_BT709):
        # 3e-4 of 200 ADU: the rounding of the constants, far below the 33-143 ADU
        # between these weights and the plain mean (66.7 ADU each).
        np.testing.assert_allclose(img[:, 3 * c : 3 * c + 3], 200 * weight, atol=0.06)


@pytest.mark.realsky
def test_real_camera_tiff(realsky_dir):
    tiffs = sorted(realsky_dir.glob("*.tif*"))
    if not tiffs:
        pytest.skip("no TIFF in realsky")
    f = read_frame(tiffs[0])
    assert f.image.ndim == 2 and f.image.dtype == np.uint16


def _polynomial_camera(seed_camera, *, surface: str, order: int = 3) -> PolynomialCamera:
    """Eq. (2) fitted to a distorted, tilted pinhole (what a ground calibration gives)."""
    truth = seed_camera.replace(k1_per_mm2=-2e-4, tilt_rad=0.01, tilt_azimuth_rad=0.5)
    g = np.linspace(-0.5, 1023.5, 33)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    v = truth.pixel_to_vector(x, y)
    return PolynomialCamera.fit(
        x, y, v, order=order, width_px=1024, height_px=1024, pitch_mm=0.015, surface=surface
    )


@pytest.fixture(scope="module")
def poly_frames(seed_camera, catalog):
    def frame(surface):
        cam = _polynomial_camera(seed_camera, surface=surface)
        return render_frame(cam, (120.0, -30.0, 10.0), catalog=catalog, rng=3)

    return {surface: frame(surface) for surface in ("direction", "tangent")}


@pytest.mark.parametrize(
    ("surface", "fmt"), [*(("direction", fmt) for fmt in FORMATS), ("tangent", "fits")]
)
def test_polynomial_camera_frames_round_trip(poly_frames, tmp_path, surface, fmt):
    f = poly_frames[surface]
    cam = f.camera
    path = write_frame(f, tmp_path / f"p.{fmt}")
    back = read_frame(path)
    assert back.camera == cam
    np.testing.assert_array_equal(back.image, f.image)
    np.testing.assert_array_equal(back.stars["x_px"], f.stars["x_px"])
    np.testing.assert_allclose(back.attitude.as_matrix(), f.attitude.as_matrix(), atol=1e-15)
    sidecar_path(path).unlink()
    assert read_frame(path).camera == cam  # the file alone
    if fmt == "fits":
        # Without the SIDECAR HDU the header's CAM cards (kx, ky as CAM KX <k>) still
        # describe it, to the 14-16 digits a header card holds: 1e-13 rad is 3e-7 px.
        with fits.open(path) as hdul:
            assert hdul[0].header["CAM MODEL"] == "polynomial"
            fits.HDUList([hdul[0], hdul["STARS"]]).writeto(tmp_path / "h.fits")
        header_cam = read_frame(tmp_path / "h.fits").camera
        assert header_cam.replace(kx=cam.kx, ky=cam.ky) == cam
        g = np.linspace(-0.5, 1023.5, 9)
        gx, gy = np.meshgrid(g, g)
        np.testing.assert_allclose(
            header_cam.pixel_to_vector(gx, gy), cam.pixel_to_vector(gx, gy), rtol=0, atol=1e-13
        )


@pytest.mark.parametrize("distortion", [False, True, "tilt", "direction", "tangent"])
def test_fits_wcs_maps_truth_to_catalog(seed_camera, catalog, tmp_path, distortion):
    cam = seed_camera
    if distortion in ("direction", "tangent"):
        cam = _polynomial_camera(seed_camera, surface=distortion)
    elif distortion:
        cam = cam.replace(k1_per_mm2=-2e-4, k2_per_mm4=3e-7, p1=2e-5, p2=-1e-5)
    if distortion == "tilt":
        cam = cam.replace(tilt_rad=0.01, tilt_azimuth_rad=0.5, rotation_rad=0.003)
    f = render_frame(cam, (250.0, 48.0, -70.0), catalog=catalog, noiseless=True)
    path = write_frame(f, tmp_path / "w.fits")
    with fits.open(path) as hdul:
        header = hdul[0].header
        stars = hdul["STARS"].data
        # FITS is 1-based: CRPIX is the principal point + 1.
        assert header["CRPIX1"] == pytest.approx(cam.principal_point_px[0] + 1)
        assert header["CRPIX2"] == pytest.approx(cam.principal_point_px[1] + 1)
        assert header["EXPTIME"] == pytest.approx(0.1)
        assert "DATE-OBS" in header
        assert ("SIP" in header["CTYPE1"]) == bool(distortion)
        wcs = WCS(header)
    inside = stars["in_frame"]
    assert inside.sum() > 100
    ra, dec = wcs.all_pix2world(stars["x_px"][inside], stars["y_px"][inside], 0)
    truth = SkyCoord(stars["ra_deg"][inside], stars["dec_deg"][inside], unit="deg")
    sep = SkyCoord(ra, dec, unit="deg").separation(truth).arcsec
    assert sep.max() < 1.0
    # And the truth positions are the catalog's at the epoch (independent check).
    cat = catalog[catalog.index_of(stars["hip"][inside])]
    ref = SkyCoord(np.degrees(cat.ra_rad), np.degrees(cat.dec_rad), unit="deg")
    assert SkyCoord(ra, dec, unit="deg").separation(ref).arcsec.max() < 1.0


def test_unknown_format_and_unwritable_path_leave_nothing(frame, tmp_path):
    with pytest.raises(FrameFormatError, match="allowed"):
        write_frame(frame, tmp_path / "f.bmp")
    with pytest.raises(FrameFormatError, match="allowed"):
        write_frame(frame, tmp_path / "f.png", format="gif")
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(FrameIOError, match="does not exist"):
        write_frame(frame, blocker / "f.fits")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]


def test_failed_write_leaves_nothing_and_keeps_old_file(frame, tmp_path):
    good = write_frame(frame, tmp_path / "f.png")
    before = good.read_bytes()
    bad = frame.replace(image=frame.image.astype(np.float32), units="electron")
    with pytest.raises(FrameFormatError, match="PNG"):
        write_frame(bad, good)
    assert good.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json", "f.png"]


def test_frame_validation():
    with pytest.raises(FrameFormatError, match="2-D"):
        Frame(image=np.zeros((2, 2, 2)))
    with pytest.raises(FrameFormatError, match="units"):
        Frame(image=np.zeros((2, 2)), units="photons")
    with pytest.raises(FrameFormatError, match="exposure_s"):
        Frame(image=np.zeros((2, 2)), exposure_s=-1.0)


def test_read_errors(tmp_path):
    with pytest.raises(FrameIOError, match="not found"):
        read_frame(tmp_path / "missing.fits")
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(FrameFormatError, match="allowed"):
        read_frame(tmp_path / "x.txt")
    (tmp_path / "bad.fits").write_bytes(b"not a fits file at all" * 10)
    with pytest.raises((FrameFormatError, FrameIOError)):
        read_frame(tmp_path / "bad.fits")
