"""Rendered truth with a frame time: ``startrack render --time`` and the observer flags.

The reference for the pixel shifts is written out here: Earth's barycentric
velocity from astropy (ERFA ``epv00``, not the DE421 the renderer uses), the
exact relativistic aberration of a photon direction (Lorentz transformation),
and the pinhole formula of docs/conventions.md.  What that reference leaves
out (the Sun's deflection, a few mas here, and annual parallax, at most the
brightest parallax in the field) sets the tolerance.
"""

from __future__ import annotations

import json
import math
import socket
import warnings

import astropy.units as u
import numpy as np
import pytest
from astropy.coordinates import get_body_barycentric_posvel
from astropy.io import fits
from astropy.time import Time

from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.cli.main import main
from startrack.frames import read_frame
from startrack.render import Renderer
from startrack.sky import Observer
from startrack.sky.timescale import FutureLeapSecondWarning

C_KM_S = 299_792.458
MAS_PER_PX = 0.015 / 43.3 * 180 / math.pi * 3600e3  # the seed camera: 71.4 arcsec/px
TIME = "2027-03-21T00:00:00"
ORBIT_VELOCITY = (0.0, 4.5, 6.0)  # 7.5 km/s
# ~40 deg from the apex of Earth's motion on that date (RA ~270, Dec ~ -23): the
# field is compressed by v/c cos(40 deg) = 8e-5, +-0.04 px across it; the Sun is
# ~60 deg away (its light deflection there: 7 mas = 1e-4 px).
BORESIGHT = ("305.0", "-5.0", "20.0")


def _render(tmp_path, name, *extra):
    out = tmp_path / f"{name}.fits"
    argv = ["render", "--ra-deg", BORESIGHT[0], "--dec-deg", BORESIGHT[1]]
    argv += ["--roll-deg", BORESIGHT[2], "--noiseless", "--mag-limit", "6.5", "--out", str(out)]
    assert main([*argv, *extra]) == 0
    return out, json.loads(out.with_suffix(".json").read_text())


def _aberrated(n, beta):
    """Exact aberration of unit vectors n (toward the sources) for velocity beta = v/c."""
    b2 = beta @ beta
    gamma = 1.0 / math.sqrt(1.0 - b2)
    nb = n @ beta
    out = n + gamma * beta[None, :] + ((gamma - 1.0) * nb / b2)[:, None] * beta[None, :]
    out /= (gamma * (1.0 + nb))[:, None]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _pinhole_px(q_xyzw, u_icrs, cam):
    from scipy.spatial.transform import Rotation

    s = Rotation.from_quat(q_xyzw).apply(u_icrs)
    x_mm = cam.x0_mm - cam.f_mm * s[:, 0] / s[:, 2]
    y_mm = cam.y0_mm - cam.f_mm * s[:, 1] / s[:, 2]
    return (
        x_mm / cam.pitch_mm + (cam.width_px - 1) / 2,
        y_mm / cam.pitch_mm + (cam.height_px - 1) / 2,
    )


def test_time_and_velocity_move_the_truth_by_what_v_over_c_predicts(tmp_path):
    """Issue 13 must-show: the rendered frame's truth x_px, y_px is the apparent position."""
    t = Time(TIME, scale="utc")
    epoch = f"{t.jyear:.10f}"  # the same proper motion in both frames
    _, plain = _render(tmp_path, "plain", "--epoch-jyear", epoch)
    _, moved = _render(
        tmp_path, "moved", "--time", TIME, "--observer-velocity-km-s", *map(str, ORBIT_VELOCITY)
    )
    assert plain["aberration"] is False and moved["aberration"] is True
    a = {s["hip"]: s for s in plain["stars"] if s["in_frame"]}
    b = {s["hip"]: s for s in moved["stars"] if s["in_frame"]}
    hips = sorted(set(a) & set(b))
    assert len(hips) > 40
    dx = np.array([b[h]["x_px"] - a[h]["x_px"] for h in hips])
    dy = np.array([b[h]["y_px"] - a[h]["y_px"] for h in hips])

    # Independent prediction: astropy's Earth velocity + the orbit, exact aberration.
    _, earth_v = get_body_barycentric_posvel("earth", t.tdb)
    v = earth_v.xyz.to_value(u.km / u.s) + np.asarray(ORBIT_VELOCITY)
    np.testing.assert_allclose(moved["observer_bcrs_velocity_km_s"], v, atol=0.01)
    ra = np.radians([a[h]["ra_deg"] for h in hips])
    dec = np.radians([a[h]["dec_deg"] for h in hips])
    n = np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], -1)
    cam = Camera.seed_default()
    q = plain["attitude"]["q_cam_from_icrs_xyzw"]
    x0, y0 = _pinhole_px(q, n, cam)
    x1, y1 = _pinhole_px(q, _aberrated(n, v / C_KM_S), cam)
    # Left out of the prediction: parallax (<= the field's largest) and deflection.
    cat = Catalog.load(mag_limit=6.5)
    plx_mas = np.nan_to_num(cat.parallax_mas[cat.index_of(hips)]).max()
    tol_px = (plx_mas + 10.0) / MAS_PER_PX
    assert tol_px < 0.003
    err = np.hypot(dx - (x1 - x0), dy - (y1 - y0))
    assert err.max() < tol_px, f"max {err.max():.5f} px, tolerance {tol_px:.5f}"
    # The effect is there and far above the tolerance: v/c sin(40 deg) = 0.2 px
    # overall, and the field's compression toward the apex (a spread of ~0.05 px).
    assert 0.1 < np.hypot(dx, dy).mean() < 0.4
    assert np.ptp(dx - dx.mean()) + np.ptp(dy - dy.mean()) > 20 * tol_px


def test_sidecar_and_fits_record_the_time_and_observer(tmp_path):
    out, side = _render(
        tmp_path,
        "t",
        "--time",
        TIME,
        "--observer-position-km",
        "6778",
        "0",
        "0",
        "--observer-velocity-km-s",
        *map(str, ORBIT_VELOCITY),
    )
    assert side["timestamp"] == "2027-03-21T00:00:00.000Z"
    assert fits.getheader(out)["DATE-OBS"] == "2027-03-21T00:00:00.000"
    assert side["observer_gcrs_position_km"] == [6778.0, 0.0, 0.0]
    assert side["observer_gcrs_velocity_km_s"] == list(ORBIT_VELOCITY)
    assert side["epoch_jyear"] == pytest.approx(Time(TIME, scale="utc").jyear, abs=1e-6)
    frame = read_frame(out)  # the keys come back in the frame's meta
    assert Observer.from_sidecar(frame.meta, time=frame.timestamp).has_time
    # Without --time: as before, and the sidecar says there is no aberration.
    _, none = _render(tmp_path, "n")
    assert none["aberration"] is False
    assert none["observer_bcrs_velocity_km_s"] is None
    assert none["observer_gcrs_position_km"] is None
    assert none["timestamp"].startswith("2025-12-31T23:58:5")  # J2026.0 (TT) in UTC


def test_a_timestamp_alone_never_switches_aberration_on():
    renderer = Renderer(Camera.seed_default())
    att = (100.0, 30.0, 0.0)
    plain = renderer.render(att, noiseless=True)
    stamped = renderer.render(att, noiseless=True, timestamp="2027-03-21T00:00:00Z")
    assert stamped.meta["aberration"] is False and stamped.timestamp == "2027-03-21T00:00:00Z"
    np.testing.assert_array_equal(plain.stars["x_px"], stamped.stars["x_px"])
    with pytest.raises(ValueError, match="not both"):
        renderer.render(att, timestamp="2027-03-21T00:00:00Z", observer=Observer(time=TIME))


def test_observer_flags_need_a_time_and_a_valid_one(tmp_path, capsys):
    base = ["render", "--ra-deg", "1", "--dec-deg", "2", "--roll-deg", "3"]
    base += ["--out", str(tmp_path / "x.fits")]
    assert main([*base, "--observer-velocity-km-s", "0", "7.5", "0"]) == 2
    assert "need --time" in capsys.readouterr().err
    assert main([*base, "--time", "2027-02-30T00:00:00"]) == 2
    assert "ISO date" in capsys.readouterr().err
    assert main([*base, "--time", TIME, "--observer-velocity-km-s", "3e5", "0", "0"]) == 2
    assert "< c" in capsys.readouterr().err
    assert not (tmp_path / "x.fits").exists()


def test_a_date_past_the_iers_predictions_renders_offline_with_one_warning(tmp_path, monkeypatch):
    def no_network(*args, **kwargs):
        raise OSError("network disabled by the test")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, side = _render(tmp_path, "late", "--time", "2030-06-01T00:00:00")
    assert side["aberration"] is True and side["timestamp"] == "2030-06-01T00:00:00.000Z"
    assert [w.category for w in caught] == [FutureLeapSecondWarning]
