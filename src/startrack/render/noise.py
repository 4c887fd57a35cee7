"""The detector's noise model: background statistics, the noise mode, exact draws.

A pixel's value is Poisson(lam) (sky + dark + star, e-) plus Gaussian read
noise.  Drawing Poisson variates for a million pixels costs several times one
normal variate, so when that sum is close to Gaussian it is drawn as one
``N(lam, lam + read^2)`` float32 variate, **exact in mean and variance**.  The
criterion is its skewness ``lam / (lam + read^2)^1.5``, which peaks at
``2 / (3 sqrt(3) read)`` (0.077 for the default 5 e-):

* ``"gaussian"`` -- that bound over all pixels (background and stars) is below
  ``gaussian_max_skew`` (0.1);
* ``"gaussian-background"`` -- only the background passes; star pixels above
  ``exact_threshold_e`` are drawn exactly;
* ``"exact"`` -- otherwise.

Pixels that may reach the full well and cosmic-ray pixels are always drawn
exactly (:func:`exact_charge`: Poisson + normal), so saturation is exact.
:func:`background_model` holds the per-pixel background mean and variance
(in output units) and the mode, cached per detector, shape and exposure;
:mod:`~startrack.render.readout` and :mod:`~startrack.render.ziggurat` draw
the normals.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from startrack.render.adc import AdcTransfer
from startrack.render.background_kernel import background_maps
from startrack.render.fixed_pattern import FixedPattern

if TYPE_CHECKING:
    from startrack.render.detector import Detector

__all__ = ["BackgroundModel", "background_model", "exact_charge", "row_offsets_e"]


@dataclass(frozen=True)
class BackgroundModel:
    """Background (no stars) of one detector, shape and exposure.

    Attributes
    ----------
    pattern : FixedPattern
    sky_e, dark_e, mean_e : float or ndarray
        Sky (before PRNU), dark and mean background charge per pixel, e-.
    mode : str
        ``"gaussian"``, ``"gaussian-background"`` or ``"exact"`` (module docstring).
    skew_background, skew_all : float
        Largest skewness of a background pixel, and of any pixel with a star.
    exact_above_e : float
        Star signal (e-) above which a pixel may reach the full well.
    read_e : float or ndarray
        Read noise per pixel, e- rms (an array when it varies over the frame).
    mean_out, var_out : ndarray (H, W) of float32
        Background mean (with the ADC's half-code offset) and variance per
        pixel in output units (full maps even when uniform: the compiled
        read-out reads them pixel by pixel).
    prnu_scaled : ndarray (H, W) of float32
        PRNU times the output scale (star electrons to output units).
    """

    pattern: FixedPattern
    sky_e: Any
    dark_e: Any
    mean_e: Any
    mode: str
    skew_background: float
    skew_all: float
    exact_above_e: float
    read_e: Any
    mean_out: NDArray[np.float32]
    var_out: NDArray[np.float32]
    prnu_scaled: NDArray[np.float32]


def _frozen(a: Any) -> Any:
    arr = np.asarray(a, dtype=np.float32)
    if arr.ndim == 0:
        return np.float32(arr)
    arr.flags.writeable = False
    return arr


def _frozen_map(a: Any, shape: tuple[int, int]) -> NDArray[np.float32]:
    arr = np.asarray(a, np.float32)
    if arr.shape != shape or not arr.flags.c_contiguous or not arr.flags.owndata:
        # Numbers and views become a map of their own (the read-out reads it per pixel).
        arr = np.broadcast_to(arr, shape).copy()
    arr.flags.writeable = False
    return arr


def _extreme(a: Any, fn: Any) -> float:
    return float(fn(a)) if np.ndim(a) else float(a)


@dataclass(frozen=True)
class _SensorPart:
    """What a background model takes from the sensor alone (not the sky): cached."""

    pattern: FixedPattern
    dark_e: Any
    read_e: Any
    read_min_e: float
    read_max_e: float
    prnu_max: float
    prnu_scaled: NDArray[np.float32]


@functools.lru_cache(maxsize=8)
def _sensor_part(det: Detector, shape: tuple[int, int], exposure_s: float) -> _SensorPart:
    # Keyed by a detector whose sky is neutral: frames whose sky changes (stray
    # light, the Earth) share the dark, read-noise and PRNU maps.
    fp = det.fixed_pattern(shape)
    if fp.dark_e_per_s is None:
        dark = det.dark_current_e_per_s * exposure_s
    else:
        dark = _frozen(fp.dark_e_per_s * np.float32(exposure_s))
    read_e = det.read_noise_map_e(shape)
    scale = AdcTransfer.of(det).scale
    return _SensorPart(
        pattern=fp,
        dark_e=dark,
        read_e=read_e if np.ndim(read_e) == 0 else _frozen(read_e),
        read_min_e=_extreme(read_e, np.min),
        read_max_e=_extreme(read_e, np.max),
        prnu_max=1.0 if fp.prnu is None else float(np.max(fp.prnu)),
        prnu_scaled=_frozen_map(scale if fp.prnu is None else fp.prnu * scale, shape),
    )


def _background_charge(
    det: Detector, part: _SensorPart, sky: Any, shape: tuple[int, int], adc: AdcTransfer
) -> tuple[Any, Any, Any, tuple[float, float, float, float]]:
    """``mean_e``, ``mean_out``, ``var_out`` and the extremes ``(shot lo, shot hi,
    mean max, var max)`` of a background (sky e- per pixel, a number or a map)."""
    fp, dark, read_e = part.pattern, part.dark_e, part.read_e
    if fp.prnu is None and np.ndim(sky) == 0 and np.ndim(dark) == 0:
        # Uniform mean (numbers, float64); only the read noise may vary.
        mean_e = sky + dark
        shot = (sky if det.shot_noise else 0.0) + (dark if det.dark_shot_noise else 0.0)
        var_e = shot + np.square(read_e)
        extremes = (float(shot), float(shot), float(mean_e), _extreme(var_e, np.max))
        return mean_e, mean_e * adc.scale + adc.offset, var_e * adc.scale * adc.scale, extremes
    empty = np.zeros((0, 0), np.float32)

    def as_map(a: Any) -> NDArray[np.float32]:
        return np.ascontiguousarray(a, np.float32) if np.ndim(a) else empty

    photo_map, dark_map = fp.prnu is not None or np.ndim(sky) > 0, np.ndim(dark) > 0
    shot_value = math.nan  # a map, unless no noisy charge is one (then a float64 number)
    if not ((det.shot_noise and photo_map) or (det.dark_shot_noise and dark_map)):
        shot_value = (sky if det.shot_noise else 0.0) + (dark if det.dark_shot_noise else 0.0)
    # The shot variance is the mean when both charges are noisy (no map of its own).
    shot_is_mean = math.isnan(shot_value) and det.shot_noise and det.dark_shot_noise
    read_is_map = np.ndim(read_e) > 0
    mean_e, mean_out, var_out = (np.empty(shape, np.float32) for _ in range(3))
    shot = empty if shot_is_mean or not math.isnan(shot_value) else np.empty(shape, np.float32)
    var_e = np.empty(shape, np.float32) if read_is_map else empty
    background_maps(
        as_map(sky), np.float32(0.0 if np.ndim(sky) else sky),
        empty if fp.prnu is None else fp.prnu,
        as_map(dark), np.float32(0.0 if np.ndim(dark) else dark),
        as_map(read_e), 0.0 if read_is_map else float(np.square(read_e)),
        bool(det.shot_noise), bool(det.dark_shot_noise), float(shot_value),
        float(adc.scale), float(adc.offset), mean_e, mean_out, var_out, shot, var_e,
    )  # fmt: skip
    mean_e.flags.writeable = False
    if not math.isnan(shot_value):
        lo = hi = float(shot_value)
    else:
        shot_map = mean_e if shot_is_mean else shot
        lo, hi = _extreme(shot_map, np.min), _extreme(shot_map, np.max)
    # float64(x) + c rounds monotonically: the largest variance is that of the largest shot.
    var_max = _extreme(var_e, np.max) if read_is_map else float(hi + np.square(read_e))
    return mean_e, mean_out, var_out, (lo, hi, _extreme(mean_e, np.max), var_max)


@functools.lru_cache(maxsize=8)
def background_model(det: Detector, shape: tuple[int, int], exposure_s: float) -> BackgroundModel:
    """Background mean and variance per pixel in output units, and the noise mode (cached).

    The sensor's own maps (dark, read noise, PRNU) are cached apart from the
    sky, so a frame with another sky level costs one compiled pass
    (:func:`~startrack.render.background_kernel.background_maps`).
    """
    part = _sensor_part(
        det.replace(sky_e_per_px_per_s=0.0, sky_gradient=(0.0, 0.0)), shape, exposure_s
    )
    sky = det.sky_e(shape, exposure_s)
    adc = AdcTransfer.of(det)
    mean_e, mean_out, var_out, (lo, hi, mean_max, var_max) = _background_charge(
        det, part, sky, shape, adc
    )
    # The skewness is largest where the read noise is smallest.
    r2 = part.read_min_e**2

    # Skewness of Poisson(lam) + N(0, r^2) is lam / (lam + r^2)^1.5; it peaks at
    # lam = 2 r^2 (value 2 / (3 sqrt(3) r)) and falls off on both sides.
    def max_skew(lo: float, hi: float) -> float:
        candidates = [lo, hi] + ([2 * r2] if lo < 2 * r2 < hi else [])
        return max((c / (c + r2) ** 1.5 for c in candidates if 0 < c < math.inf), default=0.0)

    skew_bg = max_skew(lo, hi)
    # Star pixels add Poisson signal on top of the background: lam in [lo, inf).
    if not det.shot_noise:
        skew_all = skew_bg
    elif r2 == 0:
        skew_all = math.inf if lo <= 0 else 1 / math.sqrt(lo)
    else:
        skew_all = max_skew(lo, math.inf)
    below_well = det.full_well_e is None or mean_max + 8 * math.sqrt(var_max) < det.full_well_e
    limit = det.gaussian_max_skew
    # Blooming and the non-linear response need the exact charge (Detector.read_out).
    if limit > 0 and below_well and skew_bg <= limit and not det.well_model:
        mode = "gaussian" if skew_all <= limit else "gaussian-background"
    else:
        mode = "exact"
    # Star pixels that may reach the full well are drawn exactly (and clipped).
    if det.full_well_e is None:
        exact_above_e = math.inf
    else:
        fw = det.full_well_e
        exact_above_e = max(
            0.0,
            (fw - 6 * math.sqrt(fw + part.read_max_e**2) - mean_max) / max(part.prnu_max, 1e-6),
        )
    return BackgroundModel(
        pattern=part.pattern,
        sky_e=sky,
        dark_e=part.dark_e,
        mean_e=mean_e,
        mode=mode,
        skew_background=skew_bg,
        skew_all=skew_all,
        exact_above_e=exact_above_e,
        read_e=part.read_e,
        mean_out=_frozen_map(mean_out, shape),
        var_out=_frozen_map(var_out, shape),
        prnu_scaled=part.prnu_scaled,
    )


def exact_charge(
    det: Detector,
    bg: BackgroundModel,
    idx: NDArray,
    star_e: NDArray,
    read_n: NDArray | None,
    rng: np.random.Generator,
    *,
    extra_e: NDArray | None = None,
    shape: tuple[int, int] | None = None,
) -> NDArray[np.float64]:
    """Charge + read noise (e-) of the pixels ``idx`` (flat indices), drawn exactly.

    Poisson photo-charge (stars ``star_e`` + sky, through the PRNU) and dark
    charge, held by the well (:meth:`~startrack.render.detector.Detector.collect_charge`:
    the full-well clip, blooming along the columns when ``idx`` is the whole
    frame of ``shape``, the non-linear response), plus the read noise
    (``bg.read_e``) times ``read_n``; ``extra_e`` is charge added without shot
    noise (cosmic-ray deposits).
    """
    fp = bg.pattern
    sky = bg.sky_e
    sky_i = sky.ravel()[idx] if isinstance(sky, np.ndarray) else sky
    photo = np.asarray(star_e, np.float64) + sky_i
    if fp.prnu is not None:
        photo = photo * fp.prnu.ravel()[idx]
    dark = bg.dark_e
    dark_i = dark.ravel()[idx] if isinstance(dark, np.ndarray) else np.full(idx.shape, dark)
    if det.shot_noise and det.dark_shot_noise:
        q = rng.poisson(photo + dark_i).astype(np.float64)
    else:
        q = rng.poisson(photo).astype(np.float64) if det.shot_noise else photo
        q = q + (rng.poisson(dark_i) if det.dark_shot_noise else dark_i)
    if extra_e is not None:
        q = q + extra_e
    q = det.collect_charge(q, shape)
    if det.read_noise_e > 0 and read_n is not None:
        read = bg.read_e.ravel()[idx] if np.ndim(bg.read_e) else bg.read_e
        q = q + read * read_n
    return q


def row_offsets_e(det: Detector, height: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """This frame's offset of each row (temporal row noise), e-: ``row_noise_e * N(0, 1)``."""
    return (np.float32(det.row_noise_e) * rng.standard_normal(height, np.float32)).astype(
        np.float32
    )
