"""PSF grids in FITS files: the layout, its reader (lenient) and writer, :class:`GridPSF`.

Layout (``PSFFMT = 'startrack-psf-grid-1'``):

* **PSF image HDU** (the primary HDU, or the first image HDU named ``PSF``):
  a cube ``(n_psf, M, M)`` (or one ``(M, M)`` image: the same PSF everywhere),
  row-major ``[y, x]``, the reference (chief-ray) point of every stamp at
  its centre sample ``(M - 1) / 2``.  Header:

  - ``OVERSAMP``: samples per detector pixel (any real > 0), or ``PSFPITCH``:
    the sample spacing in um (the camera's pitch then sets the oversampling);
  - ``PSFTYPE``: ``'EPSF'`` (default) when a sample holds the flux fraction of
    a *pixel* centred there (pixel-integrated, as photutils' ePSFs and
    WebbPSF's detector-sampled grids are), or ``'OPTICAL'`` for samples of
    the optical intensity (an optical-design export), which are integrated
    over the pixel on reading (exactly, by the pixel's transfer function in
    Fourier space: the samples must be Nyquist-sampled and hold the PSF);
  - ``FLDCOORD``: ``'FIELD_DEG'`` or ``'PX'`` (what the table holds).

* **FIELD table HDU** (``EXTNAME = 'FIELD'``), one row per stamp: field
  positions ``FIELD_X_DEG, FIELD_Y_DEG`` (image-space field angle
  components, deg: ``atan`` of the undistorted focal-plane offset from the
  principal point over the focal length, positive toward +x_px, +y_px;
  object-space angles as Zemax lists them have the opposite sign) or
  ``X_PX, Y_PX`` (0-based detector pixels), and optionally ``FLUX``, the
  fraction of the star's flux the stamp holds (default 1: each stamp is
  scaled so that ``sum / OVERSAMP**2 = FLUX``).

The positions must form a rectilinear grid (every combination of the
distinct x and y values), or lie on one half-axis from the optical axis
(``FIELD_X_DEG = 0``, increasing ``FIELD_Y_DEG``, as optical-design tools
list field points of a rotationally symmetric lens): the PSF at any field
point is then the one at its radius, rotated to its azimuth, expanded once
onto a 2-D grid when bound to a camera.

Also read: WebbPSF / photutils ``GriddedPSFModel`` files (``DET_YX{i} =
'(y, x)'`` header keys and ``OVERSAMP``, pixel-integrated), and a single 2-D
image with ``OVERSAMP``.
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.fft
from numpy.typing import NDArray
from scipy import ndimage

from startrack.errors import ConfigError
from startrack.fileio import atomic_path
from startrack.render.psf.base import PSF
from startrack.render.psf.sampled import SampledPSF

__all__ = ["FORMAT", "GridPSF", "read_psf_fits", "write_psf_fits"]

#: The ``PSFFMT`` header value of files this module writes.
FORMAT = "startrack-psf-grid-1"
_DEG_COLUMNS = (("FIELD_X_DEG", "FIELD_Y_DEG"), ("FIELD_X", "FIELD_Y"), ("HX_DEG", "HY_DEG"))
_PX_COLUMNS = (("X_PX", "Y_PX"), ("X", "Y"), ("XPOS", "YPOS"), ("X_CENTER", "Y_CENTER"))
_RADIAL_NODES = 5  # nodes per axis of the 2-D grid a radial list is expanded onto


def write_psf_fits(
    psf: SampledPSF, path: str | os.PathLike, *, header: dict[str, Any] | None = None
) -> Path:
    """Write a :class:`SampledPSF` in the layout above (atomically).

    ``header`` adds keys (up to 8 characters, values FITS can hold) to the
    PSF HDU, e.g. the wavelength or the optics it came from.
    """
    from astropy.io import fits
    from astropy.table import Table

    ny, nx = psf.shape_nodes
    cube = psf.stamps.reshape(ny * nx, *psf.stamps.shape[2:])
    hdr = fits.Header()
    hdr["PSFFMT"] = (FORMAT, "startrack PSF grid layout")
    hdr["PSFTYPE"] = ("EPSF", "samples are pixel-integrated (flux per pixel)")
    hdr["OVERSAMP"] = (float(psf.oversampling), "samples per detector pixel")
    coord = "FIELD_DEG" if psf.coordinates == "field_deg" else "PX"
    hdr["FLDCOORD"] = (coord, "FIELD table holds field angles (deg) or pixels")
    hdr["NODESX"], hdr["NODESY"] = nx, ny
    if psf.source:
        hdr["PSFSRC"] = psf.source[:68]
    for key, value in (header or {}).items():
        hdr[key] = value
    gx, gy = np.meshgrid(psf.node_x, psf.node_y)
    names = ("FIELD_X_DEG", "FIELD_Y_DEG") if coord == "FIELD_DEG" else ("X_PX", "Y_PX")
    table = Table({names[0]: gx.ravel(), names[1]: gy.ravel(), "FLUX": psf.flux})
    table_hdu = fits.BinTableHDU(table, name="FIELD")
    hdul = fits.HDUList([fits.PrimaryHDU(cube.astype(np.float64), header=hdr), table_hdu])
    path = Path(path)
    with atomic_path(path) as tmp:
        hdul.writeto(tmp)
    return path


def _image_hdu(hdul: Any, path: Path) -> Any:
    for hdu in hdul:
        if hdu.name == "PSF" and hdu.data is not None and hdu.data.ndim in (2, 3):
            return hdu
    for hdu in hdul:
        if getattr(hdu, "is_image", False) and hdu.data is not None and hdu.data.ndim in (2, 3):
            return hdu
    raise ConfigError(f"{path}: no 2-D or 3-D PSF image HDU")


def _field_positions(hdul: Any, header: Any, n_psf: int, path: Path):
    """``(x, y, coordinates, flux)`` of each stamp, from the FIELD table or DET_YX keys."""
    table_hdu = next((h for h in hdul if h.name == "FIELD"), None)
    if table_hdu is None:
        table_hdu = next((h for h in hdul[1:] if h.is_image is False), None)
    if table_hdu is not None:
        cols = {c.upper(): c for c in table_hdu.columns.names}
        flux = np.asarray(table_hdu.data[cols["FLUX"]], float) if "FLUX" in cols else None
        for pairs, coord in ((_DEG_COLUMNS, "field_deg"), (_PX_COLUMNS, "px")):
            for cx, cy in pairs:
                if cx in cols and cy in cols:
                    x = np.asarray(table_hdu.data[cols[cx]], float)
                    y = np.asarray(table_hdu.data[cols[cy]], float)
                    if x.size != n_psf:
                        raise ConfigError(
                            f"{path}: FIELD table has {x.size} rows for {n_psf} PSFs"
                        )
                    return x, y, coord, flux
        raise ConfigError(
            f"{path}: FIELD table needs FIELD_X_DEG/FIELD_Y_DEG or X_PX/Y_PX columns, "
            f"has {', '.join(table_hdu.columns.names)}"
        )
    det = sorted((k for k in header if k.startswith("DET_YX")), key=lambda k: int(k[6:] or 0))
    if det:  # WebbPSF / photutils: "(y, x)" detector pixels
        yx = np.array([[float(v) for v in str(header[k]).strip("()").split(",")] for k in det])
        if len(yx) != n_psf:
            raise ConfigError(f"{path}: {len(yx)} DET_YX keys for {n_psf} PSFs")
        return yx[:, 1], yx[:, 0], "px", None
    if n_psf == 1:
        return np.zeros(1), np.zeros(1), "field_deg", None
    raise ConfigError(
        f"{path}: {n_psf} PSFs but no FIELD table or DET_YX keys giving their positions"
    )


def _integrate_over_pixel(stamps: NDArray, oversampling: float) -> NDArray:
    """Optical-intensity samples (flux per sample) -> pixel-integrated samples (flux per pixel).

    The pixel's transfer function ``sinc(f_x) sinc(f_y)`` (f in cycles/px)
    applied in Fourier space on a zero-padded copy: exact for Nyquist-sampled
    samples that hold the PSF.
    """
    m = stamps.shape[-1]
    n = scipy.fft.next_fast_len(2 * m + math.ceil(2 * oversampling))
    f = scipy.fft.fftfreq(n, d=1.0 / oversampling)
    box = np.sinc(f)[:, None] * np.sinc(f)[None, :]
    out = np.empty(stamps.shape)
    for i, s in enumerate(stamps):
        padded = np.zeros((n, n))
        padded[:m, :m] = s * oversampling**2  # density per px^2 at the samples
        out[i] = scipy.fft.ifft2(scipy.fft.fft2(padded, workers=1) * box, workers=1).real[:m, :m]
    return out


def _rectilinear(x: NDArray, y: NDArray, path: Path) -> tuple[NDArray, NDArray, NDArray]:
    """Node axes and the stamp order (y-major) of a rectilinear grid, or a ConfigError."""
    ux, uy = np.unique(x), np.unique(y)
    if ux.size * uy.size != x.size:
        raise ConfigError(
            f"{path}: the {x.size} field positions are not a rectilinear grid "
            f"({ux.size} x values, {uy.size} y values) nor a list along one axis"
        )
    order = np.lexsort((x, y))
    if not (
        np.array_equal(x[order], np.tile(ux, uy.size))
        and np.array_equal(y[order], np.repeat(uy, ux.size))
    ):
        raise ConfigError(f"{path}: the field positions are not a rectilinear grid")
    return ux, uy, order


def _radial_axis(x: NDArray, y: NDArray) -> tuple[NDArray, float] | None:
    """Radii and azimuth (rad) when every position lies on one half-axis from 0."""
    if x.size < 2:
        return None
    for a, b, azimuth in ((x, y, 0.0), (y, x, math.pi / 2)):
        if np.all(b == 0) and np.all(a >= 0) and np.unique(a).size == a.size:
            return a, azimuth
    return None


@dataclass(frozen=True)
class _Loaded:
    stamps: NDArray  # (n_psf, M, M), pixel-integrated, scaled to flux
    oversampling: float | None  # None: from PSFPITCH and the camera's pitch
    pitch_um: float | None
    x: NDArray
    y: NDArray
    coordinates: str
    optical: bool
    source: str


@functools.lru_cache(maxsize=8)
def _load(path: str, _mtime_ns: int, _size: int) -> _Loaded:
    from astropy.io import fits

    p = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with fits.open(p, ignore_missing_end=True) as hdul:
                img = _image_hdu(hdul, p)
                header = img.header
                data = np.array(img.data, dtype=np.float64)
                if data.ndim == 2:
                    data = data[None]
                x, y, coord, flux = _field_positions(hdul, header, data.shape[0], p)
    except OSError as exc:
        raise ConfigError(f"cannot read PSF file {p}: {exc}") from None
    if data.shape[1] != data.shape[2]:
        raise ConfigError(f"{p}: PSF stamps must be square, got {data.shape[1:]}")
    if not np.all(np.isfinite(data)):
        raise ConfigError(f"{p}: PSF stamps hold NaN or inf")
    psftype = str(header.get("PSFTYPE", "OPTICAL" if header.get("PIXINTEG") is False else "EPSF"))
    if psftype.upper() not in ("EPSF", "OPTICAL"):
        raise ConfigError(f"{p}: PSFTYPE must be 'EPSF' or 'OPTICAL', got {psftype!r}")
    coord_key = str(header.get("FLDCOORD", "")).upper()
    if coord_key and coord_key not in ("FIELD_DEG", "PX"):
        raise ConfigError(f"{p}: FLDCOORD must be 'FIELD_DEG' or 'PX', got {coord_key!r}")
    over = header.get("OVERSAMP", header.get("OVERSAMPLING"))
    pitch = header.get("PSFPITCH")
    if over is None and pitch is None:
        raise ConfigError(f"{p}: header needs OVERSAMP (samples per pixel) or PSFPITCH (um)")
    total = data.sum(axis=(1, 2))
    if np.any(total <= 0):
        raise ConfigError(f"{p}: a PSF stamp has no positive flux")
    # Every stamp holds FLUX (default 1) of the star's flux: scaled here.
    want = np.ones(data.shape[0]) if flux is None else np.clip(flux, 1e-6, 1.0)
    data = data / total[:, None, None] * want[:, None, None]
    return _Loaded(
        stamps=data,  # flux per sample; x oversampling^2 once it is known
        oversampling=None if over is None else float(over),
        pitch_um=None if pitch is None else float(pitch),
        x=x,
        y=y,
        coordinates=coord,
        optical=psftype.upper() == "OPTICAL",
        source=str(header.get("PSFSRC", p.name)),
    )


def read_psf_fits(
    path: str | os.PathLike,
    *,
    pitch_um: float | None = None,
    extent: float | None = None,
) -> SampledPSF:
    """A :class:`SampledPSF` from a PSF grid file (layout in the module docstring).

    Parameters
    ----------
    path : path-like
    pitch_um : float, optional
        The detector's pixel pitch, um (needed when the file gives ``PSFPITCH``).
    extent : float, optional
        Half-extent of the 2-D grid a radial list of field points is expanded
        onto, in the file's coordinates (default: its largest radius).
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise ConfigError(f"cannot read PSF file {p}: {exc.strerror or exc}") from None
    loaded = _load(str(p.resolve()), st.st_mtime_ns, st.st_size)
    over = loaded.oversampling
    if over is None:
        if pitch_um is None:
            raise ConfigError(f"{p}: PSFPITCH needs the camera's pixel pitch (bind to a camera)")
        over = pitch_um / loaded.pitch_um
    # Optical samples are integrated over the pixel after any rotation (the
    # pixel's square response does not turn with the field); pixel-integrated
    # samples (flux per sample x oversampling^2 = a centred pixel's fraction)
    # are turned as they are, an approximation of a few 1e-3 of the peak.
    stamps = loaded.stamps if loaded.optical else loaded.stamps * over**2
    x, y = loaded.x, loaded.y
    radial = _radial_axis(x, y) if x.size > 1 else None
    if radial is not None:
        radius, azimuth = radial
        order = np.argsort(radius)
        half = float(extent) if extent is not None else float(radius.max())
        ux = uy = np.linspace(-half, half, _RADIAL_NODES)
        cube = _expand_radial(stamps[order], radius[order], azimuth, ux)
    else:
        ux, uy, order = _rectilinear(x, y, p)
        cube = stamps[order].reshape(uy.size, ux.size, *stamps.shape[1:])
    if loaded.optical:
        shape = cube.shape
        cube = _integrate_over_pixel(cube.reshape(-1, *shape[2:]), over).reshape(shape)
    return SampledPSF(
        cube,
        oversampling=over,
        node_x=ux,
        node_y=uy,
        coordinates=loaded.coordinates,
        source=loaded.source,
    )


def _expand_radial(stamps: NDArray, radius: NDArray, azimuth: float, axis: NDArray) -> NDArray:
    """A 2-D node grid from PSFs along one half-axis: interpolated in radius, rotated."""
    n = axis.size
    out = np.empty((n, n, *stamps.shape[1:]))
    for iy, vy in enumerate(axis):
        for ix, vx in enumerate(axis):
            r = math.hypot(vx, vy)
            j = int(np.clip(np.searchsorted(radius, r) - 1, 0, radius.size - 2))
            t = float(np.clip((r - radius[j]) / (radius[j + 1] - radius[j]), 0.0, 1.0))
            s = (1 - t) * stamps[j] + t * stamps[j + 1]
            phi = math.atan2(vy, vx) if r > 0 else azimuth
            # Rows are y: a counter-clockwise turn in (x, y) by (phi - azimuth).
            angle_deg = math.degrees(phi - azimuth)
            out[iy, ix] = ndimage.rotate(s, -angle_deg, reshape=False, order=3, mode="constant")
    return out


@dataclass(frozen=True, kw_only=True)
class GridPSF(PSF):
    """A PSF grid read from a FITS file (layout: :mod:`startrack.render.psf.grid_file`).

    Parameters
    ----------
    path : str
        The file (read once per process and file version; re-read when it changes).
    """

    path: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", str(self.path))

    def sampled(self, *, pitch_um: float | None = None, extent: float | None = None) -> SampledPSF:
        """The grid as a :class:`SampledPSF` (see :func:`read_psf_fits`)."""
        return read_psf_fits(self.path, pitch_um=pitch_um, extent=extent)

    def for_camera(self, camera: Any, *, f_number: float | None = None) -> SampledPSF:
        """The grid bound to ``camera`` (pitch, field extent of a radial list, node angles)."""
        loaded = self.sampled(pitch_um=camera.pitch_mm * 1e3, extent=_extent(self.path, camera))
        return loaded.for_camera(camera)

    @property
    def base_width_px(self) -> float:
        return self.sampled().base_width_px

    def width_px(self, field_angle_deg=0.0) -> NDArray:
        return self.sampled().width_px(field_angle_deg)

    def radius_for_width(self, width_px: float) -> float:
        return self.sampled().half_size_px

    def _profile(self, dx, dy, width) -> NDArray:
        return self.sampled()._profile(dx, dy, width)

    def _draw(self, x, y, w, widths, nx, ny, field) -> NDArray:
        return self.sampled()._draw(x, y, w, widths, nx, ny, field)

    def _add(self, canvas, x, y, w, widths, nx, ny, field, electrons, x0, y0, peak) -> None:
        self.sampled()._add(canvas, x, y, w, widths, nx, ny, field, electrons, x0, y0, peak)


def _extent(path: str, camera: Any) -> float | None:
    """The camera's field half-extent in the file's coordinates (for a radial list)."""
    p = Path(path)
    st = p.stat()
    loaded = _load(str(p.resolve()), st.st_mtime_ns, st.st_size)
    if _radial_axis(loaded.x, loaded.y) is None:
        return None
    if loaded.coordinates == "px":
        cx, cy = camera.principal_point_px
        return float(max(cx, camera.width_px - 1 - cx, cy, camera.height_px - 1 - cy))
    from startrack.render.psf.optical import (
        camera_field_deg,
    )  # here: optical imports this module's peers

    return camera_field_deg(camera)[1]
