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

The intensities are either **stated** (``compare --consider NAME=Q``: the INS's drift
specification, the textbook consider analysis) or read from the data (``auto``, the default):
for each candidate (the INS terms and the tilts, one of each pair the session cannot tell
apart) the random-walk restricted likelihood of the fit's residuals over the passes, the same
machinery as the whiteness check and ``--random-walk auto`` (:func:`inscal_fg.checks.reml`,
maximised by :func:`inscal_fg.checks._best_tau`). The rule (:func:`auto_threshold`, one
function so that a better one can replace it): a candidate is considered when its likelihood
ratio against a constant exceeds the Bonferroni point over the session's ``m`` candidates of
the boundary mixture ``1/2 chi2_0 + 1/2 chi2_1`` (Self and Liang 1987) at a family level of
:data:`AUTO_ALPHA`: ``P(chi2_1 > c) = 2 alpha / m`` (4.22 for the five candidates of a
level-model session). The walks that pass are refitted jointly (coordinate ascent, as the
whiteness check) and enter with their maximum-likelihood intensities.

**Delivered by compare** (:func:`deliver`, called after the model checks on a single ship
session with times): the estimate's covariance becomes the consider covariance where a walk is
considered (it is C plus a positive semi-definite term, so no sigma or combination shrinks);
the model-based one is kept beside it (``Estimate.cov_model``). Measured on
benchmarks/slow_drift.py (docs/sigmas_under_drift.md): the rule costs little on white sessions,
and it does not reach the issue's slow-drift target (error/sigma <= 1.2 on drifting sessions
whose checks pass), which no plug-in intensity from one session was found to reach: one
session's intensity is very uncertain, and many drifting sessions whose checks pass show no
evidence of drift at all (likelihood ratio below 0.71, as 70 % of the white ones).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..model.frames import ARCSEC, INS_PARAMS, TILT_PARAMS
from . import checks as ck

CONSIDER_LR: float = 1.64
"""The earlier (measured, not delivered) rule's fixed threshold: the one-sided 10 % point of
the boundary mixture 1/2 chi2_0 + 1/2 chi2_1 for each candidate (7 % mean inflation on white
sessions, docs/sigmas_under_drift.md); the benchmarks compare it with :func:`auto_threshold`."""
WALK_CHUNK: int = 20000
"""Rows per chunk of :func:`walk_information` (bounds its temporary arrays)."""
AUTO_ALPHA: float = 0.10
"""The family level of the ``auto`` rule over a session's candidates (:func:`auto_threshold`)."""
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


def walk_information(A: np.ndarray, t_s: np.ndarray, walks: dict) -> np.ndarray:
    """``S = sum_d q_d^2 integral G_d(s) G_d(s)^T ds`` (k, k) rad^-2 of the module docstring, so
    that the walks' covariance of the estimate is ``C S C``: random walks ``walks`` {column j:
    q rad/sqrt(s)} of the parameters, whitened Jacobian rows A (n, 2, k) at times ``t_s`` (n,)
    in time order. One pass over A for every walk, in chunks of rows (the prefix sums carried
    from chunk to chunk): O(n k) work a walk, 0.015-0.02 s of CPU a walk at 10^5 sightings."""
    k = A.shape[2]
    S = np.zeros((k, k))
    if not walks or A.shape[0] < 2:
        return S
    n = A.shape[0]
    w = np.sqrt(np.maximum(np.diff(np.asarray(t_s, dtype=float)), 0.0))  # (n - 1,)
    for j, q in walks.items():
        mean = np.zeros(k)
        for a in range(0, n, WALK_CHUNK):  # the mean of g_i = A_i^T A_ij over the sightings
            Ab = A[a : a + WALK_CHUNK]
            mean += Ab[:, 0, j] @ Ab[:, 0, :] + Ab[:, 1, j] @ Ab[:, 1, :]
        mean /= n
        carry = np.zeros(k)
        for a in range(0, n - 1, WALK_CHUNK):  # G_i = sum_{m <= i} (g_m - mean), i < n - 1
            b = min(a + WALK_CHUNK, n - 1)
            Ab = A[a:b]
            g = Ab[:, 0, :] * Ab[:, 0, j, None]
            g += Ab[:, 1, :] * Ab[:, 1, j, None]
            g -= mean
            G = np.cumsum(g, axis=0, out=g)
            G += carry
            carry = G[-1].copy()
            G *= (q * w[a:b])[:, None]
            S += G.T @ G
    return S


def walk_covariance(A: np.ndarray, t_s: np.ndarray, C: np.ndarray, walks: dict) -> np.ndarray:
    """``sum_d Cov(dx_d) = C S C`` (k, k) rad^2 of the module docstring
    (:func:`walk_information`'s ``S``): the estimate's covariance from random walks ``walks``
    {column j: q rad/sqrt(s)} of the parameters, for whitened Jacobian rows A (n, 2, k) at times
    ``t_s`` (n,) in time order and the fit's covariance C (k, k)."""
    return C @ walk_information(A, t_s, walks) @ C


def auto_threshold(m: int, alpha: float = AUTO_ALPHA) -> float:
    """The ``auto`` rule's likelihood-ratio threshold for a session of ``m`` candidates: the
    Bonferroni point of the boundary mixture 1/2 chi2_0 + 1/2 chi2_1 at family level ``alpha``,
    ``P(chi2_1 > c) = 2 alpha / m`` (m = 5: 4.22; m = 3: 3.36). The one place the data-driven
    rule is decided (a better rule replaces this function)."""
    return float(ck.chi2_isf(min(2.0 * alpha / max(m, 1), 1.0), 1))


def _segments(fr: ck.FitResiduals) -> Any:
    """The segment statistics a consider analysis of ``fr`` reads, or None where none can be
    made (no Jacobian, no covariance, fewer than 3 segments)."""
    if fr.A is None or fr.est.cov is None:
        return None
    return ck.segment_stats(fr)


def consider(
    fr: ck.FitResiduals, lr_min: float | None = None, upper: float | None = None
) -> dict[str, Any] | None:
    """The consider covariance of the constant fit behind ``fr`` (kept sightings in time order,
    whitened Jacobian): ``{"cov": (k, k) rad^2, "walks": {NAME: q arcsec/sqrt(s)},
    "lr": {NAME: LR}, "alone": {NAME: q arcsec/sqrt(s) of its walk alone}, "threshold":
    lr_min, "S": walk_information (k, k) rad^-2}`` (``cov`` is the fit's own where no walk
    passes), or None where it cannot be made (no Jacobian, fewer than 3 segments, no
    covariance). ``lr_min`` None: the ``auto`` rule's threshold (:func:`auto_threshold` over
    the session's candidates).
    ``upper``: the walks at their profile upper limits (:func:`walk_rates`)."""
    est = fr.est
    st = _segments(fr)
    if st is None:
        return None
    cand = candidates(fr, st)
    if lr_min is None:
        lr_min = auto_threshold(len(cand))
    rates = walk_rates(st, cand, lr_min, upper)
    C = np.asarray(est.cov, dtype=float)
    S = walk_information(fr.A, fr.t_s, rates["walks"])
    params = est.model.params
    return {
        "cov": C + C @ S @ C,
        "S": S,
        "walks": {params[j]: q / ARCSEC for j, q in rates["walks"].items()},
        "lr": {params[j]: v for j, v in rates["lr"].items()},
        "alone": {params[j]: q / ARCSEC for j, q in rates["alone"].items()},
        "threshold": lr_min,
    }


def stated(fr: ck.FitResiduals, walks_arcsec: dict[str, float]) -> dict[str, Any] | None:
    """The consider covariance of the constant fit behind ``fr`` at **stated** intensities
    ``walks_arcsec`` {NAME: q arcsec/sqrt(s)} (``--consider NAME=Q``: the INS's drift
    specification, whatever the session shows), with the candidates' likelihood ratios beside
    it (as :func:`consider`'s record; ``threshold`` None). None without a Jacobian or
    covariance; the likelihood ratios are empty with fewer than 3 segments."""
    est = fr.est
    if fr.A is None or est.cov is None:
        return None
    params = est.model.params
    st = ck.segment_stats(fr)
    rates = {"lr": {}, "alone": {}}
    if st is not None:
        rates = walk_rates(st, candidates(fr, st), math.inf)
    walks = {params.index(n): q * ARCSEC for n, q in walks_arcsec.items()}
    C = np.asarray(est.cov, dtype=float)
    S = walk_information(fr.A, fr.t_s, walks)
    return {
        "cov": C + C @ S @ C,
        "S": S,
        "walks": dict(walks_arcsec),
        "lr": {params[j]: v for j, v in rates["lr"].items()},
        "alone": {params[j]: q / ARCSEC for j, q in rates["alone"].items()},
        "threshold": None,
    }


# --------------------------------------------------------------------------------------------
# Delivered by compare: the rule, the estimate's covariance replaced, the record
# --------------------------------------------------------------------------------------------
REFERENCES_NOTE = (
    "not applied to the Kalman references (kalman_paper, ekf): they report their own filter "
    "covariance, beside the delivered estimate"
)
"""The record's ``references``: what the consider covariance does not touch."""
CHANGE_SHOWN: float = 0.01
"""A sigma the consider covariance moved by more than this share is listed as changed."""


def not_applied(rule: str, reason: str) -> dict[str, Any]:
    """The ``model.consider`` record of a run the consider covariance was not applied to."""
    return {
        "rule": rule,
        "applied": False,
        "reason": reason,
        "delivered": False,
        "threshold": None,
        "alpha": AUTO_ALPHA if rule == "auto" else None,
        "candidates": [],
        "lr": {},
        "walks": {},
        "changed": {},
        "references": REFERENCES_NOTE,
    }


def deliver(fr: ck.FitResiduals, spec: str | dict[str, float]) -> dict[str, Any]:
    """The consider analysis ``compare`` delivers on a single constant fit (``fr``: its kept
    sightings, the checks' own): ``spec`` ``"auto"`` (the data-driven rule), ``"off"`` or
    stated intensities {NAME: Q arcsec/sqrt(s)}. Returns the ``model.consider`` record (rule,
    threshold, candidates' likelihood ratios, walks considered, whether delivered) with
    ``cov`` and ``S`` (the consider covariance and its walk information; None where the
    model-based covariance stays). The caller replaces the estimate's covariance
    (:func:`apply`)."""
    rule = "stated" if isinstance(spec, dict) else spec
    if spec == "off":
        return not_applied("off", "--consider off: the model-based sigma")
    res = stated(fr, spec) if isinstance(spec, dict) else consider(fr)
    if res is None:
        return not_applied(rule, "no Jacobian, covariance or fewer than 3 segments of passes")
    fire = bool(res["walks"]) and any(q > 0 for q in res["walks"].values())
    est = fr.est
    det = np.ones(est.model.k, bool) if est.determined is None else np.asarray(est.determined)
    sig = np.sqrt(np.clip(np.diag(res["cov"]), 0.0, None)) / ARCSEC
    return {
        "rule": rule,
        "applied": True,
        "reason": None,
        "delivered": fire,
        "threshold": res["threshold"],
        "alpha": AUTO_ALPHA if rule == "auto" else None,
        "candidates": sorted(res["lr"], key=fr.est.model.params.index),
        "lr": dict(res["lr"]),
        "walks": dict(res["walks"]),
        "changed": {},
        "references": REFERENCES_NOTE,
        "cov": res["cov"] if fire else None,
        "S": res["S"] if fire else None,
        "sigma_robust": {
            n: float(sig[j]) if det[j] else None for j, n in enumerate(est.model.params)
        },
    }


def delivered_information(F: np.ndarray, S: np.ndarray) -> np.ndarray:
    """The information (k, k) rad^-2 whose inverse is the consider covariance on the
    determined subspace: ``(F^+ + F^+ S F^+)^+``, by Woodbury as ``F - L (I + L^T F^+ L)^-1
    L^T`` with ``S = L L^T`` (``F``: the fit's information, priors included; ``S``:
    :func:`walk_information`). It is F less a positive semi-definite term; its null directions
    are F's (S vanishes on them: a direction the sightings do not see has no walk either). The
    identifiability's extents and a later ``--prior-from`` read it."""
    F = 0.5 * (np.asarray(F, dtype=float) + np.asarray(F, dtype=float).T)
    lam, V = np.linalg.eigh(0.5 * (S + S.T))
    L = V * np.sqrt(np.clip(lam, 0.0, None))
    Fp = np.linalg.pinv(F, rcond=1e-14, hermitian=True)
    M = np.eye(L.shape[1]) + L.T @ Fp @ L
    W = F - L @ np.linalg.solve(M, L.T)
    return 0.5 * (W + W.T)


def apply(est: Any, rec: dict[str, Any]) -> None:
    """Replace ``est``'s covariance by the consider covariance of ``rec`` (:func:`deliver`)
    where it was delivered: ``est.cov_model`` keeps the model-based one, ``est.cov`` (and with
    it every sigma, status and correlation of the outputs) is the consider one, the information
    the calibration file saves is :func:`delivered_information`, the identifiability is made
    again on it (the null test on the same geometry) and ``rec["changed"]`` lists the
    parameters whose sigma moved by more than :data:`CHANGE_SHOWN` ({NAME: consider / model}).
    ``est``: a single run's :class:`inscal_fg.results.Estimate` or a joint run's
    :class:`inscal_fg.joint.JointEstimate` (its labels)."""
    if rec.get("cov") is None:
        return
    from ..estimation.staging import identify

    joint = hasattr(est, "plan")
    names = list(est.names if joint else est.model.params)
    C0 = np.asarray(est.cov, dtype=float)
    C1 = np.asarray(rec["cov"], dtype=float)
    s0 = np.sqrt(np.clip(np.diag(C0), 0.0, None))
    s1 = np.sqrt(np.clip(np.diag(C1), 0.0, None))
    if joint:
        status = est.identifiability["status"]
        det = np.array([status[n] != "undetermined" for n in names])
    else:
        det = np.ones(len(names), bool) if est.determined is None else np.asarray(est.determined)
    rec["changed"] = {
        n: float(s1[j] / s0[j])
        for j, n in enumerate(names)
        if det[j] and s0[j] > 0 and s1[j] > (1.0 + CHANGE_SHOWN) * s0[j]
    }
    est.cov_model = C0
    est.cov = C1
    if joint:
        F, inputs = est.information_rad, est.ident_inputs or {}
        weak = float(est.identifiability.get("weak_sigma_arcsec", 60.0))
    else:
        F, inputs = est.info.get("information_rad"), est.info.get("identifiability_inputs") or {}
        weak = est.weak_sigma_arcsec
    if F is None:
        return
    W = delivered_information(np.asarray(F, dtype=float), np.asarray(rec["S"], dtype=float))
    if joint:
        est.info["information_model_rad"] = np.asarray(F).tolist()
        est.information_rad = W
    else:
        est.info["information_model_rad"] = F
        est.info["information_rad"] = W.tolist()
    geometry = inputs.get("geometry_rad")
    est.identifiability = identify(
        W,
        est.plan.model if joint else est.model,
        x=np.asarray(est.x),
        cov=C1,
        weak_sigma_arcsec=weak,
        noise=inputs.get("noise"),
        geometry=None if geometry is None else np.asarray(geometry, dtype=float),
        names=names if joint else None,
    )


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
    st = _segments(fr)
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
