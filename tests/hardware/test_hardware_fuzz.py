"""Fuzzing (hypothesis): the packet decoder, the payload decoders and every file reader.

Random and mutated input must give a result or one of startrack's own errors
(``StartrackError``), never another exception, never a hang, and the decoder
must never accept a corrupted packet.  The normal suite runs a few hundred
examples; ``-m slow`` runs the issue's counts (100,000 packets, 1,000 mutated
files per reader).
"""

from __future__ import annotations

import contextlib
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from startrack.errors import StartrackError
from startrack.hardware.serial.payloads import (
    CameraInfo,
    FrameHeader,
    decode_centroids,
    decode_windows,
)
from startrack.hardware.serial.protocol import BadPacket, Decoder, Kind, Packet, encode_packet

# Mutated files make the decoders warn (astropy, tifffile): expected here.
pytestmark = pytest.mark.filterwarnings("ignore")

HANG_S = 20.0  # far above any reader's time on these small files
FAST = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SLOW_PACKETS = settings(FAST, max_examples=1000)  # x 100 packets = 100,000
SLOW_FILES = settings(FAST, max_examples=1000)


def _within(seconds, fn, *args):
    """``fn(*args)`` in a thread; fail if it does not finish (a hang), re-raise what it raised."""
    box: dict = {}

    def run():
        try:
            box["value"] = fn(*args)
        except BaseException as exc:
            box["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"{getattr(fn, '__name__', fn)} hung for {seconds} s"
    if "error" in box:
        raise box["error"]
    return box.get("value")


# ----------------------------------------------------------------- mutations

_MUTATION = st.tuples(
    st.sampled_from(["flip", "set", "insert", "delete", "duplicate", "truncate"]),
    st.floats(0.0, 1.0, allow_nan=False),
    st.integers(0, 255),
    st.integers(1, 64),
)


def _mutate(data: bytes, mutations) -> bytes:
    out = bytearray(data)
    for op, where, value, n in mutations:
        if not out:
            out += bytes([value])
            continue
        i = min(int(where * len(out)), len(out) - 1)
        if op == "flip":
            out[i] ^= 1 << (value % 8)
        elif op == "set":
            out[i] = value
        elif op == "insert":
            out[i:i] = bytes([value]) * n
        elif op == "delete":
            del out[i : i + n]
        elif op == "duplicate":
            out[i:i] = out[i : i + n]
        else:
            del out[i:]
    return bytes(out)


# ----------------------------------------------------------------- packets

_PACKET = st.tuples(
    st.sampled_from([Kind.REQUEST, Kind.ACK, Kind.NAK]),
    st.integers(0, 255),
    st.integers(0, 0xFFFF),
    st.binary(max_size=80),
)


def _decode_stream(stream: bytes, splits) -> list:
    decoder = Decoder(max_payload_bytes=4096)
    events = []
    pos = 0
    for step in splits:
        events += decoder.feed(stream[pos : pos + step])
        pos += step
    events += decoder.feed(stream[pos:])
    events += decoder.expire()
    assert decoder.pending == 0
    return events


def _check_packets(packets, mutations_per_packet, garbage, splits):
    originals = {(int(k), c, s, p) for k, c, s, p in packets}
    stream = b"".join(
        _mutate(encode_packet(k, c, s, p), m) + g
        for (k, c, s, p), m, g in zip(packets, mutations_per_packet, garbage, strict=False)
    )
    events = _within(HANG_S, _decode_stream, stream, splits)
    for e in events:
        assert isinstance(e, (Packet, BadPacket))
        if isinstance(e, Packet):
            # Accepted means intact: every accepted packet is one that was sent.
            assert (e.kind, e.command, e.seq, e.payload) in originals


def _packet_test(n_packets, *, min_packets=1):
    @given(
        packets=st.lists(_PACKET, min_size=min_packets, max_size=n_packets),
        mutations=st.lists(
            st.lists(_MUTATION, max_size=3), min_size=n_packets, max_size=n_packets
        ),
        garbage=st.lists(st.binary(max_size=20), min_size=n_packets, max_size=n_packets),
        splits=st.lists(st.integers(1, 300), max_size=20),
    )
    def check(packets, mutations, garbage, splits):
        _check_packets(packets, mutations, garbage, splits)

    return check


@FAST
@given(data=st.binary(max_size=2000), splits=st.lists(st.integers(1, 200), max_size=10))
def test_random_bytes_decode_to_nothing_or_valid_events(data, splits):
    for e in _within(HANG_S, _decode_stream, data, splits):
        assert isinstance(e, (Packet, BadPacket))


test_mutated_packets_are_never_accepted = settings(FAST, max_examples=60)(_packet_test(20))
# 1,000 examples of exactly 100 packets each: the 100,000 packets.
test_mutated_packets_are_never_accepted_100k = pytest.mark.slow(
    SLOW_PACKETS(_packet_test(100, min_packets=100))
)


@FAST
@given(payload=st.binary(max_size=120))
def test_payload_decoders_raise_only_protocol_errors(payload):
    for decode in (
        CameraInfo.from_bytes,
        FrameHeader.from_bytes,
        decode_windows,
        decode_centroids,
    ):
        with contextlib.suppress(StartrackError):
            decode(payload)


@FAST
@given(command=st.integers(0, 255), payload=st.binary(max_size=64), seq=st.integers(0, 0xFFFE))
def test_the_camera_answers_any_request_with_a_packet(command, payload, seq):
    from startrack.hardware import ArraySource
    from startrack.hardware.serial import CameraEmulator

    emu = _EMULATOR.setdefault(
        "emu", CameraEmulator(ArraySource([np.arange(48, dtype=np.uint16).reshape(6, 8)]))
    )
    answer = emu.respond(Packet(int(Kind.REQUEST), command, seq, payload))
    (event,) = Decoder().feed(answer)
    assert isinstance(event, Packet) and event.kind in (Kind.ACK, Kind.NAK)
    assert (event.command, event.seq) == (command, seq)


_EMULATOR: dict = {}


# ----------------------------------------------------------------- files


def _sample_files(directory: Path) -> dict[str, Path]:
    """One valid small file per format, written by the project's own writers."""
    from astropy.table import Table
    from PIL import Image

    from startrack.calibrate.onorbit.matches import Matches
    from startrack.camera import Camera
    from startrack.centroid.io import write_stars
    from startrack.frames import Frame, write_frame

    rng = np.random.default_rng(0)
    image = rng.integers(0, 4096, (12, 16)).astype(np.uint16)
    frame = Frame(image=image, exposure_s=0.1, timestamp="2026-01-01T00:00:00Z")
    out = {}
    for fmt in ("fits", "png", "tiff", "exr", "npz"):
        out[fmt] = write_frame(frame, directory / f"frame.{fmt}", sidecar=False)
    jpeg = directory / "frame.jpg"
    Image.fromarray((image >> 4).astype(np.uint8)).save(jpeg, quality=90)
    out["jpeg"] = jpeg
    stars = Table({"x_px": [1.5, 2.5], "y_px": [3.0, 4.0], "flux": [10.0, 5.0]})
    out["ecsv"] = write_stars(stars, directory / "stars.ecsv")
    n = 4
    matches = Matches(
        frame=np.zeros(n, int),
        hip=np.arange(n),
        x_px=rng.uniform(0, 100, n),
        y_px=rng.uniform(0, 100, n),
        sigma_px=np.full(n, 0.1),
        u_icrs=np.tile([0.0, 0.0, 1.0], (n, 1)),
    )
    matches.write(directory / "matches.ecsv")
    out["matches"] = directory / "matches.ecsv"
    Camera.seed_default().to_toml(directory / "camera.toml")
    out["toml"] = directory / "camera.toml"
    return out


def _reader(kind: str):
    if kind == "ecsv":
        from startrack.centroid.io import read_stars

        return read_stars
    if kind == "matches":
        from startrack.calibrate.onorbit.matches import Matches

        return Matches.read
    if kind == "toml":
        from startrack.camera import Camera

        return Camera.from_toml
    from startrack.frames import read_frame

    return read_frame


_SAMPLES: dict = {}
_KINDS = ("fits", "png", "tiff", "jpeg", "exr", "npz", "ecsv", "matches", "toml")


def _samples() -> dict[str, Path]:
    if not _SAMPLES:
        directory = Path(tempfile.mkdtemp(prefix="startrack-fuzz-"))
        _SAMPLES.update(_sample_files(directory))
    return _SAMPLES


def _check_file(kind, content: bytes):
    path = _samples()[kind]
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / path.name
        target.write_bytes(content)
        with contextlib.suppress(StartrackError):
            _within(HANG_S, _reader(kind), target)


def _file_test(kind):
    @given(mutations=st.lists(_MUTATION, min_size=1, max_size=4))
    def check(mutations):
        base = _samples()[kind].read_bytes()
        _check_file(kind, _mutate(base, mutations))

    return check


def _random_file_test(kind):
    @given(content=st.binary(max_size=3000))
    def check(content):
        _check_file(kind, content)

    return check


@pytest.mark.parametrize("kind", _KINDS)
def test_readers_accept_their_own_valid_files(kind):
    _reader(kind)(_samples()[kind])


@pytest.mark.parametrize("kind", _KINDS)
def test_mutated_files_give_a_result_or_a_startrack_error(kind):
    settings(FAST, max_examples=40)(_file_test(kind))()


@pytest.mark.parametrize("kind", _KINDS)
def test_random_bytes_files_give_a_startrack_error(kind):
    settings(FAST, max_examples=15)(_random_file_test(kind))()


@pytest.mark.slow
@pytest.mark.parametrize("kind", _KINDS)
def test_a_thousand_mutated_files_per_reader(kind):
    SLOW_FILES(_file_test(kind))()
