"""Determinism, speed for other stages, bad input, and the ``startrack render`` CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from startrack.cli.main import main
from startrack.errors import AttitudeError, ConfigError
from startrack.frames import read_frame, write_frame
from startrack.render import Detector, render_frame


@pytest.mark.parametrize("fmt", ["fits", "png", "tiff", "exr", "npz"])
def test_same_seed_same_bytes_other_seed_other_noise(seed_camera, catalog, tmp_path, fmt):
    a = render_frame(seed_camera, (300.0, 10.0, 5.0), catalog=catalog, rng=11)
    b = render_frame(seed_camera, (300.0, 10.0, 5.0), catalog=catalog, rng=11)
    c = render_frame(seed_camera, (300.0, 10.0, 5.0), catalog=catalog, rng=12)
    assert a.image.tobytes() == b.image.tobytes()
    assert a.image.tobytes() != c.image.tobytes()
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    pa = write_frame(a, tmp_path / "a" / f"f.{fmt}")
    pb = write_frame(b, tmp_path / "b" / f"f.{fmt}")
    assert pa.read_bytes() == pb.read_bytes()
    assert (tmp_path / "a" / "f.json").read_bytes() == (tmp_path / "b" / "f.json").read_bytes()


def test_generator_and_int_seeds_agree(seed_camera, catalog):
    a = render_frame(seed_camera, (1.0, 2.0, 3.0), catalog=catalog, rng=5)
    b = render_frame(seed_camera, (1.0, 2.0, 3.0), catalog=catalog, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a.image, b.image)


def test_default_scene_is_the_catalog_inside_the_field(seed_camera, catalog):
    # Independent reference: astropy's FITS TAN projection of the catalog
    # (the seed camera is a pinhole without distortion, i.e. exactly TAN).
    # Conventions: at roll 0, +x is west and +y south; the scale at the
    # principal point is pitch / f rad per pixel.
    from astropy.wcs import WCS

    ra_deg, dec_deg = 10.0, 60.0
    f = render_frame(seed_camera, (ra_deg, dec_deg, 0.0), catalog=catalog, noiseless=True)
    w, h = seed_camera.width_px, seed_camera.height_px
    scale_deg = math.degrees(seed_camera.pitch_mm / seed_camera.f_mm)
    wcs = WCS(naxis=2)
    wcs.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    wcs.wcs.crval = [ra_deg, dec_deg]
    wcs.wcs.crpix = [
        (w - 1) / 2 + seed_camera.x0_mm / seed_camera.pitch_mm + 1,  # FITS is 1-based
        (h - 1) / 2 + seed_camera.y0_mm / seed_camera.pitch_mm + 1,
    ]
    wcs.wcs.cd = [[-scale_deg, 0.0], [0.0, -scale_deg]]
    ra, dec = np.degrees(catalog.ra_rad), np.degrees(catalog.dec_rad)
    bore = np.array(
        [math.cos(math.radians(dec_deg)) * math.cos(math.radians(ra_deg)),
         math.cos(math.radians(dec_deg)) * math.sin(math.radians(ra_deg)),
         math.sin(math.radians(dec_deg))]
    )  # fmt: skip
    front = catalog.vectors @ bore > 0.5  # TAN holds on the front hemisphere
    x, y = wcs.all_world2pix(ra[front], dec[front], 0)
    hip, mag = catalog.hip[front], catalog.mag[front]
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5) & (mag <= 8.0)
    # Stars within 0.01 px of an edge could fall either way: left out of both sets.
    edge = np.min(np.abs([x + 0.5, x - (w - 0.5), y + 0.5, y - (h - 0.5)]), axis=0) < 0.01
    drawn = f.stars[f.stars["in_frame"]]
    assert set(drawn["hip"]) - set(hip[edge]) == set(hip[inside & ~edge])
    assert len(drawn) > 100  # the test has stars to count: Hp <= 8 over 20 x 20 deg
    # Same positions as astropy's projection.
    at = {int(k): i for i, k in enumerate(hip)}
    k = np.array([at[int(v)] for v in drawn["hip"]])
    assert np.max(np.hypot(drawn["x_px"] - x[k], drawn["y_px"] - y[k])) < 1e-6
    assert list(f.stars["mag"]) == sorted(f.stars["mag"])


def test_bad_input_is_a_clear_error(seed_camera, catalog):
    with pytest.raises(AttitudeError, match="finite"):
        render_frame(seed_camera, (float("nan"), 0.0, 0.0), catalog=catalog)
    nan_rot = Rotation.from_matrix(np.eye(3))
    with pytest.raises(AttitudeError):
        render_frame(seed_camera, (1.0, 2.0), catalog=catalog)
    with pytest.raises(ConfigError, match="exposure_s"):
        render_frame(seed_camera, nan_rot, catalog=catalog, exposure_s=-0.1)
    with pytest.raises(ConfigError, match="rate_deg_per_s"):
        render_frame(seed_camera, nan_rot, catalog=catalog, rate_deg_per_s=(1.0, np.inf, 0.0))
    with pytest.raises(ConfigError, match="adc_bits"):
        render_frame(seed_camera, nan_rot, catalog=catalog, detector=Detector(adc_bits=4))


def test_cli_render_writes_frame_sidecar_preview(tmp_path, capsys):
    out = tmp_path / "f.fits"
    code = main(
        [
            "render",
            "--ra-deg",
            "83.8",
            "--dec-deg",
            "-5.4",
            "--roll-deg",
            "20",
            "--seed",
            "3",
            "--rate-deg-per-s",
            "0.1",
            "0.0",
            "0.0",
            "--out",
            str(out),
            "--preview",
            str(tmp_path / "p.png"),
            "--json",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["out"] == str(out) and summary["n_in_frame"] > 100
    frame = read_frame(out)
    assert frame.image.shape == (1024, 1024) and len(frame.stars) == summary["n_stars"]
    assert (tmp_path / "f.json").is_file() and (tmp_path / "p.png").stat().st_size > 10_000
    assert frame.meta["rate_deg_per_s"] == pytest.approx([0.1, 0.0, 0.0])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--exposure-s", "-1"], "exposure_s"),
        (["--dec-deg", "95"], "dec_deg"),
        (["--out", "OUT/f.bmp"], "allowed"),
        (["--out", "OUT/missing/f.png"], "does not exist"),
        (["--ra-deg", "nan"], "finite"),
    ],
)
def test_cli_bad_input_exit_2_nothing_written(tmp_path, capsys, args, message):
    base = {"--ra-deg": "1", "--dec-deg": "2", "--roll-deg": "3", "--out": "OUT/f.png"}
    for flag, value in zip(args[::2], args[1::2], strict=True):
        base[flag] = value
    argv = ["render"]
    for flag, value in base.items():
        argv += [flag, value.replace("OUT", str(tmp_path))]
    with pytest.raises(SystemExit) if message == "finite" else _nullcontext() as exc:
        code = main(argv)
    if message == "finite":
        code = exc.value.code
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


class _nullcontext:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def test_pixels_do_not_depend_on_thread_count(seed_camera, catalog, monkeypatch):
    from startrack.render import readout

    images = []
    for threads in (1, 3):
        monkeypatch.setenv("STARTRACK_RENDER_THREADS", str(threads))
        monkeypatch.setattr(readout.os, "cpu_count", lambda: 4)
        assert readout.render_threads() == threads
        images.append(render_frame(seed_camera, (5.0, 5.0, 5.0), catalog=catalog, rng=9).image)
    np.testing.assert_array_equal(images[0], images[1])


def test_render_threads_setting_is_checked(monkeypatch):
    from startrack.render import readout

    monkeypatch.setenv("STARTRACK_RENDER_THREADS", "many")
    with pytest.raises(ConfigError, match="STARTRACK_RENDER_THREADS"):
        readout.render_threads()


def test_sensor_seed_is_separate_from_frame_rng(seed_camera, catalog):
    a = render_frame(seed_camera, (5.0, 5.0, 5.0), catalog=catalog, rng=1, sensor_seed=1)
    b = render_frame(seed_camera, (5.0, 5.0, 5.0), catalog=catalog, rng=1, sensor_seed=2)
    c = render_frame(seed_camera, (5.0, 5.0, 5.0), catalog=catalog, rng=1, sensor_seed=1)
    assert not np.array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.image, c.image)
    assert a.meta["sensor_seed"] == 1 and b.meta["sensor_seed"] == 2
