"""The short results section of the README, generated from the studies' result files.

Reads ``benchmarks/results/{monte_carlo,monte_carlo_drift,convergence,scaling,star_sessions}.csv``,
``checks_false_alarm_*.csv`` and ``random_walk_auto.csv`` (whichever exist), recomputes the
summaries with the studies' own functions, and writes ``docs/benchmarks.md``: compact tables,
the targets with MET / NOT MET, and links to the full result files (relative to the output
file's folder); with ``--readme README.md`` also the README's short section (the targets and
their verdicts). Nothing is typed in by hand.

    python -m benchmarks.summarize [--results benchmarks/results] [--out docs/benchmarks.md]
    python -m benchmarks.summarize --readme README.md
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from . import (
    checks_false_alarm,
    convergence,
    joint_monte_carlo,
    monte_carlo,
    random_walk_auto,
    runner,
    scaling,
    star_sessions,
)

ROOT = Path(__file__).resolve().parent.parent


def _made_by(md: Path) -> str:
    """The 'Made by `...` on ...' line of a study's Markdown file."""
    if not md.exists():
        return ""
    for line in md.read_text().splitlines():
        if line.startswith("Made by"):
            return line
    return ""


def _rel(path: Path, out: Path) -> str:
    """``path`` relative to the folder of the output file (links work where it is written)."""
    return os.path.relpath(path.resolve(), out.resolve().parent)


def monte_carlo_section(results: Path, out: Path) -> list[str]:
    csv = results / "monte_carlo.csv"
    if not csv.exists():
        return []
    summary = monte_carlo.summarize(pd.read_csv(csv))
    lines = [
        "### Accuracy (Monte Carlo against the Cramér-Rao bound)",
        "",
        _made_by(results / "monte_carlo.md"),
        "",
        "RMSE over the trials (arcsec) of each method, and the CRLB at the truth. `ins`: "
        "theodolite known, INS offsets fitted (every method gets the same information); "
        "`joint`: INS offsets and theodolite fitted together (droll and tilt_stbd, which the "
        "euler model cannot separate, left out).",
        "",
    ]
    for (scen, case), g in summary.groupby(["scenario", "case"], sort=False):
        piv = g.pivot_table(index="method", columns="param", values="rmse", sort=False)
        piv = piv[list(dict.fromkeys(g["param"]))]
        crlb = g.drop_duplicates("param").set_index("param")["crlb"].reindex(piv.columns)
        piv.loc["CRLB"] = crlb
        ref = "fg_huber" if scen == "outliers" else "fg"
        eff = g[g["method"] == ref].set_index("param")["efficiency"].reindex(piv.columns)
        if eff.notna().any():
            piv.loc[f"{ref} RMSE/CRLB"] = eff
        trials = int(g["trials"].max())
        lines += [f"**{scen} / {case}** ({trials} trials)", ""]
        lines += [runner.markdown_table(piv.reset_index(), digits=3), ""]
        if ref in piv.index:
            ratios = []
            for m in piv.index:
                if m in (ref, "CRLB") or "/" in m:
                    continue
                r = (piv.loc[m] / piv.loc[ref]).dropna()
                if len(r):
                    ratios.append(f"{m} {r.min():.3g}-{r.max():.3g}x")
            if ratios:
                lines += [f"RMSE relative to {ref}: " + ", ".join(ratios) + ".", ""]
        gross = g.groupby("method", sort=False)["gross"].max()
        gross = gross[gross > 0]
        if len(gross):
            lines += [
                "Trials with an error beyond 10x the bound (worst parameter): "
                + ", ".join(f"{m} {int(k)}/{trials}" for m, k in gross.items())
                + ".",
                "",
            ]
    lines += _targets(monte_carlo.targets(summary))
    lines += [
        f"Full table (NEES, coverage, sigma/spread): [{_rel(results / 'monte_carlo.md', out)}]"
        f"({_rel(results / 'monte_carlo.md', out)}), figure "
        f"[monte_carlo.png]({_rel(results / 'monte_carlo.png', out)}).",
        "",
    ]
    dcsv = results / "monte_carlo_drift.csv"
    if dcsv.exists():
        d = monte_carlo.summarize_drift(pd.read_csv(dcsv))
        d = d[d["case"] == "track"]
        piv = d.pivot_table(index="method", columns="param", values="settled_rmse", sort=False)
        piv = piv[list(dict.fromkeys(d["param"]))]
        if "settled_bound" in d:
            piv.loc["bound"] = d.drop_duplicates("param").set_index("param")["settled_bound"]
        piv["z_rms (mean)"] = d.groupby("method", sort=False)["z_rms"].mean()
        lines += [
            f"**drift** ({int(d['trials'].max())} trials): RMS error of the bias track after the "
            "first 10 minutes (arcsec), beside the posterior Cramér-Rao bound of the random-walk "
            "model at the truth (`bound`); `z_rms`: RMS of error / reported sigma (1 expected).",
            "",
            runner.markdown_table(piv.reset_index(), digits=3),
            "",
        ]
    return lines


def larger_runs_section(results: Path, out: Path) -> list[str]:
    """Other Monte Carlo runs (``monte_carlo_NAME.csv``, e.g. more trials of one scenario):
    the factor graph's efficiency and sigma/spread, with their targets."""
    lines: list[str] = []
    for csv in sorted(results.glob("monte_carlo_*.csv")):
        if csv.stem.endswith("_drift"):
            continue
        summary = monte_carlo.summarize(pd.read_csv(csv))
        fg = summary[summary["method"] == "fg"]
        if fg.empty:
            continue
        cols = ["scenario", "case", "param", "trials", "rmse", "crlb", "efficiency"]
        cols += ["eff_pm95", "sigma/spread", "cover1", "cover2", "nees/dof"]
        lines += [
            f"**Factor graph with more trials** ({csv.stem})",
            "",
            _made_by(results / f"{csv.stem}.md"),
            "",
            runner.markdown_table(fg[cols], digits=3),
            "",
        ]
        lines += _targets(monte_carlo.targets(summary))
    return lines


def joint_section(results: Path, out: Path) -> list[str]:
    """Two instruments, two nights (``joint_monte_carlo.csv``): the joint solve's efficiency
    and coverage per label, and the shrink of the shared sigmas against the CRLB's ratio."""
    csv = results / "joint_monte_carlo.csv"
    if not csv.exists():
        return []
    rows = pd.read_csv(csv)
    summary = joint_monte_carlo.summarize(rows)
    sh = joint_monte_carlo.shrink(rows)
    j = summary[summary["config"] == "joint"]
    cols = ["label", "trials", "rmse", "crlb", "efficiency", "eff_pm95", "sigma/spread"]
    cols += ["within_3sigma"]
    return [
        "### Two instruments, two nights (joint factor graph against the joint CRLB)",
        "",
        _made_by(results / "joint_monte_carlo.md"),
        "",
        "Both nights in one graph (INS terms per night `NAME#N`, instrument terms `NAME@T1` "
        "shared; docs/joint.md); RMSE, CRLB and reported sigmas in arcsec.",
        "",
        runner.markdown_table(j[cols], digits=3),
        "",
        "Shared terms: the joint reported sigma over one night alone's (mean over the trials) "
        "against the CRLB's ratio:",
        "",
        runner.markdown_table(sh, digits=4),
        "",
        *_targets(joint_monte_carlo.targets(summary, sh)),
        f"Full table (each night alone too): [{_rel(results / 'joint_monte_carlo.md', out)}]"
        f"({_rel(results / 'joint_monte_carlo.md', out)}).",
        "",
    ]


def convergence_section(results: Path, out: Path) -> list[str]:
    csv = results / "convergence.csv"
    if not csv.exists():
        return []
    rows = pd.read_csv(csv)
    _, table = convergence.summarize(rows, (1.0, 5.0))
    return [
        "### Convergence (sightings needed to reach 1 and 5 arcsec)",
        "",
        _made_by(results / "convergence.md"),
        "",
        runner.markdown_table(table, digits=4),
        "",
        "Worst error over the identifiable parameters; median over the trials (and its 90th "
        f"percentile). Figure: [convergence.png]({_rel(results / 'convergence.png', out)}).",
        "",
    ]


def scaling_section(results: Path, out: Path) -> list[str]:
    csv = results / "scaling.csv"
    if not csv.exists():
        return []
    summary = scaling.summarize(pd.read_csv(csv))
    t = summary.pivot_table(index="method", columns="n", values="time_s", sort=False)
    m = summary.pivot_table(index="method", columns="n", values="peak_mb", sort=False)
    t.columns = [f"{int(c):,}" for c in t.columns]
    m.columns = [f"{int(c):,}" for c in m.columns]
    lines = [
        "### Scaling (9 parameters, constant biases)",
        "",
        _made_by(results / "scaling.md"),
        "",
        "Wall time (s) by number of sightings (best of 3 runs; one run where a run took over "
        "30 s):",
        "",
        runner.markdown_table(t.reset_index(), digits=3),
        "",
        "Peak resident memory of the measuring process (MB, VmHWM, GTSAM's C++ included):",
        "",
        runner.markdown_table(m.reset_index(), digits=4),
        "",
    ]
    lines += _targets(scaling.targets(summary))
    lines += [
        f"Details and the settings: [{_rel(results / 'scaling.md', out)}]"
        f"({_rel(results / 'scaling.md', out)}).",
        "",
    ]
    return lines


def _false_alarm_frames(results: Path) -> pd.DataFrame | None:
    files = sorted(results.glob("checks_false_alarm_*.csv"))
    if not files:
        return None
    return pd.concat([pd.read_csv(f, dtype={"status": str}) for f in files], ignore_index=True)


def checks_section(results: Path, out: Path) -> list[str]:
    """The model checks: false alarms on well-specified presets, and --random-walk auto."""
    lines: list[str] = []
    df = _false_alarm_frames(results)
    if df is not None:
        df["status"] = df["status"].fillna("")
        summary = checks_false_alarm.summarize(df)
        piv = summary.pivot_table(index="preset", columns="check", values="rate", sort=False)
        trials = summary.groupby("preset", sort=False)["trials"].max()
        piv.insert(0, "sessions", trials)
        tm = checks_false_alarm.timing(df)
        lines += [
            "### Model checks: false alarms on well-specified sessions",
            "",
            "Failure rate of each check over seeded sessions whose fitted model is the true one "
            "(the presets' drift switched off); target <= 2 % per check. A filter-health "
            "failure where the truth shows the EKF's estimate beyond 5 of its own sigmas is a "
            "detection, not a false alarm (counted in the per-preset files). Median cost per "
            "session (s): estimators and checks.",
            "",
            runner.markdown_table(piv.reset_index(), digits=3),
            "",
            runner.markdown_table(tm, digits=3),
            "",
        ]
        lines += _targets(checks_false_alarm.targets(summary))
        links = ", ".join(
            f"[{f.name}]({_rel(f, out)})" for f in sorted(results.glob("checks_false_alarm_*.md"))
        )
        lines += [f"Per preset (with every failure listed): {links}.", ""]
    csv = results / "random_walk_auto.csv"
    if csv.exists():
        summary = random_walk_auto.summarize(pd.read_csv(csv))
        lines += [
            "### `--random-walk auto` on drifting sessions",
            "",
            _made_by(results / "random_walk_auto.md"),
            "",
            "Q found / Q true and the RMS of the smoothed tracks' z-scores (track - truth) / "
            "sigma, per walking parameter (true walks droll, dpitch, dheading at 0.1 "
            "arcsec/sqrt(s)); `found`: seeds on which the parameter was called drifting.",
            "",
            runner.markdown_table(summary.drop(columns="walks"), digits=3),
            "",
        ]
        lines += _targets(random_walk_auto.targets(summary))
        rel = _rel(results / "random_walk_auto.md", out)
        lines += [f"Full result: [{rel}]({rel}).", ""]
    return lines


def star_sessions_section(results: Path, out: Path) -> list[str]:
    csv = results / "star_sessions.csv"
    if not csv.exists():
        return []
    rows = pd.read_csv(csv)
    lines = [
        "### Star sessions (reading, star places, factor graph; issue 13)",
        "",
        _made_by(results / "star_sessions.md"),
        "",
        "Wall time, time per row and peak memory (VmHWM of a fresh process per step) on "
        "simulated star sessions from a moving ship; per-row `atco13` beside the vectorized "
        "places on the same rows in the same run:",
        "",
        runner.markdown_table(star_sessions.summarize(rows), digits=4),
        "",
    ]
    lines += _targets(star_sessions.targets(rows))
    lines += [
        f"Details and the settings: [{_rel(results / 'star_sessions.md', out)}]"
        f"({_rel(results / 'star_sessions.md', out)}).",
        "",
    ]
    return lines


def _targets(targets: list[runner.Target]) -> list[str]:
    if not targets:
        return []
    return ["Targets:", ""] + [f"- {t.line()}" for t in targets] + [""]


def build(results: Path, out: Path) -> str:
    parts = [
        "## Benchmarks",
        "",
        "Generated by `python -m benchmarks.summarize` from the result files under "
        f"`benchmarks/results/` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). "
        "How to run each study: [benchmarks/README.md]"
        f"({_rel(ROOT / 'benchmarks' / 'README.md', out)}).",
        "",
    ]
    studies = (
        monte_carlo_section,
        larger_runs_section,
        joint_section,
        convergence_section,
        scaling_section,
        checks_section,
        star_sessions_section,
    )
    sections = [f(results, out) for f in studies]
    for lines in sections:
        parts += lines
    if not any(sections):
        parts += ["No results yet: run the studies first.", ""]
    text = "\n".join(parts).rstrip() + "\n"
    return text.replace("| nan |", "| - |")


README_BEGIN = "<!-- RESULTS:BEGIN (generated by python -m benchmarks.summarize) -->"
README_END = "<!-- RESULTS:END -->"


def readme_section(results: Path, readme: Path, full: Path) -> str:
    """The README's short results section: every target with its verdict, one line each,
    and a link to the full generated page ``full``."""
    lines = [
        README_BEGIN,
        "",
        "Every figure below is read from `benchmarks/results/` by `python -m "
        f"benchmarks.summarize`; tables, settings and figures: [{_rel(full, readme)}]"
        f"({_rel(full, readme)}).",
        "",
    ]
    groups = []
    mc = results / "monte_carlo.csv"
    if mc.exists():
        groups.append(("Accuracy (200 seeded trials per scenario)", mc))
    for csv in sorted(results.glob("monte_carlo_*.csv")):
        if not csv.stem.endswith("_drift"):
            groups.append((f"Accuracy, more trials ({csv.stem})", csv))
    for title, csv in groups:
        summary = monte_carlo.summarize(pd.read_csv(csv))
        lines += [f"**{title}**", ""] + [f"- {t.line()}" for t in monte_carlo.targets(summary)]
        lines += [""]
    jc = results / "joint_monte_carlo.csv"
    if jc.exists():
        rows = pd.read_csv(jc)
        summary = joint_monte_carlo.summarize(rows)
        n = int(summary["trials"].max())
        lines += [f"**Two instruments, two nights, joint solve ({n} seeded trials)**", ""]
        tg = joint_monte_carlo.targets(summary, joint_monte_carlo.shrink(rows))
        lines += [f"- {t.line()}" for t in tg] + [""]
    sc = results / "scaling.csv"
    if sc.exists():
        summary = scaling.summarize(pd.read_csv(sc))
        lines += ["**Scaling (9 parameters, 1e3-1e6 sightings)**", ""]
        lines += [f"- {t.line()}" for t in scaling.targets(summary)] + [""]
    fa = _false_alarm_frames(results)
    if fa is not None:
        fa["status"] = fa["status"].fillna("")
        summary = checks_false_alarm.summarize(fa)
        n = int(summary.groupby("preset")["trials"].max().sum())
        lines += [f"**Model checks: false alarms ({n} well-specified sessions)**", ""]
        lines += [f"- {t.line()}" for t in checks_false_alarm.targets(summary)] + [""]
    rw = results / "random_walk_auto.csv"
    if rw.exists():
        summary = random_walk_auto.summarize(pd.read_csv(rw))
        lines += ["**`--random-walk auto` on the drift preset**", ""]
        lines += [f"- {t.line()}" for t in random_walk_auto.targets(summary)] + [""]
    ss = results / "star_sessions.csv"
    if ss.exists():
        lines += ["**Star sessions (reading, star places, factor graph; 1e4-1e6 sightings)**", ""]
        lines += [f"- {t.line()}" for t in star_sessions.targets(pd.read_csv(ss))] + [""]
    lines += [README_END]
    return "\n".join(lines)


def update_readme(readme: Path, section: str) -> None:
    """Replace the text between the README's result markers (atomically)."""
    text = readme.read_text()
    a, b = text.find(README_BEGIN), text.find(README_END)
    if a < 0 or b < a:
        raise SystemExit(f"{readme}: no {README_BEGIN!r} ... {README_END!r} markers")
    new = text[:a] + section + text[b + len(README_END) :]
    tmp = readme.with_suffix(readme.suffix + ".tmp")
    tmp.write_text(new)
    os.replace(tmp, readme)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=runner.RESULTS_DIR)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks.md")
    parser.add_argument(
        "--readme",
        type=Path,
        default=None,
        help="also rewrite the short results section between this README's markers",
    )
    args = parser.parse_args(argv)
    text = build(args.results, args.out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    print(f"wrote {args.out}", file=sys.stderr)
    if args.readme is not None:
        update_readme(args.readme, readme_section(args.results, args.readme, args.out))
        print(f"updated the results section of {args.readme}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
