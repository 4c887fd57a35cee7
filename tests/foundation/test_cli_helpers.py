"""The argparse helpers every command shares (``startrack.cli._common``)."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from startrack.centroid import METHODS
from startrack.cli._common import (
    add_centroid_method,
    add_epoch_argument,
    add_output_flags,
    add_vector_argument,
    args_for,
    progress_option,
)
from startrack.cli.main import ArgumentParser, build_parser


def _parser() -> ArgumentParser:
    return ArgumentParser(prog="t")


def test_output_flags_and_progress_option():
    p = _parser()
    add_output_flags(p, progress=True)
    assert progress_option(p.parse_args([])) is None  # automatic: a bar on a terminal
    assert progress_option(p.parse_args(["--no-progress"])) is False
    assert p.parse_args(["--json"]).json is True
    bare = _parser()
    add_output_flags(bare)  # no progress bar to switch off: no --no-progress
    with pytest.raises(SystemExit):
        bare.parse_args(["--no-progress"])


def test_vector_argument_takes_one_finite_float_per_name(capsys):
    p = _parser()
    add_vector_argument(p, "--v", metavar=("X", "Y", "Z"), help="a vector")
    assert p.parse_args(["--v", "1", "-2.5", "3e3"]).v == [1.0, -2.5, 3000.0]
    for bad in (["--v", "1", "2"], ["--v", "1", "nan", "2"]):
        with pytest.raises(SystemExit) as info:
            p.parse_args(bad)
        assert info.value.code == 2
    assert "must be finite, got 'nan'" in capsys.readouterr().err


def test_epoch_argument_is_one_finite_julian_year_in_every_command(capsys):
    p = _parser()
    add_epoch_argument(p, default="the frames' time")
    assert p.parse_args([]).epoch_jyear is None
    assert p.parse_args(["--epoch-jyear", "1991.25"]).epoch_jyear == 1991.25
    assert "(default: the frames' time)" in " ".join(p.format_help().split())
    # render and pipeline matches take the same flag: NaN is refused by both (exit 2).
    top = build_parser()
    for argv in (
        ["render", "--ra-deg", "0", "--dec-deg", "0", "--roll-deg", "0", "--out", "x.fits"],
        ["matches", "id.json", "--out", "m.ecsv"],
    ):
        with pytest.raises(SystemExit) as info:
            top.parse_args([*argv, "--epoch-jyear", "nan"])
        assert info.value.code == 2
        assert "must be finite, got 'nan'" in capsys.readouterr().err


def test_actions_are_required_and_land_in_name_command(capsys):
    top = _parser()
    actions = top.add_subparsers(dest="command").add_actions("thing", help="things")
    actions.add_parser("show")
    assert top.parse_args(["thing", "show"]).thing_command == "show"
    with pytest.raises(SystemExit) as info:
        top.parse_args(["thing"])
    assert info.value.code == 2
    assert "required: ACTION" in capsys.readouterr().err


def test_a_command_runs_its_handler_and_shows_the_handler_docstring_as_description():
    def _handler(args: argparse.Namespace) -> int:
        """Do the thing to FILE.

        In two paragraphs.
        """
        return 7

    top = _parser()
    cmd = top.add_subparsers(dest="command").add_command("thing", _handler, help="one line")
    cmd.add_argument("file")
    args = top.parse_args(["thing", "f.txt"])
    assert args.func is _handler
    assert args.func(args) == 7
    assert cmd.description == "Do the thing to FILE.\n\nIn two paragraphs."
    assert "one line" in top.format_help()


def test_centroid_method_choices_are_the_library_methods(capsys):
    p = _parser()
    add_centroid_method(p, "--method", help=None)
    assert p.parse_args([]).method == "iwcog"
    for method in METHODS:  # every method of the centroid package, and no other
        assert p.parse_args(["--method", method]).method == method
    with pytest.raises(SystemExit) as info:
        p.parse_args(["--method", "median"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert all(repr(m) in err for m in METHODS)
    assert "one of: " + ", ".join(METHODS) in " ".join(p.format_help().split())


def test_building_the_parser_does_not_import_the_packages_that_own_the_choices():
    # The choices are the libraries' own lists, looked up only when needed.
    code = (
        "import sys; from startrack.cli.main import build_parser; build_parser(); "
        "print('startrack.centroid' in sys.modules, 'startrack.calibrate' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False False"


def test_ground_methods_are_the_library_procedures(capsys):
    from startrack.calibrate.ground.sequence import METHODS as GROUND_METHODS

    top = build_parser()
    for method in GROUND_METHODS:
        assert top.parse_args(["calibrate", "ground", method]).method == method
    with pytest.raises(SystemExit) as info:
        top.parse_args(["calibrate", "ground", "wobble"])
    assert info.value.code == 2
    assert "invalid choice: 'wobble'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["calibrate", "reproduce-paper"],
        ["calibrate", "ground", "tilt"],
        ["demo"],
        ["hardware", "emulate", "--pty"],
        ["render", "--ra-deg", "0", "--dec-deg", "0", "--roll-deg", "0", "--out", "x.fits"],
    ],
)
def test_seeds_are_non_negative_integers(capsys, argv):
    # numpy refuses a negative seed with a traceback: the flag refuses it in one line.
    top = build_parser()
    assert top.parse_args([*argv, "--seed", "7"]).seed == 7
    with pytest.raises(SystemExit) as info:
        top.parse_args([*argv, "--seed", "-1"])
    assert info.value.code == 2
    assert "argument --seed: must be >= 0, got -1" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["matches", "id.json", "--out", "m.ecsv"], "--sigma-px"),
        (["centroid", "f.fits"], "--threshold-sigma"),
        (["calibrate", "ground", "coefficient"], "--fov-deg"),
        (["calibrate", "ground", "coefficient"], "--cone-angle-deg"),
        (
            ["calibrate", "sky", "f.tif", "--camera", "c.toml", "--out", "o.toml"],
            "--wavelength-um",
        ),
    ],
)
@pytest.mark.parametrize("value", ["nan", "0", "-1", "inf"])
def test_positive_float_flags_refuse_nan_and_non_positive_in_one_line(capsys, argv, flag, value):
    top = build_parser()
    with pytest.raises(SystemExit) as info:
        top.parse_args([*argv, f"{flag}={value}"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert f"argument {flag}: value must be finite and > 0, got '{value}'" in err
    assert top.parse_args([*argv, f"{flag}=0.25"]) is not None  # a positive value parses


def test_relative_humidity_is_a_probability(capsys):
    top = build_parser()
    argv = [
        "calibrate",
        "sky",
        "f.tif",
        "--camera",
        "c.toml",
        "--out",
        "o.toml",
        "--relative-humidity",
    ]
    for bad in ("nan", "-0.1", "1.5"):
        with pytest.raises(SystemExit) as info:
            top.parse_args([*argv, bad])
        assert info.value.code == 2
    assert top.parse_args([*argv, "1"]).relative_humidity == 1.0


def test_args_for_picks_the_named_flags():
    ns = argparse.Namespace(a=1, b="x", c=None)
    assert args_for(ns, ("a", "c")) == {"a": 1, "c": None}
    with pytest.raises(AttributeError):
        args_for(ns, ("d",))


@pytest.mark.parametrize("command", ["camera", "catalog", "calibrate", "hardware", "scenario"])
def test_every_action_command_needs_its_action(command, capsys):
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args([command])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "ACTION" in err
