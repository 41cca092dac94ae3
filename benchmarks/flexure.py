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
  INS offsets only, the theodolite taken as calibrated).

The CRLB of the constants is the Bayesian one of the process model (the process is random):
the constants' block of the inverse of the information of the sightings (at the true noise,
linearized at the truth) plus the processes' prior factors. RMSE/CRLB = RMS over the trials of
(estimate - truth) / CRLB; for the constant fit and the filters it shows how far off the wrong
model is (the same CRLB). The hyperparameters are given, not fitted (``auto`` is not done).

The fitted terms: ``dheading tilt_bow tilt_stbd c b g h`` (the preset's INS level is aligned:
a roll offset is one rotation with a starboard tilt on any geometry, a pitch offset nearly one
with a bow tilt on this one).

Run:   python -m benchmarks.flexure [--trials 30] [--n 1500] [--workers 1]
Writes benchmarks/results/flexure.{csv,md}.
"""

from __future__ import annotations

import argparse
import sys
import time

import gtsam
import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.process import parse_process
from inscal_fg.session import session_from_frame

from inscal_fg import factors, joint, kalman_ref, simulate

from . import runner

PARAMS = ("dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")
TILTS = ("tilt_bow", "tilt_stbd")
TARGET_RATIO = 1.2
TARGET_Z = (0.8, 1.25)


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


def trial(seed: int, n: int) -> list[dict]:
    """One flexure session: every estimate's error, the CRLB, the track z, the run times."""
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
        pa = est.params_arcsec()
        for name in PARAMS:
            rows.append(
                {
                    "seed": seed,
                    "method": method,
                    "param": name,
                    "truth": want[name],
                    "estimate": pa[name]["value"],
                    "sigma": pa[name]["sigma"],
                    "crlb": crlb[name],
                    "status": pa[name]["status"],
                    "time_s": dt,
                }
            )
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
    return rows


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    """Per method and parameter: bias, RMSE, mean CRLB, RMSE/CRLB, mean reported sigma, the
    share determined; per tilt: the tracks' z RMS (over every knot of every trial) and the
    track RMSE of the process fit and of the constant fit."""
    out = []
    est = df[df["method"] != "track"]
    for (method, param), g in est.groupby(["method", "param"], sort=False):
        err = g["estimate"].astype(float) - g["truth"].astype(float)
        crlb = g["crlb"].astype(float)
        out.append(
            {
                "method": method,
                "param": param,
                "bias": float(err.mean()),
                "rmse": float(np.sqrt(np.mean(err**2))),
                "crlb": float(crlb.mean()),
                "rmse_over_crlb": float(np.sqrt(np.mean((err / crlb) ** 2))),
                "mean_sigma": float(g["sigma"].astype(float).mean()),
                "determined": float(np.mean(g["status"] != "undetermined")),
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
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    runner.add_runner_arguments(p, trials=30)
    p.add_argument("--n", type=int, default=1500, help="sightings per session (default 1500)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    seeds = runner.trial_seeds(args.seed, args.trials)
    res = runner.run_trials(
        trial,
        [{"seed": s, "n": args.n} for s in seeds],
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        desc="flexure",
    )
    df = runner.rows_frame(res)
    summary = summarize(df)
    tg = targets(summary)
    elapsed = time.perf_counter() - t0
    times = df[df["method"] != "track"].groupby("method")["time_s"].median()
    sc = simulate.preset("flexure", n=args.n)
    notes = [
        f"{args.trials} sessions of the `flexure` preset, {args.n} sightings each (10 Hz, roll "
        f"6 deg in 8 s), {sc.sigma_arcsec:g} arcsec noise; processes: "
        + "; ".join(sc.process)
        + ". Values in arcsec. CRLB: the constants' Bayesian bound of the process model at the "
        "truth. The hyperparameters are given at their true values (fitting them, `auto`, is not "
        "done). `factor_graph_constant`, `ekf` and `kalman_paper` fit constants: their rows show "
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
