"""Fixtures of the render tests: small catalogs placing stars at chosen pixels."""

from __future__ import annotations

import itertools
import math
from typing import ClassVar

import numpy as np
import pytest

from startrack.attitude import from_radec_roll
from startrack.catalog import Catalog, vectors_to_radec

EPOCH = 2026.0


def catalog_at_pixels(camera, attitude, xy_px, mags, *, hip0: int = 1) -> Catalog:
    """A catalog (epoch J2026, no proper motion) with stars exactly at pixel positions."""
    xy = np.atleast_2d(np.asarray(xy_px, float))
    v_cam = camera.pixel_to_vector(xy[:, 0], xy[:, 1])
    v_icrs = attitude.inv().apply(v_cam)
    ra, dec = vectors_to_radec(v_icrs)
    return Catalog.from_arrays(
        hip=np.arange(hip0, hip0 + len(xy)),
        ra_rad=ra,
        dec_rad=dec,
        mag=np.broadcast_to(np.asarray(mags, float), (len(xy),)),
        epoch_jyear=EPOCH,
    )


def _intensity_centroid(image) -> tuple[float, float]:
    img = np.asarray(image, float)
    rows, cols = np.indices(img.shape)
    total = img.sum()
    return (img * cols).sum() / total, (img * rows).sum() / total


@pytest.fixture(scope="session")
def intensity_centroid():
    """``intensity_centroid(image)`` -> intensity-weighted (x_px, y_px) of a whole image."""
    return _intensity_centroid


@pytest.fixture(scope="session")
def ideal_star():
    """``ideal_star(camera, attitude, xy_px, *, sigma_px)``: noiseless frame of one Hp 3 star."""
    from startrack.render import Detector, GaussianPSF, render_frame

    def render(camera, attitude, xy_px, *, sigma_px: float):
        return render_frame(
            camera,
            attitude,
            catalog=catalog_at_pixels(camera, attitude, xy_px, [3.0]),
            detector=Detector.ideal(),
            psf=GaussianPSF(sigma_px=sigma_px),
            epoch_jyear=EPOCH,
        )

    return render


@pytest.fixture(scope="session")
def place_stars():
    """``place_stars(camera, attitude, xy_px, mags)`` -> a catalog with stars at those pixels."""
    return catalog_at_pixels


@pytest.fixture(scope="session")
def attitude():
    return from_radec_roll(40.0, 25.0, 15.0)


@pytest.fixture(scope="session")
def empty_catalog() -> Catalog:
    return Catalog.from_arrays(hip=[], ra_rad=[], dec_rad=[], mag=[], epoch_jyear=EPOCH)


# --- independent synthetic photometry (scipy quad of Planck's law through tables) ---
# Hp per-photon response R(lambda) of Bessell (2000, PASP 112, 961, Table 3) as
# transcribed independently in sedpy (bd-j/sedpy, sedpy/data/filters/hipparcos_H.par:
# "Given there as lambda * R_lambda ... converted here to simply R_lambda").
SEDPY_HP = {
    340: 0.0, 350: 0.004286, 360: 0.008889, 370: 0.014054, 380: 0.027105, 390: 0.039744,
    400: 0.05675, 410: 0.073171, 420: 0.095238, 430: 0.123256, 440: 0.159091,
    450: 0.187778, 460: 0.201739, 470: 0.206383, 480: 0.208333, 490: 0.203469,
    500: 0.1976, 510: 0.190784, 520: 0.183846, 530: 0.176415, 540: 0.168704,
    550: 0.161273, 560: 0.153214, 570: 0.144737, 580: 0.136034, 590: 0.127458,
    600: 0.119, 610: 0.110656, 620: 0.102742, 630: 0.095079, 640: 0.087813,
    650: 0.080769, 660: 0.073788, 670: 0.067015, 680: 0.060441, 690: 0.053913,
    700: 0.047857, 710: 0.042113, 720: 0.036667, 730: 0.031781, 740: 0.027432,
    750: 0.023467, 760: 0.02, 770: 0.017013, 780: 0.014359, 790: 0.011772,
    800: 0.00925, 810: 0.007037, 820: 0.005244, 830: 0.003976, 840: 0.003095,
    850: 0.002353, 860: 0.001512, 870: 0.000575, 880: 0.0,
}  # fmt: skip
# Johnson V of Bessell (1990, PASP 102, 1181, Table 2) per photon, as transcribed by
# M. Blanton in sedpy (bd-j/sedpy, sedpy/data/filters/bessell_V.par: "the contribution
# to the detector signal per photon"), nm.
SEDPY_V = {
    470: 0.0, 480: 0.03125, 490: 0.166327, 500: 0.458, 510: 0.764706, 520: 0.929808,
    530: 0.943396, 540: 0.900926, 550: 0.816364, 560: 0.707143, 570: 0.6, 580: 0.494828,
    590: 0.390678, 600: 0.299167, 610: 0.221311, 620: 0.158871, 630: 0.107143,
    640: 0.0632812, 650: 0.0346154, 660: 0.0189394, 670: 0.0126866, 680: 0.00955882,
    690: 0.00652174, 700: 0.0,
}  # fmt: skip
_H, _C, _K = 6.62607015e-34, 2.99792458e8, 1.380649e-23


class _Synthetic:
    """Blackbody magnitudes through response tables, by scipy quad (independent of the code)."""

    bands: ClassVar[dict] = {"hp": SEDPY_HP, "v": SEDPY_V}

    @staticmethod
    def teff_k(bv: float) -> float:
        return 4600 * (1 / (0.92 * bv + 1.7) + 1 / (0.92 * bv + 0.62))  # Ballesteros 2012

    @staticmethod
    def photons(lam_m: float, t_k: float) -> float:
        """Planck photon radiance per unit wavelength, 2c / lambda^4 / (exp(hc/lambda k T) - 1)."""
        return 2 * _C / lam_m**4 / math.expm1(_H * _C / (lam_m * _K * t_k))

    @classmethod
    def counts(cls, t_k: float, band) -> float:
        from scipy.integrate import quad

        if isinstance(band, str):
            table = cls.bands[band]
            nodes, values = np.array(list(table), float), np.array(list(table.values()))

            def response(x):
                return np.interp(x, nodes, values)
        else:  # a QuantumEfficiency
            nodes, response = band.wavelength_nm, band

        def f(lam_nm):
            return cls.photons(lam_nm * 1e-9, t_k) * float(response(lam_nm))

        # Piecewise-linear tables: integrate node to node (the kinks).
        return sum(quad(f, a, b, epsrel=1e-10)[0] for a, b in itertools.pairwise(nodes))

    @classmethod
    def delta_mag(cls, bv: float, band_a, band_b, *, ref_bv: float = 0.0) -> float:
        """``m_a - m_b`` of a blackbody of colour ``bv``, zero at ``ref_bv``."""

        def ratio(b):
            t = cls.teff_k(b)
            return cls.counts(t, band_a) / cls.counts(t, band_b)

        return -2.5 * math.log10(ratio(bv) / ratio(ref_bv))


@pytest.fixture(scope="session")
def synthetic():
    """Independent synthetic photometry: ``synthetic.delta_mag(bv, qe, "hp")`` etc."""
    return _Synthetic
