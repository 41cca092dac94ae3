"""Two instruments, two nights: the joint factor graph against the joint Cramér-Rao bound.

For each trial: simulate the ``two-nights`` ship preset (inscal_fg.simulate.simulate_ship: two
theodolites T1, T2 sighting every star at the same times, INS biases changed between the
nights, level INS model, 3 arcsec noise; per-trial seed), then solve with inscal_fg.joint

* ``joint``: both nights in one graph (INS terms per night, instrument terms shared: 18
  labelled parameters), and
* ``night1`` / ``night2``: each night alone (both instruments, 15 parameters),

all with the default robust solve (Huber, rejection, least-squares refit). Each label's error
is scored against the truth and the CRLB of that plan at the truth
(``inscal_fg.joint.joint_information`` with the simulated noise: ``sqrt(diag(F^-1))``).

Per configuration and label the summary gives the RMSE, the CRLB, the efficiency RMSE / CRLB
(1 = efficient; ``eff_pm95``: the 95 % sampling half-width of that ratio for this many trials),
the mean reported sigma over the empirical spread, the fraction of trials with
``|error| <= 3 sigma`` (reported sigma), and for the shared terms the mean ratio of the joint
reported sigma to each night's against the CRLB's ratio.

    python -m benchmarks.joint_monte_carlo --trials 100 --workers 1
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import session_from_frame

from inscal_fg import joint
from inscal_fg import simulate as sim

from . import runner

MODEL = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"))
PRESET = "two-nights"


def _truth(plan: joint.Plan, truths: list[dict]) -> dict[str, float]:
    out = {}
    for label, (base, inst, m) in zip(plan.names, plan.parts, strict=True):
        out[label] = float(truths[(m or 1) - 1]["params"][joint.make_label(base, inst, None)])
    return out


def joint_trial(seed: int, trial: int, n: int) -> list[dict]:
    """One trial: the three configurations, one row per (configuration, label)."""
    nights = sim.simulate_ship(PRESET, seed, n=n)
    sessions = [session_from_frame(t, path=f"night{m + 1}") for m, (t, _) in enumerate(nights)]
    truths = [t for _, t in nights]
    sigma = float(truths[0]["sigma_arcsec"])
    rows = []
    for config, ss, tt in (
        ("night1", sessions[:1], truths[:1]),
        ("night2", sessions[1:], truths[1:]),
        ("joint", sessions, truths),
    ):
        plan = joint.plan_params(ss, MODEL)
        truth = _truth(plan, tt)
        _, F = joint.joint_information(
            ss, MODEL, {k: v * ARCSEC for k, v in truth.items()}, sigma_arcsec=sigma
        )
        crlb = np.sqrt(np.diag(np.linalg.inv(F))) / ARCSEC
        t0 = time.perf_counter()
        est = joint.solve_joint(ss, MODEL)
        dt = time.perf_counter() - t0
        sig = est.sigma_arcsec()
        for q, label in enumerate(est.names):
            base, inst, m = plan.parts[q]
            # the label in the joint scheme, so a night's rows line up with the joint's
            night_ins = config != "joint" and base in MODEL.params[:3]
            key = joint.make_label(base, inst, int(config[-1])) if night_ins else label
            rows.append(
                {
                    "trial": trial,
                    "seed": seed,
                    "config": config,
                    "label": key,
                    "status": est.identifiability["status"][label],
                    "estimate": float(est.x[q] / ARCSEC),
                    "sigma": float(sig[q]),
                    "truth": truth[label],
                    "crlb": float(crlb[q]),
                    "s0": est.s0,
                    "n_sightings": est.info["n_sightings"],
                    "n_used": est.info["n_used"],
                    "time_s": dt,
                }
            )
    return rows


def summarize(rows: pd.DataFrame) -> pd.DataFrame:
    """Per configuration and label: RMSE, CRLB, efficiency, sigma/spread, 3-sigma coverage."""
    out = []
    for (config, label), g in rows.groupby(["config", "label"], sort=False):
        err = g["estimate"] - g["truth"]
        n = len(g)
        rmse = float(np.sqrt(np.mean(err**2)))
        crlb = float(np.sqrt(np.mean(g["crlb"] ** 2)))
        spread = float(np.std(err, ddof=1)) if n > 1 else np.nan
        out.append(
            {
                "config": config,
                "label": label,
                "trials": n,
                "determined": float(np.mean(g["status"] != "undetermined")),
                "rmse": rmse,
                "crlb": crlb,
                "efficiency": rmse / crlb,
                "eff_pm95": 1.96 / np.sqrt(2.0 * n),
                "sigma/spread": float(np.mean(g["sigma"])) / spread,
                "within_3sigma": float(np.mean(np.abs(err) <= 3.0 * g["sigma"])),
            }
        )
    return pd.DataFrame(out)


def shrink(rows: pd.DataFrame) -> pd.DataFrame:
    """Shared labels: mean joint reported sigma / each night's, against the CRLB ratio."""
    j = rows[rows["config"] == "joint"].set_index(["trial", "label"])
    out = []
    for night in ("night1", "night2"):
        g = rows[rows["config"] == night].set_index(["trial", "label"])
        both = j.join(g, lsuffix="_j", rsuffix="_n", how="inner")
        for label, h in both.groupby(level="label", sort=False):
            if "#" in label:
                continue  # a night's own INS term: not shared
            out.append(
                {
                    "label": label,
                    "against": night,
                    "sigma_ratio": float(np.mean(h["sigma_j"] / h["sigma_n"])),
                    "crlb_ratio": float(np.mean(h["crlb_j"] / h["crlb_n"])),
                }
            )
    df = pd.DataFrame(out)
    df["ratio/predicted"] = df["sigma_ratio"] / df["crlb_ratio"]
    return df


def targets(summary: pd.DataFrame, sh: pd.DataFrame) -> list[runner.Target]:
    j = summary[summary["config"] == "joint"]
    worst = j.loc[j["efficiency"].idxmax()]
    cover = j.loc[j["within_3sigma"].idxmin()]
    dev = (sh["ratio/predicted"] - 1.0).abs()
    w = sh.loc[dev.idxmax()]
    return [
        runner.Target(
            "joint: every label determined in every trial (worst "
            f"{j.loc[j['determined'].idxmin(), 'label']})",
            float(j["determined"].min()),
            ">=",
            1.0,
        ),
        runner.Target(
            f"joint efficiency RMSE/CRLB, worst label ({worst['label']}, +-{worst['eff_pm95']:.3f} "
            "at 95%)",
            float(worst["efficiency"]),
            "<=",
            1.0 + float(worst["eff_pm95"]) + 0.05,
        ),
        runner.Target(
            f"joint: fraction of trials within 3 reported sigma, worst label ({cover['label']})",
            float(cover["within_3sigma"]),
            ">=",
            0.97,
        ),
        runner.Target(
            "shared terms: joint sigma / one night's sigma against the CRLB's ratio, worst "
            f"|ratio - 1| ({w['label']} vs {w['against']})",
            float(dev.max()),
            "<=",
            0.03,
        ),
        runner.Target(
            "shared terms: largest joint sigma / one night's sigma",
            float(sh["sigma_ratio"].max()),
            "<=",
            0.9,
        ),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    runner.add_runner_arguments(parser, trials=100)
    parser.add_argument("--n", type=int, default=1200, help="sightings per instrument and night")
    parser.add_argument("--name", default="joint_monte_carlo")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    seeds = runner.trial_seeds(args.seed + 14, args.trials)
    tasks = [{"seed": s % (2**31), "trial": i, "n": args.n} for i, s in enumerate(seeds)]
    results = runner.run_trials(
        joint_trial,
        tasks,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        desc="joint",
    )
    rows = runner.rows_frame(results)
    summary = summarize(rows)
    sh = shrink(rows)
    tg = targets(summary, sh)
    elapsed = time.perf_counter() - t0
    print(summary.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print()
    print(sh.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    runner.print_targets(tg)
    notes = [
        f"Preset `{PRESET}` ({args.n} sightings per instrument and night, two instruments, two "
        "nights), level INS model, parameters eps_n eps_e eps_d tilt_bow tilt_stbd c b g h; "
        "labels as in docs/joint.md (`eps_n#2`: night 2's INS term, `c@T1`: T1's collimation, "
        "shared by the nights in `joint`). CRLB: the Fisher information of the plan at the "
        "truth with the simulated 3 arcsec noise.",
        "",
        "Shared terms, joint reported sigma over one night's (mean over trials) against the "
        "CRLB's ratio:",
        "",
        runner.markdown_table(sh),
    ]
    runner.write_results(
        args.name,
        rows,
        summary,
        title="Two instruments, two nights: joint factor graph against the joint CRLB",
        out_dir=args.out_dir,
        targets=tg,
        notes=notes,
        elapsed_s=elapsed,
    )
    sh.to_csv(args.out_dir / f"{args.name}_shrink.csv", index=False)
    print(f"\nwrote {args.out_dir}/{args.name}.(csv|md) ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
