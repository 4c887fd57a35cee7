"""Lost-in-space then tracking through a serial camera: full frames, windows, on-board stars."""

from __future__ import annotations

import json

import numpy as np
import pytest

from startrack.attitude import from_radec_roll
from startrack.camera import Camera
from startrack.cli.main import main
from startrack.hardware import open_source
from startrack.hardware.serial import PtyEmulator
from startrack.hardware.simulated import AttitudeProfile, SimulatedSource
from startrack.hardware.windows import WindowSet, frame_stars, predicted_positions
from startrack.identify import identify

SEED = Camera.seed_default()
ORION = AttitudeProfile(kind="fixed")  # the default profile is random
# Seed sensor: 15 um / 43.3 mm = 71 arcsec/px.  Bright-star centroids are good
# to ~0.05 px (3.6 arcsec); with >= 10 stars over a ~400 px lever arm the
# attitude (roll included) is good to ~2 arcsec rms: 20 arcsec is > 4 sigma.
ATTITUDE_TOL_ARCSEC = 20.0


def _error_arcsec(found, truth) -> float:
    return float(np.degrees((found * truth.inv()).magnitude()) * 3600.0)


def test_on_board_centroids_alone_identify_the_attitude():
    sim = SimulatedSource(SEED, profile=ORION, rng=11)
    truth = SimulatedSource(SEED, profile=ORION, rng=11).frame(0)
    with PtyEmulator(sim) as emu:
        spec = f"serial:{emu.port}?centroids=onboard&count=1&timeout_s=20"
        with open_source(spec) as source:
            (frame,) = list(source)
    assert frame.image.size == 0  # no pixels crossed the link
    assert frame.meta["centroids_from"] == "camera"
    stars = frame_stars(frame)
    assert len(stars) > 20
    ident = identify(stars, SEED)
    assert ident.identified
    assert _error_arcsec(ident.attitude, truth.attitude) < ATTITUDE_TOL_ARCSEC


def test_run_identifies_from_on_board_centroids_alone(tmp_path, capsys):
    """`startrack run --source "serial:DEVICE?centroids=onboard"` (issue 17): no pixels cross."""
    sim = SimulatedSource(SEED, profile=ORION, rng=14)
    truth = SimulatedSource(SEED, profile=ORION, rng=14).frame(0)
    out = tmp_path / "run"
    with PtyEmulator(sim) as emu:
        spec = f"serial:{emu.port}?centroids=onboard&count=1&timeout_s=20"
        argv = ["run", "--source", spec, "--frames", "1", "--camera", "seed", "--out", str(out)]
        assert main([*argv, "--no-progress", "--json"]) == 0
    capsys.readouterr()
    (frame,) = json.loads((out / "report.json").read_text())["frames"]
    assert frame["status"] == "identified" and frame["n_stars"] > 20
    found = from_radec_roll(frame["ra_deg"], frame["dec_deg"], frame["roll_deg"])
    assert _error_arcsec(found, truth.attitude) < ATTITUDE_TOL_ARCSEC


def test_tracking_reads_windows_around_the_predicted_stars():
    profile = AttitudeProfile(kind="slew", rate_deg_per_s=(0.1, 0.05, 0.2))
    sim = SimulatedSource(SEED, profile=profile, interval_s=0.2, rng=12)
    truth = SimulatedSource(SEED, profile=profile, interval_s=0.2, rng=12)
    with (
        PtyEmulator(sim) as emu,
        open_source(f"serial:{emu.port}?overlap=1&window_px=16&timeout_s=20") as source,
    ):
        frames = iter(source)
        first = next(frames)  # lost in space on a full frame
        assert WindowSet.from_frame(first) is None
        lis = identify(frame_stars(first), SEED)
        assert lis.identified
        attitude, vectors = lis.attitude, lis.icrs_vectors[:15]
        psf = frame_stars(first).meta["psf_sigma_px"]
        for k in (1, 2, 3):
            source.track(predicted_positions(SEED, attitude, vectors))
            frame = next(frames)
            windows = WindowSet.from_frame(frame)
            assert windows is not None and windows.n == 15 and windows.size_px == (16, 16)
            stars = frame_stars(frame, psf_sigma_px=psf, deblend_residuals=False)
            assert len(stars) >= 10
            ident = identify(stars, SEED, prior=attitude, prior_sigma_deg=0.2)
            assert ident.identified and ident.mode == "tracking"
            assert _error_arcsec(ident.attitude, truth.frame(k).attitude) < (ATTITUDE_TOL_ARCSEC)
            attitude = ident.attitude
        source.track(None)  # lost again: back to a full frame
        assert WindowSet.from_frame(next(frames)) is None


def test_predicted_positions_are_the_camera_projection():
    sim = SimulatedSource(SEED, profile=ORION, rng=13)
    truth = sim.frame(0)
    t = truth.stars[truth.stars["in_frame"]][:30]
    ra, dec = np.radians(t["ra_deg"]), np.radians(t["dec_deg"])
    vectors = np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    pos = predicted_positions(SEED, truth.attitude, vectors)
    # The renderer's truth pixel positions of the same (epoch-propagated)
    # directions: a projection error would show as px-level offsets.
    assert pos.shape == (30, 2)
    assert np.max(np.hypot(pos[:, 0] - t["x_px"], pos[:, 1] - t["y_px"])) < 0.5


@pytest.mark.parametrize("bad", ["centroids=sky", "window_px=0"])
def test_bad_tracking_options_are_clear(bad, make_images, emulator):
    from startrack.errors import ConfigError

    emu = emulator(make_images(8, n=1))
    with pytest.raises(ConfigError, match=bad.split("=")[0]):
        open_source(f"serial:{emu.port}?{bad}")


def test_prefetch_reads_ahead_in_order_and_hands_errors_to_the_caller(make_images, emulator):
    from startrack.errors import CameraDisconnected
    from startrack.hardware.serial import FaultConfig

    images = make_images(16, n=4, shape=(24, 32))
    emu = emulator(images, faults=FaultConfig(disconnect_after=3))
    spec = f"serial:{emu.port}?prefetch=1&reconnects=0&window_px=4"
    with open_source(spec) as source:
        frames = iter(source)
        first = next(frames)
        # The second frame is already being read: windows apply from the third.
        source.track([[5, 5], [20, 10]])
        second, third = next(frames), next(frames)
        with pytest.raises(CameraDisconnected, match="camera disconnected"):
            next(frames)  # the hang-up happened in the reader thread
    assert first.image.tobytes() == images[0].tobytes()
    assert second.image.tobytes() == images[1].tobytes()
    windows = WindowSet.from_frame(third)
    assert windows is not None and windows.n == 2
    assert windows.images[0].tobytes() == images[2][3:7, 3:7].tobytes()
