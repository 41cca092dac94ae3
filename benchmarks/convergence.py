"""Convergence: the error of each method against the number of sightings it has seen.

Per trial, one simulated session; each method's estimate after the first ``n`` sightings (time
order) for ``n`` on a log-spaced grid: the factor graph solved on each prefix, the EKF and the
paper's pipeline from their own histories (their estimate after sighting ``n``). The error of an
estimate is the largest absolute error over the compared parameters (arcsec); a parameter the
method reports as undetermined counts as not converged (error recorded as 1e9 arcsec). In the
joint fit only the parameters the whole session determines (Cramér-Rao, benchmarks/metrics.py)
are compared: droll and tilt_stbd enter the euler model only as one combination. Over the
trials: the median and the 5-95% band of that error at each ``n``, and the number of sightings
after which the median stays below a target (1 and 5 arcsec by default) -- also for the 90th
percentile.

    python -m benchmarks.convergence --trials 100
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC

from . import metrics, runner
from .common import METHODS, make_case, simulate_session
from .monte_carlo import INS3, JOINT, FitCase

CASES: dict[str, tuple[FitCase, ...]] = {
    "paper": (FitCase("ins", INS3, True, ("fg", "kalman_paper", "ekf")),),
    "cruise": (
        FitCase("ins", INS3, True, ("fg", "kalman_paper", "ekf")),
        FitCase("joint", JOINT, False, ("fg", "ekf")),
    ),
}
"""Fits compared on each scenario (see benchmarks/monte_carlo.py for the fit cases)."""

GRID_POINTS = 24
NOT_CONVERGED_ARCSEC = 1e9
"""Error recorded for an estimate with an undetermined parameter."""


def sighting_grid(n_total: int, points: int = GRID_POINTS, n_min: int = 10) -> np.ndarray:
    """Log-spaced sighting counts from ``n_min`` to ``n_total`` (both included)."""
    return np.unique(np.round(np.geomspace(n_min, n_total, points)).astype(int))


def _history_at(est, grid: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(x (m, k), determined (m, k)) of a filter's history at the counts of ``grid`` (the
    estimate after the last history entry with n <= grid value)."""
    h = est.history
    n_h = np.asarray(h["n"])
    x_h = np.asarray(h["x"], dtype=float).reshape(n_h.size, -1)
    idx = np.searchsorted(n_h, grid, side="right") - 1
    x = np.where(idx[:, None] >= 0, x_h[np.clip(idx, 0, None)], np.nan)
    det = np.isfinite(x)
    sig = h.get("sigma")
    if sig is not None:
        s = np.asarray(sig, dtype=float).reshape(n_h.size, -1)[np.clip(idx, 0, None)]
        det &= np.isfinite(s)
    return x, det


def conv_trial(scenario: str, seed: int, trial: int) -> list[dict]:
    """One session, every fit and method: one row per (case, method, n) with the max abs error
    (arcsec) and the per-parameter errors."""
    session, truth = simulate_session(scenario, seed)
    order = np.argsort(session.t_s, kind="stable")
    session = session.subset(order)
    grid = sighting_grid(session.n)
    rows: list[dict] = []
    for fc in CASES[scenario]:
        case = make_case(session, truth, fc.model, fc.theodolite_known)
        x_ref = case.x_mean
        F = metrics.fisher_information(
            session,
            fc.model,
            case.x_true,
            np.full((session.n, 2), float(truth["sigma_arcsec"]) * ARCSEC),
            fixed=case.fixed_rad or None,
        )
        _, ident = metrics.crlb(F)
        for method in fc.methods:
            t0 = time.perf_counter()
            if method.startswith("fg"):
                xs, dets = [], []
                for n in grid:
                    try:
                        est = METHODS[method](session.subset(np.arange(n)), case)
                        det = (
                            np.ones(fc.model.k, bool) if est.determined is None else est.determined
                        )
                        xs.append(est.x)
                        dets.append(det)
                    except Exception:  # too few sightings for a solve: not converged
                        xs.append(np.full(fc.model.k, np.nan))
                        dets.append(np.zeros(fc.model.k, bool))
                x, det = np.array(xs), np.array(dets)
            else:
                est = METHODS[method](session, case)
                x, det = _history_at(est, grid, fc.model.k)
            elapsed = time.perf_counter() - t0
            err = np.abs(x - x_ref) / ARCSEC
            err = np.where(det & np.isfinite(err), err, NOT_CONVERGED_ARCSEC)
            worst = err[:, ident].max(axis=1)
            for m, n in enumerate(grid):
                row = {
                    "scenario": scenario,
                    "case": fc.label,
                    "method": method,
                    "trial": trial,
                    "seed": seed,
                    "n": int(n),
                    "max_abs_err_arcsec": float(worst[m]),
                    "time_s": elapsed,
                }
                row.update(
                    {
                        f"err_{p}": float(err[m, j])
                        for j, p in enumerate(fc.model.params)
                        if ident[j]
                    }
                )
                rows.append(row)
    return rows


def _first_below(n: np.ndarray, e: np.ndarray, target: float) -> float:
    """Smallest n from which e stays <= target (NaN if it never does)."""
    ok = e <= target
    if not ok[-1]:
        return np.nan
    bad = np.flatnonzero(~ok)
    return float(n[0] if bad.size == 0 else n[bad[-1] + 1])


def summarize(
    rows: pd.DataFrame, targets_arcsec: Sequence[float] = (1.0, 5.0)
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(curves: median and 5/95% of the max abs error per (scenario, case, method, n);
    table: sightings needed for the median and the 90th percentile to stay below each
    target)."""
    # the same grid for every trial needs the same session size; align on the grid index
    rows = rows.copy()
    rows["k"] = rows.groupby(["scenario", "case", "method", "trial"]).cumcount()
    curves = (
        rows.groupby(["scenario", "case", "method", "k"], sort=False)
        .agg(
            n=("n", "median"),
            median=("max_abs_err_arcsec", "median"),
            p05=("max_abs_err_arcsec", lambda v: np.quantile(v, 0.05)),
            p90=("max_abs_err_arcsec", lambda v: np.quantile(v, 0.90)),
            p95=("max_abs_err_arcsec", lambda v: np.quantile(v, 0.95)),
            trials=("trial", "nunique"),
        )
        .reset_index()
        .drop(columns="k")
    )
    table = []
    for (scen, case, method), g in curves.groupby(["scenario", "case", "method"], sort=False):
        n = g["n"].to_numpy()
        rec = {
            "scenario": scen,
            "case": case,
            "method": method,
            "trials": int(g["trials"].max()),
        }
        for target in targets_arcsec:
            tag = f"{target:g}"
            rec[f"n_median_below_{tag}"] = _first_below(n, g["median"].to_numpy(), target)
            rec[f"n_p90_below_{tag}"] = _first_below(n, g["p90"].to_numpy(), target)
        rec["median_err_at_end"] = float(g["median"].iloc[-1])
        rec["n_end"] = float(n[-1])
        table.append(rec)
    return curves, pd.DataFrame(table)


def plot(curves: pd.DataFrame, targets: Sequence[float], name: str, out_dir) -> None:
    """Median error and 5-95% band against sightings, one panel per fit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(curves.groupby(["scenario", "case"], sort=False))
    fig, axes = plt.subplots(1, len(groups), figsize=(4.6 * len(groups), 3.8), squeeze=False)
    for ax, ((scen, case), g) in zip(axes[0], groups, strict=True):
        for method, gm in g.groupby("method", sort=False):
            (line,) = ax.plot(gm["n"], gm["median"], label=method)
            ax.fill_between(
                gm["n"], gm["p05"], np.minimum(gm["p95"], 1e6), color=line.get_color(), alpha=0.15
            )
        for target in targets:
            ax.axhline(target, color="k", linestyle=":", linewidth=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(1e-2, 1e4)
        ax.set_xlabel("sightings")
        ax.set_ylabel("max |error| (arcsec)")
        ax.set_title(f"{scen} / {case}", fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    runner.save_figure(fig, name, out_dir)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    runner.add_runner_arguments(parser, trials=100)
    parser.add_argument("--scenarios", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument(
        "--target-arcsec",
        type=float,
        nargs="+",
        default=[1.0, 5.0],
        help="error targets (arcsec) whose sightings-needed are reported (default 1 5)",
    )
    parser.add_argument("--name", default="convergence")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    seeds = runner.trial_seeds(args.seed + 1, args.trials)
    tasks = [
        {"scenario": s, "seed": seed, "trial": i}
        for s in args.scenarios
        for i, seed in enumerate(seeds)
    ]
    results = runner.run_trials(
        conv_trial,
        tasks,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        desc="convergence",
    )
    rows = runner.rows_frame(results)
    curves, table = summarize(rows, args.target_arcsec)
    tags = " and ".join(f"{t:g}" for t in args.target_arcsec)
    elapsed = time.perf_counter() - t0
    print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    notes = [
        "Error = largest |estimate - truth| over the identifiable fitted parameters (arcsec); "
        "a parameter the method reports undetermined counts as 1e9. "
        "`n_median_below_T`: sightings after which the median over the trials stays at "
        "or below T arcsec (`p90`: the 90th percentile); NaN: not reached in the "
        "session. Curves (median, 5% and 95%) are in convergence_curves.csv. The joint fit's "
        "bound at the full session is ~2.5 arcsec (c, g): it cannot reach 1 arcsec, hence the "
        "second target.",
    ]
    runner.write_results(
        args.name,
        rows,
        table,
        title=f"Convergence: sightings needed to reach {tags} arcsec",
        out_dir=args.out_dir,
        notes=notes,
        elapsed_s=elapsed,
    )
    curves.to_csv(args.out_dir / f"{args.name}_curves.csv", index=False)
    plot(curves, args.target_arcsec, args.name, args.out_dir)
    print(f"\nwrote {args.out_dir}/{args.name}.(csv|md|png) ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
