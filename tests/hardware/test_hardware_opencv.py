"""The OpenCV source reads back video files written here, frame for frame and on time."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.errors import CameraDisconnected, ConfigError
from startrack.hardware import open_source
from startrack.hardware._frame import unix_from_iso

cv2 = pytest.importorskip("cv2")  # the optional camera extra

START = "2026-01-01T00:00:00Z"
FPS = 10.0


def _write(path, frames, *, fourcc="FFV1", color=False, depth=None):
    h, w = frames[0].shape[:2]
    params = [cv2.VIDEOWRITER_PROP_IS_COLOR, int(color)]
    if depth is not None:
        params += [cv2.VIDEOWRITER_PROP_DEPTH, depth]
    code = cv2.VideoWriter_fourcc(*fourcc) if fourcc else 0
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, code, FPS, (w, h), params)
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()


def _check_times(frames):
    t0 = unix_from_iso(START)
    for i, frame in enumerate(frames):
        # The container stores presentation times in ms steps of 1/FPS.
        assert frame.meta["video_time_s"] == pytest.approx(i / FPS, abs=1e-6)
        assert unix_from_iso(frame.timestamp) - t0 == pytest.approx(i / FPS, abs=2e-6)
        assert frame.meta["index"] == i


@pytest.mark.parametrize(
    ("bits", "suffix", "fourcc"),
    [(8, "mkv", "FFV1"), (16, "mkv", "FFV1"), (8, "avi", "")],
    ids=["ffv1-8bit", "ffv1-16bit", "raw-avi-8bit"],
)
def test_a_lossless_video_reads_back_the_same_frames_and_times(tmp_path, bits, suffix, fourcc):
    rng = np.random.default_rng(bits)
    dtype = np.uint8 if bits == 8 else np.uint16
    written = [rng.integers(0, 1 << bits, (48, 64)).astype(dtype) for _ in range(6)]
    path = tmp_path / f"v.{suffix}"
    _write(path, written, fourcc=fourcc, depth=cv2.CV_16U if bits == 16 else None)
    with open_source(f"opencv:{path}?start={START}") as source:
        frames = list(source)
    assert len(frames) == len(written)
    for frame, image in zip(frames, written, strict=True):
        assert frame.image.dtype == dtype and frame.image.tobytes() == image.tobytes()
    _check_times(frames)


def test_a_colour_video_becomes_its_bt709_luminance(tmp_path):
    rng = np.random.default_rng(4)
    written = [rng.integers(0, 256, (32, 40, 3)).astype(np.uint8) for _ in range(3)]
    path = tmp_path / "colour.mkv"
    _write(path, written, color=True)
    with open_source(f"opencv:{path}?start={START}&count=2") as source:
        frames = list(source)
    assert len(frames) == 2
    for frame, bgr in zip(frames, written, strict=False):
        # ITU-R BT.709 luminance weights of R, G, B; OpenCV writes B, G, R.
        b, g, r = (bgr[..., k].astype(np.float64) for k in range(3))
        expect = 0.2125 * r + 0.7154 * g + 0.0721 * b
        assert frame.image.dtype == np.float32
        # float32 keeps 24 bits: 255 ADU to about 2e-5 ADU.
        np.testing.assert_allclose(frame.image, expect, rtol=0, atol=1e-4)


def test_a_file_without_start_has_relative_times_only(tmp_path):
    path = tmp_path / "v.mkv"
    _write(path, [np.zeros((8, 8), np.uint8)] * 2)
    with open_source(f"opencv:{path}") as source:
        frames = list(source)
    assert [f.timestamp for f in frames] == [None, None]
    assert [f.meta["video_time_s"] for f in frames] == pytest.approx([0.0, 0.1])


def test_settings_on_a_file_and_missing_targets_are_clear(tmp_path):
    path = tmp_path / "v.mkv"
    _write(path, [np.zeros((8, 8), np.uint8)])
    with pytest.raises(ConfigError, match="recorded and cannot change"):
        open_source(f"opencv:{path}?exposure_s=0.1")
    with pytest.raises(CameraDisconnected, match="no such video file"):
        open_source(f"opencv:{tmp_path / 'none.mkv'}")
    with pytest.raises(ConfigError, match="unknown option"):
        open_source(f"opencv:{path}?colour=1")


class _FakeDevice:
    """A VideoCapture stand-in: a V4L2 camera whose properties may be refused."""

    def __init__(self, *args, backend="V4L2", refuse=(), **kw):
        self.props = {cv2.CAP_PROP_CODEC_PIXEL_FORMAT: float(cv2.VideoWriter_fourcc(*"GREY"))}
        self.backend = backend
        self.refuse = set(refuse)
        self.n = 0

    def isOpened(self):
        return True

    def getBackendName(self):
        return self.backend

    def set(self, prop, value):
        if prop in self.refuse:
            return False
        self.props[prop] = float(value)
        return True

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def read(self):
        self.n += 1
        return True, np.full((4, 6), self.n, np.uint8)

    def release(self):
        pass


@pytest.mark.parametrize(
    ("device", "message"),
    [
        ({"refuse": {cv2.CAP_PROP_EXPOSURE}}, "does not let OpenCV set exposure_s"),
        ({"backend": "DSHOW"}, "V4L2 backend only"),
        ({"refuse": {cv2.CAP_PROP_GAIN}}, "does not let OpenCV set gain"),
    ],
)
def test_a_camera_that_cannot_take_a_setting_says_so(monkeypatch, device, message):
    monkeypatch.setattr(cv2, "VideoCapture", lambda *a, **k: _FakeDevice(**device))
    with pytest.raises(ConfigError, match=message):
        open_source("opencv:0?exposure_s=0.01&gain=4")


def test_a_camera_applies_exposure_in_v4l2_units_and_stamps_frames(monkeypatch):
    fake = _FakeDevice()
    monkeypatch.setattr(cv2, "VideoCapture", lambda *a, **k: fake)
    with open_source("opencv:/dev/video0?exposure_s=0.02&gain=3&count=2") as source:
        frames = list(source)
    assert fake.props[cv2.CAP_PROP_EXPOSURE] == pytest.approx(200.0)  # 100 us units
    assert fake.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0  # manual
    assert [int(f.image[0, 0]) for f in frames] == [1, 2]
    assert frames[0].meta["exposure_set_s"] == pytest.approx(0.02)
    assert frames[0].meta["gain_set"] == pytest.approx(3.0)
    assert frames[0].timestamp is not None  # a camera's frames: the time they were read
