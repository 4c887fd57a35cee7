"""The compiled neighbour searches and mesh filter against brute-force references.

Close stamp pairs (:func:`~startrack.centroid.deblend.close_pairs`, also
with stamps appended to known ones), the
local PSF reference of the companion term (the median over the nearest
reference stars) and the background mesh's median filter are checked
against numpy/scipy written out in the test: a full distance matrix, a
per-star sort of the distances with ``np.median``, ``ndimage.median_filter``.
Residual candidates are checked on noiseless erf-integrated stars (where the
residual peaks is known) and on a rendered frame (no two rows at one position).
The residual round restricted to its stars is checked against the whole
frame's round as main ran it (numpy's pair masks, every star deblended), for
every method, with and without dropped candidates.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy import ndimage

from startrack.centroid import find_stars
from startrack.centroid.background import _median_filter
from startrack.centroid.deblend import close_pairs, residual_candidates
from startrack.centroid.stamps import PIXEL_VAR, RESULT_FIELDS, MethodResult, extract_stamps
from startrack.centroid.uncertainty import _local_reference


@pytest.mark.parametrize(("n", "seed"), [(0, 0), (1, 1), (2, 2), (300, 3), (2000, 4)])
def test_close_pairs_match_distance_matrix(n, seed):
    rng = np.random.default_rng(seed)
    x = rng.integers(0, 512, n)
    y = rng.integers(0, 512, n)
    x[: n // 5] = x[n // 5 : 2 * (n // 5)]  # equal columns: the sweep's ties
    stamps = SimpleNamespace(x_px=x, y_px=y, half_px=4)
    psf = 0.8
    reach = 4 + 3.0 * np.sqrt(psf**2 + PIXEL_VAR)
    d2 = (x[:, None] - x[None, :]) ** 2 + (y[:, None] - y[None, :]) ** 2
    i, j = np.nonzero(np.triu(d2 <= reach**2, k=1))
    got = close_pairs(stamps, psf)
    assert got.shape == (i.size, 2)
    np.testing.assert_array_equal(got, np.column_stack([i, j]))  # sorted (i, j), i < j
    # Stamps appended to others (the residual stars) are numbered after them.
    n_first = n - n // 7
    first = SimpleNamespace(x_px=x[:n_first], y_px=y[:n_first], half_px=4)
    rest = SimpleNamespace(x_px=x[n_first:], y_px=y[n_first:])
    both = close_pairs(first, psf, added=rest)
    np.testing.assert_array_equal(both, np.column_stack([i, j]))


def _brute_reference(x, y, values, ref, k):
    """Per star, the median of each row of ``values`` over its k nearest references."""
    idx = np.flatnonzero(ref & np.isfinite(values).all(axis=0))
    out = np.zeros_like(values)
    for g in np.flatnonzero(np.isfinite(x) & np.isfinite(y)):
        d2 = (x[idx] - x[g]) ** 2 + (y[idx] - y[g]) ** 2
        near = idx[np.argsort(np.where(np.isfinite(d2), d2, np.inf), kind="stable")[:k]]
        out[:, g] = np.median(values[:, near], axis=1)
    return out


@pytest.mark.parametrize(("n", "n_ref"), [(400, 100), (400, 6), (60, 9), (500, 300)])
def test_local_reference_matches_sorted_distances(n, n_ref):
    rng = np.random.default_rng(n + n_ref)
    x = rng.uniform(0, 1024, n)
    y = rng.uniform(0, 1024, n)
    x[3] = np.nan  # a star without a position: no value
    y[7] = np.nan
    values = rng.normal(size=(3, n))
    values[1, 5] = np.nan  # never a reference
    ref = np.zeros(n, dtype=bool)
    ref[rng.choice(n, n_ref, replace=False)] = True
    ref[[3, 7]] = True  # positionless references come last (at infinite distance)
    got = _local_reference(x, y, values, ref)
    np.testing.assert_allclose(got, _brute_reference(x, y, values, ref, 9), rtol=0, atol=1e-15)
    assert np.all(got[:, [3, 7]] == 0.0)


def test_local_reference_ties_keep_the_first_references():
    # Stars on integer positions: many references at exactly equal distances,
    # so which of them are kept (the first in index order) sets the medians.
    rng = np.random.default_rng(12)
    gx, gy = np.meshgrid(np.arange(12.0), np.arange(12.0))
    pick = rng.choice(144, 60, replace=False)
    x, y = gx.ravel()[pick] * 4.0, gy.ravel()[pick] * 4.0
    ref = rng.random(60) < 0.7
    for trial in range(20):
        values = rng.normal(size=(3, 60))
        got = _local_reference(x, y, values, ref)
        np.testing.assert_array_equal(
            got, _brute_reference(x, y, values, ref, 9), f"trial {trial}"
        )


def test_local_reference_needs_five_references():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0, 100, (2, 20))
    ref = np.zeros(20, dtype=bool)
    ref[:4] = True
    assert np.all(_local_reference(x, y, rng.normal(size=(3, 20)), ref) == 0.0)


@pytest.mark.parametrize("shape", [(1, 1), (1, 6), (4, 7), (16, 16), (33, 40)])
@pytest.mark.parametrize("size", [1, 2, 3, 5])
def test_mesh_median_filter_matches_ndimage(shape, size):
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    mesh = rng.normal(100.0, 3.0, size=shape)
    mesh.ravel()[::3] = 100.0  # ties
    expected = ndimage.median_filter(mesh, size=size, mode="nearest")
    np.testing.assert_array_equal(_median_filter(mesh, size), expected)


def _point_result(dx_px, flux_adu):
    """A MethodResult of stars measured at ``dx_px`` (dy 0) with ``flux_adu``."""
    one = np.ones(len(dx_px))
    return MethodResult(
        dx_px=np.asarray(dx_px, float), dy_px=0 * one, flux_adu=np.asarray(flux_adu, float),
        width_px=one, sigma_px=0.01 * one, sigma_x_px=0.01 * one, sigma_y_px=0.01 * one,
        background_adu=0 * one, flags=np.zeros(one.size, np.int64), n_iter=one.astype(np.int64),
    )  # fmt: skip


def test_residual_candidate_never_on_a_stamp_centre(star_image):
    """A star measured 1.9 px off its detection pixel leaves its residual on that
    pixel: a candidate there would get the same stamp and duplicate the star
    (find_stars returned two rows at one position).  A real companion is found.
    """
    # Noiseless pixel-integrated Gaussians (erf differences, the conftest's builder).
    img = star_image(
        (41, 61), [20.0, 48.0], [20.0, 20.0], [3000.0, 1500.0], 1.0,
        background_e=0.0, noise=False,
    )  # fmt: skip
    stamps = extract_stamps(
        img, np.array([20, 45]), np.array([20, 20]), 4,
        background_adu=np.zeros(2), noise_adu=np.ones(2),
    )  # fmt: skip
    # Star 0 "measured" 1.9 px left of its stamp centre (faint model): the
    # residual peaks on the centre pixel, 1.9 px from the measured position.
    # Star 1 measured on its centre; the companion 3 px right is in no model.
    res = _point_result([-1.9, 0.0], [1.0, 1.0])
    nx, ny, parents = residual_candidates(stamps, res, 1.0, 1.0, 5.0)
    assert (nx.tolist(), ny.tolist(), parents.tolist()) == ([48], [20], [1])


def test_find_stars_rows_are_distinct(render_frames):
    """No two rows of a table at one position (frame 0 of the centroid
    benchmark's seed had a residual candidate duplicating its parent)."""
    (frame,) = render_frames(1, seed=2026)
    tab = find_stars(frame, method="cog")
    xy = np.column_stack([tab["x_px"], tab["y_px"]])
    xy = xy[np.isfinite(xy).all(axis=1)]
    assert len(xy) > 300
    assert len(np.unique(xy, axis=0)) == len(xy)


@pytest.fixture(scope="module")
def residual_frame(render_frames):
    """A frame whose residual round has, for every method, a candidate whose
    drop sends its neighbour back and one whose drop deblends the round again."""
    (frame,) = render_frames(1, seed=0)
    return frame


@pytest.fixture(scope="module", params=["iwcog", "cog", "wcog", "gauss"])
def residual_inputs(request, residual_frame):
    """The method's config and the arguments of find_stars' call of
    :func:`~startrack.centroid.deblend.residual_round` on :func:`residual_frame`."""
    from startrack.centroid import core

    seen, config = [], []
    real_round, real_deblend = core.residual_round, core.deblend_neighbours
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(core, "residual_round", lambda *a: seen.append(a) or real_round(*a))
        mp.setattr(
            core,
            "deblend_neighbours",
            lambda *a, **k: config.append(a[2]) or real_deblend(*a, **k),
        )
        find_stars(residual_frame, method=request.param)
    assert seen, "the frame has residual candidates"
    assert config[-1].method == request.param
    return config[-1], seen[0]


def _main_dropped_neighbours(pairs, fresh, drop):
    """main's test of the stars next to dropped candidates (numpy, whole frame):
    the stars ``hit`` and whether the round is deblended again."""
    i, j = pairs[:, 0], pairs[:, 1]
    hit = np.zeros(fresh.size, dtype=bool)
    hit[i[drop[j]]] = True
    hit[j[drop[i]]] = True
    near_new = np.zeros(fresh.size, dtype=bool)
    kept_new = fresh & ~drop
    near_new[i[kept_new[j]]] = True
    near_new[j[kept_new[i]]] = True
    hit &= ~drop
    return hit, bool((hit & (near_new | fresh)).any())


def _main_round(config, stamps, first, fresh, pairs, drop):
    """The residual round on the whole frame as main ran it: every star
    deblended, then the dropped candidates undone (the stars next to them back
    to ``first``, or the round run again without them) and their rows removed.
    Returns the result and whether the round was run again."""
    from startrack.centroid.deblend import _merge, deblend_neighbours

    res = deblend_neighbours(first, stamps, config, fresh=fresh, pairs=pairs)
    hit, again = _main_dropped_neighbours(pairs, fresh, drop)
    keep = ~drop
    if again:
        index = np.cumsum(keep) - 1
        both = keep[pairs[:, 0]] & keep[pairs[:, 1]]
        kept = index[pairs[both]].astype(np.int64)
        rerun = deblend_neighbours(
            first.select(keep), stamps.select(keep), config, fresh=fresh[keep], pairs=kept
        )
        res = _merge(res, np.flatnonzero(keep), rerun)
    else:
        restore = np.flatnonzero(hit)
        res = _merge(res, restore, first.select(restore))
    return res.select(keep), again


def _drop_case(case, pairs, fresh):
    """The residual candidates dropped (a mask of all stars): ``"none"``; every
    other candidate whose drop alone sends its neighbours back
    (``"restore"``); those and the first whose drop alone has the round run
    again (``"again"``)."""
    drop = np.zeros(fresh.size, dtype=bool)
    if case == "none":
        return drop
    alone = {True: [], False: []}
    for c in np.flatnonzero(fresh):
        one = np.zeros(fresh.size, dtype=bool)
        one[c] = True
        alone[_main_dropped_neighbours(pairs, fresh, one)[1]].append(c)
    assert len(alone[False]) >= 2, "candidates whose drop sends a neighbour back"
    drop[alone[False][::2]] = True
    if case == "again":
        assert alone[True], "a candidate whose drop has the round run again"
        drop[alone[True][0]] = True
    return drop


@pytest.mark.parametrize("case", ["none", "restore", "again"])
def test_residual_round_restricted_to_its_stars(residual_inputs, case):
    """The second deblending round on the new residual stars and their close
    pairs alone (:class:`~startrack.centroid.deblend.ResidualRound`), with the
    dropped candidates undone (:func:`~startrack.centroid.deblend.undo_dropped`),
    gives the whole frame's round as main ran it, bit for bit."""
    from startrack.centroid.deblend import residual_round, undo_dropped

    config, (stamps, res, new_stamps, new_res, pairs) = residual_inputs
    n_old, n_new = len(stamps), len(new_stamps)
    fresh = np.arange(n_old + n_new) >= n_old
    first, all_stamps = res.concat(new_res), stamps.concat(new_stamps)
    drop = _drop_case(case, pairs, fresh)
    whole, again = _main_round(config, all_stamps, first, fresh, pairs, drop)
    assert again == (case == "again")
    rnd = residual_round(stamps, res, new_stamps, new_res, pairs)
    assert 0 < rnd.old.size < n_old
    local = rnd.deblend(config)
    back = np.zeros(0, np.int64)
    if drop.any():
        rnd_drop = np.concatenate([np.zeros(rnd.old.size, dtype=bool), drop[n_old:]])
        local, back = undo_dropped(config, rnd, local, rnd_drop)
    kept = np.flatnonzero(~drop[n_old:])
    got = rnd.result(res, local, kept, back)
    for name in RESULT_FIELDS:
        np.testing.assert_array_equal(getattr(got, name), getattr(whole, name), err_msg=name)
    if case != "none":
        # The undoing matters: without it some kept star would differ.
        plain = _main_round(config, all_stamps, first, fresh, pairs, np.zeros_like(drop))[0]
        assert not np.array_equal(plain.dx_px[~drop], whole.dx_px, equal_nan=True)
