"""The side-by-side comparison of a frame and its twin (one PNG).

Panels: the two images (same stretch); detected stars against instrumental
magnitude; instrumental magnitude against catalog ``Hp`` (the zero point and
colour term); PSF FWHM against field angle; background pixel histograms.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from startrack.twin.build import Twin, field_angles_deg

__all__ = ["plot_twin"]


def _instrumental(m, zero_point_mag: float) -> np.ndarray:
    """``-2.5 log10(F) + ZP`` of every centroid (the magnitude scale of the frame)."""
    flux = np.clip(np.asarray(m.stars["flux"], float), 1e-9, None)
    return -2.5 * np.log10(flux) + zero_point_mag


def plot_twin(twin: Twin, path: str | Path, *, camera) -> Path:
    """Write the comparison PNG of ``twin`` to ``path`` (atomically); returns the path."""
    from startrack.figures import new_figure, save_figure

    fig = new_figure((15, 9.5))
    fig.set_layout_engine("constrained")
    axes = fig.subplots(2, 3)
    real_img = np.asarray(twin.frame.image, float)
    twin_img = np.asarray(twin.twin_frame.image, float)
    lo, hi = np.percentile(real_img, [1.0, 99.7])
    for ax, img, title in ((axes[0, 0], real_img, "real"), (axes[0, 1], twin_img, "twin")):
        ax.imshow(img, cmap="gray", vmin=lo, vmax=hi, origin="upper", interpolation="nearest")
        ax.set_title(f"{title}: {twin.name}" if title == "real" else "twin (rendered)")
        ax.set_xlabel("x, px")
        ax.set_ylabel("y, px")
    zp = twin.real.zero_point.zero_point_mag
    styles = (("real", twin.real, "C0"), ("twin", twin.twin, "C1"))

    ax = axes[0, 2]
    bins = np.arange(0.0, 14.0, 0.25)
    for label, m, colour in styles:
        mags = _instrumental(m, zp)
        ax.hist(mags, bins=bins, histtype="step", color=colour, lw=1.5,
                label=f"{label}: {m.n_detected} detected")  # fmt: skip
    ax.set_yscale("log")
    lo_m, hi_m = np.nanpercentile(_instrumental(twin.real, zp), [0.5, 100])
    ax.set_xlim(lo_m - 0.5, hi_m + 0.5)
    ax.set_xlabel("instrumental magnitude -2.5 log10(F / ADU) + ZP")
    ax.set_ylabel("detected stars per 0.25 mag")
    ax.set_title("star count against magnitude")
    ax.legend()

    ax = axes[1, 0]
    for label, m, colour in styles:
        z = m.zero_point
        inst = -2.5 * np.log10(np.clip(m.flux_adu, 1e-9, None)) + z.zero_point_mag
        corrected = inst - z.colour_term * np.nan_to_num(m.bv_mag)
        ax.plot(m.hp_mag, corrected, ".", color=colour, ms=4, alpha=0.7,
                label=f"{label}: ZP {z.zero_point_mag:.3f}, c {z.colour_term:+.3f}, "
                f"rms {z.rms_mag:.3f} mag")  # fmt: skip
    span = np.array([np.nanmin(twin.real.hp_mag) - 0.3, np.nanmax(twin.real.hp_mag) + 0.3])
    ax.plot(span, span, "k-", lw=0.8)
    ax.set_xlabel("catalog Hp, mag")
    ax.set_ylabel("-2.5 log10(F / V) + ZP - c (B-V), mag")
    ax.set_title("flux against catalog magnitude (zero point, colour term)")
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    for label, m, colour in styles:
        stars = m.stars[m.psf_rows]
        theta = field_angles_deg(camera, np.asarray(stars["x_px"]), np.asarray(stars["y_px"]))
        text = f"{label}: median {m.median_fwhm_px:.3f} px ({m.fwhm_px.size} stars)"
        ax.plot(theta, m.fwhm_px, ".", color=colour, ms=4, alpha=0.7, label=text)
    theta = np.linspace(0.0, 0.5 * camera.fov_diagonal_deg, 50)
    bound = twin.psf.for_camera(camera)  # a PSF file's widths over the field need the camera
    ax.plot(theta, bound.width_px(theta) * _fwhm_per_width(bound), "k-", lw=0.8,
            label="rendered")  # fmt: skip
    ax.set_xlabel("field angle, deg")
    ax.set_ylabel("FWHM, px")
    ax.set_title("PSF width over the field")
    ax.legend(fontsize=8)

    ax = axes[1, 2]
    lo_b, hi_b = np.percentile(real_img, [0.1, 99.0])
    # Bins a whole number of the frame's ADU steps wide (a 12-bit ADC in a
    # 16-bit file steps by 16), or the real histogram is a comb.
    levels = np.unique(real_img[:: max(1, real_img.shape[0] // 64)].ravel())
    steps = np.diff(levels)
    quantum = float(np.min(steps)) if steps.size else 1.0
    width = quantum * max(1.0, np.ceil((hi_b - lo_b) / 120.0 / quantum))
    edges = np.arange(np.floor(lo_b / quantum) * quantum - 0.5 * quantum, hi_b + width, width)
    for label, img, m, colour in (
        ("real", real_img, twin.real, "C0"),
        ("twin", twin_img, twin.twin, "C1"),
    ):
        b = m.background
        text = f"{label}: level {b.level_adu:.0f}, noise {b.noise_adu:.1f} ADU"
        ax.hist(img.ravel(), bins=edges, histtype="step", color=colour, lw=1.5, label=text)
    ax.set_yscale("log")
    ax.set_xlabel("pixel value, ADU")
    ax.set_ylabel("pixels")
    ax.set_title("background histogram")
    ax.legend(fontsize=8)

    return save_figure(fig, path)


def _fwhm_per_width(psf) -> float:
    """FWHM over the PSF's width parameter (the FWHM for a Moffat, else a Gaussian sigma)."""
    from startrack.render import MoffatPSF
    from startrack.twin.measure import FWHM_PER_SIGMA

    return 1.0 if isinstance(psf, MoffatPSF) else FWHM_PER_SIGMA
