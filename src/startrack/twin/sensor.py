"""The sensor of a real frame, from its background: gain, bias, read noise, sky and vignetting.

* **Gain** (e-/ADU): given, or a photon-transfer estimate over several frames
  of one camera at different background levels (:func:`photon_transfer`):
  the background variance grows as ``var = c0 + level / g`` (shot noise of
  the sky and dark signal; Janesick, *Photon Transfer*, ch. 5).  One frame's
  background mesh is not used: its levels differ by vignetting and its
  variances by the sky's structure, which do not follow that law.
* **Bias and read noise**: with the gain, the background's variance is
  ``var = (level - bias) / g + (read_noise / g)^2``.  One frame cannot split
  bias from read noise (a dark frame would); given the bias, the read noise
  follows, else the bias is the smallest one the variance allows (read noise
  taken as zero against the sky's shot noise) and the output says so.  The
  twin then reproduces the background's level and variance either way, and
  the stars' shot noise depends on the gain alone.
* **Noise**: the background's per-pixel noise free of its large-scale
  structure (:func:`difference_noise_adu`): the standard deviation of the
  sigma-clipped differences of neighbouring pixels over sqrt(2).  The mesh
  noise of :func:`startrack.centroid.estimate_background` also holds the
  sky's gradient across each box (about 5 % on a strongly vignetted frame),
  which the twin renders again from its fitted background shape.
* **Sky and vignetting** (:func:`fit_background_shape`): the background mesh
  is fitted by ``bias + S (1 + gx X + gy Y)(1 + a1 rho^2 + a2 rho^4)``, a sky
  level with a linear gradient seen through the lens's relative illumination
  (:func:`startrack.render.fixed_pattern.relative_illumination`, the same
  ``rho``).  The vignetting dims the stars as it dims the sky, so the zero
  point is measured on fluxes divided by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from startrack.centroid import Background
from startrack.errors import ConfigError

__all__ = [
    "MIN_LEVEL_RATIO",
    "BackgroundShape",
    "NoiseModel",
    "PhotonTransfer",
    "difference_noise_adu",
    "fit_background_shape",
    "noise_model",
    "photon_transfer",
    "photon_transfer_of_images",
]

#: Photon transfer needs background levels this far apart (largest / smallest).
MIN_LEVEL_RATIO = 1.3


# Standard deviation of a unit normal truncated at +-3 sigma.
_TRUNCATED_STD_3SIGMA = 0.986_5


def difference_noise_adu(image: ArrayLike, *, clip_sigma: float = 3.0) -> float:
    """Per-pixel noise from neighbouring-pixel differences (immune to smooth gradients), ADU.

    ``std(I[y, x+1] - I[y, x]) / sqrt(2)`` after iterated 3-sigma clipping
    about the median (stars and hot pixels fall outside the clip), corrected
    for the truncation.  Assumes spatially white noise (true of shot and
    read noise; not of a binned-then-interpolated or denoised image).
    """
    img = np.asarray(image, np.float64)
    d = np.diff(img, axis=1).ravel()
    centre = float(np.median(d))
    sigma = 1.4826 * float(np.median(np.abs(d - centre))) or float(np.std(d))
    for _ in range(10):
        keep = np.abs(d - centre) <= clip_sigma * sigma
        centre = float(np.mean(d[keep]))
        new = float(np.std(d[keep])) / _TRUNCATED_STD_3SIGMA
        if abs(new - sigma) <= 1e-4 * sigma:
            sigma = new
            break
        sigma = new
    return sigma / math.sqrt(2.0)


@dataclass(frozen=True, kw_only=True)
class PhotonTransfer:
    """Gain from background variance against level over several frames.

    Attributes
    ----------
    gain_e_per_adu, gain_sigma_e_per_adu : float
        Fitted gain and its 1-sigma (from the scatter about the line), e-/ADU.
    intercept_adu2 : float
        ``var`` at level 0, ADU^2 (``(read_noise / g)^2 - bias / g``).
    n_frames : int
    """

    gain_e_per_adu: float
    gain_sigma_e_per_adu: float
    intercept_adu2: float
    n_frames: int


def photon_transfer(levels_adu: ArrayLike, variances_adu2: ArrayLike) -> PhotonTransfer:
    """Fit ``var = c0 + level / g`` to the backgrounds of several frames.

    Parameters
    ----------
    levels_adu, variances_adu2 : array_like
        Background level (ADU) and per-pixel variance (ADU^2) of each frame.

    Raises
    ------
    ConfigError
        Fewer than 3 frames, levels too close together (ratio < 1.3) or a
        slope that is not positive.
    """
    lv = np.asarray(levels_adu, float)
    var = np.asarray(variances_adu2, float)
    if lv.size < 3:
        raise ConfigError(f"photon transfer needs at least 3 frames, got {lv.size}")
    if not np.all(np.isfinite(lv) & np.isfinite(var)) or np.min(lv) <= 0:
        raise ConfigError("photon transfer needs finite, positive background levels")
    if np.max(lv) / np.min(lv) < MIN_LEVEL_RATIO:
        raise ConfigError(
            f"photon transfer needs backgrounds at different levels (largest/smallest >= "
            f"{MIN_LEVEL_RATIO}), got {np.min(lv):.0f}-{np.max(lv):.0f} ADU: give --gain-e-per-adu"
        )
    design = np.column_stack([np.ones_like(lv), lv])
    coef, *_ = np.linalg.lstsq(design, var, rcond=None)
    slope = float(coef[1])
    if not slope > 0:
        raise ConfigError("photon transfer: the variance does not grow with the level")
    dof = max(lv.size - 2, 1)
    s2 = float(np.sum((var - design @ coef) ** 2)) / dof
    slope_sigma = math.sqrt(s2 * np.linalg.inv(design.T @ design)[1, 1])
    return PhotonTransfer(
        gain_e_per_adu=1.0 / slope,
        gain_sigma_e_per_adu=slope_sigma / slope**2,
        intercept_adu2=float(coef[0]),
        n_frames=int(lv.size),
    )


@dataclass(frozen=True, kw_only=True)
class NoiseModel:
    """Gain, bias and read noise that reproduce a background's level and variance.

    Attributes
    ----------
    gain_e_per_adu, bias_adu, read_noise_e : float
    bias_source : str
        ``"given"``, or how it was assumed (see :func:`noise_model`).
    """

    gain_e_per_adu: float
    bias_adu: float
    read_noise_e: float
    bias_source: str


def noise_model(
    level_adu: float, noise_adu: float, *, gain_e_per_adu: float, bias_adu: float | None = None
) -> NoiseModel:
    """Split a background's variance into shot and read noise (see the module docstring).

    Without a bias: 0 when the variance exceeds the shot noise of the whole
    level, else the smallest bias consistent with it (read noise 0).  A given
    bias that leaves less variance than the sky's shot noise needs is raised
    to that smallest one.  ``bias_source`` says which.
    """
    g = float(gain_e_per_adu)
    if not (math.isfinite(g) and g > 0):
        raise ConfigError(f"gain_e_per_adu must be a finite number > 0, got {gain_e_per_adu!r}")
    var = float(noise_adu) ** 2
    smallest = max(0.0, float(level_adu) - g * var)
    if bias_adu is None and smallest > 0:
        bias, source = smallest, "assumed: read noise negligible against the sky"
    elif bias_adu is None:
        bias, source = 0.0, "assumed 0: the variance exceeds the sky's shot noise"
    elif bias_adu < smallest:
        bias, source = smallest, "given bias raised: the variance is below its shot noise"
    else:
        bias, source = float(bias_adu), "given"
    read2 = g * g * var - g * (float(level_adu) - bias)
    return NoiseModel(
        gain_e_per_adu=g,
        bias_adu=bias,
        read_noise_e=math.sqrt(max(read2, 0.0)),
        bias_source=source,
    )


@dataclass(frozen=True, kw_only=True)
class BackgroundShape:
    """A background mesh fitted as sky with a gradient through vignetting.

    Attributes
    ----------
    sky_adu : float
        Sky (plus dark) signal above bias at the detector centre, ADU.
    gradient : tuple of float
        Fractional change across the full width and height (``Detector.sky_gradient``).
    vignetting : tuple of float
        ``(a1, a2)`` of ``1 + a1 rho^2 + a2 rho^4`` (``Detector.vignetting``).
    rms_adu : float
        RMS of the mesh about the fit, ADU.
    """

    sky_adu: float
    gradient: tuple[float, float]
    vignetting: tuple[float, float]
    rms_adu: float


def _mesh_grid(bkg: Background) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of the mesh boxes' centres, relative to the detector centre."""
    h, w = bkg.shape
    ny, nx = bkg.mesh_level_adu.shape
    yc = (np.arange(ny) + 0.5) * bkg.box_y_px - 0.5 - (h - 1) / 2
    xc = (np.arange(nx) + 0.5) * bkg.box_x_px - 0.5 - (w - 1) / 2
    x, y = np.meshgrid(xc, yc)
    return x.ravel(), y.ravel()


def fit_background_shape(image: ArrayLike, *, bias_adu: float) -> BackgroundShape:
    """Fit the background of ``image`` (see the module docstring).

    On its own mesh of 32 px boxes without the median filter (which flattens
    the edge boxes and so the vignetting toward the corners), with a robust
    loss so that a box holding a bright star's wings does not pull the fit.
    """
    from scipy.optimize import least_squares

    from startrack.centroid import estimate_background

    bkg = estimate_background(np.asarray(image, np.float64), box_px=32, filter_boxes=1)
    h, w = bkg.shape
    x, y = _mesh_grid(bkg)
    rho2 = (x * x + y * y) / (0.25 * (w * w + h * h))
    data = bkg.mesh_level_adu.ravel() - float(bias_adu)
    scale = float(np.median(bkg.mesh_noise_adu)) / math.sqrt(bkg.box_x_px * bkg.box_y_px / 4.0)

    def model(q: np.ndarray) -> np.ndarray:
        return q[0] * (1.0 + q[1] * x / w + q[2] * y / h) * (1.0 + q[3] * rho2 + q[4] * rho2**2)

    start = np.array([max(float(np.max(data)), 1e-6), 0.0, 0.0, 0.0, 0.0])
    fit = least_squares(
        lambda q: model(q) - data, start, x_scale="jac", loss="soft_l1", f_scale=3.0 * scale
    )
    q = fit.x
    return BackgroundShape(
        sky_adu=float(q[0]),
        gradient=(float(q[1]), float(q[2])),
        vignetting=(float(q[3]), float(q[4])),
        rms_adu=float(np.sqrt(np.mean(fit.fun**2))),
    )


def photon_transfer_of_images(images) -> PhotonTransfer:
    """:func:`photon_transfer` of images: level by the background mesh, noise by differences."""
    from startrack.centroid import estimate_background

    levels, variances = [], []
    for image in images:
        pixels = np.asarray(image, np.float64)
        levels.append(estimate_background(pixels).level_adu)
        variances.append(difference_noise_adu(pixels) ** 2)
    return photon_transfer(levels, variances)
