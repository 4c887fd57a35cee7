"""On-orbit calibration of a scenario run, scored against the drifting truth.

The identified stars of every valid frame go to an estimator of
:data:`startrack.calibrate.onorbit.ESTIMATORS` (``ekf``, ``batch``...).
Its start is ``[calibration] initial_camera`` (the sensor's nominal camera
by default).  With a thermal drift the EKF needs process noise; ``"auto"``
sizes a random walk to the drift the thermal profile predicts:

for a parameter drifting by ``s`` per processed frame, measured by one frame
with variance ``R`` (the median over frames of the marginal variance from the
per-frame Fisher information, :func:`startrack.calibrate.onorbit.fisher_per_frame`),
a random-walk Kalman filter with per-frame step ``q`` settles at
``P ~ q sqrt(R)`` and lags a ramp by ``s sqrt(R) / q``.  Requiring the lag
to stay below a quarter of the filter's own sigma (so the truth stays within
3 sigma for more than 99 % of frames) gives ``q = (4 s R^(1/4))^(2/3)``.

The score: per parameter, the estimate after each frame against the truth at
that frame (``history`` of the estimator, ``f_mm``, ``x0_mm``, ``y0_mm`` of
the timeline), the fraction of frames within 3 sigma, and the final error.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from startrack.errors import CalibrationError, ConfigError

__all__ = ["auto_process_noise", "calibrate_scenario", "initial_camera"]

_NAMES = ("x0_mm", "y0_mm", "f_mm")


def initial_camera(scenario: Any) -> Any:
    """The calibration's start: ``nominal`` (the sensor's camera), a name or a TOML."""
    from pathlib import Path

    from startrack.camera import load_camera, require_model

    spec = scenario.calibration.initial_camera
    if spec == "nominal":
        cam = scenario.sensor.camera
    else:
        path = Path(spec)
        if spec not in ("seed", "seed-initial") and not path.is_absolute():
            spec = str(scenario.base_dir / path)
        cam = load_camera(spec)
    return require_model(cam, what="scenario --calibrate (it estimates f_mm, x0_mm, y0_mm)")


def auto_process_noise(
    scenario: Any, matches: Any, camera: Any, *, frames_per_step: float
) -> dict[str, float] | None:
    """Random-walk steps per frame sized to the thermal drift (module notes), mm; None: none."""
    from startrack.calibrate.onorbit import fisher_per_frame

    rates = scenario.thermal.max_rate_mm_per_s(orbit_period_s=scenario.orbit_period_s)
    if not any(rates.values()):
        return None
    _, info = fisher_per_frame(matches, camera, names=_NAMES)
    cov = np.linalg.pinv(info)
    out = {}
    for k, name in enumerate(_NAMES):
        rate = rates[name]
        if rate == 0:
            continue
        variance = float(np.median(cov[:, k, k]))
        step = rate * scenario.time.interval_s * frames_per_step
        out[name] = (4.0 * step * variance**0.25) ** (2.0 / 3.0)
    return out


def calibrate_scenario(
    scenario: Any, matches: Any, timeline: Any, *, method: str
) -> dict[str, Any]:
    """Calibrate on orbit from a run's matches and score it against the truth.

    Returns
    -------
    dict
        ``method``, ``f_err_mm``, ``x0_err_px``, ``y0_err_px`` (final
        estimate minus the truth at the last frame used), ``within_3sigma``
        (fraction of frames per parameter), ``process_noise``, ``frames``,
        ``seconds`` and ``history`` (arrays for the plot: ``t_s``,
        ``estimate``, ``sigma``, ``truth``, per parameter).
    """
    from startrack.calibrate.onorbit import ESTIMATORS, run_method

    if method not in ESTIMATORS:
        raise ConfigError(
            f"unknown calibration method {method!r}; allowed: {', '.join(ESTIMATORS)}"
        )
    if matches is None or len(matches) == 0:
        raise CalibrationError("no frame was identified: nothing to calibrate")
    camera = initial_camera(scenario)
    options: dict[str, Any] = {}
    noise = scenario.calibration.process_noise
    if "process_noise" in ESTIMATORS[method].options:
        if noise == "auto":
            n_used = max(matches.n_frames, 1)
            noise = auto_process_noise(
                scenario, matches, camera, frames_per_step=len(timeline) / n_used
            )
        if noise:
            options["process_noise"] = dict(noise)
    result = run_method(method, matches, camera, **options)
    frames = np.asarray(result.frame_ids, dtype=np.int64)
    row = np.searchsorted(timeline.index, frames)
    pitch = camera.pitch_mm
    hist = np.asarray(result.history, float)
    hsig = np.asarray(result.history_sigma, float)
    names = list(result.names)
    history: dict[str, Any] = {"t_s": timeline.t_s[row]}
    within = {}
    final = {}
    for name in _NAMES:
        if name not in names:
            continue
        j = names.index(name)
        truth = getattr(timeline, name)[row]
        err = hist[:, j] - truth
        sig = hsig[:, j]
        ok = np.isfinite(err) & np.isfinite(sig)
        within[name] = float(np.mean(np.abs(err[ok]) <= 3.0 * sig[ok])) if ok.any() else math.nan
        final[name] = float(result.estimate[j] - truth[-1])
        history[name] = {"estimate": hist[:, j], "sigma": hsig[:, j], "truth": truth}
    return {
        "method": method,
        "f_err_mm": final.get("f_mm", math.nan),
        "x0_err_px": final.get("x0_mm", math.nan) / pitch,
        "y0_err_px": final.get("y0_mm", math.nan) / pitch,
        "within_3sigma": within,
        "sigma": dict(zip(names, np.asarray(result.sigma).tolist(), strict=True)),
        "process_noise": options.get("process_noise"),
        "frames": int(frames.size),
        "rejected_frames": int(np.asarray(result.rejected_frames).size),
        "seconds": float(result.seconds),
        "history": history,
    }
