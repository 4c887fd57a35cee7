"""The optical PSF: diffraction by a (centrally obstructed) pupil with Seidel aberrations.

:class:`OpticalPSF` describes the optics (f-number, obstruction, wavefront
coefficients in waves, monochromatic or a band weighted by the sensor's QE
times a blackbody photon spectrum); :meth:`OpticalPSF.for_camera` computes
its effective (pixel-integrated) PSF by FFT (:mod:`.diffraction`) at a
``field_nodes x field_nodes`` grid of field positions over the detector and
returns it as a :class:`~startrack.render.psf.sampled.SampledPSF`, which the
renderer draws by B-spline and bilinear interpolation (a few multiply-adds
per pixel: evaluating the diffraction integral per star would be far too
slow).  The grid is symmetric about the optical axis, so only the nodes of
one eighth of it are computed: the others are their mirror images and
transposes (exact: the Seidel terms depend on the field only through
``H.rho`` and ``|H|``, and the square pixel shares those symmetries).

The field vector ``H`` is the image-space field angle's tangent over that of
``field_radius_deg`` (default: the camera's corner), so the coefficients of
coma, astigmatism and field curvature are their values there.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from startrack.errors import ConfigError
from startrack.render.colour import QuantumEfficiency, photon_spectrum
from startrack.render.psf.base import PSF, finite_non_negative, positive
from startrack.render.psf.diffraction import (
    DiffractionGrid,
    OpticalNode,
    SeidelWaves,
    diffraction_grid,
    optical_node,
)
from startrack.render.psf.sampled import SampledPSF

__all__ = ["DEFAULT_F_NUMBER", "OpticalPSF", "camera_field_deg"]

#: The f-number of an :class:`OpticalPSF` used without a renderer (the
#: default photometry's).
DEFAULT_F_NUMBER = 2.0
_WAVE_FIELDS = (
    "defocus_waves",
    "spherical_waves",
    "coma_waves",
    "astigmatism_waves",
    "field_curvature_waves",
)


@dataclass(frozen=True, kw_only=True)
class OpticalPSF(PSF):
    """Diffraction PSF of a circular pupil with a central obstruction and Seidel aberrations.

    The defaults are a defocused refractive star-tracker lens at f/2 over a
    400-1000 nm band (spots of ~3 px on 15 um pixels, growing toward the corner).

    Parameters
    ----------
    f_number : float, optional
        Focal ratio ``N = f / D``; default: the renderer's photometry
        (``DEFAULT_F_NUMBER`` without one).
    pitch_um : float, optional
        Pixel pitch, um; default: the camera's.
    wavelength_nm : float
        Reference wavelength of the wavefront coefficients, nm (default 550),
        and the wavelength when ``band_nm`` is None.
    band_nm : (float, float) or None
        Band, nm (default (400, 1000)): ``n_wavelengths`` sub-bands weighted by
        the photons a ``spectrum_teff_k`` blackbody gives through ``qe``.
    n_wavelengths : int
        Wavelengths sampling the band (default 5).
    spectrum_teff_k : float
        Star temperature of the band weights, K (default 5800, a G2 star).
    qe : QuantumEfficiency
        Sensor QE (default the front-illuminated CMOS of :mod:`startrack.render.colour`).
    obstruction : float
        Central obstruction, fraction of the pupil radius, in [0, 1) (default 0).
    defocus_waves, spherical_waves : float
        W020 and W040, waves at ``wavelength_nm`` (defaults 5 and 0).
    coma_waves, astigmatism_waves, field_curvature_waves : float
        W131, W222 and W220 at the field radius (``|H| = 1``), waves
        (defaults 0.8, 0.8, 1.5).
    field_radius_deg : float, optional
        Field angle where ``|H| = 1``, deg (default: the camera's corner).
    node_extent_deg : float, optional
        The node grid spans ``[-e, e]`` in both field angle components
        (default: the detector's largest, or ``field_radius_deg`` without a camera).
    field_nodes : int
        Nodes per axis of the field grid (default 5; 1 for a uniform PSF).
    oversampling : int
        Effective-PSF samples per pixel (default 8).
    flux_fraction : float
        The stamps hold at least this fraction of the flux at every node
        (default 0.995; the faint diffraction halo beyond is not drawn).
    pupil_samples : int
        Least samples across the pupil diameter (default 128).
    """

    f_number: float | None = None
    pitch_um: float | None = None
    wavelength_nm: float = 550.0
    band_nm: tuple[float, float] | None = (400.0, 1000.0)
    n_wavelengths: int = 5
    spectrum_teff_k: float = 5800.0
    qe: QuantumEfficiency = field(default_factory=QuantumEfficiency)
    obstruction: float = 0.0
    defocus_waves: float = 5.0
    spherical_waves: float = 0.0
    coma_waves: float = 0.8
    astigmatism_waves: float = 0.8
    field_curvature_waves: float = 1.5
    field_radius_deg: float | None = None
    node_extent_deg: float | None = None
    field_nodes: int = 5
    oversampling: int = 8
    flux_fraction: float = 0.995
    pupil_samples: int = 128

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        for name in ("f_number", "pitch_um", "field_radius_deg", "node_extent_deg"):
            value = getattr(self, name)
            if value is not None:
                set_(name, positive(name, value))
        set_("wavelength_nm", positive("wavelength_nm", self.wavelength_nm))
        if self.band_nm is not None:
            try:
                lo, hi = (float(v) for v in self.band_nm)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"band_nm must be (lo, hi) in nm, got {self.band_nm!r}"
                ) from None
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise ConfigError(f"band_nm must be 0 < lo < hi (nm), got {self.band_nm!r}")
            set_("band_nm", (lo, hi))
        for name in _WAVE_FIELDS:
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ConfigError(f"{name} must be finite, got {getattr(self, name)!r}")
            set_(name, value)
        if not 0.0 <= float(self.obstruction) < 1.0:
            raise ConfigError(f"obstruction must be within [0, 1), got {self.obstruction!r}")
        set_("obstruction", float(self.obstruction))
        set_("spectrum_teff_k", positive("spectrum_teff_k", self.spectrum_teff_k))
        for name, low in (
            ("n_wavelengths", 1),
            ("field_nodes", 1),
            ("oversampling", 2),
            ("pupil_samples", 32),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or int(value) < low:
                raise ConfigError(f"{name} must be an integer >= {low}, got {value!r}")
            set_(name, int(value))
        if not 0.5 <= float(self.flux_fraction) < 1.0:
            raise ConfigError(f"flux_fraction must be within [0.5, 1), got {self.flux_fraction!r}")
        if not isinstance(self.qe, QuantumEfficiency):
            raise ConfigError(f"qe must be a QuantumEfficiency, got {type(self.qe).__name__}")
        finite_non_negative("spectrum_teff_k", self.spectrum_teff_k)

    # ------------------------------------------------------------- optics
    def replace(self, **changes: Any) -> OpticalPSF:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    @property
    def has_field_terms(self) -> bool:
        """Whether the PSF changes across the field (coma, astigmatism, curvature)."""
        return any((self.coma_waves, self.astigmatism_waves, self.field_curvature_waves))

    def wavelengths(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Wavelengths (nm) and their photon weights (sum 1)."""
        if self.band_nm is None:
            return np.array([self.wavelength_nm]), np.array([1.0])
        lo, hi = self.band_nm
        edges = np.linspace(lo, hi, self.n_wavelengths + 1)
        grid = np.linspace(lo, hi, max(64, int(hi - lo) + 1))
        photons = photon_spectrum(grid, self.spectrum_teff_k) * self.qe(grid)
        cum = np.concatenate(
            [[0.0], np.cumsum(0.5 * (photons[1:] + photons[:-1]) * np.diff(grid))]
        )
        weights = np.diff(np.interp(edges, grid, cum))
        if not weights.sum() > 0:
            raise ConfigError(f"the QE is zero over band_nm {self.band_nm}")
        return 0.5 * (edges[1:] + edges[:-1]), weights / weights.sum()

    def lam_f_px(self) -> NDArray[np.float64]:
        """``lambda N / p`` of each wavelength, px (the Airy scale: first dark ring at 1.22x)."""
        self._require_scale()
        lam_nm, _ = self.wavelengths()
        return lam_nm * 1e-3 * self.f_number / self.pitch_um

    def field_waves(self, field_x_deg: float = 0.0, field_y_deg: float = 0.0) -> SeidelWaves:
        """The wavefront coefficients at an image-space field angle (deg)."""
        hx, hy = (math.tan(math.radians(v)) for v in (field_x_deg, field_y_deg))
        if self.has_field_terms:
            if self.field_radius_deg is None:
                raise ConfigError(
                    "OpticalPSF with field terms needs field_radius_deg (or a camera: for_camera)"
                )
            t = math.tan(math.radians(self.field_radius_deg))
            hx, hy = hx / t, hy / t
        h = math.hypot(hx, hy)
        ux, uy = (hx / h, hy / h) if h > 0 else (1.0, 0.0)
        return SeidelWaves(
            defocus=self.defocus_waves + self.field_curvature_waves * h * h,
            spherical=self.spherical_waves,
            coma=self.coma_waves * h,
            astigmatism=self.astigmatism_waves * h * h,
            hx=ux,
            hy=uy,
        )

    def _require_scale(self) -> None:
        if self.pitch_um is None or self.f_number is None:
            raise ConfigError(
                "OpticalPSF needs pitch_um and f_number: set them, or bind it to a "
                "camera with for_camera(camera)"
            )

    def _extent_deg(self) -> float:
        if self.node_extent_deg is not None:
            return self.node_extent_deg
        return self.field_radius_deg if self.field_radius_deg is not None else 0.0

    # ------------------------------------------------------------- binding
    def for_camera(self, camera: Any, *, f_number: float | None = None) -> SampledPSF:
        """The effective PSF over ``camera``'s field (computed once per process and optics)."""
        return _sampled(self.resolved(camera, f_number=f_number))

    def resolved(self, camera: Any = None, *, f_number: float | None = None) -> OpticalPSF:
        """A copy with every default taken from ``camera`` and ``f_number``."""
        changes: dict[str, Any] = {}
        if self.f_number is None:
            changes["f_number"] = DEFAULT_F_NUMBER if f_number is None else f_number
        if camera is not None:
            if self.pitch_um is None:
                changes["pitch_um"] = camera.pitch_mm * 1e3
            if self.field_radius_deg is None or self.node_extent_deg is None:
                radius_deg, extent_deg = camera_field_deg(camera)
                if self.field_radius_deg is None:
                    changes["field_radius_deg"] = radius_deg
                if self.node_extent_deg is None:
                    changes["node_extent_deg"] = extent_deg
        return self.replace(**changes) if changes else self

    def sampled(self) -> SampledPSF:
        """The effective PSF of this (fully specified) optics, without a camera."""
        return _sampled(self.resolved())

    def grid(self) -> DiffractionGrid:
        """The focal-plane grid of the FFTs (from the band, pupil sampling and spot size)."""
        lam_f = self.lam_f_px()
        return diffraction_grid(
            lam_f_px=lam_f,
            oversampling=self.oversampling,
            half_size_px=self._half_size_estimate_px(),
            pupil_samples=self.pupil_samples,
        )

    def node(self, field_x_deg: float = 0.0, field_y_deg: float = 0.0) -> OpticalNode:
        """The diffraction PSF at one image-space field angle (deg), as its OTF."""
        lam_nm, weights = self.wavelengths()
        return optical_node(
            self.grid(),
            lam_f_px=self.lam_f_px(),
            weights=weights,
            phase_scale=self.wavelength_nm / lam_nm,
            waves=self.field_waves(field_x_deg, field_y_deg),
            obstruction=self.obstruction,
        )

    def _half_size_estimate_px(self) -> float:
        # Geometric spot radius (eps = 2 N |grad W|) at the worst node plus
        # the Airy halo radius holding flux_fraction (1 - EE ~ 2 lambda N / (pi^2 r)).
        self._require_scale()
        _, weights = self.wavelengths()
        extent = self._extent_deg()
        corner = self.field_waves(extent, extent) if self.has_field_terms else self.field_waves()
        spot_px = 2.0 * self.f_number * corner.max_slope() * self.wavelength_nm * 1e-3
        spot_px /= self.pitch_um
        lam_f = float(np.sum(self.lam_f_px() * weights))
        halo_px = 2.0 * lam_f / (math.pi**2 * (1.0 - self.flux_fraction))
        return spot_px + halo_px + 1.0

    # ------------------------------------------------------------- PSF interface
    @property
    def base_width_px(self) -> float:
        return self.sampled().base_width_px

    def width_px(self, field_angle_deg: ArrayLike = 0.0) -> NDArray:
        return self.sampled().width_px(field_angle_deg)

    def radius_for_width(self, width_px: float) -> float:
        return self.sampled().half_size_px

    def profile(
        self, dx_px: ArrayLike, dy_px: ArrayLike, *, field_angle_deg: ArrayLike = 0.0
    ) -> NDArray:
        """Optical intensity (before pixel integration) of a unit-flux star, px^-2.

        At field angle ``field_angle_deg`` along +x (one angle for all offsets);
        exact trigonometric interpolation of the diffraction model.
        """
        node = self.node(float(np.max(field_angle_deg)), 0.0)
        dx, dy = np.broadcast_arrays(np.asarray(dx_px, float), np.asarray(dy_px, float))
        vals = [
            float(node.intensity_grid(a, b)[0, 0])
            for a, b in zip(dx.ravel(), dy.ravel(), strict=True)
        ]
        return np.asarray(vals).reshape(dx.shape)

    def _profile(self, dx: NDArray, dy: NDArray, width: NDArray) -> NDArray:
        raise NotImplementedError  # profile() is overridden

    def _draw(self, x, y, w, widths, nx, ny, field) -> NDArray:
        return self.sampled()._draw(x, y, w, widths, nx, ny, field)

    def _add(self, canvas, x, y, w, widths, nx, ny, field, electrons, x0, y0, peak) -> None:
        self.sampled()._add(canvas, x, y, w, widths, nx, ny, field, electrons, x0, y0, peak)


def camera_field_deg(camera: Any) -> tuple[float, float]:
    """(corner field angle, largest field angle component) of a camera's detector, deg."""
    w, h = camera.width_px, camera.height_px
    n = 65
    xs = np.linspace(-0.5, w - 0.5, n)
    ys = np.linspace(-0.5, h - 0.5, n)
    bx = np.concatenate([xs, xs, np.full(n, xs[0]), np.full(n, xs[-1])])
    by = np.concatenate([np.full(n, ys[0]), np.full(n, ys[-1]), ys, ys])
    s = camera.pixel_to_vector(bx, by)
    radius = np.degrees(np.arccos(np.clip(s[:, 2], -1, 1))).max()
    comp = np.degrees(np.arctan2(np.abs(s[:, :2]), s[:, 2:3])).max()
    return float(radius), float(comp)


@functools.lru_cache(maxsize=8)
def _sampled(psf: OpticalPSF) -> SampledPSF:
    """The effective PSF at the field nodes (one eighth computed, the rest by symmetry)."""
    n_nodes = psf.field_nodes if psf.has_field_terms else 1
    extent = psf._extent_deg() if n_nodes > 1 else 0.0
    half_nodes = (n_nodes - 1) / 2.0
    axis = np.linspace(-extent, extent, n_nodes) if n_nodes > 1 else np.zeros(1)
    grid = psf.grid()
    lam_nm, weights = psf.wavelengths()
    common = {
        "lam_f_px": psf.lam_f_px(),
        "weights": weights,
        "phase_scale": psf.wavelength_nm / lam_nm,
        "obstruction": psf.obstruction,
    }
    hs_max = (grid.n // 2 - 1) // grid.step
    canonical: dict[tuple[float, float], NDArray] = {}
    layout = []
    for iy in range(n_nodes):
        for ix in range(n_nodes):
            a, b = ix - half_nodes, iy - half_nodes
            key = (max(abs(a), abs(b)), min(abs(a), abs(b)))
            if key not in canonical:
                step = extent / half_nodes if n_nodes > 1 else 0.0
                node = optical_node(
                    grid, waves=psf.field_waves(key[0] * step, key[1] * step), **common
                )
                canonical[key] = node.effective_psf(hs_max)
            layout.append((key, abs(a) < abs(b), a < 0, b < 0))
    half = _crop_half_samples(list(canonical.values()), psf.flux_fraction, psf.oversampling)
    stamps = np.empty((n_nodes, n_nodes, 2 * half + 1, 2 * half + 1))
    for k, (key, swap, flip_x, flip_y) in enumerate(layout):
        s = canonical[key][hs_max - half : hs_max + half + 1, hs_max - half : hs_max + half + 1]
        if swap:
            s = s.T
        if flip_x:
            s = s[:, ::-1]
        if flip_y:
            s = s[::-1, :]
        stamps[k // n_nodes, k % n_nodes] = s
    return SampledPSF(
        stamps,
        oversampling=psf.oversampling,
        node_x=axis,
        node_y=axis,
        coordinates="field_deg",
        source=repr(psf),
    )


def _crop_half_samples(stamps: list[NDArray], flux_fraction: float, oversampling: int) -> int:
    """Smallest half-size (samples) whose centred square holds ``flux_fraction`` at every node."""
    half_max = (stamps[0].shape[0] - 1) // 2
    need = 0
    for s in stamps:
        c = half_max
        # Flux inside the centred square of half-size k, for every k at once.
        k = np.maximum(
            np.abs(np.arange(s.shape[0]) - c)[:, None], np.abs(np.arange(s.shape[1]) - c)
        )
        inside = np.bincount(k.ravel(), weights=s.ravel(), minlength=half_max + 1).cumsum()
        inside /= oversampling**2
        ok = np.flatnonzero(inside >= flux_fraction)
        need = max(need, int(ok[0]) if ok.size else half_max)
    # A margin of two pixels keeps the cut far below the stamp's peak.
    return min(half_max, need + 2 * oversampling)
