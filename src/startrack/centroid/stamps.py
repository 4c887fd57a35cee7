"""Postage stamps around candidate stars, and the per-star result every method returns.

:class:`Stamps` holds background-subtracted ``(2h + 1)^2`` cut-outs of many
stars at once (the centroid methods are vectorised over stars);
:class:`MethodResult` is what each method returns for them.  The helpers
shared by the methods live here too: the unit-flux PSF model on the stamp
grid (:func:`psf_model`), the per-pixel variance model (:func:`pixel_variance`)
and the common ending that flags and blanks failed stars (:func:`finish_result`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from startrack.centroid.flags import FLAG_EDGE, FLAG_FAILED, FLAG_MASKED_PIXELS, FLAG_SATURATED
from startrack.pixel_gaussian import pixel_fractions

__all__ = [
    "PIXEL_VAR",
    "MethodResult",
    "Stamps",
    "extract_stamps",
    "finish_result",
    "per_star",
    "pixel_variance",
    "psf_model",
    "stamp_half_px",
]

#: Variance of a uniform pixel response (px^2): ``s_e^2 = s^2 + 1/12``.
PIXEL_VAR = 1.0 / 12.0


def _select_fields(obj, keep, changes: dict) -> dict:
    """Every array field of a dataclass indexed by ``keep`` (``changes`` used as given)."""
    out = {}
    for f in dataclasses.fields(obj):
        if f.name in changes:
            continue
        value = getattr(obj, f.name)
        if isinstance(value, np.ndarray):
            out[f.name] = value[keep]
    return {**out, **changes}


@dataclass(frozen=True, kw_only=True)
class Stamps:
    """Background-subtracted postage stamps around integer centres.

    Attributes
    ----------
    data : ndarray, shape (N, S, S)
        Pixel values minus the local background (0 where invalid).
    valid : ndarray of bool, shape (N, S, S)
        Inside the image and finite.
    saturated : ndarray of bool, shape (N, S, S)
    x_px, y_px : ndarray of int, shape (N,)
        Image column and row of each stamp's centre pixel.
    background_adu, noise_adu : ndarray, shape (N,)
        Local background (already subtracted) and per-pixel noise.
    half_px : int
        Stamp half-size; ``S = 2 * half_px + 1``.
    """

    data: NDArray[np.float64]
    valid: NDArray[np.bool_]
    saturated: NDArray[np.bool_]
    x_px: NDArray[np.int64]
    y_px: NDArray[np.int64]
    background_adu: NDArray[np.float64]
    noise_adu: NDArray[np.float64]
    half_px: int
    _image_shape: tuple[int, int] = (0, 0)

    def __len__(self) -> int:
        return int(self.data.shape[0])

    @property
    def offsets(self) -> NDArray[np.float64]:
        """Pixel offsets ``-half .. half`` of the stamp columns (and rows)."""
        return np.arange(-self.half_px, self.half_px + 1, dtype=np.float64)

    @property
    def outside(self) -> NDArray[np.bool_]:
        """Stamp pixels outside the image, shape (N, S, S)."""
        h = self.half_px
        u = np.arange(-h, h + 1)
        shape = self._image_shape
        cols = self.x_px[:, None] + u[None, :]
        rows = self.y_px[:, None] + u[None, :]
        out_c = (cols < 0) | (cols >= shape[1])
        out_r = (rows < 0) | (rows >= shape[0])
        return out_r[:, :, None] | out_c[:, None, :]

    def base_flags(self) -> NDArray[np.int64]:
        """Edge, saturation and masked-pixel flags of each stamp."""
        n = self.data.shape[0]
        flags = np.zeros(n, dtype=np.int64)
        flags[self.saturated.reshape(n, -1).any(axis=1)] |= FLAG_SATURATED
        flags[self.outside.reshape(n, -1).any(axis=1)] |= FLAG_EDGE
        masked = ~self.valid & ~self.outside
        flags[masked.reshape(n, -1).any(axis=1)] |= FLAG_MASKED_PIXELS
        return flags

    def select(self, keep: NDArray, **changes) -> Stamps:
        """The stamps ``keep`` (boolean mask or indices); ``changes`` replace fields as given."""
        return dataclasses.replace(self, **_select_fields(self, keep, changes))


@dataclass(frozen=True, kw_only=True)
class MethodResult:
    """Per-star output of a centroid method (positions relative to stamp centres).

    Attributes
    ----------
    dx_px, dy_px : ndarray
        Position minus the stamp centre pixel.
    flux_adu : ndarray
        Total flux above background.
    width_px : ndarray
        Gaussian sigma of the star before pixel integration.
    sigma_px : ndarray
        1-sigma position uncertainty per axis (RMS of the x and y values).
    sigma_x_px, sigma_y_px : ndarray
    background_adu : ndarray
        Background used (fitted for ``gauss``).
    flags : ndarray of int
    n_iter : ndarray of int
    """

    dx_px: NDArray[np.float64]
    dy_px: NDArray[np.float64]
    flux_adu: NDArray[np.float64]
    width_px: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    sigma_x_px: NDArray[np.float64]
    sigma_y_px: NDArray[np.float64]
    background_adu: NDArray[np.float64]
    flags: NDArray[np.int64]
    n_iter: NDArray[np.int64]

    def select(self, keep: NDArray, **changes) -> MethodResult:
        """The stars ``keep`` (boolean mask or indices); ``changes`` replace fields as given."""
        return MethodResult(**_select_fields(self, keep, changes))

    def concat(self, other: MethodResult) -> MethodResult:
        """This result followed by ``other``'s stars."""
        return MethodResult(
            **{
                f.name: np.concatenate([getattr(self, f.name), getattr(other, f.name)])
                for f in dataclasses.fields(self)
            }
        )


def per_star(value: NDArray | float, n: int) -> NDArray[np.float64]:
    """A scalar or per-star value as a float array of shape ``(n,)`` (a copy)."""
    return np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()


def stamp_half_px(psf_sigma_px: float) -> int:
    """Stamp half-size for a PSF: ``3 s_e`` rounded up, within 3-15 px."""
    se = math.sqrt(psf_sigma_px**2 + PIXEL_VAR)
    return int(min(15, max(3, math.ceil(3.0 * se + 0.5))))


def extract_stamps(
    image: NDArray,
    x_px: NDArray,
    y_px: NDArray,
    half_px: int,
    *,
    background_adu: NDArray,
    noise_adu: NDArray,
    invalid: NDArray[np.bool_] | None = None,
    saturation_adu: float | None = None,
) -> Stamps:
    """Cut ``(2*half_px + 1)^2`` stamps centred on integer pixels ``(x_px, y_px)``.

    Pixels outside the image or flagged ``invalid`` get ``valid = False`` and value 0.
    """
    h = int(half_px)
    xi = np.asarray(x_px, dtype=np.int64)
    yi = np.asarray(y_px, dtype=np.int64)
    rows_img, cols_img = image.shape
    u = np.arange(-h, h + 1)
    cols = xi[:, None] + u[None, :]
    rows = yi[:, None] + u[None, :]
    inside = ((rows >= 0) & (rows < rows_img))[:, :, None] & ((cols >= 0) & (cols < cols_img))[
        :, None, :
    ]
    rc = np.clip(rows, 0, rows_img - 1)[:, :, None]
    cc = np.clip(cols, 0, cols_img - 1)[:, None, :]
    raw = image[rc, cc].astype(np.float64)
    valid = inside & np.isfinite(raw)
    if invalid is not None:
        valid &= ~invalid[rc, cc]
    if saturation_adu is not None:
        saturated = valid & (raw >= saturation_adu)
    else:
        saturated = np.zeros(raw.shape, dtype=bool)
    bkg = np.asarray(background_adu, dtype=np.float64)
    data = np.where(valid, raw - bkg[:, None, None], 0.0)
    return Stamps(
        data=data,
        valid=valid,
        saturated=saturated,
        x_px=xi,
        y_px=yi,
        background_adu=bkg,
        noise_adu=np.asarray(noise_adu, dtype=np.float64),
        half_px=h,
        _image_shape=(rows_img, cols_img),
    )


def psf_model(stamps: Stamps, dx: NDArray, dy: NDArray, sigma_px: NDArray) -> NDArray[np.float64]:
    """Unit-flux pixel-integrated Gaussians at ``(dx, dy)`` from the stamp centres, (N, S, S)."""
    u = stamps.offsets
    ex = pixel_fractions(u, dx, sigma_px)
    ey = pixel_fractions(u, dy, sigma_px)
    return ey[:, :, None] * ex[:, None, :]


def pixel_variance(stamps: Stamps, model: NDArray[np.float64], gain: float) -> NDArray:
    """Per-pixel variance model ``n^2 + max(model, 0) / g`` (image units^2)."""
    return stamps.noise_adu[:, None, None] ** 2 + np.maximum(model, 0.0) / gain


def finish_result(
    stamps: Stamps,
    dx: NDArray,
    dy: NDArray,
    flux: NDArray,
    width: NDArray,
    var_x: NDArray,
    var_y: NDArray,
    flags: NDArray,
    n_iter: NDArray,
    background: NDArray | None = None,
) -> MethodResult:
    """A method's :class:`MethodResult`: stars off their stamp or without a finite,
    positive variance are flagged ``FLAG_FAILED`` and their values set to NaN."""
    h = stamps.half_px
    bad = ~(np.isfinite(dx) & np.isfinite(dy)) | (np.abs(dx) > h) | (np.abs(dy) > h)
    bad |= ~(np.isfinite(var_x) & np.isfinite(var_y)) | (var_x <= 0) | (var_y <= 0)
    flags = flags.copy()
    flags[bad] |= FLAG_FAILED
    nan = np.where(bad, np.nan, 1.0)
    sx, sy = np.sqrt(np.abs(var_x)) * nan, np.sqrt(np.abs(var_y)) * nan
    return MethodResult(
        dx_px=dx * nan,
        dy_px=dy * nan,
        flux_adu=np.where(bad, np.nan, flux),
        width_px=np.where(bad, np.nan, width),
        sigma_px=np.sqrt(0.5 * (sx**2 + sy**2)),
        sigma_x_px=sx,
        sigma_y_px=sy,
        background_adu=stamps.background_adu.copy() if background is None else background,
        flags=flags,
        n_iter=n_iter,
    )
