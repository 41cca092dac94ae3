"""One instrument or two: the cost per sighting of a joint run against a single-session run.

Issue 22's benchmark. Two star sessions of 1,000,000 sightings each, made by the same generator
(:func:`inscal_fg.simulate.simulate_ship`: the ``cruise`` ship with catalogue stars at 10 Hz,
5-minute passes, 15 kn, turning; a ``level`` INS; the ``ref_az_deg``/``ref_el_deg`` columns
dropped, so both runs compute the star places as a user's star session does):

* ``single``: one theodolite ``T1`` sighting 1,000,000 times, without an ``instrument`` column
  (the single-session stack);
* ``two_instruments``: theodolites ``T1`` and ``T2`` sighting every star of 500,000 epochs
  (2 x 500,000 rows, an ``instrument`` column: the joint stack).

Each is run end to end as a user runs it, ``python -m inscal_fg.compare CSV --methods
factor_graph --ins-model level --quiet --json OUT``, in a fresh interpreter, alternating,
``--repeats`` times; the median run (wall time, seen from outside, interpreter start included)
is kept with its peak memory (the child's ``VmHWM``). Beside them, ``import``: a fresh
interpreter's ``import inscal_fg.compare`` (the command line's entry), timed inside it, the
median of ``--repeats`` runs. That interpreter imports nothing else first (:data:`IMPORT_CODE`,
``python -c``): measured inside this module's ``--measure`` mode, the figure left out what this
module and ``runner`` had imported already (numpy, pandas and pyarrow), which the entry pays
when a user runs it.

Targets (issue 22): the two-instrument run's time per sighting at most 1.3x the single run's
(same machine, same minutes), its peak under 2 GB, and the import of the entry at most 0.4 s.

Run:  python -m benchmarks.joint_scaling --data-dir D     (about 5 minutes on 2 cores, plus
      making the sessions once: about 2 minutes; D keeps them for the next run)
      python -m benchmarks.joint_scaling --n 100000       (a quick look)
      python -m benchmarks.joint_scaling --steps import --repeats 7 --name joint_scaling_import
                                                          (the import figure alone: seconds)
Writes benchmarks/results/joint_scaling.{csv,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from . import runner
from .star_sessions import _peak_mb  # this process's VmHWM (MB)

ROOT = Path(__file__).resolve().parent.parent
N_SIGHTINGS = 1_000_000
REPEATS = 3
RATIO_TARGET = 1.3
PEAK_TARGET_MB = 2048.0
IMPORT_TARGET_S = 0.4
SHIP = dict(
    sky="stars", rate_hz=10.0, pass_duration_s=300.0, slew_s=10.0, speed_kn=15.0,
    heading_profile="turn", turn_rate_deg_s=0.005,
)  # fmt: skip
"""The ship and sky of both sessions (as benchmarks/star_sessions.py's cruise star session)."""


def make_sessions(n: int, seed: int, folder: Path) -> dict[str, Path]:
    """The single-instrument and the two-instrument session of ``n`` sightings each."""
    from inscal_fg import simulate

    paths = {
        "single": folder / f"joint_scaling_single_{n}_seed{seed}.csv",
        "two_instruments": folder / f"joint_scaling_two_{n}_seed{seed}.csv",
    }
    for kind, path in paths.items():
        if path.exists():  # (a --data-dir keeps them for the next run)
            continue
        if kind == "single":
            inst = {"T1": simulate.SHIP_INSTRUMENTS["T1"]}
            (table, truth), *_ = simulate.simulate_ship("two-instruments", seed, inst, n=n, **SHIP)
            table = table.drop(columns=["instrument"])
        else:
            (table, truth), *_ = simulate.simulate_ship("two-instruments", seed, n=n // 2, **SHIP)
        table = table.drop(columns=["ref_az_deg", "ref_el_deg"])
        simulate.write_session(table, truth, str(path), force=True)
    return paths


# --------------------------------------------------------------------------------------------
# Child side
# --------------------------------------------------------------------------------------------
def measure(step: str, path: str | None) -> dict:
    """One measurement in this (fresh) process."""
    out: dict = {"step": step}
    t0 = time.perf_counter()
    from inscal_fg import compare

    out["import_s"] = time.perf_counter() - t0
    if step == "import":
        out["wall_s"] = out["import_s"]
    else:
        from inscal_fg.allocator import tune_for_command

        tune_for_command()  # as the command line does
        assert path is not None
        json_out = tempfile.mktemp(suffix=".json", dir=os.path.dirname(path))
        argv = [path, "--methods", "factor_graph", "--ins-model", "level", "--quiet"]
        argv += ["--json", json_out]
        t1 = time.perf_counter()
        out["exit_code"] = compare.main(argv)
        out["run_s"] = time.perf_counter() - t1
        if os.path.exists(json_out):
            numbers = json.loads(Path(json_out).read_text())
            sessions = numbers.get("sessions") or [numbers["session"]]
            out["rows"] = int(sum(int(s.get("rows", s.get("n_sightings", 0))) for s in sessions))
            os.unlink(json_out)
    out["peak_mb"] = _peak_mb()
    return out


IMPORT_CODE = (
    "import time\n"
    "t0, c0 = time.perf_counter(), time.process_time()\n"
    "import inscal_fg.compare\n"
    "dt, cpu = time.perf_counter() - t0, time.process_time() - c0\n"
    "import json, sys\n"
    "names = ('numpy', 'pandas', 'pyarrow', 'gtsam', 'matplotlib')\n"
    "heavy = [m for m in names if m in sys.modules]\n"
    "hwm = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM:')]\n"
    "peak = float(hwm[0].split()[1]) / 1024.0 if hwm else float('nan')\n"
    "print(json.dumps({'step': 'import', 'import_s': dt, 'wall_s': dt, 'cpu_s': cpu,\n"
    "                  'peak_mb': peak, 'loaded': ' '.join(heavy)}))\n"
)
"""The ``import`` step's child: a bare interpreter timing ``import inscal_fg.compare`` before it
imports anything else, and naming the heavy libraries that import loaded."""


def run_child(step: str, path: Path | None, timeout_s: float = 1800.0) -> dict:
    """One measurement in a fresh interpreter; ``total_s``: its wall time seen from here."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    if step == "import":
        return runner.measure_in_child([sys.executable, "-c", IMPORT_CODE], step, env, ROOT,
                                       timeout_s)  # fmt: skip
    cmd = [sys.executable, "-m", "benchmarks.joint_scaling", "--measure", step]
    if path is not None:
        cmd += ["--data", str(path)]
    return runner.measure_in_child(cmd, step, env, ROOT, timeout_s)


# --------------------------------------------------------------------------------------------
# Parent side
# --------------------------------------------------------------------------------------------
def summarize(rows: pd.DataFrame) -> pd.DataFrame:
    """The median run of each step (by whole-command time) and its figures."""
    out = []
    for step, g in rows.groupby("step", sort=False):
        ok = g[g["failure"].isna()] if "failure" in g else g
        if ok.empty:
            out.append({"step": step, "runs": len(g), "failure": g["failure"].iloc[-1]})
            continue
        key = "wall_s" if step == "import" else "total_s"
        med = ok.sort_values(key).iloc[(len(ok) - 1) // 2]
        row = {"step": step, "runs": len(g), "rows": med.get("rows", np.nan)}
        row["total_s"] = float(med[key])
        row["all_s"] = " ".join(f"{v:.2f}" for v in ok[key])
        row["us_per_sighting"] = row["total_s"] / row["rows"] * 1e6 if row["rows"] else np.nan
        row["import_s"] = float(med["import_s"])
        row["peak_mb"] = float(med["peak_mb"])
        if isinstance(med.get("loaded"), str):  # the import step: its CPU, what it loaded
            row["cpu_s"] = float(med["cpu_s"])
            row["loaded"] = med["loaded"] or "-"
        out.append(row)
    return pd.DataFrame(out)


def targets(summary: pd.DataFrame) -> list[runner.Target]:
    by = summary.set_index("step")

    def get(step: str, col: str) -> float:
        try:
            return float(by.loc[step, col])
        except (KeyError, TypeError, ValueError):
            return float("nan")

    ratio = get("two_instruments", "us_per_sighting") / get("single", "us_per_sighting")
    return [
        runner.Target(
            "two instruments / one, time per sighting (end to end)", ratio, "<=", RATIO_TARGET, "x"
        ),  # fmt: skip
        runner.Target(
            "two instruments, peak memory",
            get("two_instruments", "peak_mb"),
            "<=",
            PEAK_TARGET_MB,
            "MB",
        ),  # fmt: skip
        runner.Target(
            "import of inscal_fg.compare (fresh interpreter)",
            get("import", "total_s"),
            "<=",
            IMPORT_TARGET_S,
            "s",
        ),  # fmt: skip
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.joint_scaling", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--n", type=int, default=N_SIGHTINGS, help="sightings per session")
    ap.add_argument("--repeats", type=int, default=REPEATS)
    ap.add_argument("--seed", type=int, default=22)
    ap.add_argument("--data-dir", help="keep the sessions here (made once)")
    ap.add_argument("--name", default="joint_scaling")
    ap.add_argument("--steps", default="single,two_instruments,import",
                    help="the steps to run, comma separated (default: all three)")  # fmt: skip
    ap.add_argument("--measure", help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(args.measure, args.data)))
        return 0
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.data_dir) if args.data_dir else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        steps = [st.strip() for st in args.steps.split(",") if st.strip()]
        kinds = [k for k in ("single", "two_instruments") if k in steps]
        t0 = time.perf_counter()
        paths = make_sessions(args.n, args.seed, folder) if kinds else {}
        print(f"sessions ready in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        results = []
        for r in range(args.repeats):  # alternating: both kinds see the same load
            for kind in kinds:
                row = run_child(kind, paths[kind])
                row["repeat"] = r
                results.append(row)
                print(f"{kind} #{r}: {row.get('total_s', float('nan')):.2f} s "
                      f"{row.get('failure', '')}", file=sys.stderr)  # fmt: skip
            if "import" in steps:
                results.append({**run_child("import", None), "repeat": r})
    rows = pd.DataFrame(results)
    if "failure" not in rows:
        rows["failure"] = np.nan
    summary = summarize(rows)
    tg = [t for t in targets(summary) if np.isfinite(t.value)]  # the steps that ran
    print(runner.markdown_table(summary))
    runner.print_targets(tg)
    notes = [
        "Each step is a fresh interpreter running `python -m inscal_fg.compare CSV --methods "
        "factor_graph --ins-model level --quiet --json OUT` (import: `import "
        "inscal_fg.compare` alone); total_s is the median whole-command time seen from "
        "outside (all_s: every run), us_per_sighting = total_s / rows, import_s the entry's "
        "import inside that run (single, two_instruments: timed after this module's own "
        "imports, numpy and pandas among them, so not the entry's whole import; the import "
        "step's is, in a bare interpreter, and `loaded` names the heavy libraries it loaded), "
        "peak_mb the child's VmHWM.",
        f"Sessions: {args.n} sightings each, seed {args.seed}, simulate_ship's cruise ship with "
        "catalogue stars (star places computed by the reader in both runs).",
        f"Machine load at the end: {os.getloadavg()[0]:.2f} (1-min average).",
    ]
    runner.write_results(args.name, rows, summary, title="Joint runs: cost per sighting",
                         targets=tg, notes=notes,
                         elapsed_s=time.perf_counter() - started)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
