"""Scaling: wall time and peak memory of each method from 1e3 to 1e6 sightings.

The data: synthetic sessions (benchmarks/synthetic.py: passes of 200 sightings on random
directions, four headings, 8 deg roll, constant biases, 3 arcsec noise), ``level`` INS model
with its 9 usual parameters, generated once per size and saved to a temporary ``.npz`` so every
method reads the same bytes.

Every measurement runs in a fresh Python subprocess (``python -m benchmarks.scaling --measure
METHOD --data FILE``): it imports, loads the data, then times the one call (wall clock,
``time.perf_counter``) and reports the process's peak resident memory -- which, unlike
tracemalloc, includes GTSAM's C++ allocations. The peak is the kernel's ``VmHWM`` of the
process (``/proc/self/status``): the figure ``ru_maxrss`` reports, except that on Linux a
child's ru_maxrss starts at its parent's peak (kept across exec), which here would be the
parent's copy of the largest data set; ru_maxrss is recorded too (``ru_maxrss_mb``).
``peak_mb`` is the whole process (Python, numpy, GTSAM, the data); ``solve_mb`` is the peak
minus the process's peak before the call.

Methods: ``fg_chunked`` (factors.solve with its default chunk size, factors.auto_chunk_size),
``fg_per_sighting`` (one factor per sighting, up to 1e5), ``scipy_trf`` (least_squares,
trf, analytic Jacobian, scipy's default tolerances), ``kalman_paper`` (the paper's pipeline with
filterpy's KalmanFilter; INS parameters only, the theodolite given), ``ekf`` (error-state EKF,
given the noise sigma). All but the paper's pipeline fit the same 9 parameters with the same
exact model and Gaussian loss; ``excess_chi2`` is a method's chi^2 above the smallest any method
reached on that data (0 = the same minimum; 1 = one sigma of one parameter away from it).

    python -m benchmarks.scaling                      # the full study (~6 min on a quiet
                                                      # machine; over 10 under a load of ~4)
    python -m benchmarks.scaling --sizes 1000 10000   # quick look

The committed results ran ``--repeats 2 --max-n kalman_paper=100000 fg_per_sighting=10000``
(4.4 min under a load of ~3.5; the paper's filter alone is ~2 min at 1e6).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, DEFAULT_PARAMS, THEODOLITE_PARAMS, Model

from . import runner
from .synthetic import TRUTH_ARCSEC, synthetic_session

MODEL = Model("level", DEFAULT_PARAMS["level"])
SIGMA_ARCSEC = 3.0
PASS_LEN = 200
SIZES = (1_000, 10_000, 100_000, 1_000_000)
METHOD_NAMES = ("fg_chunked", "fg_per_sighting", "scipy_trf", "kalman_paper", "ekf")
DEFAULT_MAX_N = {"fg_per_sighting": 100_000}
"""Largest size each method is run at by default (``--max-n METHOD=N`` changes it): one factor
per sighting is the slow reference form (a Python callback per sighting calling frames'
vectorized physics on one sighting), minutes at 1e5."""
SLOW_S = 30.0
"""A measurement whose first run takes longer than this is not repeated."""

_FIELDS = ("t_s", "theo_az", "theo_el", "roll", "pitch", "heading", "ref_az", "ref_el")


# --------------------------------------------------------------------------------------------
# Child side: one measurement
# --------------------------------------------------------------------------------------------
def _maxrss_mb() -> float:
    """``ru_maxrss`` (MB). On Linux a child inherits its parent's peak at exec time, so this
    is at least the parent's peak; :func:`_peak_rss_mb` is the process's own."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _peak_rss_mb() -> float:
    """Peak resident memory of this process's own address space, ``VmHWM`` (MB) -- the kernel
    figure behind ru_maxrss, without the part inherited from the parent; includes every C++
    allocation (GTSAM). Falls back to ru_maxrss where /proc is missing."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return _maxrss_mb()


def _load(path: str):
    from inscal_fg.session import Session

    d = np.load(path)
    n = d["t_s"].size
    sig = float(d["sigma_rad"])
    s = Session(
        path=None,
        row=np.arange(n) + 2,
        **{f: d[f] for f in _FIELDS},
        sigma_az=np.full(n, sig),
        sigma_el=np.full(n, sig),
        pass_id=d["pass_id"],
    )
    return s, d["x_true"]


def _chi2(session, x: np.ndarray) -> float:

    s = session
    r, _ = s.residual_and_jacobian(x, MODEL, jacobian=False)
    w = np.stack([s.sigma_az * np.cos(s.theo_el), s.sigma_el], -1)
    return float(np.sum((r / w) ** 2))


def measure(method: str, data_path: str) -> dict:
    """Time one method on one data file in this process; peak memory from ru_maxrss."""
    from inscal_fg import factors, kalman_ref

    from .baselines import scipy_solve

    session, x_true = _load(data_path)
    theo = {n: TRUTH_ARCSEC[n] for n in THEODOLITE_PARAMS if n in MODEL.params}
    calls = {
        "fg_chunked": lambda: factors.solve(session, MODEL, robust="none"),
        "fg_per_sighting": lambda: factors.solve(session, MODEL, robust="none", per_sighting=True),
        "scipy_trf": lambda: scipy_solve(session, MODEL),
        "kalman_paper": lambda: kalman_ref.paper_pipeline(
            session, MODEL.ins_model, theodolite_arcsec=theo, implementation="filterpy"
        ),
        "ekf": lambda: kalman_ref.ekf(session, MODEL, sigma_arcsec=SIGMA_ARCSEC),
    }
    base = _peak_rss_mb()
    t0 = time.perf_counter()
    est = calls[method]()
    elapsed = time.perf_counter() - t0
    peak = _peak_rss_mb()
    ru_maxrss = _maxrss_mb()
    x = np.array([est.x[est.model.index(n)] if n in est.model.params else np.nan
                  for n in MODEL.params])  # fmt: skip
    err = np.abs(x - x_true) / ARCSEC
    chi2 = _chi2(session, x) if np.all(np.isfinite(x)) else float("nan")
    return {
        "method": method,
        "n": int(session.n),
        "time_s": elapsed,
        "peak_mb": peak,
        "before_mb": base,
        "solve_mb": peak - base,
        "ru_maxrss_mb": ru_maxrss,
        "chi2": chi2,
        "max_abs_err_arcsec": float(np.nanmax(err)),
        "x_arcsec": (x / ARCSEC).tolist(),
    }


# --------------------------------------------------------------------------------------------
# Parent side
# --------------------------------------------------------------------------------------------
def write_data(n: int, seed: int, folder: Path) -> Path:
    """Make the synthetic session of size ``n`` and save it as ``.npz``."""
    s, x_true = synthetic_session(
        n, seed, MODEL, sigma_arcsec=SIGMA_ARCSEC, pass_len=PASS_LEN, truth_arcsec=TRUTH_ARCSEC
    )
    path = folder / f"scaling_{n}.npz"
    np.savez(
        path,
        **{f: getattr(s, f) for f in _FIELDS},
        pass_id=s.pass_id,
        x_true=x_true,
        sigma_rad=SIGMA_ARCSEC * ARCSEC,
    )
    return path


def run_child(method: str, data: Path, timeout_s: float) -> dict:
    """One measurement in a fresh interpreter; its JSON line, or a failure record."""
    root = Path(__file__).resolve().parent.parent
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    cmd = [sys.executable, "-m", "benchmarks.scaling", "--measure", method, "--data", str(data)]
    try:
        p = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=root
        )
    except subprocess.TimeoutExpired:
        return {"method": method, "failure": f"timeout after {timeout_s:g} s"}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        tail = (p.stderr.strip().splitlines() or ["no output"])[-1]
        return {"method": method, "failure": f"exit {p.returncode}: {tail}"}
    return json.loads(lines[-1])


def summarize(rows: pd.DataFrame) -> pd.DataFrame:
    """Per (n, method): best and median time, peak memory, ratios to fg_chunked, excess chi2."""
    if "failure" not in rows:
        rows = rows.assign(failure="")
    ok = rows[rows["failure"].fillna("") == ""]
    g = ok.groupby(["n", "method"], sort=False)
    out = g.agg(
        runs=("time_s", "size"),
        time_s=("time_s", "min"),
        time_median_s=("time_s", "median"),
        peak_mb=("peak_mb", "max"),
        solve_mb=("solve_mb", "max"),
        chi2=("chi2", "min"),
        max_abs_err_arcsec=("max_abs_err_arcsec", "max"),
    ).reset_index()
    best_chi2 = out.groupby("n")["chi2"].transform("min")
    out["excess_chi2"] = out["chi2"] - best_chi2
    fg_time = out[out["method"] == "fg_chunked"].set_index("n")["time_s"]
    out["time/fg_chunked"] = out["time_s"] / out["n"].map(fg_time)
    out = out.drop(columns="chi2")
    failed = rows[rows["failure"].fillna("") != ""]
    for _, r in failed.drop_duplicates(["n", "method"]).iterrows():
        out = pd.concat(
            [out, pd.DataFrame([{"n": r["n"], "method": r["method"], "runs": 0}])],
            ignore_index=True,
        )
    order = {m: i for i, m in enumerate(METHOD_NAMES)}
    out["_o"] = out["method"].map(order)
    return out.sort_values(["n", "_o"]).drop(columns="_o").reset_index(drop=True)


def targets(summary: pd.DataFrame) -> list[runner.Target]:
    out = []
    s = summary.set_index(["n", "method"])
    for n in (100_000, 1_000_000):
        if (n, "fg_chunked") in s.index and (n, "scipy_trf") in s.index:
            ratio = s.loc[(n, "scipy_trf"), "time_s"] / s.loc[(n, "fg_chunked"), "time_s"]
            name = f"scipy time / factor-graph time at {n:.0e} sightings"
            out.append(runner.Target(name, ratio, ">=", 1.5))
    if (1_000_000, "fg_chunked") in s.index:
        r = s.loc[(1_000_000, "fg_chunked")]
        out.append(
            runner.Target("factor graph wall time at 1e6 sightings", r["time_s"], "<=", 3.0, "s")
        )
        name = "factor graph peak memory at 1e6 sightings"
        out.append(runner.Target(name, r["peak_mb"], "<=", 2048.0, "MB"))
    return out


def plot(summary: pd.DataFrame, name: str, out_dir) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for method, g in summary.dropna(subset=["time_s"]).groupby("method", sort=False):
        a1.plot(g["n"], g["time_s"], "o-", label=method)
        a2.plot(g["n"], g["peak_mb"], "o-", label=method)
    for a, lab in ((a1, "wall time (s)"), (a2, "peak resident memory (MB)")):
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("sightings")
        a.set_ylabel(lab)
        a.legend(fontsize=8)
    a1.axhline(3.0, color="k", linestyle=":", linewidth=1)
    a2.axhline(2048.0, color="k", linestyle=":", linewidth=1)
    fig.tight_layout()
    runner.save_figure(fig, name, out_dir)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    parser.add_argument("--methods", nargs="+", default=list(METHOD_NAMES), choices=METHOD_NAMES)
    parser.add_argument(
        "--max-n",
        nargs="*",
        default=[],
        metavar="METHOD=N",
        help="largest size per method (default: fg_per_sighting up to 1e5, the others all sizes)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help=f"runs per measurement, best kept (a first run over {SLOW_S:g} s is not repeated)",
    )
    parser.add_argument("--seed", type=int, default=20031104)
    parser.add_argument("--timeout-s", type=float, default=900.0)
    parser.add_argument("--out-dir", type=Path, default=runner.RESULTS_DIR)
    parser.add_argument("--name", default="scaling")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--measure", help=argparse.SUPPRESS)
    parser.add_argument("--data", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(args.measure, args.data)))
        return 0

    max_n = dict(DEFAULT_MAX_N)
    for item in args.max_n:
        k, _, v = item.partition("=")
        max_n[k] = int(float(v))
    plan = [(n, m) for n in args.sizes for m in args.methods if n <= max_n.get(m, 10**12)]
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    bar = runner._progress_bar(len(plan), "scaling", not args.no_progress)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data: dict[int, Path] = {}
        for n, method in plan:
            if n not in data:
                data[n] = write_data(n, args.seed, Path(tmp))
            for rep in range(args.repeats):
                rec = run_child(method, data[n], args.timeout_s)
                rec.update(n=n, method=method, repeat=rep)
                rec.setdefault("failure", "")
                rows.append(rec)
                if rec["failure"] or rec["time_s"] > SLOW_S:
                    break
            bar.update(1)
    bar.close()
    load1 = os.getloadavg()
    elapsed = time.perf_counter() - t0
    df = pd.DataFrame(rows).drop(columns=["x_arcsec"], errors="ignore")
    summary = summarize(df)
    tg = targets(summary)
    print(summary.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print()
    runner.print_targets(tg)
    skipped = [f"{m} above {max_n[m]:.0e} sightings" for m in args.methods if m in max_n]
    notes = [
        f"Model: level INS, {MODEL.k} parameters ({' '.join(MODEL.params)}); synthetic sessions "
        f"(passes of {PASS_LEN} sightings, 3 arcsec noise). Best of {args.repeats} runs (one "
        f"if the first took over {SLOW_S:g} s). Peak memory: VmHWM (the kernel's "
        "peak resident set, what ru_maxrss reports without the part a Linux child inherits from "
        "its parent) of a fresh subprocess per measurement; it includes GTSAM's C++ "
        "allocations, which tracemalloc would miss. `time/fg_chunked`: the method's time over "
        "the chunked factor graph's on the same data in the same run. `excess_chi2`: chi^2 "
        "above the best any method reached (the paper's pipeline has no theodolite terms and "
        "is left blank).",
        f"Not run: {', '.join(skipped) or 'nothing'} (one factor per sighting is the slow "
        "reference form: a Python callback per sighting).",
        f"Machine load average (1, 5, 15 min) at start {load0[0]:.2f} {load0[1]:.2f} "
        f"{load0[2]:.2f}, at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} (2 cores shared "
        "with other work: times are upper bounds).",
    ]
    paths = runner.write_results(
        args.name,
        df,
        summary,
        title="Scaling: time and peak memory against the number of sightings",
        out_dir=args.out_dir,
        targets=tg,
        notes=notes,
        elapsed_s=elapsed,
    )
    plot(summary, args.name, args.out_dir)
    print(f"\nwrote {paths['csv']}, {paths['md']} and {args.name}.png ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
