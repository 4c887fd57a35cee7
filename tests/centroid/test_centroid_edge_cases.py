"""Degenerate input: a defined result (empty table with a reason, or a clear error)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from astropy.table import Table

from startrack.centroid import (
    FLAG_MASKED_PIXELS,
    find_stars,
    match_to_truth,
    read_image,
    read_stars,
    write_stars,
)
from startrack.cli.main import main
from startrack.errors import ConfigError, FrameFormatError, FrameIOError


@pytest.fixture
def one_star(star_image):
    return star_image((64, 64), [30.3], [33.6], [5000.0], 1.0, rng=1)


def test_nan_pixels(one_star):
    img = one_star.astype(np.float32)
    img[10:20, 10:20] = np.nan
    img[33, 31] = np.nan  # on the star
    t = find_stars(img)
    assert len(t) == 1
    assert t["flags"][0] & FLAG_MASKED_PIXELS
    assert abs(t["x_px"][0] - 30.3) < 0.2 and abs(t["y_px"][0] - 33.6) < 0.2
    assert len(find_stars(np.full((32, 32), np.nan))) == 0


@pytest.mark.parametrize(
    ("image", "reason"),
    [
        (np.zeros((128, 128), dtype=np.uint16), "no pixel above threshold"),
        (np.full((128, 128), 4095, dtype=np.uint16), "no pixel above threshold"),
        (np.zeros((1, 1)), "too small"),
        (np.zeros((2, 50), dtype=np.float32), "too small"),
        (np.full((16, 16), np.nan), "no finite pixel"),
    ],
)
def test_empty_with_reason(image, reason):
    t = find_stars(image)
    assert len(t) == 0
    assert reason in t.meta["reason"]
    assert "x_px" in t.colnames


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int32, np.float32, np.float64])
def test_dtypes(one_star, dtype):
    img = np.clip(one_star / 4.0, 0, 250).astype(dtype)
    t = find_stars(img)
    assert len(t) == 1
    assert abs(t["x_px"][0] - 30.3) < 0.2


def test_rgb_converted_to_luminance(one_star):
    rgb = np.repeat((np.clip(one_star / 4, 0, 255).astype(np.uint8))[..., None], 3, axis=2)
    t = find_stars(rgb)
    assert len(t) == 1


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"method": "median"}, ConfigError),
        ({"threshold_sigma": 0.0}, ConfigError),
        ({"threshold_sigma": float("nan")}, ConfigError),
        ({"psf_sigma_px": -1.0}, ConfigError),
        ({"gain_e_per_adu": 0.0}, ConfigError),
    ],
)
def test_bad_options(one_star, kwargs, error):
    with pytest.raises(error):
        find_stars(one_star, **kwargs)


def test_bad_images():
    with pytest.raises(FrameFormatError, match="2-D"):
        find_stars(np.zeros((4, 4, 4, 4)))
    with pytest.raises(FrameFormatError, match="dtype"):
        find_stars(np.zeros((8, 8), dtype=bool))


def test_match_to_truth_one_to_one():
    cen = Table({"x_px": [10.0, 10.2, 50.0, np.nan], "y_px": [10.0, 10.1, 50.0, 1.0]})
    truth = Table({"x_px": [10.1, 80.0], "y_px": [10.0, 80.0], "in_frame": [True, True]})
    m = match_to_truth(cen, truth, 1.0)
    assert len(m.pairs) == 1 and m.pairs["centroid_index"][0] == 0
    assert m.completeness == 0.5
    assert m.n_false == 3
    assert list(m.missed_indices) == [1]


@pytest.mark.parametrize("suffix", [".ecsv", ".csv", ".fits"])
def test_write_read_roundtrip(one_star, tmp_path, suffix):
    t = find_stars(one_star)
    path = write_stars(t, tmp_path / f"stars{suffix}")
    back = read_stars(path)
    assert np.allclose(back["x_px"], t["x_px"])
    assert list(tmp_path.iterdir()) == [path]  # nothing half-written left behind
    with pytest.raises(FrameFormatError):
        write_stars(t, tmp_path / "stars.txt")
    with pytest.raises(FrameIOError):
        write_stars(t, tmp_path / "missing" / "stars.ecsv")


def test_cli_json_contract(one_star, tmp_path, capsys):
    from PIL import Image

    png = tmp_path / "frame.png"
    Image.fromarray(np.clip(one_star, 0, 65535).astype(np.uint16)).save(png)
    out = tmp_path / "stars.ecsv"
    code = main(["centroid", str(png), "--method", "gauss", "--json", "--out", str(out)])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert {"stars", "n_stars", "time_ms"} <= set(data)
    assert data["n_stars"] == 1 == len(data["stars"])
    assert {"x_px", "y_px", "flux", "snr", "sigma_px", "flags"} <= set(data["stars"][0])
    assert abs(data["stars"][0]["x_px"] - 30.3) < 0.2
    assert len(read_stars(out)) == 1


def test_cli_errors_are_one_line(tmp_path):
    missing = tmp_path / "nope.png"
    r = subprocess.run(
        [sys.executable, "-m", "startrack.cli.main", "centroid", str(missing)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 2
    assert r.stderr.strip().startswith("startrack: error:") and "\n" not in r.stderr.strip()
    with pytest.raises(SystemExit) as exc:
        main(["centroid", str(missing), "--method", "x"])
    assert exc.value.code == 2


@pytest.mark.realsky
def test_real_frames_do_not_crash(realsky_dir: Path):
    files = sorted(p for p in realsky_dir.iterdir() if p.suffix.lower() in (".tiff", ".jpg"))
    assert files
    for path in files:
        img = read_image(path)
        pixels = getattr(img, "image", img)
        assert pixels.ndim == 2
        for method in ("iwcog", "gauss"):
            t = find_stars(img, method=method, max_stars=40 if method == "gauss" else None)
            assert len(t) >= 5, path.name  # every real frame shows stars
            good = t[t["flags"] == 0]
            assert np.all(np.isfinite(good["x_px"])) and np.all(good["sigma_px"] > 0)


@pytest.mark.realsky
def test_real_frames_keep_their_brightest_stars(realsky_dir: Path):
    # The brightest stars of a real, undersampled camera are sharp but extended
    # (several pixels far above the sky): they must never be taken for hot pixels,
    # also when the PSF width cannot be measured from the frame.
    from scipy import ndimage

    from startrack.frames import read_frame

    for path in sorted(realsky_dir.glob("*.tiff")):
        image = read_frame(path).image.astype(np.float64)
        sky = np.median(image)
        level = sky + 0.1 * (image.max() - sky)
        labels, n = ndimage.label(image > level)
        sizes = ndimage.sum_labels(np.ones_like(image), labels, np.arange(1, n + 1))
        centres = ndimage.center_of_mass(image, labels, np.arange(1, n + 1))
        stars = find_stars(image)
        for size, (cy, cx) in zip(sizes, centres, strict=True):
            if size < 4:  # a hot pixel or two may rightly be rejected
                continue
            d = np.hypot(np.asarray(stars["x_px"]) - cx, np.asarray(stars["y_px"]) - cy)
            assert d.min() < 2.0, f"{path.name}: bright star at ({cx:.0f}, {cy:.0f}) missed"


def test_residual_candidates_refuse_stamps_beyond_the_close_pairs_reach():
    """The residual search looks for a peak's stamp among the close pairs only,
    exact while the stamp's inside lies within their reach (half + 3 s_e): a
    15 px stamp for a 0.3 px PSF does not, and says so; its own size serves."""
    from startrack.centroid.deblend import residual_candidates
    from startrack.centroid.stamps import (
        RESULT_FIELDS,
        MethodResult,
        extract_stamps,
        stamp_half_px,
    )

    img = np.zeros((41, 41), np.float32)

    def stamps_of(half):
        one = np.array([20])
        return extract_stamps(
            img, one, one, half, background_adu=np.zeros(1), noise_adu=np.ones(1)
        )

    res = MethodResult(
        **{f: np.zeros(1, int if f in ("flags", "n_iter") else float) for f in RESULT_FIELDS}
    )
    with pytest.raises(ValueError, match="stamp_half_px"):
        residual_candidates(stamps_of(15), res, 0.3, 1.0, 5.0)
    nx, _, _ = residual_candidates(stamps_of(stamp_half_px(0.3)), res, 0.3, 1.0, 5.0)
    assert nx.size == 0


@pytest.mark.parametrize("dtype", ["uint16", "float32"])
def test_big_endian_pixels_give_the_same_stars(seed_frames, dtype):
    """FITS data is big-endian: find_stars measures it as the same pixels in
    native order (the compiled kernels take native arrays only)."""
    native = seed_frames[0].image.astype(dtype)
    swapped = native.astype(native.dtype.newbyteorder(">" if native.dtype.isnative else "<"))
    assert not swapped.dtype.isnative and np.array_equal(swapped, native)
    a, b = find_stars(native, gain_e_per_adu=5.0), find_stars(swapped, gain_e_per_adu=5.0)
    assert len(a) > 100
    for name in ("x_px", "y_px", "flux", "sigma_px", "flags"):
        np.testing.assert_array_equal(np.asarray(b[name]), np.asarray(a[name]))
