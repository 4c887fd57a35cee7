"""The identified-star table (``startrack.identified``) and the four calibrator tables on it."""

from __future__ import annotations

import math

import astropy.units as u
import numpy as np
import pytest
from astropy.coordinates import SkyCoord

from startrack.calibrate.ground import SkyObservations
from startrack.calibrate.ground.field import FieldObservation, FieldSite
from startrack.calibrate.onorbit import MATCH_COLUMNS, Matches
from startrack.calibrate.sky import SkyStars
from startrack.errors import CalibrationError
from startrack.identified import IdentifiedStars

RNG = np.random.default_rng(12)
N = 7
RA_DEG = RNG.uniform(0.0, 360.0, N)
DEC_DEG = RNG.uniform(-80.0, 80.0, N)
# Independent reference: astropy's unit vectors of these RA/Dec.
U = SkyCoord(ra=RA_DEG * u.deg, dec=DEC_DEG * u.deg).cartesian.xyz.value.T


def _common(frame=(2, 0, 1, 0, 2, 1, 0)):
    return {
        "frame": np.array(frame),
        "hip": np.arange(100, 100 + N),
        "x_px": RNG.uniform(0, 1000, N),
        "y_px": RNG.uniform(0, 1000, N),
        "sigma_px": RNG.uniform(0.05, 0.2, N),
    }


def _tables():
    """One table of each of the four kinds over the same stars (frames unsorted)."""
    c = _common()
    return {
        "matches": Matches(**c, u_icrs=U),
        "sky": SkyStars(**c, world=U, mag=np.full(N, 5.0)),
        "ground": SkyObservations(**c, vectors_icrs=U, mag=np.full(N, 5.0), n_frames=10),
        "field": FieldObservation(
            **c,
            t_true_s=np.zeros(N),
            t_recorded_s=np.zeros(N),
            enu_start=U,
            start_time="2026-03-20T14:00:00",
            site=FieldSite(),
        ),
    }


def _directions(table: IdentifiedStars) -> np.ndarray:
    name = next(f.name for f in table.per_star_fields() if f.metadata["kind"] == "unit")
    return getattr(table, name)


@pytest.mark.parametrize("kind", ["matches", "sky", "ground", "field"])
def test_every_table_keeps_the_catalog_geometry(kind):
    """Inter-star angles of the stored directions are astropy's separations (what calibrates)."""
    table = _tables()[kind]
    assert isinstance(table, IdentifiedStars)
    v = _directions(table)
    order = np.argsort(_common()["frame"], kind="stable") if table.sort_by_frame else np.arange(N)
    ref = SkyCoord(ra=RA_DEG[order] * u.deg, dec=DEC_DEG[order] * u.deg)
    i, j = np.triu_indices(N, 1)
    angle = np.arctan2(np.linalg.norm(np.cross(v[i], v[j]), axis=1), np.sum(v[i] * v[j], 1))
    np.testing.assert_allclose(angle, ref[i].separation(ref[j]).rad, rtol=0, atol=1e-12)


def test_matches_sort_by_frame_and_the_others_keep_their_order():
    tables = _tables()
    frame = _common()["frame"]
    order = np.argsort(frame, kind="stable")
    np.testing.assert_array_equal(tables["matches"].frame, frame[order])
    np.testing.assert_array_equal(tables["matches"].hip, np.arange(100, 100 + N)[order])
    for kind in ("sky", "ground", "field"):
        np.testing.assert_array_equal(tables[kind].frame, frame)
        np.testing.assert_array_equal(tables[kind].hip, np.arange(100, 100 + N))


@pytest.mark.parametrize("kind", ["matches", "sky", "ground", "field"])
def test_one_validation_for_every_table(kind):
    table = _tables()[kind]
    name = next(f.name for f in table.per_star_fields() if f.metadata["kind"] == "unit")
    bad = U.copy()
    bad[3] *= 1.0 + 1e-5  # 10x the tolerance: not a unit vector
    with pytest.raises(CalibrationError, match="must be unit vectors"):
        table.__class__(**{**_fields(table), name: bad})
    x = table.x_px.copy()
    x[0] = np.nan
    with pytest.raises(CalibrationError, match="x_px must be finite"):
        table.__class__(**{**_fields(table), "x_px": x})
    with pytest.raises(CalibrationError, match="has 6 rows, frame has 7"):
        table.__class__(**{**_fields(table), "y_px": table.y_px[:6]})
    # Within tolerance: renormalised to 1 (to rounding), not stored off the sphere.
    near = U * (1.0 + 5e-7)
    fixed = table.__class__(**{**_fields(table), name: near})
    np.testing.assert_allclose(np.linalg.norm(_directions(fixed), axis=1), 1.0, atol=1e-15)


def _fields(table):
    import dataclasses

    return {f.name: getattr(table, f.name) for f in dataclasses.fields(table)}


def test_sigma_weights_a_fit_or_describes_the_data():
    tables = _tables()
    for kind in ("matches", "sky"):  # weights: finite and > 0
        for bad in (0.0, -0.1, math.nan):
            with pytest.raises(CalibrationError, match="sigma_px must be finite and > 0"):
                tables[kind].__class__(**{**_fields(tables[kind]), "sigma_px": bad})
    for kind in ("ground", "field"):  # noise-free (0) and unknown (NaN) are data
        for ok in (0.0, math.nan):
            t = tables[kind].__class__(**{**_fields(tables[kind]), "sigma_px": ok})
            assert t.sigma_px.shape == (N,)
        with pytest.raises(CalibrationError, match="sigma_px must be >= 0 or NaN"):
            tables[kind].__class__(**{**_fields(tables[kind]), "sigma_px": -0.1})
    # A field observation made without a sigma says it is unknown.
    f = _fields(tables["field"])
    del f["sigma_px"]
    assert np.all(np.isnan(FieldObservation(**f).sigma_px))


def test_ground_observations_are_a_matches_table():
    """The night-sky observations write the matches contract, which the on-orbit side reads."""
    obs = _tables()["ground"]
    table = obs.to_table()
    # The contract written out (scripts outside the project read these names).
    contract = ["frame", "hip", "x_px", "y_px", "sigma_px", "ux_icrs", "uy_icrs", "uz_icrs"]
    assert list(MATCH_COLUMNS) == contract
    back = Matches.from_table(table)
    order = np.argsort(obs.frame, kind="stable")
    np.testing.assert_array_equal(back.hip, obs.hip[order])
    np.testing.assert_allclose(back.u_icrs, U[order], rtol=0, atol=1e-15)
    np.testing.assert_allclose(back.sigma_px, obs.sigma_px[order], rtol=0, atol=0)
    assert table.colnames == list(MATCH_COLUMNS)  # the contract, no more
    again = SkyObservations.from_table(table, n_frames=10)
    assert np.all(np.isnan(again.mag)) and again.n_frames == 10


@pytest.mark.parametrize("kind", ["matches", "sky", "ground", "field"])
def test_table_round_trip_and_per_table_fields(kind, tmp_path):
    table = _tables()[kind]
    extra = {"ground": {"n_frames": 10}}.get(kind, {})
    if kind == "field":
        extra = {"start_time": table.start_time, "site": table.site}
    path = tmp_path / "t.ecsv"
    table.to_table().write(path, format="ascii.ecsv")
    from astropy.table import Table

    back = table.__class__.from_table(Table.read(path), **extra)
    for name, value in table.columns().items():
        if kind == "ground" and name == "mag":  # the matches contract has no magnitudes
            assert np.all(np.isnan(getattr(back, name)))
        elif value is None:
            assert getattr(back, name) is None
        else:
            np.testing.assert_array_equal(getattr(back, name), value)
    # Indexing keeps the per-table fields and takes the rows.
    part = table[table.frame == 0]
    assert len(part) == 3 and set(part.frame) == {0}
    for name in extra:
        assert getattr(part, name) == getattr(table, name)


def test_concatenate_needs_an_optional_column_everywhere_or_nowhere():
    m = _tables()["matches"]
    both = Matches.concatenate([m, m])
    assert len(both) == 2 * N and both.n_frames == 3
    with pytest.raises(CalibrationError, match="some matches have apparent"):
        Matches.concatenate([m, m.with_apparent(m.u_icrs)])
    s = _tables()["sky"]
    phased = SkyStars(**{**_fields(s), "phase_x_px": s.x_px, "phase_y_px": s.y_px})
    with pytest.raises(CalibrationError, match="some sky stars have phase_x_px"):
        SkyStars.concatenate([s, phased])
    assert SkyStars.concatenate([phased, phased]).phase_x_px.size == 2 * N


def test_from_arrays_defaults():
    m = Matches.from_arrays(frame=[1, 0], x_px=[1, 2], y_px=[3, 4], u_icrs=U[:2])
    np.testing.assert_array_equal(m.hip, [-1, -1])
    np.testing.assert_array_equal(m.sigma_px, [0.1, 0.1])
    obs = SkyObservations.from_arrays(
        frame=[0, 0], x_px=[1, 2], y_px=[3, 4], vectors_icrs=U[:2], mag=5.0, n_frames=3
    )
    assert np.all(np.isnan(obs.sigma_px)) and np.all(obs.mag == 5.0)
    bare = IdentifiedStars.from_arrays(frame=[0], x_px=[1], y_px=[2], sigma_px=0.2)
    assert list(bare.hip) == [-1] and list(bare.sigma_px) == [0.2]
