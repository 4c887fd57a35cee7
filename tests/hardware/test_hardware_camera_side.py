"""The emulated camera obeys its settings, reads windows, overlaps exposures, reports errors."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from startrack.camera import Camera
from startrack.errors import FrameIOError, ProtocolError
from startrack.hardware import ArraySource, BaseSource
from startrack.hardware.serial import EmulatorConfig, PtyEmulator, SerialCamera
from startrack.hardware.simulated import AttitudeProfile, SimulatedSource
from startrack.hardware.windows import WindowSet

# A small field (11 deg) on Orion's belt: tens of stars, fast to render.
SMALL_CAMERA = Camera(width_px=256, height_px=256, pitch_mm=0.015, f_mm=20.0)
ORION = AttitudeProfile(kind="fixed")  # the default profile is random
GAIN_E_PER_ADU = 5.0  # the renderer's default detector
SKY_DARK_E_PER_S = 40.0 + 20.0
READ_NOISE_E = 5.0


def _photometry(image, stars, *, radius_px=4.0):
    """Background-subtracted aperture sums (ADU), their variance (e-, before gain), area."""
    img = image.astype(np.float64)
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    sums, areas, bkg_var = [], [], []
    for x, y in stars:
        r = np.hypot(xx - x, yy - y)
        ap = r <= radius_px
        ring = img[(r >= 6.0) & (r <= 9.0)]
        med = np.median(ring)
        ring = ring[np.abs(ring - med) < 5 * 1.4826 * np.median(np.abs(ring - med))]
        sums.append(img[ap].sum() - ap.sum() * ring.mean())
        areas.append(ap.sum())
        bkg_var.append(ring.var() / ring.size * ap.sum() ** 2)
    return np.array(sums), np.array(areas), np.array(bkg_var)


def _isolated_bright_stars(frame, n=20):
    t = frame.stars
    t = t[t["in_frame"]]
    x, y, e = (np.asarray(t[c], float) for c in ("x_px", "y_px", "electrons"))
    keep = []
    for i in np.argsort(-e):
        if not (10 <= x[i] <= 245 and 10 <= y[i] <= 245):
            continue
        d = np.hypot(x - x[i], y - y[i])
        if np.any((d > 0) & (d < 11) & (e > 0.01 * e[i])):
            continue
        keep.append((x[i], y[i]))
        if len(keep) == n:
            break
    return keep


def _ratio_and_sigma(a, b, stars, *, t_a, t_b, gain_a, gain_b):
    """Ratio of total star signal b / a and its 1-sigma from shot, sky, dark and read noise."""
    s_a, area, bv_a = _photometry(a, stars)
    s_b, _, bv_b = _photometry(b, stars)

    def variance(s, t, gain, bv):
        g = GAIN_E_PER_ADU / gain  # e- per ADU at this analog gain
        var_e = s.sum() * g + area.sum() * (SKY_DARK_E_PER_S * t + READ_NOISE_E**2)
        return var_e / g**2 + bv.sum()

    ratio = s_b.sum() / s_a.sum()
    rel = variance(s_a, t_a, gain_a, bv_a) / s_a.sum() ** 2
    rel += variance(s_b, t_b, gain_b, bv_b) / s_b.sum() ** 2
    return ratio, ratio * np.sqrt(rel)


@pytest.mark.parametrize(
    ("settings_b", "expected"),
    [({"exposure_s": 0.4}, 2.0), ({"gain": 2.0}, 2.0)],
    ids=["exposure-doubled", "gain-doubled"],
)
def test_the_simulated_camera_obeys_exposure_and_gain(settings_b, expected):
    sim = SimulatedSource(SMALL_CAMERA, profile=ORION, exposure_s=0.2, rng=3)
    truth = SimulatedSource(SMALL_CAMERA, profile=ORION, exposure_s=0.2, rng=3).frame(0)
    stars = _isolated_bright_stars(truth)
    assert len(stars) >= 12
    with PtyEmulator(sim) as emu, SerialCamera(emu.port, timeout_s=5.0) as cam:
        cam.set_exposure(0.2)
        a = cam.grab()
        if "exposure_s" in settings_b:
            cam.set_exposure(settings_b["exposure_s"])
        if "gain" in settings_b:
            cam.set_gain(settings_b["gain"])
        b = cam.grab()
    assert a.meta["settings_applied"] and b.meta["settings_applied"]
    assert b.exposure_s == pytest.approx(settings_b.get("exposure_s", 0.2))
    assert b.meta["analog_gain"] == pytest.approx(settings_b.get("gain", 1.0))
    assert int(b.image.max()) < 4000  # nothing saturated
    ratio, sigma = _ratio_and_sigma(
        a.image,
        b.image,
        stars,
        t_a=0.2,
        t_b=settings_b.get("exposure_s", 0.2),
        gain_a=1.0,
        gain_b=settings_b.get("gain", 1.0),
    )
    assert abs(ratio - expected) < 4 * sigma, (ratio, sigma)
    # And the background noise grew as the physics says, not as a copy of the pixels.
    assert not np.array_equal(a.image, b.image)


def test_a_playback_camera_records_the_settings_and_keeps_the_pixels(make_images, emulator):
    images = make_images(12, n=2)
    emu = emulator(images, config=EmulatorConfig(sensor_bits=12))
    with SerialCamera(emu.port) as cam:
        assert cam.set_exposure(0.25) == pytest.approx(0.25)
        assert cam.set_gain(3.0) == pytest.approx(3.0)
        frame = cam.grab()
    assert frame.image.tobytes() == images[0].tobytes()
    assert frame.meta["settings_applied"] is False
    assert frame.meta["exposure_set_s"] == pytest.approx(0.25)
    assert frame.meta["analog_gain_set"] == pytest.approx(3.0)


def test_windows_are_the_sensor_pixels_around_the_asked_positions(make_images, emulator):
    images = make_images(16, n=2, shape=(60, 100), seed=3)
    emu = emulator(images)
    asked = np.array([[50.4, 30.2], [2.0, 1.0], [99.0, 59.0], [70.6, 10.5]])
    with SerialCamera(emu.port, chunk_bytes=100) as cam:
        corners = cam.set_windows(asked, size_px=(9, 6))
        frame = cam.grab()
        cam.clear_windows()
        full = cam.grab()
    # The documented rule, from the rounded positions: x0 = clip(x - w // 2, 0, W - w).
    centre = np.rint(asked).astype(int)
    expect = np.column_stack(
        [np.clip(centre[:, 0] - 4, 0, 100 - 9), np.clip(centre[:, 1] - 3, 0, 60 - 6)]
    )
    assert np.array_equal(corners, expect)
    windows = WindowSet.from_frame(frame)
    assert windows.size_px == (9, 6) and np.array_equal(windows.corners_px, expect)
    for (x0, y0), img in zip(expect, windows.images, strict=True):
        assert img.tobytes() == images[0][y0 : y0 + 6, x0 : x0 + 9].tobytes()
    assert WindowSet.from_frame(full) is None
    assert full.image.tobytes() == images[1].tobytes()


def test_window_centroids_are_in_sensor_pixels_and_agree_with_the_truth():
    sim = SimulatedSource(SMALL_CAMERA, profile=ORION, exposure_s=0.2, rng=5)
    truth = SimulatedSource(SMALL_CAMERA, profile=ORION, exposure_s=0.2, rng=5).frame(0)
    stars = np.array(_isolated_bright_stars(truth, n=12))
    rng = np.random.default_rng(1)
    predicted = stars + rng.uniform(-2.0, 2.0, stars.shape)  # a prediction a few px off
    with PtyEmulator(sim) as emu, SerialCamera(emu.port, timeout_s=5.0) as cam:
        cam.set_windows(predicted, size_px=16)
        frame = cam.grab()
    table = WindowSet.from_frame(frame).find_stars(frame, psf_sigma_px=1.0)
    x, y = np.asarray(table["x_px"]), np.asarray(table["y_px"])
    sigma = np.asarray(table["sigma_px"])
    for sx, sy in stars:
        d = np.hypot(x - sx, y - sy)
        k = int(np.argmin(d))
        # Truth within 4 sigma of the centroider's own uncertainty (2-D: sqrt(2)).
        assert d[k] < 4 * np.sqrt(2) * sigma[k] + 0.02, (sx, sy, d[k], sigma[k])


def test_the_next_exposure_runs_during_the_read_out(make_images):
    images = make_images(16, n=3, shape=(64, 64))
    config = EmulatorConfig(timed_exposures=True)
    with PtyEmulator(ArraySource(images), config=config) as emu, SerialCamera(emu.port) as cam:
        cam.set_exposure(0.3)
        cam.grab(exposure_s=0.3, trigger_next=True)
        read_done = time.time()
        time.sleep(0.2)  # the host works on the first frame meanwhile
        t0 = time.monotonic()
        second = cam.capture(exposure_s=0.3)
        wait_second = time.monotonic() - t0
        second_image = cam.read_image(second)
        t0 = time.monotonic()
        third = cam.capture(exposure_s=0.3)  # no TRIGGER before it: exposed when asked
        wait_third = time.monotonic() - t0
        third_image = cam.read_image(third)
    # The second exposure started before the first frame was read out...
    assert second.timestamp_us / 1e6 < read_done
    # ...so its CAPTURE waited only for what was left of it (0.1 s plus a round
    # trip); the third, exposed when asked, waited in full.
    assert wait_second < 0.25
    assert wait_third >= 0.3 - 0.005
    assert second_image.tobytes() == images[1].tobytes()
    assert third_image.tobytes() == images[2].tobytes()


class _FlakySource(BaseSource):
    """Frames, with the second one failing as ``error`` says."""

    name = "flaky"

    def __init__(self, images, error):
        super().__init__()
        self.images = images
        self.error = error

    def _frames(self):
        from startrack.hardware._frame import make_frame

        for i, img in enumerate(self.images):
            if i == 1:
                raise self.error
            yield make_frame(image=img, units="adu")


@pytest.mark.parametrize(
    ("error", "logged_traceback"),
    [(FrameIOError("cannot read f1.fits"), False), (RuntimeError("bug in a source"), True)],
    ids=["expected", "unexpected"],
)
def test_a_source_failure_is_an_error_packet_and_the_link_stays_up(
    make_images, caplog, error, logged_traceback
):
    images = make_images(8, n=3, shape=(8, 8))
    emu = PtyEmulator(_FlakySource(images, error))
    with caplog.at_level(logging.WARNING), emu, SerialCamera(emu.port) as cam:
        assert cam.grab().image.tobytes() == images[0].tobytes()
        with pytest.raises(ProtocolError, match="CAPTURE: INTERNAL") as exc:
            cam.grab()
        assert str(error) in str(exc.value)
        # The link is alive: the source restarts and the camera serves again.
        assert cam.grab().image.tobytes() == images[0].tobytes()
    records = [r for r in caplog.records if r.name.startswith("startrack.hardware.serial")]
    assert any(str(error) in r.getMessage() or r.exc_info for r in records)
    assert any(r.exc_info for r in records) == logged_traceback


def test_on_board_centroiding_failure_is_reported_not_replaced(make_images, monkeypatch, emulator):
    import startrack.centroid

    def broken(*args, **kwargs):
        raise ValueError("centroider rejected the image")

    monkeypatch.setattr(startrack.centroid, "find_stars", broken)
    emu = emulator(make_images(16, n=1, shape=(16, 16)))
    with SerialCamera(emu.port) as cam:
        cam.grab()
        with pytest.raises(
            ProtocolError, match="on-board centroiding failed: centroider rejected"
        ):
            cam.get_centroids()
