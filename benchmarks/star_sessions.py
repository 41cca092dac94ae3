"""Star sessions at solver speed: reading, star places and the factor graph on 1e4-1e6 sightings.

Issue 13's benchmark. For each size, a simulated star session from a moving ship (the
``cruise`` preset with catalogue stars: 10 Hz, 5-minute passes, 15 kn, rolling and pitching;
UTC, position and weather in every row, the reference computed from the star) is written as
CSV the way the simulator writes it, and then, each in a fresh interpreter (peak memory is the
kernel's ``VmHWM`` of that process, which sees C and C++ allocations):

* ``read``: :func:`inscal_fg.session.read_session` of the CSV (parsing, validation, star
  places);
* ``star_places``: :func:`inscal_fg.astrometry.star_azel` on every row (the vectorized places);
* ``atco13_vectorized``: ERFA's ``atco13`` called once on the arrays (ERFA's own loop: the full
  astrometry context per row), on at most ``10 --per-row-max`` evenly spaced rows, scaled;
* ``atco13_per_row``: ``atco13`` called from Python once per row, as the reader did before issue
  13 -- on an evenly spaced subsample of at most ``--per-row-max`` rows (1e6 calls take minutes),
  its per-row time scaled to all rows (the table says which);
* ``fg_solve``: :func:`inscal_fg.factors.solve` (no robust kernel) on the session read, beside
  ``fg_pass``: one
  residual + Jacobian pass of frames over the same rows in the same chunks as the factor graph
  evaluates them (the issue's "no more than 3x one pass" target); each the best of
  ``FG_REPEATS`` runs in its process;
* ``compare_fg``: the whole command ``python -m inscal_fg.compare CSV --methods factor_graph
  --quiet --json OUT`` as a user runs it, timed from outside (interpreter start, imports,
  reading, star places, solve, checks, JSON);
* ``compare_drift_10h``: the 10-hour session at 10 Hz with real stars (360,000 sightings;
  droll, dpitch, dheading drifting as random walks of 0.1 arcsec/sqrt(s), 1-minute knots)
  through ``compare --methods factor_graph --random-walk ... --knot-s 60``, end to end;
* ``compare_fg_default_malloc``, ``compare_drift_10h_default_malloc``: the same commands with
  glibc's default allocator settings (``INSCAL_FG_MALLOC=default``; the command line itself
  sets larger mmap and trim thresholds, :mod:`inscal_fg.allocator`). Each command and its
  default-malloc twin run ``--compare-repeats`` times, alternating, and the median run (by wall
  time) is kept, with its user and system CPU time and minor page faults (``getrusage``).

Accuracy is recorded beside the speed: the largest angle on the sky between the vectorized
places and ``atco13`` over every row, or ``10 --per-row-max`` evenly spaced ones
(``max_diff_mas``).

Run:  python -m benchmarks.star_sessions                   (about 8 minutes on 2 cores)
      python -m benchmarks.star_sessions --sizes 10000 --drift-hours 0.5   (a quick look)
Writes benchmarks/results/star_sessions.{csv,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from . import runner

ROOT = Path(__file__).resolve().parent.parent
SIZES = (10_000, 100_000, 1_000_000)
PER_ROW_MAX = 20_000
DRIFT_HOURS = 10.0
DRIFT_Q = 0.1  # arcsec / sqrt(s)
KNOT_S = 60.0
DRIFT_PARAMS = "droll,dpitch,dheading,tilt_bow,c,b,g,h"  # as benchmarks/drift_10h.py
MAS = np.pi / (180.0 * 3600.0 * 1000.0)
FG_REPEATS = 3
"""fg_pass and fg_solve are each the best of this many runs in their process."""
COMPARE_REPEATS = 3
"""Each whole command and its default-malloc twin run this many times, alternating (median)."""
DEFAULT_MALLOC = "_default_malloc"
STEPS = ("read", "star_places", "atco13_vectorized", "atco13_per_row", "fg_pass", "fg_solve",
         "compare_fg", "compare_fg" + DEFAULT_MALLOC, "compare_drift_10h",
         "compare_drift_10h" + DEFAULT_MALLOC)  # fmt: skip


# --------------------------------------------------------------------------------------------
# Sessions
# --------------------------------------------------------------------------------------------
def make_session(n: int, seed: int, folder: Path) -> Path:
    """A cruise star session of n sightings from a ship at 15 kn, written as CSV."""
    from inscal_fg import simulate

    sc = simulate.preset(
        "cruise", n=n, sky="stars", rate_hz=10.0, pass_duration_s=300.0, slew_s=10.0,
        speed_kn=15.0, heading_profile="turn", turn_rate_deg_s=0.005,
    )  # fmt: skip
    path = folder / f"stars_{n}_seed{seed}.csv"
    if not path.exists():  # (a --data-dir keeps them for the next run)
        table, truth = simulate.simulate(sc, seed=seed)
        simulate.write_session(table, truth, str(path), force=True)
    return path


def make_drift_session(hours: float, seed: int, folder: Path) -> Path:
    """The 10-h, 10-Hz drifting session with catalogue stars from a moving ship."""
    from inscal_fg import simulate

    n = int(round(hours * 3600 * 10))
    sc = simulate.preset(
        "drift", n=n, sky="stars", rate_hz=10.0, pass_duration_s=300.0, slew_s=0.0,
        speed_kn=15.0, heading_profile="steps", heading_deg=(30.0, 120.0, 210.0, 300.0),
        schuler_amp_arcsec=0.0, drift_knot_s=1.0,
        drift_arcsec_per_sqrt_s={"droll": DRIFT_Q, "dpitch": DRIFT_Q, "dheading": DRIFT_Q},
    )  # fmt: skip
    path = folder / f"stars_drift_{hours:g}h_seed{seed}.csv"
    if not path.exists():
        table, truth = simulate.simulate(sc, seed=seed)
        simulate.write_session(table, truth, str(path), force=True)
    return path


# --------------------------------------------------------------------------------------------
# Child side: one measurement in this process
# --------------------------------------------------------------------------------------------
def _peak_mb() -> float:
    """This process's peak resident memory, VmHWM (MB)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    return float("nan")


def _star_columns(path: str) -> dict[str, np.ndarray]:
    """What star_azel needs, straight from the CSV (the catalogue place of each row's star)."""
    from inscal_fg.catalog import resolve_star

    df = pd.read_csv(path)
    names, inverse = np.unique(df["star"].astype(str).to_numpy(), return_inverse=True)
    stars = [resolve_star(s) for s in names]
    out = {k: np.array([getattr(s, k) for s in stars])[inverse]
           for k in ("ra_deg", "dec_deg", "pmra_masyr", "pmdec_masyr", "parallax_mas")}  # fmt: skip
    out["utc"] = pd.to_datetime(df["utc"], format="ISO8601").to_numpy("datetime64[ns]")
    for c in ("lat_deg", "lon_deg", "height_m", "pressure_hpa", "temp_c", "rel_humidity",
              "wavelength_um"):  # fmt: skip
        out[c] = df[c].to_numpy(float)
    return out


def _atco13_args(c: dict[str, np.ndarray]) -> list[np.ndarray]:
    """atco13's arguments for the rows, prepared exactly as star_azel prepares them."""
    from inscal_fg import astrometry as a

    dec = np.radians(c["dec_deg"])
    utc1, utc2 = a.utc_to_jd(c["utc"])
    dut1, xp, yp, _ = a.earth_orientation(c["utc"])
    return [
        np.radians(c["ra_deg"]), dec, c["pmra_masyr"] * a.MAS / np.cos(dec),
        c["pmdec_masyr"] * a.MAS, c["parallax_mas"] / 1000.0, np.zeros(dec.size), utc1, utc2,
        dut1, np.radians(c["lon_deg"]), np.radians(c["lat_deg"]), c["height_m"],
        xp * a.ARCSEC, yp * a.ARCSEC, c["pressure_hpa"], c["temp_c"], c["rel_humidity"],
        c["wavelength_um"],
    ]  # fmt: skip


def _subsample(n: int, most: int) -> np.ndarray:
    """At most ``most`` evenly spaced row indices of n (all of them if n <= most)."""
    return np.unique(np.linspace(0, n - 1, min(n, most)).astype(int))


def measure(step: str, path: str, per_row_max: int) -> dict:
    """Time one step on one session file in this process."""
    import erfa
    from inscal_fg.frames import DEFAULT_PARAMS, Model
    from inscal_fg.session import read_session

    from inscal_fg import astrometry, factors

    out: dict = {"step": step}
    from inscal_fg.allocator import tune_for_command

    # every step runs with the allocator settings of the command line, as the tool reads and
    # solves (a *_default_malloc twin sets INSCAL_FG_MALLOC=default: glibc's and pyarrow's own)
    out["malloc"] = "tuned" if tune_for_command()["tuned"] else "default"
    if step == "read":
        inner = astrometry.star_azel
        spent = []

        def timed(*a, **kw):  # the star places inside the reading, timed apart
            t = time.perf_counter()
            try:
                return inner(*a, **kw)
            finally:
                spent.append(time.perf_counter() - t)

        astrometry.star_azel = timed
        t0 = time.perf_counter()
        s = read_session(path)
        out.update(wall_s=time.perf_counter() - t0, rows=s.n, rows_timed=s.n)
        out["places_in_read_s"] = float(sum(spent))
    elif step in ("star_places", "atco13_vectorized", "atco13_per_row"):
        c = _star_columns(path)
        n = c["utc"].size
        if step == "star_places":
            t0 = time.perf_counter()
            az, el, _ = astrometry.star_azel(
                c["ra_deg"], c["dec_deg"], c["pmra_masyr"], c["pmdec_masyr"], c["parallax_mas"],
                c["utc"], c["lat_deg"], c["lon_deg"], c["height_m"],
                pressure_hpa=c["pressure_hpa"], temp_c=c["temp_c"],
                rel_humidity=c["rel_humidity"], wavelength_um=c["wavelength_um"],
            )  # fmt: skip
            out.update(wall_s=time.perf_counter() - t0, rows=n, rows_timed=n)
            # accuracy against ERFA's atco13 on every row (up to per_row_max * 10, evenly spaced)
            idx = _subsample(n, 10 * per_row_max)
            args = [a[idx] for a in _atco13_args(c)]
            aob, zob, *_ = erfa.atco13(*args)
            daz = np.angle(np.exp(1j * (az[idx] - aob)))
            zd = np.pi / 2 - el[idx]
            out["max_diff_mas"] = float(np.max(np.hypot(daz * np.sin(zob), zd - zob)) / MAS)
            out["diff_rows"] = int(idx.size)
        elif step == "atco13_vectorized":
            idx = _subsample(n, 10 * per_row_max)
            args = [a[idx] for a in _atco13_args(c)]
            t0 = time.perf_counter()
            erfa.atco13(*args)
            dt = time.perf_counter() - t0
            out.update(wall_s=dt * n / idx.size, rows=n, rows_timed=int(idx.size))
        else:
            args = _atco13_args(c)
            idx = _subsample(n, per_row_max)
            rows = [[float(a[i]) for a in args] for i in idx]
            t0 = time.perf_counter()
            for r in rows:
                erfa.atco13(*r)
            dt = time.perf_counter() - t0
            out.update(wall_s=dt * n / idx.size, rows=n, rows_timed=int(idx.size))
    elif step in ("fg_solve", "fg_pass"):
        s = read_session(path)
        model = Model("euler", DEFAULT_PARAMS["euler"])
        # best of FG_REPEATS runs each (the machine is shared: one slow run says nothing)
        chunk = factors.auto_chunk_size(s.n)
        x = np.zeros(len(model.params))

        def one_pass() -> float:
            t0 = time.perf_counter()
            for a in range(0, s.n, chunk):
                s.residual_and_jacobian(x, model, rows=slice(a, min(a + chunk, s.n)))
            return time.perf_counter() - t0

        if step == "fg_solve":
            factors.solve(s.subset(np.arange(min(s.n, 2000))), model, robust="none")  # warm-up
            # the solve's own frames evaluations, timed where the factors call them: what the
            # solve spends in the model (with and without the Jacobian) and what it spends
            # around it (a perf_counter pair per chunk call: ~1 ms in a 1e6 solve)
            in_frames = {True: 0.0, False: 0.0}
            evaluate = factors.SightingData.residual_and_jacobian

            def timed(self, x, model, fixed_rad, jacobian, rows=slice(None)):
                t0 = time.perf_counter()
                try:
                    return evaluate(self, x, model, fixed_rad, jacobian, rows)
                finally:
                    in_frames[bool(jacobian)] += time.perf_counter() - t0

            times, passes, split = [], [one_pass()], []
            factors.SightingData.residual_and_jacobian = timed
            try:
                for _ in range(FG_REPEATS):  # interleaved with passes: both see the same load
                    in_frames.update({True: 0.0, False: 0.0})
                    t0 = time.perf_counter()
                    est = factors.solve(s, model, robust="none")  # the constant solve
                    times.append(time.perf_counter() - t0)
                    split.append((in_frames[True], in_frames[False]))
                    passes.append(one_pass())
            finally:
                factors.SightingData.residual_and_jacobian = evaluate
            best = int(np.argmin(times))
            out.update(wall_s=times[best], rows=s.n, rows_timed=s.n)
            out["pass_same_process_s"] = min(passes)
            out["frames_jacobian_s"], out["frames_residual_s"] = split[best]
            out["chunk_size"] = int(est.info.get("chunk_size", 0))
        else:
            times = [one_pass() for _ in range(FG_REPEATS)]
            out.update(wall_s=min(times), rows=s.n, rows_timed=s.n)
            out["chunk_size"] = chunk
    elif step.removesuffix(DEFAULT_MALLOC) in ("compare_fg", "compare_drift_10h"):
        import resource

        from inscal_fg import compare

        json_out = tempfile.mktemp(suffix=".json", dir=os.path.dirname(path))
        argv = [path, "--methods", "factor_graph", "--quiet", "--json", json_out]
        if step.startswith("compare_drift_10h"):
            for p in ("droll", "dpitch", "dheading"):
                argv += ["--random-walk", f"{p}={DRIFT_Q:g}"]
            argv += ["--knot-s", f"{KNOT_S:g}", "--params", DRIFT_PARAMS]
        t0 = time.perf_counter()
        code = compare.main(argv)
        out.update(wall_s=time.perf_counter() - t0, exit_code=code)
        if os.path.exists(json_out):
            numbers = json.loads(Path(json_out).read_text())
            out["rows"] = out["rows_timed"] = int(numbers["session"]["rows"])
            os.unlink(json_out)
        usage = resource.getrusage(resource.RUSAGE_SELF)
        out.update(user_s=usage.ru_utime, sys_s=usage.ru_stime, minflt=usage.ru_minflt)
    else:
        raise SystemExit(f"unknown step {step}")
    out["peak_mb"] = _peak_mb()
    return out


# --------------------------------------------------------------------------------------------
# Parent side
# --------------------------------------------------------------------------------------------
def first_touch_ms_per_mb(mb: int = 200) -> float:
    """What fresh memory costs here: ms per MB for a new process to touch ``mb`` MB for the
    first time (``np.ones``). On a virtual machine whose host backs guest memory lazily this
    varies with the host's load (measured 2-15 ms/MB on the project's VM; 0.2-0.3 ms/MB right
    after another process freed as much), which the load average does not show: a run's peak
    memory is then run time."""
    code = f"import numpy, time; t = time.perf_counter(); numpy.ones({mb} * 131072); "
    code += "print(time.perf_counter() - t)"
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=120, check=True)  # fmt: skip
        return float(p.stdout.strip()) * 1000.0 / mb
    except (subprocess.SubprocessError, ValueError, OSError):
        return float("nan")


def run_child(step: str, path: Path, per_row_max: int, timeout_s: float = 900.0) -> dict:
    """One measurement in a fresh interpreter; ``total_s`` is its wall time seen from here
    (interpreter start and imports included)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    env.pop("INSCAL_FG_MALLOC", None)
    if step.endswith(DEFAULT_MALLOC):
        env["INSCAL_FG_MALLOC"] = "default"
    cmd = [sys.executable, "-m", "benchmarks.star_sessions", "--measure", step,
           "--data", str(path), "--per-row-max", str(per_row_max)]  # fmt: skip
    return runner.measure_in_child(cmd, step, env, ROOT, timeout_s)


def _median_run(runs: list[dict]) -> dict:
    """The run of median wall time (the lower middle one of an even count); ``runs`` = how many
    were made and ``total_s_all`` their whole-command times, for the record."""
    ok = [r for r in runs if "failure" not in r]
    if not ok:
        return runs[-1]
    ok.sort(key=lambda r: r.get("total_s", r.get("wall_s", 0.0)))
    row = dict(ok[(len(ok) - 1) // 2])
    row["runs"] = len(runs)
    row["total_s_all"] = " ".join(f"{r['total_s']:.2f}" for r in runs if "total_s" in r)
    return row


def summarize(rows: pd.DataFrame) -> pd.DataFrame:
    """The table: per size and step, wall time, per-row time, peak memory and notes."""
    out = rows.copy()
    if "places_in_read_s" in out:  # the reading without its star places, as its own line
        extra = out[out["step"] == "read"].copy()
        extra["step"] = "read_without_places"
        extra["wall_s"] = extra["wall_s"] - extra["places_in_read_s"].fillna(0.0)
        parts = []
        for i, r in out.iterrows():
            parts.append(out.loc[[i]])
            if r["step"] == "read":
                parts.append(extra.loc[[i]])
        out = pd.concat(parts, ignore_index=True)
    out["us_per_row"] = out["wall_s"] / out["rows"] * 1e6
    notes = []
    for r in out.itertuples():
        note = ""
        if r.step.startswith("atco13") and r.rows_timed < r.rows:
            note = f"timed on {int(r.rows_timed):,} of {int(r.rows):,} rows, scaled"
        if r.step == "star_places" and r.diff_rows < r.rows:
            note = f"max_diff_mas over {int(r.diff_rows):,} evenly spaced rows"
        if r.step == "read_without_places":
            note = "read minus the star places inside it (parse + validation)"
        if r.step.startswith("compare"):
            note = f"whole command, {r.total_s:.1f} s with interpreter start"
            user, system = getattr(r, "user_s", np.nan), getattr(r, "sys_s", np.nan)
            if pd.notna(user):
                note += (
                    f"; user {user:.1f} s, sys {system:.2f} s, "
                    f"{getattr(r, 'minflt', np.nan):,.0f} minor faults"
                )
            n_runs = getattr(r, "runs", np.nan)
            if pd.notna(n_runs) and float(n_runs) > 1:
                note += f"; median of {float(n_runs):.0f} alternating runs ({r.total_s_all} s)"
        p_same = getattr(r, "pass_same_process_s", float("nan"))
        if r.step == "fg_solve" and isinstance(p_same, float) and p_same == p_same:
            note = (
                f"{r.wall_s / p_same:.2f}x the best pass run between the solves in the same "
                f"process ({p_same:.3g} s)"
            )
            fj, fr = (
                getattr(r, "frames_jacobian_s", np.nan),
                getattr(r, "frames_residual_s", np.nan),
            )
            if pd.notna(fj) and pd.notna(fr):
                note += (
                    f"; inside it frames {fj / p_same:.2f} passes with the Jacobian and "
                    f"{fr / p_same:.2f} without, the rest {(r.wall_s - fj - fr) / p_same:.2f}"
                )
        if getattr(r, "failure", "") and isinstance(r.failure, str):
            note = r.failure
        notes.append(note)
    out["note"] = notes
    cols = ["session", "rows", "step", "wall_s", "us_per_row", "peak_mb", "max_diff_mas", "note"]
    return out[[c for c in cols if c in out.columns]]


def _value(rows: pd.DataFrame, session: str, step: str, col: str) -> float:
    sel = rows[(rows["session"] == session) & (rows["step"] == step)]
    return float(sel[col].iloc[0]) if len(sel) and col in sel else float("nan")


def targets(rows: pd.DataFrame) -> list[runner.Target]:
    """Issue 13's targets, measured on the largest session run."""
    sizes = sorted(int(r) for r in rows.loc[rows["session"] != "drift", "rows"].dropna())
    if not sizes:
        return []
    big = [s for s in rows["session"].unique() if s != "drift"]
    big = max(big, key=lambda s: _value(rows, s, "read", "rows"))
    n = _value(rows, big, "read", "rows")
    tag = f"{n:.0e}".replace("e+0", "e")
    places_us = _value(rows, big, "star_places", "wall_s") / n * 1e6
    per_row = _value(rows, big, "atco13_per_row", "wall_s")
    places = _value(rows, big, "star_places", "wall_s")
    out = [
        runner.Target(f"star places per row at {tag} sightings", places_us, "<=", 5.0, "us"),
        runner.Target(f"per-row atco13 / star places at {tag}", per_row / places, ">=", 15.0),
        runner.Target(
            f"star places vs atco13, worst over the {tag} session's rows",
            _value(rows, big, "star_places", "max_diff_mas"),
            "<=",
            0.1,
            "mas",
        ),  # fmt: skip
        runner.Target(
            f"reading the {tag}-row CSV (parse + validation, star places apart)",
            _value(rows, big, "read", "wall_s") - _value(rows, big, "read", "places_in_read_s"),
            "<=",
            3.0,
            "s",
        ),  # fmt: skip
        runner.Target(
            f"compare --methods factor_graph at {tag}, whole command",
            _value(rows, big, "compare_fg", "total_s"),
            "<=",
            15.0,
            "s",
        ),  # fmt: skip
        runner.Target(
            f"compare --methods factor_graph at {tag}, peak memory",
            _value(rows, big, "compare_fg", "peak_mb"),
            "<=",
            2048.0,
            "MB",
        ),  # fmt: skip
        runner.Target(
            f"factor-graph solve / one chunked residual+Jacobian pass at {tag}",
            _value(rows, big, "fg_solve", "wall_s") / _value(rows, big, "fg_pass", "wall_s"),
            "<=",
            3.0,
        ),  # fmt: skip
        runner.Target(
            f"factor-graph solve / the best pass between the solves in its process at {tag}",
            _value(rows, big, "fg_solve", "wall_s")
            / _value(rows, big, "fg_solve", "pass_same_process_s"),
            "<=",
            3.0,
        ),  # fmt: skip
    ]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.star_sessions", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    p.add_argument("--drift-hours", type=float, default=DRIFT_HOURS,
                   help="length of the drifting 10-Hz session (0: skip it)")  # fmt: skip
    p.add_argument("--per-row-max", type=int, default=PER_ROW_MAX,
                   help="rows of the per-row atco13 loop (a subsample, scaled)")  # fmt: skip
    p.add_argument("--seed", type=int, default=13)
    p.add_argument("--compare-repeats", type=int, default=COMPARE_REPEATS,
                   help="runs of each command and its default-malloc twin (median)")  # fmt: skip
    p.add_argument("--data-dir", help="keep the session files here (default: a temp folder)")
    p.add_argument("--out", type=Path, default=runner.RESULTS_DIR)
    p.add_argument("--steps", nargs="+", help="run only these steps (with --merge: into the "
                   "existing results, replacing those steps' rows)")  # fmt: skip
    p.add_argument("--merge", action="store_true", help="merge into the existing results CSV")
    p.add_argument("--measure", help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(args.measure, args.data, args.per_row_max)))
        return 0

    t_start = time.perf_counter()
    load0 = os.getloadavg()
    touch0 = first_touch_ms_per_mb()
    steps = [t for t in STEPS if not t.startswith("compare_drift_10h")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.data_dir or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        jobs = []
        for n in args.sizes:
            t0 = time.perf_counter()
            jobs.append((f"{n:.0e}".replace("e+0", "e"), make_session(n, args.seed, folder),
                         steps))  # fmt: skip
            print(f"simulated {n:,} sightings in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        if args.drift_hours > 0:
            t0 = time.perf_counter()
            path = make_drift_session(args.drift_hours, args.seed, folder)
            print(f"simulated the {args.drift_hours:g}-h session in "
                  f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)  # fmt: skip
            jobs.append(("drift", path, ["read", "compare_drift_10h",
                                         "compare_drift_10h" + DEFAULT_MALLOC]))  # fmt: skip
        if args.steps:
            jobs = [(a, b, [t for t in todo if t in args.steps]) for a, b, todo in jobs]
        for session, path, todo in jobs:
            for step in todo:
                if step.endswith(DEFAULT_MALLOC) and step.removesuffix(DEFAULT_MALLOC) in todo:
                    continue  # run with its twin, alternating
                group = [step] + [t for t in todo if t == step + DEFAULT_MALLOC]
                repeats = args.compare_repeats if step.startswith("compare") else 1
                runs: dict[str, list[dict]] = {t: [] for t in group}
                for _ in range(repeats):
                    for t in group:
                        row = run_child(t, path, args.per_row_max)
                        runs[t].append(row)
                        print(f"{session} {t}: {row.get('wall_s', float('nan')):.3f} s, "
                              f"{row.get('peak_mb', float('nan')):.0f} MB "
                              f"{row.get('failure', '')}", file=sys.stderr)  # fmt: skip
                for t in group:
                    row = _median_run(runs[t])
                    row["session"] = session
                    rows.append(row)
    frame = pd.DataFrame(rows)
    old_csv = Path(args.out) / "star_sessions.csv"
    if args.merge and old_csv.exists():  # keep the other steps' rows of the earlier run
        old = pd.read_csv(old_csv)
        done = set(zip(frame["session"], frame["step"], strict=True))
        keep = [(a, b) not in done for a, b in zip(old["session"], old["step"], strict=True)]
        frame = pd.concat([old[keep], frame], ignore_index=True)
        order = {k: i for i, k in enumerate(STEPS)}
        sess = {k: i for i, k in enumerate(dict.fromkeys(old["session"]))}
        frame = frame.sort_values(
            ["session", "step"], key=lambda c: c.map(sess if c.name == "session" else order)
        ).reset_index(drop=True)
    for c in (
        "failure",
        "max_diff_mas",
        "total_s",
        "exit_code",
        "chunk_size",
        "places_in_read_s",
        "diff_rows",
        "user_s",
        "sys_s",
        "minflt",
        "runs",
        "total_s_all",
        "frames_jacobian_s",
        "frames_residual_s",
    ):
        if c not in frame:
            frame[c] = np.nan
    summary = summarize(frame)
    tg = targets(frame)
    load1 = os.getloadavg()
    touch1 = first_touch_ms_per_mb()
    ratios = []
    for sess in dict.fromkeys(frame["session"]):
        places = _value(frame, sess, "star_places", "wall_s")
        if np.isfinite(places):
            per_row = _value(frame, sess, "atco13_per_row", "wall_s") / places
            vec = _value(frame, sess, "atco13_vectorized", "wall_s") / places
            ratios.append(
                f"{sess}: per-row atco13 / star places {per_row:.3g}, vectorized atco13 / "
                f"star places {vec:.3g}"
            )
    for sess in dict.fromkeys(frame["session"]):
        for step in ("compare_fg", "compare_drift_10h"):
            tuned = _value(frame, sess, step, "total_s")
            plain = _value(frame, sess, step + DEFAULT_MALLOC, "total_s")
            if np.isfinite(tuned) and np.isfinite(plain):
                ratios.append(
                    f"{sess} {step}: glibc's default malloc / the command's settings, wall "
                    f"{plain / tuned:.3g} ({plain:.1f} / {tuned:.1f} s), system time "
                    f"{_value(frame, sess, step + DEFAULT_MALLOC, 'sys_s'):.2f} / "
                    f"{_value(frame, sess, step, 'sys_s'):.2f} s, peak "
                    f"{_value(frame, sess, step + DEFAULT_MALLOC, 'peak_mb'):.0f} / "
                    f"{_value(frame, sess, step, 'peak_mb'):.0f} MB"
                )
    merged = []
    if args.merge and args.steps:
        merged = [
            f"Merged run: the rows of {', '.join(args.steps)} were measured by the command "
            "above; every other row comes from the previous run in the results CSV, on the "
            "same session files (same seed).",
            "",
        ]
    notes = merged + [
        "Ratios (from the rows below): " + "; ".join(ratios) + ".",
        "",
        "Sessions: simulated cruise star sessions (catalogue stars, 10 Hz, 5-min passes, ship at "
        "15 kn turning slowly, weather and position in every row), written by the simulator "
        "(full float precision: ~200 bytes a row). `drift`: "
        f"{args.drift_hours:g} h at 10 Hz with catalogue stars, droll dpitch dheading random "
        f"walks of {DRIFT_Q:g} arcsec/sqrt(s), `--knot-s {KNOT_S:g}`.",
        "",
        "Steps, each in a fresh interpreter with the command line's allocator settings "
        "(inscal_fg.allocator): `read` = read_session (parse, validate, star "
        "places); `read_without_places` = that run less the time in its star places; "
        "`star_places` = astrometry.star_azel on every row; `atco13_vectorized` = ERFA "
        "atco13 once on the arrays; `atco13_per_row` = atco13 called once per row from Python "
        f"(at most {args.per_row_max:,} evenly spaced rows timed, scaled to all rows); "
        "`fg_pass` = one residual + Jacobian pass of frames in the factor graph's chunks; "
        "`fg_solve` = factors.solve (euler model, its default parameters, no robust kernel: "
        "the constant solve of the issue's 3x target; after a warm-up solve on 2000 rows, so "
        "that GTSAM's first-call costs are not counted; fg_pass and fg_solve each the best of "
        f"{FG_REPEATS} runs in their process); `compare_fg`, "
        "`compare_drift_10h` = the whole command, `wall_s` inside `compare.main`, the note "
        "with interpreter start and imports, user and system CPU time and minor page faults, "
        "the median of the alternating runs; `..._default_malloc` = the same with "
        "INSCAL_FG_MALLOC=default (glibc's own mmap and trim thresholds). "
        "`peak_mb` = VmHWM of that process. "
        "`max_diff_mas` = worst angle on the sky between star_places and atco13 over all rows.",
        "",
        f"Machine load average (1, 5, 15 min) at start {' '.join(f'{x:.2f}' for x in load0)}, "
        f"at end {' '.join(f'{x:.2f}' for x in load1)} (2 cores shared with other work: times "
        "are upper bounds). First touch of fresh memory (200 MB in a new process) at start "
        f"{touch0:.2g} ms/MB, at end {touch1:.2g} ms/MB (0.2-0.3 where the kernel hands out "
        "pages just freed by another process, 2-15 on this VM where the host must back them "
        "afresh, depending on the host's load, which the load average does not show; at 10^6 "
        "sightings a run touches ~1 GB).",
    ]
    paths = runner.write_results(
        "star_sessions", frame, summary, title="Star sessions: reading, star places, factor graph",
        out_dir=args.out, targets=tg, notes=notes, elapsed_s=time.perf_counter() - t_start,
    )  # fmt: skip
    print(runner.markdown_table(summary))
    print()
    runner.print_targets(tg)
    print(f"\nwrote {paths['csv']} and {paths['md']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
