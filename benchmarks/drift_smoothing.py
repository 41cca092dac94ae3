"""Drifting INS biases: the factor-graph smoother against the forward EKF and the paper.

The simulator's ``drift`` preset (one hour of star passes on catalogue stars at 5 Hz, euler
INS model, random-walk droll dpitch dheading of 0.1 arcsec/sqrt(s), a 5 arcsec Schuler
oscillation of the level errors, theodolite errors, 3 arcsec noise), several seeds. Every
method fits the same model: the three INS walks and the theodolite terms tilt_bow c b g h
(tilt_stbd, which the euler model cannot tell from droll, held at its true value), except the
paper's pipeline, which takes the theodolite as calibrated (given its true terms) and finds
constant INS offsets.

Methods: ``fg_smoother`` (drift.solve_drift, 60-s knots, all knots jointly), ``fg_smoother_
schuler`` (+ the Schuler sin/cos pairs), ``fg_incremental`` (IncrementalFixedLagSmoother, whole
session kept) and ``fg_incremental_lag600`` (10-minute window), ``ekf`` (kalman_ref.ekf with the
same random walks as process noise and the true noise sigma), ``fg_constant`` (factors.solve,
constant biases), ``paper`` (kalman_ref.paper_pipeline).

Score: RMS over the sightings of (estimated - true) bias track, arcsec, per walk; ``_settled``
the same after the first 10 minutes (without the forward filter's start-up transient).

Run:   .venv/bin/python benchmarks/drift_smoothing.py [--seeds 5]   (about a minute)
Writes benchmarks/results/drift_smoothing.{csv,md,png}.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, THEODOLITE_PARAMS, Model
from inscal_fg.report import per_sighting_x
from inscal_fg.session import session_from_frame

from inscal_fg import drift, factors, kalman_ref, simulate

RESULTS = Path(__file__).resolve().parent / "results"
RW = {"droll": 0.1, "dpitch": 0.1, "dheading": 0.1}
MODEL = Model("euler", ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h"))
KNOT_S = 60.0
SETTLE_S = 600.0


def methods(truth: dict) -> dict:
    theo = {n: float(truth["params_constant"].get(n, 0.0)) for n in THEODOLITE_PARAMS}
    fixed = {"tilt_stbd": theo["tilt_stbd"]}
    sigma = float(truth["sigma_arcsec"])
    return {
        "fg_smoother": lambda s: drift.solve_drift(s, MODEL, RW, KNOT_S, fixed=fixed),
        "fg_smoother_schuler": lambda s: drift.solve_drift(
            s, MODEL, RW, KNOT_S, fixed=fixed, schuler=True
        ),
        "fg_incremental": lambda s: drift.solve_drift(
            s, MODEL, RW, KNOT_S, fixed=fixed, incremental=True, sigma_arcsec=sigma
        ),
        "fg_incremental_lag600": lambda s: drift.solve_drift(
            s, MODEL, RW, KNOT_S, fixed=fixed, incremental=True, sigma_arcsec=sigma, lag_s=600.0
        ),
        "ekf": lambda s: kalman_ref.ekf(
            s, MODEL, random_walk=RW, fixed_arcsec=fixed, sigma_arcsec=sigma
        ),
        "fg_constant": lambda s: factors.solve(s, MODEL, fixed=fixed),
        "paper": lambda s: kalman_ref.paper_pipeline(s, theodolite_arcsec=theo),
    }


def track_errors(est, session, truth) -> dict[str, float]:
    x = np.broadcast_to(np.atleast_2d(per_sighting_x(est, session.t_s)), (session.n, est.model.k))
    tv = simulate.truth_values(truth, session.t_s, list(RW))
    late = session.t_s >= session.t_s[0] + SETTLE_S
    out = {}
    for name in RW:
        d = x[:, est.model.index(name)] / ARCSEC - tv[name]
        out[name] = float(np.sqrt(np.mean(d**2)))
        out[name + "_settled"] = float(np.sqrt(np.mean(d[late] ** 2)))
    return out


def markdown(df: pd.DataFrame) -> str:
    """A GitHub Markdown table (no tabulate dependency)."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        cells = [f"{v:.3g}" if isinstance(v, float) else str(v) for v in row]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(session, truth, ests: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(RW), 1, figsize=(9, 8), sharex=True)
    t_min = (session.t_s - session.t_s[0]) / 60.0
    for ax, name in zip(axes, RW, strict=True):
        tk = np.asarray(truth["series"][name]["t_s"])
        ax.plot(
            (tk - session.t_s[0]) / 60, truth["series"][name]["value"], "k", lw=1, label="truth"
        )
        pts = ests["fg_smoother"].series[name]
        ts = (np.array([p["t_s"] for p in pts]) - session.t_s[0]) / 60.0
        v = np.array([p["value"] for p in pts])
        sg = np.array([p["sigma"] for p in pts])
        ax.fill_between(ts, v - 2 * sg, v + 2 * sg, color="C0", alpha=0.25, lw=0)
        ax.plot(ts, v, "C0", lw=1.5, label="factor-graph smoother (+-2 sigma)")
        for m, c in (("ekf", "C3"), ("paper", "C2")):
            e = ests[m]
            x = np.broadcast_to(
                np.atleast_2d(per_sighting_x(e, session.t_s)), (session.n, e.model.k)
            )
            ax.plot(t_min, x[:, e.model.index(name)] / ARCSEC, c, lw=0.8, label=m)
        lo, hi = np.percentile(truth["series"][name]["value"], [0, 100])
        ax.set_ylim(lo - 8, hi + 8)
        ax.set_ylabel(f"{name} (arcsec)")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (min)")
    fig.suptitle("Drifting INS offsets: smoother vs forward EKF vs paper (drift preset)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    rows = []
    for seed in range(args.seeds):
        table, truth = simulate.simulate(simulate.preset("drift"), seed=seed)
        session = session_from_frame(table)
        ests = {}
        for name, fn in methods(truth).items():
            t0 = time.perf_counter()
            est = fn(session)
            wall = time.perf_counter() - t0
            ests[name] = est
            rows.append(
                {"seed": seed, "method": name, "time_s": wall} | track_errors(est, session, truth)
            )
        if seed == 0:
            RESULTS.mkdir(exist_ok=True)
            figure(session, truth, ests, RESULTS / "drift_smoothing.png")
        print(f"seed {seed}: " + ", ".join(
            f"{r['method']} {np.mean([r[n] for n in RW]):.2f}" for r in rows if r["seed"] == seed
        ), flush=True)  # fmt: skip
    df = pd.DataFrame(rows)
    RESULTS.mkdir(exist_ok=True)
    df.to_csv(RESULTS / "drift_smoothing.csv", index=False)
    cols = list(RW) + [n + "_settled" for n in RW] + ["time_s"]
    summary = df.groupby("method", sort=False)[cols].mean().reset_index()
    summary.insert(1, "mean_rms_arcsec", summary[list(RW)].mean(axis=1))
    summary.insert(2, "mean_settled_arcsec", summary[[n + "_settled" for n in RW]].mean(axis=1))
    md = [
        "# Drifting INS biases: smoother vs forward EKF vs paper",
        "",
        f"Command: `.venv/bin/python benchmarks/drift_smoothing.py --seeds {args.seeds}`; the "
        f"simulator's `drift` preset, seeds 0-{args.seeds - 1}, mean over seeds.",
        "RMS error (arcsec) of the estimated bias track against the simulated truth, over all",
        f"sightings and (`_settled`) after the first {SETTLE_S / 60:g} minutes. The paper and",
        "`fg_constant` give constants, so their error is the drift itself. The batch smoothers",
        "estimate the noise level and use the Huber kernel; the incremental runs and the EKF are",
        "given the true noise (3 arcsec) and use least squares, hence the small differences",
        "between `fg_smoother` and `fg_incremental` (equal on equal settings, see",
        "tests/test_drift.py).",
        "",
        markdown(summary),
        "",
    ]
    (RESULTS / "drift_smoothing.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
