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
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from . import factors, staging
from . import simulate as sim
from .drift import random_walk_factors
from .errors import EstimationError, InputError
from .frames import ARCSEC, INS_PARAMS, Model, is_param
from .identifiability import WEAK_SIGMA_ARCSEC, analyze
from .results import held_values
from .session import Session, session_from_frame

INSTRUMENT_COLUMN = "instrument"
INSTRUMENT_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,40}")
_LABEL = re.compile(r"^([^@#]+)(?:@([A-Za-z0-9_.\-]+))?(?:#(\d+))?$")


def joint_key(q: int) -> int:
    """GTSAM key of labelled parameter number q: ``j{q}``."""
    return gtsam.symbol("j", q)


def instrument_labels(session: Session) -> np.ndarray | None:
    """The ``instrument`` column of a session as text (N,), or None when the session has none.
    InputError (file, row, column) for an empty or unusable name."""
    extra = session.extra
    if extra is None or INSTRUMENT_COLUMN not in extra.columns:
        return None
    out = []
    for row, cell in zip(session.row, extra[INSTRUMENT_COLUMN].to_numpy(), strict=True):
        if isinstance(cell, float) and math.isfinite(cell) and cell == int(cell):
            cell = int(cell)  # a numeric column ("1", "2") was read as numbers
        text = "" if cell is None or (isinstance(cell, float) and math.isnan(cell)) else str(cell)
        text = text.strip()
        if not INSTRUMENT_NAME.fullmatch(text):
            raise InputError(
                f"{session.path or 'session'}:{int(row)}:{INSTRUMENT_COLUMN}: "
                f"{'empty' if not text else repr(text)} is not an instrument name; use 1-40 "
                "letters, digits, '_', '.' or '-' (e.g. T1)"
            )
        out.append(text)
    return np.array(out, dtype=object)


def has_instruments(session: Session) -> bool:
    """True when the session has an ``instrument`` column (then names are qualified)."""
    return session.extra is not None and INSTRUMENT_COLUMN in session.extra.columns


def split_label(label: str) -> tuple[str, str | None, int | None]:
    """``"c@T1#2"`` -> ``("c", "T1", 2)``; unqualified parts are None."""
    m = _LABEL.match(label)
    if not m:
        raise InputError(f"{label!r} is not a parameter name (NAME, NAME@INSTRUMENT, NAME#N)")
    return m.group(1), m.group(2), int(m.group(3)) if m.group(3) else None


def make_label(name: str, instrument: str | None, session: int | None) -> str:
    return name + (f"@{instrument}" if instrument else "") + (f"#{session}" if session else "")


@dataclass
class Plan:
    """Which labelled parameters a joint problem has and which copy each sighting sees.

    ``labels[q]`` = ``(base name, instrument or None, session number or None)``;
    ``copy[j]`` (N,) int: the label position of base parameter j for each sighting (-1 where the
    sighting's instrument does not estimate that term)."""

    model: Model
    names: list[str]
    parts: list[tuple[str, str | None, int | None]]
    copy: list[np.ndarray]
    instruments: list[str | None]
    n_sessions: int
    offsets: list[int] = field(default_factory=list)
    """Index of each session's first sighting in the combined data (and the total last)."""

    @property
    def k(self) -> int:
        return len(self.names)

    def layout(self) -> factors.ParamLayout:
        keys = [joint_key(q) for q in range(self.k)]
        index: list[Any] = []
        weight: list[Any] = []
        prior_keys: list[list[int]] = []
        for cp in self.copy:
            u = np.unique(cp)
            if u.size == 1 and u[0] >= 0:
                index.append(int(u[0]))
                weight.append(1.0)
            else:
                index.append(np.where(cp >= 0, cp, 0).astype(int)[:, None])
                weight.append((cp >= 0).astype(float)[:, None])
            prior_keys.append(sorted(int(q) for q in u if q >= 0))
        return factors.ParamLayout(
            model=self.model,
            keys=keys,
            labels=list(self.names),
            index=index,
            weight=weight,
            prior_keys=prior_keys,
        )

    def expand(self, name: str, what: str) -> list[int]:
        """Label positions an option's name means: an exact label, or an unqualified (or
        partly qualified) name standing for every copy that matches."""
        if name in self.names:
            return [self.names.index(name)]
        base, inst, sess = split_label(name)
        hits = [
            q
            for q, (b, i, s) in enumerate(self.parts)
            if b == base and (inst is None or i == inst) and (sess is None or s == sess)
        ]
        if not hits:
            raise InputError(
                f"{what} {name!r}: no such estimated parameter; estimated: {' '.join(self.names)}"
            )
        return hits


def plan_params(
    sessions: Sequence[Session],
    model: Model,
    *,
    per_session: Sequence[str] = (),
    shared: Sequence[str] = (),
    qualified_params: Sequence[str] = (),
) -> Plan:
    """The labelled parameters of ``model`` over ``sessions`` (see the module docstring).

    ``qualified_params``: names of ``--params`` given with an instrument (``c@T2``): that term
    for that instrument only (its base name must be in ``model.params``)."""
    ins = set(INS_PARAMS[model.ins_model])
    for nm in list(per_session) + list(shared):
        if nm not in model.params:
            raise InputError(
                f"--per-session/--shared {nm!r}: not an estimated parameter "
                f"({' '.join(model.params)})"
            )
    both = set(per_session) & set(shared)
    if both:
        raise InputError(f"--per-session and --shared both name {sorted(both)}; name each once")
    labelled = [instrument_labels(s) for s in sessions]
    any_inst = any(lab is not None for lab in labelled)
    inst_rows = [
        lab if lab is not None else np.full(s.n, "default" if any_inst else None, dtype=object)
        for s, lab in zip(sessions, labelled, strict=True)
    ]
    instruments: list[str | None] = []
    for rows in inst_rows:
        for name in rows:
            if name not in instruments:
                instruments.append(name)
    only: dict[str, set[str]] = {}
    for text in qualified_params:
        base, inst, sess = split_label(text)
        if sess is not None or inst is None or base not in model.params or base in ins:
            raise InputError(
                f"--params {text!r}: qualify a theodolite term with an instrument only (NAME@INSTR)"
            )
        if inst not in instruments:
            raise InputError(
                f"--params {text!r}: no instrument {inst!r} in the sessions "
                f"({' '.join(str(i) for i in instruments)})"
            )
        only.setdefault(base, set()).add(inst)
    several = len(sessions) > 1
    inst_all = np.concatenate(inst_rows) if inst_rows else np.array([], dtype=object)
    sess_all = np.concatenate([np.full(s.n, m + 1) for m, s in enumerate(sessions)])
    names: list[str] = []
    parts: list[tuple[str, str | None, int | None]] = []
    copy: list[np.ndarray] = []
    for base in model.params:
        is_ins = base in ins
        per = several and ((is_ins and base not in shared) or (not is_ins and base in per_session))
        cp = np.full(inst_all.size, -1, dtype=int)
        for m in range(len(sessions)) if per else [None]:
            for inst in [None] if is_ins else instruments:
                if inst is not None and base in only and inst not in only[base]:
                    continue
                sel = np.ones(inst_all.size, dtype=bool)
                if m is not None:
                    sel &= sess_all == m + 1
                if inst is not None:
                    sel &= inst_all == inst
                if not sel.any():
                    continue
                cp[sel] = len(names)
                parts.append((base, inst, None if m is None else m + 1))
                names.append(make_label(base, inst, None if m is None else m + 1))
        copy.append(cp)
    offsets = np.cumsum([0] + [s.n for s in sessions]).tolist()
    return Plan(model, names, parts, copy, instruments, len(sessions), offsets)


def combined_data(
    sessions: Sequence[Session], sigma_rad: float | None = None
) -> factors.SightingData:
    """The sightings of all sessions, one after another, as one :class:`SightingData`
    (times and rows stay those of each session)."""
    parts = [factors.SightingData.from_session(s, sigma_rad) for s in sessions]
    return factors.SightingData(
        **{f: np.concatenate([getattr(p, f) for p in parts]) for f in parts[0].__dataclass_fields__}
    )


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
    azimuth times cos E), for the checks and ``--residuals`` (inscal_fg/joint_checks.py)."""
    weights: np.ndarray | None = None
    """The final robust weight of every sighting (N,)."""
    kept: np.ndarray | None = None
    """(N,) bool: the sightings the answer uses (not rejected, active)."""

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

    ``prior_gaussian``: a joint Gaussian prior on labels (``names`` are labels: a previous
    calibration, :func:`inscal_fg.calibration.prior_from_labels`), beside ``priors``.

    ``fixed``: ``{NAME: arcsec}`` values held for parameters not estimated (a ``--model``
    file's ``=`` terms), the same for every instrument and session, as in
    :func:`inscal_fg.factors.solve`; recorded in ``info["fixed_arcsec"]``."""
    if not sessions:
        raise InputError("no session given")
    if robust not in factors.ROBUST_KERNELS:
        raise InputError(f"robust kernel {robust!r} unknown; use one of {factors.ROBUST_KERNELS}")
    for name, val in (fixed or {}).items():  # as factors.solve checks them
        if not is_param(name, model.ins_model) or name in model.params or not math.isfinite(val):
            why = "is estimated" if name in model.params else "is not a parameter of this model"
            raise InputError(
                f"fixed value {name}={val}: {why if math.isfinite(val) else 'not finite'}; "
                f"fix only parameters of the {model.ins_model!r} model that are not estimated"
            )
    fixed_rad = {k: v * ARCSEC for k, v in (fixed or {}).items()} or None
    plan = plan_params(
        sessions, model, per_session=per_session, shared=shared, qualified_params=qualified_params
    )
    n = sum(s.n for s in sessions)
    if n == 0:
        raise EstimationError("the sessions have no sightings")
    if 2 * n < plan.k:
        raise EstimationError(f"{n} sightings give {2 * n} residuals for {plan.k} parameters")
    given = [s.sigma_az is not None and s.sigma_el is not None for s in sessions]
    if any(given) and not all(given):
        raise InputError("some sessions give sigma columns and some do not; give them in all")
    noise_given = all(given)
    sigma_nom = (
        sigma_arcsec if sigma_arcsec is not None else factors.NOMINAL_SIGMA_ARCSEC
    ) * ARCSEC
    data = combined_data(sessions, sigma_nom)
    layout = plan.layout()
    walks = _random_walks(plan, layout, data.t_s, random_walk or {}, knot_s)
    problem = factors.build_graph(
        data,
        model,
        layout,
        chunk_size=chunk_size or factors.auto_chunk_size(n),
        robust=factors.RobustState(),
        extra_factors=walks["factors"],
        fixed_rad=fixed_rad,
    )
    key_names = walks["names"]
    priors_rad: dict[int, tuple[float, float]] = {}
    for name, (value, sigma) in (priors or {}).items():
        if not (math.isfinite(value) and math.isfinite(sigma) and sigma > 0):
            raise InputError(f"prior on {name!r}: value and sigma must be finite and sigma > 0")
        for q in plan.expand(name, "--prior"):
            if q in priors_rad:
                raise InputError(f"--prior {name!r}: {plan.names[q]} has a prior already")
            priors_rad[q] = (value * ARCSEC, sigma * ARCSEC)
    for q, (value, sigma) in priors_rad.items():
        problem.graph.add(
            gtsam.PriorFactorVector(
                layout.keys[q], np.array([value]), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
            )
        )
    gauss = _label_prior(prior_gaussian, plan, layout)
    if gauss is not None:
        problem.graph.add(gauss[0])
    x = np.zeros(len(layout.keys))
    with np.errstate(divide="ignore", invalid="ignore"):
        r0 = factors.sighting_residuals(problem, x)
    if not np.all(np.isfinite(r0)):
        raise EstimationError(
            "non-finite residual: a reading at the zenith or the horizon, where a tan E, sec E or "
            "cot E term of the model is infinite, or NaN input; remove those sightings"
        )
    rms_before = float(np.sqrt(np.mean(r0**2))) / ARCSEC

    # 1. exact null directions (at the start) get gauge priors, as factors.solve does
    F0 = factors.linearized_information(
        problem, problem.graph.linearize(factors._values(layout.keys, x))
    )
    ident0 = analyze(F0, key_names)
    scale = float(np.max(np.diag(F0)))
    gauge_sigma = 1e-3 / math.sqrt(max(scale, 1e-300))
    pinned: set[int] = set()
    for wd in ident0["weak_directions"]:
        if not wd["null"]:
            continue
        # the largest loading pinned; loadings equal to 1e-6 (a null direction shared by
        # several copies, e.g. droll#1, droll#2, tilt_stbd) go by label order, not by
        # the rounding of the information (which the condensed chunk factors change)
        for nm in factors.gauge_order(wd["loadings"]):
            q = key_names.index(nm)
            if q not in pinned:
                pinned.add(q)
                problem.gauge.append(
                    gtsam.PriorFactorVector(
                        layout.keys[q],
                        np.array([0.0]),
                        gtsam.noiseModel.Isotropic.Sigma(1, gauge_sigma),
                    )
                )
                break

    def share(joint) -> float:
        total = sum(float(joint([layout.keys[q]])[0, 0]) / s**2 for q, (_, s) in priors_rad.items())
        for a, b, sigma in walks["links"]:
            C = joint([layout.keys[a], layout.keys[b]])
            total += float(C[0, 0] + C[1, 1] - 2.0 * C[0, 1]) / sigma**2
        if gauss is not None:
            total += float(np.sum(gauss[2] * joint(gauss[1])))
        return total

    # 2.-5. the staged estimator
    st = staging.run_stages(
        problem,
        x,
        robust=robust,
        robust_k=None,
        refit=True,
        noise_source="session" if noise_given else "estimated",
        n_unknowns=len(layout.keys) - len(pinned),
        trust_sigmas=trust_sigmas,
        absolute_factors=bool(priors_rad) or bool(walks["links"]) or gauss is not None,
        absolute_share=share if priors_rad or walks["links"] or gauss is not None else None,
        max_iterations=max_iterations,
    )
    v = st.v
    C = staging.joint_covariance(st.lin, layout.keys, v, st.cov_scale)(list(layout.keys))
    T = walks["T"]  # labels from key values: unit rows, a walk's mean over its sightings
    x, cov = T @ v, T @ C @ T.T
    if walks["links"]:
        # identifiability over the labels as constants at the answer (as drift.solve_drift)
        const = factors.build_graph(
            data, model, plan.layout(), chunk_size=problem_chunk(n), fixed_rad=fixed_rad
        )
        for q, (value, sigma) in priors_rad.items():
            const.graph.add(
                gtsam.PriorFactorVector(
                    joint_key(q), np.array([value]), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
                )
            )
        gauss_c = _label_prior(prior_gaussian, plan, const.layout)
        if gauss_c is not None:
            const.graph.add(gauss_c[0])
        lin_c = const.graph.linearize(factors._values(const.layout.keys, x))
        FP = factors.linearized_information(const, lin_c)
    else:
        FP = factors.linearized_information(problem, st.lin) * st.info_scale
    series = {}
    for q, (pos, tk) in walks["knots"].items():
        sd = np.sqrt(np.clip(np.diag(C)[pos], 0.0, None)) / ARCSEC
        series[plan.names[q]] = [
            {"t_s": float(t), "value": float(v[p] / ARCSEC), "sigma": float(e)}
            for t, p, e in zip(tk, pos, sd, strict=True)
        ]
    ident = staging.identify(
        FP,
        model,
        x=x,
        cov=cov,
        weak_sigma_arcsec=weak_sigma_arcsec,
        noise=st.noise_for_advice(robust),
        names=plan.names,
    )
    r = factors.sighting_residuals(problem, v)
    kept = (data.active > 0) & ~st.rejected
    per: list[dict[str, Any]] = []
    a = 0
    for m, s in enumerate(sessions):
        b = a + s.n
        k_m = kept[a:b]
        rr = r[a:b][k_m]
        per.append(
            {
                "session": m + 1,
                "path": s.path,
                "n_sightings": int(s.n),
                "n_used": int(k_m.sum()),
                "rejected_rows": [int(w) for w in s.row[st.rejected[a:b]]],
                "sky_rms_arcsec": (
                    math.sqrt(float(np.sum(rr**2)) / max(1, rr.shape[0])) / ARCSEC
                    if rr.size
                    else None
                ),
                "instruments": sorted({str(i) for i in plan_instruments(plan, a, b)}),
            }
        )
        a = b
    n_kept = int(kept.sum())
    return JointEstimate(
        plan=plan,
        x=x,
        cov=cov,
        identifiability=ident,
        s0=float(st.s0),
        sky_rms_arcsec=math.sqrt(float(np.sum(r[kept] ** 2)) / n_kept) / ARCSEC,
        rms_arcsec=math.sqrt(float(np.mean(r[kept] ** 2))) / ARCSEC,
        information_rad=FP,
        sessions=per,
        series=series,
        key_values=np.asarray(v, dtype=float),
        key_cov=np.asarray(C, dtype=float),
        knots=dict(walks["knots"]),
        residuals_rad=r,
        weights=np.asarray(st.weights, dtype=float),
        kept=kept,
        info={
            "rms_before_arcsec": rms_before,
            "n_sightings": n,
            "n_used": n_kept,
            "dof": st.dof,
            "noise_level": st.noise_level,
            "warnings": list(st.warnings),
            "iterations": st.iterations,
            "random_walk_arcsec_per_sqrt_s": dict(walks["q"]),
            **held_values(fixed),
            "priors": {
                plan.names[q]: {"value": v / ARCSEC, "sigma": s / ARCSEC}
                for q, (v, s) in priors_rad.items()
            },
        },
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
    )
    est.info["time_s"] = time.perf_counter() - t0
    return est


def _label_prior(
    prior: factors.GaussianPrior | None, plan: Plan, layout: factors.ParamLayout
) -> tuple[gtsam.NonlinearFactor, list[int], np.ndarray] | None:
    """A joint Gaussian prior on labels as one factor (error ``R (x - mean)``, ``R^T R = W``,
    as :meth:`inscal_fg.factors.GaussianPrior.factor`), its keys and ``W`` (rad^-2); None
    without a prior or with no information in it."""
    if prior is None:
        return None
    unknown = [n for n in prior.names if n not in plan.names]
    if unknown:
        raise InputError(f"joint prior on {unknown}, which are not estimated labels")
    W = np.asarray(prior.information_arcsec2, dtype=float) / ARCSEC**2
    W = 0.5 * (W + W.T)
    lam, V = np.linalg.eigh(W)
    keep = lam > lam.max() * 1e-12 if lam.size and lam.max() > 0 else np.zeros(0, bool)
    if not keep.any():
        return None
    R = np.sqrt(lam[keep])[:, None] * V[:, keep].T
    mean = np.asarray(prior.mean_arcsec, dtype=float) * ARCSEC
    keys = [layout.keys[plan.names.index(n)] for n in prior.names]

    def error(this, values, H):
        xv = np.array([values.atVector(key)[0] for key in keys])
        if H is not None:
            for i in range(len(keys)):
                H[i] = np.ascontiguousarray(R[:, i : i + 1])
        return R @ (xv - mean)

    f = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(R.shape[0]), keys, error)
    return f, keys, W


def problem_chunk(n: int) -> int:
    return factors.auto_chunk_size(n)


def _random_walks(
    plan: Plan,
    layout: factors.ParamLayout,
    t_s: np.ndarray,
    random_walk: dict[str, float],
    knot_s: float,
) -> dict[str, Any]:
    """Make the random-walk labels knot tracks in ``layout`` (in place): the label's own key
    is its first knot, the further knots are appended (keys ``w{n}``); each sighting of the
    label sees the two knots around it with linear-interpolation weights. Returns the
    between-factors, ``links`` (key positions a, b and sigma of each), ``knots``
    ({label position: (key positions, knot times)}), ``names`` of every key and ``T`` (labels
    x keys: a constant label's unit row, a walk's mean weights over its sightings)."""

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
    labs_of = [[int(q) for q in np.unique(cp) if int(q) in rw] for cp in plan.copy]
    grid: dict[int, tuple[float, int]] = {}  # label: (first time, knots) of its session's grid
    for q in (q for labs in labs_of for q in labs):
        m = plan.parts[q][2] or 1  # a walk runs within its session: the session's grid
        t_sess = t_s[plan.offsets[m - 1] : plan.offsets[m]]
        t0 = float(t_sess.min())
        grid[q] = (t0, max(2, int(math.ceil((float(t_sess.max()) - t0) / knot_s)) + 1))
    if grid:
        from .limits import check_knots, check_walk_unknowns

        spans = [(n - 1) * knot_s for _, n in grid.values()]
        check_knots(
            sum(spans) / len(spans), knot_s, len(grid),
            over=f"the sessions ({len(grid)} walk(s), {sum(spans):.6g} s in all)", joint=True,
        )  # fmt: skip
        check_walk_unknowns(
            t_s.size, plan.k - len(grid), [n for _, n in grid.values()], knot_s, max(spans)
        )
    names = list(plan.names)
    out: dict[str, Any] = {"factors": [], "links": [], "knots": {}, "names": names}
    rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}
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
            mean = (np.bincount(a, 1.0 - f, n_knot) + np.bincount(a + 1, f, n_knot)) / s.size
            rows[q] = (posa, mean)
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
    out["q"] = {plan.names[q]: rw[q] / ARCSEC for q in rw}
    return out


def plan_instruments(plan: Plan, a: int, b: int) -> set[str]:
    """The instruments of sightings a:b (from the theodolite terms' copies)."""
    out: set[str] = set()
    for cp in plan.copy:
        for q in np.unique(cp[a:b]):
            if q >= 0 and plan.parts[q][1] is not None:
                out.add(plan.parts[q][1])
    return out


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
    data = combined_data(sessions, sigma_arcsec * ARCSEC)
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
