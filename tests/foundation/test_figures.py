"""startrack.figures: pyplot-free figures saved atomically at figsize x 110 dpi."""

from __future__ import annotations

import struct

import pytest

from startrack.errors import FrameIOError
from startrack.figures import new_figure, save_figure, write_plots


def _png_size_px(path) -> tuple[int, int]:
    """Width and height from the PNG's IHDR chunk (PNG spec, section 11.2.2)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_saved_png_has_figsize_times_110_dpi_pixels(tmp_path):
    fig = new_figure((3.0, 2.0))
    fig.subplots().plot([0, 1], [0, 1])
    out = save_figure(fig, tmp_path / "a.png")
    assert out == tmp_path / "a.png"
    assert _png_size_px(out) == (330, 220)


def test_tight_crops_to_the_drawn_content(tmp_path):
    fig = new_figure((6.0, 6.0))
    fig.text(0.5, 0.5, "x")
    full = _png_size_px(save_figure(fig, tmp_path / "full.png"))
    tight = _png_size_px(save_figure(fig, tmp_path / "tight.png", tight=True))
    assert full == (660, 660)
    assert tight[0] < 100 and tight[1] < 100


def test_mkdir_and_missing_directory(tmp_path):
    fig = new_figure((1.0, 1.0))
    assert save_figure(fig, tmp_path / "new" / "a.png", mkdir=True).is_file()
    with pytest.raises(FrameIOError, match="missing"):
        save_figure(fig, tmp_path / "missing" / "a.png")


def test_failed_save_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "a.png"
    target.write_bytes(b"old")
    fig = new_figure((1.0, 1.0))

    def half_written(fname, **kwargs):
        with open(fname, "wb") as fh:
            fh.write(b"\x89PNG half")
        raise RuntimeError("disk gone")

    monkeypatch.setattr(fig, "savefig", half_written)
    with pytest.raises(RuntimeError, match="disk gone"):
        save_figure(fig, target)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]


def test_figure_is_not_registered_with_pyplot():
    # A pyplot figure has a canvas manager (a window, even under Agg); ours has none.
    assert new_figure((1.0, 1.0)).canvas.manager is None


def test_write_plots_lists_the_plots_written_in_order(tmp_path):
    def draw(result, path):
        fig = new_figure((1.0, 1.0))
        fig.text(0.5, 0.5, result)
        return save_figure(fig, path)

    def nothing_to_show(result, path):
        return None

    written = write_plots(
        "x",
        tmp_path,
        (
            ("b plot", "b.png", draw),
            ("empty", "e.png", nothing_to_show),
            ("a plot", "a.png", draw),
        ),
    )
    assert list(written.items()) == [("b plot", "b.png"), ("a plot", "a.png")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.png"]
    assert _png_size_px(tmp_path / "a.png") == (110, 110)
