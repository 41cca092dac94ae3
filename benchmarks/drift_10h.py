"""A 10-hour session at 10 Hz (360,000 sightings) with random-walk INS errors, 1-minute knots.

Simulates the session (euler INS model, droll dpitch dheading random walks of 0.1 arcsec per
sqrt(s), theodolite errors, 3 arcsec noise, 120 passes of 5 minutes on four fixed directions
while the ship steps through four headings), then times the batch smoother (all 601 knots x 3
walks + 5 constants jointly, with the sigma of every knot from gtsam.Marginals) and the
incremental mode (IncrementalFixedLagSmoother, 10-minute window, and without a window), and
records the peak memory;
then the batch smoother again with 20-s knots (1801 knots), which the sigmas need at this data
rate (docs/drift.md, *Choosing knot_s*).

Memory: the peak resident set of the process (Linux ``VmHWM``, which sees GTSAM's C++
allocations, unlike tracemalloc), reset with ``/proc/self/clear_refs`` after the session was
built (and the simulator's freed memory returned to the OS with ``malloc_trim``), so it is
the peak during the solve; each solve runs in a fresh child process. The table
gives that peak and the peak minus the resident set before the solve (the solver's own memory).
Where the reset is refused, ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (the process's peak,
simulation included) is given instead.

Run:  .venv/bin/python benchmarks/drift_10h.py            (about 3 minutes on 2 cores)
      .venv/bin/python benchmarks/drift_10h.py --hours 1  (a quick look)
Writes benchmarks/results/drift_10h.{csv,md}.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import multiprocessing as mp
import platform
import resource
import time
from pathlib import Path

import numpy as np
import pandas as pd
from inscal_fg.frames import Model
from inscal_fg.session import session_from_frame

from inscal_fg import drift, simulate

RESULTS = Path(__file__).resolve().parent / "results"
RW = {"droll": 0.1, "dpitch": 0.1, "dheading": 0.1}
MODEL = Model("euler", ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h"))
KNOT_S = 60.0
FINE_KNOT_S = 20.0
"""A finer layout for comparison: three times the knots, honest sigmas at 10 Hz (docs/drift.md)."""
LAG_S = 600.0


def _session(hours: float, seed: int):
    n = int(round(hours * 3600 * 10))
    sc = simulate.preset(
        "drift",
        n=n,
        rate_hz=10.0,
        pass_duration_s=300.0,
        slew_s=0.0,
        sky="fixed",
        ref_az_deg=(0.0, 90.0, 180.0, 270.0),
        ref_el_deg=(40.0, 30.0, 50.0, 35.0),
        heading_profile="steps",
        heading_deg=(30.0, 120.0, 210.0, 300.0),
        schuler_amp_arcsec=0.0,
        drift_knot_s=1.0,
        params_arcsec={
            "droll": 40.0,
            "dpitch": -25.0,
            "dheading": 60.0,
            "tilt_bow": 20.0,
            "c": 8.0,
            "b": -5.0,
            "g": 30.0,
            "h": -12.0,
        },
    )
    table, truth = simulate.simulate(sc, seed=seed)
    return session_from_frame(table), truth


def _status_mb(field: str) -> float:
    """``VmRSS`` (resident now) or ``VmHWM`` (peak resident) of this process, MB (Linux)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _reset_peak() -> bool:
    """Reset the peak-RSS counter (``VmHWM``) so it measures the solve alone (Linux >= 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _child(mode: str, knot_s: float, hours: float, seed: int, out) -> None:
    session, truth = _session(hours, seed)
    gc.collect()
    try:  # hand the simulator's freed memory back to the OS, so the solve's RSS is its own
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    reset = _reset_peak()
    base = _status_mb("VmRSS")
    t0 = time.perf_counter()
    if mode == "batch":
        est = drift.solve_drift(session, MODEL, RW, knot_s, sigma_arcsec=3.0, robust="none")
    else:
        est = drift.solve_drift(
            session, MODEL, RW, knot_s, sigma_arcsec=3.0, robust="none", incremental=True,
            lag_s=LAG_S if mode == "incremental" else None,
        )  # fmt: skip
    wall = time.perf_counter() - t0
    peak = (
        _status_mb("VmHWM") if reset else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    )
    errs, z, sig = [], [], []
    for name in RW:
        pts = est.series[name]
        tk = np.array([p["t_s"] for p in pts])
        v = np.array([p["value"] for p in pts])
        s = np.array([p["sigma"] for p in pts])
        tv = simulate.truth_values(truth, tk, [name])[name]
        errs.append(float(np.sqrt(np.mean((v - tv) ** 2))))
        z.append(float(np.sqrt(np.mean(((v - tv) / s) ** 2))))
        sig.append(float(np.median(s)))
    out.put(
        {
            "mode": mode,
            "knot_s": knot_s,
            "hours": hours,
            "sightings": session.n,
            "knots": est.info["n_knots"],
            "unknowns": est.info["n_knots"] * len(RW) + MODEL.k - len(RW),
            "solve_s": round(wall, 2),
            "peak_rss_mb": round(peak, 1),
            "solver_rss_mb": round(peak - base, 1),
            "track_rms_err_arcsec": round(float(np.mean(errs)), 3),
            "median_knot_sigma_arcsec": round(float(np.mean(sig)), 3),
            "knot_error_over_sigma_rms": round(float(np.mean(z)), 3),
            "warnings": len(est.info.get("warnings", [])),
        }
    )


def markdown(df: pd.DataFrame) -> str:
    """A GitHub Markdown table (no tabulate dependency)."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        lines.append(
            "| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row) + " |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    rows = []
    runs = [
        ("batch", KNOT_S),
        ("incremental", KNOT_S),
        ("incremental_no_window", KNOT_S),
        ("batch", FINE_KNOT_S),
    ]
    for mode, knot_s in runs:
        q = ctx.Queue()
        p = ctx.Process(target=_child, args=(mode, knot_s, args.hours, args.seed, q))
        p.start()
        rows.append(q.get())
        p.join()
        print(rows[-1], flush=True)
    df = pd.DataFrame(rows)
    RESULTS.mkdir(exist_ok=True)
    df.to_csv(RESULTS / "drift_10h.csv", index=False)
    cpu = platform.processor() or platform.machine()
    md = [
        f"# Drift smoothing at scale: {args.hours:g} h at 10 Hz, {KNOT_S:g}-s knots "
        f"(and {FINE_KNOT_S:g}-s)",
        "",
        f"Command: `.venv/bin/python benchmarks/drift_10h.py --hours {args.hours:g} "
        f"--seed {args.seed}` ({cpu}, {mp.cpu_count()} cores, one process per solve).",
        "Random walks droll dpitch dheading (0.1 arcsec/sqrt(s)) + 5 constant theodolite terms;",
        "batch = all knots jointly with the sigma of every knot (gtsam.Marginals); incremental =",
        f"IncrementalFixedLagSmoother, {LAG_S:g}-s window, one update per chunk of <= 1000;",
        "incremental_no_window = the same keeping every knot (final estimate = batch).",
        "`peak_rss_mb` = peak resident memory during the solve; `solver_rss_mb` = that minus the",
        "resident memory before it; `track_rms_err_arcsec` = RMS knot error against the",
        "simulated truth, `median_knot_sigma_arcsec` the stated sigma, and",
        "`knot_error_over_sigma_rms` the RMS of error / sigma (1 for honest sigmas), each the mean",
        "of the three walks; `warnings` = the solve's coarse-knot warnings (docs/drift.md).",
        "",
        markdown(df),
        "",
    ]
    (RESULTS / "drift_10h.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
