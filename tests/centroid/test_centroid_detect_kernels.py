"""The compiled detection kernels against independent references.

The frame pass (3 x 3 binomial sum, threshold, 3 x 3 local maxima), the
union-find labelling and the background's box statistics are checked
against scipy/numpy written out in the test: ``ndimage.correlate`` with the
binomial kernel, neighbour comparisons by array shifts, ``ndimage.label``
on the 2 x 2-binned mask, and sorted samples for the clipped statistics.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from startrack.centroid.background import _box_stats, _integer_box_stats, _pixel_pairs
from startrack.centroid.binomial import _binomial_stack
from startrack.centroid.detect import _column_thresholds, _small_integers
from startrack.centroid.detect_kernels import (
    brightest_first,
    filter_threshold_maxima,
    label_regions,
    raw_peaks,
    region_maxima,
)


def _frame(rng, shape=(96, 130)):
    """Integer noise with stars, a saturated (flat-topped) star and a plateau."""
    h, w = shape
    img = rng.poisson(20.0, size=shape).astype(np.float64)
    yy, xx = np.mgrid[:h, :w]
    for _ in range(25):
        x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
        img += rng.uniform(50, 3000) * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / 2.5)
    img = np.minimum(img, 1500.0)  # flat tops: one maximum per plateau
    img[40:44, 60:66] = 900.0
    return np.rint(img).astype(np.uint16)


def _reference_pass(img, thr_rows, row_box):
    """Detected pixels, their 16x sums and maximum flags, by whole-array numpy."""
    k = np.outer([1, 2, 1], [1, 2, 1]).astype(np.float64)
    f = ndimage.correlate(img.astype(np.float64), k, mode="constant")
    f[0, :] = f[-1, :] = f[:, 0] = f[:, -1] = -np.inf
    thr = thr_rows[row_box]
    above = f > thr
    p = np.pad(f, 1, constant_values=-np.inf)
    h, w = f.shape

    def nb(dy, dx):
        return p[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]

    # Strict against the neighbours before in raster order, non-strict after.
    earlier = [(-1, -1), (-1, 0), (-1, 1), (0, -1)]
    later = [(0, 1), (1, -1), (1, 0), (1, 1)]
    is_max = np.ones_like(above)
    for d in earlier:
        is_max &= f > nb(*d)
    for d in later:
        is_max &= f >= nb(*d)
    idx = np.flatnonzero(above)
    return idx, f.ravel()[idx], is_max.ravel()[idx]


def _run_pass(img, thr_rows, row_box, capacity=None):
    """The detection pass in the arithmetic ``_column_thresholds`` picks for ``img``."""
    h, w = img.shape
    cap = h * w if capacity is None else capacity
    idx = np.empty(cap, np.int64)
    val = np.empty(cap, np.float32)
    is_max = np.empty(cap, np.bool_)
    columns = np.arange(w)  # one mesh column per image column
    thr, lowest = _column_thresholds(img, thr_rows, columns, _small_integers(img))
    n = filter_threshold_maxima(img, thr, lowest, row_box, idx, val, is_max)
    return n, idx, val, is_max, thr.dtype


# (dtype, offset added to the frame, threshold offset, arithmetic expected).  The
# thresholds are whole numbers (a sum equal to one is not above it) or halves.
_PASS_CASES = [
    (np.uint16, 0, 0.0, np.uint16),  # 12-bit pixels: exact uint16 sums
    (np.uint16, 0, 0.5, np.uint16),
    (np.uint16, 3000, 0.0, np.int32),  # 16x sums beyond uint16
    (np.uint16, 0, -1000.5, np.int32),  # a negative threshold: not unsigned
    (np.uint8, 0, 0.0, np.uint16),  # clipped to 0..255 below: flat tops
    (np.int16, -1200, 0.5, np.int32),  # negative pixels
    (np.float32, 0, 0.0, np.float32),
    (np.float64, 0, 0.25, np.float32),
]


@pytest.mark.parametrize(("dtype", "offset", "thr_offset", "arith"), _PASS_CASES)
def test_frame_pass_matches_ndimage(dtype, offset, thr_offset, arith):
    rng = np.random.default_rng(11)
    img = _frame(rng).astype(np.float64) + offset
    if dtype == np.uint8:
        img = np.clip(img, 0, 255)
    img = img.astype(dtype)
    h, w = img.shape
    # Two mesh rows with different thresholds per column.
    base = 20 * 16 + 200.0 + 16 * offset if dtype != np.uint8 else 700.0
    thr_rows = np.stack([np.full(w, base), np.rint(np.linspace(base, base + 600.0, w))])
    thr_rows += thr_offset
    row_box = (np.arange(h) >= 50).astype(np.int64)
    n, idx, val, is_max, got_arith = _run_pass(img, thr_rows, row_box)
    assert got_arith == arith
    ref_idx, ref_val, ref_max = _reference_pass(img, thr_rows.astype(np.float32), row_box)
    assert n == ref_idx.size > 100
    np.testing.assert_array_equal(idx[:n], ref_idx)
    np.testing.assert_array_equal(val[:n], ref_val.astype(np.float32))  # integer sums: exact
    np.testing.assert_array_equal(is_max[:n], ref_max)
    assert ref_max.sum() >= 10  # the stars, one per plateau
    # A capacity too small still counts every pixel (the caller grows the buffers).
    small = 10
    m, idx_s, *_ = _run_pass(img, thr_rows, row_box, capacity=small)
    assert m == n
    np.testing.assert_array_equal(idx_s, ref_idx[:small])


def test_frame_pass_thresholds_on_the_sums():
    """Sums equal to a whole-number threshold are not above it; one more is."""
    img = np.full((9, 12), 10, np.uint16)
    img[4, 5] = 11  # 16x sums: 164 there, 162 on its axes, 161 on its diagonals
    thr_rows = np.full((1, 12), 163.0)
    row_box = np.zeros(9, np.int64)
    n, idx, _, is_max, arith = _run_pass(img, thr_rows, row_box)
    assert arith == np.uint16
    assert n == 1 and idx[0] == 4 * 12 + 5 and is_max[0]
    for thr, expected in ((164.0, 0), (162.0, 1), (161.5, 5), (161.0, 5), (160.0, 9)):
        thr_rows[:] = thr
        assert _run_pass(img, thr_rows, row_box)[0] == expected, thr
    thr_rows[:] = np.nan  # never exceeded
    assert _run_pass(img, thr_rows, row_box)[0] == 0


_SPARSE_MASKS = {
    "last row only, both ends": [(60, 0), (60, 76)],
    "gaps of empty rows": [(0, 5), (0, 6), (1, 7), (33, 40), (34, 41), (59, 3), (60, 2)],
    "one pixel": [(5, 9)],
}


@pytest.mark.parametrize("case", [0, 1, 2, *_SPARSE_MASKS])
def test_labelling_matches_ndimage_label_of_binned_mask(case):
    h, w = 61, 77  # odd sizes: a partial last 2 x 2 cell
    if isinstance(case, int):  # random blobs and isolated pixels
        rng = np.random.default_rng(case)
        seeds = rng.random((h, w)) < 0.02
        mask = ndimage.binary_dilation(seeds, iterations=int(rng.integers(1, 3)))
        mask |= rng.random((h, w)) < 0.01
    else:
        mask = np.zeros((h, w), bool)
        mask[tuple(np.transpose(_SPARSE_MASKS[case]))] = True
    idx = np.flatnonzero(mask)
    lab, area = label_regions(idx, h, w)
    coarse = np.zeros(((h + 1) // 2, (w + 1) // 2), bool)
    ys, xs = np.divmod(idx, w)
    coarse[ys // 2, xs // 2] = True
    ref, n_ref = ndimage.label(coarse, structure=np.ones((3, 3), int))
    assert n_ref > (10 if isinstance(case, int) else 0)
    # ndimage numbers regions in raster order of their first cell, as documented.
    np.testing.assert_array_equal(lab, ref[ys // 2, xs // 2])
    np.testing.assert_array_equal(area, np.bincount(lab, minlength=n_ref + 1))


def _reference_clipped(sample):
    """Mean and std after one 3-sigma clip around the median (sigma from the 16-84 % points)."""
    s = np.sort(sample.astype(np.float64).ravel())
    n = s.size
    p16, p50, p84 = s[round(0.1587 * (n - 1))], s[(n - 1) // 2], s[round(0.8413 * (n - 1))]
    sigma0 = max((p84 - p16) / 2.0, 0.5)
    kept = s[np.abs(s - p50) <= 3.0 * sigma0]
    return kept.mean(), kept.std(ddof=1) / 0.9865


@pytest.mark.parametrize("step", [1, 2])  # 1: every pixel (the filtered sub-grid's)
@pytest.mark.parametrize("dtype", [np.uint16, np.int32, np.float32])
def test_box_statistics_match_sorted_reference(dtype, step):
    """Each box against a sort of its sample; the boxes after the star's and the
    hot pixel's find their histogram clean (levels beyond the clip cleared)."""
    rng = np.random.default_rng(5)
    h, w, box = 128, 192, 64
    img = rng.normal(300.0, 7.0, size=(h, w))
    img[:64, 64:128] += 150.0  # one box brighter
    img[70:80, 10:20] += 5000.0  # a star, in the clipped tail
    img[100, 150] = 60000.0  # a hot pixel beyond the histogram's range
    if np.issubdtype(dtype, np.integer):
        img = np.rint(img)
    img = img.astype(dtype)
    ny, nx = h // box, w // box
    mean, std = _box_stats(img, ny, nx, box, box, step)
    for j in range(ny):
        for i in range(nx):
            sample = img[j * box : (j + 1) * box : step, i * box : (i + 1) * box : step]
            m_ref, s_ref = _reference_clipped(sample.astype(np.float32))
            assert mean[j, i] == pytest.approx(m_ref, rel=1e-9)
            assert std[j, i] == pytest.approx(s_ref, rel=1e-9)
    assert mean[0, 1] == pytest.approx(450.0, abs=1.5)  # 7 / sqrt(1024) * 5 sigma


@pytest.mark.parametrize("step", [1, 2])
@pytest.mark.parametrize("dtype", [np.uint16, np.int32])
def test_box_histogram_is_clean_after_a_box_with_a_hot_pixel(dtype, step):
    """A quiet box holding a faint source and a hot pixel (more levels than
    samples: its histogram is cleared up to the clip range, the rest sample by
    sample), then a wide box whose percentiles would shift by any count left."""
    rng = np.random.default_rng(9)
    h, w, box = 64, 192, 64
    img = rng.normal(500.0, 2.0, size=(h, w))
    img[:, 64:128] = rng.normal(500.0, 25.0, size=(h, 64))  # the wide box
    img[10:30, 10:40] += 12.0 + 30.0 * rng.random((20, 30))  # levels beyond the clip
    img[30, 30] = img[31, 31] = 9000.0  # hot pixels (beyond the histogram)
    img = np.rint(img).astype(dtype)
    mean, std = _box_stats(img, 1, 3, box, box, step)
    for i in range(3):
        sample = img[::step, i * box : (i + 1) * box : step]
        m_ref, s_ref = _reference_clipped(sample.astype(np.float32))
        assert mean[0, i] == pytest.approx(m_ref, rel=1e-9)
        assert std[0, i] == pytest.approx(s_ref, rel=1e-9)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_raw_peaks_match_numpy_argmax(dtype):
    """The brightest of the 3 x 3 pixels, the first in raster order on a tie."""
    rng = np.random.default_rng(3)
    h, w = 23, 31  # odd sizes
    img = rng.integers(0, 4, size=(h, w)).astype(dtype)  # few levels: many ties
    img[5:8, 5:8] = 3  # an all-equal block
    ys, xs = np.mgrid[1 : h - 1, 1 : w - 1]
    mi = (ys * w + xs).ravel()
    offs = np.array([-w - 1, -w, -w + 1, -1, 0, 1, w - 1, w, w + 1])
    nb = mi[:, None] + offs[None, :]
    vals = img.ravel()[nb].astype(np.float64)
    best = np.argmax(vals, axis=1)  # numpy: the first maximum
    pi = np.empty(mi.size, np.int64)
    peak = np.empty(mi.size, np.float64)
    raw_peaks(img, mi, pi, peak)
    np.testing.assert_array_equal(pi, nb[np.arange(mi.size), best])
    np.testing.assert_array_equal(peak, vals[np.arange(mi.size), best])


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.uint16])
def test_integer_box_statistics_on_adversarial_frames(dtype):
    """Odd sizes (remainder rows), all-equal boxes, a cold pixel far below the
    rest, a view that is not contiguous: the histogram against sorted samples."""
    rng = np.random.default_rng(8)
    h, w, box, step = 101, 141, 32, 2
    base = rng.poisson(40.0, size=(h, w + 7)).astype(np.int64)
    base[:32, :32] = 17  # all equal
    base[40, 50] = 0  # cold pixel: the box's minimum far below its median
    base[70:73, 90:93] = 250  # a star
    if dtype == np.int16:
        base -= 60  # negative pixels
    full = base.astype(dtype)
    img = full[:, 3 : 3 + w]  # not contiguous
    ny, nx = h // box, w // box
    by, bx = h // ny, w // nx
    mean, std = _box_stats(img, ny, nx, by, bx, step)
    sy = -(-ny * by // step) // ny
    sx = -(-nx * bx // step) // nx
    for j in range(ny):
        for i in range(nx):
            rows = slice(j * sy * step, (j + 1) * sy * step, step)
            cols = slice(i * sx * step, (i + 1) * sx * step, step)
            m_ref, s_ref = _reference_clipped(img[rows, cols].astype(np.float32))
            assert mean[j, i] == pytest.approx(m_ref, rel=1e-9, abs=1e-12)
            assert std[j, i] == pytest.approx(s_ref, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("dtype", [np.int16, np.uint16])
def test_box_samples_read_as_word_halves_are_the_strided_samples(dtype):
    """16-bit pixels at step 2 are read as the low halves of 32-bit words: the
    statistics equal the strided gather's exactly (negative and full-range
    values, odd sizes, a star), and a row whose last sample is its last pixel
    keeps the strided gather."""
    rng = np.random.default_rng(12)
    info = np.iinfo(dtype)
    for h, w, spread in ((130, 198, 30.0), (97, 161, 3000.0), (64, 64, 1e9)):
        img = rng.normal(0.0 if info.min < 0 else 500.0, spread, size=(h, w))
        img[20:25, 30:35] += 20000.0
        img = np.clip(np.rint(img), info.min, info.max).astype(dtype)
        box = 32
        ny, nx = h // box, w // box
        by, bx = h // ny, w // nx
        sy, sx = -(-ny * by // 2) // ny, -(-nx * bx // 2) // nx
        stats = []
        for pairs in (_pixel_pairs(img, nx * sx, 2), np.empty(0, np.uint32)):
            mean, std = np.empty((ny, nx)), np.empty((ny, nx))
            _integer_box_stats(img, ny, nx, sy, sx, 2, pairs, mean, std)
            stats.append((mean, std))
        assert _pixel_pairs(img, nx * sx, 2).size  # the word path was taken
        np.testing.assert_array_equal(stats[0][0], stats[1][0])
        np.testing.assert_array_equal(stats[0][1], stats[1][1])
    assert _pixel_pairs(np.zeros((4, 9), dtype), 5, 2).size == 0


@pytest.mark.parametrize("max_area", [-1, 6])
def test_candidate_orders_match_numpy_lexsort_and_argsort(max_area):
    """Selection by area and the two stable orders, with many tied values."""
    rng = np.random.default_rng(4)
    n = 3000
    idx = np.sort(rng.choice(10**6, n, replace=False)).astype(np.int64)
    val = (rng.integers(0, 12, n) - 6).astype(np.float32)  # ties, negatives
    zero = np.flatnonzero(val == 0)
    val[zero[::2]] = -0.0  # -0.0 ties with +0.0
    is_max = rng.random(n) < 0.4
    lab = rng.integers(1, 80, n).astype(np.int64)
    lab[::20] = 1  # one region of some 60 maxima: the merge-sort branch (> 32)
    area = rng.integers(1, 10, 80).astype(np.int64)
    area[0] = 0
    area[1] = 4
    mi, ml, mv = region_maxima(idx, val, is_max, lab, area, 2, max_area)
    good = is_max & (area[lab] >= 2)
    if max_area >= 0:
        good &= area[lab] <= max_area
    ri, rl, rv = idx[good], lab[good], val[good]
    order = np.lexsort((-rv, rl))
    np.testing.assert_array_equal(mi, ri[order])
    np.testing.assert_array_equal(ml, rl[order])
    np.testing.assert_array_equal(mv, rv[order])
    keep = rng.random(mi.size) < 0.7
    blended = rng.random(mi.size) < 0.3
    out = brightest_first(mi, ml, mv, blended, keep, 50)
    sel = [a[keep] for a in (mi, ml, mv, blended)]
    order = np.argsort(-sel[2], kind="stable")[:50]
    for got, ref in zip(out, sel, strict=True):
        np.testing.assert_array_equal(got, ref[order])


def test_subgrid_sums_in_uint16_are_exact_up_to_12_bits():
    """The noise ratio's sub-grid sums in uint16 arithmetic, against ndimage, at full scale."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 4096, size=(40, 53)).astype(np.uint16)
    img[9:15, 19:25] = 4095  # a saturated patch: the largest sum, 16 * 4095
    assert _small_integers(img)
    assert not _small_integers(np.where(img == 4095, 4096, img).astype(np.uint16))
    assert not _small_integers(img.astype(np.int16))  # signed: int32 sums
    k = np.outer([1, 2, 1], [1, 2, 1])
    ref = ndimage.correlate(img.astype(np.int64), k, mode="constant")[1:-1:3, 1:-1:3]
    out = np.empty((1, *ref.shape), np.int32)
    _binomial_stack(img[None], 3, out, np.empty(img.shape[1], np.uint16))
    np.testing.assert_array_equal(out[0], ref)
    assert out.max() == 16 * 4095


def test_a_noiseless_frame_gives_an_infinite_snr_not_an_exception():
    """A flat frame with zero noise (``noise_floor_adu=0``): no pattern, one star, SNR inf.

    A noiseless pixel above a flat background is infinitely significant; the
    compiled pattern test and candidate list must say so rather than raise
    ZeroDivisionError (numba's default error model).
    """
    from startrack.centroid.background import estimate_background
    from startrack.centroid.detect import detect_sources
    from startrack.centroid.pattern import row_column_pattern

    img = np.full((128, 128), 100.0)
    img[60:63, 70:73] += np.outer([1, 2, 1], [1, 2, 1]) * 50.0
    bg = estimate_background(img, noise_floor_adu=0.0)
    pattern = row_column_pattern(img, bg)
    for offsets in (pattern.row_adu, pattern.column_adu):  # a flat frame: nothing to remove
        assert offsets is None or not np.any(offsets)
    det = detect_sources(img, bg)
    assert len(det.x_px) == 1
    assert (det.x_px[0], det.y_px[0]) == (71, 61)
    assert np.isposinf(det.filtered_snr[0])
