"""The paper's Tables 3 and 4 through the simulator and the paper's pipeline, beside the paper.

Table 3 (paper section 3.3): a star at A = 0, E = 40 deg; the ship rolls 8 sin(w1 t) and pitches
(the text extraction reads "20 sin(w2 t)"); offsets droll = 50, dpitch = 100 arcsec on the
reported roll and pitch; noise added to the readings; the 2-state filter with dynamic noise
Sw = 0.082 deg and observation noise Sr = 0.027 deg; 500-1000 sightings a run, the filtered
deviations averaged. Four rows of roll/pitch (it reports the *correction*, hence its minus
sign), mean -49.452604 / -99.228971, calibration errors 0.547 and 0.771 arcsec.
Table 4: with the level corrected by the first calibration, the heading with Sw = 0.0015 deg,
Sr = 0.082 deg from 2000 sightings: 2.006746 (the paper does not state the true heading offset;
the simulator's ``paper-heading`` preset takes 2 arcsec).

One direction alone cannot separate roll from pitch (section 2.3 needs two or more azimuths), so
a "run" here is the simulator's ``paper`` preset: four passes of 750 sightings at 10 Hz on
headings 0, 90, 180, 270 deg (deck azimuths 0, 270, 180, 90), and the four rows of Table 3 are
four such runs (seeds 1-4). What the paper leaves open is stated and varied below: the noise it
added, the pitch amplitude (20 or 2 deg: the degree sign may be lost in the extraction), the
sampling interval T (which scales Sw's effect), Sw and Sr themselves, the unit of P0 = I,
sightings per pass, the headings, a burn-in, smoothing -- each over ``--trials`` seeded runs.

Run:  .venv/bin/python benchmarks/paper_tables_3_4.py [--trials 20] [--quick]
Writes benchmarks/results/paper_tables_3_4.csv (every run) and .md (the tables) and prints them.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from inscal_fg.frames import Model  # noqa: E402
from inscal_fg.session import session_from_frame  # noqa: E402

from benchmarks.runner import markdown_table, write_results  # noqa: E402
from inscal_fg import kalman_ref as kr  # noqa: E402
from inscal_fg import simulate  # noqa: E402

PAPER_T3 = [
    (-48.833298, -98.972244),
    (-49.530036, -99.668981),
    (-49.723541, -99.137329),
    (-49.723541, -99.137329),
]
PAPER_T3_MEAN = (-49.452604, -99.228971)
PAPER_T3_ERR = (0.547396, 0.771029)
PAPER_T4 = 2.006746
TRUTH_T3 = {"droll": 50.0, "dpitch": 100.0}
TRUTH_T4 = 2.0


@dataclass(frozen=True)
class Variant:
    """One setting of Table 3's study: simulator overrides and pipeline options."""

    key: str
    what: str
    sim: dict[str, Any] = field(default_factory=dict)
    pipe: dict[str, Any] = field(default_factory=dict)


VARIANTS = [
    Variant("baseline", "simulator 'paper' preset: 10\" noise, pitch 20 deg, 10 Hz, 750/pass"),
    Variant("noise_1", 'reading noise 1"', sim={"sigma_arcsec": 1.0}),
    Variant("noise_30", 'reading noise 30"', sim={"sigma_arcsec": 30.0}),
    Variant(
        "noise_97", "reading noise 97\" = the filter's Sr (0.027 deg)", sim={"sigma_arcsec": 97.2}
    ),
    Variant(
        "pitch_2",
        "pitch amplitude 2 deg (the other reading of the text)",
        sim={"pitch_amp_deg": (2.0,)},
    ),
    Variant(
        "level_ship", "no roll or pitch", sim={"roll_amp_deg": (0.0,), "pitch_amp_deg": (0.0,)}
    ),
    Variant(
        "rate_1hz",
        "1 Hz sampling (T = 1 s), same 750 sightings a pass",
        sim={"rate_hz": 1.0, "pass_duration_s": 750.0},
    ),
    Variant(
        "rate_50hz",
        "50 Hz sampling (T = 0.02 s), same 750 sightings a pass",
        sim={"rate_hz": 50.0, "pass_duration_s": 15.0},
    ),
    Variant(
        "pass_125", "125 sightings a pass (500 a run)", sim={"n": 500, "pass_duration_s": 12.5}
    ),
    Variant(
        "pass_250", "250 sightings a pass (1000 a run)", sim={"n": 1000, "pass_duration_s": 25.0}
    ),
    Variant(
        "sw_small",
        "level Sw = 0.0082 deg (10x smaller)",
        pipe={"level": kr.ChannelSettings(0.0082, 0.027)},
    ),
    Variant(
        "sw_large",
        "level Sw = 0.82 deg (10x larger)",
        pipe={"level": kr.ChannelSettings(0.82, 0.027)},
    ),
    Variant(
        "sr_matched",
        'level Sr = 10" (= the noise)',
        pipe={"level": kr.ChannelSettings(0.082, 10 / 3600)},
    ),
    Variant("p0_rad", "P0 = I rad^2", pipe={"p0_unit": "rad"}),
    Variant("p0_arcsec", "P0 = I arcsec^2", pipe={"p0_unit": "arcsec"}),
    Variant(
        "burn_in", "first 50 filtered values of a pass left out of its mean", pipe={"burn_in": 50}
    ),
    Variant("rts", "RTS-smoothed deviations (filterpy)", pipe={"implementation": "rts"}),
    Variant("headings_2", "two headings only, 0 and 90 deg", sim={"heading_deg": (0.0, 90.0)}),
    Variant(
        "headings_diag",
        "headings 45, 135, 225, 315 deg",
        sim={"heading_deg": (45.0, 135.0, 225.0, 315.0)},
    ),
    Variant(
        "headings_0_180",
        "headings 0 and 180 deg: roll not observable",
        sim={"heading_deg": (0.0, 180.0)},
    ),
]


def _session(preset: str, seed: int, **overrides: Any):
    table, truth = simulate.simulate(simulate.preset(preset, **overrides), seed=seed)
    return session_from_frame(table), truth


def _paper_level(session, **pipe) -> tuple[float, float, kr.Estimate]:
    est = kr.paper_pipeline(session, estimate_heading=False, **pipe)
    v = est.params_arcsec()
    ok = est.determined[:2]
    return (
        v["droll"]["value"] if ok[0] else np.nan,
        v["dpitch"]["value"] if ok[1] else np.nan,
        est,
    )


def _raw_mean_level(session) -> tuple[float, float]:
    """The same pipeline with the filter switched off: Sw huge makes it pass z through."""
    d, p, _ = _paper_level(session, level=kr.ChannelSettings(1e6, 1e-9))
    return d, p


def _ekf_level(session) -> tuple[float, float, float, float]:
    est = kr.ekf(session, Model("euler", ("droll", "dpitch", "dheading")))
    v = est.params_arcsec()
    return v["droll"]["value"], v["dpitch"]["value"], v["droll"]["sigma"], v["dpitch"]["sigma"]


def table3_runs(seeds: list[int]) -> pd.DataFrame:
    rows = []
    for seed in seeds:
        s, truth = _session("paper", seed)
        d, p, est = _paper_level(s)
        dr, pr = _raw_mean_level(s)
        ds, ps, _ = _paper_level(s, implementation="rts")
        de, pe, sde, spe = _ekf_level(s)
        rows.append(
            dict(
                seed=seed,
                droll=d,
                dpitch=p,
                droll_raw=dr,
                dpitch_raw=pr,
                droll_rts=ds,
                dpitch_rts=ps,
                droll_ekf=de,
                dpitch_ekf=pe,
                droll_ekf_sigma=sde,
                dpitch_ekf_sigma=spe,
                time_s=est.time_s,
            )
        )
    return pd.DataFrame(rows)


def variant_trials(variant: Variant, seeds: list[int]) -> list[dict[str, Any]]:
    rows = []
    for seed in seeds:
        s, truth = _session("paper", seed, **variant.sim)
        d, p, est = _paper_level(s, **variant.pipe)
        rows.append(
            dict(
                table="3",
                variant=variant.key,
                seed=seed,
                n=s.n,
                sigma_arcsec=truth["sigma_arcsec"],
                droll=d,
                dpitch=p,
                err_droll=d - TRUTH_T3["droll"],
                err_dpitch=p - TRUTH_T3["dpitch"],
            )
        )
    return rows


def table4_trials(seeds: list[int], level_fix: tuple[float, float]) -> list[dict[str, Any]]:
    """Heading: (a) the preset (true level 0, corrected as 0); (b) the Table 3 offsets present
    and corrected with our Table 3 mean (the paper's order); (c) present and not corrected."""
    rows = []
    for seed in seeds:
        s, _ = _session("paper-heading", seed)
        a = kr.paper_pipeline(s, level_arcsec={"droll": 0.0, "dpitch": 0.0})
        s2, _ = _session("paper-heading", seed, params_arcsec={**TRUTH_T3, "dheading": TRUTH_T4})
        b = kr.paper_pipeline(s2, level_arcsec={"droll": level_fix[0], "dpitch": level_fix[1]})
        c = kr.paper_pipeline(s2, level_arcsec={"droll": 0.0, "dpitch": 0.0})
        e = kr.ekf(s, Model("euler", ("droll", "dpitch", "dheading")))
        for key, est in (("preset", a), ("chained", b), ("uncorrected", c), ("ekf_preset", e)):
            v = est.params_arcsec()["dheading"]
            rows.append(
                dict(
                    table="4",
                    variant=key,
                    seed=seed,
                    n=s.n,
                    dheading=v["value"],
                    err_dheading=v["value"] - TRUTH_T4,
                    sigma=v["sigma"],
                )
            )
    return rows


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20, help="seeded runs per setting (20)")
    ap.add_argument("--quick", action="store_true", help="4 trials per setting")
    args = ap.parse_args(argv)
    trials = 4 if args.quick else max(4, args.trials)
    t0 = time.perf_counter()
    pd.set_option("display.width", 160)

    # ---- Table 3: four runs, beside the paper
    runs = table3_runs([1, 2, 3, 4])
    mean_d, mean_p = float(runs.droll.mean()), float(runs.dpitch.mean())
    t3 = []
    for i, r in runs.iterrows():
        t3.append(
            {
                "row": str(i + 1),
                "paper roll": PAPER_T3[i][0],
                "paper pitch": PAPER_T3[i][1],
                "ours droll": r.droll,
                "ours dpitch": r.dpitch,
                "raw mean droll": r.droll_raw,
                "raw mean dpitch": r.dpitch_raw,
                "RTS droll": r.droll_rts,
                "RTS dpitch": r.dpitch_rts,
                "EKF droll": r.droll_ekf,
                "EKF dpitch": r.dpitch_ekf,
            }
        )
    t3.append(
        {
            "row": "mean",
            "paper roll": PAPER_T3_MEAN[0],
            "paper pitch": PAPER_T3_MEAN[1],
            "ours droll": mean_d,
            "ours dpitch": mean_p,
            "raw mean droll": runs.droll_raw.mean(),
            "raw mean dpitch": runs.dpitch_raw.mean(),
            "RTS droll": runs.droll_rts.mean(),
            "RTS dpitch": runs.dpitch_rts.mean(),
            "EKF droll": runs.droll_ekf.mean(),
            "EKF dpitch": runs.dpitch_ekf.mean(),
        }
    )
    t3.append(
        {
            "row": "calibration error",
            "paper roll": PAPER_T3_ERR[0],
            "paper pitch": PAPER_T3_ERR[1],
            "ours droll": 50.0 - mean_d,
            "ours dpitch": 100.0 - mean_p,
            "raw mean droll": 50.0 - runs.droll_raw.mean(),
            "raw mean dpitch": 100.0 - runs.dpitch_raw.mean(),
            "RTS droll": 50.0 - runs.droll_rts.mean(),
            "RTS dpitch": 100.0 - runs.dpitch_rts.mean(),
            "EKF droll": 50.0 - runs.droll_ekf.mean(),
            "EKF dpitch": 100.0 - runs.dpitch_ekf.mean(),
        }
    )
    t3 = pd.DataFrame(t3)

    # ---- settings the paper leaves open, over seeded runs
    seeds = list(range(101, 101 + trials))
    rows: list[dict[str, Any]] = []
    summary = []
    for v in VARIANTS:
        vr = variant_trials(v, seeds)
        rows += vr
        df = pd.DataFrame(vr)
        four = df.iloc[: 4 * (len(df) // 4)]
        groups = np.arange(len(four)) // 4  # consecutive runs in fours, as Table 3
        g = four.groupby(groups)[["err_droll", "err_dpitch"]].mean()
        summary.append(
            {
                "setting": v.key,
                "what": v.what,
                "bias droll": df.err_droll.mean(),
                "bias dpitch": df.err_dpitch.mean(),
                "RMS droll (1 run)": _rms(df.err_droll),
                "RMS dpitch (1 run)": _rms(df.err_dpitch),
                "RMS droll (mean of 4)": _rms(g.err_droll),
                "RMS dpitch (mean of 4)": _rms(g.err_dpitch),
                "undetermined runs": int(df.droll.isna().sum()),
            }
        )
    sens = pd.DataFrame(summary)

    # ---- Table 4
    t4rows = table4_trials(seeds, (mean_d, mean_p))
    rows += t4rows
    t4df = pd.DataFrame(t4rows)
    first4 = t4df[t4df.seed.isin(seeds[:4])]
    t4 = []
    for key, what in (
        ("preset", "simulator preset (true level 0), level corrected as 0"),
        ("chained", "level offsets 50/100 present, corrected with our Table 3 mean"),
        ("uncorrected", "level offsets 50/100 present, not corrected"),
        ("ekf_preset", "error-state EKF (droll dpitch dheading) on the preset"),
    ):
        d = t4df[t4df.variant == key]
        f4 = first4[first4.variant == key].dheading.to_numpy()
        t4.append(
            {
                "setting": key,
                "what": what,
                "paper": PAPER_T4,
                "ours seeds 1-4 (mean)": float(np.mean(f4)),
                "bias": float(d.err_dheading.mean()),
                "RMS (1 run)": _rms(d.err_dheading),
            }
        )
    t4 = pd.DataFrame(t4)
    elapsed = time.perf_counter() - t0

    print("Paper Table 3 (its entries are the corrections, minus our offsets; truth droll = 50,")
    print("dpitch = 100 arcsec). Ours: simulator 'paper' preset, seeds 1-4, each run four passes")
    print("of 750 sightings on headings 0/90/180/270 deg, 10 arcsec noise, the paper's filter.")
    print(t3.to_string(index=False, float_format=lambda x: f"{x:.4f}"))
    print()
    print(f"Settings the paper leaves open ({trials} seeded runs each; errors in arcsec):")
    print(sens.drop(columns="what").to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    for v in VARIANTS:
        print(f"  {v.key}: {v.what}")
    print()
    print(f"Paper Table 4 (heading, 2000 sightings; truth 2 arcsec), {trials} runs:")
    print(t4.to_string(index=False, float_format=lambda x: f"{x:.4f}"))

    notes = [
        "Table 3: ours are offsets (reported - true); the paper prints the corrections "
        "(its minus sign). 'raw mean' is the same pipeline without the filter (the pass mean "
        "of the raw deviations); 'RTS' the filterpy smoother; 'EKF' the error-state EKF on "
        "droll dpitch dheading with the noise estimated (see docs/kalman_ref.md).",
        "",
        "The first-order relation of section 2.3 sees a roll offset abeam through the pitched "
        "bow axis: with pitch theta0 sin(w t) the pass mean is droll J0(theta0) "
        "(J0(20 deg) = 0.9698, a 1.5 arcsec shortfall on droll = 50); see the pitch_2 and "
        "level_ship settings.",
        "",
        "Sensitivity table:",
        "",
        markdown_table(sens, digits=3),
        "",
        "Table 4:",
        "",
        markdown_table(t4, digits=4),
    ]
    out = write_results(
        "paper_tables_3_4",
        pd.DataFrame(rows),
        t3,
        title="Paper Tables 3 and 4: the paper's Kalman pipeline on the simulator's paper setup",
        notes=notes,
        elapsed_s=elapsed,
    )
    print(f"\nwrote {out['csv']} and {out['md']} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
