"""The pipeline's comparison with the truth, and what a frame's result carries across processes."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from startrack.centroid.match import match_pairs
from startrack.errors import FrameFormatError
from startrack.frames import Frame
from startrack.pipeline.run.frame import FrameResult


def _greedy_reference(cx, cy, tx, ty, radius_px):
    """The definition, by brute force: every pair by distance, each star at most once."""
    d = np.hypot(cx[:, None] - tx[None, :], cy[:, None] - ty[None, :])
    pairs = sorted(
        (float(d[i, j]), i, j)
        for i in range(d.shape[0])
        for j in range(d.shape[1])
        if np.isfinite(d[i, j]) and d[i, j] <= radius_px
    )
    used_c, used_t, out = set(), set(), []
    for dist, i, j in pairs:
        if i not in used_c and j not in used_t:
            used_c.add(i)
            used_t.add(j)
            out.append((i, j, dist))
    return out


def test_match_pairs_is_the_nearest_first_one_to_one_matching():
    """Crowded fields (many centroids contesting one truth star and the reverse) and NaN
    positions: the pairs, their order and distances are the brute-force greedy's."""
    rng = np.random.default_rng(3)
    for _ in range(60):
        n_c, n_t = rng.integers(0, 80, 2)
        side_px = rng.uniform(4.0, 40.0)  # down to ~10 stars per radius disc
        cx, cy = rng.uniform(0, side_px, (2, n_c))
        tx, ty = rng.uniform(0, side_px, (2, n_t))
        if n_c:
            cx[rng.integers(n_c)] = np.nan
        if n_t:
            ty[rng.integers(n_t)] = np.nan
        ci, ti, dist = match_pairs(cx, cy, tx, ty, 1.5)
        ref = _greedy_reference(cx, cy, tx, ty, 1.5)
        assert [(int(i), int(j)) for i, j in zip(ci, ti, strict=True)] == [r[:2] for r in ref]
        np.testing.assert_allclose(dist, [r[2] for r in ref], rtol=1e-15, atol=0)


def test_match_pairs_prefers_the_nearest_of_a_contested_star():
    # Centroids A and B 0.2 and 0.3 px from truth star 1; star 2 is 1.32 px from A and
    # 1.0 px from B.  Nearest first: A-1, then B-2 (any other order could pair A-2, B-1).
    ci, ti, dist = match_pairs([10.2, 9.7], [5.0, 5.0], [10.0, 9.2], [5.0, 5.866], 1.5)
    assert list(zip(ci.tolist(), ti.tolist(), strict=True)) == [(0, 0), (1, 1)]
    np.testing.assert_allclose(dist, [0.2, 1.0], atol=1e-3)


@pytest.fixture(scope="module")
def result_and_frame():
    from startrack.camera import Camera
    from startrack.pipeline.run import RunConfig
    from startrack.pipeline.run.driver import simulated_source
    from startrack.pipeline.run.frame import process_frame

    source = simulated_source(RunConfig(n_frames=1, seed=5, sim_camera=Camera.seed_default()))
    frame = source.frame(0)
    return process_frame(frame, None, index=0, name="sim:0"), frame


def test_a_result_ships_arrays_and_gives_the_same_tables(result_and_frame):
    """What travels from a worker is arrays; the Tables made from them hold the same
    columns as the centroider's table and as the identification's matches table."""
    from startrack.pipeline import stage_calls

    res, frame = result_and_frame
    assert res.identified
    back = pickle.loads(pickle.dumps(res, protocol=5))
    assert all(isinstance(v, np.ndarray) for v in back.star_columns.values())
    assert back.__dict__.get("_star_columns_table") is None  # no Table was shipped
    stars = stage_calls.find_stars(frame)
    matches = stage_calls.identify(stars, frame.camera).to_matches(frame=0)
    for table, ref in ((back.stars, stars), (back.matches, matches)):
        assert len(table) == len(ref)
        for name in table.colnames:
            np.testing.assert_array_equal(table[name], ref[name])
    assert set(back.matches.colnames) == set(matches.colnames)
    assert back.stars is back.stars  # made once
    # Once made, the Tables stay out of the pickled state.
    assert "_star_columns_table" not in pickle.loads(pickle.dumps(back)).__dict__


def test_truth_comparison_matches_the_brute_force_pairs(result_and_frame):
    """Per-centroid truth HIP and errors of a rendered frame against the definition."""
    res, frame = result_and_frame
    st, tr = res.star_columns, frame.stars
    cx, cy = np.asarray(st["x_px"]), np.asarray(st["y_px"])
    tx, ty = np.asarray(tr["x_px"], float), np.asarray(tr["y_px"], float)
    ref = _greedy_reference(cx, cy, tx, ty, 1.5)
    i = np.array([r[0] for r in ref])
    j = np.array([r[1] for r in ref])
    assert len(ref) > 100
    np.testing.assert_allclose(res.centroid_dx_px, cx[i] - tx[j], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.centroid_dy_px, cy[i] - ty[j], rtol=0, atol=1e-12)
    expected_hip = np.full(cx.size, -1)
    expected_hip[i] = np.asarray(tr["hip"])[j]
    np.testing.assert_array_equal(res.truth_hip, expected_hip)


def test_frame_star_columns_become_a_table_only_when_asked():
    cols = {
        "hip": np.array([1, 2]),
        "mag": np.array([5.0, 6.0]),
        "x_px": np.array([1.0, 2.0]),
        "y_px": np.array([3.0, 4.0]),
        "electrons": np.array([1e4, 5e3]),
        "in_frame": np.array([True, False]),
        "saturated": np.array([False, False]),
    }
    frame = Frame(image=np.zeros((8, 8), np.uint16), stars=cols)
    assert frame.star_columns is cols  # read without a Table
    copy = frame.replace(exposure_s=0.1)
    assert copy.star_columns is cols  # a copy keeps the columns as they are
    assert list(frame.stars.colnames) == list(cols)
    np.testing.assert_array_equal(frame.stars["x_px"], cols["x_px"])
    assert frame.star_columns["x_px"] is frame.stars["x_px"]  # now the Table's
    back = pickle.loads(pickle.dumps(frame))
    np.testing.assert_array_equal(back.stars["hip"], cols["hip"])
    with pytest.raises(FrameFormatError, match="lacks column"):
        Frame(image=np.zeros((8, 8), np.uint16), stars={"hip": np.array([1])})
    assert FrameResult(index=0, name="x", status="error").stars is None
