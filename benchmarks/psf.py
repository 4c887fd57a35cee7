"""Centroiders on non-Gaussian stars: bias and RMS error against the Cramer-Rao bound.

IWCoG and the Gaussian fit are exact (unbiased, at the CRB) for Gaussian
stars.  Here the stars are drawn with the optical PSF (the default
:class:`~startrack.render.psf.OpticalPSF`: a defocused f/2 lens with coma,
astigmatism and field curvature, bound to the seed sensor) on the optical
axis and near the corner, and with a Gaussian as the control.  Per case:
``N`` stars at uniform random sub-pixel phases, Poisson + read noise
(background 20 e-, read noise 5 e-), measured by ``measure_iwcog`` and
``measure_gauss`` with the PSF's Gaussian-equivalent width; the bound is
:func:`startrack.render.psf.crb.crb_position_psf` (true PSF shape known,
flux and background free).  The systematic (phase) bias is measured on the
same stars without noise.

Usage: ``python benchmarks/psf.py [--stars N]`` (fixed seeds; writes
``benchmarks/results/psf.md``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from startrack.camera import Camera  # noqa: E402
from startrack.centroid.methods import extract_stamps, measure_gauss, measure_iwcog  # noqa: E402
from startrack.render import GaussianPSF, OpticalPSF  # noqa: E402
from startrack.render.psf import FieldPositions  # noqa: E402
from startrack.render.psf.crb import crb_position_psf  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "psf.md"
BACKGROUND_E, READ_E, HALF, SIZE = 20.0, 5.0, 7, 31


def _images(psf, field, x, y, flux, rng, *, noise: bool):
    n = x.size
    c = SIZE // 2
    stamps = psf.draw(
        c + x, c + y, x0_px=np.zeros(n, int), y0_px=np.zeros(n, int), nx=SIZE, ny=SIZE, field=field
    )
    mean = flux * stamps + BACKGROUND_E
    if not noise:
        return mean
    return rng.poisson(mean) + rng.normal(0.0, READ_E, mean.shape)


def _case(psf, field, flux, n, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, 0.5, n)
    y = rng.uniform(-0.5, 0.5, n)
    width = float(np.median(psf.width_px(field.angle_deg)))
    sigma_opt = math.sqrt(max(width**2 - 1.0 / 12.0, 0.25))  # before the pixel's 1/12 px^2
    crb_x, _ = crb_position_psf(psf, flux, BACKGROUND_E, READ_E, x_px=x, y_px=y, field=field)
    out = {}
    for noise in (False, True):
        imgs = _images(psf, field, x, y, flux, rng, noise=noise)
        stacked = imgs.reshape(n * SIZE, SIZE)
        c = SIZE // 2
        st = extract_stamps(
            stacked,
            np.full(n, c),
            c + SIZE * np.arange(n),
            HALF,
            background_adu=np.full(n, BACKGROUND_E),
            noise_adu=np.full(n, math.sqrt(BACKGROUND_E + READ_E**2)),
        )
        for name, fn in (("iwcog", measure_iwcog), ("gauss", measure_gauss)):
            res = fn(st, psf_sigma_px=sigma_opt)
            ex = np.asarray(res.dx_px) - x
            ok = np.isfinite(ex)
            out[(name, noise)] = (ex[ok], crb_x[ok])
    return out, width


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stars", type=int, default=400, help="stars per case (400)")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    camera = Camera.seed_default()
    optical = OpticalPSF().for_camera(camera)
    n = args.stars
    zeros = np.zeros(n)

    def at(x_deg: float, y_deg: float) -> FieldPositions:
        ang = math.degrees(
            math.atan(math.hypot(math.tan(math.radians(x_deg)), math.tan(math.radians(y_deg))))
        )
        return FieldPositions(zeros + ang, zeros + x_deg, zeros + y_deg, zeros, zeros)

    cases = [
        ("Gaussian sigma 1.0 px (control)", GaussianPSF(sigma_px=1.0), at(0.0, 0.0)),
        ("optical, on axis", optical, at(0.0, 0.0)),
        ("optical, field (7, 7) deg (coma, astigmatism)", optical, at(7.0, 7.0)),
    ]
    lines = [
        "# Centroiders on the optical PSF: bias and RMS error against the CRB",
        "",
        f"{n} stars per case at random sub-pixel phases (seed 7), background "
        f"{BACKGROUND_E:g} e-, read noise {READ_E:g} e-; x axis.  'bias' is the noiseless "
        "error (the phase-dependent systematic: its mean, RMS and largest value), "
        "'RMS/CRB' the noisy error over the bound (true PSF shape known).",
        "",
        "| PSF | flux e- | width px | method | RMS/CRB | CRB px | bias mean px | "
        "bias RMS px | bias max px |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for label, psf, field in cases:
        for flux in (3000.0, 30000.0):
            out, width = _case(psf, field, flux, n, seed=7)
            for name in ("iwcog", "gauss"):
                bias, _ = out[(name, False)]
                err, crb = out[(name, True)]
                rms_crb = math.sqrt(np.mean((err / crb) ** 2))
                lines.append(
                    f"| {label} | {flux:.0f} | {width:.2f} | {name} | {rms_crb:.2f} | "
                    f"{np.median(crb):.4f} | {bias.mean():+.4f} | "
                    f"{math.sqrt(np.mean(bias**2)):.4f} | {np.max(np.abs(bias)):.4f} |"
                )
            print(lines[-2], lines[-1], sep="\n", flush=True)
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        RESULTS.write_text(text, encoding="utf-8")
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
