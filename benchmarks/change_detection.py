"""Change detection with ``compare --previous``: over seeded pairs of simulated nights, how often
a term that moved by 5 sigma of the difference is flagged (detection), and how often a term that
did not move is (false alarm).

Each trial simulates a first night A and a second night B (cruise geometry, level INS model, no
INS drift so that unchanged terms are truly unchanged; ``--n`` sightings each, their own seeds).
It calibrates A (``compare --save-calibration``), then B twice against A
(``compare --previous``): once as simulated (every term unchanged), once with the studied term
moved by ``--change-sigma`` (default 5) times the sigma of the difference that the unchanged
pair gave for that term. The moved night B' is simulated with B's seed, so it has B's geometry
and noise: its sigma of the difference is the one the change was scaled by.

Scores over the trials, per studied term: detection (B' flags the moved term), false alarms per
unchanged term (every term of B, every other term of B'), and "exactly that term" (B' flags the
moved term and nothing else). Targets (issue 15): detection >= 95 % at a 5-sigma change, false
alarm <= 5 % per unchanged term. With the default threshold of 3 sigma and Gaussian errors the
expectation is 97.7 % and 0.27 %.

    python -m benchmarks.change_detection                     # full run: 200 trials per term
    python -m benchmarks.change_detection --trials 10         # quick look
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from inscal_fg.calibration import CHANGE_THRESHOLD
from inscal_fg.simulate import preset, simulate, write_session

from benchmarks.runner import (
    RESULTS_DIR,
    Target,
    add_runner_arguments,
    print_targets,
    rows_frame,
    run_trials,
    save_figure,
    trial_seeds,
    write_results,
)
from inscal_fg import compare

TERMS = ("tilt_bow", "c")
"""The studied terms: a well-determined tilt, and the collimation, strongly correlated with b
and g (a change of c must not spill into them)."""


def _night(folder: Path, name: str, seed: int, n: int, day: int, shift: dict[str, float]):
    params = dict(preset("cruise", ins_model="level").params_arcsec)
    for k, v in shift.items():
        params[k] = params.get(k, 0.0) + v
    sc = preset(
        "cruise",
        ins_model="level",
        n=n,
        params_arcsec=params,
        drift_arcsec_per_sqrt_s={},
        utc_start=f"2026-03-{20 + day:02d}T19:30:00",
    )
    table, truth = simulate(sc, seed)
    path = folder / f"{name}.csv"
    write_session(table, truth, str(path))
    return path


def _calibrate(session: Path, *opts: str) -> dict:
    out = session.with_suffix(".json")
    common = ["--ins-model", "level", "--methods", "factor_graph", "--quiet", "--json", str(out)]
    code = compare.main([str(session), *common, *opts])
    if code != 0:
        raise RuntimeError(f"compare exited {code} on {session}")
    return json.loads(out.read_text())


def trial(seed: int, term: str, n: int, change_sigma: float, threshold: float) -> list[dict]:
    """One pair of nights (and the moved second night): one row per term and variant."""
    rng = np.random.default_rng(seed)
    seed_a, seed_b = (int(s) for s in rng.integers(0, 2**31, size=2))
    with tempfile.TemporaryDirectory(prefix="inscal_fg_bench_") as tmp:
        d = Path(tmp)
        cal = d / "A.cal.json"
        _calibrate(_night(d, "A", seed_a, n, 0, {}), "--save-calibration", str(cal))
        opts = ("--previous", str(cal), "--change-threshold", str(threshold))
        same = _calibrate(_night(d, "B", seed_b, n, 1, {}), *opts)["previous"]
        sd = same["terms"][term]["sigma_difference"]
        delta = change_sigma * sd
        moved = _calibrate(_night(d, "Bm", seed_b, n, 1, {term: delta}), *opts)["previous"]
    rows = []
    for variant, block in (("unchanged", same), ("moved", moved)):
        for name, r in block["terms"].items():
            rows.append(
                {
                    "seed": seed,
                    "studied": term,
                    "variant": variant,
                    "term": name,
                    "moved": variant == "moved" and name == term,
                    "true_change_arcsec": delta if (variant == "moved" and name == term) else 0.0,
                    "difference_arcsec": r["difference"],
                    "sigma_difference_arcsec": r["sigma_difference"],
                    "z": r["z"],
                    "flagged": r["verdict"] == "changed",
                    "only_this_flagged": block["changed"] == [term],
                }
            )
    return rows


def summarize(df: pd.DataFrame) -> tuple[pd.DataFrame, list[Target]]:
    out, targets = [], []
    for term, g in df.groupby("studied", sort=False):
        moved = g[g["moved"]]
        still = g[~g["moved"]]
        per_term = still.groupby("term")["flagged"].mean()
        det = float(moved["flagged"].mean())
        by_seed = g[g["variant"] == "moved"].groupby("seed")["only_this_flagged"].first()
        exact = float(by_seed.mean())
        z_moved = moved["z"].to_numpy(dtype=float)
        z_still = still["z"].to_numpy(dtype=float)
        out.append(
            {
                "studied term": term,
                "trials": int(moved.shape[0]),
                "detection": det,
                "exactly that term": exact,
                "false alarm (mean per term)": float(per_term.mean()),
                "false alarm (worst term)": float(per_term.max()),
                "worst term": str(per_term.idxmax()),
                "z moved: mean": float(np.mean(z_moved)),
                "z unchanged: sd": float(np.std(z_still)),
            }
        )
        targets.append(Target(f"{term}: detection of a 5-sigma change", det, ">=", 0.95))
        targets.append(
            Target(f"{term}: false alarm, worst unchanged term", float(per_term.max()), "<=", 0.05)
        )
    return pd.DataFrame(out), targets


def figure(df: pd.DataFrame):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terms = list(dict.fromkeys(df["studied"]))
    fig, axes = plt.subplots(1, len(terms), figsize=(6 * len(terms), 3.6), squeeze=False)
    bins = np.linspace(-6, 10, 65)
    x = np.linspace(-6, 10, 400)
    for ax, term in zip(axes[0], terms, strict=True):
        g = df[df["studied"] == term]
        ax.hist(g[~g["moved"]]["z"], bins=bins, density=True, alpha=0.6, label="unchanged terms")
        ax.hist(g[g["moved"]]["z"], bins=bins, density=True, alpha=0.6, label=f"{term}, moved")
        ax.plot(x, np.exp(-0.5 * x**2) / np.sqrt(2 * np.pi), "k--", lw=0.8, label="N(0, 1)")
        for s in (-CHANGE_THRESHOLD, CHANGE_THRESHOLD):
            ax.axvline(s, color="C3", lw=0.8)
        ax.set_xlabel("z = (new - previous) / sigma of the difference")
        ax.set_title(f"{term} moved by 5 sigma of the difference")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_runner_arguments(ap, trials=200)
    ap.add_argument("--n", type=int, default=1500, help="sightings per night (default 1500)")
    ap.add_argument("--terms", default=",".join(TERMS), help="studied terms, comma separated")
    ap.add_argument("--change-sigma", type=float, default=5.0)
    ap.add_argument("--threshold", type=float, default=CHANGE_THRESHOLD)
    ap.add_argument("--name", default="change_detection")
    args = ap.parse_args()
    t0 = time.perf_counter()
    tasks = []
    for k, term in enumerate(t.strip() for t in args.terms.split(",") if t.strip()):
        for s in trial_seeds(args.seed + k, args.trials):
            tasks.append(
                {
                    "seed": s,
                    "term": term,
                    "n": args.n,
                    "change_sigma": args.change_sigma,
                    "threshold": args.threshold,
                }
            )
    results = run_trials(
        trial,
        tasks,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        desc="pairs",
    )
    df = rows_frame(results)
    summary, targets = summarize(df)
    elapsed = time.perf_counter() - t0
    print(summary.to_string(index=False))
    print_targets(targets)
    notes = [
        f"Pairs of simulated nights (cruise geometry, level INS model, no INS drift, {args.n} "
        f"sightings each); the studied term of the second night moved by {args.change_sigma:g} "
        "sigma of the difference of the unchanged pair; `--previous` flags a term when "
        f"|z| > {args.threshold:g}. False alarms: every term of the unchanged pair and every "
        "other term of the moved pair. 'exactly that term': the moved pair flags the moved term "
        "and nothing else. Expected with Gaussian errors at threshold 3: detection 97.7 %, "
        "false alarm 0.27 % per term.",
        "",
        "Per-term false-alarm rates are in the CSV (`flagged` where `moved` is false).",
    ]
    write_results(
        args.name,
        df,
        summary,
        title="Change detection with compare --previous",
        out_dir=args.out_dir,
        targets=targets,
        notes=notes,
        elapsed_s=elapsed,
    )
    save_figure(figure(df), args.name, args.out_dir)


if __name__ == "__main__":
    main()

__all__ = ["RESULTS_DIR", "main", "trial"]
