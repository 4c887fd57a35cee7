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

import numba
import numpy as np
from numpy.typing import NDArray

from startrack.centroid.flags import FLAG_EDGE, FLAG_FAILED, FLAG_MASKED_PIXELS, FLAG_SATURATED
from startrack.pixel_gaussian import pixel_fractions

__all__ = [
    "PIXEL_VAR",
    "RESULT_FIELDS",
    "MethodResult",
    "Stamps",
    "concat_fields",
    "extract_stamps",
    "finish_result",
    "per_star",
    "pixel_variance",
    "psf_model",
    "stamp_half_px",
]

#: Variance of a uniform pixel response (px^2): ``s_e^2 = s^2 + 1/12``.
PIXEL_VAR = 1.0 / 12.0


def _select_fields(obj, names: tuple[str, ...], keep, changes: dict) -> dict:
    """The array fields ``names`` of a dataclass indexed by ``keep`` (``changes``
    used as given)."""
    if isinstance(keep, slice):
        out = {name: getattr(obj, name)[keep] for name in names if name not in changes}
    else:
        # ``take`` on the star axis is twice as fast as fancy indexing of stacks.
        keep = np.asarray(keep)
        idx = keep
        if keep.dtype == np.bool_:
            n = len(getattr(obj, names[0]))
            if keep.shape != (n,):
                raise IndexError(f"boolean selection of shape {keep.shape} for {n} stars")
            idx = np.flatnonzero(keep)
        out = {name: getattr(obj, name).take(idx, axis=0) for name in names if name not in changes}
    out.update(changes)
    return out


def concat_fields(first, second, names: tuple[str, ...], rows=None, other_rows=None) -> dict:
    """The array fields ``names`` of two dataclasses, ``first``'s rows then ``second``'s.

    Parameters
    ----------
    first, second : dataclass
        Objects with the array fields ``names``, stars along the first axis
        (:class:`Stamps`, :class:`MethodResult`, detections).
    names : tuple of str
        The fields to join.
    rows, other_rows : ndarray of int, optional
        Only these rows (indices, in the order given) of ``first`` and of
        ``second``; all when omitted.

    Returns
    -------
    dict
        Field name to the joined array (the rows of ``first``, then those of
        ``second``, along axis 0), values as in the inputs (px, ADU).
    """
    out = {}
    for name in names:
        a, b = getattr(first, name), getattr(second, name)
        a = a if rows is None else a.take(rows, axis=0)
        b = b if other_rows is None else b.take(other_rows, axis=0)
        out[name] = np.concatenate([a, b])
    return out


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
        flags = np.empty(self.data.shape[0], dtype=np.int64)
        rows, cols = self._image_shape
        _base_flags(self.valid, self.saturated, self.x_px, self.y_px, rows, cols, flags)
        return flags

    def select(self, keep: NDArray, **changes) -> Stamps:
        """The stamps ``keep`` (boolean mask or indices); ``changes`` replace fields as given."""
        fields = {"half_px": self.half_px, "_image_shape": self._image_shape}
        return Stamps(**fields, **_select_fields(self, _STAMP_ARRAYS, keep, changes))

    def concat(self, other: Stamps, *, rows=None, other_rows=None) -> Stamps:
        """These stamps followed by ``other``'s (same size and image); ``rows``,
        ``other_rows``: only those (indices) of each."""
        fields = concat_fields(self, other, _STAMP_ARRAYS, rows, other_rows)
        return Stamps(**fields, half_px=self.half_px, _image_shape=self._image_shape)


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
        return MethodResult(**_select_fields(self, RESULT_FIELDS, keep, changes))

    def concat(self, other: MethodResult, *, rows=None, other_rows=None) -> MethodResult:
        """This result followed by ``other``'s stars; ``rows``, ``other_rows``: only
        those (indices) of each."""
        return MethodResult(**concat_fields(self, other, RESULT_FIELDS, rows, other_rows))


#: The per-star fields of :class:`MethodResult`, in order.
RESULT_FIELDS = tuple(f.name for f in dataclasses.fields(MethodResult))
# The per-star array fields of :class:`Stamps` (the others describe all of them).
_STAMP_ARRAYS = tuple(
    f.name for f in dataclasses.fields(Stamps) if f.name not in ("half_px", "_image_shape")
)


def per_star(value: NDArray | float, n: int) -> NDArray[np.float64]:
    """A scalar or per-star value as a float array of shape ``(n,)`` (a copy)."""
    if isinstance(value, float | int) or np.ndim(value) == 0:
        # A fifth of broadcast_to's cost (empty + fill: half of numpy.full's).
        out = np.empty(n)
        out.fill(float(value))
        return out
    return np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()


def stamp_half_px(psf_sigma_px: float) -> int:
    """Stamp half-size for a PSF: ``3 s_e`` rounded up, within 3-15 px."""
    se = math.sqrt(psf_sigma_px**2 + PIXEL_VAR)
    return int(min(15, max(3, math.ceil(3.0 * se + 0.5))))


@numba.njit(cache=True, nogil=True)
def _cut(image, xi, yi, h, bkg, invalid, sat, data, valid, saturated):  # pragma: no cover
    """Stamps of ``image`` around ``(xi, yi)`` into ``data``, ``valid``, ``saturated``.

    ``invalid``: a mask of the image's shape, or a (0, 0) array for none;
    ``sat``: the saturation level, NaN for none.
    """
    rows_img, cols_img = image.shape
    use_mask = invalid.shape[0] > 0
    use_sat = not math.isnan(sat)
    finite_type = image.dtype.kind in "iub"  # numba: resolved at compile time
    s = 2 * h + 1
    for k in range(xi.size):
        x0, y0 = xi[k] - h, yi[k] - h
        inside = x0 >= 0 and y0 >= 0 and x0 + s <= cols_img and y0 + s <= rows_img
        if inside and not use_mask:
            # The common case, branch-free: every pixel in the image and valid
            # unless non-finite (never for integer pixels).
            b = bkg[k]
            for i in range(s):
                for j in range(s):
                    raw = float(image[y0 + i, x0 + j])
                    ok = finite_type or math.isfinite(raw)
                    valid[k, i, j] = ok
                    saturated[k, i, j] = ok and use_sat and raw >= sat
                    data[k, i, j] = raw - b if ok else 0.0
            continue
        for i in range(s):
            r = yi[k] + i - h
            for j in range(s):
                c = xi[k] + j - h
                ok = 0 <= r < rows_img and 0 <= c < cols_img
                raw = 0.0
                if ok:
                    raw = float(image[r, c])
                    ok = math.isfinite(raw) and not (use_mask and invalid[r, c])
                valid[k, i, j] = ok
                saturated[k, i, j] = ok and use_sat and raw >= sat
                data[k, i, j] = raw - bkg[k] if ok else 0.0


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
    xi = np.ascontiguousarray(x_px, dtype=np.int64)
    yi = np.ascontiguousarray(y_px, dtype=np.int64)
    n, s = xi.size, 2 * h + 1
    bkg = np.ascontiguousarray(background_adu, dtype=np.float64)
    data = np.empty((n, s, s))
    valid = np.empty((n, s, s), dtype=bool)
    saturated = np.empty((n, s, s), dtype=bool)
    mask = np.zeros((0, 0), dtype=bool) if invalid is None else np.asarray(invalid, dtype=bool)
    sat = math.nan if saturation_adu is None else float(saturation_adu)
    _cut(image, xi, yi, h, bkg, mask, sat, data, valid, saturated)
    return Stamps(
        data=data,
        valid=valid,
        saturated=saturated,
        x_px=xi,
        y_px=yi,
        background_adu=bkg,
        noise_adu=np.asarray(noise_adu, dtype=np.float64),
        half_px=h,
        _image_shape=image.shape,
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
    n = dx.size
    out = np.empty((7, n))
    new_flags = np.array(flags, dtype=np.int64)
    _finish(
        float(stamps.half_px),
        *(np.ascontiguousarray(a, dtype=np.float64) for a in (dx, dy, flux, width, var_x, var_y)),
        new_flags,
        out,
    )
    return MethodResult(
        dx_px=out[0],
        dy_px=out[1],
        flux_adu=out[2],
        width_px=out[3],
        sigma_px=out[4],
        sigma_x_px=out[5],
        sigma_y_px=out[6],
        background_adu=stamps.background_adu.copy() if background is None else background,
        flags=new_flags,
        n_iter=n_iter,
    )


@numba.njit(cache=True, nogil=True)
def finish_star(h, dx, dy, flux, width, var_x, var_y):  # pragma: no cover - compiled
    """:func:`finish_result` of one star: ``(failed, dx, dy, flux, width, sigma,
    sigma_x, sigma_y)``, the values NaN where it failed (off its stamp of
    half-size ``h``, or no finite, positive variance)."""
    bad = not (math.isfinite(dx) and math.isfinite(dy))
    bad = bad or abs(dx) > h or abs(dy) > h
    bad = bad or not (math.isfinite(var_x) and math.isfinite(var_y))
    bad = bad or var_x <= 0 or var_y <= 0
    if bad:
        nan = math.nan
        return True, nan, nan, nan, nan, nan, nan, nan
    sx, sy = math.sqrt(var_x), math.sqrt(var_y)
    return False, dx, dy, flux, width, math.sqrt(0.5 * (sx * sx + sy * sy)), sx, sy


@numba.njit(cache=True, nogil=True)
def _finish(h, dx, dy, flux, width, var_x, var_y, flags, out):  # pragma: no cover - compiled
    """:func:`finish_result` per star; rows of ``out``: dx, dy, flux, width, sigma,
    sigma_x, sigma_y."""
    for k in range(dx.size):
        bad, x, y, f, w, sigma, sx, sy = finish_star(
            h, dx[k], dy[k], flux[k], width[k], var_x[k], var_y[k]
        )
        if bad:
            flags[k] |= FLAG_FAILED
        out[0, k], out[1, k], out[2, k], out[3, k] = x, y, f, w
        out[4, k], out[5, k], out[6, k] = sigma, sx, sy


@numba.njit(cache=True, nogil=True)
def stamp_flags(valid, saturated, x, y, rows, cols):  # pragma: no cover - compiled
    """One stamp's (S, S) flags: saturated pixel, reaching the border of the
    ``rows x cols`` image (centre ``x, y``), invalid pixel inside the image."""
    s = valid.shape[0]
    h = s // 2
    if y >= h and x >= h and y + h < rows and x + h < cols:
        # Inside the image (the common case): two reductions, no branch per pixel.
        sat = bad = False
        for i in range(s):
            for j in range(s):
                sat |= saturated[i, j]
                bad |= not valid[i, j]
        return (FLAG_SATURATED if sat else 0) | (FLAG_MASKED_PIXELS if bad else 0)
    f = 0
    for i in range(s):
        r = y + i - h
        for j in range(s):
            c = x + j - h
            if saturated[i, j]:
                f |= FLAG_SATURATED
            if r < 0 or r >= rows or c < 0 or c >= cols:
                f |= FLAG_EDGE
            elif not valid[i, j]:
                f |= FLAG_MASKED_PIXELS
    return f


@numba.njit(cache=True, nogil=True)
def _base_flags(valid, saturated, x, y, rows, cols, out):  # pragma: no cover - compiled
    """Per stamp: saturated pixel, reaching the border, invalid pixel inside the image."""
    for k in range(x.size):
        out[k] = stamp_flags(valid[k], saturated[k], x[k], y[k], rows, cols)
