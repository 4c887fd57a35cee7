"""Star colour term (instrumental - Hp) against an independent synthetic-photometry integral."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.errors import ConfigError
from startrack.render.colour import (
    QuantumEfficiency,
    bv_to_teff_k,
    colour_term_mag,
    electron_factor,
)

BV = (-0.3, 0.0, 0.4, 0.65, 1.0, 1.5, 1.9)


@pytest.mark.parametrize("bv", BV)
def test_colour_term_matches_independent_blackbody_integration(bv, synthetic):
    qe = QuantumEfficiency.front_illuminated_cmos()
    expected = synthetic.delta_mag(bv, qe, "hp")
    assert colour_term_mag(bv, qe=qe) == pytest.approx(expected, abs=1e-3)


def test_colour_term_is_monotonic_and_red_stars_are_brighter_on_silicon(synthetic):
    bv = np.linspace(-0.4, 2.0, 241)
    c = colour_term_mag(bv)
    assert np.all(np.diff(c) < 0)  # redder -> more electrons per Hp magnitude
    assert colour_term_mag(0.0) == pytest.approx(0.0, abs=1e-12)
    assert colour_term_mag(1.5) < -0.3  # an M-type star: ~0.5 mag brighter
    assert colour_term_mag(-0.3) > 0.0
    # A blue-sensitive detector (350-500 nm only) reverses the sign.
    blue = QuantumEfficiency(wavelength_nm=(340.0, 350.0, 500.0, 510.0), qe=(0, 0.8, 0.8, 0))
    assert np.all(np.diff(colour_term_mag(bv, qe=blue)) > 0)
    assert colour_term_mag(1.0, qe=blue) == pytest.approx(
        synthetic.delta_mag(1.0, blue, "hp"), abs=2e-3
    )


def test_missing_colour_and_electron_factor():
    c = colour_term_mag([np.nan, 1.0])
    assert c[0] == 0.0
    assert electron_factor([1.0])[0] == pytest.approx(10 ** (-0.4 * c[1]))
    # Outside the relation's range the colour is clipped, not extrapolated.
    assert colour_term_mag(4.0) == pytest.approx(colour_term_mag(2.0))


def test_ballesteros_gives_the_sun_for_solar_colour():
    """B-V = 0.65 (the Sun) -> 5778 K; IAU nominal solar T_eff is 5772 K."""
    assert bv_to_teff_k(0.65) == pytest.approx(5772.0, abs=60.0)
    assert bv_to_teff_k(0.0) == pytest.approx(10125.0, abs=5.0)  # A0 (Vega ~9600 K)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"wavelength_nm": (400.0,), "qe": (0.5,)}, "length"),
        ({"wavelength_nm": (500.0, 400.0), "qe": (0.5, 0.5)}, "increase"),
        ({"wavelength_nm": (400.0, 500.0), "qe": (0.5, 1.5)}, r"\[0, 1\]"),
    ],
)
def test_bad_qe_tables_are_refused(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        QuantumEfficiency(**kwargs)


# Bessell (2000, PASP 112, 961) Table 2: BT-VT, del(B-V) = (B-V) - (BT-VT), V - Hp for
# B-G main-sequence stars and K-M giants (rows at BT-VT = 0.0, 0.2 ... 1.2).
BESSELL_2000_TABLE_2 = (
    (0.0, -0.005, -0.011), (0.2, -0.021, -0.058), (0.4, -0.026, -0.094),
    (0.6, -0.051, -0.120), (0.8, -0.085, -0.137), (1.0, -0.122, -0.155),
    (1.2, -0.166, -0.162),
)  # fmt: skip


def test_hp_minus_v_of_blackbodies_against_quadrature_and_real_stars(synthetic):
    """V sources (planets, Moon, Earth) go to the Hp scale by Hp - V(B-V).

    Against the independent quad integration through sedpy's V and Hp tables
    to 1 mmag; against Bessell's empirical V - Hp of real stars (zero point
    removed at B-V ~ 0) within 0.06 mag, the blackbody model's own error
    (real spectra have more blue line blanketing; documented in render/colour.py).
    """
    from startrack.render.colour import hp_minus_v_mag

    for bv in (-0.2, 0.3, 0.65, 1.0, 1.4):
        assert hp_minus_v_mag(bv) == pytest.approx(synthetic.delta_mag(bv, "hp", "v"), abs=1e-3)
    zero = -BESSELL_2000_TABLE_2[0][2]
    for bt_vt, dbv, v_minus_hp in BESSELL_2000_TABLE_2[1:]:
        bv = bt_vt + dbv
        empirical = -v_minus_hp - zero
        ours = float(hp_minus_v_mag(bv))
        assert ours > 0 and ours == pytest.approx(empirical, abs=0.06)
    assert hp_minus_v_mag(np.nan) == 0.0


def test_rendered_star_electrons_of_red_and_blue_stars_differ_by_the_colour_term(
    seed_camera, synthetic
):
    """Rendered pixels (not the truth column): colour on/off changes each star's image flux
    by 10^(-0.4 c(B-V)) of the independent integration; red and blue stars of one Hp differ."""
    from startrack.attitude import from_radec_roll
    from startrack.catalog import Catalog, vectors_to_radec
    from startrack.render import Detector, Photometry, render_frame

    att = from_radec_roll(40.0, 10.0, 0.0)
    bv = np.array([-0.3, 0.0, 0.65, 1.0, 1.6])
    xy = np.array([[200.0, 200.0], [400.0, 300.0], [600.0, 500.0], [800.0, 700.0], [300, 800]])
    v_icrs = att.inv().apply(seed_camera.pixel_to_vector(xy[:, 0], xy[:, 1]))
    ra, dec = vectors_to_radec(v_icrs)
    cat = Catalog.from_arrays(
        hip=np.arange(1, 6), ra_rad=ra, dec_rad=dec, mag=np.full(5, 6.0), bv_mag=bv,
        epoch_jyear=2026.0,
    )  # fmt: skip
    flux = {}
    for colour in (True, False):
        frame = render_frame(
            seed_camera,
            att,
            catalog=cat,
            epoch_jyear=2026.0,
            detector=Detector.ideal(),
            photometry=Photometry(colour=colour),
        )
        img = np.asarray(frame.image, float)
        flux[colour] = np.array(
            [img[y - 8 : y + 9, x - 8 : x + 9].sum() for x, y in xy.astype(int)]
        )
    qe = Photometry().qe_curve
    expected = np.array([10 ** (-0.4 * synthetic.delta_mag(b, qe, "hp")) for b in bv])
    np.testing.assert_allclose(flux[True] / flux[False], expected, rtol=2e-3)
    # Same Hp: the B-V = 1.6 star gives ~1.6x the electrons of the B-V = -0.3 star.
    red_over_blue = flux[True][4] / flux[True][0]
    assert red_over_blue == pytest.approx(expected[4] / expected[0], rel=2e-3)
    assert red_over_blue > 1.4
    assert flux[False][4] == pytest.approx(flux[False][0], rel=1e-4)  # Hp-only: equal
