"""Term selection by evidence (issue 24): ``compare --select-terms`` against TPOINT's published
models of real runs, and on simulated fixed-mount runs whose true terms are known.

(a) **AuxTel.** The Rubin Auxiliary Telescope runs (TPOINT INDAT files of
lsst-ts/ts_analysis_notebooks, ``notebooks/auxtel/atptg/pointing_model/data/``, GPL-3.0: read
from a ``shared/validation/auxtel/`` folder beside the checkout, never copied, docs/terms.md;
skipped when the folder is absent) with each of TPOINT's
published models of them (the term lists of the ``.mod`` files TPOINT wrote,
lsst-ts/ts_analysis_notebooks, as quoted in tests/test_tpoint_models.py; the sightings TPOINT
used: its 2022-04-06 FAUTO model left out one star, file row 18, the others used every record).
For each: the search from the basic terms over the default candidates (``basic,low_harmonics``)
and over a wide set (``basic,azimuth_harmonics8,elevation_harmonics8,tpoint_fixed``: the
families TPOINT's FAUTO draws from), and the cross-validated sky RMS of TPOINT's term set and
of each chosen set on the same folds (5 by star, seed 24). Target: chosen CV RMS <= TPOINT's.

(b) **Simulated fixed mounts.** 100 runs (seeded), 40-200 stars each, uniform in azimuth and
in sin(elevation) over 15-85 deg, noise 1-3 arcsec per component; the true terms drawn from the
term table: g and h always, each other basic term (tilt_bow tilt_stbd c b tf tx) with
probability 1/2, and 0-3 harmonics of the default candidates (``low_harmonics``), values
log-uniform in [0.3, 30] arcsec with a random sign (g, h: 30-300).

A true term's **effect** (the primary measure) is its effect *on the sky*: the RMS over the
run's sightings of the sky displacement the term alone produces at its true value (TPOINT's
sky-RMS convention, sqrt(sum of both components squared / N)), in units of the sighting noise
sigma (per component). "A term whose effect exceeds 3 sigma" is then a term whose pattern moves
the stars by more than 3 sigma of the noise: a term that matters to the pointing. The earlier
measure, |value| / sigma of the coefficient in the true model's fit at the true noise (the
Cramer-Rao bound), is kept as a secondary column (``param_effects``,
``kept_every_strong_param``): it asks how well the run determines the coefficient, and a
target of 95 % at 3 sigma of it cannot be met by any test level that also keeps out null
candidates (a coefficient at 3 sigma passes a test at |z| > 3 half the time), so the target
cannot have meant it. The sky effect of a term nearly alike another (c and b, tf and tx) can be
large while its coefficient is poorly determined: those runs are where a miss remains.
Targets: the fraction of runs keeping every true term whose sky effect exceeds 3 sigma >= 95 %,
and the fraction adding a term the truth does not have <= 10 %, on the same 100 seeded runs.

``python -m benchmarks.term_selection`` (``--runs 5`` for a quick look; ``--no-auxtel`` the
simulated part alone; ``--alpha A``, ``--no-pairs``, ``--no-settle``, ``--one-start``,
``--no-one-se`` measure the search with another level or without its harmonic pairs, its joint
step on c b tf tx, its second search from nothing or its one-standard-error rule; ``--branches
N`` with at most N searches from the runner-up of a forward step, 0 none).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, THEODOLITE_PARAMS
from inscal_fg.terms import from_tpoint

from inscal_fg import selection, tpoint

from .runner import Target, print_targets, write_results

ROOT = Path(__file__).resolve().parents[1]
AUXTEL = next(
    (p / "validation" / "auxtel" for p in (ROOT.parent / "shared", ROOT.parent.parent / "shared")
     if p.is_dir()),
    ROOT.parent / "shared" / "validation" / "auxtel",
)  # fmt: skip
START = THEODOLITE_PARAMS
"""Where the search starts: the basic terms, as ``compare --select-terms`` on an INDAT run."""
WIDE = "basic,azimuth_harmonics8,elevation_harmonics8,tpoint_fixed"

# TPOINT's published models: the run, the fitted terms (TPOINT's names; '=' terms held at 0 are
# not fitted), the file rows TPOINT left out, TPOINT's sky RMS (tests/test_tpoint_models.py).
TPOINT_MODELS = {
    "20220406_fauto": ("AT_point_data_20220406_tw004_corr.dat",
                       "IA HASA2 HACA3 HESA2 HECA2 HESA3 HECA4 HESE HECE3 CA HSSE5 AN AW TF TX10",
                       [18], 1.3005),
    "20220406_basic": ("AT_point_data_20220406_tw004_corr.dat", "IA IE AN AW TX10 CA", [], 3.1416),
    "20200314_fauto": ("AT_point_file_20200315T022713.dat",
                       "IA HACA2 HASA7 HESACE HESA2 HESA3 HESE HESE5 HESE7 HECE7 HESE8 HECE8 NPAE "
                       "HSCA5CE8 HSSA6CE6 HSCE3 HSSE8 HSCE8 AN AW TF TX10", [], 5.4571),
    "20200219_manual": ("AT_point_file_20200219T031756.dat", "IE IA CA AN AW NRX NRY", [], 22.2663),
    "20200219_fauto": ("AT_point_file_20200219T031756.dat", "IA IE NPAE AN AW", [], 23.2020),
    "20200125_try1": ("AT_point_file_20200125.dat", "IA IE NPAE AN AW TF TX10", [], 14.2722),
    "20200125_same": ("AT_point_file_20200125.dat", "IA IE NPAE AN AW TX10", [], 16.1403),
}  # fmt: skip


def _tp(names: list[str]) -> str:
    return " ".join(tpoint_name(n) for n in names)


def tpoint_name(name: str) -> str:
    from inscal_fg.terms import to_tpoint

    return to_tpoint(name) or name


def auxtel_rows() -> list[dict]:
    rows = []
    for key, (data, terms_text, mask, sky) in TPOINT_MODELS.items():
        path = AUXTEL / data
        if not path.is_file():
            print(f"(a) skipped: {path} absent (GPL-3.0 validation data, not shipped)")
            return []
        s = tpoint.read_indat(path)
        kept = ~np.isin(s.row, mask)
        data_ = selection.run_data([s], [kept], "euler", None)
        theirs = [from_tpoint(t) for t in terms_text.split()]
        t0 = time.perf_counter()
        folds = data_.folds
        cv_theirs = selection.cross_validated_rms(data_, theirs, folds)
        fit_theirs = selection.fit(data_, theirs)
        row = {
            "run": key,
            "stars": data_.n,
            "tpoint_terms": terms_text,
            "tpoint_n": len(theirs),
            "tpoint_sky_rms": fit_theirs.sky_rms_arcsec,
            "tpoint_published_sky_rms": sky,
            "tpoint_cv_rms": cv_theirs,
        }
        for label, cand in (("default", None), ("wide", WIDE)):
            names, block = selection.search_run(data_, START, selection.parse_candidates(cand),
                                                alpha=ALPHA, **SEARCH)  # fmt: skip
            row[f"{label}_terms"] = _tp(names)
            row[f"{label}_n"] = len(names)
            row[f"{label}_sky_rms"] = block["sky_rms_arcsec"]
            row[f"{label}_cv_rms"] = block["cross_validated_rms_arcsec"]
        row["time_s"] = time.perf_counter() - t0
        rows.append(row)
        print(f"  {key:<16} {data_.n:>3} stars  TPOINT {len(theirs):>2} terms CV "
              f"{cv_theirs:7.3f}  default {row['default_n']:>2} terms CV "
              f"{row['default_cv_rms']:7.3f}  wide {row['wide_n']:>2} terms CV "
              f"{row['wide_cv_rms']:7.3f}")  # fmt: skip
    return rows


# --------------------------------------------------------------------------------------------
# (b) simulated fixed-mount runs
# --------------------------------------------------------------------------------------------
OPTIONAL = ("tilt_bow", "tilt_stbd", "c", "b", "tf", "tx")
ALPHA = selection.DEFAULT_ALPHA
"""The search's alpha (``--alpha``, for measuring another level; the default is the CLI's)."""
SEARCH: dict = {}
"""Ablations of the search (``--no-pairs``, ``--no-settle``), for measuring what each adds."""
ALIAS = {"c": "b", "b": "c", "tf": "tx", "tx": "tf"}
"""The basic terms nearly alike on a fixed mount's geometry (sec E and tan E; cos E and sin E
beside the index terms)."""


def draw_truth(rng: np.random.Generator) -> dict[str, float]:
    """A true term set from the term table (module docstring)."""
    sign = lambda: float(rng.choice([-1.0, 1.0]))  # noqa: E731
    true = {"g": sign() * rng.uniform(30, 300), "h": sign() * rng.uniform(30, 300)}
    for name in OPTIONAL:
        if rng.random() < 0.5:
            true[name] = sign() * math.exp(rng.uniform(math.log(0.3), math.log(30.0)))
    harmonics = selection.FAMILIES["low_harmonics"]
    for name in rng.choice(harmonics, size=int(rng.integers(0, 4)), replace=False):
        true[str(name)] = sign() * math.exp(rng.uniform(math.log(0.3), math.log(30.0)))
    return true


def effects(data: selection.Data, true: dict[str, float], noise: float) -> dict[str, float]:
    """Secondary measure: each true term's |value| / sigma in the true model's fit at the true
    noise (CRLB): how well the run determines the term's coefficient."""
    names = list(true)
    x = {n: v * ARCSEC for n, v in true.items()}
    _, J, labels = data.linearize(names, x)  # whitened by 1 arcsec
    cov = np.linalg.pinv(J.T @ J) * noise**2  # rad^2 (J per whitened arcsec)
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None)) / ARCSEC
    return {n: abs(true[n]) / sig[j] if sig[j] > 0 else math.inf for j, n in enumerate(labels)}


def sky_effects(data: selection.Data, true: dict[str, float], noise: float) -> dict[str, float]:
    """Primary measure: each true term's effect on the sky, the RMS over the run's sightings of
    the sky displacement the term alone produces (TPOINT's sky-RMS convention: sqrt(sum of both
    components squared / N), the Jacobian column at the true values times the true value), in
    units of the sighting noise sigma (per component)."""
    names = list(true)
    x = {n: v * ARCSEC for n, v in true.items()}
    _, J, labels = data.linearize(names, x)  # whitened by 1 arcsec: J * x_rad is arcsec
    out = {}
    for j, n in enumerate(labels):
        d = J[:, j] * x[n]
        out[n] = math.sqrt(float(d @ d) / max(data.n, 1)) / noise
    return out


def simulated_rows(runs: int, seed: int) -> list[dict]:
    rows = []
    master = np.random.default_rng(seed)
    seeds = master.integers(0, 2**31, runs)
    for i, sd in enumerate(seeds):
        rng = np.random.default_rng(int(sd))
        n = int(rng.integers(40, 201))
        noise = float(rng.uniform(1.0, 3.0))
        true = draw_truth(rng)
        s = selection.fixed_mount_session(rng, n, true, noise)
        data = selection.Data([s])
        eff = sky_effects(data, true, noise)
        eff_param = effects(data, true, noise)
        t0 = time.perf_counter()
        names, block = selection.search_run(data, START, selection.parse_candidates(None),
                                            alpha=ALPHA, **SEARCH)  # fmt: skip
        dt = time.perf_counter() - t0
        strong = [t for t in true if eff[t] > 3.0]
        strong_param = [t for t in true if eff_param[t] > 3.0]
        missed_param = [t for t in strong_param if t not in names]
        missed = [t for t in strong if t not in names]
        spurious = [t for t in names if t not in true]
        cv_true = selection.cross_validated_rms(data, list(true),
                                                selection.assign_folds(data.group))  # fmt: skip
        rss_true = selection.fit(data, list(true)).rss
        rss_chosen = selection.fit(data, names).rss
        alias_better = None  # a spurious near alias: does it fit better than the true partner?
        alt = [ALIAS.get(t, t) if t in spurious else t for t in names]
        if spurious and all(ALIAS.get(t) in true for t in spurious) and len(set(alt)) == len(alt):
            alias_better = bool(rss_chosen < selection.fit(data, alt).rss)
        rows.append({
            "run": i, "seed": int(sd), "stars": n, "noise_arcsec": noise,
            "true_terms": " ".join(true), "chosen_terms": " ".join(names),
            "strong_terms": " ".join(strong),
            "weak_true_terms": " ".join(t for t in true if eff[t] <= 3.0),
            "missed_strong": " ".join(missed), "spurious": " ".join(spurious),
            "kept_every_strong": not missed, "added_spurious": bool(spurious),
            "min_effect_missed": min((eff[t] for t in missed), default=math.nan),
            "missed_strong_param": " ".join(missed_param),
            "kept_every_strong_param": not missed_param,
            "cv_rms_chosen": block["cross_validated_rms_arcsec"], "cv_rms_true": cv_true,
            "chosen_fits_as_well": bool(rss_chosen <= rss_true),
            "alias_fits_better": alias_better,
            "n_chosen": len(names), "n_true": len(true),
            "time_s": dt,
            "effects": " ".join(f"{t}:{eff[t]:.1f}" for t in true),
            "param_effects": " ".join(f"{t}:{eff_param[t]:.1f}" for t in true),
        })  # fmt: skip
        if (i + 1) % 10 == 0:
            print(f"  {i + 1}/{runs} runs", flush=True)
    return rows


def power_table(rows: list[dict], key: str = "effects") -> pd.DataFrame:
    """Per bin of true effect (``key``: ``effects`` on the sky, ``param_effects`` |value| /
    sigma): how many true terms, the fraction kept."""
    items = []
    for r in rows:
        chosen = set(r["chosen_terms"].split())
        for part in r[key].split():
            name, e = part.rsplit(":", 1)
            items.append((float(e), name in chosen))
    df = pd.DataFrame(items, columns=["effect", "kept"])
    bins = [0, 2, 3, 4, 5, 10, np.inf]
    labels = ["<2", "2-3", "3-4", "4-5", "5-10", ">10"]
    df["bin"] = pd.cut(df["effect"], bins, labels=labels, right=False)
    out = df.groupby("bin", observed=False)["kept"].agg(["count", "mean"]).reset_index()
    return out.rename(columns={"bin": "true effect (sigma)", "count": "terms",
                               "mean": "fraction kept"})  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument("--name", default="term_selection")
    p.add_argument("--no-auxtel", action="store_true", help="the simulated part only")
    p.add_argument(
        "--alpha",
        type=float,
        default=selection.DEFAULT_ALPHA,
        help="the search's alpha (default the CLI's)",
    )
    p.add_argument("--no-pairs", action="store_true", help="no sine/cosine harmonic pairs")
    p.add_argument("--no-settle", action="store_true", help="no joint step on c b tf tx")
    p.add_argument("--one-start", action="store_true", help="no second search from nothing")
    p.add_argument("--no-one-se", action="store_true", help="no one-standard-error rule")
    p.add_argument(
        "--branches",
        type=int,
        default=None,
        help="searches that deviate from a path at one step (default the CLI's)",
    )
    a = p.parse_args(argv)
    global ALPHA
    ALPHA = a.alpha
    SEARCH.update({"pairs": not a.no_pairs, "settle": not a.no_settle,
                   "two_starts": not a.one_start, "one_se": not a.no_one_se})  # fmt: skip
    if a.branches is not None:
        SEARCH["branches"] = a.branches
    t0 = time.perf_counter()
    print("(a) AuxTel runs against TPOINT's published models (CV: 5 folds by star, seed 24)")
    aux = [] if a.no_auxtel else auxtel_rows()
    print(f"(b) {a.runs} simulated fixed-mount runs")
    sim = simulated_rows(a.runs, a.seed)
    simdf = pd.DataFrame(sim)
    targets = []
    summary_rows = []
    if aux:
        auxdf = pd.DataFrame(aux)
        met = int(np.sum(auxdf["default_cv_rms"] <= auxdf["tpoint_cv_rms"] * (1 + 1e-9)))
        met_wide = int(np.sum(auxdf["wide_cv_rms"] <= auxdf["tpoint_cv_rms"] * (1 + 1e-9)))
        targets.append(Target("AuxTel models whose default chosen CV RMS <= TPOINT's (of "
                              f"{len(auxdf)})", met, ">=", len(auxdf)))  # fmt: skip
        targets.append(Target(f"AuxTel models whose wide chosen CV RMS <= TPOINT's (of "
                              f"{len(auxdf)})", met_wide, ">=", len(auxdf)))  # fmt: skip
        for r in aux:
            summary_rows.append({
                "run": r["run"], "stars": r["stars"], "TPOINT terms": r["tpoint_terms"],
                "TPOINT CV RMS": r["tpoint_cv_rms"],
                "chosen (default candidates)": r["default_terms"],
                "default CV RMS": r["default_cv_rms"],
                "chosen (wide candidates)": r["wide_terms"], "wide CV RMS": r["wide_cv_rms"],
            })  # fmt: skip
    keep = float(simdf["kept_every_strong"].mean()) if len(simdf) else math.nan
    keep_param = float(simdf["kept_every_strong_param"].mean()) if len(simdf) else math.nan
    spur = float(simdf["added_spurious"].mean()) if len(simdf) else math.nan
    targets.append(Target("simulated runs keeping every true term whose sky effect exceeds 3 "
                          "sigma", 100 * keep, ">=", 95.0, "%"))  # fmt: skip
    targets.append(Target("simulated runs adding a spurious term", 100 * spur, "<=", 10.0, "%"))
    missed = simdf[~simdf["kept_every_strong"]] if len(simdf) else simdf
    alias = int(missed["chosen_fits_as_well"].sum()) if len(missed) else 0
    aliased = sum(1 for r in sim if r["spurious"] and all(
        ALIAS.get(t) in r["missed_strong"].split() + r["weak_true_terms"].split()
        for t in r["spurious"].split()))  # fmt: skip
    n_spur = int(simdf["added_spurious"].sum()) if len(simdf) else 0
    alias_better = sum(1 for r in sim if r["alias_fits_better"])
    power = power_table(sim)
    power_param = power_table(sim, "param_effects")
    summary = pd.DataFrame(summary_rows)
    if len(summary):
        print()
        print(summary.to_string(index=False))
    print()
    print(power.to_string(index=False))
    print()
    print_targets(targets)
    rows = pd.concat([pd.DataFrame(aux).assign(part="auxtel"), simdf.assign(part="simulated")],
                     ignore_index=True)  # fmt: skip
    if "seed" in rows:  # an integer column (the AuxTel rows have none): no 7-digit float
        rows["seed"] = rows["seed"].astype("Int64")
    from .runner import markdown_table

    ratio = float(np.median(simdf["cv_rms_chosen"] / simdf["cv_rms_true"]))
    notes = [
        "Simulated runs: kept fraction of the true terms per bin of true effect on the sky (the "
        "RMS over the run's sightings of the sky displacement the term produces, in units of "
        "the sighting noise sigma; the primary measure, module docstring):",
        "",
        markdown_table(power),
        "",
        "Secondary measure, as before: per bin of |value| / sigma of the term in the true "
        "model's fit at the true noise (how well the run determines the coefficient). Runs "
        f"keeping every true term above 3 sigma by this measure: {100 * keep_param:.0f} %.",
        "",
        markdown_table(power_param),
        "",
        f"Of the {len(missed)} simulated runs that missed a true term of sky effect above 3 "
        f"sigma, {alias} chose a model whose residual sum of squares is at most the true "
        f"model's (the data cannot tell the chosen set from the true one). Of the {n_spur} runs "
        f"adding a spurious term, {aliased} added only the near alias of a true term left out "
        f"(c for b or the reverse, tf for tx or the reverse); in {alias_better} of them the "
        "chosen set fits the data better (lower residual sum of squares) than the same set with "
        "the true partner in the alias's place (`alias_fits_better`).",
        "",
        f"Median search time per simulated run {simdf['time_s'].median():.2f} s; "
        f"median CV RMS chosen / true model {ratio:.4f}.",
        "",
        "Every run in `term_selection.csv` (part = auxtel | simulated: true, chosen, missed and "
        "spurious terms; `effects` each true term's sky effect, `param_effects` its |value| / "
        "sigma; `kept_every_strong_param` the secondary measure's outcome).",
    ]  # fmt: skip
    write_results(a.name, rows, summary if len(summary) else power, title="Term selection by "
                  "evidence (compare --select-terms)", targets=targets, notes=notes,
                  elapsed_s=time.perf_counter() - t0)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
