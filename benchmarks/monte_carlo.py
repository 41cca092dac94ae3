"""Monte Carlo accuracy of every method against the Cramér-Rao bound.

For each scenario and trial: simulate a session (inscal_fg.simulate preset, per-trial seed),
fit it with each method, and score the error against the truth. Per scenario, fit case, method
and parameter the summary gives the RMSE, the CRLB at the truth (the root mean of the per-trial
bound ``(J^T W J)^-1``, J = frames' exact Jacobian at the true parameters, W = 1/sigma^2 of the
simulated noise), the efficiency RMSE / CRLB, the ratio of the reported sigma to the empirical
spread, the coverage of the reported 1- and 2-sigma intervals, and the mean NEES over the
parameters the data determine (its expectation is their number).

Fit cases (benchmarks/common.py): ``ins`` holds the theodolite at its true values and fits the
INS offsets (the paper's assumption; every method gets the same information); ``joint`` fits the
INS offsets and the theodolite together (what only the factor graph, the EKF and scipy can do).
In the ``outliers`` scenario the robust factor graph is also run on the same session with the
outliers removed (``fg_huber_clean``): the reference of the 1.2x robustness target. The CRLB of
that scenario is that of its inliers.

The drifting scenario (``drift`` preset: one hour, random-walk INS offsets of 0.1 arcsec/sqrt(s)
and a Schuler oscillation) is scored on the bias *tracks*: per trial, the RMS over the sightings
of (estimated - true) offset, for the factor-graph smoother (drift.solve_drift, 60-s knots),
the EKF with the same random walks as process noise, the constant-bias factor graph and the
paper's pipeline; for the smoother and the EKF also the RMS of error / reported sigma along the
track (1 when the sigmas are right) and the fraction of sightings inside the 1- and 2-sigma band;
beside them the posterior Cramér-Rao bound of the tracks (random-walk prior, 10-s knots) at the
truth.
Same fit as benchmarks/drift_smoothing.py (tilt_stbd, which the euler model cannot tell from
droll, held at its true value), here over many more trials.

    python -m benchmarks.monte_carlo --trials 200
    python -m benchmarks.monte_carlo --trials 10 --scenarios paper cruise   # quick look
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
from dataclasses import dataclass

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, DEFAULT_PARAMS, THEODOLITE_PARAMS, Model

from . import metrics, runner
from .common import (
    METHODS,
    covariance_in_model,
    estimate_in_model,
    inlier_mask,
    make_case,
    simulate_session,
)

INS3 = Model("euler", ("droll", "dpitch", "dheading"))
JOINT = Model("euler", DEFAULT_PARAMS["euler"])


@dataclass(frozen=True)
class FitCase:
    """One fit of a scenario's session: a label, the model, whether the theodolite is known,
    and the methods that are run."""

    label: str
    model: Model
    theodolite_known: bool
    methods: tuple[str, ...]


PRESET_OF: dict[str, tuple[str, dict]] = {
    "paper": ("paper", {}),
    "cruise": ("cruise", {}),
    "cruise-static": ("cruise", {"drift_arcsec_per_sqrt_s": {}}),
    "outliers": ("outliers", {}),
}
"""Simulator preset and overrides of each scenario. ``cruise-static`` is the cruise without its
slow INS random walk (0.01 arcsec/sqrt(s)): there the constant-bias model is exactly right, so
the CRLB applies strictly; in ``cruise`` the truth is the mean of a slowly drifting bias."""

DRIFT_RW = {"droll": 0.1, "dpitch": 0.1, "dheading": 0.1}
"""Random-walk intensities (arcsec/sqrt(s)) the drift fits assume: the simulated ones."""
DRIFT_MODEL = Model("euler", ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h"))
DRIFT_KNOT_S = 60.0
DRIFT_BOUND_KNOT_S = 10.0
"""Knot spacing of the posterior Cramér-Rao bound of the tracks (metrics.random_walk_bound):
fine enough to stand for the simulated 1-s random walk (the interpolation's bridge variance
q^2 dt / 6 is 0.017 arcsec^2 at 10 s against a bound of ~0.25 arcsec^2)."""
DRIFT_SETTLE_S = 600.0
"""``settled`` scores leave out the first 10 minutes (the forward filter's start-up)."""
DRIFT_METHODS = ("fg_smoother", "ekf_rw", "fg", "kalman_paper")

SCENARIOS: dict[str, tuple[FitCase, ...]] = {
    "paper": (
        FitCase("ins", INS3, True, ("fg", "fg_huber", "kalman_paper", "kalman_paper_rts", "ekf")),
    ),
    "cruise": (
        FitCase("ins", INS3, True, ("fg", "kalman_paper", "ekf")),
        FitCase("joint", JOINT, False, ("fg", "fg_huber", "ekf", "iekf")),
    ),
    "cruise-static": (
        FitCase("ins", INS3, True, ("fg", "scipy")),
        FitCase("joint", JOINT, False, ("fg", "scipy")),
    ),
    "outliers": (
        FitCase("ins", INS3, True, ("fg_huber", "fg_huber_clean", "kalman_paper")),
        FitCase("joint", JOINT, False, ("fg", "fg_huber", "fg_huber_clean", "ekf")),
    ),
}
"""What is run on each constant-bias scenario (the drifting one: :func:`drift_trial`)."""


def _series_at(est, name: str, t_s: np.ndarray, key: str) -> np.ndarray | None:
    pts = est.series.get(name) if est.series else None
    if not pts or any(p.get(key) is None for p in pts):
        return None
    ts = np.array([p["t_s"] for p in pts], dtype=float)
    return np.interp(t_s, ts, np.array([p[key] for p in pts], dtype=float))


def drift_trial(seed: int, trial: int) -> list[dict]:
    """The drifting scenario: track errors of each method, one row per (method, param)."""
    from inscal_fg import drift, factors, kalman_ref
    from inscal_fg import simulate as sim

    session, truth = simulate_session("drift", seed)
    t = session.t_s
    theo = {n: float(truth["params_constant"].get(n, 0.0)) for n in THEODOLITE_PARAMS}
    fixed = {"tilt_stbd": theo["tilt_stbd"]}
    sigma = float(truth["sigma_arcsec"])
    m = DRIFT_MODEL
    calls = {
        "fg_smoother": lambda: drift.solve_drift(
            session, m, DRIFT_RW, DRIFT_KNOT_S, fixed=fixed, robust="none"
        ),
        "ekf_rw": lambda: kalman_ref.ekf(
            session, m, random_walk=DRIFT_RW, fixed_arcsec=fixed, sigma_arcsec=sigma
        ),
        "fg": lambda: factors.solve(session, m, fixed=fixed, robust="none"),
        "kalman_paper": lambda: kalman_ref.paper_pipeline(session, theodolite_arcsec=theo),
    }
    true_vals = sim.truth_values(truth, t, m.params)
    late = t >= t[0] + DRIFT_SETTLE_S
    bound = metrics.random_walk_bound(
        session,
        m,
        sim.truth_x(truth, m, t),
        np.full((session.n, 2), sigma * ARCSEC),
        {n: q * ARCSEC for n, q in DRIFT_RW.items()},
        DRIFT_BOUND_KNOT_S,
        fixed={n: v * ARCSEC for n, v in fixed.items()},
    )
    bound_at = {n: bound["sigma_track"][:, a] / ARCSEC for a, n in enumerate(bound["walks"])}
    bound_at |= {
        n: np.full(t.shape, bound["sigma_const"][b] / ARCSEC)
        for b, n in enumerate(bound["constants"])
    }
    rows = []
    for method, call in calls.items():
        t0 = time.perf_counter()
        est = call()
        elapsed = time.perf_counter() - t0
        for name in m.params:
            if name not in est.model.params:
                continue
            j = est.model.index(name)
            track = _series_at(est, name, t, "value")
            value = np.full(t.shape, est.x[j] / ARCSEC) if track is None else track
            err = value - true_vals[name]
            sig = _series_at(est, name, t, "sigma")
            if sig is None and name not in DRIFT_RW and est.cov is not None:
                sig = np.full(t.shape, np.sqrt(est.cov[j, j]) / ARCSEC)
            z = None if sig is None else err / sig
            rows.append(
                {
                    "scenario": "drift",
                    "case": "track" if name in DRIFT_RW else "constant",
                    "method": method,
                    "param": name,
                    "trial": trial,
                    "seed": seed,
                    "n_sightings": session.n,
                    "track_rms_arcsec": float(np.sqrt(np.mean(err**2))),
                    "settled_rms_arcsec": float(np.sqrt(np.mean(err[late] ** 2))),
                    "bound_arcsec": float(np.sqrt(np.mean(bound_at[name] ** 2))),
                    "settled_bound_arcsec": float(np.sqrt(np.mean(bound_at[name][late] ** 2))),
                    "z_rms": np.nan if z is None else float(np.sqrt(np.mean(z**2))),
                    "cover1": np.nan if z is None else float(np.mean(np.abs(z) <= 1)),
                    "cover2": np.nan if z is None else float(np.mean(np.abs(z) <= 2)),
                    "time_s": elapsed,
                }
            )
    return rows


def summarize_drift(rows: pd.DataFrame) -> pd.DataFrame:
    """Per (method, param) over the trials: RMS track error (over trials and sightings), the
    RMS of error/sigma and the band coverage."""
    g = rows.groupby(["case", "method", "param"], sort=False)
    out = g.agg(
        trials=("trial", "nunique"),
        track_rmse=("track_rms_arcsec", lambda v: float(np.sqrt(np.mean(np.square(v))))),
        settled_rmse=("settled_rms_arcsec", lambda v: float(np.sqrt(np.mean(np.square(v))))),
        bound=("bound_arcsec", lambda v: float(np.sqrt(np.mean(np.square(v))))),
        settled_bound=("settled_bound_arcsec", lambda v: float(np.sqrt(np.mean(np.square(v))))),
        z_rms=("z_rms", lambda v: float(np.sqrt(np.mean(np.square(v))))),
        cover1=("cover1", "mean"),
        cover2=("cover2", "mean"),
        time_s=("time_s", "mean"),
    ).reset_index()
    out.insert(out.columns.get_loc("bound") + 1, "efficiency", out["track_rmse"] / out["bound"])
    out.insert(
        out.columns.get_loc("settled_bound") + 1,
        "settled_efficiency",
        out["settled_rmse"] / out["settled_bound"],
    )
    return out


def mc_trial(scenario: str, seed: int, trial: int) -> list[dict]:
    """All fit cases and methods of one simulated session: one row per (case, method, param)."""
    if scenario == "drift":
        return drift_trial(seed, trial)
    preset, overrides = PRESET_OF[scenario]
    session, truth = simulate_session(preset, seed, **overrides)
    sigma = float(truth["sigma_arcsec"]) * ARCSEC
    rows: list[dict] = []
    for fc in SCENARIOS[scenario]:
        case = make_case(session, truth, fc.model, fc.theodolite_known)
        mask = inlier_mask(session, case)
        F = metrics.fisher_information(
            session,
            fc.model,
            case.x_true,
            np.full((session.n, 2), sigma),
            fixed=case.fixed_rad or None,
            mask=mask,
        )
        bound, identifiable = metrics.crlb(F)
        bound_sigma = np.sqrt(np.diag(bound))
        x_ref = case.x_mean
        for method in fc.methods:
            t0 = time.perf_counter()
            failure = ""
            try:
                if method == "fg_huber_clean":
                    est = METHODS["fg_huber"](session.subset(mask), case)
                else:
                    est = METHODS[method](session, case)
                x, sig, det = estimate_in_model(est, fc.model)
                cov = covariance_in_model(est, fc.model)
            except Exception as exc:  # a failed fit is a result, not the end of the study
                failure = f"{type(exc).__name__}: {exc}"
                x = sig = np.full(fc.model.k, np.nan)
                det = np.zeros(fc.model.k, dtype=bool)
                cov = None
                traceback.print_exc(file=sys.stderr)
            elapsed = time.perf_counter() - t0
            err = x - x_ref
            use = identifiable & det & np.isfinite(err) & np.isfinite(sig)
            q = np.nan
            if cov is not None and use.any():
                sub = np.ix_(use, use)
                try:
                    q = metrics.nees(err[use], cov[sub])
                except np.linalg.LinAlgError:
                    q = np.nan
            for j, name in enumerate(fc.model.params):
                rows.append(
                    {
                        "scenario": scenario,
                        "case": fc.label,
                        "method": method,
                        "param": name,
                        "trial": trial,
                        "seed": seed,
                        "n_sightings": session.n,
                        "truth_arcsec": x_ref[j] / ARCSEC,
                        "err_arcsec": err[j] / ARCSEC,
                        "sigma_arcsec": sig[j] / ARCSEC,
                        "crlb_arcsec": bound_sigma[j] / ARCSEC,
                        "identifiable": bool(identifiable[j]),
                        "determined": bool(det[j]),
                        "nees": q,
                        "nees_dof": int(use.sum()),
                        "time_s": elapsed,
                        "failure": failure,
                    }
                )
    return rows


def summarize(rows: pd.DataFrame) -> pd.DataFrame:
    """Per (scenario, case, method, param) over the trials (identifiable parameters only)."""
    out = []
    rows = rows.assign(failure=rows["failure"].astype(object).fillna("").astype(str))
    keys = ["scenario", "case", "method", "param"]
    order = {m: i for i, m in enumerate(METHODS)} | {"fg_huber_clean": 2.5}
    for (scen, case, method, param), g in rows.groupby(keys, sort=False):
        if not g["identifiable"].all():
            continue
        has_sigma = np.isfinite(g["sigma_arcsec"]).any()
        s = metrics.error_summary(
            g["err_arcsec"].to_numpy(), g["sigma_arcsec"].to_numpy() if has_sigma else None
        )
        crlb = float(np.sqrt(np.mean(g["crlb_arcsec"].to_numpy() ** 2)))
        n = s["n"]
        per = g.drop_duplicates("trial")
        nees = per["nees"].to_numpy()
        dof = per["nees_dof"].to_numpy()
        ok = np.isfinite(nees)
        out.append(
            {
                "scenario": scen,
                "case": case,
                "method": method,
                "param": param,
                "trials": int(n),
                "failed": int((per["failure"] != "").sum()),
                "rmse": s["rmse"],
                "median_abs": float(np.nanmedian(np.abs(g["err_arcsec"]))),
                # gross failures: trials whose error exceeds 10 times the bound
                "gross": int((np.abs(g["err_arcsec"]) > 10.0 * g["crlb_arcsec"]).sum()),
                "bias": s["bias"],
                "crlb": crlb,
                "efficiency": s["rmse"] / crlb,
                # the RMSE of n Gaussian trials is known to a relative 1/sqrt(2n) (1 sigma)
                "eff_pm95": 1.96 * s["rmse"] / crlb / np.sqrt(2.0 * max(n, 1.0)),
                "sigma/spread": s.get("sigma_ratio", np.nan),
                "cover1": s.get("cover1", np.nan),
                "cover2": s.get("cover2", np.nan),
                "nees/dof": float(np.mean(nees[ok]) / np.mean(dof[ok])) if ok.any() else np.nan,
                "time_s": float(per["time_s"].mean()),
                "_order": order.get(method, 99),
            }
        )
    df = pd.DataFrame(out)
    if df.empty:
        return df
    df = df.sort_values(["scenario", "case", "_order"], kind="stable").drop(columns="_order")
    return df.reset_index(drop=True)


def targets(summary: pd.DataFrame) -> list[runner.Target]:
    """The issue's accuracy targets, measured."""
    out: list[runner.Target] = []
    fg = summary[summary["method"] == "fg"]
    for (scen, case), g in fg.groupby(["scenario", "case"], sort=False):
        if scen == "outliers":
            continue  # the Gaussian fit is not meant to be efficient with outliers
        worst = g.loc[g["efficiency"].idxmax()]
        out.append(
            runner.Target(
                f"fg efficiency RMSE/CRLB, worst parameter ({scen}/{case}: {worst['param']}, "
                f"+-{worst['eff_pm95']:.3f} at 95%)",
                float(worst["efficiency"]),
                "<=",
                1.05,
            )
        )
        dev = (g["sigma/spread"] - 1.0).abs()
        w = g.loc[dev.idxmax()]
        out.append(
            runner.Target(
                f"fg |sigma/spread - 1|, worst parameter ({scen}/{case}: {w['param']})",
                float(dev.max()),
                "<=",
                0.10,
            )
        )
    out_s = summary[summary["scenario"] == "outliers"]
    for case, g in out_s.groupby("case", sort=False):
        rob = g[g["method"] == "fg_huber"].set_index("param")["rmse"]
        clean = g[g["method"] == "fg_huber_clean"].set_index("param")["rmse"]
        if rob.empty or clean.empty:
            continue
        ratio = (rob / clean).dropna()
        out.append(
            runner.Target(
                f"robust fg RMSE with 5% outliers / clean RMSE, worst parameter "
                f"(outliers/{case}: {ratio.idxmax()})",
                float(ratio.max()),
                "<=",
                1.2,
            )
        )
    return out


def plot(summary: pd.DataFrame, name: str, out_dir) -> None:
    """Efficiency RMSE / CRLB per parameter and method (dots, 95% sampling bars; 1 = the bound,
    dotted 1.05 = the target), one panel per scenario and fit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(summary.groupby(["scenario", "case"], sort=False))
    fig, axes = plt.subplots(len(groups), 1, figsize=(9, 2.6 * len(groups)), squeeze=False)
    for ax, ((scen, case), g) in zip(axes[:, 0], groups, strict=True):
        params = list(dict.fromkeys(g["param"]))
        methods = list(dict.fromkeys(g["method"]))
        width = 0.7 / max(len(methods), 1)
        for i, m in enumerate(methods):
            gm = g[g["method"] == m].set_index("param").reindex(params)
            x = np.arange(len(params)) - 0.35 + (i + 0.5) * width
            ax.errorbar(x, gm["efficiency"], yerr=gm["eff_pm95"], fmt="o", ms=4, label=m)
        ax.axhline(1.0, color="k", linewidth=1)
        ax.axhline(1.05, color="k", linestyle=":", linewidth=1)
        ax.set_xticks(np.arange(len(params)), params)
        ax.set_yscale("log")
        ax.set_ylabel("RMSE / CRLB")
        ax.set_title(f"{scen} / {case}", fontsize=10)
        ax.legend(fontsize=7, ncol=len(methods), loc="best")
    fig.tight_layout()
    runner.save_figure(fig, name, out_dir)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    runner.add_runner_arguments(parser, trials=200)
    names = [*SCENARIOS, "drift"]
    parser.add_argument("--scenarios", nargs="+", default=names, choices=names)
    parser.add_argument("--name", default="monte_carlo", help="base name of the output files")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    seeds = runner.trial_seeds(args.seed, args.trials)
    tasks = [
        {"scenario": scen, "seed": seed, "trial": i}
        for scen in args.scenarios
        for i, seed in enumerate(seeds)
    ]
    results = runner.run_trials(
        mc_trial,
        tasks,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        desc="monte carlo",
    )
    rows = runner.rows_frame(results)
    is_drift = rows["scenario"] == "drift"
    drift_rows = rows[is_drift].dropna(axis=1, how="all")
    rows = rows[~is_drift].dropna(axis=1, how="all")
    summary = summarize(rows) if len(rows) else pd.DataFrame()
    drift_summary = summarize_drift(drift_rows) if len(drift_rows) else pd.DataFrame()
    tg = targets(summary) if len(summary) else []
    elapsed = time.perf_counter() - t0
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        fmt = lambda v: f"{v:.4g}"  # noqa: E731
        if len(summary):
            print(summary.to_string(index=False, float_format=fmt))
        if len(drift_summary):
            print("\ndrift (bias tracks):")
            print(drift_summary.to_string(index=False, float_format=fmt))
    print()
    runner.print_targets(tg)
    notes = [
        "All figures in arcsec. `median_abs`: median |error|; `gross`: trials whose error "
        "exceeds 10 times the bound (the tail that dominates an RMSE); `crlb`: root-mean "
        "bound over the trials; `efficiency` = "
        "rmse / crlb (`eff_pm95`: its 95% sampling half-width); `sigma/spread`: reported sigma "
        "(RMS) over the empirical standard deviation; `cover1`, `cover2`: fraction of trials "
        "inside the reported 1- and 2-sigma intervals (0.683, 0.954 expected); `nees/dof`: "
        "mean NEES over the determined parameters divided by their number (1 expected). "
        "Parameters the data cannot determine (droll and tilt_stbd in the joint euler fit) are "
        "left out. The paper's pipeline reports no covariance.",
    ]
    if len(drift_summary):
        notes += [
            "",
            "## Drifting biases (`drift` preset): errors of the bias tracks",
            "",
            runner.markdown_table(drift_summary),
            "",
            "`track_rmse`: RMS over trials and sightings of (estimate - truth) at each sighting "
            "(arcsec); for constant fits (`fg`, `kalman_paper`) the error includes the drift "
            "itself; `settled_rmse` the same after the first 10 minutes. `bound`: the "
            "posterior Cramér-Rao bound of the random-walk model at the truth (RMS over the "
            "sightings; walks discretized at 10-s knots; benchmarks/metrics.py "
            "random_walk_bound), `efficiency` = track_rmse / bound. `z_rms`: RMS of "
            "error / reported sigma along the track (1 expected); "
            "`cover1`, `cover2`: fraction of sightings inside the reported 1- and 2-sigma band "
            "(0.683, 0.954 expected). Case `constant`: the theodolite terms fitted beside the "
            "walks. All rows of both tables: monte_carlo.csv and monte_carlo_drift.csv.",
        ]
    paths = runner.write_results(
        args.name,
        rows,
        summary,
        title="Monte Carlo accuracy against the Cramér-Rao bound",
        out_dir=args.out_dir,
        targets=tg,
        notes=notes,
        elapsed_s=elapsed,
    )
    if len(drift_rows):
        path = args.out_dir / f"{args.name}_drift.csv"
        drift_rows.to_csv(path, index=False, float_format="%.7g")
    if len(summary):
        plot(summary, args.name, args.out_dir)
    print(f"\nwrote {paths['csv']}, {paths['md']} and {args.name}.png ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
