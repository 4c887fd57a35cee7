"""``startrack hardware``: serial cameras and their emulator.

``emulate`` serves a frame source through the serial protocol on a new
pseudo-terminal (``--pty``, whose path it prints; ``--baud`` paces it like a
real line) or an existing port; ``info`` asks a camera what it is;
``capture`` saves N frames as FITS with the link statistics of each.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from startrack.cli._common import (
    Commands,
    add_output_flags,
    args_for,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    print_json,
    probability,
)
from startrack.fileio import atomic_write_json

__all__ = ["register"]

_DEFAULT_BAUD = 921600


def _add_link_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", required=True, metavar="DEVICE", help="serial device or pyserial URL")
    p.add_argument(
        "--baud", type=positive_int, default=_DEFAULT_BAUD, help="baud rate (default 921600)"
    )
    p.add_argument(
        "--timeout-s", type=positive_float, default=1.0, help="answer timeout, s (default 1)"
    )
    p.add_argument(
        "--retries",
        type=non_negative_int,
        default=8,
        help="resends when nothing comes back (default 8)",
    )
    p.add_argument(
        "--damaged-retries",
        type=non_negative_int,
        default=40,
        metavar="N",
        help="resends when answers come back damaged, counted for a command or an image "
        "offset at the smallest READ chunk (default 40)",
    )


def _link_kwargs(args: argparse.Namespace) -> dict:
    return args_for(args, ("baud", "timeout_s", "retries", "damaged_retries"))


def register(sub: Commands) -> None:
    hsub = sub.add_actions("hardware", help="serial cameras and the camera emulator")

    emu = hsub.add_command(
        "emulate",
        _emulate,
        help="serve frames through the serial protocol (prints the pty path)",
    )
    where = emu.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="open a new pseudo-terminal")
    where.add_argument("--port", metavar="DEVICE", help="serve on an existing serial port")
    emu.add_argument(
        "--baud",
        type=positive_int,
        default=None,
        metavar="B",
        help="line rate: with --pty the emulator sends at B/10 bytes/s (8N1) like a real "
        "UART (default: unpaced); with --port the port's baud rate (default 921600)",
    )
    emu.add_argument(
        "--latency-ms",
        type=non_negative_float,
        default=0.0,
        metavar="MS",
        help="extra delay of every byte to the host, ms (a USB frame, a long line)",
    )
    emu.add_argument(
        "--source",
        default="sim",
        metavar="SPEC",
        help="frame source: sim[?...] | dir:PATH | any source spec (default sim)",
    )
    emu.add_argument(
        "--timed-exposures",
        action="store_true",
        help="CAPTURE takes the exposure time and TRIGGER exposes during the read-out, "
        "as a real sensor (default: frames are ready at once)",
    )
    emu.add_argument(
        "--protocol-version",
        type=int,
        choices=(1, 2),
        default=2,
        help="speak protocol version 1 (one request at a time, no TRIGGER or windows) or 2",
    )
    emu.add_argument(
        "--drop-rate",
        type=probability,
        default=0.0,
        metavar="P",
        help="probability that each transmitted byte is lost",
    )
    emu.add_argument(
        "--rx-drop-rate",
        type=probability,
        default=0.0,
        metavar="P",
        help="probability that each received byte is lost",
    )
    emu.add_argument(
        "--corrupt-rate",
        type=probability,
        default=0.0,
        metavar="P",
        help="probability that an answer packet has a byte altered",
    )
    emu.add_argument(
        "--garbage-rate",
        type=probability,
        default=0.0,
        metavar="P",
        help="probability that an answer is preceded by random bytes",
    )
    emu.add_argument(
        "--delay-ms",
        type=non_negative_float,
        default=0.0,
        metavar="MS",
        help="delay before every answer, ms",
    )
    emu.add_argument(
        "--disconnect-after",
        type=non_negative_int,
        default=None,
        metavar="N",
        help="hang up when asked for frame N+1 (then offer a fresh line)",
    )
    emu.add_argument(
        "--bits",
        type=int,
        choices=range(8, 17),
        default=None,
        metavar="B",
        help="sensor ADC bits, 8..16 (default: 16, or 8 for 8-bit sources)",
    )
    emu.add_argument(
        "--max-payload-bytes",
        type=int,
        default=65536,
        metavar="N",
        help="largest answer payload, i.e. READ chunk + 4 (default 65536)",
    )
    emu.add_argument(
        "--link", metavar="PATH", help="keep a symlink at PATH pointing at the current pty"
    )
    emu.add_argument(
        "--seed", type=non_negative_int, default=None, help="seed of the faults and sim source"
    )

    info = hsub.add_command("info", _info, help="ask a serial camera what it is")
    _add_link_options(info)
    add_output_flags(info)

    cap = hsub.add_command(
        "capture", _capture, help="capture N frames from a serial camera as FITS"
    )
    _add_link_options(cap)
    cap.add_argument(
        "--count", type=non_negative_int, required=True, metavar="N", help="frames to capture"
    )
    cap.add_argument("--out", required=True, metavar="DIR", help="output directory")
    cap.add_argument(
        "--bits", type=int, choices=(8, 12, 16), default=None, help="pixel format on the wire"
    )
    cap.add_argument(
        "--roi",
        type=int,
        nargs=4,
        metavar=("X", "Y", "W", "H"),
        default=None,
        help="region of interest, px",
    )
    cap.add_argument("--exposure-s", type=positive_float, default=None, help="exposure to set, s")
    cap.add_argument("--gain", type=positive_float, default=None, help="analog gain to set")
    cap.add_argument(
        "--window",
        type=positive_int,
        default=None,
        metavar="N",
        help="READs in flight (default: as many as the camera takes, up to 1024; "
        "version-1 cameras: 1)",
    )
    cap.add_argument(
        "--frame-timeout-s",
        type=positive_float,
        default=None,
        metavar="S",
        help="fail a frame not read after S seconds (default: only the retry budget limits it)",
    )
    add_output_flags(cap, json_help="machine-readable summary", progress=True)


def _emulate(args: argparse.Namespace) -> int:
    """Emulate a serial star camera. With --pty, opens a pseudo-terminal and prints its path on
    stdout; hosts open that path with pyserial. Runs until Ctrl-C.
    """
    import signal
    import threading

    from startrack.hardware import open_source
    from startrack.hardware.serial import EmulatorConfig, FaultConfig, PtyEmulator

    faults = FaultConfig(**args_for(args, (f.name for f in dataclasses.fields(FaultConfig))))
    spec = args.source
    source = open_source(spec, rng=args.seed) if spec.startswith("sim") else open_source(spec)
    # Directory sources repeat so the camera never runs dry.
    if getattr(source, "loop", None) is False:
        source.loop = True

    def announce(path: str) -> None:
        print(path, flush=True)
        pace = f", paced at {args.baud} baud" if args.baud and args.pty else ""
        print(
            f"startrack hardware emulate: serving {spec} on {path}{pace}",
            file=sys.stderr,
            flush=True,
        )

    config = EmulatorConfig(
        sensor_bits=args.bits,
        max_payload_bytes=args.max_payload_bytes,
        protocol_version=args.protocol_version,
        timed_exposures=args.timed_exposures,
    )
    emulator = PtyEmulator(
        source,
        config=config,
        faults=faults,
        rng=args.seed,
        port=None if args.pty else args.port,
        on_port=announce,
        **args_for(args, ("link", "baud", "latency_ms")),
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    old = signal.signal(signal.SIGTERM, on_signal)
    emulator.start()
    try:
        while not stop.wait(0.2):
            if emulator.error is not None:
                raise emulator.error
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        emulator.stop()
        source.close()
    stats = emulator.stats
    print(
        f"startrack hardware emulate: served {stats.frames} frames, {stats.answers} answers, "
        f"{stats.bytes_sent} bytes, {stats.hangups} hang-ups",
        file=sys.stderr,
    )
    return 0


def _info(args: argparse.Namespace) -> int:
    from startrack.hardware.serial import SerialCamera
    from startrack.hardware.serial.payloads import CAP_CENTROIDS, CAP_TRIGGER, CAP_WINDOWS

    with SerialCamera(args.port, **_link_kwargs(args)) as cam:
        info = cam.get_info()
        rtt_s = cam.ping()
    names = {CAP_TRIGGER: "trigger", CAP_WINDOWS: "windows", CAP_CENTROIDS: "centroids"}
    result = {
        "port": args.port,
        "protocol_version": info.protocol_version,
        "model": info.model,
        "firmware": info.firmware,
        "sensor_width_px": info.sensor_width_px,
        "sensor_height_px": info.sensor_height_px,
        "bit_depth": info.bit_depth,
        "pixel_formats": list(info.pixel_formats),
        "max_payload_bytes": info.max_payload_bytes,
        "pixel_pitch_um": info.pixel_pitch_um,
        "max_requests_in_flight": info.max_requests_in_flight,
        "capabilities": [name for bit, name in names.items() if info.has(bit)],
        "max_windows": info.max_windows,
        "ping_ms": 1000.0 * rtt_s,
    }
    if args.json:
        print_json(result)
        return 0
    width = max(len(k) for k in result)
    for key, value in result.items():
        print(f"{key:<{width}}  {value}")
    return 0


def _link_summary(stats, baud: int) -> dict:
    """The capture's link statistics (``capture.json`` key ``link``): every
    :class:`~startrack.hardware.serial.link.LinkStats` counter, its effective
    rate and that rate as a fraction of the baud.
    """
    link = stats.to_dict()
    # What the rate is of 8N1 at the nominal baud (a pty ignores the baud).
    rate = link["effective_bytes_per_s"]
    link["fraction_of_baud"] = rate * 10.0 / baud if baud else None
    return link


def _capture(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from startrack.errors import HardwareError
    from startrack.frames import write_frame
    from startrack.hardware.serial import SerialCameraSource

    # Open and configure the camera before touching DIR: an absent camera leaves nothing.
    source = SerialCameraSource(
        args.port,
        count=args.count,
        bits=args.bits,
        roi=None if args.roi is None else tuple(args.roi),
        exposure_s=args.exposure_s,
        gain=args.gain,
        reconnects=0,
        window=args.window,
        frame_timeout_s=args.frame_timeout_s,
        **_link_kwargs(args),
    )
    out = Path(args.out)
    written: list[str] = []
    frames: list[dict] = []
    with source:
        out.mkdir(parents=True, exist_ok=True)
        bar = tqdm(
            total=args.count,
            unit="frame",
            disable=args.no_progress or args.json or not sys.stderr.isatty(),
        )

        def progress(done: int, total: int) -> None:
            bar.set_postfix_str(f"{100 * done // max(total, 1)}% of frame", refresh=True)

        source.on_progress = progress
        try:
            for i, frame in enumerate(source):
                path = write_frame(frame, out / f"frame_{i:06d}.fits")
                written.append(path.name)
                frames.append(
                    {
                        "file": path.name,
                        "frame_id": frame.meta["frame_id"],
                        "link": frame.meta["link"],
                    }
                )
                bar.update()
        except HardwareError as exc:
            raise type(exc)(
                f"{str(exc).splitlines()[0]} (after {len(written)} of {args.count} frames "
                f"written to {out})"
            ) from exc
        finally:
            bar.close()
        info = source.camera.get_info() if source.camera.is_open else None
        stats = source.stats
    summary = {
        "port": args.port,
        "count": len(written),
        "out": str(out),
        "files": written,
        "model": None if info is None else info.model,
        "firmware": None if info is None else info.firmware,
        "protocol_version": None if info is None else info.protocol_version,
        "retries": stats.retries,
        "bytes_received": stats.bytes_received,
        "link": _link_summary(stats, args.baud),
        "frames": frames,
    }
    atomic_write_json(out / "capture.json", summary)
    if args.json:
        print_json(summary)
    else:
        rate = stats.effective_bytes_per_s
        print(
            f"captured {len(written)} frames from {args.port} into {out} "
            f"({rate / 1e3:.1f} kB/s effective, {stats.retries} resent requests)"
        )
    return 0
