"""The sensor's render tables (camera TOML), the CLI switches, and the per-time body cache."""

from __future__ import annotations

import json

import numpy as np
import pytest

from startrack.cli.main import main
from startrack.errors import ConfigError
from startrack.render.colour import QuantumEfficiency
from startrack.render.environment import Environment
from startrack.render.photometry import Photometry
from startrack.render.sensor_toml import read_render_tables
from startrack.sky.exclusion import ExclusionAngles
from startrack.sky.stray_light import PointSourceTransmittance

RED_QE = """
[photometry.qe_curve]
wavelength_nm = [500.0, 600.0, 700.0, 800.0, 900.0, 1000.0]
qe = [0.0, 0.2, 0.6, 0.8, 0.6, 0.0]
"""


def _camera_file(tmp_path, seed_camera, extra: str):
    lines = ["[camera]"] + [f"{k} = {v!r}" for k, v in seed_camera.to_dict().items()]
    path = tmp_path / "sensor.toml"
    path.write_text("\n".join(lines) + "\n" + extra, encoding="utf-8")
    return path


def test_sensor_tables_load_into_the_configurations(tmp_path, seed_camera):
    path = _camera_file(
        tmp_path,
        seed_camera,
        "[photometry]\nf_number = 2.5\ncolour = true\n"
        + RED_QE
        + "[environment]\nstray_light = false\n[environment.exclusion]\nsun_deg = 30.0\n"
        + "[environment.pst]\noff_axis_deg = [0.0, 180.0]\npst = [1e-6, 1e-9]\n",
    )
    tables = read_render_tables(path)
    phot, env = tables["photometry"], tables["environment"]
    assert phot == Photometry(
        f_number=2.5,
        colour=True,
        qe_curve=QuantumEfficiency(
            (500.0, 600.0, 700.0, 800.0, 900.0, 1000.0), (0.0, 0.2, 0.6, 0.8, 0.6, 0.0)
        ),
    )
    assert env == Environment(
        stray_light=False,
        exclusion=ExclusionAngles(sun_deg=30.0),
        pst=PointSourceTransmittance((0.0, 180.0), (1e-6, 1e-9)),
    )
    assert read_render_tables(_camera_file(tmp_path, seed_camera, "")) == {
        "photometry": None,
        "environment": None,
    }


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ("[photometry]\nqe = 0.5\n", "unknown key.*qe.*allowed"),
        ("[photometry]\ncolour = 'sometimes'\n", "colour must be"),
        ("[environment]\nsun_deg = 30\n", "unknown key.*sun_deg"),
        ("[environment.exclusion]\nsun_deg = 300\n", r"within \[0, 180\]"),
        ("[photometry.qe_curve]\nwavelength_nm = [1.0]\n", "exactly wavelength_nm and qe"),
    ],
)
def test_bad_sensor_tables_are_one_line_errors(tmp_path, seed_camera, extra, match, capsys):
    path = _camera_file(tmp_path, seed_camera, extra)
    with pytest.raises(ConfigError, match=match):
        read_render_tables(path)
    argv = ["render", "--ra-deg", "10", "--dec-deg", "0", "--roll-deg", "0"]
    code = main([*argv, "--camera", str(path), "--out", str(tmp_path / "f.fits")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "f.fits").exists()


def test_cli_photometry_flag_and_the_files_qe_curve(tmp_path, seed_camera):
    """Without a time colours are off ('auto'); --photometry colour turns them on through
    the file's (very red) QE curve: a red star then gains electrons against a blue one."""
    path = _camera_file(tmp_path, seed_camera, "[photometry]\n" + RED_QE)
    electrons = {}
    for mode in ("auto", "hp", "colour"):
        out = tmp_path / f"{mode}.fits"
        argv = ["render", "--ra-deg", "83.7", "--dec-deg", "-0.4", "--roll-deg", "0"]
        argv += ["--camera", str(path), "--noiseless", "--out", str(out), "--photometry", mode]
        assert main(argv) == 0
        side = json.loads(out.with_suffix(".json").read_text())
        assert side["meta"]["photometry"]["colour"] == {"auto": "auto", "hp": False}.get(
            mode, True
        )
        electrons[mode] = {s["hip"]: s["electrons"] for s in side["stars"]}
    assert electrons["auto"] == electrons["hp"]  # no time: Hp-only
    # Betelgeuse (HIP 27989, B-V 1.5) against Rigel (HIP 24436, B-V -0.03), same field.
    gain_red = electrons["colour"][27989] / electrons["hp"][27989]
    gain_blue = electrons["colour"][24436] / electrons["hp"][24436]
    assert gain_red > 2.0 * gain_blue
    argv = ["render", "--ra-deg", "1", "--dec-deg", "0", "--roll-deg", "0", "--no-bodies"]
    code = main([*argv, "--no-stray-light", "--out", str(tmp_path / "x.fits")])
    assert code == 0  # the switches are accepted (no time: nothing to switch off)


def test_bodies_of_a_sequence_are_computed_once_and_vectorised():
    """prepare_frames (one call for all frame times) equals frame-by-frame, and fills the
    cache the per-frame calls then read."""
    import astropy.units as u
    from astropy.time import Time

    from startrack.sky import Observer
    from startrack.sky.body_states import clear_cache, frame_bodies, prepare_frames

    clear_cache()
    times = Time("2027-03-21T00:00:00", scale="utc") + np.arange(5) * 10.0 * u.s
    ang = 0.001 * np.arange(5)
    pos = 6778.0 * np.stack([np.cos(ang), np.sin(ang), np.zeros(5)], axis=1)
    seq = Observer(time=times, gcrs_position_km=pos)
    frames = prepare_frames(seq)
    for k in range(5):
        one = Observer(time=times[k], gcrs_position_km=pos[k])
        fb = frame_bodies(one)
        assert fb is frames[k]  # from the cache: no second ephemeris evaluation
    clear_cache()
    for k in range(5):
        one = frame_bodies(Observer(time=times[k], gcrs_position_km=pos[k]))
        np.testing.assert_allclose(one.direction("moon"), frames[k].direction("moon"), atol=1e-15)
        assert one.v_mag["jupiter"] == pytest.approx(frames[k].v_mag["jupiter"], abs=1e-12)
    with pytest.raises(ConfigError, match="holds 5 frames"):
        frame_bodies(seq)
    with pytest.raises(ConfigError, match="need an observer with a time"):
        prepare_frames(Observer())
