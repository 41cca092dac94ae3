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


SEGMENT_S: float = 300.0
"""Sessions longer than twice this are cut into consecutive segments of 300-600 s whose
periodograms add (Bartlett's average: chi2 with 4 K degrees of freedom over K segments): the
cost stays proportional to the sightings, not to sightings x span."""
MAX_SEGMENTS: int = 20
"""At most this many segments (evenly spread over the session) are tested."""
CHUNK_ELEMENTS: int = 2_000_000
"""Frequencies x sightings evaluated at once (memory: a few of these arrays of floats)."""


def _segments(t: np.ndarray, span: float) -> np.ndarray:
    """Each sighting's segment: consecutive SEGMENT_S slices of the span, the last one taking
    the remainder (a session under 2 SEGMENT_S is one segment)."""
    n_full = max(1, int(span // SEGMENT_S))
    return np.minimum(((t - t.min()) // SEGMENT_S).astype(int), n_full - 1)


def _chosen(n_seg: int) -> np.ndarray:
    return np.unique(np.linspace(0, n_seg - 1, min(n_seg, MAX_SEGMENTS)).round().astype(int))


def _powers(freqs: np.ndarray, t: np.ndarray, y: np.ndarray, groups: np.ndarray):
    """One segment's periodogram: at each frequency the fitted sum of squares of a sine and
    cosine (each pass's mean removed from them, as from ``y``) fitted to both components of
    ``y``, and the squared coefficients' sum; -inf where the regressors are degenerate. Uses
    sum((c - mean_p c)^2) = sum c^2 - sum_p n_p mean_p^2 and X^T y = C^T y (y has zero pass
    means), in blocks of :data:`CHUNK_ELEMENTS`."""
    from scipy import sparse

    u, inv = np.unique(groups, return_inverse=True)
    inv = inv.reshape(-1)
    n_g = u.size
    counts = np.bincount(inv, minlength=n_g).astype(float)
    G = sparse.csc_matrix((np.ones(t.size), (np.arange(t.size), inv)), shape=(t.size, n_g))
    power = np.empty(freqs.size)
    b2 = np.empty(freqs.size)
    step = max(1, CHUNK_ELEMENTS // max(t.size, 1))
    for a in range(0, freqs.size, step):
        w = 2.0 * math.pi * freqs[a : a + step, None] * t[None, :]
        C, S = np.cos(w), np.sin(w)
        sums = {"c": np.asarray((G.T @ C.T).T), "s": np.asarray((G.T @ S.T).T)}  # pass sums
        cc = np.sum(C * C, 1) - np.sum(sums["c"] ** 2 / counts, 1)
        ss = np.sum(S * S, 1) - np.sum(sums["s"] ** 2 / counts, 1)
        cs = np.sum(C * S, 1) - np.sum(sums["c"] * sums["s"] / counts, 1)
        bc, bs = C @ y, S @ y  # (freqs, 2 components)
        det = cc * ss - cs * cs
        good = det > 1e-12 * np.maximum(cc * ss, 1e-300)
        det = np.where(good, det, 1.0)
        pw = np.sum(ss[:, None] * bc**2 - 2 * cs[:, None] * bc * bs + cc[:, None] * bs**2, 1)
        # the coefficients: [cc cs; cs ss]^-1 [bc; bs] per component
        kc = (ss[:, None] * bc - cs[:, None] * bs) / det[:, None]
        ks = (cc[:, None] * bs - cs[:, None] * bc) / det[:, None]
        power[a : a + step] = np.where(good, pw / det, -np.inf)
        b2[a : a + step] = np.sum(kc**2 + ks**2, 1)
    return power, b2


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
    "statistic" (the peak power: chi2 with 4 K degrees of freedom at one frequency over K
    segments, :data:`SEGMENT_S`), "false_alarm" (over the band's independent frequencies of
    a segment), "frequencies", "segments", "advice"}``. Not applicable with fewer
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
    seg = _segments(t, span)
    keep = np.isin(seg, _chosen(int(seg.max()) + 1))
    t, r, g, seg = t[keep], r[keep], g[keep], seg[keep]
    groups = np.unique(seg * (int(g.max()) + 1) + g, return_inverse=True)[1].reshape(-1)
    n_g = int(groups.max()) + 1
    counts = np.bincount(groups, minlength=n_g).astype(float)
    means = np.stack([np.bincount(groups, r[:, c], n_g) for c in range(2)], 1) / counts[:, None]
    y = r - means[groups]  # each pass's mean removed (within its segment)
    scale = 1.4826 * float(np.median(np.abs(y))) or float(np.std(y)) or 1.0
    y = y / scale
    f_lo, f_hi = 1.0 / band_s[1], 1.0 / band_s[0]
    seg_span = max(float(np.ptp(t[seg == k])) for k in np.unique(seg))
    n_ind = max(1, int(math.ceil((f_hi - f_lo) * seg_span)))
    freqs = np.linspace(f_lo, f_hi, OVERSAMPLE * n_ind + 1)
    power = np.zeros(freqs.size)
    b2 = np.zeros(freqs.size)
    segs = np.unique(seg)
    for k in segs:
        rows = np.flatnonzero(seg == k)
        p_k, b_k = _powers(freqs, t[rows], y[rows], groups[rows])
        power += p_k
        b2 += b_k
    if not np.any(np.isfinite(power)):
        return out
    i = int(np.nanargmax(np.where(np.isfinite(power), power, -np.inf)))
    power, f = float(power[i]), float(freqs[i])
    amp = math.sqrt(b2[i] / segs.size) * scale
    dof_half = 2 * segs.size  # chi2 with 4 K degrees of freedom at one frequency
    x = power / 2.0
    p_one = math.exp(-x) * sum(x**j / math.factorial(j) for j in range(dof_half))
    p_one = min(p_one, 1.0)
    fap = -math.expm1(n_ind * math.log1p(-p_one)) if p_one < 1.0 else 1.0  # (tiny: exact)
    period = 1.0 / f
    out.update(
        status="failed" if fap < level else "passed",
        period_s=period,
        amplitude_arcsec=amp / ARCSEC,
        statistic=power,
        false_alarm=fap,
        frequencies=n_ind,
        segments=int(segs.size),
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
        "segments": h["segments"],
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
