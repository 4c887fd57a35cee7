"""The well near full well: blooming along the columns and the non-linear response.

References: the charge itself (what goes in comes out, to the electron,
until a column's end), the bloom's length from the excess over the room
each pixel has (``floor(E / 2 / (FW - b))`` full pixels each way), the
quadratic response ``Q (1 - beta Q / FW)`` and its photon-transfer curve by
the delta method (``var = f'(Q)^2 Q + read^2``, ``f'(Q) = 1 - 2 beta Q / FW``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from startrack.centroid import find_stars
from startrack.centroid.flags import FLAG_SATURATED
from startrack.errors import ConfigError
from startrack.render import Detector, render_frame

FULL_E = 1000.0
BACKGROUND_E = 100.0


def _noiseless(**changes) -> Detector:
    """Float32 electrons, no noise or background, a 1000 e- well, plus changes."""
    return Detector.ideal().replace(full_well_e=FULL_E, **changes)


def _read(det: Detector, signal_e: np.ndarray, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = det.read_out(signal_e.astype(np.float32), exposure_s=1.0, rng=rng)
    return np.asarray(out.image, np.float64)


def _bloom_reference(excess_e: float, room_e: float) -> tuple[int, float]:
    """Full pixels and the partial pixel's extra charge on each side of a bloom."""
    half = excess_e / 2.0
    return math.floor(half / room_e), half - math.floor(half / room_e) * room_e


@pytest.mark.parametrize("excess_e", [300.0, 4500.0, 12345.5])
def test_blooming_conserves_charge_and_spreads_over_excess_per_room(excess_e):
    # One over-full pixel mid-column on a 100 e- background: its excess spills
    # half up, half down, filling each pixel's room (900 e-) in turn.
    h, w, row, col = 64, 5, 32, 2
    signal = np.full((h, w), BACKGROUND_E)
    signal[row, col] = FULL_E + excess_e
    out = _read(_noiseless(bloom_fraction=1.0), signal)
    assert out.sum() == pytest.approx(signal.sum(), abs=1.0)  # to the electron
    n_full, partial = _bloom_reference(excess_e, FULL_E - BACKGROUND_E)
    column = out[:, col]
    assert np.count_nonzero(column == FULL_E) == 1 + 2 * n_full
    for end in (row - n_full - 1, row + n_full + 1):
        assert column[end] == pytest.approx(BACKGROUND_E + partial, abs=1e-3)
    # Only that column changes: the charge spills along the column, not across.
    others = np.delete(out, col, axis=1)
    assert np.array_equal(others, np.delete(signal, col, axis=1))


def test_blooming_loses_only_what_runs_off_the_column_end():
    # 20 ke- of excess 3 rows from the top: the upward half (10 ke-) fills the 3
    # pixels above (2700 e-) and the rest leaves the column; the downward half stays.
    h, w = 64, 3
    signal = np.full((h, w), BACKGROUND_E)
    signal[3, 1] = FULL_E + 20000.0
    out = _read(_noiseless(bloom_fraction=1.0), signal)
    lost_e = 10000.0 - 3 * (FULL_E - BACKGROUND_E)
    assert signal.sum() - out.sum() == pytest.approx(lost_e, abs=1.0)


def test_bloom_fraction_spills_that_share_of_the_excess():
    h, w = 64, 3
    signal = np.full((h, w), BACKGROUND_E)
    signal[32, 1] = FULL_E + 9000.0
    for fraction in (0.0, 0.25, 1.0):
        out = _read(_noiseless(bloom_fraction=fraction), signal)
        # 0: the plain clip (today's behaviour); the drained share is lost.
        assert signal.sum() - out.sum() == pytest.approx((1 - fraction) * 9000.0, abs=1.0)


def test_blooming_with_noise_conserves_the_expected_charge():
    # The full chain (shot noise, PRNU, dark, read noise, 12-bit ADC): the
    # frame's total charge above bias is the star's expected electrons through
    # the PRNU plus the background's, within 4 sigma of Poisson + read noise +
    # quantisation; without blooming the clipped excess (~1.7e6 e-) is missing.
    shape = (256, 256)
    det = Detector(hot_pixel_fraction=0.0, bloom_fraction=1.0)
    signal = np.zeros(shape, np.float32)
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    star = np.exp(-((xx - 128.3) ** 2 + (yy - 127.6) ** 2) / (2 * 1.5**2))
    signal[:] = star / star.sum() * 2e6
    prnu = det.fixed_pattern(shape).prnu
    bg = det.background_mean_e(shape, 1.0)
    expected = float((signal * prnu).sum() + np.broadcast_to(bg, shape).sum())
    n = shape[0] * shape[1]
    sigma = math.sqrt(expected + n * (det.read_noise_e**2 + det.gain_e_per_adu**2 / 12))
    totals = []
    for fraction in (1.0, 0.0):
        img = det.replace(bloom_fraction=fraction).read_out(
            signal, exposure_s=1.0, rng=np.random.default_rng(5)
        )
        totals.append(float(((np.asarray(img.image, float) - det.bias_adu) * 5.0).sum()))
    assert totals[0] == pytest.approx(expected, abs=4 * sigma)
    assert expected - totals[1] > 100 * sigma  # clipped: the test can tell


def test_nonlinear_response_follows_the_quadratic_at_full_well():
    beta, full = 0.08, 20000.0
    det = Detector.ideal().replace(full_well_e=full, nonlinearity_at_full_well=beta)
    levels = np.array([0.0, 500.0, 5000.0, 12000.0, 19500.0, 30000.0])
    out = _read(det, np.repeat(levels[None, :], 4, axis=0))[0]
    q = np.minimum(levels, full)
    assert out == pytest.approx(q * (1 - beta * q / full), rel=1e-6, abs=1e-3)
    assert out[-1] == pytest.approx(full * (1 - beta), rel=1e-6)  # the deficit at full well


@pytest.mark.parametrize("beta", [0.0, 0.1])
def test_photon_transfer_curve_of_the_nonlinear_response(beta):
    # Flat fields at four levels (256 x 256 each, shot and read noise, 16-bit ADC
    # at 2 e-/ADU): mean and variance against the response and the delta method;
    # linear (beta 0) the PTC's slope is 1 / gain.
    gain, read, full = 2.0, 5.0, 20000.0
    sensor = {"full_well_e": full, "shot_noise": True, "read_noise_e": read}
    adc = {"gain_e_per_adu": gain, "adc_bits": 16, "bias_adu": 200.0}
    det = Detector.ideal().replace(**sensor, **adc, nonlinearity_at_full_well=beta)
    levels = np.array([1000.0, 5000.0, 10000.0, 16000.0])
    side = 256
    signal = np.repeat(levels, side)[:, None] * np.ones((1, side))
    img = _read(det, signal, seed=3).reshape(levels.size, side, side)
    mean = img.mean(axis=(1, 2)) - det.bias_adu
    var = img.var(axis=(1, 2), ddof=1)
    x = levels / full
    slope = 1 - 2 * beta * x
    mean_ref = levels * (1 - beta * x) / gain
    var_ref = (slope**2 * levels + read**2) / gain**2 + 1 / 12
    n = side * side
    assert mean == pytest.approx(mean_ref, abs=4 * float(np.sqrt(var_ref.max() / n)) + 0.01)
    assert var == pytest.approx(var_ref, rel=4 * math.sqrt(2 / (n - 1)))
    if beta == 0:
        fit = np.polyfit(mean, var, 1)[0]
        assert fit == pytest.approx(1 / gain, rel=4 * math.sqrt(2 / (n - 1)))
    else:
        # The curve bends: at 80 % of the well the variance is (1 - 0.16)^2 of linear.
        assert var[-1] < 0.8 * (levels[-1] + read**2) / gain**2


def test_saturation_charge_accounts_for_the_nonlinear_adc_top():
    # 12 bits at 5 e-/ADU and bias 100 top out at 19,977.5 e- of response; with
    # a 10 % deficit at a 30 ke- well that response needs the charge solving
    # Q (1 - 0.1 Q / 30000) = 19977.5.
    det = Detector(full_well_e=30000.0, nonlinearity_at_full_well=0.1)
    top = (4095 + 0.5 - 100) * 5.0
    q = det.saturation_e
    assert q * (1 - 0.1 * q / 30000.0) == pytest.approx(top, rel=1e-9) and q < 30000.0


def test_find_stars_flags_a_bloomed_star_saturated(seed_camera, attitude, place_stars):
    cat = place_stars(seed_camera, attitude, [(300.0, 400.0), (700.0, 600.0)], [-1.0, 5.0])
    det = Detector(bloom_fraction=1.0)
    frame = render_frame(
        seed_camera, attitude, catalog=cat, detector=det, epoch_jyear=2026.0, rng=4
    )
    sat = np.asarray(frame.image, float) >= det.max_adu  # the ADC tops out first
    rows, cols = np.nonzero(sat)
    assert np.ptp(rows) > 3 * np.ptp(cols)  # a bloom: along the column
    table = find_stars(frame)
    d = np.hypot(np.asarray(table["x_px"]) - 300.0, np.asarray(table["y_px"]) - 400.0)
    i = int(np.argmin(d))
    # The bloom moves the centroid along the column (1.5 px here): flagged, it is excused.
    assert d[i] < 5.0 and int(table["flags"][i]) & FLAG_SATURATED


def test_find_stars_flags_a_star_saturated_below_the_nonlinear_full_well(
    seed_camera, attitude, place_stars
):
    # 20 ke- well, 20 % deficit: a full pixel reads 16 ke- / gain + bias, well
    # below the ADC top, so the saturation level must come from the response.
    det = Detector(full_well_e=20000.0, nonlinearity_at_full_well=0.2)
    cat = place_stars(seed_camera, attitude, [(300.0, 400.0)], [-1.0])
    frame = render_frame(
        seed_camera, attitude, catalog=cat, detector=det, epoch_jyear=2026.0, rng=4
    )
    full_adu = 20000.0 * (1 - 0.2) / det.gain_e_per_adu + det.bias_adu
    assert full_adu < det.max_adu and np.max(frame.image) >= full_adu - 0.5
    table = find_stars(frame)
    d = np.hypot(np.asarray(table["x_px"]) - 300.0, np.asarray(table["y_px"]) - 400.0)
    i = int(np.argmin(d))
    assert d[i] < 2.0 and int(table["flags"][i]) & FLAG_SATURATED


def test_well_settings_are_checked():
    with pytest.raises(ConfigError, match="bloom_fraction"):
        Detector(bloom_fraction=1.5)
    with pytest.raises(ConfigError, match="nonlinearity_at_full_well"):
        Detector(nonlinearity_at_full_well=0.6)
    with pytest.raises(ConfigError, match="full well"):
        Detector(full_well_e=None, bloom_fraction=1.0)
