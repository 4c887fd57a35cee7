"""Packet framing, CRCs, re-synchronisation and pixel packing (no I/O)."""

from __future__ import annotations

import binascii

import numpy as np
import pytest

from startrack.errors import ProtocolError
from startrack.hardware.serial.payloads import (
    CAP_CENTROIDS,
    CAP_TRIGGER,
    CAP_WINDOWS,
    FLAG_PLAYBACK,
    FLAG_WINDOWS,
    CameraInfo,
    FrameHeader,
    decode_centroids,
    decode_windows,
    encode_centroids,
    encode_windows,
    window_corners,
)
from startrack.hardware.serial.pixels import pack_pixels, packed_size, unpack_pixels
from startrack.hardware.serial.protocol import (
    HEADER_BYTES,
    MAGIC,
    BadPacket,
    Command,
    Decoder,
    Kind,
    Packet,
    encode_packet,
)


def test_packet_crcs_are_crc32_iso_hdlc_of_the_documented_bytes():
    # binascii.crc32 is CRC-32/ISO-HDLC: its catalogued check value pins that.
    assert binascii.crc32(b"123456789") == 0xCBF43926
    rng = np.random.default_rng(21)
    for i in range(200):
        payload = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        wire = encode_packet(Kind.ACK, Command.READ, i, payload)
        assert wire[:2] == MAGIC and len(wire) == 18 + len(payload)
        header_crc = int.from_bytes(wire[10:14], "little")
        body_crc = int.from_bytes(wire[-4:], "little")
        # Header CRC over bytes 2..9; body CRC over bytes 2..9 then the payload.
        assert header_crc == binascii.crc32(wire[2:10])
        assert body_crc == binascii.crc32(wire[2:10] + payload)
        assert wire[14:-4] == payload


def test_ping_packet_matches_the_documented_bytes():
    # The example exchange of docs/serial-protocol.md.
    wire = encode_packet(Kind.REQUEST, Command.PING, 1, b"hi")
    assert wire.hex(" ") == "a5 5a 51 01 01 00 02 00 00 00 ab 3c 8c 3b 68 69 85 08 0f ba"
    answer = encode_packet(Kind.ACK, Command.PING, 1, b"hi")
    assert answer.hex(" ") == "a5 5a 06 01 01 00 02 00 00 00 74 c6 6f 64 68 69 b4 95 c7 e1"


def _random_packets(rng, n):
    out = []
    for i in range(n):
        payload = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        kind = [Kind.REQUEST, Kind.ACK, Kind.NAK][i % 3]
        out.append(Packet(int(kind), int(Command.READ), i, payload))
    return out


def _garbage(rng, n):
    g = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
    # Sprinkle magic bytes so the decoder has false starts to reject.
    for i in range(0, n - 1, 7):
        g[i : i + 2] = MAGIC
    return bytes(g)


def test_garbage_before_between_and_after_packets_does_not_desynchronise():
    rng = np.random.default_rng(5)
    packets = _random_packets(rng, 60)
    stream = bytearray()
    garbage_total = 0
    for p in packets:
        g = _garbage(rng, int(rng.integers(0, 40)))
        garbage_total += len(g)
        stream += g + encode_packet(p.kind, p.command, p.seq, p.payload)
    stream += _garbage(rng, 25)
    garbage_total += 25
    decoder = Decoder()
    events = []
    pos = 0
    while pos < len(stream):  # feed in random-sized pieces, as a UART delivers them
        step = int(rng.integers(1, 200))
        events += decoder.feed(bytes(stream[pos : pos + step]))
        pos += step
    events += decoder.expire()
    good = [e for e in events if isinstance(e, Packet)]
    assert good == packets
    # Every garbage byte is accounted for and nothing else is.
    assert decoder.garbage_bytes == garbage_total


def test_a_corrupted_byte_never_yields_a_wrong_packet():
    rng = np.random.default_rng(11)
    wrong = 0
    reported = 0
    for trial in range(3000):
        payload = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        wire = bytearray(encode_packet(Kind.ACK, Command.READ, trial % 65535, payload))
        i = int(rng.integers(len(wire)))
        wire[i] ^= int(rng.integers(1, 256))
        decoder = Decoder()
        events = decoder.feed(bytes(wire)) + decoder.expire()
        for e in events:
            if isinstance(e, Packet):
                wrong += 1
            else:
                reported += 1
    assert wrong == 0
    # Header intact (the byte hit the payload or body CRC): reported, not just skipped.
    assert reported > 1000


def test_truncated_packet_is_reported_on_expiry_and_the_next_one_is_found():
    a = encode_packet(Kind.ACK, Command.READ, 3, b"x" * 50)
    b = encode_packet(Kind.ACK, Command.READ, 4, b"y" * 10)
    decoder = Decoder()
    assert decoder.feed(a[:-7]) == []
    assert decoder.pending and decoder.wanted() == 7
    events = decoder.expire()
    assert events == [BadPacket(int(Kind.ACK), int(Command.READ), 3, "truncated")]
    # A packet that lost a byte in the middle, then a good one: the good one survives.
    events = decoder.feed(a[:20] + a[21:] + b) + decoder.expire()
    assert Packet(int(Kind.ACK), int(Command.READ), 4, b"y" * 10) in events


def test_oversized_length_is_garbage():
    decoder = Decoder(max_payload_bytes=100)
    wire = encode_packet(Kind.ACK, Command.READ, 1, b"z" * 101)
    assert decoder.feed(wire) == []
    assert decoder.pending < HEADER_BYTES  # skipped, not waited for


def _pack12_reference(values):
    """Mono12p by bit arithmetic on one big integer (LSB-first stream)."""
    v = [int(x) for x in values]
    if len(v) % 2:
        v.append(0)
    stream = 0
    for i, x in enumerate(v):
        stream |= x << (12 * i)
    return stream.to_bytes(len(v) * 12 // 8, "little")


@pytest.mark.parametrize("n", [1, 2, 3, 10, 187])
def test_12bit_packing_matches_a_bit_level_reference(n):
    rng = np.random.default_rng(n)
    img = rng.integers(0, 4096, n, dtype=np.uint16).reshape(1, n)
    data = pack_pixels(img, 12)
    assert data == _pack12_reference(img.ravel())
    assert len(data) == packed_size(n, 12)
    assert np.array_equal(unpack_pixels(data, 12, n, 1), img)


@pytest.mark.parametrize("bits", [8, 16])
def test_8_and_16_bit_round_trip(bits):
    rng = np.random.default_rng(bits)
    img = rng.integers(0, 1 << bits, (7, 9)).astype(np.uint8 if bits == 8 else np.uint16)
    data = pack_pixels(img, bits)
    if bits == 16:
        assert data[:2] == int(img[0, 0]).to_bytes(2, "little")
    assert np.array_equal(unpack_pixels(data, bits, 9, 7), img)


def test_pixel_errors_are_clear():
    with pytest.raises(ProtocolError, match=r"outside \[0, 4095\]"):
        pack_pixels(np.array([[4096]], dtype=np.uint16), 12)
    with pytest.raises(ProtocolError, match="allowed: 8, 12"):
        packed_size(4, 10)
    with pytest.raises(ProtocolError, match="needs 6 bytes"):
        unpack_pixels(b"\0" * 5, 12, 2, 2)


def test_payload_structs_round_trip():
    info = CameraInfo(
        protocol_version=1,
        sensor_width_px=1024,
        sensor_height_px=768,
        bit_depth=12,
        pixel_formats=(8, 16),
        max_payload_bytes=4096,
        pixel_pitch_um=3.45,
        firmware="fw 2.1",
        model="cam",
    )
    assert CameraInfo.from_bytes(info.to_bytes()) == info
    header = FrameHeader(
        frame_id=9,
        timestamp_us=1_700_000_000_123_456,
        exposure_us=100_000,
        gain_milli=1500,
        x_px=1,
        y_px=2,
        width_px=3,
        height_px=5,
        bits=12,
        n_bytes=24,
        image_crc32=0xDEADBEEF,
    )
    assert FrameHeader.from_bytes(header.to_bytes()) == header
    with pytest.raises(ProtocolError, match="announces"):
        FrameHeader.from_bytes(header.to_bytes()[:-8] + (25).to_bytes(4, "little") + b"\0" * 4)


def test_version_2_info_round_trips_and_version_1_info_gets_its_defaults():
    v2 = CameraInfo(
        protocol_version=2,
        sensor_width_px=1024,
        sensor_height_px=1024,
        bit_depth=12,
        pixel_formats=(8, 12, 16),
        max_payload_bytes=65536,
        pixel_pitch_um=15.0,
        firmware="fw",
        model="m",
        max_requests_in_flight=128,
        capabilities=CAP_TRIGGER | CAP_WINDOWS | CAP_CENTROIDS,
        max_windows=64,
    )
    data = v2.to_bytes()
    # 15 fixed bytes, two length-prefixed strings, then u16 + u8 + u16.
    assert len(data) == 15 + 3 + 2 + 5
    assert int.from_bytes(data[-5:-3], "little") == 128 and data[-3] == 7
    assert CameraInfo.from_bytes(data) == v2
    # A version-1 camera sends no version-2 fields: one request in flight, no windows.
    v1 = CameraInfo.from_bytes(bytes([1]) + data[1:-5])
    assert v1.protocol_version == 1 and v1.max_requests_in_flight == 1
    assert v1.max_windows == 0 and not v1.has(CAP_WINDOWS) and v1.has(CAP_CENTROIDS)
    with pytest.raises(ProtocolError, match="version 2 fields missing"):
        CameraInfo.from_bytes(data[:-1])
    with pytest.raises(ProtocolError, match="longer than the payload"):
        CameraInfo.from_bytes(data[:16])


def test_window_frame_header_announces_corners_and_pixels():
    n, w, h = 15, 16, 16
    header = FrameHeader(
        frame_id=3,
        timestamp_us=0,
        exposure_us=100_000,
        gain_milli=1000,
        x_px=0,
        y_px=0,
        width_px=w,
        height_px=h,
        bits=12,
        n_bytes=4 * n + 3 * ((n * w * h + 1) // 2),
        image_crc32=1,
        flags=FLAG_WINDOWS | FLAG_PLAYBACK,
        window_count=n,
    )
    raw = header.to_bytes()
    assert len(raw) == 40 and raw[29] == 3 and int.from_bytes(raw[30:32], "little") == n
    assert FrameHeader.from_bytes(raw) == header
    bad = raw[:32] + (header.n_bytes + 1).to_bytes(4, "little") + raw[36:]
    with pytest.raises(ProtocolError, match="15 windows of 16x16"):
        FrameHeader.from_bytes(bad)


def test_window_corners_follow_the_documented_rule():
    # x0 = clip(x - w // 2, 0, W - w), likewise in y; computed here directly.
    rng = np.random.default_rng(4)
    centres = rng.integers(0, 100, (200, 2))
    w, h, width, height = 16, 9, 100, 60
    corners = window_corners(centres, (w, h), (width, height))
    for (x, y), (x0, y0) in zip(centres, corners, strict=True):
        assert x0 == min(max(x - 8, 0), width - w)
        assert y0 == min(max(y - 4, 0), height - h)
    wire = encode_windows((w, h), centres)
    assert len(wire) == 6 + 4 * len(centres)
    (w2, h2), back = decode_windows(wire)
    assert (w2, h2) == (w, h) and np.array_equal(back, centres)
    with pytest.raises(ProtocolError, match="200 windows need 800 bytes"):
        decode_windows(wire[:-1])


def test_centroids_payload_round_trips_in_float32():
    rows = np.array([[12.25, 20.5, 3000.0, 400.0], [1.0, 2.0, 3.0, 4.0]])
    frame_id, back = decode_centroids(encode_centroids(7, rows))
    assert frame_id == 7 and np.array_equal(back, rows.astype(np.float32))
    with pytest.raises(ProtocolError, match="2 centroids need 32 bytes"):
        decode_centroids(encode_centroids(7, rows)[:-2])


def test_documented_example_exchange_is_valid_packets():
    # Every hex line of the example in docs/serial-protocol.md decodes to packets
    # whose CRCs binascii confirms.
    from pathlib import Path

    doc = Path(__file__).resolve().parents[2] / "docs" / "serial-protocol.md"
    text = doc.read_text()
    block = text[text.index(". Example exchange") :]
    block = block[block.index("```text") : block.index("```", block.index("```text") + 7)]
    packets: list[bytes] = []
    current: list[str] | None = None
    for line in block.splitlines():
        if line.startswith(("H> ", "C> ")):
            current = line[3:].split()
            packets.append(b"")
        elif current is not None and line.startswith("   "):
            current += line.split()
        else:
            current = None
            continue
        packets[-1] = bytes(int(x, 16) for x in current)
    assert len(packets) >= 15
    for wire in packets:
        events = Decoder().feed(wire)
        assert len(events) == 1 and isinstance(events[0], Packet), wire.hex(" ")
        assert int.from_bytes(wire[-4:], "little") == binascii.crc32(wire[2:10] + wire[14:-4])
