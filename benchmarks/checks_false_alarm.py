"""False-alarm rate of the model checks on well-specified sessions, and their cost.

For each preset, ``--trials`` seeded sessions whose model is the one fitted (the preset's INS
model, constant errors: the presets' slow random-walk drift switched off, so that a whiteness
failure is a false alarm and not a detection), run through the compare command's estimators
(factor graph with Huber, the paper's pipeline, the EKF) and the model checks
(inscal_fg.checks). Every failed check on these sessions is a false alarm. Also timed: the
estimators and the checks (wall-clock, one process).

Score per preset and check: the false-alarm rate over the trials with its 95 % upper bound
(Clopper-Pearson, exact binomial); target <= 2 % per check. A filter-health failure where the
truth shows the EKF really off (its final estimate beyond 5 of its own sigmas from the truth)
is counted as a detection, not a false alarm: on the paper's single-star geometry with the
full 9-parameter model the EKF does diverge now and then.

Joint runs (docs/joint.md): ``--preset two-nights`` or ``--preset two-instruments`` (the ship
presets of inscal_fg.simulate.simulate_ship: constant biases, the level INS model fitted with
its nine usual parameters) solve the sessions jointly and run the joint checks
(inscal_fg.joint_checks: per session and instrument); a check fails when it fails on any
session or instrument, and the rate is per check over the whole joint run.

Run:   python -m benchmarks.checks_false_alarm --preset cruise [--trials 200] [--workers 1]
       (3-5 min per preset of 200 sessions on one core; run one preset at a time)
       python -m benchmarks.checks_false_alarm --preset two-nights --trials 400 --workers 1
       (about 6 min for two-nights, 3 min for two-instruments, on one busy core)
Writes benchmarks/results/checks_false_alarm_PRESET.{csv,md}.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import pandas as pd
from inscal_fg.checks import CHECK_ORDER
from inscal_fg.frames import ARCSEC, DEFAULT_PARAMS, Model
from inscal_fg.report import METHOD_ORDER, Comparison
from inscal_fg.session import session_from_frame

from inscal_fg import compare, simulate

from . import runner

PRESETS = ("paper", "paper-heading", "cruise", "outliers", "degenerate")
JOINT_PRESETS = tuple(simulate.SHIP_PRESETS)
"""Joint runs: several instruments / nights (:func:`joint_trial`)."""
"""``paper``, ``paper-heading`` and ``cruise`` are well specified for every method. ``outliers``
(5 % misidentified stars) is well specified for the robust factor graph only: the filters are
not robust, and their failing the filter-health check there is a detection. ``degenerate``
(no heading change, calm sea) leaves directions unobservable, where the EKF's re-linearization
gains spurious information (the known EKF inconsistency): its estimate may move beyond its
sigmas, which the check reports."""
TARGET_RATE = 0.02
DETECTION_Z = 5.0


def scenario(name: str) -> simulate.Scenario:
    """The preset with its random-walk drift and Schuler oscillation off (well specified)."""
    return simulate.preset(name, drift_arcsec_per_sqrt_s={}, schuler_amp_arcsec=0.0)


def trial(preset: str, seed: int) -> list[dict]:
    """One session: the checks' statuses and the run times."""
    sc = scenario(preset)
    table, truth = simulate.simulate(sc, seed)
    session = session_from_frame(table)
    model = Model(sc.ins_model, DEFAULT_PARAMS[sc.ins_model])
    opts = {
        "priors": {},
        "robust": "huber",
        "sigma_arcsec": None,
        "random_walk": {},
        "knot_s": None,
        "history": False,
    }
    t0 = time.perf_counter()
    runs = compare.run_methods(session, model, list(METHOD_ORDER), opts, compare.Progress(False))
    t1 = time.perf_counter()
    comp = Comparison(session=session, model=model, runs=runs, robust="huber")
    checks = compare.run_model_checks(comp)
    t2 = time.perf_counter()
    z_ekf = ekf_truth_z(runs, truth)
    rows = [
        {
            "preset": preset,
            "seed": seed,
            "check": c.name,
            "status": c.status,
            "message": c.message if c.failed else "",
            # a filter-health failure is a detection, not a false alarm, when the truth shows
            # the EKF's estimate off by more than DETECTION_Z of its own final sigmas
            "detection": bool(
                c.failed
                and c.name == "filter_health"
                and "ekf" in c.statistic
                and (c.statistic["ekf"]["diverged"] or c.statistic["ekf"]["inconsistent"])
                and z_ekf > DETECTION_Z
            ),
            "ekf_truth_z_max": z_ekf if c.name == "filter_health" else np.nan,
        }
        for c in checks
    ]
    rows.append(
        {
            "preset": preset,
            "seed": seed,
            "check": "_time",
            "status": "",
            "estimators_s": t1 - t0,
            "checks_s": t2 - t1,
            "n": session.n,
        }
    )
    return rows


def joint_trial(preset: str, seed: int) -> list[dict]:
    """One joint run of a ship preset: each check's status over the sessions and instruments
    (failed where it fails on any), where it failed, and the run times."""
    from inscal_fg import joint, joint_checks

    # simulate_ship seeds night m with seed * 1000 + m: keep that below 2^63
    nights = simulate.simulate_ship(preset, seed % 10**12)
    sessions = [session_from_frame(t, path=f"night{m + 1}") for m, (t, _) in enumerate(nights)]
    model = Model("level", DEFAULT_PARAMS["level"])
    t0 = time.perf_counter()
    est = joint.solve_joint(sessions, model, robust="huber")
    t1 = time.perf_counter()
    res = joint_checks.run_joint_checks(est, sessions, {}, "huber")
    t2 = time.perf_counter()
    rows = []
    for name, item in res["items"].items():
        where = [
            f"{w['session']}/{w['instrument']}" for w in res["failed_at"] if w["check"] == name
        ]
        rows.append(
            {
                "preset": preset,
                "seed": seed,
                "check": name,
                "status": item["status"],
                "message": item["message"] if item["status"] == "failed" else "",
                "detection": False,
                "where": " ".join(where),
                "groups": len(item["groups"]),
            }
        )
    rows.append(
        {
            "preset": preset,
            "seed": seed,
            "check": "_time",
            "status": "",
            "estimators_s": t1 - t0,
            "checks_s": t2 - t1,
            "n": int(sum(s.n for s in sessions)),
        }
    )
    return rows


def ekf_truth_z(runs: dict, truth: dict) -> float:
    """Largest |EKF estimate - truth| / its final sigma over the parameters it calls
    determined (NaN when the EKF did not run)."""
    run = runs.get("ekf")
    est = None if run is None else run.estimate
    if est is None or est.cov is None:
        return math.nan
    true = simulate.truth_values(truth, np.array([0.0]), list(est.model.params))
    x_true = np.array([true[p][0] for p in est.model.params])
    sig = np.sqrt(np.clip(np.diag(est.cov), 1e-300, None)) / ARCSEC
    z = np.abs(est.x / ARCSEC - x_true) / sig
    det = est.determined if est.determined is not None else np.ones(est.model.k, bool)
    return float(np.max(z[det])) if det.any() else math.nan


def clopper_pearson_upper(k: int, n: int, level: float = 0.95) -> float:
    """Exact one-sided upper bound of a binomial rate (k failures in n trials)."""
    if k >= n:
        return 1.0
    from scipy.stats import beta

    return float(beta.ppf(level, k + 1, n - k))


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    """Failure rate per preset and check (not-applicable trials left out of the count)."""
    rows = []
    for (preset, check), g in df[df["check"] != "_time"].groupby(["preset", "check"], sort=False):
        applicable = g[g["status"] != "not_applicable"]
        failed = applicable["status"] == "failed"
        det = applicable.get("detection", pd.Series(False, index=applicable.index))
        det = det.fillna(False).astype(bool)
        n, k, d = len(applicable), int(failed.sum()), int((failed & det).sum())
        rows.append(
            {
                "preset": preset,
                "check": check,
                "trials": len(g),
                "applicable": n,
                "failed": k,
                "detections": d,
                "false_alarms": k - d,
                "rate": (k - d) / n if n else math.nan,
                "upper95": clopper_pearson_upper(k - d, n) if n else math.nan,
            }
        )
    out = pd.DataFrame(rows)
    rank = {c: i for i, c in enumerate(CHECK_ORDER)}
    out["_rank"] = out["check"].map(rank)
    return out.sort_values(["preset", "_rank"], kind="stable").drop(columns="_rank")


def timing(df: pd.DataFrame) -> pd.DataFrame:
    t = df[df["check"] == "_time"]
    return (
        t.groupby("preset", sort=False)[["n", "estimators_s", "checks_s"]]
        .median()
        .assign(ratio=lambda x: x["checks_s"] / x["estimators_s"])
        .reset_index()
    )


def targets(summary: pd.DataFrame) -> list[runner.Target]:
    out = []
    for preset, g in summary.groupby("preset", sort=False):
        worst = g.loc[g["rate"].idxmax()] if g["rate"].notna().any() else None
        if worst is None:
            continue
        out.append(
            runner.Target(
                f"{preset}: worst check's false-alarm rate ({worst['check']}, "
                f"{int(worst['false_alarms'])}/{int(worst['applicable'])})",
                float(worst["rate"]),
                "<=",
                TARGET_RATE,
            )
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=PRESETS + JOINT_PRESETS, required=True)
    runner.add_runner_arguments(p, trials=200)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    seeds = runner.trial_seeds(args.seed, args.trials)
    tasks = [{"preset": args.preset, "seed": s} for s in seeds]
    is_joint = args.preset in JOINT_PRESETS
    res = runner.run_trials(
        joint_trial if is_joint else trial,
        tasks,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        desc=args.preset,
    )
    df = runner.rows_frame(res)
    summary = summarize(df)
    tm = timing(df)
    tg = targets(summary)
    notes = (
        [
            "Joint runs: the ship preset's nights and instruments solved in one graph (level INS "
            "model, its nine usual parameters, Huber) and the joint checks run per session and "
            "instrument; a check counts as failed when it fails anywhere in the run.",
            "",
        ]
        if is_joint
        else []
    )
    notes += [
        "Sessions: the preset with its random-walk drift and Schuler oscillation switched off "
        "(the model fitted is then the true one: a failure is a false alarm unless the truth "
        "shows the flagged method failed). "
        "`failed`: the check failed; `detections`: failures of `filter_health` where the "
        f"truth shows the EKF's final estimate more than {DETECTION_Z:g} of its own sigmas off "
        "(the filter did fail: not a false alarm); `rate` = false alarms / applicable trials; "
        "`upper95` its exact one-sided 95 % bound.",
        "",
        "Median run time per session (s, one process): estimators (factor graph, paper's "
        "pipeline, EKF) and checks:",
        "",
        runner.markdown_table(tm, digits=3),
        "",
    ]
    failed = df[(df["check"] != "_time") & (df["status"] == "failed")]
    if len(failed):
        notes += ["Failures (first 20):", ""]
        notes += [f"- seed {r.seed}: {r.check}: {r.message}" for r in failed.head(20).itertuples()]
    runner.write_results(
        f"checks_false_alarm_{args.preset}",
        df,
        summary,
        title=f"Model checks: false alarms on well-specified `{args.preset}` sessions",
        out_dir=args.out_dir,
        targets=tg,
        notes=notes,
        elapsed_s=time.perf_counter() - t0,
    )
    print(runner.markdown_table(summary, digits=3))
    print(runner.markdown_table(tm, digits=3))
    runner.print_targets(tg)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
