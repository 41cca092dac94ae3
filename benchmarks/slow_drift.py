"""Sigmas that hold when a slow drift goes undetected (issue 26): consider vs model-based sigma.

The ``consider`` column is what compare delivers (:func:`inscal_fg.consider.deliver`, the
``auto`` rule, the function compare calls; docs/sigmas_under_drift.md); the other rules are
measured beside it.

Sessions: a turning, rolling ship (the ``cruise`` preset's motion, four headings) with the
level INS model, 2000 sightings in 50 passes of 20 s at 2 Hz over 100 minutes, 3 arcsec noise;
``eps_n`` and ``eps_e`` follow a random walk of ``q`` arcsec/sqrt(s) (the simulator's drift),
everything else constant. Each session is fitted with constants (factors.solve, Huber) and run
through the model checks (noise level, whiteness, INS model) as ``compare`` does. The truth of
a drifting parameter is its mean over the sightings (what a constant fit estimates).

Scores per drift rate and parameter, over the sessions whose checks all pass: the RMS of
error / sigma with the model-based sigma (``z_model``: what was printed before issue 26), with
the consider sigma at the true intensities (``z_oracle``: the formula itself, q known), with a
Newey-West sandwich (``z_hac``) and with the delivered sigma (``z_consider``: compare's
``auto`` rule, walks whose likelihood ratio exceeds the Bonferroni point over the candidates,
at their maximum-likelihood intensities; the other rules in the trade-off table; target <=
1.2); over all sessions the mean ratio of each
sigma to the model-based one (``infl_*``: on the white sessions, q = 0, the false-alarm cost;
target within 5 %). The second round (docs/sigmas_under_drift.md): ``env>c`` and
``postenvP``, the same walks with their attribution among the level rotations left open
(consider.consider_envelope), and :func:`evidence_bound`, the best a rule inflating by the
session's evidence could do with hindsight at a white-inflation budget.

Beside it, benchmarks.monte_carlo's ``cruise`` scenario (its drifting preset, whose sigmas the
issue also names): sigma / spread and coverage of the three sigmas over all its sessions.

Run:   python -m benchmarks.slow_drift [--trials 20] [--rates 0 0.002 0.005 0.008 0.012]
       [--cruise-trials 150]
Writes benchmarks/results/slow_drift.{csv,md,json}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import session_from_frame

from inscal_fg import checks, consider, factors, simulate

from . import runner

MODEL = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"))
TRUTH = dict(simulate.PRESETS["degenerate"]["params_arcsec"])
"""The true terms (arcsec): the level-model values of the simulator's ``degenerate`` preset."""
SESSION = dict(n=2000, rate_hz=2.0, pass_duration_s=20.0, slew_s=100.0, ins_model="level")
RATES = (0.0, 0.002, 0.005, 0.008, 0.012)
RULES = (
    ("ml", 0.0), ("ml", 1.64), ("ml", 2.71),
    ("up1", 0.0), ("up1", 1.64), ("up1", 2.71), ("up1", 4.0),
)  # fmt: skip
"""The consider rules compared: the walks' intensities (``ml``: maximum likelihood; ``up1``:
the profile upper limit at a drop of 1, one-sided 84 %) and the likelihood-ratio threshold a
candidate's walk must pass (0: any evidence; 1.64, 2.71, 4.0: one-sided 10, 5, 2.3 %)."""
DELIVERED = "delivered"
"""The column of compare's delivered sigma (:func:`inscal_fg.consider.deliver`, rule auto)."""
ENV_RULES = (0.0, 1.64, 2.71, 4.0)
"""Likelihood-ratio thresholds of the ``env>c`` rules: the ``ml>c`` walks with their
attribution left open (consider.consider_envelope: a walk found on one level rotation counted
as a walk of whichever of them moves each parameter most)."""
BOUND_BUDGETS = (0.05, 0.1, 0.2, 0.4)
"""White-session inflation budgets of :func:`evidence_bound`."""
BOUND_SHARES = (0.6, 0.8, 0.9, 0.95, 0.975)
"""The bins of :func:`evidence_bound`: cut at these quantiles of the white sessions' statistic
(so that every bin holds white sessions: a fixed cut such as LR > 4, which 5-8 % of white
sessions pass, may hold none of 60 by chance and make inflating it look free)."""
Q_NP = 0.008
"""The stated intensity (arcsec/sqrt(s)) of the Neyman-Pearson statistic ``lr_np``: ``eps_n``
and ``eps_e`` walking together at Q_NP against no walk (the most powerful test of that
alternative: the benchmark's own drift, which a real rule does not know)."""
Z_TARGET = 1.2
INFLATION_TARGET = 0.05


def _tag(rule: tuple[str, float]) -> str:
    return f"{rule[0]}>{rule[1]:g}"


def hac_covariance(fr) -> np.ndarray:
    """The Newey-West (1987) long-run-variance sandwich of the constant fit, for comparison:
    the scores A_i^T z_i summed per pass, in time order; Bartlett weights with the bandwidth of
    Andrews (1991, AR(1) plug-in, eq. 6.4); C Omega C with C the fit's covariance."""
    s = np.einsum("nai,na->ni", fr.A, fr.z)
    order, inv = checks.label_index(fr.labels)
    P = order.size
    u = checks.sums_by_label(s, inv, P)
    t_pass = np.bincount(inv, fr.t_s, P) / np.bincount(inv, minlength=P)
    u = u[np.argsort(t_pass, kind="stable")]
    rho = np.array(
        [np.clip(np.corrcoef(u[1:, a], u[:-1, a])[0, 1], -0.97, 0.97) for a in range(u.shape[1])]
    )
    s2 = np.array([np.var(u[1:, a] - rho[a] * u[:-1, a]) for a in range(u.shape[1])])
    num = np.sum(4 * rho**2 * s2**2 / ((1 - rho) ** 6 * (1 + rho) ** 2))
    den = np.sum(s2**2 / (1 - rho) ** 4)
    L = int(min(np.floor(1.1447 * (num / den * P) ** (1 / 3)), P - 1))
    omega = u.T @ u
    for lag in range(1, L + 1):
        g = u[lag:].T @ u[:-lag]
        omega += (1 - lag / (L + 1)) * (g + g.T)
    C = np.asarray(fr.est.cov)
    return C @ omega @ C


POSTERIOR_GRID_ARCSEC = np.geomspace(1e-4, 1.0, 41)
"""Walk intensities per unit noise (arcsec/sqrt(s)) of the posterior rule's slab."""
POSTERIOR_SPIKES = (0.5, 0.9)
"""Prior probabilities of no walk (the spike at q = 0) of the posterior rules compared."""


def posterior_consider(fr, spikes=POSTERIOR_SPIKES) -> dict[float, np.ndarray]:
    """The consider variances at the posterior mean of q^2 instead of a plug-in intensity
    (exact for the consider covariance, which is linear in q^2): per candidate alone, a prior
    with probability ``spike`` of no walk and the rest log-uniform over
    :data:`POSTERIOR_GRID_ARCSEC`, the restricted likelihood on that grid; the envelope (largest
    variance of each parameter) over the candidates, as any one of them may be the walking one.
    ``{spike: variances (k,) rad^2}``."""
    st = checks.segment_stats(fr)
    C = np.asarray(fr.est.cov)
    out = {p: np.diag(C).copy() for p in spikes}
    if st is None:
        return out
    for j, eq2 in _posterior_q2(fr, st, spikes):
        D = np.diag(consider.walk_covariance(fr.A, fr.t_s, C, {j: 1.0}))
        for p in spikes:
            out[p] = np.maximum(out[p], np.diag(C) + eq2[p] * D)
    return out


def _posterior_q2(fr, st, spikes):
    """Per candidate ``j`` of ``fr``: the posterior mean of q^2 (rad^2/s) under each prior of
    :func:`posterior_consider` (``{spike: E q^2}``), from the restricted likelihood on
    :data:`POSTERIOR_GRID_ARCSEC`; yields ``(j, {spike: E q^2})``."""
    l0, s2 = checks.reml_constant(st)
    grid = POSTERIOR_GRID_ARCSEC * ARCSEC
    for j in consider.candidates(fr, st):
        ll = np.array([checks.reml(st, [j], np.array([t]))[0] for t in grid]) - l0
        top = float(ll.max())
        w = np.exp(ll - top) / grid.size
        eq2 = {}
        for p in spikes:
            spike = p * np.exp(-top)
            eq2[p] = float(np.sum((1 - p) * w * (grid**2 * s2)) / (spike + (1 - p) * w.sum()))
        yield j, eq2


def posterior_envelope(fr, unit, spikes=POSTERIOR_SPIKES) -> dict[float, np.ndarray]:
    """:func:`posterior_consider` with each candidate's walk counted as a walk of whichever
    member of its level group moves each parameter most (consider.envelope_variances):
    ``{spike: variances (k,) rad^2}``."""
    st = checks.segment_stats(fr)
    C = np.asarray(fr.est.cov)
    out = {p: np.diag(C).copy() for p in spikes}
    if st is None:
        return out
    params = fr.est.model.params
    for j, eq2 in _posterior_q2(fr, st, spikes):
        for p in spikes:
            q = {j: eq2[p] ** 0.5}
            out[p] = np.maximum(out[p], consider.envelope_variances(params, C, q, unit))
    return out


def trial(q: float, seed: int) -> list[dict]:
    drift = {"eps_n": q, "eps_e": q} if q > 0 else {}
    sc = simulate.preset("cruise", params_arcsec=TRUTH, drift_arcsec_per_sqrt_s=drift, **SESSION)
    table, truth = simulate.simulate(sc, seed)
    session = session_from_frame(table)
    est = factors.solve(session, MODEL)
    fr = checks.fit_residuals(session, est)
    noise = checks.check_noise(session, est)
    wh = checks.check_whiteness(fr, MODEL, {})
    ins = checks.check_ins_model(session, est, None, bool(wh.details.get("drifting")), fr=fr)
    passed = not (noise.failed or wh.failed or ins.failed)
    t0 = time.perf_counter()
    dl = consider.deliver(fr, "auto")  # what compare delivers, by the function it calls
    t_cons = time.perf_counter() - t0
    cons = {r: consider.consider(fr, r[1], 1.0 if r[0] == "up1" else None) for r in RULES}
    C_dl = np.asarray(est.cov) if dl.get("cov") is None else np.asarray(dl["cov"])
    hac = hac_covariance(fr)
    post = posterior_consider(fr)
    C = np.asarray(est.cov)
    cols = [j for j, p in enumerate(MODEL.params) if p in consider.CANDIDATES]
    unit = consider.unit_walk_variances(fr.A, fr.t_s, C, cols)
    env = {c: consider.consider_envelope(fr, c, unit) for c in ENV_RULES}
    post_env = posterior_envelope(fr, unit)
    jw = {MODEL.params.index(n): q * ARCSEC for n, q in drift.items()}
    oracle = C + consider.walk_covariance(fr.A, fr.t_s, C, jw)
    x_true = simulate.truth_x(truth, MODEL, session.t_s).mean(axis=0)
    lr_of = cons[RULES[0]]["lr"]
    lr_max = max(lr_of.values(), default=0.0)
    st = checks.segment_stats(fr)
    l0, s2 = checks.reml_constant(st)
    tau_np = Q_NP * ARCSEC / np.sqrt(s2)
    pair = [MODEL.params.index("eps_n"), MODEL.params.index("eps_e")]
    lr_np = 2.0 * (checks.reml(st, pair, np.array([tau_np, tau_np]))[0] - l0)
    rows = []
    for j, name in enumerate(MODEL.params):
        sm = float(np.sqrt(C[j, j])) / ARCSEC
        row = {
            "q": q,
            "seed": seed,
            "param": name,
            "checks_passed": passed,
            "whiteness_failed": wh.failed,
            "error_arcsec": (est.x[j] - x_true[j]) / ARCSEC,
            "sigma_model": sm,
            "sigma_oracle": float(np.sqrt(oracle[j, j])) / ARCSEC,
            "sigma_hac": max(float(np.sqrt(hac[j, j])) / ARCSEC, sm),
            "lr": lr_of.get(name, np.nan),
            "q_alone": cons[RULES[0]]["alone"].get(name, np.nan),
            "lr_max": lr_max,
            "lr_np": lr_np,
            "consider_s": t_cons,
            "sigma_delivered": float(np.sqrt(C_dl[j, j])) / ARCSEC,
            "walks_delivered": len(dl["walks"]) if dl["delivered"] else 0,
            "threshold_delivered": dl["threshold"],
        }
        for p, v in post.items():
            row[f"sigma_post{p:g}"] = float(np.sqrt(v[j])) / ARCSEC
        for c, e in env.items():
            row[f"sigma_env>{c:g}"] = float(np.sqrt(e["var"][j])) / ARCSEC
        for p, v in post_env.items():
            row[f"sigma_postenv{p:g}"] = float(np.sqrt(v[j])) / ARCSEC
        for r, c in cons.items():
            row[f"sigma_{_tag(r)}"] = float(np.sqrt(c["cov"][j, j])) / ARCSEC
            row[f"walks_{_tag(r)}"] = len(c["walks"])
        rows.append(row)
    return rows


CRUISE_WALKS = ("droll", "dpitch", "dheading")
"""The cruise preset's random walks (0.01 arcsec/sqrt(s) each): the oracle's intensities."""


def cruise_trial(seed: int) -> list[dict]:
    """benchmarks.monte_carlo's ``cruise`` scenario (28 minutes, 3000 sightings, the INS terms
    walking at 0.01 arcsec/sqrt(s)), both fit cases, robust none as there: every session's
    error against the mean truth with the model-based, the consider (ml>1.64) and the
    true-rate consider sigma. The monte_carlo targets are over all sessions, checks or not."""
    from .common import make_case, simulate_session
    from .monte_carlo import INS3, JOINT

    session, truth = simulate_session("cruise", seed)
    rows = []
    for label, model, known in (("ins", INS3, True), ("joint", JOINT, False)):
        case = make_case(session, truth, model, known)
        est = factors.solve(session, model, robust="none", fixed=case.fixed_arcsec or None)
        fr = checks.fit_residuals(session, est)
        C = np.asarray(est.cov)
        cons = consider.deliver(fr, "auto")  # what compare delivers
        C_dl = C if cons.get("cov") is None else np.asarray(cons["cov"])
        walks = {model.params.index(p): 0.01 * ARCSEC for p in CRUISE_WALKS if p in model.params}
        oracle = C + consider.walk_covariance(fr.A, fr.t_s, C, walks)
        x_mean = np.asarray(case.x_true).reshape(-1, model.k).mean(axis=0)
        det = np.ones(model.k, bool) if est.determined is None else np.asarray(est.determined)
        for j, name in enumerate(model.params):
            rows.append(
                {"case": label, "seed": seed, "param": name, "determined": bool(det[j]),
                 "error_arcsec": (est.x[j] - x_mean[j]) / ARCSEC,
                 "sigma_model": float(np.sqrt(C[j, j])) / ARCSEC,
                 "sigma_consider": float(np.sqrt(C_dl[j, j])) / ARCSEC,
                 "sigma_oracle": float(np.sqrt(oracle[j, j])) / ARCSEC,
                 "walks": len(cons["walks"]) if cons["delivered"] else 0}
            )  # fmt: skip
    return rows


def summarize_cruise(df: pd.DataFrame) -> pd.DataFrame:
    """Per fit case and determined parameter: sigma / spread and the 95 % coverage of each
    sigma (benchmarks.monte_carlo's targets: |sigma/spread - 1| <= 0.1, coverage 93-97 %)."""
    out = []
    for (case, name), g in df[df["determined"]].groupby(["case", "param"], sort=False):
        spread = float(np.std(g["error_arcsec"], ddof=1))
        rec = {"case": case, "param": name, "trials": len(g)}
        for col in ("model", "consider", "oracle"):
            s = g[f"sigma_{col}"]
            rec[f"{col}_sigma/spread"] = float(s.mean() / spread)
            rec[f"{col}_cover95"] = float(np.mean(np.abs(g["error_arcsec"] / s) <= 1.96))
        out.append(rec)
    return pd.DataFrame(out)


def cruise_targets(cs: pd.DataFrame) -> list[runner.Target]:
    out = []
    for col in ("model", "consider"):
        dev = (cs[f"{col}_sigma/spread"] - 1.0).abs()
        w = cs.loc[dev.idxmax()]
        out.append(
            runner.Target(
                f"cruise: |sigma/spread - 1| with the {col} sigma, worst ({w['case']}: "
                f"{w['param']})",
                float(dev.max()),
                "<=",
                0.1,
            )
        )
    return out


def _rms(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if v.size else np.nan


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    out = []
    for (q, name), g in df.groupby(["q", "param"], sort=False):
        ok = g[g["checks_passed"]]
        dl = f"sigma_{DELIVERED}"
        rec = {
            "q": q,
            "param": name,
            "sessions": int(g["seed"].nunique()),
            "checks_passed": int(ok["seed"].nunique()),
            "z_model": _z(ok, "sigma_model"),
            "z_oracle": _z(ok, "sigma_oracle"),
            "z_hac": _z(ok, "sigma_hac"),
            "z_consider": _z(ok, dl),
            "infl_hac": _infl(g, "sigma_hac"),
            "infl_consider": _infl(g, dl),
            "fired": float(np.mean(g[f"walks_{DELIVERED}"] > 0)),
        }
        out.append(rec)
    return pd.DataFrame(out)


def _z(g: pd.DataFrame, col: str) -> float:
    return _rms((g["error_arcsec"] / g[col]).to_numpy(float))


def _infl(g: pd.DataFrame, col: str) -> float:
    return float(np.mean(g[col] / g["sigma_model"]) - 1.0)


EVIDENCE_BINS = (0.0, 0.71, 1.64, 4.0, np.inf)
"""Bins of a session's largest walk likelihood ratio over the candidates (its evidence)."""


def by_evidence(df: pd.DataFrame) -> pd.DataFrame:
    """Sessions whose checks pass, by their evidence of drift (the largest candidate's
    likelihood ratio): how many, and the worst parameter's error/sigma RMS with the model-based
    sigma and with the consider sigma at the true intensities. Where sessions with no evidence
    (LR below 0.71, as most white ones) still need the true-rate consider sigma, no rule that
    reads the drift from the data can be right on them without inflating the white sessions."""
    ok = df[df["checks_passed"]]
    out = []
    for q, gq in ok.groupby("q", sort=True):
        for lo, hi in zip(EVIDENCE_BINS[:-1], EVIDENCE_BINS[1:], strict=True):
            g = gq[(gq["lr_max"] >= lo) & (gq["lr_max"] < hi)]
            if g.empty:
                continue
            zm = {p: _z(gp, "sigma_model") for p, gp in g.groupby("param", sort=False)}
            zo = {p: _z(gp, "sigma_oracle") for p, gp in g.groupby("param", sort=False)}
            worst = max(zm, key=zm.get)
            out.append(
                {"q": q, "max LR": f"[{lo:g}, {hi:g})", "sessions": int(g["seed"].nunique()),
                 "share": g["seed"].nunique() / gq["seed"].nunique(), "param": worst,
                 "z_model": zm[worst], "z_oracle": zo[worst],
                 "need": float(np.sqrt(np.mean((g[g["param"] == worst]["sigma_oracle"]
                                                / g[g["param"] == worst]["sigma_model"]) ** 2)))}
            )  # fmt: skip
    return pd.DataFrame(out)


def intensities(df: pd.DataFrame) -> pd.DataFrame:
    """The walking parameters' intensity found alone (each candidate's own maximum-likelihood
    walk, ``consider`` ``alone``) over the true one: quartiles over the sessions whose checks
    pass and the median over those whose checks fail."""
    out = []
    for (q, name), g in df[(df["q"] > 0) & df["param"].isin(["eps_n", "eps_e"])].groupby(
        ["q", "param"], sort=True
    ):
        ok = g[g["checks_passed"]]["q_alone"] / q
        bad = g[~g["checks_passed"]]["q_alone"] / q
        out.append(
            {"q": q, "param": name, "passed": len(ok), "q25": ok.quantile(0.25),
             "median": ok.median(), "q75": ok.quantile(0.75), "failed": len(bad),
             "median_failed": bad.median() if len(bad) else np.nan}
        )  # fmt: skip
    return pd.DataFrame(out)


def tradeoff(df: pd.DataFrame) -> pd.DataFrame:
    """Each rule's worst error/sigma RMS over the drifting rates and parameters (sessions whose
    checks pass) against its worst mean inflation on white sessions."""
    cols = ["sigma_model", "sigma_oracle", "sigma_hac", f"sigma_{DELIVERED}"]
    cols += [f"sigma_{_tag(r)}" for r in RULES]
    cols += [f"sigma_post{p:g}" for p in POSTERIOR_SPIKES]
    cols += [f"sigma_env>{c:g}" for c in ENV_RULES]
    cols += [f"sigma_postenv{p:g}" for p in POSTERIOR_SPIKES]
    out = []
    white = df[df["q"] == 0]
    for col in cols:
        zs = [
            (_z(g[g["checks_passed"]], col), q, p)
            for (q, p), g in df[df["q"] > 0].groupby(["q", "param"], sort=False)
            if g["checks_passed"].any()
        ]
        z, q, p = max(zs) if zs else (np.nan, np.nan, "")
        infl = [(_infl(g, col), p) for p, g in white.groupby("param", sort=False)]
        i, ip = max(infl) if infl else (np.nan, "")
        out.append(
            {"sigma": col.removeprefix("sigma_"), "worst_z_drifting": z, "at": f"{p} q={q:g}",
             "worst_white_inflation": i, "at_white": ip,
             "met": bool(z <= Z_TARGET and abs(i) <= INFLATION_TARGET)}
        )  # fmt: skip
    return pd.DataFrame(out)


BOUND_SHARES_2D = (0.6, 0.9)
"""The cuts of each statistic of a two-statistic :func:`evidence_bound` (3 x 3 bins)."""


def evidence_bound(
    df: pd.DataFrame, budgets=BOUND_BUDGETS, stat: str = "lr_max", stat2: str | None = None
) -> pd.DataFrame:
    """The best any rule that inflates a session's sigma by a factor depending on its evidence
    alone could do: per parameter, factors ``r_b >= 1`` per bin b of the evidence ``stat``
    (``lr_max``: the largest candidate likelihood ratio; ``lr_np``: the Neyman-Pearson
    statistic of the true drift, :data:`Q_NP`; bins cut at :data:`BOUND_SHARES` quantiles of
    the white sessions' statistic; with ``stat2``, a second statistic of the row, 3 x 3 bins
    cut at :data:`BOUND_SHARES_2D` of each; ``env_ratio``: the parameter's ``env>0`` sigma over
    its model-based one, what the session's walks would do to it), chosen with hindsight
    (knowing every session's error) to minimise the worst error/sigma RMS over the drifting
    rates (sessions whose checks pass) subject to the white sessions' mean inflation
    ``sum_b share_b (r_b - 1) <= budget`` (SLSQP on log r_b, minimising t subject to z_q^2 <= t
    for every rate). Optimistic for a rule that reads only these statistics (it must pick its
    factors without the errors); a rule that reads more of the session (an intensity, its
    effect on each parameter) may vary within a bin and can do better. The worst parameter per
    budget."""
    from scipy.optimize import minimize

    df = df.copy()
    if stat2 == "env_ratio":
        df["env_ratio"] = df["sigma_env>0"] / df["sigma_model"]
    if df.empty or not (df["q"] == 0).any() or not (df["q"] > 0).any():
        return pd.DataFrame()
    out = []
    shares_of = {}
    for budget in budgets:
        worst = None
        for name, g in df.groupby("param", sort=False):
            white = g[g["q"] == 0]
            cols = [stat] if stat2 is None else [stat, stat2]
            qs = BOUND_SHARES if stat2 is None else BOUND_SHARES_2D
            cuts = [np.quantile(white[c].to_numpy(float), qs) for c in cols]
            nc = len(qs) + 1
            nb = nc ** len(cols)

            def bins_of(rows, cols=cols, cuts=cuts, nc=nc):
                idx = np.zeros(len(rows), dtype=int)
                for c, cut in zip(cols, cuts, strict=True):
                    idx = idx * nc + np.searchsorted(cut, rows[c].to_numpy(float), side="right")
                return idx

            share = np.bincount(bins_of(white), minlength=nb) / len(white)
            shares_of[name] = share
            per_q = []
            for _, gq in g[(g["q"] > 0) & g["checks_passed"]].groupby("q"):
                u = (gq["error_arcsec"] / gq["sigma_model"]).to_numpy() ** 2
                per_q.append((u, bins_of(gq)))
            if not per_q:
                continue

            def z2(x, u, b):
                return float(np.mean(u / np.exp(2 * x[b])))

            def white_left(x, c=budget, w=share, n=nb):
                return c - w @ (np.exp(x[:n]) - 1)

            cons = [{"type": "ineq", "fun": white_left}]
            cons += [{"type": "ineq", "fun": (lambda x, u=u, b=b, n=nb: x[n] - z2(x, u, b))}
                     for u, b in per_q]  # fmt: skip
            best = None
            for start in (np.zeros(nb), np.linspace(0, 2, nb), np.r_[np.zeros(3), np.ones(nb - 3)]):
                x0 = np.r_[start, max(z2(start, u, b) for u, b in per_q)]
                res = minimize(
                    lambda x, n=nb: x[n], x0, method="SLSQP", constraints=cons,
                    bounds=[(0, 6)] * nb + [(0, 100)], options={"maxiter": 500},
                )  # fmt: skip
                feasible = share @ (np.exp(res.x[:nb]) - 1) <= budget + 1e-6
                if feasible and (best is None or res.x[nb] < best.x[nb]):
                    best = res
            if best is None:
                continue
            z = float(np.sqrt(max(z2(best.x, u, b) for u, b in per_q)))
            if worst is None or z > worst["min_worst_z"]:
                worst = {"statistic": stat if stat2 is None else f"{stat} x {stat2}",
                         "white_budget": budget, "param": name, "min_worst_z": z}  # fmt: skip
                if stat2 is None:
                    worst |= {f"r{i}": float(np.exp(best.x[i])) for i in range(nb)}
        if worst is not None:
            out.append(worst)
    res = pd.DataFrame(out)
    if stat2 is None and len(res):
        white = df[(df["q"] == 0) & (df["param"] == df["param"].iloc[0])]
        res.attrs["cuts"] = [float(v) for v in np.quantile(white[stat], BOUND_SHARES)]
    return res


def targets(summary: pd.DataFrame) -> list[runner.Target]:
    tag = "delivered: auto"
    out = []
    drifting = summary[(summary["q"] > 0) & summary["z_consider"].notna()]
    if len(drifting):
        worst = drifting.loc[drifting["z_consider"].idxmax()]
        out.append(
            runner.Target(
                f"error/sigma RMS (consider {tag}) on drifting sessions whose checks "
                f"pass, worst ({worst['param']}, q={worst['q']:g})",
                float(worst["z_consider"]),
                "<=",
                Z_TARGET,
            )
        )
    white = summary[summary["q"] == 0]
    if len(white):
        worst = white.loc[white["infl_consider"].abs().idxmax()]
        out.append(
            runner.Target(
                f"|consider / model sigma - 1| on white sessions, worst ({worst['param']})",
                float(abs(worst["infl_consider"])),
                "<=",
                INFLATION_TARGET,
            )
        )
    return out


def pooled_bound(paths: list[str]) -> int:
    """:func:`evidence_bound` over the rows of several results CSVs (their sessions pooled,
    each keyed by its rate and seed): the bound with more white sessions than one run has."""
    rows = pd.concat([pd.read_csv(p) for p in paths], ignore_index=True)
    rows = rows.drop_duplicates(["q", "seed", "param"])
    n = rows.drop_duplicates(["q", "seed"]).groupby("q").size()
    print("sessions per rate:", ", ".join(f"{q:g}: {v}" for q, v in n.items()))
    for kw in ({"stat": "lr_max"}, {"stat": "lr_np"}, {"stat2": "env_ratio"}):
        b = evidence_bound(rows, **kw)
        print(b.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    runner.add_runner_arguments(parser, trials=20)
    parser.add_argument("--rates", type=float, nargs="+", default=list(RATES))
    parser.add_argument(
        "--cruise-trials", type=int, default=150, help="cruise sessions (0: none; default 150)"
    )
    parser.add_argument(
        "--bound-from", nargs="+", metavar="CSV",
        help="no trials: print evidence_bound over the rows of these results CSVs pooled "
        "(runs of other seed bases, e.g. one of white sessions only: --rates 0)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.bound_from:
        return pooled_bound(args.bound_from)
    t0 = time.perf_counter()
    tasks = [
        {"q": q, "seed": s} for q in args.rates for s in runner.trial_seeds(args.seed, args.trials)
    ]
    res = runner.run_trials(
        trial, tasks, workers=args.workers, scheduler=args.scheduler,
        progress=not args.no_progress, desc="slow drift",
    )  # fmt: skip
    rows = runner.rows_frame(res)
    summary = summarize(rows)
    tg = targets(summary)
    cruise = pd.DataFrame()
    if args.cruise_trials > 0:
        cres = runner.run_trials(
            cruise_trial, [{"seed": s} for s in runner.trial_seeds(args.seed, args.cruise_trials)],
            workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress,
            desc="cruise",
        )  # fmt: skip
        cruise = summarize_cruise(runner.rows_frame(cres))
        tg += cruise_targets(cruise)
    trade = tradeoff(rows)
    evidence = by_evidence(rows)
    found = intensities(rows)
    bound = evidence_bound(rows)
    bound_np = evidence_bound(rows, stat="lr_np")
    bound_2d = evidence_bound(rows, stat2="env_ratio")
    elapsed = time.perf_counter() - t0
    pd.set_option("display.width", 250)
    print(summary.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print()
    print(trade.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print()
    print(evidence.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print()
    print(bound.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(bound_np.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(bound_2d.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    runner.print_targets(tg)
    notes = [
        "`z_model`, `z_oracle`, `z_hac`, `z_consider`: RMS over the sessions whose model checks "
        "all pass of error / sigma with the model-based sigma, the consider sigma at the true "
        "walk intensities (the formula itself), the Newey-West sigma over passes (Andrews "
        "bandwidth; never below the model's) and the sigma compare delivers (consider.deliver, "
        "rule auto: walks whose likelihood ratio exceeds the Bonferroni point over the session's "
        "candidates at family level 0.1, at their maximum-likelihood intensities) (1 when the "
        "sigma is right; target <= 1.2); `infl_*`: mean sigma / model "
        "sigma - 1 over all sessions of the rate (target on white sessions, q = 0: within 5 %); "
        "`fired`: share of sessions where a walk was considered.",
        "",
        "Every rule against both targets (worst parameter and rate; `ml>c`: maximum-likelihood "
        "intensities of the walks whose likelihood ratio exceeds c; `up1>c`: the same walks at "
        "their profile upper limits, a drop of 1; `postP`: the posterior mean of q^2 with prior "
        "probability P of no walk, each candidate alone, the envelope over them; `env>c`: the "
        "`ml>c` walks with their attribution left open, each counted as a walk of whichever "
        "level rotation (INS level terms, tilts) moves each parameter most; `postenvP`: "
        "`postP` with the same attribution):",
        "",
        runner.markdown_table(trade),
        "",
        "The sessions whose checks pass by their evidence of drift (largest candidate likelihood "
        "ratio): `z_model` and `z_oracle` of the worst parameter (model-based sigma; consider "
        "sigma at the true intensities), `need`: RMS of the true-rate consider / model sigma "
        "ratio there (the inflation a right sigma needs on those sessions):",
        "",
        runner.markdown_table(evidence),
        "",
        "The walking parameters' intensity found alone (maximum likelihood, each candidate's walk "
        "alone) over the true one: quartiles on the sessions whose checks pass, median on those "
        "whose checks fail:",
        "",
        runner.markdown_table(found),
        "",
        "The best a rule that inflates each session's sigma by a factor of its evidence alone "
        "could do: factors r0..r5 per bin of the statistic (`lr_max`: the largest candidate "
        "likelihood ratio; `lr_np`: the Neyman-Pearson statistic of the benchmark's own drift, "
        f"eps_n and eps_e at {Q_NP} arcsec/sqrt(s), which a real rule does not know), bins cut "
        f"at the {', '.join(f'{v:g}' for v in BOUND_SHARES)} quantiles of the white sessions' "
        "statistic (lr_max: "
        + ", ".join(f"{v:.2f}" for v in bound.attrs.get("cuts", []))
        + "), chosen with hindsight per parameter to minimise the worst error/sigma RMS over "
        "the drifting rates subject to the white sessions' mean inflation within the budget "
        "(the worst parameter; `lr_max x env_ratio`: 3 x 3 bins of the largest likelihood ratio "
        "and of the parameter's `env>0` sigma over its model-based one):",
        "",
        runner.markdown_table(pd.concat([bound, bound_np, bound_2d], ignore_index=True))
        if len(bound)
        else "(no white or no drifting sessions)",
    ]
    if len(cruise):
        print()
        print(cruise.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        notes += [
            "",
            f"benchmarks.monte_carlo's `cruise` scenario ({args.cruise_trials} sessions, all of "
            "them, checks or not; robust none; the parameters the fit determines): sigma / spread "
            "and 95 % coverage with the model-based, the delivered (consider.deliver, rule auto) "
            "and the true-rate consider sigma:",
            "",
            runner.markdown_table(cruise),
        ]
    paths = runner.write_results(
        "slow_drift", rows, summary, title="Slow undetected drift: model vs consider sigma",
        out_dir=args.out_dir, targets=tg, notes=notes, elapsed_s=elapsed,
    )  # fmt: skip
    json_path = paths["md"].with_suffix(".json")
    json_path.write_text(
        json.dumps(
            {
                "command": runner.command_line(),
                "elapsed_s": elapsed,
                "session": SESSION,
                "summary": summary.to_dict(orient="records"),
                "tradeoff": trade.to_dict(orient="records"),
                "by_evidence": evidence.to_dict(orient="records"),
                "intensities": found.to_dict(orient="records"),
                "evidence_bound": pd.concat([bound, bound_np, bound_2d]).to_dict(orient="records"),
                "cruise": cruise.to_dict(orient="records"),
                "targets": [{**t.__dict__, "met": t.met} for t in tg],
            },
            indent=1,
            default=float,
        )
        + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
