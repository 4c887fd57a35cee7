"""Benchmark of the hardware stage: packet codec, pixel packing, frames over a pty.

Run: ``.venv/bin/python benchmarks/hardware.py [--quick]``.  Prints tables and
writes ``benchmarks/results/hardware.md``.

* Codec: encode + decode throughput of the packet layer in memory (payload
  MB/s; target >= 50 MB/s so a 12 Mbit/s USB-CDC link, not the code, limits
  the frame rate).
* Pixels: pack + unpack of a 1024x1024 frame in 8-, 12- (packed) and 16-bit.
* Pty baseline: raw bytes written into a pty master and read from the slave
  with pyserial, in the same run (the ceiling for anything over that pty).
* Frames over the pty: ``startrack hardware emulate --pty`` in a subprocess
  serving 1024x1024 frames; the host grabs them with :class:`SerialCamera`;
  median frame time, wire MB/s and the ratio to the raw pty throughput; then
  the same with fault injection.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path

import numpy as np

from startrack.frames import Frame, write_frame
from startrack.hardware.serial import SerialCamera
from startrack.hardware.serial.protocol import (
    OVERHEAD_BYTES,
    Command,
    Decoder,
    Kind,
    encode_packet,
    pack_pixels,
    packed_size,
    unpack_pixels,
)

RESULTS = Path(__file__).resolve().parent / "results" / "hardware.md"
MB = 1e6


def bench_codec(chunk_bytes: int, total_bytes: int) -> float:
    """Payload MB/s of encode + decode (fed in 64 KiB reads, as from a port)."""
    payload = np.random.default_rng(0).integers(0, 256, chunk_bytes, dtype=np.uint8).tobytes()
    n = max(1, total_bytes // chunk_bytes)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        stream = b"".join(
            encode_packet(Kind.ACK, Command.READ, i & 0xFFFF, payload) for i in range(n)
        )
        decoder = Decoder()
        got = 0
        for pos in range(0, len(stream), 65536):
            got += len(decoder.feed(stream[pos : pos + 65536]))
        times.append(time.perf_counter() - t0)
        assert got == n
    return n * chunk_bytes / statistics.median(times) / MB


def bench_pixels(bits: int) -> tuple[float, float]:
    """(pack ms, unpack ms) for a 1024x1024 frame."""
    img = (
        np.random.default_rng(1)
        .integers(0, 1 << bits, (1024, 1024))
        .astype(np.uint8 if bits == 8 else np.uint16)
    )
    pack, unpack = [], []
    for _ in range(7):
        t0 = time.perf_counter()
        data = pack_pixels(img, bits)
        t1 = time.perf_counter()
        out = unpack_pixels(data, bits, 1024, 1024)
        t2 = time.perf_counter()
        pack.append(t1 - t0)
        unpack.append(t2 - t1)
    assert np.array_equal(out, img)
    return 1e3 * statistics.median(pack), 1e3 * statistics.median(unpack)


def bench_raw_pty(total_bytes: int) -> float:
    """MB/s of raw bytes master -> slave (pyserial read), the pty's own ceiling."""
    import serial

    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    port = serial.Serial(name, timeout=2.0)
    block = b"\x5a" * 65536
    n = total_bytes // len(block)

    def writer() -> None:
        for _ in range(n):
            view = memoryview(block)
            while view:
                view = view[os.write(master, view) :]

    rates = []
    for _ in range(3):
        thread = threading.Thread(target=writer)
        t0 = time.perf_counter()
        thread.start()
        got = 0
        while got < n * len(block):
            got += len(port.read(min(65536, n * len(block) - got)))
        thread.join()
        rates.append(got / (time.perf_counter() - t0) / MB)
    port.close()
    os.close(master)
    os.close(slave)
    return statistics.median(rates)


class EmulatorProcess:
    """``startrack hardware emulate --pty`` in a subprocess."""

    def __init__(self, source_dir: Path, *extra: str) -> None:
        cmd = [
            sys.executable,
            "-m",
            "startrack",
            "hardware",
            "emulate",
            "--pty",
            "--source",
            f"dir:{source_dir}",
            "--seed",
            "1",
            *extra,
        ]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        self.port = self.proc.stdout.readline().strip()
        if not self.port:
            raise RuntimeError("the emulator did not start")

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


def bench_frames(port: str, bits: int, n_frames: int, *, roi=None, **link) -> dict:
    with SerialCamera(port, timeout_s=5.0, **link) as cam:
        cam.set_pixel_format(bits)
        if roi is not None:
            cam.set_roi(*roi)
        cam.grab()  # warm-up (first frame read from disk in the emulator)
        times = []
        failed = 0
        received0 = cam.stats.bytes_received
        t_all = time.perf_counter()
        for _ in range(n_frames):
            t0 = time.perf_counter()
            try:
                frame = cam.grab()
            except Exception:
                failed += 1
                continue
            times.append(time.perf_counter() - t0)
        wall = time.perf_counter() - t_all
        wire = cam.stats.bytes_received - received0
        h, w = frame.image.shape
    payload = packed_size(w * h, bits)
    median = statistics.median(times) if times else float("nan")
    return {
        "bits": bits,
        "shape": (h, w),
        "frame_ms": 1e3 * median,
        "frames_per_s": len(times) / wall,
        "payload_mb_s": payload / median / MB,
        "wire_mb_s": wire / wall / MB,
        "failed": failed,
        "retries": cam.stats.retries,
        "n": n_frames,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run")
    args = parser.parse_args()
    quick = args.quick
    n_frames = 5 if quick else 15
    lines: list[str] = []

    def out(text: str = "") -> None:
        print(text)
        lines.append(text)

    out("# Hardware benchmark")
    out()
    load = os.getloadavg()[0]
    out(
        f"Python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs "
        f"(load average {load:.1f} at the start; other jobs share them, so pty numbers vary); "
        f"{'quick' if quick else 'full'} run (`benchmarks/hardware.py{' --quick' if quick else ''}`)."
    )
    out()
    out("## Packet codec (encode + decode, in memory; target >= 50 MB/s)")
    out()
    out("| READ chunk | payload MB/s |")
    out("|---:|---:|")
    total = (8 if quick else 64) * 1 << 20
    for chunk in (4096, 16384, 65532):
        out(f"| {chunk} B | {bench_codec(chunk, total):.0f} |")
    out()
    out("## Pixel packing (1024x1024)")
    out()
    out("| format | wire bytes | pack ms | unpack ms |")
    out("|---|---:|---:|---:|")
    for bits in (8, 12, 16):
        pack_ms, unpack_ms = bench_pixels(bits)
        out(f"| {bits}-bit | {packed_size(1 << 20, bits)} | {pack_ms:.2f} | {unpack_ms:.2f} |")
    out()
    raw = bench_raw_pty((32 if quick else 128) << 20)
    out(f"## Frames over a pty (emulator in a subprocess; raw pty baseline {raw:.0f} MB/s)")
    out()
    out(
        "| format | frame | faults | median frame ms | frames/s | payload MB/s | "
        "ratio to raw pty | retries | failed |"
    )
    out("|---|---|---|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        rng = np.random.default_rng(2)
        for i in range(3):
            img = rng.integers(0, 1 << 16, (1024, 1024)).astype(np.uint16)
            write_frame(Frame(image=img, exposure_s=0.1), Path(tmp) / f"f{i}.npz", sidecar=False)

        def row(result: dict, faults: str) -> None:
            h, w = result["shape"]
            out(
                f"| {result['bits']}-bit | {w}x{h} | {faults} | {result['frame_ms']:.1f} | "
                f"{result['frames_per_s']:.1f} | {result['payload_mb_s']:.1f} | "
                f"{result['payload_mb_s'] / raw:.2f} | {result['retries']} | "
                f"{result['failed']}/{result['n']} |"
            )

        emu = EmulatorProcess(Path(tmp))
        try:
            for bits in (8, 12, 16):
                row(bench_frames(emu.port, bits, n_frames), "none")
        finally:
            emu.close()
        emu = EmulatorProcess(Path(tmp), "--max-payload-bytes", str(1 << 20))
        try:
            for bits in (12, 16):
                row(bench_frames(emu.port, bits, n_frames), "none, 1 MiB chunks")
        finally:
            emu.close()
        emu = EmulatorProcess(Path(tmp), "--drop-rate", "0.0001")
        try:
            result = bench_frames(emu.port, 12, max(3, n_frames // 3), gap_s=0.005)
            row(result, "0.01% bytes dropped")
        finally:
            emu.close()
        emu = EmulatorProcess(Path(tmp), "--corrupt-rate", "0.05")
        try:
            row(bench_frames(emu.port, 12, n_frames), "5% chunks corrupted")
        finally:
            emu.close()
        emu = EmulatorProcess(
            Path(tmp), "--corrupt-rate", "0.05", "--drop-rate", "0.02", "--rx-drop-rate", "0.005"
        )
        try:
            roi = (0, 0, 64, 64)
            result = bench_frames(
                emu.port, 12, 3 if quick else 8, roi=roi, retries=40, gap_s=0.005
            )
            row(result, "5% corrupt + 2% tx / 0.5% rx bytes dropped")
        finally:
            emu.close()
    out()
    out("## What the link allows (computed, not measured)")
    out()
    out(
        "Frame time on the wire for a full 1024x1024 frame in 64 KiB chunks with the "
        f"{OVERHEAD_BYTES + 4}-byte READ overhead plus 8N1 framing (10 bits/byte):"
    )
    out()
    out("| format | 921600 baud UART | 12 Mbit/s USB-CDC |")
    out("|---|---:|---:|")
    for bits in (8, 12, 16):
        n = packed_size(1 << 20, bits)
        wire = n + (n // 65532 + 1) * (2 * OVERHEAD_BYTES + 12)
        out(f"| {bits}-bit | {wire * 10 / 921600:.1f} s | {wire * 8 / 12e6:.2f} s |")
    out()
    out(
        "The codec runs at hundreds of MB/s against the 1.5 MB/s of a 12 Mbit/s link, "
        "so the link sets the frame rate."
    )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    tmp_file = RESULTS.with_suffix(".md.tmp")
    tmp_file.write_text("\n".join(lines) + "\n")
    os.replace(tmp_file, RESULTS)
    print(f"\nwrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
