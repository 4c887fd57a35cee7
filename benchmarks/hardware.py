"""Benchmark of the hardware stage: codec, pixels, frames over a pty, a paced link, tracking.

Run: ``.venv/bin/python benchmarks/hardware.py [--quick]``.  Prints tables and
writes ``benchmarks/results/hardware.md``.  Thread pools are pinned to one
thread (host and emulator), so the numbers do not depend on how many cores
the other jobs on the machine leave free.

* Codec: encode + decode throughput of the packet layer in memory (payload
  MB/s; target >= 50 MB/s so a 12 Mbit/s USB-CDC link, not the code, limits
  the frame rate).
* Pixels: pack + unpack of a 1024x1024 frame in 8-, 12- (packed) and 16-bit.
* Pty baseline: raw bytes written into a pty master and read from the slave
  with pyserial, in the same run (the ceiling for anything over that pty).
* Frames over an unpaced pty: ``startrack hardware emulate --pty`` in a
  subprocess serving 1024x1024 frames, with and without fault injection.
* Faults through the command line (issue 17): ``capture --count 2`` of 16-bit
  1024x1024 frames through 5 % corrupted answers and 2 % dropped bytes
  (byte identity against the served files), and at 10 % dropped bytes (the
  time until failure is reported).
* A paced link: ``emulate --pty --baud 921600``: effective image rate against
  the paced byte rate (baud / 10), with the window (version 2) and with one
  request in flight (version 1), without and with 10 ms of latency.
* Windowed tracking at 921600 baud on the seed sensor: 15 windows of 16x16 px,
  12-bit, the next exposure (0.1 s) overlapping the read-out; frames/s over
  the whole loop (read-out, centroids, identification).
* The link budget computed from the protocol's byte counts.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("STARTRACK_RENDER_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import tty  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from startrack.fileio import atomic_write_text  # noqa: E402
from startrack.frames import Frame, read_frame, write_frame  # noqa: E402
from startrack.hardware.serial import SerialCamera  # noqa: E402
from startrack.hardware.serial.pixels import pack_pixels, packed_size, unpack_pixels  # noqa: E402
from startrack.hardware.serial.protocol import Command, Decoder, Kind, encode_packet  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "hardware.md"
MB = 1e6
BAUD = 921600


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
    port = serial.Serial(os.ttyname(slave), timeout=2.0)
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
        cmd = [sys.executable, "-m", "startrack", "hardware", "emulate", "--pty"]
        cmd += ["--source", f"dir:{source_dir}", "--seed", "1", *extra]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        self.port = self.proc.stdout.readline().strip()
        if not self.port:
            raise RuntimeError("the emulator did not start")

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def bench_frames(port: str, bits: int, n_frames: int, *, roi=None, **link) -> dict:
    with SerialCamera(port, timeout_s=5.0, **link) as cam:
        cam.set_pixel_format(bits)
        if roi is not None:
            cam.set_roi(*roi)
        cam.grab()  # warm-up (first frame read from disk in the emulator)
        times, rates = [], []
        failed = 0
        t_all = time.perf_counter()
        for _ in range(n_frames):
            t0 = time.perf_counter()
            try:
                frame = cam.grab()
            except Exception:
                failed += 1
                continue
            times.append(time.perf_counter() - t0)
            rates.append(frame.meta["link"]["effective_bytes_per_s"])
        wall = time.perf_counter() - t_all
        h, w = frame.image.shape
    median = statistics.median(times) if times else float("nan")
    return {
        "bits": bits,
        "shape": (h, w),
        "frame_ms": 1e3 * median,
        "frames_per_s": len(times) / wall,
        "payload_mb_s": statistics.median(rates) / MB if rates else float("nan"),
        "failed": failed,
        "retries": cam.stats.retries,
        "n": n_frames,
    }


def bench_cli_faults(tmp: Path, drop_rate: str) -> dict:
    """``capture --count 2`` of the served 16-bit 1024x1024 frames through faults."""
    extra = ["--bits", "16", "--corrupt-rate", "0.05", "--drop-rate", drop_rate]
    out = tmp / f"caps_{drop_rate}"
    with EmulatorProcess(tmp / "frames16", *extra) as emu:
        t0 = time.monotonic()
        cmd = [sys.executable, "-m", "startrack", "hardware", "capture", "--port", emu.port]
        cmd += ["--count", "2", "--out", str(out), "--json"]
        run = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall = time.monotonic() - t0
    result = {"exit": run.returncode, "wall_s": wall, "error": run.stderr.strip()[-200:]}
    if run.returncode == 0:
        summary = json.loads(run.stdout)
        served = [read_frame(p).image for p in sorted((tmp / "frames16").glob("*.npz"))]
        result["identical"] = [
            read_frame(out / name).image.tobytes() == img.tobytes()
            for name, img in zip(summary["files"], served, strict=True)
        ]
        result["link"] = summary["link"]
        result["chunks"] = [f["link"]["chunk_bytes"] for f in summary["frames"]]
    return result


def bench_paced(tmp: Path, *, version: int, latency_ms: float, payload: int, frames_dir: str):
    """Effective image rate over a pty paced at 921600 baud, as a fraction of baud / 10."""
    extra = ["--baud", str(BAUD), "--protocol-version", str(version)]
    extra += ["--latency-ms", str(latency_ms), "--max-payload-bytes", str(payload), "--bits", "16"]
    with EmulatorProcess(tmp / frames_dir, *extra) as emu, SerialCamera(emu.port) as cam:
        frame = cam.grab()
        stats = frame.meta["link"]
    return stats["effective_bytes_per_s"], stats["window"], frame.image.shape


def slew_frames(tmp: Path, n_frames: int) -> tuple[Path, list]:
    """Seed-sensor frames of a slew, rendered once, and their true attitudes."""
    from startrack.camera import Camera
    from startrack.hardware.simulated import AttitudeProfile, SimulatedSource

    profile = AttitudeProfile(kind="slew", rate_deg_per_s=(0.1, 0.05, 0.3))
    sim = SimulatedSource(
        Camera.seed_default(), profile=profile, interval_s=0.125, exposure_s=0.1, rng=21
    )
    frames_dir = tmp / "slew"
    frames_dir.mkdir(exist_ok=True)
    truth = []
    for i in range(n_frames + 1):
        f = sim.frame(i)
        truth.append(f.attitude)
        write_frame(
            Frame(image=f.image, exposure_s=0.1), frames_dir / f"f{i:03d}.npz", sidecar=False
        )
    return frames_dir, truth


def bench_tracking(frames_dir: Path, truth: list, *, prefetch: bool) -> dict:
    """Lost-in-space on a full frame, then windowed tracking at 921600 baud.

    With ``prefetch`` the next frame is read while this one is processed, so
    the windows are predicted two frames ahead from the measured rate.
    """
    from startrack.camera import Camera
    from startrack.hardware import open_source
    from startrack.hardware.windows import frame_stars, predicted_positions
    from startrack.identify import identify

    camera = Camera.seed_default()
    n_frames = len(truth) - 1
    extra = ["--baud", str(BAUD), "--timed-exposures", "--bits", "12"]
    periods, reads, errors = [], [], []
    lead = 2 if prefetch else 1  # frames between the one processed and the one track() sets
    with EmulatorProcess(frames_dir, *extra) as emu:
        spec = f"serial:{emu.port}?bits=12&exposure_s=0.1&overlap=1&window_px=16&timeout_s=5"
        with open_source(spec + f"&prefetch={int(prefetch)}") as source:
            frames = iter(source)
            t0 = time.perf_counter()
            first = next(frames)
            lis_s = time.perf_counter() - t0
            stars = frame_stars(first)
            ident = identify(stars, camera)
            psf = stars.meta["psf_sigma_px"]
            vectors = ident.icrs_vectors[:15]
            attitude, step = ident.attitude, None  # step: the rotation from one frame to the next
            if prefetch:  # the frame after the first is already being read: full
                ident = identify(frame_stars(next(frames)), camera)
                step, attitude = ident.attitude * attitude.inv(), ident.attitude
            t_prev = time.perf_counter()
            for k in range(1 + int(prefetch), n_frames + 1):
                ahead = attitude if step is None else _power(step, lead) * attitude
                source.track(predicted_positions(camera, ahead, vectors))
                frame = next(frames)
                prior = attitude if step is None else step * attitude
                if frame.meta.get("windows") is None:
                    stars = frame_stars(frame)  # the prefetched full frame
                else:
                    stars = frame_stars(frame, psf_sigma_px=psf, deblend_residuals=False)
                ident = identify(stars, camera, prior=prior, prior_sigma_deg=0.2)
                now = time.perf_counter()
                periods.append(now - t_prev)
                t_prev = now
                reads.append(frame.meta["link"]["elapsed_s"])
                if ident.identified:
                    step = ident.attitude * attitude.inv()
                    attitude = ident.attitude
                    err = (ident.attitude * truth[k].inv()).magnitude()
                    errors.append(math.degrees(err) * 3600.0)
    tracked = periods[2:]  # after the pipeline fills (first trigger, first windows)
    return {
        "prefetch": prefetch,
        "lis_s": lis_s,
        "fps": 1.0 / statistics.median(tracked),
        "period_ms": 1e3 * statistics.median(tracked),
        "read_ms": 1e3 * statistics.median(reads[2:]),
        "identified": len(errors),
        "n": len(periods),
        "err_arcsec": statistics.median(errors) if errors else float("nan"),
    }


def _power(rotation, k: int):
    out = rotation
    for _ in range(k - 1):
        out = rotation * out
    return out


def link_budget_rows() -> list[str]:
    """The link budget of docs/serial-protocol.md section 9 (computed, not measured)."""
    rates = [("115200", 11520.0), ("460800", 46080.0), ("921600", 92160.0)]
    rates += [("3 Mbaud", 3e5), ("USB-CDC ~1 MB/s", 1e6)]

    def wire(n_image: int, extra: int) -> int:
        return n_image + math.ceil(n_image / 65532) * 22 + extra

    cases = [(f"full 1024x1024, {b}-bit", wire(packed_size(1 << 20, b), 58)) for b in (8, 12, 16)]
    for n, w, b in [(15, 16, 12), (15, 16, 16), (30, 16, 12), (15, 32, 12)]:
        image = 4 * n + packed_size(n * w * w, b)
        cases.append((f"{n} windows {w}x{w}, {b}-bit", wire(image, 58 + 26 + 24 + 4 * n)))
    rows = ["| read-out | bytes | " + " | ".join(r for r, _ in rates) + " |"]
    rows.append("|---|---:|" + "---:|" * len(rates))
    for name, b in cases:
        cells = [
            f"{b / r:.1f} s" if b / r >= 1 else f"{1e3 * b / r:.0f} ms ({r / b:.0f}/s)"
            for _, r in rates
        ]
        rows.append(f"| {name} | {b:,} | " + " | ".join(cells) + " |")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="short run (no 2-frame fault capture)"
    )
    args = parser.parse_args()
    quick = args.quick
    n_frames = 5 if quick else 15
    lines: list[str] = []

    def out(text: str = "") -> None:
        print(text, flush=True)
        lines.append(text)

    out("# Hardware benchmark")
    out()
    out(
        f"Python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs "
        f"(load average {os.getloadavg()[0]:.1f} at the start; other jobs share them, so pty "
        f"numbers vary); thread pools pinned to 1; {'quick' if quick else 'full'} run "
        f"(`benchmarks/hardware.py{' --quick' if quick else ''}`)."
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
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        rng = np.random.default_rng(2)
        for name, shape in (("frames16", (1024, 1024)), ("small16", (256, 256))):
            (tmp / name).mkdir()
            for i in range(2 if name == "frames16" else 1):
                img = rng.integers(0, 1 << 16, shape).astype(np.uint16)
                write_frame(
                    Frame(image=img, exposure_s=0.1), tmp / name / f"f{i}.npz", sidecar=False
                )
        out(f"## Frames over an unpaced pty (raw pty baseline {raw:.0f} MB/s, same run)")
        out()
        out(
            "| format | frame | faults | median frame ms | frames/s | image MB/s (median) | "
            "ratio to raw pty | retries | failed |"
        )
        out("|---|---|---|---:|---:|---:|---:|---:|---:|")

        def row(result: dict, faults: str) -> None:
            h, w = result["shape"]
            out(
                f"| {result['bits']}-bit | {w}x{h} | {faults} | {result['frame_ms']:.1f} | "
                f"{result['frames_per_s']:.1f} | {result['payload_mb_s']:.2f} | "
                f"{result['payload_mb_s'] / raw:.2f} | {result['retries']} | "
                f"{result['failed']}/{result['n']} |"
            )

        with EmulatorProcess(tmp / "frames16") as emu:
            for bits in (8, 12, 16):
                row(bench_frames(emu.port, bits, n_frames), "none")
        with EmulatorProcess(tmp / "frames16", "--corrupt-rate", "0.05") as emu:
            row(bench_frames(emu.port, 12, n_frames), "5% answers corrupted")
        faults = ("--corrupt-rate", "0.05", "--drop-rate", "0.02", "--rx-drop-rate", "0.005")
        with EmulatorProcess(tmp / "frames16", *faults) as emu:
            result = bench_frames(emu.port, 16, 3 if quick else 6, roi=(0, 0, 128, 128))
            row(result, "5% corrupt + 2% tx / 0.5% rx bytes dropped")
        out()
        if not quick:
            out("## Faults through the command line: `capture --count 2`, 16-bit 1024x1024")
            out()
            out(
                "| faults | exit | wall s | byte-identical | effective kB/s | requests | retries | final chunks, B |"
            )
            out("|---|---:|---:|---|---:|---:|---:|---|")
            for drop in ("0.02", "0.10"):
                r = bench_cli_faults(tmp, drop)
                link = r.get("link") or {}
                rate = link.get("effective_bytes_per_s", float("nan")) / 1e3
                out(
                    f"| 5% corrupt + {float(drop):.0%} dropped | {r['exit']} | {r['wall_s']:.1f} | "
                    f"{r.get('identical', 'no frame (failure reported)')} | {rate:.1f} | "
                    f"{link.get('requests', '-')} | {link.get('retries', '-')} | "
                    f"{r.get('chunks', '-')} |"
                )
                if r["exit"]:
                    out(f"|  | error: `{r['error']}` | | | | | | |")
            out()
        out(
            f"## A paced link: `emulate --pty --baud {BAUD}` (paced byte rate {BAUD / 10:,.0f} B/s)"
        )
        out()
        out(
            "| frame | protocol | max payload | latency | READs in flight | effective B/s | fraction of baud/10 |"
        )
        out("|---|---|---:|---:|---:|---:|---:|")
        cases = [
            ("small16", 2, 0.0, 65536),
            ("small16", 1, 10.0, 4096),
            ("small16", 2, 10.0, 4096),
        ]
        if not quick:
            cases.insert(0, ("frames16", 2, 0.0, 65536))
        for frames_dir, version, latency, payload in cases:
            rate, window, shape = bench_paced(
                tmp, version=version, latency_ms=latency, payload=payload, frames_dir=frames_dir
            )
            out(
                f"| {shape[1]}x{shape[0]} 16-bit | v{version} | {payload} | {latency:g} ms | "
                f"{window} | {rate:,.0f} | {rate / (BAUD / 10):.3f} |"
            )
        out()
        frames_dir, truth = slew_frames(tmp, 12 if quick else 30)
        out(f"## Windowed tracking at {BAUD} baud (seed sensor, 15 windows of 16x16 px, 12-bit)")
        out()
        out(
            "Exposure 0.1 s, the next one triggered as the read-out starts; per frame: "
            "SET_WINDOWS, CAPTURE, TRIGGER, READ, `frame_stars` (one `find_stars` over the "
            "stacked windows, PSF width from the lost-in-space frame, no residual deblending) "
            "and `identify` with the previous attitude as prior. `prefetch=1`: the next frame "
            "is read while this one is processed (windows predicted two frames ahead)."
        )
        out()
        out(
            "| host | lost-in-space full frame | tracking frames/s (median) | period ms | read-out ms | identified | median attitude error |"
        )
        out("|---|---:|---:|---:|---:|---:|---:|")
        for prefetch in (False, True):
            track = bench_tracking(frames_dir, truth, prefetch=prefetch)
            out(
                f"| {'prefetch=1' if prefetch else 'sequential'} | {track['lis_s']:.1f} s | "
                f"{track['fps']:.1f} | {track['period_ms']:.0f} | {track['read_ms']:.0f} | "
                f"{track['identified']}/{track['n']} | {track['err_arcsec']:.1f} arcsec |"
            )
    out()
    out("## The link budget (computed from the protocol's byte counts, not measured)")
    out()
    for text in link_budget_rows():
        out(text)
    atomic_write_text(RESULTS, "\n".join(lines) + "\n")
    print(f"\nwrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
