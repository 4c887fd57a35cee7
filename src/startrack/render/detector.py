"""Detector: photoelectrons -> digital numbers, with every noise source switchable.

Per pixel, in this order (Janesick, *Photon Transfer*, ch. 2 and 5):

1. photo-signal ``S = PRNU * V * (stars + sky)``; ``sky`` is uniform plus an
   optional linear gradient; ``PRNU`` a fixed gain map ``1 + prnu_rms * N(0, 1)``;
   ``V`` the optics' relative illumination (vignetting, default 1);
2. dark signal ``D = dark_map * t``; the map is ``dark_current_e_per_s`` times
   ``1 + dsnu_rms * N(0, 1)`` (clipped at 0), with a fraction of hot pixels at
   ``hot_pixel_dark_e_per_s``;
3. charge ``Q = Poisson(S) + Poisson(D)`` (each term deterministic when its
   shot noise is off), plus cosmic-ray deposits, held by the well
   (:meth:`Detector.collect_charge`): clipped at the full well, or with
   ``bloom_fraction > 0`` that fraction of the charge above it spilling
   along the column (CCD blooming), and with ``nonlinearity_at_full_well = b``
   the quadratic response ``Q (1 - b Q / FW)`` (``b`` the fractional deficit
   at the full well ``FW``);
4. read-out ``Q + N(0, read_noise_e^2)`` (the read noise optionally varying
   across the frame, ``read_noise_gradient``) plus the read-out pattern: a
   fixed offset per column (``column_noise_e``, from ``sensor_seed``) and a
   new offset per row in every frame (``row_noise_e``);
5. ADC ``DN = floor((Q + read) / gain + bias + 1/2)`` clipped to
   ``[0, 2^bits - 1]`` (``adc_bits=None`` keeps float32 electrons).  A low
   ``bias_adu`` (e.g. 0) clips the noise at the black level, as many
   consumer and machine-vision cameras do; ``adc_bits=8`` quantises coarsely.

:class:`Detector` holds the settings and runs the read-out; the parts live in
one module each: :mod:`~startrack.render.fixed_pattern` (PRNU, DSNU, hot
pixels, from ``sensor_seed`` alone: the same sensor has the same fixed
pattern in every frame, whatever the frame's ``rng``),
:mod:`~startrack.render.noise` (background statistics, the documented
Gaussian approximation of Poisson + read noise and its modes, exact draws),
:mod:`~startrack.render.cosmic_rays`, :mod:`~startrack.render.adc` and
:mod:`~startrack.render.readout` (row blocks on parallel threads).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError
from startrack.render.adc import AdcTransfer
from startrack.render.cosmic_rays import cosmic_rays, public_records
from startrack.render.fixed_pattern import FixedPattern, column_offsets_e, fixed_pattern_maps
from startrack.render.noise import (
    BackgroundModel,
    background_model,
    exact_charge,
    row_offsets_e,
)
from startrack.render.readout import block_read_out

__all__ = ["Detector", "FixedPattern", "ReadoutResult"]


def _check(name: str, value: Any, *, low: float = 0.0, allow_none: bool = False) -> Any:
    if value is None and allow_none:
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value) or value < low:
        raise ConfigError(f"{name} must be finite and >= {low:g}, got {value!r}")
    return value


def _with_gradient(
    value: float, gradient: tuple[float, float], shape: tuple[int, int]
) -> float | NDArray[np.float32]:
    """``value * (1 + gx (x - cx) / W + gy (y - cy) / H)``, clipped at 0 (scalar when flat)."""
    gx, gy = gradient
    if gx == 0.0 and gy == 0.0:
        return value
    h, w = shape
    fx = gx * (np.arange(w, dtype=np.float32) - (w - 1) / 2) / w
    fy = gy * (np.arange(h, dtype=np.float32) - (h - 1) / 2) / h
    return (np.float32(value) * (1.0 + fy[:, None] + fx[None, :])).clip(0).astype(np.float32)


@numba.njit(cache=True)
def _spill(q, r, c, step, charge_e, full_e):  # pragma: no cover (compiled)
    """Top up the pixels of column ``c`` from row ``r + step`` on; the charge left, e-."""
    j = r + step
    while charge_e > 0.0 and 0 <= j < q.shape[0]:
        room = full_e - q[j, c]
        if room > 0.0:
            take = min(room, charge_e)
            q[j, c] += take
            charge_e -= take
        j += step
    return charge_e


@numba.njit(cache=True)
def _bloom_columns(q: NDArray[np.float64], full_e: float, fraction: float) -> float:
    """Spill ``fraction`` of each pixel's charge above ``full_e`` along its column, in place.

    Column by column, top to bottom: a pixel above the full well keeps
    ``full_e``; ``fraction`` of its excess is split in halves that walk up and
    down the column, each topping up every pixel below the full well in turn
    (a CCD's charge overflowing into its column neighbours: the barrier
    between the pixels of a column is lower than between columns); the rest
    (an anti-blooming drain's share) and whatever walks off the column's ends
    are lost.  Returns the charge lost off the ends, e-.
    """
    h, w = q.shape
    lost = 0.0
    # Row-major walk (the array's order); a spill stays in its own column, so
    # each column still sees its pixels top to bottom.
    for r in range(h):
        for c in range(w):
            excess = q[r, c] - full_e
            if excess <= 0.0:
                continue
            q[r, c] = full_e
            up = 0.5 * fraction * excess
            down = fraction * excess - up
            lost += _spill(q, r, c, -1, up, full_e) + _spill(q, r, c, 1, down, full_e)
    return lost


@dataclass(frozen=True)
class ReadoutResult:
    """Output of :meth:`Detector.read_out`: the image and what happened."""

    image: NDArray
    units: str
    cosmic_rays: list[dict[str, float]]
    noise_mode: str


@dataclass(frozen=True, kw_only=True)
class Detector:
    """Detector and read-out model (immutable; defaults: a star-tracker CMOS).

    Parameters
    ----------
    full_well_e : float or None
        Saturation charge, e- (default 20000); None: no saturation.
    shot_noise : bool
        Poisson noise of the photo-signal (stars + sky).
    dark_current_e_per_s : float
        Mean dark current, e-/s/pixel (default 20, a warm CMOS at ~25 C).
    dark_shot_noise : bool
        Poisson noise of the dark signal.
    read_noise_e : float
        Gaussian read noise, e- rms (default 5).
    read_noise_gradient : tuple of float
        Fractional change of the read noise across the full width and height
        ``(gx, gy)``, as ``sky_gradient`` (default 0, 0: uniform); e.g. an
        amplifier on one side.
    row_noise_e : float
        Temporal row noise: every row of every frame gets an offset drawn from
        ``N(0, row_noise_e^2)``, e- (default 0).
    column_noise_e : float
        Column fixed-pattern noise: a fixed offset per column from
        ``N(0, column_noise_e^2)`` (from ``sensor_seed``), e- (default 0).
    prnu_rms : float
        Photo-response non-uniformity, fractional rms (default 0.01).
    dsnu_rms : float
        Dark-signal non-uniformity, fraction of the dark current rms (default 0.3).
    hot_pixel_fraction : float
        Fraction of hot pixels (default 1e-4, about 100 on a 1024^2 sensor).
    hot_pixel_dark_e_per_s : float
        Dark current of a hot pixel, e-/s (default 2000).
    bias_adu : float
        Offset added before the ADC, ADU (default 100).
    gain_e_per_adu : float
        Conversion gain, e-/ADU (default 5: the 20 ke- full well spans
        4000 of the 4096 levels).
    adc_bits : int or None
        ADC resolution, 8-16 bits (default 12); None: float32 electrons out.
    sky_e_per_px_per_s : float
        Uniform sky/stray-light background, e-/s/pixel (default 40, i.e.
        about 21.5 mag/arcsec^2 zodiacal light through the seed optics).
    sky_gradient : tuple of float
        Fractional change of the sky across the full width and height
        ``(gx, gy)``: ``sky * (1 + gx (x - cx)/W + gy (y - cy)/H)`` (default 0, 0).
    cosmic_ray_rate_per_cm2_per_s : float
        Cosmic-ray hits, cm^-2 s^-1 (default 0: off; ~5 in low Earth orbit).
    cosmic_ray_e_per_px : float
        Charge deposited per pixel of track, e- (default 1000: a minimum-ionising
        particle crossing ~12 um of silicon).
    cosmic_ray_mean_length_px : float
        Mean projected track length, px (default 3).
    pitch_mm : float
        Pixel pitch used for the cosmic-ray area, mm (default 0.015).
    sensor_seed : int
        Seed of the fixed-pattern maps (one physical sensor).
    vignetting : tuple of float
        Relative illumination of the optics, ``V = 1 + a1 rho^2 + a2 rho^4 + ...``
        (clipped at 0) with ``rho`` the distance from the detector centre over
        the half-diagonal; the coefficients ``(a1, a2, ...)`` (default none:
        ``V = 1``).  It dims stars and sky alike, as a lens does.
    gaussian_max_skew : float
        Background pixels are drawn as one Gaussian when the skewness of
        Poisson + read noise is below this (default 0.1; 0: always exact).
    exact_threshold_e : float
        Pixels where a star contributes more than this (e-) are drawn exactly
        (Poisson + normal) even when the background is Gaussian (default 0.5).
    bloom_fraction : float
        Fraction of the charge above the full well that spills into the
        pixels above and below in the column (CCD blooming: 1 keeps all the
        charge until the column's ends; default 0: off, all of it drained,
        as an anti-blooming drain does, i.e. the plain clip).  Needs
        ``full_well_e``.
    nonlinearity_at_full_well : float
        Fractional response deficit at the full well ``b``: a pixel of charge
        ``Q`` reads ``Q (1 - b Q / full_well_e)`` (the quadratic
        non-linearity of a photon-transfer curve; 0-0.5, the response stays
        monotonic; default 0: linear).  Needs ``full_well_e``.
    fast_normals : bool
        Draw the per-pixel normals by the compiled ziggurat inside the fused
        read-out (:mod:`~startrack.render.ziggurat`, default True, about 4x
        faster); False draws them by numpy's ``Generator.standard_normal``.
    """

    full_well_e: float | None = 20000.0
    shot_noise: bool = True
    dark_current_e_per_s: float = 20.0
    dark_shot_noise: bool = True
    read_noise_e: float = 5.0
    read_noise_gradient: tuple[float, float] = (0.0, 0.0)
    row_noise_e: float = 0.0
    column_noise_e: float = 0.0
    prnu_rms: float = 0.01
    dsnu_rms: float = 0.3
    hot_pixel_fraction: float = 1e-4
    hot_pixel_dark_e_per_s: float = 2000.0
    bias_adu: float = 100.0
    gain_e_per_adu: float = 5.0
    adc_bits: int | None = 12
    sky_e_per_px_per_s: float = 40.0
    sky_gradient: tuple[float, float] = (0.0, 0.0)
    cosmic_ray_rate_per_cm2_per_s: float = 0.0
    cosmic_ray_e_per_px: float = 1000.0
    cosmic_ray_mean_length_px: float = 3.0
    pitch_mm: float = 0.015
    sensor_seed: int = 0
    vignetting: tuple[float, ...] = ()
    gaussian_max_skew: float = 0.1
    exact_threshold_e: float = 0.5
    bloom_fraction: float = 0.0
    nonlinearity_at_full_well: float = 0.0
    fast_normals: bool = True

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        set_("full_well_e", _check("full_well_e", self.full_well_e, allow_none=True))
        if self.full_well_e is not None and self.full_well_e <= 0:
            raise ConfigError(f"full_well_e must be > 0 or None, got {self.full_well_e!r}")
        for name in (
            "dark_current_e_per_s",
            "read_noise_e",
            "row_noise_e",
            "column_noise_e",
            "prnu_rms",
            "dsnu_rms",
            "hot_pixel_dark_e_per_s",
            "bias_adu",
            "sky_e_per_px_per_s",
            "cosmic_ray_rate_per_cm2_per_s",
            "cosmic_ray_e_per_px",
            "cosmic_ray_mean_length_px",
            "gaussian_max_skew",
            "exact_threshold_e",
        ):
            set_(name, _check(name, getattr(self, name)))
        if not 0 <= float(self.hot_pixel_fraction) <= 1:
            raise ConfigError(
                f"hot_pixel_fraction must be within [0, 1], got {self.hot_pixel_fraction!r}"
            )
        set_("hot_pixel_fraction", float(self.hot_pixel_fraction))
        for name in ("gain_e_per_adu", "pitch_mm"):
            value = _check(name, getattr(self, name))
            if value <= 0:
                raise ConfigError(f"{name} must be > 0, got {value!r}")
            set_(name, value)
        if self.adc_bits is not None:
            if (
                isinstance(self.adc_bits, bool)
                or int(self.adc_bits) != self.adc_bits
                or not (8 <= int(self.adc_bits) <= 16)
            ):
                raise ConfigError(
                    f"adc_bits must be an integer 8-16 or None, got {self.adc_bits!r}"
                )
            set_("adc_bits", int(self.adc_bits))
        for name in ("sky_gradient", "read_noise_gradient"):
            raw = getattr(self, name)
            try:
                grad = tuple(float(g) for g in np.ravel(raw))
            except (TypeError, ValueError):
                grad = ()
            if len(grad) != 2 or not all(math.isfinite(g) for g in grad):
                raise ConfigError(f"{name} must be two finite numbers, got {raw!r}")
            set_(name, grad)
        set_("shot_noise", bool(self.shot_noise))
        set_("dark_shot_noise", bool(self.dark_shot_noise))
        set_("fast_normals", bool(self.fast_normals))
        set_("sensor_seed", int(self.sensor_seed))
        vig = tuple(float(a) for a in np.ravel(self.vignetting))
        if not all(math.isfinite(a) for a in vig):
            raise ConfigError(f"vignetting must be finite coefficients, got {self.vignetting!r}")
        set_("vignetting", vig)
        for name, high in (("bloom_fraction", 1.0), ("nonlinearity_at_full_well", 0.5)):
            value = _check(name, getattr(self, name))
            if value > high:
                raise ConfigError(f"{name} must be within [0, {high:g}], got {value!r}")
            if value > 0 and self.full_well_e is None:
                raise ConfigError(f"{name} > 0 needs a full well (full_well_e), got None")
            set_(name, value)

    # ------------------------------------------------------------- presets
    def replace(self, **changes: Any) -> Detector:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def noiseless(self) -> Detector:
        """The same detector without any noise or fixed pattern.

        Shot, dark-shot and read noise, PRNU, DSNU, hot pixels and cosmic rays
        are switched off; sky, mean dark signal, bias, gain, full well and ADC stay.
        """
        return self.replace(
            shot_noise=False,
            dark_shot_noise=False,
            read_noise_e=0.0,
            row_noise_e=0.0,
            column_noise_e=0.0,
            prnu_rms=0.0,
            dsnu_rms=0.0,
            hot_pixel_fraction=0.0,
            cosmic_ray_rate_per_cm2_per_s=0.0,
        )

    @classmethod
    def ideal(cls) -> Detector:
        """A perfect detector: float32 electrons, no noise, background, bias or saturation."""
        return (
            cls()
            .noiseless()
            .replace(
                full_well_e=None,
                dark_current_e_per_s=0.0,
                bias_adu=0.0,
                gain_e_per_adu=1.0,
                adc_bits=None,
                sky_e_per_px_per_s=0.0,
            )
        )

    @property
    def max_adu(self) -> int | None:
        """Largest ADC output code (``2^bits - 1``), or None without ADC."""
        return None if self.adc_bits is None else (1 << self.adc_bits) - 1

    @property
    def output_dtype(self) -> np.dtype:
        return AdcTransfer.of(self).dtype

    @property
    def saturation_e(self) -> float:
        """Charge at which a pixel saturates (full well or ADC top), e- above bias."""
        limits = []
        if self.full_well_e is not None:
            limits.append(self.full_well_e)
        if self.max_adu is not None:
            top_e = (self.max_adu + 0.5 - self.bias_adu) * self.gain_e_per_adu
            b = self.nonlinearity_at_full_well
            if b > 0:
                # The charge whose response Q (1 - b Q / FW) reaches the ADC's top.
                full = self.full_well_e
                disc = 1.0 - 4.0 * b * top_e / full
                top_e = math.inf if disc < 0 else full * (1 - math.sqrt(disc)) / (2 * b)
            limits.append(top_e)
        return min(limits) if limits else math.inf

    @property
    def well_model(self) -> bool:
        """Whether blooming or the non-linear response is on (the read-out is then exact)."""
        return self.bloom_fraction > 0 or self.nonlinearity_at_full_well > 0

    def collect_charge(
        self, charge_e: NDArray[np.float64], shape: tuple[int, int] | None = None
    ) -> NDArray[np.float64]:
        """The charge the wells hold and read (e-): the full-well clip, blooming, non-linearity.

        Parameters
        ----------
        charge_e : ndarray of float64
            Collected charge per pixel, e- (flat).
        shape : (int, int), optional
            The frame's shape when ``charge_e`` is the whole frame (row-major);
            blooming needs it (the columns).

        Returns
        -------
        ndarray of float64
            ``min(Q, FW)`` by default; with ``bloom_fraction`` the spilled
            charge (:func:`_bloom_columns`); then ``Q (1 - b Q / FW)``.
        """
        full = self.full_well_e
        if full is None:
            return charge_e
        if self.bloom_fraction > 0:
            if shape is None or charge_e.size != shape[0] * shape[1]:
                raise ValueError("blooming needs the whole frame's charge and its shape")
            q = np.array(charge_e, np.float64).reshape(shape)
            _bloom_columns(q, float(full), self.bloom_fraction)
            q = q.ravel()
        else:
            q = np.minimum(charge_e, full)
        b = self.nonlinearity_at_full_well
        return q * (1.0 - (b / full) * q) if b > 0 else q

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    # ------------------------------------------------------------- fixed pattern
    def fixed_pattern(self, shape: tuple[int, int]) -> FixedPattern:
        """PRNU (with the vignetting), dark and hot-pixel maps (cached, from ``sensor_seed``)."""
        # Keyed by the pattern's own settings: detectors that differ only in
        # gain, noise or ADC share the maps.
        settings = (self.prnu_rms, self.dark_current_e_per_s, self.dsnu_rms)
        hot = (self.hot_pixel_fraction, self.hot_pixel_dark_e_per_s)
        return fixed_pattern_maps(
            (int(shape[0]), int(shape[1])),
            *settings,
            *hot,
            self.sensor_seed,
            vignetting=self.vignetting,
        )

    def sky_e(self, shape: tuple[int, int], exposure_s: float) -> float | NDArray[np.float32]:
        """Sky electrons per pixel in one exposure (scalar when uniform)."""
        return _with_gradient(self.sky_e_per_px_per_s * exposure_s, self.sky_gradient, shape)

    def read_noise_map_e(self, shape: tuple[int, int]) -> float | NDArray[np.float32]:
        """Read noise per pixel, e- rms (scalar when uniform)."""
        return _with_gradient(self.read_noise_e, self.read_noise_gradient, shape)

    def readout_offsets_e(
        self, shape: tuple[int, int], rng: np.random.Generator
    ) -> tuple[NDArray[np.float32] | None, NDArray[np.float32] | None]:
        """This frame's row offsets (H,) and the sensor's column offsets (W,), e-.

        Each is None when off.  The rows are drawn from ``rng`` only when row
        noise is on, so frames without it keep their pixels.
        """
        h, w = shape
        cols = (
            column_offsets_e(int(w), self.column_noise_e, self.sensor_seed)
            if self.column_noise_e > 0
            else None
        )
        rows = row_offsets_e(self, int(h), rng) if self.row_noise_e > 0 else None
        return rows, cols

    def background_mean_e(self, shape: tuple[int, int], exposure_s: float):
        """Expected background charge per pixel (sky through PRNU + dark), e-."""
        return background_model(self, (int(shape[0]), int(shape[1])), float(exposure_s)).mean_e

    # ------------------------------------------------------------- read-out
    def read_out(
        self,
        signal_e: NDArray[np.float32],
        *,
        exposure_s: float,
        rng: np.random.Generator,
    ) -> ReadoutResult:
        """Turn expected star electrons into a detector image.

        Parameters
        ----------
        signal_e : ndarray, shape (H, W)
            Expected star photoelectrons per pixel (before PRNU).
        exposure_s : float
            Exposure time, s (scales sky and dark).
        rng : numpy.random.Generator
            Source of the frame's noise.

        Returns
        -------
        ReadoutResult
        """
        signal = np.ascontiguousarray(signal_e, dtype=np.float32)
        shape = signal.shape
        bg = background_model(self, shape, float(exposure_s))
        cosmic = cosmic_rays(self, shape, exposure_s, rng)
        rows_e, cols_e = self.readout_offsets_e(shape, rng)
        adc = AdcTransfer.of(self)
        noisy = self.shot_noise or self.dark_shot_noise or self.read_noise_e > 0
        mode = bg.mode if noisy else "noiseless"
        if mode == "exact" or self.well_model:
            # Blooming needs every pixel's charge before the read noise: the
            # exact path forms it (the fused Gaussian kernel never does).
            offsets = None
            if rows_e is not None or cols_e is not None:
                r = np.zeros(shape[0], np.float32) if rows_e is None else rows_e
                c = np.zeros(shape[1], np.float32) if cols_e is None else cols_e
                offsets = c[None, :] + r[:, None]
            image = self._exact_read_out(signal, bg, rng, cosmic, adc, offsets)
        else:
            threshold = bg.exact_above_e
            if mode == "gaussian-background":
                threshold = min(threshold, self.exact_threshold_e)
            if mode == "noiseless":
                threshold = math.inf  # deterministic: the full-well clip is exact
            image = block_read_out(
                self,
                signal,
                bg,
                rng,
                cosmic,
                threshold=threshold,
                noisy=mode != "noiseless",
                row_offsets_e=rows_e,
                col_offsets_e=cols_e,
            )
        return ReadoutResult(
            image=image, units=adc.units, cosmic_rays=public_records(cosmic), noise_mode=mode
        )

    def _exact_read_out(
        self,
        signal: NDArray[np.float32],
        bg: BackgroundModel,
        rng: np.random.Generator,
        cosmic: list[dict[str, Any]],
        adc: AdcTransfer,
        offsets_e: NDArray[np.float32] | None,
    ) -> NDArray:
        """Poisson charge, normal read noise, pixel by pixel over the frame."""
        flat = signal.ravel().astype(np.float64)
        read_n = rng.standard_normal(flat.shape) if self.read_noise_e > 0 else None
        extra = None
        if cosmic and self.well_model:
            # Deposits join the charge before the well: they bloom and read non-linearly.
            idx = np.concatenate([c["_idx"] for c in cosmic])
            weights = np.concatenate([c["_e"] for c in cosmic])
            extra = np.bincount(idx, weights=weights, minlength=flat.size)
        vals = exact_charge(
            self, bg, np.arange(flat.size), flat, read_n, rng, extra_e=extra, shape=signal.shape
        )
        if offsets_e is not None:
            vals = vals + offsets_e.ravel()
        out = (vals * adc.scale + adc.offset).astype(np.float32).reshape(signal.shape)
        if cosmic and extra is None:
            # Deposits add charge (already random); they saturate at the full well.
            top = adc.level(self.full_well_e)
            flat_out = out.ravel()
            for c in cosmic:
                v = flat_out[c["_idx"]] + (c["_e"] * adc.scale).astype(np.float32)
                flat_out[c["_idx"]] = v if top is None else np.minimum(v, top)
        return adc.digitise(out)
