"""Frame times and observers through simulated sources, datasets and ``startrack matches``.

References: the renderer called directly with an :class:`Observer` the test
builds (astropy ``Time`` arithmetic for frame ``i``'s time), and astropy's
ICRS -> GCRS transformation for the apparent directions ``startrack matches``
writes.
"""

from __future__ import annotations

import json
import math

import astropy.units as u
import numpy as np
import pytest
from astropy.coordinates import GCRS, CartesianRepresentation, Distance, SkyCoord
from astropy.table import Table
from astropy.time import Time

from startrack.camera import Camera
from startrack.catalog import CATALOG_EPOCH_JYEAR, Catalog
from startrack.cli.main import main
from startrack.errors import ConfigError
from startrack.hardware.simulated import SimulatedSource
from startrack.pipeline.dataset import DatasetConfig, generate_dataset
from startrack.render import render_frame
from startrack.sky import Observer

TIME = "2027-03-21T00:00:00"
VELOCITY = (0.0, 4.5, 6.0)
MAS = math.pi / 180 / 3600e3


def test_sim_source_frame_i_is_at_time_plus_i_intervals():
    options = {"time": TIME, "observer_velocity_km_s": "0,4.5,6", "interval_s": 600}
    options |= {"ra_deg": 200.0, "dec_deg": -30.0, "count": 3, "noiseless": True, "seed": 1}
    source = SimulatedSource.from_options("", options)
    t0 = Time(TIME, scale="utc")
    for i in (0, 2):
        frame = source.frame(i)
        t_i = t0 + i * 600 * u.s
        assert frame.timestamp == t_i.isot + "Z"
        assert frame.meta["aberration"] is True
        assert frame.meta["observer_gcrs_velocity_km_s"] == list(VELOCITY)
        # The same frame rendered directly with the observer of that time.
        ref = render_frame(
            source.camera,
            source.plan(i).attitude,
            config=source._base[0],
            noiseless=True,
            observer=Observer(time=t_i, gcrs_velocity_km_s=VELOCITY),
        )
        np.testing.assert_allclose(frame.stars["x_px"], ref.stars["x_px"], atol=1e-9)
        np.testing.assert_array_equal(frame.image, ref.image)
    # Earth's velocity turns by 2 pi / year: 20 minutes move it by 6e-3 km/s.
    dv = np.subtract(
        source.frame(2).meta["observer_bcrs_velocity_km_s"],
        source.frame(0).meta["observer_bcrs_velocity_km_s"],
    )
    assert np.linalg.norm(dv) == pytest.approx(29.8 * 2 * math.pi * 1200 / 3.15576e7, rel=0.05)
    # Without a time: as before, no aberration.
    plain = SimulatedSource.from_options("", {"count": 1, "seed": 1}).frame(0)
    assert plain.meta["aberration"] is False


def test_sim_observer_options_are_checked():
    with pytest.raises(ConfigError, match="observer_velocity_km_s needs time"):
        SimulatedSource.from_options("", {"observer_velocity_km_s": "0,7.5,0"})
    with pytest.raises(ConfigError, match="option 'time'"):
        SimulatedSource.from_options("", {"time": "yesterday"})
    with pytest.raises(ConfigError, match="option 'observer_position_km'"):
        SimulatedSource.from_options("", {"time": TIME, "observer_position_km": "1,2"})


def test_dataset_with_a_time_records_it_per_frame(tmp_path):
    render = {"time": TIME, "observer_velocity_km_s": "0,4.5,6", "interval_s": 10.0}
    cfg = DatasetConfig(n_frames=2, seed=4, camera=Camera.seed_default(), render=render)
    assert DatasetConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    generate_dataset(cfg, tmp_path, progress=False)
    sides = [json.loads((tmp_path / cfg.truth_name(i)).read_text()) for i in range(2)]
    assert [s["timestamp"] for s in sides] == [
        "2027-03-21T00:00:00.000Z",
        "2027-03-21T00:00:10.000Z",
    ]
    assert all(s["aberration"] and s["observer_gcrs_velocity_km_s"] == [0, 4.5, 6] for s in sides)


def _astropy_gcrs(cat: Catalog, hip, t: Time, vel_km_s) -> np.ndarray:
    rows = cat.index_of(hip)
    plx = np.nan_to_num(cat.parallax_mas[rows])  # none (NaN, <= 0): 1 Gpc away
    stars = SkyCoord(
        ra=cat.ra_rad[rows] * u.rad,
        dec=cat.dec_rad[rows] * u.rad,
        distance=Distance(parallax=np.where(plx > 0, plx, 1e-3) * u.mas),
    )
    frame = GCRS(
        obstime=t,
        obsgeoloc=CartesianRepresentation(np.zeros(3) * u.km),
        obsgeovel=CartesianRepresentation(np.asarray(vel_km_s) * u.km / u.s),
    )
    xyz = stars.transform_to(frame).cartesian.xyz.value.T
    return xyz / np.linalg.norm(xyz, axis=1, keepdims=True)


def _angle_mas(a, b):
    return 2 * np.arctan2(np.linalg.norm(a - b, axis=1), np.linalg.norm(a + b, axis=1)) / MAS


@pytest.mark.filterwarnings("ignore::erfa.ErfaWarning")
def test_matches_reads_the_frame_times_and_writes_apparent_directions(tmp_path, capsys):
    ids, sidecars = [], []
    times = [TIME, "2027-04-20T00:00:00"]  # Earth's velocity turns by 30 deg
    for k, (ra, t) in enumerate(zip((120.0, 250.0), times, strict=True)):
        frame, stars, ident = (tmp_path / f"{n}{k}" for n in ("frame", "stars", "id"))
        argv = ["render", "--ra-deg", str(ra), "--dec-deg", "20", "--roll-deg", "0", "--seed"]
        argv += [str(k), "--time", t, "--observer-velocity-km-s", *map(str, VELOCITY)]
        assert main([*argv, "--out", f"{frame}.fits"]) == 0
        assert main(["centroid", f"{frame}.fits", "--out", f"{stars}.ecsv"]) == 0
        assert (
            main(["identify", f"{stars}.ecsv", "--camera", "seed", "--out", f"{ident}.json"]) == 0
        )
        ids.append(f"{ident}.json")
        sidecars.append(f"{frame}.fits")  # the image: its sidecar is found beside it
    capsys.readouterr()
    out = tmp_path / "m.ecsv"
    assert main(["matches", *ids, "--sidecars", *sidecars, "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["apparent"] is True
    table = Table.read(out, format="ascii.ecsv")
    assert table.colnames[:8] == ["frame", "hip", "x_px", "y_px", "sigma_px"] + [
        f"u{a}_icrs" for a in "xyz"
    ]
    u_app = np.stack([table[f"u{a}_app"] for a in "xyz"], -1)
    u_icrs = np.stack([table[f"u{a}_icrs"] for a in "xyz"], -1)
    # Against astropy, per frame at its own time; the catalog at the frames' mid-point
    # epoch (one epoch per call).
    t_all = Time(times, scale="utc")
    cat = Catalog.load(epoch_jyear=CATALOG_EPOCH_JYEAR).at_epoch(t_all.jyear.mean())
    for k, t in enumerate(t_all):
        rows = np.asarray(table["frame"]) == k
        ref = _astropy_gcrs(cat, table["hip"][rows], t, VELOCITY)
        assert _angle_mas(u_app[rows], ref).max() < 1.0
        assert _angle_mas(u_app[rows], u_icrs[rows]).max() > 5000.0
    # One --time for all (here the first frame's) instead of the sidecars (and the
    # same proper-motion epoch, the two frames' mid-point).
    argv = ["matches", ids[0], "--time", TIME, "--observer-velocity-km-s", "0", "4.5", "6"]
    argv += ["--epoch-jyear", repr(float(t_all.jyear.mean()))]
    assert main([*argv, "--out", str(tmp_path / "one.ecsv")]) == 0
    one = Table.read(tmp_path / "one.ecsv", format="ascii.ecsv")
    first = np.asarray(table["frame"]) == 0
    np.testing.assert_allclose(one["ux_app"], table["ux_app"][first], atol=1e-12)
    # Without a time: the contract's columns only, and the command says so.
    capsys.readouterr()
    assert main(["matches", *ids, "--out", str(tmp_path / "plain.ecsv")]) == 0
    assert "aberration not corrected" in capsys.readouterr().out
    assert "ux_app" not in Table.read(tmp_path / "plain.ecsv", format="ascii.ecsv").colnames
    # A frame without a time among frames with one is refused.
    plain_frame = tmp_path / "plain.fits"
    argv = ["render", "--ra-deg", "120", "--dec-deg", "20", "--roll-deg", "0", "--seed", "0"]
    assert main([*argv, "--out", str(plain_frame)]) == 0
    capsys.readouterr()
    argv = ["matches", *ids, "--sidecars", sidecars[0], str(plain_frame), "--out", str(out)]
    assert main(argv) == 2
    assert "some frames record a time" in capsys.readouterr().err
