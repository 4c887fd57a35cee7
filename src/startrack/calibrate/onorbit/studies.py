"""The issue's robustness studies: misidentification, distortion, focal-length drift.

Each function runs Monte Carlo over independent point-level runs and returns a
JSON-friendly dict; the tests (small) and the benchmark (full size) use them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from startrack.camera import Camera

from .angles import ALL_PARAMETERS, DEFAULT_PARAMETERS
from .batch import batch
from .crb import crb
from .ekf import ekf, paper_ekf
from .simulate import simulate_matches

__all__ = [
    "DISTORTION_NAMES",
    "corner_k1_per_mm2",
    "study_distortion",
    "study_drift",
    "study_misidentification",
]

#: The parameters of the distortion study (all of them; kept for callers of this name).
DISTORTION_NAMES = ALL_PARAMETERS


def corner_k1_per_mm2(camera: Camera, corner_px: float = 1.0) -> float:
    """k1 whose radial displacement ``k1 r^3`` is ``corner_px`` at the detector corner."""
    r = 0.5 * np.hypot(camera.width_px, camera.height_px) * camera.pitch_mm
    return corner_px * camera.pitch_mm / r**3


def _err(res, truth: Camera, names) -> np.ndarray:
    return res.estimate - np.array([getattr(truth, n) for n in names])


def _rms(e) -> list[float]:
    return np.sqrt(np.mean(np.square(e), axis=0)).tolist()


def study_misidentification(
    *, frames: int = 5000, runs: int = 20, fraction: float = 0.01, seed: int = 0
) -> dict[str, Any]:
    """Clean vs 1 % misidentified matches: gated EKF/batch, ungated EKF, paper EKF."""
    truth, init = Camera.seed_default(), Camera.seed_initial_guess()
    seeds = np.random.SeedSequence(seed).spawn(runs)
    keys = ("ekf_clean", "ekf_gated", "ekf_ungated", "paper_ekf", "batch_gated", "batch_clean")
    errs: dict[str, list] = {k: [] for k in keys}
    caught, injected = 0, 0
    for r in range(runs):
        clean = simulate_matches(frames, rng=np.random.default_rng(seeds[r]))
        dirty = simulate_matches(
            frames, misid_fraction=fraction, rng=np.random.default_rng(seeds[r])
        )
        errs["ekf_clean"].append(_err(ekf(clean.matches, init), truth, DEFAULT_PARAMETERS))
        errs["batch_clean"].append(_err(batch(clean.matches, init), truth, DEFAULT_PARAMETERS))
        gated = ekf(dirty.matches, init)
        errs["ekf_gated"].append(_err(gated, truth, DEFAULT_PARAMETERS))
        errs["ekf_ungated"].append(
            _err(ekf(dirty.matches, init, gate_probability=None), truth, DEFAULT_PARAMETERS)
        )
        errs["paper_ekf"].append(_err(paper_ekf(dirty.matches, init), truth, DEFAULT_PARAMETERS))
        errs["batch_gated"].append(_err(batch(dirty.matches, init), truth, DEFAULT_PARAMETERS))
        bad = np.nonzero(dirty.misidentified)[0]
        injected += bad.size
        caught += np.isin(bad, gated.rejected_rows).sum()
    pitch = truth.pitch_mm
    scale = np.array([1 / pitch, 1 / pitch, 1.0])
    out = {
        k: dict(zip(("x0_px", "y0_px", "f_mm"), (np.array(_rms(v)) * scale).tolist(), strict=True))
        for k, v in errs.items()
    }
    out.update({"frames": frames, "runs": runs, "fraction": fraction, "injected": int(injected)})
    out["gated_stars_caught_fraction"] = float(caught / max(1, injected))
    return out


def study_distortion(
    *, frames: int = 5000, runs: int = 20, corner_px: float = 1.0, seed: int = 0
) -> dict[str, Any]:
    """k1 giving ``corner_px`` at the corner: recover k1, k2 (and the f bias without them)."""
    base = Camera.seed_default()
    truth = base.replace(k1_per_mm2=corner_k1_per_mm2(base, corner_px))
    init = Camera.seed_initial_guess()
    seeds = np.random.SeedSequence(seed).spawn(runs)
    e_ekf, e_batch, e_none, bounds = [], [], [], []
    for r in range(runs):
        run = simulate_matches(frames, camera=truth, rng=np.random.default_rng(seeds[r]))
        e_ekf.append(_err(ekf(run.matches, init, names=DISTORTION_NAMES), truth, DISTORTION_NAMES))
        e_batch.append(
            _err(batch(run.matches, init, names=DISTORTION_NAMES), truth, DISTORTION_NAMES)
        )
        e_none.append(_err(ekf(run.matches, init), truth, DEFAULT_PARAMETERS))
        bounds.append(np.sqrt(np.diag(crb(run.matches, truth, names=DISTORTION_NAMES))))
    bound = np.mean(bounds, axis=0)
    return {
        "frames": frames,
        "runs": runs,
        "k1_true_per_mm2": truth.k1_per_mm2,
        "names": list(DISTORTION_NAMES),
        "crb": bound.tolist(),
        "ekf_rms": _rms(e_ekf),
        "batch_rms": _rms(e_batch),
        "ekf_rms_over_crb": (np.array(_rms(e_ekf)) / bound).tolist(),
        "batch_rms_over_crb": (np.array(_rms(e_batch)) / bound).tolist(),
        "no_distortion_bias_f_mm": float(np.mean(np.array(e_none)[:, 2])),
        "no_distortion_bias_x0_px": float(np.mean(np.array(e_none)[:, 0]) / base.pitch_mm),
        "no_distortion_rms_f_mm": float(_rms(np.array(e_none))[2]),
    }


def study_drift(
    *,
    frames: int = 2000,
    drift_mm: float = 0.01,
    process_noise_f_mm: float = 5e-5,
    burn_in: int = 200,
    seed: int = 0,
) -> dict[str, Any]:
    """Linear drift of f: the EKF with process noise follows it within 3 sigma."""
    init = Camera.seed_initial_guess()
    run = simulate_matches(frames, f_drift_mm=drift_mm, rng=seed)
    with_q = ekf(run.matches, init, process_noise={"f_mm": process_noise_f_mm})
    without = ekf(run.matches, init)
    pos = np.searchsorted(np.arange(frames), with_q.frame_ids)
    f_true = run.f_true_mm[pos]
    err_q = with_q.history[:, 2] - f_true
    sig_q = with_q.history_sigma[:, 2]
    err_0 = without.history[:, 2] - f_true
    sig_0 = without.history_sigma[:, 2]
    tail = slice(burn_in, None)
    return {
        "frames": frames,
        "drift_mm": drift_mm,
        "process_noise_f_mm": process_noise_f_mm,
        "within_3sigma_fraction": float(np.mean(np.abs(err_q[tail]) <= 3 * sig_q[tail])),
        "max_abs_err_mm": float(np.max(np.abs(err_q[tail]))),
        "median_sigma_mm": float(np.median(sig_q[tail])),
        "final_err_mm": float(err_q[-1]),
        "no_q_within_3sigma_fraction": float(np.mean(np.abs(err_0[tail]) <= 3 * sig_0[tail])),
        "no_q_final_err_mm": float(err_0[-1]),
        "history": {
            "frame": with_q.frame_ids,
            "f_true": f_true,
            "f_q": with_q.history[:, 2],
            "sigma_q": sig_q,
            "f_no_q": without.history[:, 2],
        },
    }
