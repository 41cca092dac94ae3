"""The INS time delay ``latency`` (issue 23): Monte Carlo on rolling-ship sessions.

Each trial simulates the ``latency`` preset (a ship rolling 6 deg in 8 s, pitch 2 deg in 6 s,
yaw 1 deg, at 10 Hz, 8 fixed directions on four headings, 3 arcsec noise) with the INS output
5 ms late, and the same session (same seed) with no delay. On the delayed session:

* the factor graph (``factors.solve``, Huber) and the EKF (``kalman_ref.ekf``) with ``latency``
  among the parameters: the estimates against the truth and against the Cramer-Rao bound at the
  truth (``plan.crlb``: the information of that session's geometry at the true values, with the
  simulated noise); score RMSE/CRLB = the RMS over the trials of (estimate - truth) / CRLB;
* the paper's pipeline (``kalman_ref.paper_pipeline``), which has no delay term: how far off it
  is (its INS offsets only);
* the factor graph without ``latency``: does the latency check (``checks.check_latency``) fire?

On the session without a delay, the factor graph without ``latency``: the check's false alarms.

The fitted terms are those the geometry determines: the default euler set without
``tilt_stbd`` (a roll offset and a starboard tilt are one rotation whatever the ship does), so
``droll`` carries ``droll - tilt_stbd`` (its truth is that difference).

Run:   python -m benchmarks.latency [--trials 100] [--n 1000] [--workers 2]
Writes benchmarks/results/latency.{csv,json,md}.
       python -m benchmarks.latency --sweep    (noise-free, 5-50 ms: the delay step's
Writes benchmarks/results/latency_sweep.{csv,md}.   truncation, second order against first)
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import session_from_frame

from inscal_fg import checks, factors, kalman_ref, plan, simulate

from . import runner

PARAMS = ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h", "latency")
"""The determined terms of the preset's geometry, and the delay."""
LATENCY_MS = 5.0
TARGET_RATIO = 1.1
TARGET_DETECTION = 0.95
TARGET_FALSE_ALARM = 0.02


def _truth(truth: dict) -> dict[str, float]:
    p = dict(truth["params"])
    p["droll"] = p["droll"] - p.get("tilt_stbd", 0.0)  # what droll carries without tilt_stbd
    return p


def _session(seed: int, n: int, latency_ms: float):
    base = simulate.preset("latency")
    sc = simulate.preset("latency", n=n, params_arcsec={**base.params_arcsec,
                                                        "latency": latency_ms})  # fmt: skip
    table, truth = simulate.simulate(sc, seed)
    return session_from_frame(table), truth, sc


def trial(seed: int, n: int) -> list[dict]:
    """One delayed session and its delay-free twin: every estimate's error, the CRLB, the
    check's decisions, the run times."""
    rows: list[dict] = []
    s, truth, sc = _session(seed, n, LATENCY_MS)
    want = _truth(truth)
    model = Model("euler", PARAMS)
    x_true = np.array([want[p] for p in PARAMS]) * ARCSEC
    crlb, _, _ = plan.crlb(s, model, x_true, sigma_arcsec=sc.sigma_arcsec)
    t0 = time.perf_counter()
    fg = factors.solve(s, model)
    t1 = time.perf_counter()
    ekf = kalman_ref.ekf(s, model)
    t2 = time.perf_counter()
    paper = kalman_ref.paper_pipeline(s)
    t3 = time.perf_counter()
    for method, est, dt in (("factor_graph", fg, t1 - t0), ("ekf", ekf, t2 - t1)):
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
        rows.append(
            {
                "seed": seed,
                "method": "kalman_paper",
                "param": name,
                "truth": want[name],
                "estimate": v["value"],
                "sigma": np.nan,
                "crlb": crlb.get(name, np.nan),
                "status": v["status"],
                "time_s": t3 - t2,
            }
        )
    # the check: latency left out, on the delayed session and on its delay-free twin
    without = Model("euler", PARAMS[:-1])
    for label, sess in (("delayed", s), ("no_delay", _session(seed, n, 0.0)[0])):
        est = factors.solve(sess, without)
        c = checks.check_latency(sess, checks.fit_residuals(sess, est), without)
        rows.append(
            {
                "seed": seed,
                "method": "check_latency",
                "param": label,
                "status": c.status,
                "estimate": c.statistic.get("delay_ms", np.nan),
                "sigma": c.statistic.get("sigma_ms", np.nan),
                "z": c.statistic.get("z", np.nan),
            }
        )
    return rows


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    """Per method and parameter: bias, RMSE, mean CRLB, RMSE/CRLB (RMS of error / CRLB), the
    mean reported sigma, the share of trials that call it determined."""
    est = df[df["method"] != "check_latency"]
    out = []
    for (method, param), g in est.groupby(["method", "param"], sort=False):
        err = g["estimate"].astype(float) - g["truth"].astype(float)
        crlb = g["crlb"].astype(float)
        out.append(
            {
                "method": method,
                "param": param,
                "unit": "ms" if param == "latency" else "arcsec",
                "bias": float(err.mean()),
                "rmse": float(np.sqrt(np.mean(err**2))),
                "crlb": float(crlb.mean()),
                "rmse_over_crlb": float(np.sqrt(np.mean((err / crlb) ** 2))),
                "mean_sigma": float(g["sigma"].astype(float).mean()),
                "determined": float(np.mean(g["status"] != "undetermined")),
            }
        )
    return pd.DataFrame(out)


def check_rates(df: pd.DataFrame) -> dict[str, dict[str, float]]:
    ck = df[df["method"] == "check_latency"]
    out = {}
    for label, g in ck.groupby("param"):
        out[label] = {
            "trials": len(g),
            "failed": int((g["status"] == "failed").sum()),
            "rate": float(np.mean(g["status"] == "failed")),
        }
    return out


def targets(summary: pd.DataFrame, rates: dict) -> list[runner.Target]:
    fg = summary[summary["method"] == "factor_graph"]
    out = [
        runner.Target(f"factor graph RMSE/CRLB, {r.param}", r.rmse_over_crlb, "<=", TARGET_RATIO)
        for r in fg.itertuples()
        if r.determined == 1.0
    ]
    if "delayed" in rates:
        out.append(
            runner.Target(
                "latency check fires, 5 ms delay left out",
                rates["delayed"]["rate"],
                ">=",
                TARGET_DETECTION,
            )  # fmt: skip
        )
    if "no_delay" in rates:
        out.append(
            runner.Target(
                "latency check false alarms, no delay",
                rates["no_delay"]["rate"],
                "<=",
                TARGET_FALSE_ALARM,
            )  # fmt: skip
        )
    return out


SWEEP_MS = (5.0, 20.0, 35.0, 50.0)
"""The delays of ``--sweep``."""


def sweep_row(latency_ms: float, n: int, order: int, seed: int = 1) -> dict:
    """One noise-free session of the preset with a delay of ``latency_ms``, fitted (no robust
    kernel) with the delay carried to the sighting's time to second order (the model's) or,
    ``order`` 1, with the first-order step alone (the rates without their derivatives): the
    worst error of the other terms (arcsec) and the delay's (ms)."""
    base = simulate.preset("latency").params_arcsec
    sc = simulate.preset("latency", n=n, sigma_arcsec=1e-6,
                         params_arcsec={**base, "latency": latency_ms})  # fmt: skip
    table, truth = simulate.simulate(sc, seed)
    s = session_from_frame(table)
    if order == 1:  # the rates alone: frames.delayed_attitude's first-order step
        s.latency_rates = lambda model, fixed: s.attitude_rates()
    est = factors.solve(s, Model("euler", PARAMS), robust="none")
    want = _truth(truth)
    p = est.params_arcsec()
    err = {k: p[k]["value"] - want[k] for k in PARAMS}
    worst = max((k for k in PARAMS if k != "latency"), key=lambda k: abs(err[k]))
    return {
        "latency_ms": latency_ms,
        "order": order,
        "worst_term": worst,
        "worst_error_arcsec": abs(err[worst]),
        "latency_error_ms": err["latency"],
    }


def sweep(args) -> int:
    """``--sweep``: the model's second-order delay step against the first-order one on
    noise-free sessions (the truncation error alone)."""
    t0 = time.perf_counter()
    rows = [sweep_row(ms, args.n, order) for ms in SWEEP_MS for order in (2, 1)]
    df = pd.DataFrame(rows)
    wide = df.pivot(index="latency_ms", columns="order", values="worst_error_arcsec")
    summary = pd.DataFrame({
        "latency_ms": wide.index,
        "worst_error_arcsec_second_order": wide[2].to_numpy(),
        "worst_error_arcsec_first_order": wide[1].to_numpy(),
        "ratio_first_over_second": (wide[1] / wide[2]).to_numpy(),
    })  # fmt: skip
    runner.write_results(
        "latency_sweep",
        df,
        summary,
        title="INS time delay: truncation error of the delay step, second order against first",
        out_dir=args.out_dir,
        notes=[
            f"Noise-free sessions of the `latency` preset ({args.n} sightings, roll 6 deg in "
            "8 s), exact attitude at t_s - latency; factor graph without a robust kernel; the "
            "worst error over " + " ".join(PARAMS[:-1]) + " (arcsec; droll carries droll - "
            "tilt_stbd). Second order: the model (frames.delayed_attitude with "
            "Session.latency_rates); first order: the rates alone, as before."
        ],
        elapsed_s=time.perf_counter() - t0,
    )
    print(runner.markdown_table(summary, digits=3))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    runner.add_runner_arguments(p, trials=100)
    p.add_argument("--n", type=int, default=1000, help="sightings per session (default 1000)")
    p.add_argument("--sweep", action="store_true",
                   help="noise-free sessions at 5, 20, 35, 50 ms: the second-order delay step "
                   "against the first-order one (writes latency_sweep.md/.csv)")  # fmt: skip
    args = p.parse_args(argv)
    if args.sweep:
        return sweep(args)
    t0 = time.perf_counter()
    seeds = runner.trial_seeds(args.seed, args.trials)
    res = runner.run_trials(
        trial,
        [{"seed": s, "n": args.n} for s in seeds],
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        desc="latency",
    )
    df = runner.rows_frame(res)
    summary = summarize(df)
    rates = check_rates(df)
    tg = targets(summary, rates)
    elapsed = time.perf_counter() - t0
    times = df[df["method"] != "check_latency"].groupby("method")["time_s"].median()
    notes = [
        f"{args.trials} sessions of the `latency` preset, {args.n} sightings each (10 Hz, roll "
        f"6 deg in 8 s), true delay {LATENCY_MS:g} ms, 3 arcsec noise. Values in arcsec, latency "
        "in ms. CRLB: plan.crlb at the truth on each session's geometry. `kalman_paper` has no "
        "delay term and fits the INS offsets only (the theodolite taken as calibrated): its "
        "errors show what ignoring the delay (and the theodolite) costs.",
        "",
        "Latency check (checks.check_latency, the factor graph without latency): "
        + "; ".join(f"{k}: {v['failed']}/{v['trials']} failed" for k, v in rates.items()),
        "",
        "Median run time per session (s): " + ", ".join(f"{m} {t:.2f}" for m, t in times.items()),
    ]
    runner.write_results(
        "latency",
        df,
        summary,
        title="INS time delay: latency estimated by the factor graph, the EKF and the paper",
        out_dir=args.out_dir,
        targets=tg,
        notes=notes,
        elapsed_s=elapsed,
    )
    doc = {
        "command": runner.command_line(),
        "trials": args.trials,
        "n": args.n,
        "latency_ms": LATENCY_MS,
        "summary": summary.to_dict(orient="records"),
        "check": rates,
        "targets": [
            {"name": t.name, "value": t.value, "op": t.op, "limit": t.limit, "met": t.met}
            for t in tg
        ],
        "elapsed_s": elapsed,
    }
    path = args.out_dir / "latency.json"
    path.write_text(json.dumps(doc, indent=1, default=lambda v: None if v != v else v) + "\n")
    print(runner.markdown_table(summary, digits=3))
    print("check:", json.dumps(rates))
    runner.print_targets(tg)
    return 0 if all(t.met for t in tg) else 1


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
