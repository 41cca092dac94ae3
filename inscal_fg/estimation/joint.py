"""One factor graph for several instruments and several sessions (nights).

A ship carries several theodolites on one INS and calibrates over several nights. The physics
of every sighting is the one of :mod:`inscal_fg.frames`; what changes is which unknowns a
sighting sees. This module builds that as a :class:`inscal_fg.factors.ParamLayout`: one key per
*labelled* parameter, and for every sighting the key of its instrument's (or its session's)
copy of each term. The sightings of all sessions go into one graph and the staged estimator of
:mod:`inscal_fg.staging` solves it, so robust passes, rejection, the noise level and the
identifiability report are those of a single session.

Naming (docs/joint.md)
----------------------
* ``NAME@INSTRUMENT``: a theodolite term of one instrument (``c@T1``, ``tilt_stbd@radar``).
* ``NAME#N``: a parameter of session N only (1-based, the order on the command line):
  ``droll#2``; both together: ``c@T1#2``.
* An unqualified name means that term for every instrument (and every session where it is per
  session): ``--params eps_n,eps_e,eps_d,tilt_bow,tilt_stbd,h`` on a two-instrument session
  estimates 3 + 2 x 3 parameters; ``--prior tilt_stbd=0+-5`` puts the prior on every copy.
* A session without an ``instrument`` column has one unnamed instrument and its names stay
  unqualified; one session alone has no ``#N``.

Defaults: the INS parameters are per session (an INS bias changes between power cycles), the
instrument parameters shared between sessions (a mounting does not); ``per_session`` and
``shared`` (base names) change that.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from ..inputs.session import Session, session_from_frame
from ..model.frames import ARCSEC, INS_PARAMS, Model, bridge_variance
from ..model.identifiability import WEAK_SIGMA_ARCSEC, analyze
from ..plumbing.errors import InputError
from . import factors
from . import simulate as sim
from .graph import random_walk_factors
from .labels import (  # noqa: F401 (re-exported: callers import them from here)
    _LABEL,
    INSTRUMENT_COLUMN,
    INSTRUMENT_NAME,
    Plan,
    combined_data,
    has_instruments,
    instrument_labels,
    make_label,
    plan_instruments,
    plan_params,
    split_label,
)
from .process import ProcessSpec, add_processes
from .process import tracks as process_tracks
from .results import held_values


def joint_key(q: int) -> int:
    """GTSAM key of labelled parameter number q: ``p{q}``, a single session's
    (:func:`inscal_fg.graph.param_key`; :meth:`Plan.layout`)."""
    return factors.param_key(q)


@dataclass
class JointEstimate:
    """The joint answer: ``names`` (labelled parameters), ``x`` (rad), ``cov`` (rad^2),
    ``identifiability`` (:func:`inscal_fg.identifiability.analyze` over the labels), the noise
    figures and, per session, the sightings used and rejected."""

    plan: Plan
    x: np.ndarray
    cov: np.ndarray
    identifiability: dict[str, Any]
    s0: float
    sky_rms_arcsec: float
    rms_arcsec: float
    information_rad: np.ndarray
    sessions: list[dict[str, Any]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)
    series: dict[str, list[dict[str, float]]] = field(default_factory=dict)
    """Random-walk labels' tracks: ``[{t_s, value, sigma}]`` per knot (arcsec)."""
    key_values: np.ndarray | None = None
    """Every key's value (rad): the labels' keys, then the further knots of random walks."""
    key_cov: np.ndarray | None = None
    """The joint covariance (rad^2) of every key (``key_values``' order)."""
    knots: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """Random-walk labels: {label position: (key positions of its knots, knot times s)}."""
    residuals_rad: np.ndarray | None = None
    """Sky residuals (N, 2) rad of every sighting at the answer (the sessions one after another,
    azimuth times cos E), for the checks and ``--residuals``
    (inscal_fg/diagnostics/joint_checks.py)."""
    weights: np.ndarray | None = None
    """The final robust weight of every sighting (N,)."""
    kept: np.ndarray | None = None
    """(N,) bool: the sightings the answer uses (not rejected, active)."""
    cov_model: np.ndarray | None = None
    """The model-based covariance where ``cov`` is the consider covariance compare delivers
    (:func:`inscal_fg.joint_checks.deliver_consider`); None: ``cov`` is the model-based one."""
    ident_inputs: dict[str, Any] | None = None
    """What the identifiability was made on besides the information (the null test's
    geometry, the noise advice), to make it again on another covariance."""
    consider: dict[str, Any] | None = None
    """The consider covariance's record (the JSON's ``model.consider``), once the checks ran."""
    final_jacobian: Any = field(default=None, repr=False, compare=False)
    """The solve's own Jacobian at the answer (:class:`inscal_fg.factors.FinalJacobian`; a
    constant fit), for the model checks, which take it once and drop it (150 MB at 10^6
    sightings)."""

    @property
    def names(self) -> list[str]:
        return self.plan.names

    def sigma_arcsec(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None)) / ARCSEC

    def value(self, label: str) -> tuple[float, float]:
        """(value, sigma) in arcsec of one labelled parameter."""
        q = self.names.index(label)
        return float(self.x[q] / ARCSEC), float(self.sigma_arcsec()[q])


def solve_joint(
    sessions: Sequence[Session],
    model: Model,
    *,
    priors: dict[str, tuple[float, float]] | None = None,
    per_session: Sequence[str] = (),
    shared: Sequence[str] = (),
    qualified_params: Sequence[str] = (),
    robust: str = "huber",
    sigma_arcsec: float | None = None,
    trust_sigmas: bool = False,
    weak_sigma_arcsec: float = WEAK_SIGMA_ARCSEC,
    max_iterations: int = 100,
    chunk_size: int | None = None,
    random_walk: dict[str, float] | None = None,
    knot_s: float = 60.0,
    prior_gaussian: factors.GaussianPrior | None = None,
    fixed: dict[str, float] | None = None,
    x0: dict[str, float] | None = None,
    warm_start: bool = True,
    process: dict[str, ProcessSpec] | None = None,
) -> JointEstimate:
    """Solve all ``sessions`` in one factor graph (method ``"factor_graph"``).

    ``priors``: ``{NAME: (value_arcsec, sigma_arcsec)}`` where NAME is a label or an unqualified
    name (then every copy). The stages are those of :func:`inscal_fg.factors.solve`: exact null
    directions pinned by gauge priors and reported undetermined, robust pass, rejection, refit,
    noise level (estimated, or the sessions' sigma columns tested), covariance from the final
    linearization (``gtsam.Marginals``).

    ``random_walk``: ``{NAME: q}`` (arcsec/sqrt(s); a label or an unqualified name, every
    per-session copy): that label is a random walk within its session, on knots every
    ``knot_s`` seconds from the session's first sighting, linearly interpolated, with
    between-factors ``p_j+1 - p_j ~ N(0, q^2 dt)`` (as :mod:`inscal_fg.drift`); its reported
    value and sigma are those of the track's mean over the label's sightings, its track is in
    ``series``. A label shared by several sessions cannot be a random walk (a walk runs within
    a session): make it per session.

    ``x0``: the start, ``{LABEL: arcsec}`` (zeros by default); ``warm_start``: False skips the
    warm start of large runs (a start already near the answer: the model checks' other fit).

    ``prior_gaussian``: a joint Gaussian prior on labels (``names`` are labels: a previous
    calibration, :func:`inscal_fg.calibration.prior_from_labels`), beside ``priors``.

    ``fixed``: ``{NAME: arcsec}`` values held for parameters not estimated (a ``--model``
    file's ``=`` terms), the same for every instrument and session, as in
    :func:`inscal_fg.factors.solve`; recorded in ``info["fixed_arcsec"]``.

    The solver is :func:`inscal_fg.factors.solve_problem`, the one of a single session:
    rows with non-finite residuals named (FILE:ROW), the warm start of large runs, the
    weighting diagnosis of a singular system and the null test on a strided subsample of the
    clipped-sigma geometry are the same."""
    if not sessions:
        raise InputError("no session given")
    plan_kw = dict(per_session=per_session, shared=shared, qualified_params=qualified_params)
    lp = _labelled_problem(list(sessions), model, plan_kw, random_walk, knot_s, process)
    if chunk_size is None and lp.walks and lp.walks.get("process"):
        chunk_size = process_chunk_size(lp)
    opts = factors.SolveOptions(
        priors=priors, robust=robust, sigma_arcsec=sigma_arcsec, chunk_size=chunk_size,
        fixed=fixed, max_iterations=max_iterations, weak_sigma_arcsec=weak_sigma_arcsec,
        trust_sigmas=trust_sigmas, prior_gaussian=prior_gaussian, x0=x0, warm_start=warm_start,
    )  # fmt: skip
    sol = factors.solve_problem(lp, opts)
    return _joint_estimate(sol, opts)


def _labelled_problem(
    sessions: list[Session],
    model: Model,
    plan_kw: dict[str, Any],
    random_walk: dict[str, float] | None,
    knot_s: float,
    process: dict[str, ProcessSpec] | None = None,
    value_at: str = "mean",
    schuler: Sequence[str] = (),
    schuler_period_s: float = 84.4 * 60.0,
    joint_bound: bool = True,
) -> factors.LabelledProblem:
    """The labelled problem of ``sessions``: the plan, random-walk labels as knot tracks and
    process labels as constants plus knot tracks (:func:`inscal_fg.process.add_processes`).
    ``value_at``: what a walk's label stands for (:func:`_random_walks`: ``"mean"``, a joint
    run's, or ``"last"``, a single run's); ``schuler``: names whose labels get a sin/cos pair
    of period ``schuler_period_s`` (:func:`_schuler_terms`; the drift command's ``--schuler``);
    ``joint_bound``: False where the caller bounded the knots by a single session's rule
    (:func:`inscal_fg.drift.solve_drift`, whose covariance is read block by block)."""
    plan = plan_params(sessions, model, **plan_kw)
    layout = plan.layout()
    t_s = combined_t(sessions)
    walks = _random_walks(plan, layout, t_s, random_walk or {}, knot_s, value_at, joint_bound)
    if schuler:
        omega = 2.0 * math.pi / schuler_period_s
        _schuler_terms(plan, layout, t_s, schuler, omega, walks, value_at)
    if process:
        add_processes(plan, layout, t_s, process, walks)
    used = walks["knots"] or walks.get("process") or walks.get("schuler")
    return factors.LabelledProblem(
        sessions, model, plan, layout, walks if used else None,
        lambda ss: plan_params(ss, model, **plan_kw),
    )  # fmt: skip


PROCESS_CHUNK_INTERVALS: int = 4
"""A chunk factor of a problem with processes spans about this many knot intervals."""


def process_chunk_size(lp: factors.LabelledProblem) -> int:
    """Sightings per chunk factor when terms are processes: a chunk's sightings span about
    :data:`PROCESS_CHUNK_INTERVALS` knot intervals of the densest process, so that each chunk
    touches a few knots (a narrow band: the elimination stays linear in the knots, as
    :func:`inscal_fg.drift.solve_drift`'s chunks), at least 8 and at most the usual size."""
    dk = min(rec["spec"].spacing() for rec in lp.walks["process"].values())
    dts = [np.diff(np.asarray(s.t_s, dtype=float)) for s in lp.sessions if s.n > 1]
    dt = np.concatenate(dts) if dts else np.zeros(0)
    dt = dt[dt > 0]
    step = float(np.median(dt)) if dt.size else dk
    return int(min(factors.auto_chunk_size(lp.n), max(8, PROCESS_CHUNK_INTERVALS * dk / step)))


def combined_t(sessions: Sequence[Session]) -> np.ndarray:
    """The sightings' times (s) of all sessions, one after another."""
    return np.concatenate([np.asarray(s.t_s, dtype=float) for s in sessions])


def _joint_estimate(sol: factors.Solution, opts: factors.SolveOptions) -> JointEstimate:
    """The :class:`JointEstimate` of a solution."""
    lp, st = sol.lp, sol.st
    plan = lp.plan
    walks = lp.walks or {"knots": {}, "q": {}}
    series = {}
    for q, (pos, tk) in walks["knots"].items():
        sd = np.sqrt(np.clip(np.diag(sol.C)[pos], 0.0, None)) / ARCSEC
        series[plan.names[q]] = [
            {"t_s": float(t), "value": float(sol.v[p] / ARCSEC), "sigma": float(e)}
            for t, p, e in zip(tk, pos, sd, strict=True)
        ]
    procs = process_tracks(walks, plan.names, sol.v, sol.C)  # (info["process"]: not walks)
    info: dict[str, Any] = {
        "rms_before_arcsec": sol.rms_before,
        "n_sightings": lp.n,
        "n_used": int(sol.kept.sum()),
        "dof": st.dof,
        "noise_level": st.noise_level,
        "warnings": list(st.warnings),
        "iterations": st.iterations,
        "random_walk_arcsec_per_sqrt_s": dict(walks["q"]),
        **held_values(opts.fixed),
        "priors": {
            plan.names[q]: {"value": v / ARCSEC, "sigma": s / ARCSEC}
            for q, (v, s) in sol.priors_rad.items()
        },
    }
    if procs:
        info["process"] = procs
    if sol.warm_info is not None:
        info["warm_start"] = sol.warm_info
    return JointEstimate(
        plan=plan,
        x=sol.x,
        cov=sol.cov,
        identifiability=sol.ident,
        s0=float(st.s0),
        sky_rms_arcsec=sol.sky_rms,
        rms_arcsec=sol.rms,
        information_rad=sol.FP,
        sessions=sol.sessions,
        series=series,
        key_values=np.asarray(sol.v, dtype=float),
        key_cov=np.asarray(sol.C, dtype=float),
        knots=dict(walks["knots"]),
        residuals_rad=sol.r,
        weights=np.asarray(sol.weights, dtype=float),
        kept=sol.kept,
        info=info,
        ident_inputs=sol.ident_inputs,
        final_jacobian=None if lp.walks else factors.FinalJacobian.of(sol.problem, sol.v, sol.inv),
    )


def solve(sessions: list, model: Model, options: dict[str, Any]) -> JointEstimate:
    """:func:`solve_joint` with the run's options (its wall-clock seconds in
    ``info["time_s"]``)."""
    t0 = time.perf_counter()
    est = solve_joint(
        sessions,
        model,
        priors=options["priors"],
        per_session=options["per_session"],
        shared=options["shared"],
        qualified_params=options["qualified_params"],
        robust=options["robust"],
        trust_sigmas=options["trust_sigmas"],
        weak_sigma_arcsec=options["weak_sigma_arcsec"],
        random_walk=options["random_walk"],
        knot_s=options["knot_s"] if options["knot_s"] is not None else 60.0,
        prior_gaussian=options.get("prior_gaussian"),
        fixed=options.get("fixed") or None,
        process=options.get("process") or None,
    )
    est.info["time_s"] = time.perf_counter() - t0
    return est


def solve_process(
    session: Session,
    model: Model,
    process: dict[str, ProcessSpec],
    **options: Any,
) -> Any:
    """One session with terms that are Gauss-Markov processes (``process``: {NAME:
    :class:`inscal_fg.process.ProcessSpec`}), through the one solver: the labelled problem of
    the session (:func:`_labelled_problem`) solved by :func:`inscal_fg.factors.solve_problem`,
    as a single session's :class:`inscal_fg.results.Estimate`: ``x`` and ``cov`` the constants
    (a process term's static value; its sigma accounts for the process), ``series`` each
    process term's track (constant + process at its knots, value and sigma arcsec), what the
    residuals and the series figure read; ``info["process"]`` the processes, their settings,
    constants and tracks. ``options``: those of :class:`inscal_fg.factors.SolveOptions`."""
    t0 = time.perf_counter()
    lp = _labelled_problem([session], model, {}, None, 60.0, process)
    if options.get("chunk_size") is None:
        options["chunk_size"] = process_chunk_size(lp)
    opts = factors.SolveOptions(**options)
    sol = factors.solve_problem(lp, opts)
    est = factors._estimate(sol, opts)
    procs = process_tracks(lp.walks, lp.plan.names, sol.v, sol.C)
    for label, rec in procs.items():
        est.series[label] = [{k: p[k] for k in ("t_s", "value", "sigma")} for p in rec["series"]]
    est.info["process"] = procs
    est.info["n_keys"] = len(lp.layout.keys)
    est.time_s = time.perf_counter() - t0
    return est


def problem_chunk(n: int) -> int:
    return factors.auto_chunk_size(n)


def _random_walks(
    plan: Plan,
    layout: factors.ParamLayout,
    t_s: np.ndarray,
    random_walk: dict[str, float],
    knot_s: float,
    value_at: str = "mean",
    joint_bound: bool = True,
) -> dict[str, Any]:
    """Make the random-walk labels knot tracks in ``layout`` (in place): the label's own key
    is its first knot, the further knots are appended (keys ``w{n}``); each sighting of the
    label sees the two knots around it with linear-interpolation weights. Knots every
    ``knot_s`` from the session's first sighting, as many as cover its last one (``ceil(span
    / knot_s - 1e-9)`` intervals, at least one: :func:`inscal_fg.limits.check_knots`'s count).
    Returns the between-factors, ``links`` (key positions a, b and sigma of each), ``knots``
    ({label position: (key positions, knot times)}), ``names`` of every key, ``T`` (labels x
    keys) and ``label_var`` (labels, rad^2): what a walk's label stands for. ``value_at="mean"``
    (a joint run's convention): the track's mean over the label's sightings (T: the mean
    interpolation weights), ``label_var`` 0; ``"last"`` (a single run's): the track at the
    label's last sighting (T: the interpolation weights there) and ``label_var`` the walk's
    Brownian-bridge variance there (:func:`inscal_fg.frames.bridge_variance`: the true walk is
    not the straight line between the knots); ``value_t`` ({label position: that time}).
    ``cell`` (sightings): the 4-knot-interval window of each walk sighting (-1 elsewhere), where
    a chunk factor may break so that it touches few knots (:func:`inscal_fg.factors._build`)."""

    if not (math.isfinite(knot_s) and knot_s > 0):
        raise InputError(f"--knot-s {knot_s:g}: give a positive number of seconds")
    rw: dict[int, float] = {}
    for name, q in random_walk.items():
        if not (math.isfinite(q) and q > 0):
            raise InputError(f"--random-walk {name}={q:g}: Q must be a positive number")
        for label in plan.expand(name, "--random-walk"):
            if plan.n_sessions > 1 and plan.parts[label][2] is None:
                base = plan.parts[label][0]
                raise InputError(
                    f"--random-walk {name}: {plan.names[label]} is shared by the sessions and a "
                    f"random walk runs within a session; make it per session (--per-session {base})"
                )
            rw[label] = q * ARCSEC
    # the knots of every walk counted, and bounded, before any key or factor is made
    labs_of = [[q for q in plan.labels_of(j) if q in rw] for j in range(len(plan.copy))]
    grid: dict[int, tuple[float, int]] = {}  # label: (first time, knots) of its session's grid
    for q in (q for labs in labs_of for q in labs):
        m = plan.parts[q][2] or 1  # a walk runs within its session: the session's grid
        t_sess = t_s[plan.offsets[m - 1] : plan.offsets[m]]
        t0 = float(t_sess.min())
        n_int = max(1, math.ceil((float(t_sess.max()) - t0) / knot_s - 1e-9))
        grid[q] = (t0, n_int + 1)
    if grid:
        from ..model.limits import check_knots, check_walk_unknowns

        spans = [(n - 1) * knot_s for _, n in grid.values()]
        check_knots(
            sum(spans) / len(spans), knot_s, len(grid),
            over=f"the sessions ({len(grid)} walk(s), {sum(spans):.6g} s in all)",
            joint=joint_bound,
        )  # fmt: skip
        check_walk_unknowns(
            t_s.size, plan.k - len(grid), [n for _, n in grid.values()], knot_s, max(spans)
        )
    names = list(plan.names)
    out: dict[str, Any] = {"factors": [], "links": [], "knots": {}, "names": names}
    out["value_t"], out["cell"] = {}, np.full(t_s.size, -1, dtype=np.int64)
    rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    label_var = np.zeros(plan.k)
    for j, cp in enumerate(plan.copy):
        labs = labs_of[j]
        if not labs:
            continue
        idx = np.zeros((cp.size, 2), dtype=int)
        w = np.zeros((cp.size, 2))
        sel = cp >= 0
        idx[sel, 0] = idx[sel, 1] = cp[sel]
        w[sel, 0] = 1.0
        for q in labs:
            s = np.flatnonzero(cp == q)
            t = t_s[s]
            t0, n_knot = grid[q]
            tk = t0 + knot_s * np.arange(n_knot)
            pos = [q]
            for r in range(1, n_knot):
                pos.append(len(layout.keys))
                layout.keys.append(gtsam.symbol("w", len(layout.keys)))
                names.append(f"{plan.names[q]}[t={tk[r]:.0f}s]")
            posa = np.array(pos)
            a = np.clip(np.floor((t - t0) / knot_s).astype(int), 0, n_knot - 2)
            f = (t - tk[a]) / knot_s
            idx[s, 0], idx[s, 1] = posa[a], posa[a + 1]
            w[s, 0], w[s, 1] = 1.0 - f, f
            out["factors"] += random_walk_factors([layout.keys[p] for p in pos], tk, rw[q])
            for r in range(n_knot - 1):
                out["links"].append((pos[r], pos[r + 1], rw[q] * math.sqrt(knot_s)))
            out["cell"][s] = a // 4
            if value_at == "last":
                i = int(np.argmax(t))
                row = np.zeros(n_knot)
                row[a[i]] += 1.0 - f[i]
                row[a[i] + 1] += f[i]
                label_var[q] = float(bridge_variance(rw[q], knot_s, f[i : i + 1])[0])
                out["value_t"][q] = float(t[i])
            else:
                row = (np.bincount(a, 1.0 - f, n_knot) + np.bincount(a + 1, f, n_knot)) / s.size
            rows[q] = (posa, row)
            out["knots"][q] = (posa, tk)
        layout.index[j] = idx
        layout.weight[j] = w
    layout.labels = names
    T = np.zeros((plan.k, len(layout.keys)))
    for q in range(plan.k):
        if q in rows:
            T[q, rows[q][0]] = rows[q][1]
        else:
            T[q, q] = 1.0
    out["T"] = T
    out["label_var"] = label_var
    out["q"] = {plan.names[q]: rw[q] / ARCSEC for q in rw}
    return out


def _schuler_terms(
    plan: Plan,
    layout: factors.ParamLayout,
    t_s: np.ndarray,
    names: Sequence[str],
    omega: float,
    walks: dict[str, Any],
    value_at: str = "mean",
) -> None:
    """Give the labels of ``names`` a Schuler pair (in place): two constant keys (``.sin``,
    ``.cos``) that each of the label's sightings at time t sees with weights ``sin(omega t)``,
    ``cos(omega t)``, beside its constant or its knots; the label's row of ``walks["T"]`` gains
    the pair as ``value_at`` says (:func:`_random_walks`): at the label's time (``value_t``,
    its last sighting) or their mean weights over its sightings. ``walks["schuler"]``:
    {label position: (sin, cos key positions)}."""
    sch: dict[int, tuple[int, int]] = walks.setdefault("schuler", {})
    extra = [[] for _ in range(plan.k)]  # (key position, weight) per label, for T
    for name in names:
        for q in plan.expand(name, "--schuler"):
            ps, pc = len(layout.keys), len(layout.keys) + 1
            for p, part in ((ps, "sin"), (pc, "cos")):
                layout.keys.append(gtsam.symbol("w", p))
                walks["names"].append(f"{plan.names[q]}.{part}")
            sch[q] = (ps, pc)
            j, n = plan.model.index(plan.parts[q][0]), t_s.size
            ix, wt = layout.index[j], layout.weight[j]
            if isinstance(ix, int | np.integer):
                ix, wt = np.full((n, 1), int(ix)), np.ones((n, 1))
            sel = np.asarray(plan.copy[j] == q, dtype=float)
            ph = omega * t_s
            pair = np.stack([np.full(n, ps), np.full(n, pc)], 1)
            layout.index[j] = np.concatenate([ix, pair], 1)
            layout.weight[j] = np.concatenate(
                [wt, np.stack([np.sin(ph), np.cos(ph)], 1) * sel[:, None]], 1
            )
            if value_at == "last":  # the pair at the label's time: its walk's, or last sighting
                tq = walks["value_t"].setdefault(q, float(np.max(t_s[sel > 0])))
                extra[q] = [(ps, math.sin(omega * tq)), (pc, math.cos(omega * tq))]
            else:
                extra[q] = [
                    (ps, float(np.mean(np.sin(ph[sel > 0])))),
                    (pc, float(np.mean(np.cos(ph[sel > 0])))),
                ]
    layout.labels = walks["names"]
    T = np.zeros((plan.k, len(layout.keys)))
    T0 = walks.get("T")
    if T0 is None:
        T0 = np.eye(plan.k)
    T[:, : T0.shape[1]] = T0
    for q, terms in enumerate(extra):
        for p, c in terms:
            T[q, p] = c
    walks["T"] = T


def joint_information(
    sessions: Sequence[Session],
    model: Model,
    x_rad: dict[str, float] | None = None,
    sigma_arcsec: float = 1.0,
    **plan_kw: Any,
) -> tuple[Plan, np.ndarray]:
    """Fisher information (k x k, rad^-2) of the labelled parameters at values ``x_rad``
    ({label: rad}, zeros elsewhere) with per-component sky noise ``sigma_arcsec`` (or the
    sessions' sigma columns): the joint CRLB is its inverse. For ``plan``."""
    plan = plan_params(sessions, model, **plan_kw)
    data = combined_data(sessions, sigma_arcsec * ARCSEC, model=model)
    layout = plan.layout()
    problem = factors.build_graph(data, model, layout, chunk_size=factors.auto_chunk_size(data.n))
    v = np.array([(x_rad or {}).get(nm, 0.0) for nm in plan.names])
    lin = problem.graph.linearize(factors._values(layout.keys, v))
    return plan, factors.linearized_information(problem, lin)


# --------------------------------------------------------------------------------------------
# Planning: what a second instrument or a second night buys
# --------------------------------------------------------------------------------------------
@dataclass
class ShipPlan:
    """Predicted (Cramer-Rao) sigmas of every combination of the first 1..I instruments and
    1..M nights of a ship preset. ``configs``: one dict per combination: ``instruments``,
    ``nights``, ``n_sightings``, ``sigma_arcsec`` ({label: arcsec or None where undetermined}),
    ``status``; ``model``, ``noise_arcsec``, ``scenario``."""

    scenario: str
    model: Model
    noise_arcsec: float
    instruments: list[str]
    configs: list[dict[str, Any]]

    def to_json(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "model": {"ins_model": self.model.ins_model, "params": list(self.model.params)},
            "noise_arcsec": self.noise_arcsec,
            "instruments": list(self.instruments),
            "configs": self.configs,
        }

    def first_copy(self, config: dict[str, Any], base: str) -> float | None:
        """Predicted sigma of ``base``'s first copy in a configuration: the first instrument's
        theodolite term, the first night's INS term."""
        for label, sig in config["sigma_arcsec"].items():
            b, inst, sess = split_label(label)
            if b == base and inst in (None, self.instruments[0]) and sess in (None, 1):
                return sig
        return None


def plan_ship(
    scenario: str = "two-nights",
    *,
    model: Model | None = None,
    seed: int = 0,
    priors: dict[str, tuple[float, float]] | None = None,
    weak_sigma_arcsec: float = WEAK_SIGMA_ARCSEC,
    **overrides: Any,
) -> ShipPlan:
    """The joint CRLB of a ship preset (:data:`inscal_fg.simulate.SHIP_PRESETS`) with its
    first 1..I instruments and first 1..M nights, at the preset's truth (the geometry of
    :func:`inscal_fg.simulate.simulate_ship` noise-free; ``overrides`` as there, e.g. ``n``,
    ``sigma_arcsec``). Priors ``{NAME: (value, sigma)}`` arcsec by label or unqualified name
    (every copy). Default parameters: the INS model's and the six mounting and reading terms
    ``tilt_bow tilt_stbd c b g h``."""
    noise = float(overrides.pop("sigma_arcsec", sim.PRESETS["cruise"].get("sigma_arcsec", 1.0)))
    if not (math.isfinite(noise) and noise > 0):
        raise InputError("sigma_arcsec of the planned sessions must be > 0; give the noise")
    nights = sim.simulate_ship(scenario, seed, sigma_arcsec=0.0, **overrides)
    ins_model = nights[0][1]["ins_model"]
    if model is None:
        model = Model(
            ins_model, INS_PARAMS[ins_model] + ("tilt_bow", "tilt_stbd", "c", "b", "g", "h")
        )
    instruments = list(nights[0][1]["instruments"])
    configs = []
    for n_inst in range(1, len(instruments) + 1):
        for n_night in range(1, len(nights) + 1):
            sessions, truths = [], []
            for m in range(n_night):
                table, truth = nights[m]
                table = table[table["instrument"].isin(instruments[:n_inst])].reset_index(drop=True)
                sessions.append(session_from_frame(table, path=f"night{m + 1}"))
                truths.append(truth)
            plan = plan_params(sessions, model)
            x = {}
            for label, (base, inst, sess) in zip(plan.names, plan.parts, strict=True):
                p = truths[(sess or 1) - 1]["params"]
                x[label] = float(p.get(make_label(base, inst, None), p.get(base, 0.0))) * ARCSEC
            _, F = joint_information(sessions, model, x, sigma_arcsec=noise)
            for name, (_, sigma) in (priors or {}).items():
                for q in plan.expand(name, "--prior"):
                    F[q, q] += 1.0 / (sigma * ARCSEC) ** 2
            ident = analyze(F, plan.names, weak_sigma_arcsec=weak_sigma_arcsec, ins_model=ins_model)
            cov = np.linalg.pinv(F, rcond=1e-14)
            s = np.sqrt(np.clip(np.diag(cov), 0.0, None)) / ARCSEC
            configs.append(
                {
                    "instruments": n_inst,
                    "nights": n_night,
                    "n_sightings": int(sum(ss.n for ss in sessions)),
                    "sigma_arcsec": {
                        nm: (None if nm in ident["undetermined"] else float(s[q]))
                        for q, nm in enumerate(plan.names)
                    },
                    "status": dict(ident["status"]),
                    "determined_combinations": ident["determined_combinations"],
                }
            )
    return ShipPlan(scenario, model, noise, instruments, configs)


def format_ship_plan(res: ShipPlan) -> str:
    """The comparison table: each term's predicted sigma (its first copy: the first
    instrument's, the first night's) for every number of instruments and nights."""
    head = [f"{c['instruments']} instr x {c['nights']} night" for c in res.configs]
    lines = [
        f"Planned ship calibration: preset {res.scenario}, instruments "
        f"{' '.join(res.instruments)}, {res.model.ins_model} INS model, noise "
        f"{res.noise_arcsec:g} arcsec",
        "Predicted sigma (arcsec; Cramer-Rao bound) of each term's first copy (instrument "
        f"{res.instruments[0]}, night 1) with the first instruments and nights:",
        "",
        f"{'parameter':<12}" + "".join(f"{h:>20}" for h in head),
        f"{'sightings':<12}" + "".join(f"{c['n_sightings']:>20d}" for c in res.configs),
    ]
    for base in res.model.params:
        cells = []
        for c in res.configs:
            v = res.first_copy(c, base)
            cells.append("undetermined" if v is None else f"{v:.3g}")
        lines.append(f"{base:<12}" + "".join(f"{t:>20}" for t in cells))
    return "\n".join(lines) + "\n"
