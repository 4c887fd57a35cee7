"""Fixtures of the identification tests: the seed database and a Monte Carlo runner."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.attitude import random_attitudes
from startrack.identify import PairDatabase, identify
from startrack.identify.simulate import FieldConfig, score_identification, simulate_field


@pytest.fixture(scope="session")
def seed_db(seed_camera, catalog) -> PairDatabase:
    """Pair database of the seed sensor for stars to Hp 5.5 (cached on disk)."""
    return PairDatabase.for_camera(seed_camera, mag_limit=5.5, catalog=catalog)


def run_monte_carlo(
    catalog,
    true_camera,
    db,
    config: FieldConfig,
    n: int,
    *,
    seed: int,
    id_camera=None,
    max_error_arcsec: float = 60.0,
    prior_error_deg: float | None = None,
) -> dict[str, int]:
    """Identify ``n`` simulated fields at random attitudes; count the outcomes."""
    rotations = random_attitudes(n, rng=seed)
    rng = np.random.default_rng(seed + 1)
    counts = {"correct": 0, "wrong": 0, "failed": 0}
    for i in range(n):
        field = simulate_field(catalog, true_camera, rotations[i], config=config, rng=rng)
        prior = None
        if prior_error_deg is not None:
            from scipy.spatial.transform import Rotation

            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            prior = Rotation.from_rotvec(np.radians(prior_error_deg) * axis) * rotations[i]
        result = identify(
            field.to_table(),
            id_camera if id_camera is not None else true_camera,
            database=db,
            prior=prior,
            prior_sigma_deg=prior_error_deg,
        )
        counts[score_identification(result, field, max_error_arcsec=max_error_arcsec)] += 1
    return counts


@pytest.fixture(scope="session")
def monte_carlo():
    """The Monte Carlo runner :func:`run_monte_carlo`."""
    return run_monte_carlo


def allowed_failures(n: int, target_rate: float, *, confidence: float = 0.99) -> int:
    """Largest failure count consistent with ``target_rate`` success at ``confidence``.

    ``k`` with ``P(X > k) < 1 - confidence`` for ``X ~ Binomial(n, 1 - target_rate)``:
    a solver that truly meets the target fails the test in < 1 % of runs.
    """
    from scipy.stats import binom

    return int(binom.ppf(confidence, n, 1.0 - target_rate))


def binomial_design(
    claimed_rate: float, factor: float, *, confidence: float = 0.99, power: float = 0.9
) -> tuple[int, int]:
    """Trials ``n`` and allowed count ``k`` that resolve a claimed (failure) rate.

    ``k`` is the binomial bound of the claim (a solver that meets it exceeds
    ``k`` in < 1 - ``confidence`` of runs); ``n`` is the smallest number of
    trials for which a solver ``factor`` times worse exceeds ``k`` with
    probability >= ``power``.  So the test can fail for the reason it names.
    """
    from scipy.stats import binom

    p_bad = min(1.0, factor * claimed_rate)
    n = 5
    while True:
        k = int(binom.ppf(confidence, n, claimed_rate))
        if binom.sf(k, n, p_bad) >= power:
            return n, k
        n += max(1, n // 50)


@pytest.fixture(scope="session")
def failures_allowed():
    """The binomial threshold :func:`allowed_failures`."""
    return allowed_failures


@pytest.fixture(scope="session")
def design():
    """The trial-count and threshold design :func:`binomial_design`."""
    return binomial_design
