"""Dynamic deck flexure (issue 23): second-order Gauss-Markov tilts, seeded Monte Carlo.

Each trial simulates the ``flexure`` preset (a ship rolling 6 deg in 8 s at 10 Hz, 8 fixed
directions on four headings, 2 arcsec noise) whose theodolite mounting tilts ``tilt_bow`` and
``tilt_stbd`` are their constants plus second-order Gauss-Markov processes (zeta 0.3, period
8 s, 4 arcsec), and fits it

* ``factor_graph_process``: the factor graph with both tilts declared ``gm2`` processes at the
  true hyperparameters (``joint.solve_process``, the one solver): the constants against the
  truth and against their Cramer-Rao bound, the tracks (constant + process at each knot)
  against the true tracks as z = (track - truth) / sigma;
* ``factor_graph_constant``: the same session fitted with constant terms (``factors.solve``),
* ``ekf`` and ``kalman_paper``: the error-state EKF (constants) and the paper's pipeline (its
  INS offsets only, the theodolite taken as calibrated);
* ``factor_graph_auto`` (the first ``--auto-trials`` sessions): both tilts declared
  ``gm2:auto``, the hyperparameters fitted by restricted maximum likelihood on the constant fit
  (``process_auto.auto_single``, what ``compare --process tilt_bow=gm2:auto`` runs), then the
  process fit at them; its constants against the same CRLB, and each fitted hyperparameter
  against the truth: the share within a factor 2, the median ratio, the share of 95 %
  intervals (from the likelihood's curvature) that hold the truth;
* the ``resonance`` check (``resonance.check_resonance``, the registered entry's function) on
  the constant fit of every flexure session (detections) and of the same session simulated
  without the processes (a white session: false alarms).

The CRLB of the constants is the Bayesian one of the process model (the process is random):
the constants' block of the inverse of the information of the sightings (at the true noise,
linearized at the truth) plus the processes' prior factors. RMSE/CRLB = RMS over the trials of
(estimate - truth) / CRLB; for the constant fit and the filters it shows how far off the wrong
model is (the same CRLB). Each ratio's standard error (``se``) is the delta method's on the
trials' squared normalized errors, ``sd((e/CRLB)^2) / (2 ratio sqrt(N))``.

The fitted terms: ``dheading tilt_bow tilt_stbd c b g h`` (the preset's INS level is aligned:
a roll offset is one rotation with a starboard tilt on any geometry, a pitch offset nearly one
with a bow tilt on this one).

Run:   python -m benchmarks.flexure [--trials 30] [--n 1500] [--auto-trials 20] [--workers 1]
Writes benchmarks/results/flexure.{csv,md}.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

import gtsam
import numpy as np
import pandas as pd
from inscal_fg.checks import fit_residuals
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.process import parse_process
from inscal_fg.process_auto import auto_single
from inscal_fg.resonance import check_resonance
from inscal_fg.session import session_from_frame

from inscal_fg import factors, joint, kalman_ref, simulate

from . import runner

PARAMS = ("dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")
TILTS = ("tilt_bow", "tilt_stbd")
TARGET_RATIO = 1.2
TARGET_Z = (0.8, 1.25)
TARGET_FACTOR2 = 0.9
"""The share of fitted hyperparameters within a factor 2 of the truth (issue 23)."""
TARGET_FALSE_ALARM = 0.02
"""The resonance check's false alarms on white sessions (the 2 % per check of the other
checks' benchmarks)."""
TARGET_DETECTION = 0.9
AUTO = ("tilt_bow=gm2:auto", "tilt_stbd=gm2:auto")


def _crlb(lp: factors.LabelledProblem, truth: dict, sigma_arcsec: float, chunk: int) -> dict:
    """The constants' CRLB (arcsec) of the process model at the truth (see the docstring)."""
    opts = factors.SolveOptions(sigma_arcsec=sigma_arcsec, chunk_size=chunk)
    problem = factors._build(lp, opts)[0]
    keys = problem.layout.keys
    v = np.zeros(len(keys))
    for q, name in enumerate(lp.plan.names):
        v[q] = truth["params_constant"][name] * ARCSEC
    for q, rec in lp.walks["process"].items():
        name = lp.plan.names[q]
        tr = truth["series"][name]
        for _, tk, pos in rec["sessions"]:
            x = np.interp(tk, tr["t_s"], tr["value"]) - truth["params_constant"][name]
            v[pos[:, 0]] = x * ARCSEC
    lin = problem.graph.linearize(factors._values(keys, v))
    ordering = gtsam.Ordering()
    for k in keys:
        ordering.push_back(k)
    H, _ = lin.hessian(ordering)
    Hi = np.linalg.inv(np.asarray(H, dtype=float))
    return {nm: float(np.sqrt(Hi[q, q]) / ARCSEC) for q, nm in enumerate(lp.plan.names)}


def _constant_rows(seed, method, est, want, crlb, dt) -> list[dict]:
    pa = est.params_arcsec()
    return [
        {
            "seed": seed, "method": method, "param": name, "truth": want[name],
            "estimate": pa[name]["value"], "sigma": pa[name]["sigma"], "crlb": crlb[name],
            "status": pa[name]["status"], "time_s": dt,
        }
        for name in PARAMS
    ]  # fmt: skip


def _auto_rows(seed, s, model, fgc, truth, want, crlb) -> list[dict]:
    """``gm2:auto`` on both tilts: the fitted hyperparameters against the truth, then the
    process fit at them."""
    t0 = time.perf_counter()
    fitted, _ = auto_single(s, fgc, parse_process(list(AUTO), allow_auto=True))
    est = joint.solve_process(s, model, fitted)
    rows = _constant_rows(seed, "factor_graph_auto", est, want, crlb, time.perf_counter() - t0)
    for name, spec in fitted.items():
        true = truth["process"][name]
        for key in spec.fit["free"]:
            v, sd = spec.fit["values"][key], spec.fit["sigma_ln"][key]
            t = float(true[key])
            rows.append(
                {
                    "seed": seed, "method": "hyperparameter (auto)", "param": f"{name} {key}",
                    "truth": t, "estimate": v, "ratio": v / t,
                    "covered": float(sd is not None and abs(math.log(v / t)) <= 1.96 * sd),
                    "sigma_ln": np.nan if sd is None else sd,
                }
            )  # fmt: skip
    return rows


def _resonance_rows(seed, sc, s, fgc, model) -> list[dict]:
    """The resonance check on the flexure session's constant fit and on a white session's."""
    flex = check_resonance(fit_residuals(s, fgc), model.params).status
    table, _ = simulate.simulate(dataclasses.replace(sc, process=()), seed)
    w = session_from_frame(table, path=f"white-{seed}")
    white = check_resonance(fit_residuals(w, factors.solve(w, model)), model.params).status
    return [
        {"seed": seed, "method": "check", "param": "resonance fires, flexure sessions",
         "fired": float(flex == "failed")},
        {"seed": seed, "method": "check", "param": "resonance fires, white sessions",
         "fired": float(white == "failed")},
    ]  # fmt: skip


def trial(seed: int, n: int, auto: bool = False) -> list[dict]:
    """One flexure session: every estimate's error, the CRLB, the track z, the run times; the
    resonance check on it and on a white session; with ``auto``, the fitted hyperparameters."""
    sc = simulate.preset("flexure", n=n)
    table, truth = simulate.simulate(sc, seed)
    s = session_from_frame(table, path=f"flexure-{seed}")
    model = Model("euler", PARAMS)
    proc = parse_process(list(sc.process))
    lp = joint._labelled_problem([s], model, {}, None, 60.0, proc)
    chunk = joint.process_chunk_size(lp)
    crlb = _crlb(lp, truth, sc.sigma_arcsec, chunk)
    want = {p: float(truth["params_constant"][p]) for p in PARAMS}
    rows: list[dict] = []
    t0 = time.perf_counter()
    fgp = joint.solve_process(s, model, proc)
    t1 = time.perf_counter()
    fgc = factors.solve(s, model)
    t2 = time.perf_counter()
    ekf = kalman_ref.ekf(s, model)
    t3 = time.perf_counter()
    paper = kalman_ref.paper_pipeline(s)
    t4 = time.perf_counter()
    runs = (
        ("factor_graph_process", fgp, t1 - t0),
        ("factor_graph_constant", fgc, t2 - t1),
        ("ekf", ekf, t3 - t2),
    )
    for method, est, dt in runs:
        rows += _constant_rows(seed, method, est, want, crlb, dt)
    for name, v in paper.params_arcsec().items():
        if name not in want:
            continue  # droll, dpitch: zero in this preset's truth, not fitted by the others
        rows.append(
            {
                "seed": seed, "method": "kalman_paper", "param": name, "truth": want[name],
                "estimate": v["value"], "sigma": np.nan, "crlb": crlb[name],
                "status": v["status"], "time_s": t4 - t3,
            }
        )  # fmt: skip
    # the tracks: z of the process fit at every knot; the constant fit's error there
    for name in TILTS:
        rec = fgp.info["process"][name]
        tr = truth["series"][name]
        t = np.array([p["t_s"] for p in rec["series"]])
        val = np.array([p["value"] for p in rec["series"]])
        sd = np.array([p["sigma"] for p in rec["series"]])
        true = np.interp(t, tr["t_s"], tr["value"])
        z = (val - true) / sd
        const = fgc.params_arcsec()[name]["value"]
        rows.append(
            {
                "seed": seed,
                "method": "track",
                "param": name,
                "z_rms": float(np.sqrt(np.mean(z**2))),
                "track_rmse": float(np.sqrt(np.mean((val - true) ** 2))),
                "constant_fit_track_rmse": float(np.sqrt(np.mean((const - true) ** 2))),
                "knots": int(t.size),
            }
        )
    rows += _resonance_rows(seed, sc, s, fgc, model)
    if auto:
        rows += _auto_rows(seed, s, model, fgc, truth, want, crlb)
    return rows


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    """Per method and parameter: bias, RMSE, mean CRLB, RMSE/CRLB, mean reported sigma, the
    share determined; per tilt: the tracks' z RMS (over every knot of every trial) and the
    track RMSE of the process fit and of the constant fit."""
    out = []
    est = df[~df["method"].isin(["track", "check", "hyperparameter (auto)"])]
    for (method, param), g in est.groupby(["method", "param"], sort=False):
        err = g["estimate"].astype(float) - g["truth"].astype(float)
        crlb = g["crlb"].astype(float)
        q = (err / crlb) ** 2
        ratio = float(np.sqrt(np.mean(q)))
        out.append(
            {
                "method": method,
                "param": param,
                "trials": int(len(g)),
                "bias": float(err.mean()),
                "rmse": float(np.sqrt(np.mean(err**2))),
                "crlb": float(crlb.mean()),
                "rmse_over_crlb": ratio,
                "se": float(np.std(q, ddof=1) / (2.0 * ratio * math.sqrt(len(g)))),
                "mean_sigma": float(g["sigma"].astype(float).mean()),
                "determined": float(np.mean(g["status"] != "undetermined")),
            }
        )
    hyper = df[df["method"] == "hyperparameter (auto)"]
    for param, g in hyper.groupby("param", sort=False):
        r = g["ratio"].astype(float)
        share = float(np.mean((r >= 0.5) & (r <= 2.0)))
        out.append(
            {
                "method": "hyperparameter (auto)",
                "param": param,
                "trials": int(len(g)),
                "truth": float(g["truth"].iloc[0]),
                "median_ratio": float(np.median(r)),
                "within_factor_2": share,
                "se": math.sqrt(share * (1.0 - share) / len(g)),
                "covered_95": float(g["covered"].astype(float).mean()),
                "mean_sigma_ln": float(g["sigma_ln"].astype(float).mean()),
                "rms_ln_ratio": float(np.sqrt(np.mean(np.log(r) ** 2))),
            }
        )
    for param, g in df[df["method"] == "check"].groupby("param", sort=False):
        rate = float(g["fired"].astype(float).mean())
        out.append(
            {
                "method": "check",
                "param": param,
                "trials": int(len(g)),
                "fired": rate,
                "se": math.sqrt(max(rate * (1.0 - rate), 0.25 / len(g)) / len(g)),
            }
        )
    tracks = df[df["method"] == "track"]
    for param, g in tracks.groupby("param", sort=False):
        w = g["knots"].astype(float)
        out.append(
            {
                "method": "track (process fit)",
                "param": param,
                "z_rms": float(np.sqrt(np.sum(w * g["z_rms"].astype(float) ** 2) / w.sum())),
                "track_rmse": float(np.sqrt(np.mean(g["track_rmse"].astype(float) ** 2))),
                "constant_fit_track_rmse": float(
                    np.sqrt(np.mean(g["constant_fit_track_rmse"].astype(float) ** 2))
                ),
            }
        )
    return pd.DataFrame(out)


def targets(summary: pd.DataFrame) -> list[runner.Target]:
    fg = summary[summary["method"] == "factor_graph_process"]
    out = [
        runner.Target(f"process fit RMSE/CRLB, {r.param}", r.rmse_over_crlb, "<=", TARGET_RATIO)
        for r in fg.itertuples()
        if r.determined == 1.0
    ]
    for r in summary[summary["method"] == "track (process fit)"].itertuples():
        out.append(runner.Target(f"track z RMS, {r.param}", r.z_rms, ">=", TARGET_Z[0]))
        out.append(runner.Target(f"track z RMS, {r.param}", r.z_rms, "<=", TARGET_Z[1]))
    for r in summary[summary["method"] == "hyperparameter (auto)"].itertuples():
        out.append(
            runner.Target(f"auto {r.param} within a factor 2 (share)", r.within_factor_2, ">=",
                          TARGET_FACTOR2)
        )  # fmt: skip
    for r in summary[summary["method"] == "check"].itertuples():
        white = "white" in r.param
        out.append(
            runner.Target(r.param, r.fired, "<=" if white else ">=",
                          TARGET_FALSE_ALARM if white else TARGET_DETECTION)
        )  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    runner.add_runner_arguments(p, trials=30)
    p.add_argument("--n", type=int, default=1500, help="sightings per session (default 1500)")
    p.add_argument(
        "--auto-trials", type=int, default=20,
        help="sessions (the first ones) also fitted with gm2:auto hyperparameters (default 20)",
    )  # fmt: skip
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    seeds = runner.trial_seeds(args.seed, args.trials)
    res = runner.run_trials(
        trial,
        [{"seed": s, "n": args.n, "auto": i < args.auto_trials} for i, s in enumerate(seeds)],
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        desc="flexure",
    )
    df = runner.rows_frame(res)
    summary = summarize(df)
    tg = targets(summary)
    elapsed = time.perf_counter() - t0
    times = df[df["time_s"].notna()].groupby("method")["time_s"].median()
    sc = simulate.preset("flexure", n=args.n)
    notes = [
        f"{args.trials} sessions of the `flexure` preset, {args.n} sightings each (10 Hz, roll "
        f"6 deg in 8 s), {sc.sigma_arcsec:g} arcsec noise; processes: "
        + "; ".join(sc.process)
        + ". Values in arcsec. CRLB: the constants' Bayesian bound of the process model at the "
        "truth. `factor_graph_process`: the hyperparameters given at their true values; "
        f"`factor_graph_auto` (the first {min(args.auto_trials, args.trials)} sessions): "
        "`gm2:auto`, fitted by restricted maximum likelihood, then the process fit at them; "
        "`hyperparameter (auto)` rows: median ratio fitted/true, the share within a factor 2, "
        "the share of 95 % intervals (the likelihood's curvature) holding the truth, the mean "
        "sd of ln and the RMS of ln(fitted/true). `se`: the standard error of the row's ratio "
        "or share. `check` rows: the share of sessions where the resonance check fails, on the "
        "flexure sessions' constant fits (detection) and on the same sessions simulated without "
        "the processes (white: false alarms; a joint run tests each (session, instrument) group "
        "alike). `factor_graph_constant`, `ekf` and `kalman_paper` fit constants: their rows show "
        "what ignoring the flexure costs (RMSE against the same CRLB; their sigmas do not count "
        "the process). Track rows: z RMS over every knot (value - truth) / sigma of the process "
        "fit; track_rmse its RMS error, constant_fit_track_rmse the constant fit's error against "
        "the true track.",
        "",
        "Median run time per session (s): " + ", ".join(f"{m} {t:.2f}" for m, t in times.items()),
    ]
    runner.write_results(
        "flexure",
        df,
        summary,
        title="Dynamic flexure: gm2 tilts fitted as processes, as constants, by the filters",
        out_dir=args.out_dir,
        targets=tg,
        notes=notes,
        elapsed_s=elapsed,
    )
    print(runner.markdown_table(summary, digits=3))
    runner.print_targets(tg)
    return 0 if all(t.met for t in tg) else 1


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
