"""A resonance in the residuals the fitted model lacks: the hint of dynamic deck flexure
(issue 23; docs/drift.md, "Gauss-Markov processes").

The deck between the INS and a theodolite bends in the waves: the sky residuals of a model
with constant mounting tilts then oscillate at the deck's natural period. :func:`resonance_hint`
is the periodogram test of that, kept apart from the registered checks
(:mod:`inscal_fg.diagnostics.checks`, whose orchestration is not touched here): the residuals
whitened by their robust scale, each pass's mean removed, a sine and cosine fitted at every
trial frequency to both components; the largest power over the band against white noise
(chi-square with 4 degrees of freedom at one frequency, the band's number of independent
frequencies for the maximum). A residual oscillation at the roll period can also be an INS
time delay: the whiteness check's latency test decides that first (docs/compare.md).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..model.frames import ARCSEC

BAND_S = (2.0, 30.0)
"""The periods searched (s): a ship's deck modes."""
OVERSAMPLE = 4
LEVEL = 0.001
"""The false-alarm probability below which the hint fires."""


def _passes(t: np.ndarray, passes: np.ndarray | None) -> np.ndarray:
    """Each sighting's pass: the given ids, else runs of sightings without a gap of more than
    five times the median spacing."""
    if passes is not None:
        return np.unique(np.asarray(passes), return_inverse=True)[1]
    dt = np.diff(t)
    step = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 1.0
    return np.concatenate([[0], np.cumsum(dt > 5.0 * step)])


def resonance_hint(
    t_s: np.ndarray,
    residuals_rad: np.ndarray,
    passes: np.ndarray | None = None,
    *,
    band_s: tuple[float, float] = BAND_S,
    level: float = LEVEL,
    terms: tuple[str, ...] = ("tilt_bow", "tilt_stbd"),
) -> dict[str, Any]:
    """The resonance test of one fit's sky residuals ``residuals_rad`` (N, 2: azimuth times
    cos E, elevation) at times ``t_s``: ``{"status": "failed" | "passed" | "not_applicable",
    "period_s", "amplitude_arcsec" (of the oscillation, both components together),
    "statistic" (twice the peak power, chi2_4 at one frequency), "false_alarm" (over the
    band's independent frequencies), "frequencies", "advice"}``. Not applicable with fewer
    than 50 sightings or a span shorter than twice the band's longest period."""
    t = np.asarray(t_s, dtype=float)
    r = np.asarray(residuals_rad, dtype=float).reshape(-1, 2)
    ok = np.all(np.isfinite(r), axis=1) & np.isfinite(t)
    t, r = t[ok], r[ok]
    out: dict[str, Any] = {"status": "not_applicable", "period_s": None, "advice": None}
    span = float(t.max() - t.min()) if t.size else 0.0
    if t.size < 50 or span < 2.0 * band_s[1]:
        return out
    g = _passes(t, None if passes is None else np.asarray(passes)[ok])
    n_g = int(g.max()) + 1
    counts = np.bincount(g, minlength=n_g).astype(float)

    def demean(a: np.ndarray) -> np.ndarray:  # each pass's mean removed (columns)
        means = np.stack([np.bincount(g, a[:, c], n_g) for c in range(a.shape[1])], 1)
        return a - (means / counts[:, None])[g]

    y = demean(r)
    scale = 1.4826 * float(np.median(np.abs(y))) or float(np.std(y)) or 1.0
    y = y / scale
    f_lo, f_hi = 1.0 / band_s[1], 1.0 / band_s[0]
    n_ind = max(1, int(math.ceil((f_hi - f_lo) * span)))
    freqs = np.linspace(f_lo, f_hi, OVERSAMPLE * n_ind + 1)
    best = (-1.0, 0.0, 0.0)
    for f in freqs:
        w = 2.0 * math.pi * f * t
        X = demean(np.stack([np.cos(w), np.sin(w)], 1))
        XtX = X.T @ X
        try:
            B = np.linalg.solve(XtX, X.T @ y)  # (2 regressors, 2 components)
        except np.linalg.LinAlgError:
            continue
        power = float(np.sum(B * (XtX @ B)))  # the fitted sum of squares, both components
        if power > best[0]:
            best = (power, f, float(np.sqrt(np.sum(B**2))) * scale)
    power, f, amp = best
    if power < 0:
        return out
    p_one = math.exp(-power / 2.0) * (1.0 + power / 2.0)  # chi2_4 survival at `power`
    fap = -math.expm1(n_ind * math.log1p(-p_one)) if p_one < 1.0 else 1.0  # (tiny: exact)
    period = 1.0 / f
    out.update(
        status="failed" if fap < level else "passed",
        period_s=period,
        amplitude_arcsec=amp / ARCSEC,
        statistic=power,
        false_alarm=fap,
        frequencies=n_ind,
    )
    if out["status"] == "failed":
        sig = max(amp / ARCSEC / math.sqrt(2.0), 0.1)
        ex = " ".join(
            f"--process {nm}=gm2:zeta=0.1,period_s={period:.3g},sigma_arcsec={sig:.2g}"
            for nm in terms
        )
        out["advice"] = (
            f"the residuals oscillate at {period:.3g} s ({amp / ARCSEC:.2g} arcsec, false-alarm "
            f"probability {fap:.2g}), a resonance the fitted model lacks: when it is not an INS "
            f"time delay (the latency test), the deck flexes; declare the mounting tilts "
            f"second-order processes, e.g. {ex} (docs/drift.md)"
        )
    return out


NAME = "resonance"
"""The registered check's name (the JSON's ``checks.items.resonance``)."""


def check_resonance(
    fr: Any, params: tuple[str, ...] | list[str], latency_failed: bool = False
) -> Any:
    """The registered form of :func:`resonance_hint` (inscal_fg/diagnostics/check_registry.py):
    the test on a fit's kept sightings ``fr`` (:class:`inscal_fg.checks.FitResiduals`: time
    order, pass labels; the residuals in rad, ``z * sky_sigma * s0``) as a
    :class:`inscal_fg.checks.Check`. Its advice names the processes to declare, ``--process
    tilt_bow=gm2:auto`` (the hyperparameters fitted; docs/drift.md) or with the periodogram's
    period and amplitude as settings, for the mounting tilts the model fits (``params``);
    after a failed latency test (``latency_failed``) it says to fit the delay first."""
    from .checks import Check

    r = np.asarray(fr.z) * np.asarray(fr.sky_sigma) * float(fr.s0)
    h = resonance_hint(fr.t_s, r, fr.labels)
    threshold = {"false_alarm_max": LEVEL, "band_s": list(BAND_S)}
    if h["status"] == "not_applicable":
        return Check(
            NAME, "not_applicable", threshold=threshold,
            message=f"fewer than 50 sightings or a span under {2 * BAND_S[1]:g} s: no "
            "periodogram over the deck modes' band",
        )  # fmt: skip
    stat = {
        "period_s": h["period_s"],
        "amplitude_arcsec": h["amplitude_arcsec"],
        "power": h["statistic"],
        "false_alarm": h["false_alarm"],
        "frequencies": h["frequencies"],
    }
    what = (
        f"peak at {h['period_s']:.3g} s, {h['amplitude_arcsec']:.2g} arcsec, false-alarm "
        f"probability {h['false_alarm']:.2g}"
    )
    if h["status"] == "passed":
        return Check(NAME, "passed", stat, threshold, f"no resonance ({what})")
    tilts = [p for p in ("tilt_bow", "tilt_stbd") if p in params] or ["tilt_bow", "tilt_stbd"]
    sig = max(h["amplitude_arcsec"] / math.sqrt(2.0), 0.1)
    auto = " ".join(f"--process {p}=gm2:auto" for p in tilts)
    given = f"{tilts[0]}=gm2:zeta=0.1,period_s={h['period_s']:.3g},sigma_arcsec={sig:.2g}"
    advice = (
        f"the residuals oscillate at {h['period_s']:.3g} s, a resonance the model lacks: the "
        f"deck flexes; declare the mounting tilts second-order processes, {auto} (the "
        f"hyperparameters fitted), or give them, e.g. --process {given} (docs/drift.md)"
    )
    if latency_failed:
        advice = (
            "fit the INS time delay first (the latency test failed: --params ...,latency); "
            + ("if the oscillation stays, " + advice)
        )
    return Check(NAME, "failed", stat, threshold, f"a resonance in the residuals ({what})", advice)
