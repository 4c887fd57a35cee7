"""Source specs, the directory source (with dark/flat) and the simulated source."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from startrack.camera import Camera
from startrack.errors import ConfigError, FrameIOError
from startrack.frames import Frame, write_frame
from startrack.hardware import (
    DirectorySource,
    FrameSource,
    SimulatedSource,
    open_source,
    parse_source_spec,
)
from startrack.hardware.simulated import AttitudeProfile


def test_spec_parsing():
    assert parse_source_spec("sim").kind == "sim"
    spec = parse_source_spec("sim?profile=random&count=3")
    assert (spec.kind, dict(spec.options)) == ("sim", {"profile": "random", "count": "3"})
    spec = parse_source_spec("serial:/dev/ttyUSB0?baud=921600")
    assert (spec.kind, spec.target, dict(spec.options)) == (
        "serial",
        "/dev/ttyUSB0",
        {"baud": "921600"},
    )
    assert parse_source_spec("serial:socket://localhost:7000").target == "socket://localhost:7000"
    assert parse_source_spec("dir:/data/night 1?dark=d.fits").target == "/data/night 1"


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("webcam:0", "unknown source spec 'webcam:0'; allowed: sim, dir:PATH, serial:DEVICE"),
        ("", "empty source spec"),
        ("serial:", "names no device"),
        (
            "sim?colour=red",
            r"unknown option.*colour.*allowed: attitudes, count, dec_deg.*"
            r"or a render setting \(adc_bits",
        ),
        ("sim?count=x", "bad value 'x' for option 'count'"),
        ("sim?profile=spin", "profile 'spin' unknown; allowed: random, fixed, slew, table"),
        ("sim?profile=random&ra_deg=10", "profile=random takes no ra_deg"),
        ("sim?profile=fixed&rate_deg_per_s=0,0,1", "profile=fixed takes no rate_deg_per_s"),
        ("sim?profile=table", "attitudes=FILE goes with profile=table"),
        ("sim?rate_deg_per_s=0,0,1&rate_x_deg_per_s=2", "smears frames without moving them"),
        ("sim?read_noise=3", r"unknown option\(s\) read_noise"),
    ],
)
def test_bad_specs_are_one_line_errors(spec, match):
    with pytest.raises(ConfigError, match=match):
        open_source(spec)


def _frame(value, shape=(6, 8), **kw):
    return Frame(image=np.full(shape, value, dtype=np.uint16), **kw)


def test_directory_natural_order_formats_and_metadata(tmp_path):
    # f2 < f10 in natural order; one file per writable format family.
    names = ["f10.fits", "f2.png", "f1.tiff", "f3.npz"]
    for i, name in enumerate(names):
        write_frame(_frame(100 + i, exposure_s=0.25), tmp_path / name, sidecar=False)
    # A plain (non-startrack) JSON sidecar with metadata from the camera software.
    (tmp_path / "f2.json").write_text(
        json.dumps({"timestamp": "2024-03-01T10:00:00Z", "temperature_c": -10.5})
    )
    (tmp_path / "notes.txt").write_text("ignored")
    with DirectorySource(tmp_path) as src:
        assert isinstance(src, FrameSource)
        assert len(src) == 4
        frames = list(src)
    assert [f.meta["path"].rsplit("/", 1)[1] for f in frames] == [
        "f1.tiff",
        "f2.png",
        "f3.npz",
        "f10.fits",
    ]
    assert [int(f.image[0, 0]) for f in frames] == [102, 101, 103, 100]
    assert frames[3].exposure_s == 0.25  # from the FITS header
    assert frames[1].timestamp == "2024-03-01T10:00:00Z"
    assert frames[1].meta["temperature_c"] == -10.5
    # J2024.16...: 2024-03-01T10:00Z is 60.4167 days after 2024-01-01T00:00Z.
    jd = 2460371.0 - 0.5 + 10 / 24  # 2024-03-01T10:00 UTC
    assert frames[1].epoch_jyear == pytest.approx(2000 + (jd - 2451545.0) / 365.25, abs=1e-9)


def test_dark_and_flat_correction(tmp_path):
    rng = np.random.default_rng(0)
    shape = (10, 12)
    gain_map = rng.uniform(0.8, 1.2, shape)
    dark = rng.uniform(90, 110, shape)
    signal = rng.uniform(0, 3000, shape)
    (tmp_path / "cal").mkdir()
    (tmp_path / "raw").mkdir()
    write_frame(Frame(image=np.float32(dark)), tmp_path / "cal" / "dark.npz", sidecar=False)
    flat = gain_map * 20000.0 + dark
    write_frame(Frame(image=np.float32(flat)), tmp_path / "cal" / "flat.npz", sidecar=False)
    write_frame(Frame(image=np.float32(gain_map * signal + dark)), tmp_path / "raw" / "a.npz")
    src = open_source(
        f"dir:{tmp_path / 'raw'}?dark={tmp_path / 'cal/dark.npz'}&flat={tmp_path / 'cal/flat.npz'}"
    )
    frame = next(iter(src))
    # (raw - dark) / ((flat - dark) / median) = signal * median(gain_map).
    expected = signal * np.median(gain_map)
    np.testing.assert_allclose(frame.image, expected, rtol=2e-5, atol=2e-3)
    assert frame.image.dtype == np.float32
    assert frame.meta["dark"].endswith("dark.npz")


def test_directory_errors(tmp_path):
    with pytest.raises(FrameIOError, match="frame directory not found"):
        open_source(f"dir:{tmp_path / 'missing'}")
    with pytest.raises(FrameIOError, match="no frame files"):
        open_source(f"dir:{tmp_path}")


def test_directory_attaches_a_matching_camera(tmp_path):
    cam = Camera.from_fov(fov_deg=5.0, width_px=8, height_px=6, pitch_mm=0.01)
    write_frame(_frame(1), tmp_path / "a.png", sidecar=False)
    write_frame(_frame(1, shape=(4, 4)), tmp_path / "b.png", sidecar=False)
    frames = list(open_source(f"dir:{tmp_path}", camera=cam))
    assert frames[0].camera == cam and frames[1].camera is None


@pytest.fixture(scope="module")
def small_camera():
    return Camera.from_fov(fov_deg=12.0, width_px=96, height_px=80, pitch_mm=0.015)


def test_simulated_slew_moves_at_the_rate(small_camera):
    rate = (0.02, -0.05, 0.3)  # deg/s, camera frame
    src = SimulatedSource(
        small_camera,
        profile=AttitudeProfile(kind="slew", rate_deg_per_s=rate),
        interval_s=2.0,
        count=3,
        noiseless=True,
        rng=1,
    )
    frames = list(src)
    for a, b in itertools.pairwise(frames):
        step = b.attitude * a.attitude.inv()
        # A constant body rate turns the camera by |w| dt, about -w (camera frame).
        assert np.degrees(step.magnitude()) == pytest.approx(np.linalg.norm(rate) * 2.0, rel=1e-9)
        axis = step.as_rotvec() / step.magnitude()
        np.testing.assert_allclose(axis, -np.array(rate) / np.linalg.norm(rate), atol=1e-9)
    assert frames[1].meta["t_s"] == 2.0
    assert frames[1].epoch_jyear - frames[0].epoch_jyear == pytest.approx(2.0 / 31557600.0)


def test_simulated_frames_are_keyed_by_index(small_camera):
    src = open_source("sim?profile=random&seed=7&count=3", camera=small_camera)
    frames = list(src)
    again = src.frame(2)
    assert np.array_equal(again.image, frames[2].image)
    assert again.attitude.approx_equal(frames[2].attitude)
    assert not frames[0].attitude.approx_equal(frames[1].attitude)
    other = open_source("sim?profile=random&seed=8&count=1", camera=small_camera)
    assert not np.array_equal(next(iter(other)).image, frames[0].image)


def test_simulated_fixed_points_where_asked(small_camera):
    from startrack.attitude import boresight_icrs
    from startrack.catalog import vectors_to_radec

    frame = next(
        iter(open_source("sim?ra_deg=10&dec_deg=20&roll_deg=30&noiseless=1", camera=small_camera))
    )
    ra, dec = vectors_to_radec(boresight_icrs(frame.attitude))
    assert (float(np.degrees(ra)), float(np.degrees(dec))) == pytest.approx((10.0, 20.0))


def test_with_settings_changes_the_signal_and_keeps_the_sequence(small_camera):
    src = SimulatedSource(
        small_camera, profile=AttitudeProfile(kind="fixed"), exposure_s=0.5, noiseless=True, rng=2
    )
    bias_adu = 100.0  # the renderer's default detector
    a = src.frame(0).image.astype(np.int64) - bias_adu
    # Sky, dark current and star light are all e- per second: twice the
    # exposure, or half the e- per ADU, is twice the ADU in every pixel, to
    # the quantisation: |rint(2 s) - 2 rint(s)| <= 1 ADU.
    longer = src.with_settings(exposure_s=1.0).frame(0)
    higher_gain = src.with_settings(gain_e_per_adu=src.gain_e_per_adu / 2).frame(0)
    assert longer.exposure_s == 1.0 and higher_gain.gain_e_per_adu == src.gain_e_per_adu / 2
    for frame in (longer, higher_gain):
        b = frame.image.astype(np.int64) - bias_adu
        assert b.max() > 2 * 50 and np.abs(b - 2 * a).max() <= 1
    # The same attitudes and noise streams, frame by frame (random profile, noisy).
    noisy = SimulatedSource(small_camera, count=3, rng=4)
    variant = noisy.with_settings(exposure_s=0.3)
    assert variant.count == 3 and variant.exposure_s == 0.3 and noisy.exposure_s == 0.1
    for i in range(3):
        assert variant.frame(i).attitude.approx_equal(noisy.frame(i).attitude)
    assert np.array_equal(noisy.with_settings().frame(1).image, noisy.frame(1).image)
    with pytest.raises(ConfigError, match="unknown render setting"):
        noisy.with_settings(colour=1.0)
    drawn = SimulatedSource(small_camera, vary=[("exposure_s", 0.1, 0.2)], rng=4)
    with pytest.raises(ConfigError, match="exposure_s is drawn per frame"):
        drawn.with_settings(exposure_s=0.3)


@pytest.mark.realsky
def test_realsky_frames_load_and_are_identified(realsky_dir):
    """Every real frame, read through ``dir:PATH``, is identified with its FOV alone."""
    from startrack.centroid import find_stars
    from startrack.identify import identify

    # Fields of view from ../shared/realsky/README.md (the only thing we know).
    fov_deg = {1024: 11.4, 512: 10.0}
    with open_source(f"dir:{realsky_dir}") as src:
        frames = list(src)
    assert len(frames) == 10
    statuses = {}
    for frame in frames:
        h, w = frame.image.shape
        cam = Camera.from_fov(fov_deg=fov_deg[w], width_px=w, height_px=h, pitch_mm=0.01)
        result = identify(find_stars(frame.image), cam)
        statuses[frame.meta["path"]] = result.status
    assert all(s == "identified" for s in statuses.values()), statuses
    tiffs = [f for f in frames if f.meta["path"].endswith(".tiff")]
    assert all(f.timestamp == "2019-07-29T20:47:26Z" for f in tiffs)
