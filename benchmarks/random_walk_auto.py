"""``--random-walk auto`` on drifting sessions: is the suggested Q right, and are the tracks'
sigmas honest?

For each seed, a session of the ``drift`` preset (one hour, random-walk droll dpitch dheading
of q = 0.1 arcsec/sqrt(s), theodolite errors, 3 arcsec noise; with and without its 5 arcsec
Schuler oscillation of the level errors) is fitted as ``compare --random-walk auto`` does: the
constant factor graph, then the whiteness check's maximum-likelihood random-walk search
(inscal_fg.checks.suggest_random_walk), then the smoother (drift.solve_drift) with the
parameters, Q and knot spacing it found (shortened to the Brownian-bridge error budget of
docs/drift.md, checks.knot_s_within_budget, as compare does). The euler model cannot tell droll
from tilt_stbd, so tilt_stbd is held at its true value (a theodolite levelled at the dock), as in
benchmarks/drift_smoothing.py.

Scores: per walking parameter, Q found / Q true (target: within a factor 3), and the z-scores
of the smoothed track against the true one at every knot, (value - truth) / sigma, whose RMS
over the knots and seeds should be 1 (target [0.8, 1.25]); also how often each true walk was
found and how often a constant parameter was wrongly called drifting.

Run:   python -m benchmarks.random_walk_auto [--case drift] [--trials 40] [--workers 1]
       (2-10 s a trial on a shared core, two smoother solves where the knot error budget
       shortens the knots: 160-400 s for 40 seeds of both cases; dpitch's track error is one
       offset per session, so fewer seeds scatter its z RMS by about 0.16 at 20)
Writes benchmarks/results/random_walk_auto.{csv,md}.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import session_from_frame

from inscal_fg import checks, drift, factors, simulate

from . import runner

MODEL = Model("euler", ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h"))
CASES = {
    "drift": {},
    "drift_no_schuler": {"schuler_amp_arcsec": 0.0},
}
Q_FACTOR = 3.0
Z_BAND = (0.8, 1.25)


def trial(case: str, seed: int) -> list[dict]:
    sc = simulate.preset("drift", **CASES[case])
    table, truth = simulate.simulate(sc, seed)
    session = session_from_frame(table)
    q_true = dict(sc.drift_arcsec_per_sqrt_s)
    fixed = {"tilt_stbd": float(truth["params_constant"].get("tilt_stbd", 0.0))}
    t0 = time.perf_counter()
    est = factors.solve(session, MODEL, fixed=fixed)
    est.info["fixed_rad"] = {k: v * ARCSEC for k, v in fixed.items()}  # for the residuals
    sug = checks.suggest_random_walk(checks.fit_residuals(session, est), MODEL)
    t1 = time.perf_counter()
    found = {} if sug is None else sug["random_walk"]
    rows: list[dict] = []
    z_by: dict[str, np.ndarray] = {}
    knot_s = sug["knot_s"] if sug else np.nan
    if found:
        sm = drift.solve_drift(session, MODEL, found, knot_s, fixed=fixed)
        budget_s = checks.knot_s_within_budget(sm, found, knot_s)
        if budget_s < knot_s:  # as compare --random-walk auto does
            knot_s = budget_s
            sm = drift.solve_drift(session, MODEL, found, knot_s, fixed=fixed)
        for name, pts in sm.series.items():
            t = np.array([p["t_s"] for p in pts])
            v = np.array([p["value"] for p in pts])
            s = np.array([p["sigma"] if p["sigma"] is not None else np.nan for p in pts])
            tv = simulate.truth_values(truth, t, [name])[name]
            z_by[name] = (v - tv) / s
    t2 = time.perf_counter()
    for name in MODEL.params:
        q = found.get(name)
        z = z_by.get(name)
        rows.append(
            {
                "case": case,
                "seed": seed,
                "param": name,
                "q_true": q_true.get(name, 0.0),
                "q_found": q if q is not None else np.nan,
                "ratio": q / q_true[name] if (q is not None and name in q_true) else np.nan,
                "z_rms": float(np.sqrt(np.nanmean(z**2))) if z is not None else np.nan,
                "z_n": int(np.isfinite(z).sum()) if z is not None else 0,
                "knot_s": knot_s,
                "search_s": t1 - t0,
                "smoother_s": t2 - t1,
            }
        )
    return rows


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (case, param), g in df.groupby(["case", "param"], sort=False):
        walks = bool((g["q_true"] > 0).any())
        hit = g["q_found"].notna()
        r = g["ratio"].dropna()
        zz = g.dropna(subset=["z_rms"])
        z_pooled = (
            float(np.sqrt(np.sum(zz["z_rms"] ** 2 * zz["z_n"]) / zz["z_n"].sum()))
            if len(zz)
            else np.nan
        )
        lo = hi = np.nan
        if len(zz) > 1:  # 90 % bootstrap interval over the seeds (a track's knots correlate)
            rng = np.random.default_rng(12)
            sq, n = (zz["z_rms"] ** 2 * zz["z_n"]).to_numpy(), zz["z_n"].to_numpy()
            ix = rng.integers(0, len(zz), size=(2000, len(zz)))
            boot = np.sqrt(sq[ix].sum(1) / n[ix].sum(1))
            lo, hi = (float(v) for v in np.percentile(boot, [5, 95]))
        rows.append(
            {
                "case": case,
                "param": param,
                "q_true": float(g["q_true"].iloc[0]),
                "found": f"{int(hit.sum())}/{len(g)}",
                "ratio_median": float(r.median()) if len(r) else np.nan,
                "ratio_min": float(r.min()) if len(r) else np.nan,
                "ratio_max": float(r.max()) if len(r) else np.nan,
                "within_3x": float(((r >= 1 / Q_FACTOR) & (r <= Q_FACTOR)).mean())
                if len(r)
                else np.nan,
                "z_rms_pooled": z_pooled,
                "z_rms_90ci": f"{lo:.2f}-{hi:.2f}" if np.isfinite(lo) else "-",
                "walks": walks,
            }
        )
    return pd.DataFrame(rows)


def targets(summary: pd.DataFrame) -> list[runner.Target]:
    out = []
    for case, g in summary.groupby("case", sort=False):
        w = g[g["walks"]]
        out.append(
            runner.Target(
                f"{case}: fraction of found walks with Q within 3x of the truth (worst parameter)",
                float(w["within_3x"].min()),
                ">=",
                1.0,
            )
        )
        z = w["z_rms_pooled"]
        out.append(runner.Target(f"{case}: track z RMS, lowest walk", float(z.min()), ">=", 0.8))
        out.append(runner.Target(f"{case}: track z RMS, highest walk", float(z.max()), "<=", 1.25))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--case", choices=tuple(CASES), action="append", help="default: both")
    runner.add_runner_arguments(p, trials=40)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    seeds = runner.trial_seeds(args.seed, args.trials)
    tasks = [{"case": c, "seed": s} for c in (args.case or CASES) for s in seeds]
    res = runner.run_trials(
        trial, tasks, workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress
    )
    df = runner.rows_frame(res)
    summary = summarize(df)
    tg = targets(summary)
    tm = df.groupby("case")[["knot_s", "search_s", "smoother_s"]].median().reset_index()
    runner.write_results(
        "random_walk_auto",
        df,
        summary.drop(columns="walks"),
        title="--random-walk auto on drifting sessions: Q found and track z-scores",
        out_dir=args.out_dir,
        targets=tg,
        notes=[
            "`found`: seeds on which the parameter was called drifting (true walks: droll, "
            "dpitch, dheading at 0.1 arcsec/sqrt(s); any other found is a false detection). "
            "`ratio`: Q found / Q true. `z_rms_pooled`: RMS of (track - truth) / sigma over "
            "every knot of every seed; `z_rms_90ci`: its 90 % bootstrap interval over the seeds "
            "(the knots of one track are strongly correlated, so a seed is worth only a few "
            "independent z-scores).",
            "",
            "Median knot spacing chosen (s; the error budget's, see docs/drift.md) and time per "
            "session (s): the constant fit and the search, and the smoother (both solves):",
            "",
            runner.markdown_table(tm, digits=3),
        ],
        elapsed_s=time.perf_counter() - t0,
    )
    print(runner.markdown_table(summary, digits=3))
    runner.print_targets(tg)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
