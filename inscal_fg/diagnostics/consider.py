"""The consider covariance of a constant fit: its sigmas when the INS terms and the mounting
tilts may follow slow random walks that the model checks did not flag (issue 26).

A constant fit's model-based covariance ``C = (A^T A + prior)^-1`` (A: the whitened Jacobian,
s0 included) holds when the residuals are white. A slow drift of a parameter ``d`` over the
session adds ``A_d(t) delta_d(t)`` to the whitened residuals; its part inside the columns of A
never shows in the residuals, but moves the estimate by

    dx = C sum_i A_i^T A_id (delta_d(t_i) - mean delta_d)

(the truth of a drifting parameter is its mean over the sightings: what a constant fit
estimates). For ``delta_d`` a random walk of intensity ``q_d`` (rad/sqrt(s)) the covariance of
``dx`` is exact and cheap: with ``g_i = A_i^T A_id`` (k-vector, the two residual rows summed),
centred ``g~_i = g_i - mean g`` and ``G(s) = sum_{t_i > s} g~_i`` (a step function between the
sorted sighting times), ``Cov(dx) = C [q_d^2 integral G(s) G(s)^T ds] C`` because
``Cov(W(t_i), W(t_j)) = min(t_i, t_j) = integral 1[s < t_i] 1[s < t_j] ds``. ``C + sum_d
Cov(dx_d)`` is the **consider covariance** of the constant estimator, the walks being the
considered (not estimated) parameters (Schmidt 1966; Tapley, Schutz and Born, *Statistical
Orbit Determination*, 2004, sec. 6.3; Bierman 1977, ch. VI). O(n k^2) from the fit's own
whitened Jacobian, no second solve.

The intensities come from the data: for each candidate (the INS terms and the tilts, one of
each pair the session cannot tell apart) the random-walk restricted likelihood of the fit's
residuals over the passes, the same machinery as the whiteness check and ``--random-walk
auto`` (:func:`inscal_fg.checks.reml`, maximised by :func:`inscal_fg.checks._best_tau`). A
candidate is considered when its likelihood ratio against a constant exceeds
:data:`CONSIDER_LR`: the statistic of ``q > 0`` on the boundary is ``1/2 chi2_0 + 1/2 chi2_1``
under the null (Self and Liang 1987), so ``CONSIDER_LR = 1.64`` is the one-sided 10 % test of
each candidate. The walks that pass are refitted jointly (coordinate ascent, as the whiteness
check) and enter with their maximum-likelihood intensities (or, ``upper``, their profile
upper limits).

**Not delivered by compare (issue 26 stays open).** At the true intensities this covariance is
right (error/sigma RMS 0.6-1.26 over benchmarks/slow_drift.py's drifting sessions, within its
sampling noise); with intensities read from the data none of the rules tried meets both of
the issue's targets: one session's intensity is very uncertain (a plug-in sigma is ruled by the
sessions whose estimate came out small), and 12-24 % of the drifting sessions whose checks pass
show no evidence of drift at all (likelihood ratio below 0.71, as 70 % of the white ones).
The measurements and the choice left: docs/sigmas_under_drift.md.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..model.frames import ARCSEC, INS_PARAMS, TILT_PARAMS
from . import checks as ck

CONSIDER_LR: float = 1.64
"""Likelihood ratio (random walk against constant) above which a candidate's walk is
considered: the one-sided 10 % point of the boundary mixture 1/2 chi2_0 + 1/2 chi2_1."""
CANDIDATES: tuple[str, ...] = INS_PARAMS["euler"] + INS_PARAMS["level"] + TILT_PARAMS
"""The parameters that may drift over a session (the INS errors and the mounting tilts)."""


def candidates(fr: ck.FitResiduals, st: ck.SegmentStats) -> list[int]:
    """Indices of the model's candidates, one of each group the session cannot tell apart
    (droll and tilt_stbd enter as one rotation: a walk on one is a walk on both; the INS
    term is kept)."""
    params = list(fr.est.model.params)
    idx = [j for j, p in enumerate(params) if p in CANDIDATES]
    groups = ck._equivalent_groups(st, idx)
    out: list[int] = []
    for j in idx:
        if any(i in out for i in groups[j]):
            continue
        out.append(j)
    return out


def upper_tau(st: ck.SegmentStats, drift: list[int], tau: np.ndarray, a: int, delta: float):
    """The profile upper limit of walk ``a``'s intensity (the others held): the tau above the
    maximum ``tau[a]`` where twice the log-likelihood has dropped by ``delta`` (bisection on
    log tau; delta = 1: the one-sided 84 % limit, 2.71: 95 %)."""
    l_max = ck.reml(st, drift, tau)[0]
    lo, hi = math.log(tau[a]), math.log(tau[a]) + 12.0
    t = tau.copy()
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        t[a] = math.exp(mid)
        if 2.0 * (l_max - ck.reml(st, drift, t)[0]) < delta:
            lo = mid
        else:
            hi = mid
    return math.exp(lo)


def walk_rates(
    st: ck.SegmentStats, cand: list[int], lr_min: float = CONSIDER_LR, upper: float | None = None
) -> dict:
    """Each candidate's likelihood ratio alone against a constant fit and the joint
    intensities of those above ``lr_min``: ``{"lr": {j: LR}, "alone": {j: q rad/sqrt(s) of the
    walk alone}, "walks": {j: q rad/sqrt(s)}}``
    (the maximum-likelihood intensities, or with ``upper`` each walk's profile upper limit at
    a drop of ``upper``: :func:`upper_tau`)."""
    l0, _ = ck.reml_constant(st)
    lr: dict[int, float] = {}
    tau1: dict[int, float] = {}
    alone: dict[int, float] = {}
    for j in cand:
        t_best, l_best = ck._best_tau(st, [j], np.array([ck.TAU_GRID_ARCSEC[0] * ARCSEC]), 0)
        lr[j] = max(2.0 * (l_best - l0), 0.0)
        tau1[j] = t_best
        alone[j] = t_best * math.sqrt(ck.reml(st, [j], np.array([t_best]))[1])
    drift = [j for j in cand if lr[j] > lr_min]
    tau = np.array([tau1[j] for j in drift])
    if len(drift) > 1:
        for _sweep in range(2):
            for a in range(len(drift)):
                tau[a], _ = ck._best_tau(st, drift, tau, a)
    keep = [a for a in range(len(drift)) if tau[a] > 3.0 * ck.TAU_GRID_ARCSEC[0] * ARCSEC]
    drift, tau = [drift[a] for a in keep], tau[keep]
    sigma = math.sqrt(ck.reml(st, drift, tau)[1]) if drift else 1.0
    if upper is not None and drift:
        tau = np.array([upper_tau(st, drift, tau, a, upper) for a in range(len(drift))])
    return {
        "lr": lr,
        "alone": alone,
        "walks": {j: float(tau[a] * sigma) for a, j in enumerate(drift)},
    }


def walk_covariance(A: np.ndarray, t_s: np.ndarray, C: np.ndarray, walks: dict) -> np.ndarray:
    """``sum_d Cov(dx_d)`` (k, k) rad^2 of the module docstring: the estimate's covariance from
    random walks ``walks`` {column j: q rad/sqrt(s)} of the parameters, for whitened Jacobian
    rows A (n, 2, k) at times ``t_s`` (n,) in time order and the fit's covariance C (k, k)."""
    k = A.shape[2]
    S = np.zeros((k, k))
    if not walks or A.shape[0] < 2:
        return S
    dt = np.diff(np.asarray(t_s, dtype=float))
    for j, q in walks.items():
        g = np.einsum("nai,na->ni", A, A[:, :, j])
        g -= g.mean(axis=0)
        G = np.cumsum(g, axis=0)[:-1] * np.sqrt(np.maximum(dt, 0.0))[:, None]
        S += q**2 * (G.T @ G)
    return C @ S @ C


def consider(
    fr: ck.FitResiduals, lr_min: float = CONSIDER_LR, upper: float | None = None
) -> dict[str, Any] | None:
    """The consider covariance of the constant fit behind ``fr`` (kept sightings in time order,
    whitened Jacobian): ``{"cov": (k, k) rad^2, "walks": {NAME: q arcsec/sqrt(s)},
    "lr": {NAME: LR}, "alone": {NAME: q arcsec/sqrt(s) of its walk alone}, "threshold":
    lr_min}`` (``cov`` is the fit's own where no walk passes), or None where it cannot be
    made (no Jacobian, fewer than 3 segments, no covariance).
    ``upper``: the walks at their profile upper limits (:func:`walk_rates`)."""
    est = fr.est
    if fr.A is None or est.cov is None:
        return None
    st = ck.segment_stats(fr)
    if st is None:
        return None
    cand = candidates(fr, st)
    rates = walk_rates(st, cand, lr_min, upper)
    C = np.asarray(est.cov, dtype=float)
    cov = C + walk_covariance(fr.A, fr.t_s, C, rates["walks"])
    params = est.model.params
    return {
        "cov": cov,
        "walks": {params[j]: q / ARCSEC for j, q in rates["walks"].items()},
        "lr": {params[j]: v for j, v in rates["lr"].items()},
        "alone": {params[j]: q / ARCSEC for j, q in rates["alone"].items()},
        "threshold": lr_min,
    }


LEVEL_ROTATIONS: tuple[str, ...] = ("droll", "dpitch", "eps_n", "eps_e", "tilt_bow", "tilt_stbd")
"""The candidates that rotate the sight line about a horizontal axis: the INS level terms
(earth-level for ``level``, ship-level for ``euler``) and the mounting tilts (ship-level).
Within one pass the ship holds its heading, so a walk of any of them is, pass by pass, a walk
of a combination of the others: the session's likelihood cannot say which one walks, and
splits the evidence among them (benchmarks/slow_drift.py: the ``eps_n``, ``eps_e`` walk is
found on a tilt in about half of its sessions). Their consider effects differ by up to 10x
(a walk of ``eps_n`` moves ``tilt_bow`` far more than a walk of ``tilt_bow`` does)."""


def level_group(params: tuple[str, ...] | list[str], j: int) -> list[int]:
    """The columns a walk found on column ``j`` may belong to: the model's
    :data:`LEVEL_ROTATIONS` when ``params[j]`` is one of them, else ``[j]``."""
    if params[j] not in LEVEL_ROTATIONS:
        return [j]
    return [i for i, p in enumerate(params) if p in LEVEL_ROTATIONS]


def unit_walk_variances(
    A: np.ndarray, t_s: np.ndarray, C: np.ndarray, cols: list[int]
) -> dict[int, np.ndarray]:
    """``{j: diag(walk_covariance(.., {j: 1}))}`` (k,) rad^2 per (rad/sqrt(s))^2: the
    variances a unit-intensity walk of column ``j`` adds to each parameter (the consider
    covariance is linear in q^2, so any intensity is a scaling)."""
    return {j: np.diag(walk_covariance(A, t_s, C, {j: 1.0})).copy() for j in cols}


def envelope_variances(
    params: tuple[str, ...] | list[str],
    C: np.ndarray,
    walks: dict[int, float],
    unit: dict[int, np.ndarray],
) -> np.ndarray:
    """The consider variances (k,) rad^2 with each walk's attribution left open: a walk found
    on column ``j`` at intensity ``q_j`` (rad/sqrt(s)) adds ``q_j^2 max_{i in group(j)}
    unit[i]`` (elementwise over the parameters; :func:`level_group`), i.e. it is counted as a
    walk of whichever member of its group moves each parameter most (a worst case over the
    attributions the data cannot tell apart, as the envelope over candidates of a consider
    analysis with an ambiguous error source: Tapley, Schutz and Born 2004, sec. 6.3). Walks
    are independent, so their contributions add. ``unit``: :func:`unit_walk_variances` of
    every column of the groups."""
    v = np.diag(np.asarray(C, dtype=float)).copy()
    for j, q in walks.items():
        v += q**2 * np.max([unit[i] for i in level_group(params, j)], axis=0)
    return v


def consider_envelope(
    fr: ck.FitResiduals, lr_min: float = CONSIDER_LR, unit: dict[int, np.ndarray] | None = None
) -> dict[str, Any] | None:
    """:func:`consider` with the walks' attribution left open (:func:`envelope_variances`):
    ``{"var": (k,) rad^2, "walks": {NAME: q arcsec/sqrt(s)}, "lr": {NAME: LR}, "unit": the unit
    variances used}``, or None where :func:`consider` cannot be made. Variances only (an
    elementwise maximum is not a covariance matrix). Measured in benchmarks/slow_drift.py,
    not delivered (docs/sigmas_under_drift.md)."""
    est = fr.est
    if fr.A is None or est.cov is None:
        return None
    st = ck.segment_stats(fr)
    if st is None:
        return None
    params = est.model.params
    rates = walk_rates(st, candidates(fr, st), lr_min)
    C = np.asarray(est.cov, dtype=float)
    if unit is None:
        cols = sorted({i for j in rates["walks"] for i in level_group(params, j)})
        unit = unit_walk_variances(fr.A, fr.t_s, C, cols)
    return {
        "var": envelope_variances(params, C, rates["walks"], unit),
        "walks": {params[j]: q / ARCSEC for j, q in rates["walks"].items()},
        "lr": {params[j]: v for j, v in rates["lr"].items()},
        "unit": unit,
    }
