"""False alarms and power of the fixed mount's sky check (issue 24).

Each trial simulates a fixed-mount pointing run (a telescope on the ground: attitude zero,
times that are observation indices, as an INDAT run without sidereal times): 40-200 stars
(uniform in number, seeded) spread over the sky (azimuth uniform, elevation 15-85 deg
uniform in sin E), TPOINT's basic eight terms drawn at random (tilts and collimation up to
30 arcsec, index errors up to 300 arcsec, flexures up to 20 arcsec), readings with 1 arcsec
of white noise per sky component. The factor graph fits the same eight terms (the model is
right), and the ``sky_structure`` check (inscal_fg/diagnostics/sky_checks.py) runs on the fit:
every failure is a false alarm. The power column repeats the trials with one harmonic term
the model lacks (``HESA2`` of ``--power-arcsec``, default 2 arcsec) added to the readings.

Score: the false-alarm rate with its 95 % Clopper-Pearson upper bound, against the checks'
family level (0.5 %, inscal_fg.checks.ALPHA) and the benchmarks' 2 % per check; the power.

Run:   python -m benchmarks.sky_check_false_alarms [--trials 100] [--seed 24]
       (about 10 s per 100 trials on one core)
Writes benchmarks/results/sky_check_false_alarms.{csv,md}.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd
from inscal_fg.checks import ALPHA, fit_residuals
from inscal_fg.frames import ARCSEC, THEODOLITE_PARAMS, Model, predict_reading
from inscal_fg.session import Session
from inscal_fg.sky_checks import check_sky

from inscal_fg import factors

RESULTS = Path(__file__).resolve().parent / "results"
SCALES = {"tilt_bow": 30, "tilt_stbd": 30, "c": 30, "b": 30, "g": 300, "h": 300, "tf": 20,
          "tx": 20}  # fmt: skip
"""Largest |value| (arcsec) of each basic term drawn."""


def fixed_mount_session(
    seed: int, n: int | None = None, extra: dict[str, float] | None = None, noise: float = 1.0
) -> tuple[Session, dict[str, float]]:
    """A simulated fixed-mount session (module docstring) and its true terms (arcsec);
    ``extra``: further terms (``{"HESA2": 2.0}``, arcsec) in the readings, not in the truth's
    basic set."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(40, 201)) if n is None else n
    az = rng.uniform(0.0, 2 * np.pi, n)
    el = np.arcsin(rng.uniform(np.sin(np.radians(15.0)), np.sin(np.radians(85.0)), n))
    truth = {p: float(rng.uniform(-1, 1) * SCALES[p]) for p in THEODOLITE_PARAMS}
    names = tuple(THEODOLITE_PARAMS) + tuple(extra or {})
    model = Model("euler", names)
    x = np.array([{**truth, **(extra or {})}[p] for p in names]) * ARCSEC
    zeros = np.zeros(n)
    a, e, _ = predict_reading(az, el, zeros, zeros, zeros, x, model)
    a = a + rng.normal(0.0, noise, n) * ARCSEC / np.cos(e)
    e = e + rng.normal(0.0, noise, n) * ARCSEC
    s = Session(
        path=None, row=np.arange(2, n + 2), t_s=np.arange(n, dtype=float),
        theo_az=np.mod(a, 2 * np.pi), theo_el=e, roll=zeros.copy(), pitch=zeros.copy(),
        heading=zeros.copy(), ref_az=az, ref_el=el,
        extra=pd.DataFrame({"indat_record": np.arange(1, n + 1)}),
        source_format="tpoint", times="index",
    )  # fmt: skip
    return s, truth


def sky_trial(seed: int, extra: dict[str, float] | None = None) -> dict:
    """One trial: the session, the right basic model's fit, the sky check's verdict."""
    s, _ = fixed_mount_session(seed, extra=extra)
    est = factors.solve(s, Model("euler", THEODOLITE_PARAMS))
    c = check_sky(s, fit_residuals(s, est), est.model.params)
    return {
        "seed": seed,
        "n": s.n,
        "status": c.status,
        "max_F": c.statistic.get("max_F"),
        "max_term": c.statistic.get("max_term"),
        "F_critical": c.threshold.get("F_max"),
        "terms": " ".join(c.details.get("terms", [])),
    }


def clopper_pearson_upper(k: int, n: int, level: float = 0.95) -> float:
    """The exact binomial upper bound of a rate k/n (one-sided ``level``)."""
    from scipy.stats import beta

    return 1.0 if k == n else float(beta.ppf(level, k + 1, n - k))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=24)
    ap.add_argument("--power-arcsec", type=float, default=2.0)
    args = ap.parse_args(argv)
    seeds = [args.seed * 1000 + i for i in range(args.trials)]
    t0 = time.perf_counter()
    null = pd.DataFrame([sky_trial(s) for s in seeds])
    t_null = time.perf_counter() - t0
    alt = pd.DataFrame([sky_trial(s, {"HESA2": args.power_arcsec}) for s in seeds])
    k = int((null["status"] == "failed").sum())
    n = len(null)
    detected = int(alt["terms"].str.split().map(lambda t: "HESA2" in t).sum())
    RESULTS.mkdir(exist_ok=True)
    both = pd.concat([null.assign(case="right model"),
                      alt.assign(case=f"HESA2 {args.power_arcsec:g} arcsec left out")])  # fmt: skip
    both.to_csv(RESULTS / "sky_check_false_alarms.csv", index=False)
    lines = [
        "# The fixed mount's sky check: false alarms and power",
        "",
        f"`python -m benchmarks.sky_check_false_alarms --trials {args.trials} --seed "
        f"{args.seed} --power-arcsec {args.power_arcsec:g}`: {n} simulated fixed-mount "
        "sessions of 40-200 stars (1 arcsec noise), the basic eight terms fitted.",
        "",
        "| case | trials | failed | rate | 95 % upper bound | target |",
        "|---|---|---|---|---|---|",
        f"| right model (false alarms) | {n} | {k} | {k / n:.3f} | "
        f"{clopper_pearson_upper(k, n):.3f} | family level {ALPHA:g}; <= 0.02 |",
        f"| HESA2 of {args.power_arcsec:g} arcsec left out (named HESA2) | {n} | {detected} | "
        f"{detected / n:.3f} | | power |",
        "",
        f"Largest F over the right-model trials: {null['max_F'].max():.2f} (critical "
        f"{null['F_critical'].min():.2f}-{null['F_critical'].max():.2f}); "
        f"{t_null:.1f} s for the {n} right-model trials (fit and check).",
        "",
    ]
    text = "\n".join(lines)
    (RESULTS / "sky_check_false_alarms.md").write_text(text)
    print(text)
    return 0 if math.isfinite(k) else 1


if __name__ == "__main__":
    raise SystemExit(main())
