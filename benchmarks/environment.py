"""Benchmark of the space environment (issue 13): accuracy and speed of startrack.sky.

Accuracy (printed with max and RMS):

* apparent directions of 100 random stars (distance from parallax) against
  astropy's ``SkyCoord.transform_to(GCRS(obstime, obsgeoloc, obsgeovel))`` at 3
  epochs, geocentric and from a 7.5 km/s orbit;
* Moon and planet positions, distances and magnitudes against the JPL Horizons
  tables quoted in ``tests/sky/test_ephemeris.py`` (read from there, one copy).

Speed (medians and best of repeats, one thread; baselines timed in the same
run, interleaved):

* apparent directions of the 20,000 brightest Hipparcos stars at one time
  (target <= 5 ms), against astropy's transformation of the same stars and
  against one rotation ``u @ R.T`` of the same vectors (what the renderer pays
  anyway);
* Sun, Moon and 7 planets for 1000 frame times, vectorised (target <= 50 ms),
  against astropy's ``get_body`` on the same kernel;
* per-frame environment cost (one time: observer state, apparent place of a
  frame's stars, bodies, exclusion, stray light) against a default rendered
  frame (issue 13: render time with the environment within 1.2x of without);
* the renderer with the environment wired in (``Renderer.render(...,
  observer=...)``: planets, stray light, exclusion, colours), interleaved
  with the same frames without it: one time (cached), a sequence whose frame
  times were prepared in one vectorised call (``prepare_frames``), a new
  unprepared time every frame, the Moon in the field and the Earth's limb.

Usage: ``python benchmarks/environment.py [--quick] [--no-write]``.  Results go
to ``benchmarks/results/environment.md``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one worker = one core

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "environment.md"
TESTS = HERE.parent / "tests" / "sky" / "test_ephemeris.py"
ARCSEC = np.pi / 180 / 3600
MAS = ARCSEC / 1000


def _sep(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1))


def _stats(x):
    x = np.abs(np.asarray(x, float))
    return float(x.max()), float(np.sqrt(np.mean(x**2)))


def _time(fn, repeats):
    """(median wall ms, best wall ms, median CPU ms) of ``repeats`` calls.

    CPU time (``time.process_time``) is what the call costs when the process
    is not waiting for a core; on a machine shared by many jobs it is the
    figure that approximates an idle machine.
    """
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * min(wall), 1e3 * statistics.median(cpu)


def accuracy_astropy(rng_seed=13):
    import astropy.units as u
    from astropy.coordinates import GCRS, CartesianRepresentation, Distance, SkyCoord
    from astropy.time import Time

    from startrack.sky.apparent_place import apparent_place
    from startrack.sky.ephemeris import observer_state

    rng = np.random.default_rng(rng_seed)
    ra = rng.uniform(0, 2 * np.pi, 100)
    dec = np.arcsin(rng.uniform(-1, 1, 100))
    plx = 10 ** rng.uniform(0, np.log10(770), 100)
    vec = np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], -1)
    stars = SkyCoord(ra=ra * u.rad, dec=dec * u.rad, distance=Distance(parallax=plx * u.mas))
    rows = []
    for epoch in ("2026-03-21T00:00:00", "2027-09-01T12:00:00", "2030-06-01T00:00:00"):
        t = Time(epoch, scale="utc")
        for label, pos, vel in (
            ("geocentre", np.zeros(3), np.zeros(3)),
            ("7.5 km/s orbit", np.array([6778.0, 0, 0]), 7.5 * np.array([0, 0.6, 0.8])),
        ):
            ours = apparent_place(
                vec,
                observer=observer_state(t, gcrs_position_km=pos, gcrs_velocity_km_s=vel),
                parallax_mas=plx,
            )
            frame = GCRS(
                obstime=t,
                obsgeoloc=CartesianRepresentation(pos * u.km),
                obsgeovel=CartesianRepresentation(vel * u.km / u.s),
            )
            ref = stars.transform_to(frame).cartesian.xyz.value.T
            mx, rms = _stats(_sep(ours, ref) / MAS)
            shift = _sep(ours, vec).max() / ARCSEC
            rows.append((epoch[:10], label, mx, rms, shift))
    return rows


def accuracy_horizons():
    import erfa
    from astropy.coordinates import Angle
    from astropy.time import Time

    from startrack.sky.apparent_place import AU_KM
    from startrack.sky.bodies import body_magnitude, illuminated_fraction
    from startrack.sky.ephemeris import solar_system

    spec = importlib.util.spec_from_file_location("horizons_tables", TESTS)
    tab = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tab)
    rows = []
    # 1980 apparent places (of date).
    t = Time("1980-03-25 00:00", scale="utc")
    states = solar_system(t, bodies=tuple(tab.H1980))
    npb = erfa.pnm06a(t.tt.jd1, t.tt.jd2)
    seps = []
    for body, (ra, dec, _) in tab.H1980.items():
        ref = tab._unit_radec(Angle(ra).rad, Angle(dec).rad)
        seps.append(_sep(npb @ states[body].direction[0], ref) / ARCSEC)
    rows.append(("H1980 apparent, Sun/Moon/Mercury/Jupiter", "position arcsec", *_stats(seps)))
    for name, table, body, mag_col, d_col in (
        ("MOON2026 astrometric (8 rows)", tab.MOON2026, "moon", None, 0),
        ("MOON2024 astrometric (11 rows)", tab.MOON2024, "moon", 0, 2),
        ("MARS2006 astrometric (20 rows)", tab.MARS2006, "mars", 0, 2),
    ):
        times, ref, rest = tab._parse_fixed(table, ra_col=2)
        s = solar_system(times, bodies=(body,))[body]
        rows.append(
            (name, "position arcsec", *_stats(_sep(s.astrometric_direction, ref) / ARCSEC))
        )
        delta = np.array([r[d_col] for r in rest]) * AU_KM
        rows.append((name, "distance km", *_stats(s.distance_km - delta)))
        if mag_col is not None:
            year = times.jyear
            apmag = np.array([r[mag_col] for r in rest])
            rows.append((name, "magnitude mag", *_stats(body_magnitude(s, year=year) - apmag)))
    lines = [line.split() for line in tab.MERCURY2020.strip().splitlines()]
    vals = [[float(x) for x in r if x[0].isdigit() or x[0] in "+-."] for r in lines]
    times = Time([v[0] for v in vals], format="jd", scale="utc")
    merc = solar_system(times, bodies=("mercury",))["mercury"]
    rows.append(
        (
            "MERCURY2020 (13 dates, phase 12-170 deg)",
            "magnitude mag",
            *_stats(body_magnitude(merc, year=2020.0) - np.array([v[1] for v in vals])),
        )
    )
    illu = illuminated_fraction(merc.phase_angle_rad) * 100 - np.array([v[3] for v in vals])
    rows.append(("MERCURY2020 (13 dates, phase 12-170 deg)", "illuminated %", *_stats(illu)))
    return rows


def speed(repeats):
    import astropy.units as u
    from astropy.coordinates import GCRS, SkyCoord, get_body, solar_system_ephemeris
    from astropy.time import Time
    from scipy.spatial.transform import Rotation

    from startrack.attitude import random_attitudes
    from startrack.camera import Camera
    from startrack.catalog import Catalog
    from startrack.render import Renderer
    from startrack.sky.apparent_place import apparent_place
    from startrack.sky.bodies import body_magnitude
    from startrack.sky.ephemeris import de421_path, observer_state, solar_system
    from startrack.sky.exclusion import exclusion
    from startrack.sky.stray_light import stray_light_e_per_px_s

    cat = Catalog.load(epoch_jyear=2027.0)
    idx = np.argsort(cat.mag)[:20000]
    u_cat, plx = cat.vectors[idx], cat.parallax_mas[idx]
    t = Time("2027-03-21T00:00:00", scale="utc")
    pos, vel = np.array([6778.0, 0, 0]), np.array([0, 4.5, 6.0])
    state = observer_state(t, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
    apparent_place(u_cat, observer=state, parallax_mas=plx)  # compile once
    rot = Rotation.random(random_state=1).as_matrix()
    stars = SkyCoord(cat.ra_rad[idx] * u.rad, cat.dec_rad[idx] * u.rad)
    frame = GCRS(obstime=t, obsgeoloc=pos * u.km, obsgeovel=vel * u.km / u.s)
    res = {}
    res["apparent 20k"] = _time(
        lambda: apparent_place(u_cat, observer=state, parallax_mas=plx), repeats
    )
    res["observer_state (1 time)"] = _time(
        lambda: observer_state(t, gcrs_position_km=pos, gcrs_velocity_km_s=vel), repeats
    )
    res["rotation u @ R.T 20k"] = _time(lambda: u_cat @ rot.T, repeats)
    res["astropy GCRS 20k"] = _time(lambda: stars.transform_to(frame), max(3, repeats // 10))

    # Fresh Time objects each call: no conversion or segment evaluation is reused.
    names = ("sun", "moon", "mercury", "venus", "mars", "jupiter", "saturn", "uranus", "neptune")
    times = t + np.linspace(0.0, 365.0, 1000) * u.day
    fresh = iter(
        [Time(times.jd1, times.jd2 + 1e-9 * i, format="jd", scale="utc") for i in range(repeats)]
    )
    res["bodies x1000 times"] = _time(
        lambda: solar_system(next(fresh), gcrs_position_km=pos, gcrs_velocity_km_s=vel), repeats
    )
    with solar_system_ephemeris.set(str(de421_path())), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res["astropy get_body x1000 times"] = _time(
            lambda: [get_body(n, times) for n in names], max(2, repeats // 10)
        )

    # Per-frame environment cost against a default frame.
    camera = Camera.seed_default()
    renderer = Renderer(camera)
    att = random_attitudes(4, rng=7)
    renderer.render(att[0], rng=1)
    frame_stars = u_cat[:400]  # a default frame images ~370 stars to Hp 8
    frame_plx = plx[:400]
    bore = att[0].inv().apply([0.0, 0.0, 1.0])

    def environment_once(i):
        ti = t + i * u.s  # a new frame time: nothing cached
        st = observer_state(ti, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
        apparent_place(frame_stars, observer=st, parallax_mas=frame_plx)
        bodies = solar_system(ti, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
        exc = exclusion(
            bore,
            sun_direction=bodies["sun"].direction,
            moon_direction=bodies["moon"].direction,
            observer_gcrs_position_km=pos,
        )
        mags = np.array([body_magnitude(b)[0] for b in bodies.values()])
        dirs = np.array([b.direction[0] for b in bodies.values()])
        ang = np.arccos(np.clip(dirs @ bore, -1, 1))
        stray_light_e_per_px_s(ang, mags, pixel_pitch_mm=camera.pitch_mm).sum()
        return exc

    walls = {"default frame render": [], "environment per frame": []}
    cpus = {"default frame render": [], "environment per frame": []}
    for i in range(repeats):  # interleaved: load drift hits both alike
        for name, fn in (
            ("default frame render", lambda i=i: renderer.render(att[i % 4], rng=i)),
            ("environment per frame", lambda i=i: environment_once(i)),
        ):
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            walls[name].append(time.perf_counter() - t0)
            cpus[name].append(time.process_time() - c0)
    # A dataset: observer and bodies for all its frame times in one call, then
    # per frame only the stars' apparent place, exclusion and stray light.
    n_frames = 1000
    frame_times = Time(t.jd1, t.jd2 + np.arange(n_frames) * 0.1 / 86400, format="jd")

    def dataset_environment():
        states = observer_state(frame_times, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
        bodies = solar_system(frame_times, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
        mags = np.stack([body_magnitude(b) for b in bodies.values()], -1)  # (F, B)
        dirs = np.stack([b.direction for b in bodies.values()], 1)  # (F, B, 3)
        exc = exclusion(
            np.broadcast_to(bore, (n_frames, 3)),
            sun_direction=bodies["sun"].direction,
            moon_direction=bodies["moon"].direction,
            observer_gcrs_position_km=pos,
        )
        ang = np.arccos(np.clip(dirs @ bore, -1, 1))
        stray_light_e_per_px_s(ang, mags, pixel_pitch_mm=camera.pitch_mm).sum(-1)
        for i in range(n_frames):
            apparent_place(frame_stars, observer=states[i], parallax_mas=frame_plx)
        return exc

    wall_cpu = _time(dataset_environment, max(2, repeats // 10))
    res["environment per frame, dataset of 1000 frames"] = tuple(x / n_frames for x in wall_cpu)
    for name in walls:
        res[name] = (
            1e3 * statistics.median(walls[name]),
            1e3 * min(walls[name]),
            1e3 * statistics.median(cpus[name]),
        )
    return res


def wired_render(repeats):
    """Render times with the environment wired in, interleaved with the same frames off."""
    import astropy.units as u
    from astropy.time import Time

    from startrack.camera import Camera
    from startrack.catalog import vectors_to_radec
    from startrack.render import Photometry, RenderConfig, Renderer
    from startrack.render.environment import Environment
    from startrack.sky import Observer
    from startrack.sky.body_states import clear_cache, frame_bodies, prepare_frames

    camera = Camera.seed_default()
    t = Time("2027-03-21T00:00:00", scale="utc")
    pos, vel = np.array([6778.0, 0, 0]), np.array([0, 4.5, 6.0])
    att = (83.8, -5.4, 0.0)  # Orion: the Sun 84 deg away, the Moon 77 deg
    on = Renderer(camera)
    off = Renderer(
        camera,
        RenderConfig(
            photometry=Photometry(colour=False),
            environment=Environment(bodies=False, stray_light=False),
        ),
    )
    fixed = Observer(time=t, gcrs_position_km=pos, gcrs_velocity_km_s=vel)
    n = repeats
    times = t + np.arange(4 * n) * 0.1 * u.s
    seq = [
        Observer(time=times[i], gcrs_position_km=pos, gcrs_velocity_km_s=vel) for i in range(4 * n)
    ]
    for r in (on, off):  # compile and cache once
        r.render(att, rng=0)
        r.render(att, rng=0, observer=fixed)
    clear_cache()
    seq_all = Observer(time=times[: 2 * n], gcrs_position_km=pos, gcrs_velocity_km_s=vel)
    prep = _time(lambda: (clear_cache(), prepare_frames(seq_all)), 1)  # 2n frames, one call
    cases = {
        "render, no time": lambda i: off.render(att, rng=i),
        "render, time, environment off": lambda i: off.render(att, rng=i, observer=fixed),
        "render, environment on, one time (cached)": lambda i: on.render(
            att, rng=i, observer=fixed
        ),
        "render, environment on, sequence (times prepared)": lambda i: on.render(
            att, rng=i, observer=seq[i]
        ),
        "render, environment on, new time per frame (unprepared)": lambda i: on.render(
            att, rng=i, observer=seq[2 * n + i]
        ),
    }
    # The Moon 8 deg from the boresight (seen from a spacecraft 60 deg from the Moon's
    # direction, so the Earth is out of view), and the Earth's limb 4 deg from it.
    geo = frame_bodies(Observer(time=t)).direction("moon")
    perp = np.cross(geo, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    moon_obs = Observer(
        time=t,
        gcrs_position_km=6778.0 * (0.5 * geo + np.sqrt(0.75) * perp),
        gcrs_velocity_km_s=vel,
    )
    moon = frame_bodies(moon_obs).direction("moon")
    ra, dec = np.degrees(vectors_to_radec(moon))
    moon_att = (float(ra) + 8.0 / np.cos(np.radians(dec)), float(dec), 0.0)
    nadir = -pos / np.linalg.norm(pos)
    side = np.cross(nadir, [0.0, 0.0, 1.0])
    bore = np.cos(np.radians(74.2)) * nadir + np.sin(np.radians(74.2)) * side
    ra, dec = np.degrees(vectors_to_radec(bore))
    limb_att = (float(ra), float(dec), 0.0)
    for name, a, ob in (
        ("Moon in the field", moon_att, moon_obs),
        ("Earth limb in the field", limb_att, fixed),
    ):
        cases[f"{name}: environment off"] = lambda i, a=a, ob=ob: off.render(a, rng=i, observer=ob)
        cases[f"{name}: environment on"] = lambda i, a=a, ob=ob: on.render(a, rng=i, observer=ob)
        on.render(a, rng=0, observer=ob)
        off.render(a, rng=0, observer=ob)
    walls = {k: [] for k in cases}
    cpus = {k: [] for k in cases}
    for i in range(n):  # interleaved: load drift hits every case alike
        for name, fn in cases.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn(i)
            walls[name].append(time.perf_counter() - t0)
            cpus[name].append(time.process_time() - c0)
    res = {
        k: (
            1e3 * statistics.median(walls[k]),
            1e3 * min(walls[k]),
            1e3 * statistics.median(cpus[k]),
        )
        for k in cases
    }
    res["prepare_frames, per frame of the sequence"] = tuple(x / (2 * n) for x in prep)
    return res


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats (smoke run)")
    parser.add_argument("--no-write", action="store_true", help="do not write the results file")
    args = parser.parse_args(argv)
    repeats = 5 if args.quick else 40
    warnings.simplefilter("ignore")  # ERFA "dubious year" for 2030 and our own notice
    load0 = os.getloadavg()[0]
    acc = accuracy_astropy()
    hor = accuracy_horizons()
    spd = speed(repeats)
    wired = wired_render(max(8, repeats // 2))
    load1 = os.getloadavg()[0]

    out = ["# Space environment benchmark (`benchmarks/environment.py`)", ""]
    out.append(
        f"x86_64, {os.cpu_count()} CPUs, Python {platform.python_version()}, numpy "
        f"{np.__version__}; one thread (OMP/OpenBLAS/MKL/numba = 1); {repeats} repeats; "
        f"load average {load0:.1f} at the start, {load1:.1f} at the end (shared machine: "
        "compare medians within a row's baseline)."
    )
    out += ["", "## Apparent directions against astropy (100 random stars, mas)", ""]
    out += [
        "| epoch | observer | max mas | RMS mas | largest shift arcsec |",
        "|---|---|---:|---:|---:|",
    ]
    for e, lab, mx, rms, sh in acc:
        out.append(f"| {e} | {lab} | {mx:.4f} | {rms:.4f} | {sh:.2f} |")
    worst = max(r[2] for r in acc)
    out.append("")
    out.append(f"- worst case {worst:.4f} mas (target 1 mas): {'PASS' if worst < 1 else 'FAIL'}")
    out += [
        "",
        "## Solar-system bodies against JPL Horizons (tables in `tests/sky/test_ephemeris.py`)",
        "",
    ]
    out += ["| reference | quantity | max | RMS |", "|---|---|---:|---:|"]
    for name, q, mx, rms in hor:
        out.append(f"| {name} | {q} | {mx:.4g} | {rms:.4g} |")
    out += ["", "## Speed (ms: wall-clock median and best, CPU-time median)", ""]
    out += ["| case | median wall ms | best wall ms | median CPU ms |", "|---|---:|---:|---:|"]
    for name, (med, best, cpu) in spd.items():
        out.append(f"| {name} | {med:.2f} | {best:.2f} | {cpu:.2f} |")
    # Targets judged on the CPU-time median (what a call costs on a free core);
    # the wall-clock medians above carry this machine's load.
    app, ast = spd["apparent 20k"][2], spd["astropy GCRS 20k"][2]
    rot = spd["rotation u @ R.T 20k"][2]
    bod, gb = spd["bodies x1000 times"][2], spd["astropy get_body x1000 times"][2]
    ren, env = spd["default frame render"][2], spd["environment per frame"][2]
    env_ds = spd["environment per frame, dataset of 1000 frames"][2]
    app_wall, bod_wall = spd["apparent 20k"][0], spd["bodies x1000 times"][0]
    out += [
        "",
        f"- apparent directions, 20,000 stars, one time: **{app:.2f} ms** CPU median "
        f"({app_wall:.2f} ms wall median; target <= 5 ms: {'PASS' if app <= 5 else 'FAIL'}); "
        f"{ast / app:.0f}x faster than astropy's GCRS transformation of the same stars "
        f"({ast:.0f} ms), {app / rot:.0f}x one rotation of the vectors ({rot:.2f} ms)",
        f"- 9 bodies for 1000 frame times (vectorised, UTC -> TDB included): **{bod:.1f} ms** "
        f"CPU median ({bod_wall:.1f} ms wall median; target <= 50 ms: "
        f"{'PASS' if bod <= 50 else 'FAIL'}); astropy `get_body` for the same bodies and "
        f"times: {gb:.0f} ms ({gb / bod:.0f}x)",
        f"- per-frame environment (observer, 400 stars, 9 bodies, exclusion, stray light; a "
        f"new time each frame): {env:.2f} ms against {ren:.1f} ms for a default full-noise "
        f"frame (CPU medians): (render + environment) / render = **{(ren + env) / ren:.2f}x** "
        "(issue 13 target <= 1.2x once wired in; planet stamps and the Moon disk are not in "
        "this figure).  The renderer's CPU time counts both of its noise threads, so this "
        "ratio is optimistic against its wall time (18 ms on a quiet machine, "
        "`results/render.md`)",
        f"- the same per frame when a dataset computes observer and bodies for all its 1000 "
        f"frame times in one call: **{env_ds:.3f} ms** CPU per frame "
        f"({(ren + env_ds) / ren:.3f}x the render)",
    ]
    out += ["", "## Rendering with the environment wired in (ms)", ""]
    out += ["| case | median wall ms | best wall ms | median CPU ms |", "|---|---:|---:|---:|"]
    for name, (med, best, cpu) in wired.items():
        out.append(f"| {name} | {med:.2f} | {best:.2f} | {cpu:.2f} |")
    base_w, base_c = (
        wired["render, time, environment off"][0],
        wired["render, time, environment off"][2],
    )
    out.append("")
    for name in (
        "render, environment on, one time (cached)",
        "render, environment on, sequence (times prepared)",
        "render, environment on, new time per frame (unprepared)",
    ):
        w, c = wired[name][0], wired[name][2]
        prep = wired["prepare_frames, per frame of the sequence"][2] if "prepared)" in name else 0
        ratio_c = (c + prep) / base_c
        out.append(
            f"- {name}: **{w / base_w:.2f}x** wall, {ratio_c:.2f}x CPU "
            f"(the same frames with a time but no environment; target <= 1.2x: "
            f"{'PASS' if ratio_c <= 1.2 else 'FAIL'})"
        )
    for name in ("Moon in the field", "Earth limb in the field"):
        w_on, w_off = wired[f"{name}: environment on"][0], wired[f"{name}: environment off"][0]
        out.append(f"- {name}: {w_on / w_off:.2f}x wall (extended body drawn, PSF-convolved)")
    text = "\n".join(out) + "\n"
    print(text)
    if not args.no_write:
        RESULTS.write_text(text, encoding="utf-8")
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
