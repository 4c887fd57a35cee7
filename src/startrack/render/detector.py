"""Detector: photoelectrons -> digital numbers, with every noise source switchable.

Per pixel, in this order (Janesick, *Photon Transfer*, ch. 2 and 5):

1. photo-signal ``S = PRNU * (stars + sky)``; ``sky`` is uniform plus an
   optional linear gradient; ``PRNU`` a fixed gain map ``1 + prnu_rms * N(0, 1)``;
2. dark signal ``D = dark_map * t``; the map is ``dark_current_e_per_s`` times
   ``1 + dsnu_rms * N(0, 1)`` (clipped at 0), with a fraction of hot pixels at
   ``hot_pixel_dark_e_per_s``;
3. charge ``Q = Poisson(S) + Poisson(D)`` (each term deterministic when its
   shot noise is off), plus cosmic-ray deposits, clipped at the full well;
4. read-out ``Q + N(0, read_noise_e^2)``;
5. ADC ``DN = floor((Q + read) / gain + bias + 1/2)`` clipped to
   ``[0, 2^bits - 1]`` (``adc_bits=None`` keeps float32 electrons).

PRNU, DSNU and hot pixels come from ``sensor_seed`` alone: the same sensor has
the same fixed pattern in every frame, whatever the frame's ``rng``.

Speed (documented approximation)
--------------------------------
Drawing Poisson variates for a million pixels costs several times one normal
variate.  A pixel's value is Poisson(lam) (sky + dark + star, e-) plus
Gaussian read noise; when that sum is close to Gaussian it is drawn as one
``N(lam, lam + read^2)`` float32 variate, **exact in mean and variance**.  The
criterion is its skewness ``lam / (lam + read^2)^1.5``, which peaks at
``2 / (3 sqrt(3) read)`` (0.077 for the default 5 e-): mode ``"gaussian"``
when that bound over all pixels is below ``gaussian_max_skew`` (0.1);
``"gaussian-background"`` when only the background passes (then star pixels
above ``exact_threshold_e`` are drawn exactly); ``"exact"`` otherwise.
Pixels that may reach the full well and cosmic-ray pixels are always drawn
exactly (Poisson + normal), so saturation is exact.  ``gaussian_max_skew=0``
turns the approximation off.  The normals themselves are exact
(:func:`box_muller`), drawn in fixed row blocks on parallel threads.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from startrack.errors import ConfigError

__all__ = ["Detector", "FixedPattern", "ReadoutResult", "box_muller"]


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


@dataclass(frozen=True)
class FixedPattern:
    """A sensor's fixed-pattern maps (float32, shape (H, W)); None where switched off.

    Attributes
    ----------
    prnu : ndarray or None
        Photo-response gain per pixel (mean ~1).
    dark_e_per_s : ndarray or None
        Dark current per pixel, e-/s (DSNU and hot pixels included).
    hot_pixels : ndarray of bool or None
        Which pixels are hot.
    """

    prnu: NDArray[np.float32] | None
    dark_e_per_s: NDArray[np.float32] | None
    hot_pixels: NDArray[np.bool_] | None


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
    gaussian_max_skew : float
        Background pixels are drawn as one Gaussian when the skewness of
        Poisson + read noise is below this (default 0.1; 0: always exact).
    exact_threshold_e : float
        Pixels where a star contributes more than this (e-) are drawn exactly
        (Poisson + normal) even when the background is Gaussian (default 0.5).
    fast_normals : bool
        Draw the per-pixel normals by :func:`box_muller` on float32 uniforms
        (default True, 2.5x faster); False uses ``Generator.standard_normal``.
    """

    full_well_e: float | None = 20000.0
    shot_noise: bool = True
    dark_current_e_per_s: float = 20.0
    dark_shot_noise: bool = True
    read_noise_e: float = 5.0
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
    gaussian_max_skew: float = 0.1
    exact_threshold_e: float = 0.5
    fast_normals: bool = True

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        set_("full_well_e", _check("full_well_e", self.full_well_e, allow_none=True))
        if self.full_well_e is not None and self.full_well_e <= 0:
            raise ConfigError(f"full_well_e must be > 0 or None, got {self.full_well_e!r}")
        for name in (
            "dark_current_e_per_s",
            "read_noise_e",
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
        grad = tuple(float(g) for g in np.ravel(self.sky_gradient))
        if len(grad) != 2 or not all(math.isfinite(g) for g in grad):
            raise ConfigError(
                f"sky_gradient must be two finite numbers, got {self.sky_gradient!r}"
            )
        set_("sky_gradient", grad)
        set_("shot_noise", bool(self.shot_noise))
        set_("dark_shot_noise", bool(self.dark_shot_noise))
        set_("fast_normals", bool(self.fast_normals))
        set_("sensor_seed", int(self.sensor_seed))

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
            prnu_rms=0.0,
            dsnu_rms=0.0,
            hot_pixel_fraction=0.0,
            cosmic_ray_rate_per_cm2_per_s=0.0,
        )

    @classmethod
    def ideal(cls) -> Detector:
        """A perfect detector: float32 electrons, no noise, background, bias or saturation."""
        return cls(
            full_well_e=None,
            shot_noise=False,
            dark_current_e_per_s=0.0,
            dark_shot_noise=False,
            read_noise_e=0.0,
            prnu_rms=0.0,
            dsnu_rms=0.0,
            hot_pixel_fraction=0.0,
            bias_adu=0.0,
            gain_e_per_adu=1.0,
            adc_bits=None,
            sky_e_per_px_per_s=0.0,
        )

    @property
    def max_adu(self) -> int | None:
        """Largest ADC output code (``2^bits - 1``), or None without ADC."""
        return None if self.adc_bits is None else (1 << self.adc_bits) - 1

    @property
    def output_dtype(self) -> np.dtype:
        if self.adc_bits is None:
            return np.dtype(np.float32)
        return np.dtype(np.uint8 if self.adc_bits <= 8 else np.uint16)

    @property
    def saturation_e(self) -> float:
        """Charge at which a pixel saturates (full well or ADC top), e- above bias."""
        limits = []
        if self.full_well_e is not None:
            limits.append(self.full_well_e)
        if self.max_adu is not None:
            limits.append((self.max_adu + 0.5 - self.bias_adu) * self.gain_e_per_adu)
        return min(limits) if limits else math.inf

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    # ------------------------------------------------------------- fixed pattern
    def fixed_pattern(self, shape: tuple[int, int]) -> FixedPattern:
        """PRNU, dark-current and hot-pixel maps of this sensor (cached; from ``sensor_seed``)."""
        return _fixed_pattern(
            (int(shape[0]), int(shape[1])),
            self.prnu_rms,
            self.dark_current_e_per_s,
            self.dsnu_rms,
            self.hot_pixel_fraction,
            self.hot_pixel_dark_e_per_s,
            self.sensor_seed,
        )

    def sky_e(self, shape: tuple[int, int], exposure_s: float) -> float | NDArray[np.float32]:
        """Sky electrons per pixel in one exposure (scalar when uniform)."""
        sky = self.sky_e_per_px_per_s * exposure_s
        gx, gy = self.sky_gradient
        if gx == 0.0 and gy == 0.0:
            return sky
        h, w = shape
        fx = gx * (np.arange(w, dtype=np.float32) - (w - 1) / 2) / w
        fy = gy * (np.arange(h, dtype=np.float32) - (h - 1) / 2) / h
        return (np.float32(sky) * (1.0 + fy[:, None] + fx[None, :])).clip(0).astype(np.float32)

    def background_mean_e(self, shape: tuple[int, int], exposure_s: float):
        """Expected background charge per pixel (sky through PRNU + dark), e-."""
        return _background(self, (int(shape[0]), int(shape[1])), float(exposure_s))["mean_e"]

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
        bg = _background(self, shape, float(exposure_s))
        cosmic = self._cosmic_rays(shape, exposure_s, rng)
        adc = self.adc_bits is not None
        scale = 1.0 / self.gain_e_per_adu if adc else 1.0
        offset = (self.bias_adu + 0.5) if adc else 0.0  # +1/2: floor() rounds to nearest
        noisy = self.shot_noise or self.dark_shot_noise or self.read_noise_e > 0
        mode = bg["mode"] if noisy else "noiseless"
        top = None if self.full_well_e is None else np.float32(self.full_well_e * scale + offset)
        if mode == "exact":
            # Poisson charge, normal read noise, pixel by pixel over the frame.
            flat = signal.ravel().astype(np.float64)
            read_n = rng.standard_normal(flat.shape) if self.read_noise_e > 0 else None
            vals = self._exact(np.arange(flat.size), flat, bg, read_n, rng)
            out = (vals * scale + offset).astype(np.float32).reshape(shape)
        else:
            threshold = bg["exact_above_e"]
            if mode == "gaussian-background":
                threshold = min(threshold, self.exact_threshold_e)
            if mode == "noiseless":
                threshold = math.inf  # deterministic: the full-well clip is exact
            image = self._block_read_out(
                signal,
                bg,
                rng,
                cosmic,
                threshold=threshold,
                noisy=mode != "noiseless",
            )
            records = [{k: v for k, v in c.items() if not k.startswith("_")} for c in cosmic]
            return ReadoutResult(
                image=image,
                units="adu" if adc else "electron",
                cosmic_rays=records,
                noise_mode=mode,
            )
        if cosmic:
            # Deposits add charge (already random); they saturate at the full well.
            flat = out.ravel()
            for c in cosmic:
                v = flat[c["_idx"]] + (c["_e"] * scale).astype(np.float32)
                flat[c["_idx"]] = v if top is None else np.minimum(v, top)
        if adc:
            np.clip(out, 0, self.max_adu, out=out)
            image = out.astype(self.output_dtype)
        else:
            image = out
        records = [{k: v for k, v in c.items() if not k.startswith("_")} for c in cosmic]
        return ReadoutResult(
            image=image,
            units="adu" if adc else "electron",
            cosmic_rays=records,
            noise_mode=mode,
        )

    def _normals(self, gen: np.random.Generator, shape: tuple[int, int]) -> NDArray:
        return (
            box_muller(gen, shape)
            if self.fast_normals
            else gen.standard_normal(shape, dtype=np.float32)
        )

    def _block_read_out(
        self,
        signal: NDArray[np.float32],
        bg: dict,
        rng: np.random.Generator,
        cosmic: list[dict[str, Any]],
        *,
        threshold: float,
        noisy: bool,
    ) -> NDArray:
        """Gaussian-mode (or noiseless) read-out in row blocks processed in parallel.

        Per block, in cache: star signal through the PRNU, its shot variance
        added to the background's, one normal per pixel scaled and shifted,
        ADC.  Afterwards pixels above ``threshold`` e- of star signal (they may
        reach the full well) and cosmic-ray pixels are redrawn exactly, each
        with a fresh normal for its read noise.
        """
        h, w = signal.shape
        adc = self.adc_bits is not None
        scale = 1.0 / self.gain_e_per_adu if adc else 1.0
        offset = (self.bias_adu + 0.5) if adc else 0.0
        top = self.max_adu
        mean_out, var_out, prnu = bg["mean_out"], bg["var_out"], bg["prnu_scaled"]
        full = None if self.full_well_e is None else np.float32(self.full_well_e * scale + offset)
        image = np.empty((h, w), self.output_dtype)
        bounds = np.linspace(0, h, _NOISE_BLOCKS + 1).astype(int)
        gens = _block_generators(rng) if noisy else None
        finite = math.isfinite(threshold)
        exact: list[NDArray] = [np.zeros(0, np.intp)] * _NOISE_BLOCKS
        f_scale = np.float32(scale)

        def rows(a: Any, r0: int, r1: int) -> Any:
            return a[r0:r1] if np.ndim(a) else a

        def work(i: int) -> None:
            r0, r1 = int(bounds[i]), int(bounds[i + 1])
            sig = signal[r0:r1]
            if finite and sig.max() > threshold:
                exact[i] = np.flatnonzero(sig > threshold) + r0 * w
            star = sig * rows(prnu, r0, r1)  # output units
            if noisy:
                n = self._normals(gens[i], (r1 - r0, w))
                if self.shot_noise:
                    sd = star * f_scale  # star shot variance, output units^2
                    sd += rows(var_out, r0, r1)
                    np.sqrt(sd, out=sd)
                    n *= sd
                else:
                    n *= rows(bg["std_out"], r0, r1)
                n += star
            else:
                n = star
            n += rows(mean_out, r0, r1)
            if full is not None and not noisy:
                np.minimum(n, full, out=n)
            if adc:
                np.clip(n, 0, top, out=image[r0:r1], casting="unsafe")  # truncation = floor
            else:
                image[r0:r1] = n

        _run_blocks(work)
        flat_sig = signal.ravel()
        ex = np.concatenate(exact)
        extra = None
        if cosmic:
            cr_idx = np.concatenate([c["_idx"] for c in cosmic])
            cr_val = np.concatenate([c["_e"] for c in cosmic])
            cr_idx, inverse = np.unique(cr_idx, return_inverse=True)
            ex = np.union1d(ex, cr_idx)
            extra = np.zeros(ex.size)
            extra[np.searchsorted(ex, cr_idx)] = np.bincount(inverse, weights=cr_val)
        if ex.size:
            ex_raw = rng.standard_normal(ex.size) if noisy else None
            ex_e = flat_sig[ex].astype(np.float64)
            vals = self._exact(ex, ex_e, bg, ex_raw, rng, extra_e=extra) * scale + offset
            if adc:
                vals = np.floor(np.clip(vals, 0, top))
            image.ravel()[ex] = vals.astype(image.dtype)
        return image

    def _exact(
        self,
        idx: NDArray,
        star_e: NDArray,
        bg: dict,
        read_n: NDArray | None,
        rng: np.random.Generator,
        *,
        extra_e: NDArray | None = None,
    ) -> NDArray[np.float64]:
        """Charge + read noise (e-) of the pixels ``idx``, drawn exactly.

        ``extra_e`` is charge added without shot noise (cosmic-ray deposits).
        """
        fp = bg["pattern"]
        sky = bg["sky_e"]
        sky_i = sky.ravel()[idx] if isinstance(sky, np.ndarray) else sky
        photo = np.asarray(star_e, np.float64) + sky_i
        if fp.prnu is not None:
            photo = photo * fp.prnu.ravel()[idx]
        dark = bg["dark_e"]
        dark_i = dark.ravel()[idx] if isinstance(dark, np.ndarray) else np.full(idx.shape, dark)
        if self.shot_noise and self.dark_shot_noise:
            q = rng.poisson(photo + dark_i).astype(np.float64)
        else:
            q = rng.poisson(photo).astype(np.float64) if self.shot_noise else photo
            q = q + (rng.poisson(dark_i) if self.dark_shot_noise else dark_i)
        if extra_e is not None:
            q = q + extra_e
        if self.full_well_e is not None:
            q = np.minimum(q, self.full_well_e)
        if self.read_noise_e > 0 and read_n is not None:
            q = q + self.read_noise_e * read_n
        return q

    def _cosmic_rays(
        self, shape: tuple[int, int], exposure_s: float, rng: np.random.Generator
    ) -> list[dict[str, Any]]:
        rate = self.cosmic_ray_rate_per_cm2_per_s
        if rate <= 0:
            return []
        h, w = shape
        area_cm2 = h * w * (self.pitch_mm * 0.1) ** 2
        n_hits = int(rng.poisson(rate * area_cm2 * exposure_s))
        hits = []
        for _ in range(n_hits):
            x0, y0 = rng.uniform(-0.5, w - 0.5), rng.uniform(-0.5, h - 0.5)
            length = rng.exponential(self.cosmic_ray_mean_length_px)
            angle = rng.uniform(0, 2 * math.pi)
            n_steps = max(1, math.ceil(length / 0.25))
            t = (np.arange(n_steps) + 0.5) / n_steps * length
            xs = np.clip(np.rint(x0 + t * math.cos(angle)), 0, w - 1).astype(np.intp)
            ys = np.clip(np.rint(y0 + t * math.sin(angle)), 0, h - 1).astype(np.intp)
            flat = ys * w + xs
            # Charge per pixel ~ path length inside it (0.25 px steps), at least
            # one pixel's worth for a track that stops in its first pixel.
            uniq, counts = np.unique(flat, return_counts=True)
            e = counts * (max(length, 1.0) / n_steps) * self.cosmic_ray_e_per_px
            hits.append(
                {
                    "x_px": float(x0),
                    "y_px": float(y0),
                    "length_px": float(length),
                    "angle_deg": math.degrees(angle),
                    "electrons": float(e.sum()),
                    "_idx": uniq,
                    "_e": e,
                }
            )
        return hits


# A frame's normal variates come in this many row blocks (64 rows, 256 KB of
# float32: a block's draw, arithmetic and ADC stay in the L2 cache), each
# from its own child generator, processed on parallel threads (numpy releases
# the GIL).  The block count is fixed, so the pixels do not depend on the cores.
_NOISE_BLOCKS = 16
# Threads per read-out; STARTRACK_RENDER_THREADS=1 avoids oversubscription when
# many processes render at once (the pixels do not change).
_MAX_THREADS = max(1, int(os.environ.get("STARTRACK_RENDER_THREADS", "4") or 4))
_POOL: ThreadPoolExecutor | None = None
_POOL_PID = -1  # a forked child must not reuse the parent's (threadless) pool


def _block_generators(rng: np.random.Generator) -> list[np.random.Generator]:
    seed_seq = getattr(rng.bit_generator, "seed_seq", None)
    if isinstance(seed_seq, np.random.SeedSequence):
        seeds = seed_seq.spawn(_NOISE_BLOCKS)
    else:  # a generator without a SeedSequence: seed the children from its stream
        seeds = [np.random.SeedSequence(int(v)) for v in rng.integers(2**63, size=_NOISE_BLOCKS)]
    # SFC64 is the fastest of numpy's bit generators (~20% over PCG64).
    return [np.random.Generator(np.random.SFC64(ss)) for ss in seeds]


def _run_blocks(work: Any) -> None:
    global _POOL, _POOL_PID
    workers = min(_MAX_THREADS, os.cpu_count() or 1)
    if workers <= 1:
        for i in range(_NOISE_BLOCKS):
            work(i)
        return
    if _POOL is None or os.getpid() != _POOL_PID:
        _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="startrack-noise")
        _POOL_PID = os.getpid()
    for future in [_POOL.submit(work, i) for i in range(_NOISE_BLOCKS)]:
        future.result()


_TWO_PI_F32 = np.float32(2.0 * np.pi)


def box_muller(gen: np.random.Generator, shape: tuple[int, ...]) -> NDArray[np.float32]:
    """Standard normal float32 variates by the Box-Muller transform of float32 uniforms.

    ``z0 = r cos(2 pi u2)``, ``z1 = r sin(2 pi u2)`` with ``r = sqrt(-2 ln(1 - u1))``
    are exactly N(0, 1) and independent for exact uniforms (Box & Muller 1958).
    With numpy's float32 uniforms (multiples of 2^-24) the only deviations are
    float32 rounding and a tail cut at ``|z| <= sqrt(48 ln 2) = 5.77`` (probability
    8e-9 per variate, a variance deficit < 1e-7).  numpy's SIMD log/sin/cos make
    it ~2.5x faster than ``Generator.standard_normal(dtype=float32)`` (ziggurat).
    """
    n = int(np.prod(shape))
    half = (n + 1) // 2
    u = gen.random(2 * half, dtype=np.float32)
    r, a = u[:half], u[half:]
    np.negative(r, out=r)
    np.log1p(r, out=r)  # ln(1 - u1) in [-16.6, 0]: never log(0)
    r *= np.float32(-2.0)
    np.sqrt(r, out=r)
    a *= _TWO_PI_F32
    out = np.empty(2 * half, np.float32)
    np.cos(a, out=out[:half])
    np.sin(a, out=out[half:])
    out[:half] *= r
    out[half:] *= r
    return out[:n].reshape(shape)


@functools.lru_cache(maxsize=4)
def _fixed_pattern(
    shape: tuple[int, int],
    prnu_rms: float,
    dark_current_e_per_s: float,
    dsnu_rms: float,
    hot_fraction: float,
    hot_dark_e_per_s: float,
    sensor_seed: int,
) -> FixedPattern:
    # One child stream per map: changing one map's settings never changes another.
    prnu_ss, dsnu_ss, hot_ss = np.random.SeedSequence([sensor_seed, 0x5EED]).spawn(3)
    prnu = None
    if prnu_rms > 0:
        g = np.random.default_rng(prnu_ss).standard_normal(shape, dtype=np.float32)
        prnu = np.clip(1.0 + np.float32(prnu_rms) * g, 0.0, None).astype(np.float32)
    dark = None
    hot = None
    if dsnu_rms > 0 or hot_fraction > 0:
        dark = np.full(shape, dark_current_e_per_s, np.float32)
        if dsnu_rms > 0:
            g = np.random.default_rng(dsnu_ss).standard_normal(shape, dtype=np.float32)
            dark *= np.clip(1.0 + np.float32(dsnu_rms) * g, 0.0, None)
        if hot_fraction > 0:
            hot = np.random.default_rng(hot_ss).random(shape, dtype=np.float32) < hot_fraction
            dark[hot] = hot_dark_e_per_s
    for arr in (prnu, dark, hot):
        if arr is not None:
            arr.flags.writeable = False
    return FixedPattern(prnu=prnu, dark_e_per_s=dark, hot_pixels=hot)


@functools.lru_cache(maxsize=8)
def _background(det: Detector, shape: tuple[int, int], exposure_s: float) -> dict[str, Any]:
    """Background (no stars) mean and variance per pixel in output units, cached.

    Also chooses the noise mode (see the module docstring): ``"gaussian"``
    (every pixel one Gaussian: background and star pixels alike are within the
    skewness bound), ``"gaussian-background"`` (star pixels above
    ``exact_threshold_e`` exact) or ``"exact"``.
    """
    fp = det.fixed_pattern(shape)
    sky = det.sky_e(shape, exposure_s)
    photo = sky if fp.prnu is None else (np.float32(sky) * fp.prnu).astype(np.float32)
    if fp.dark_e_per_s is None:
        dark = det.dark_current_e_per_s * exposure_s
    else:
        dark = (fp.dark_e_per_s * np.float32(exposure_s)).astype(np.float32)
    mean_e = photo + dark
    shot = (photo if det.shot_noise else 0.0) + (dark if det.dark_shot_noise else 0.0)
    r2 = det.read_noise_e**2
    var_e = shot + r2

    def extreme(a: Any, fn: Any) -> float:
        return float(fn(a)) if np.ndim(a) else float(a)

    # Skewness of Poisson(lam) + N(0, r^2) is lam / (lam + r^2)^1.5; it peaks at
    # lam = 2 r^2 (value 2 / (3 sqrt(3) r)) and falls off on both sides.
    def max_skew(lo: float, hi: float) -> float:
        candidates = [lo, hi] + ([2 * r2] if lo < 2 * r2 < hi else [])
        return max((c / (c + r2) ** 1.5 for c in candidates if 0 < c < math.inf), default=0.0)

    lo, hi = extreme(shot, np.min), extreme(shot, np.max)
    skew_bg = max_skew(lo, hi)
    # Star pixels add Poisson signal on top of the background: lam in [lo, inf).
    if not det.shot_noise:
        skew_all = skew_bg
    elif r2 == 0:
        skew_all = math.inf if lo <= 0 else 1 / math.sqrt(lo)
    else:
        skew_all = max_skew(lo, math.inf)
    mean_max = extreme(mean_e, np.max)
    var_max = extreme(var_e, np.max)
    below_well = det.full_well_e is None or mean_max + 8 * math.sqrt(var_max) < det.full_well_e
    limit = det.gaussian_max_skew
    if limit > 0 and below_well and skew_bg <= limit:
        mode = "gaussian" if skew_all <= limit else "gaussian-background"
    else:
        mode = "exact"
    # Star pixels that may reach the full well are drawn exactly (and clipped).
    prnu_max = 1.0 if fp.prnu is None else float(np.max(fp.prnu))
    if det.full_well_e is None:
        exact_above_e = math.inf
    else:
        fw = det.full_well_e
        exact_above_e = max(0.0, (fw - 6 * math.sqrt(fw + r2) - mean_max) / max(prnu_max, 1e-6))
    if det.adc_bits is not None:
        scale, offset = 1.0 / det.gain_e_per_adu, det.bias_adu + 0.5
    else:
        scale, offset = 1.0, 0.0

    def frozen(a: Any) -> Any:
        arr = np.asarray(a, dtype=np.float32)
        if arr.ndim == 0:
            return np.float32(arr)
        arr.flags.writeable = False
        return arr

    return {
        "pattern": fp,
        "sky_e": sky,
        "dark_e": dark,
        "mean_e": mean_e,
        "mode": mode,
        "skew_background": skew_bg,
        "skew_all": skew_all,
        "exact_above_e": exact_above_e,
        "mean_out": frozen(mean_e * scale + offset),
        "var_out": frozen(var_e * scale * scale),
        "std_out": frozen(np.sqrt(var_e) * scale),
        "prnu_scaled": np.float32(scale) if fp.prnu is None else frozen(fp.prnu * scale),
    }
