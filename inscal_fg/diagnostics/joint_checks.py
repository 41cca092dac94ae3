"""Model checks of a joint run: several sessions (nights), several instruments (docs/joint.md,
"Model checks in a joint run").

The tests are those of :mod:`inscal_fg.checks` (its functions are called here), each asked of
the part of the data it is about:

* ``noise_level``: the joint s0 with its chi-square interval (one noise level for the joint
  solve), and each session's instruments' own s0 against it: with sigma columns, an
  instrument whose columns understate its noise; with the noise estimated, an instrument (or
  night) noisier than the common noise level, so that the joint fit weights it too much.
  Bonferroni over the groups.
* ``whiteness``: per session (a drifting INS bias shows in its own night). The lag-1 test pairs
  only consecutive sightings of one instrument within its pass: two instruments on the same star
  at the same time share the star's place, the refraction and the INS attitude, so their
  residuals are not independent evidence of whiteness and pairing them would test those common
  errors, not the noise. The random-walk test across passes runs on the session's labels (its
  INS terms, each instrument's terms) with the passes of the instruments that overlap in time
  merged into one segment: a drifting INS term moves every instrument's rows of the segment, a
  drifting mounting only its own.
* ``ins_model``: the other INS model fitted jointly to the same kept sightings; each session's
  chi-square difference is its evidence, their sum the joint one (equal parameter counts: the
  AIC difference). One INS, one model: the choice is made for all sessions.
* ``filter_health``: the Kalman references (the paper's filter, the EKF) run on each (session,
  instrument) group (inscal_fg/commands/joint_cli.py); the single run's check
  (:func:`inscal_fg.checks.check_filters`) on each group's filters. It judges the references,
  not the delivered joint answer: ``--strict-references`` counts it, ``--strict`` does not.
  Not applicable when ``--methods`` leaves the references out.
* ``outliers``: per session and instrument, at the Bonferroni bound over all kept sightings.
* ``passes``: per session and instrument (a pass is one instrument's track of one star), at the
  Bonferroni bound over all their passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from ..estimation import factors, joint
from ..estimation.factors import NOMINAL_SIGMA_ARCSEC
from ..estimation.joint import instrument_labels, solve, split_label
from ..estimation.labels import Plan, combined_data, make_label
from ..inputs.session import Session
from ..model.frames import ARCSEC, INS_PARAMS, Model
from ..model.identifiability import analyze
from ..plumbing.errors import EstimationError, InputError, located
from . import check_registry as registry
from . import checks as ck
from . import consider as cons


@dataclass(frozen=True)
class LabelModel:
    """The part of :class:`inscal_fg.frames.Model` the checks read (``params``, ``k``,
    ``ins_model``), over the joint labels (``eps_n#2``, ``c@T1``)."""

    ins_model: str
    params: tuple[str, ...]

    @property
    def k(self) -> int:
        return len(self.params)


@dataclass
class SessionView:
    """One session's part of a joint answer: its sightings' label columns ``cols`` (label
    positions), the sky residuals ``r`` (n, 2) rad, their Jacobian over ``cols`` ``J`` (n, 2,
    len(cols)) or None (random walks), ``kept`` (n,), the instrument of each sighting and the
    groups ``{instrument: indices}``, the pass label of each sighting within its instrument and
    the pass names, the merged time segment of each sighting."""

    m: int
    session: Session
    cols: list[int]
    r: np.ndarray
    J: np.ndarray | None
    kept: np.ndarray
    weights: np.ndarray
    inst: np.ndarray
    groups: dict[Any, np.ndarray]
    passes: np.ndarray
    pass_names: dict[Any, list[str]]
    segments: np.ndarray
    sig: np.ndarray
    labels: list[str] = field(default_factory=list)
    J_s0: float = 1.0
    """``J`` is whitened: divided by ``sig * J_s0`` (the estimate's s0; 1 for an exact fit),
    in place, once (:func:`_fr` and :func:`pass_checks` read it without a copy)."""


def instruments_of(sessions: list[Session]) -> list[np.ndarray]:
    """The instrument name of every sighting of each session (None: no column anywhere;
    ``default`` for a session without the column beside one with it: as :mod:`joint`)."""

    labelled = [instrument_labels(s) for s in sessions]
    any_inst = any(lab is not None for lab in labelled)
    return [
        lab if lab is not None else np.full(s.n, "default" if any_inst else None, dtype=object)
        for s, lab in zip(sessions, labelled, strict=True)
    ]


def _merged_segments(t: np.ndarray, groups: dict[Any, np.ndarray], passes: np.ndarray):
    """Each sighting's time segment: the passes of the instruments merged where their time
    spans overlap (two instruments on one star at the same time are one segment)."""
    spans = []
    members = []  # per group: its rows, their passes, its passes (sorted)
    for g, idx in groups.items():
        pg = passes[idx]
        if pg.size == 0:
            continue
        order = np.argsort(pg, kind="stable")
        u, start = np.unique(pg[order], return_index=True)
        tt = t[idx[order]]
        lo, hi = np.minimum.reduceat(tt, start), np.maximum.reduceat(tt, start)
        spans += [(float(a), float(b), g, int(p)) for a, b, p in zip(lo, hi, u, strict=True)]
        members.append((g, idx, pg, u))
    spans.sort(key=lambda s: (s[0], s[1]))
    seg = np.zeros(t.size, dtype=int)
    s_id, end = -1, -math.inf
    seg_of = {}
    for t0, t1, g, p in spans:
        if t0 > end:
            s_id += 1
            end = t1
        else:
            end = max(end, t1)
        seg_of[(g, p)] = s_id
    for g, idx, pg, u in members:
        ids = np.array([seg_of[(g, int(p))] for p in u], dtype=int)
        seg[idx] = ids[np.searchsorted(u, pg)]
    return seg


def session_views(est: Any, sessions: list[Session], x: np.ndarray | None = None) -> list:
    """:class:`SessionView` of every session of a :class:`inscal_fg.joint.JointEstimate`."""
    plan = est.plan
    x = est.x if x is None else x
    insts = instruments_of(list(sessions))
    constant = not est.series
    held = {k: v * ARCSEC for k, v in (est.info.get("fixed_arcsec") or {}).items()} or None
    s0 = est.s0 if est.s0 > 0 else 1.0  # (an exact fit: as checks.fit_residuals)
    fj = getattr(est, "final_jacobian", None)  # the solve's own Jacobian (at x: taken, dropped)
    fj = fj if constant and fj is not None and fj.serves(x, held) else None
    out = []
    for m, s in enumerate(sessions):
        a, b = plan.offsets[m], plan.offsets[m + 1]
        used = [cp[a:b][cp[a:b] >= 0] for cp in plan.copy]  # the labels this session's rows use
        cols = sorted({int(q) for u in used for q in np.flatnonzero(np.bincount(u))})
        pos = {q: i for i, q in enumerate(cols)}
        inst = insts[m]
        groups: dict[Any, np.ndarray] = {}
        for name in dict.fromkeys(inst.tolist()):
            idx = np.flatnonzero(inst == name)
            groups[name] = idx[np.argsort(s.t_s[idx], kind="stable")]
        J = np.zeros((s.n, 2, len(cols))) if constant else None
        passes = np.zeros(s.n, dtype=int)
        names: dict[Any, list[str]] = {}
        for g, idx in groups.items():
            lab, nm = ck.pass_labels(s.subset(idx))
            passes[idx] = lab
            names[g] = nm
            if J is not None:
                _group_jacobian_into(J, s, idx, [int(cp[a + idx[0]]) for cp in plan.copy], x,
                                     plan.model, held, pos, fj, a)  # fmt: skip
        sig, _ = ck.sky_sigma_of(s)
        if J is not None:
            for c in range(0, s.n, ck.CHUNK_ROWS):  # whitened in place (temporaries: a chunk)
                J[c : c + ck.CHUNK_ROWS] /= (sig[c : c + ck.CHUNK_ROWS] * s0)[..., None]
        out.append(
            SessionView(
                m=m,
                session=s,
                cols=cols,
                r=np.asarray(est.residuals_rad[a:b]),
                J=J,
                kept=np.asarray(est.kept[a:b], dtype=bool),
                weights=np.asarray(est.weights[a:b], dtype=float),
                inst=inst,
                groups=groups,
                passes=passes,
                pass_names=names,
                segments=_merged_segments(np.asarray(s.t_s), groups, passes),
                sig=sig,
                labels=[plan.names[q] for q in cols],
                J_s0=s0,
            )
        )
    if fj is not None:
        fj.J = None  # taken (as a single run's checks.fit_residuals drops its FinalModel's)
    return out


def _group_jacobian_into(
    J: np.ndarray,
    s: Session,
    idx: np.ndarray,
    q0: list[int],
    x: np.ndarray,
    model: Any,
    held: dict[str, float] | None,
    pos: dict[int, int],
    fj: Any = None,
    offset: int = 0,
) -> None:
    """The Jacobian of one group's sightings ``idx`` (session positions; the group sees label
    ``q0[j]`` for term j, -1: none) put into the columns ``pos[q]`` of the session's ``J``
    (rows of other groups untouched). Evaluated in :data:`inscal_fg.checks.CHUNK_ROWS`-row
    chunks (:func:`inscal_fg.checks.model_chunks`: each row's numbers those of one call over
    all rows) and written straight into ``J``: no whole-group Jacobian or copy of the
    group's sightings (at 10^6 sightings the whole-group call and its temporaries cost twice
    the time and some 500 MB). ``fj``: the solve's own Jacobian at ``x``
    (:class:`inscal_fg.factors.FinalJacobian`, sightings ``offset + idx`` of the sessions'
    order), read instead of evaluating the model again (as a single run's checks read its
    :class:`inscal_fg.factors.FinalModel`)."""
    xb = np.array([x[q] if q >= 0 else 0.0 for q in q0])
    used = [j for j, q in enumerate(q0) if q >= 0]
    dest = np.array([pos[q0[j]] for j in used], dtype=int)
    block = np.zeros((min(idx.size, ck.CHUNK_ROWS), 2, J.shape[2]))  # one chunk's rows of J
    if fj is not None:
        chunks = (
            (slice(c, c + ck.CHUNK_ROWS), None, fj.rows(offset + idx[c : c + ck.CHUNK_ROWS]))
            for c in range(0, idx.size, ck.CHUNK_ROWS)
        )
    else:
        chunks = ck.model_chunks(s, idx, model, xb, held)
    for sl, _r, Jc in chunks:
        c = Jc.shape[0]
        block[:c][:, :, dest] = Jc[:, :, used]  # (the other columns stay 0)
        J[idx[sl]] = block[:c]


def _is_all(sel: np.ndarray, n: int) -> bool:
    """Whether the positions ``sel`` are 0..n-1 in order."""
    sel = np.asarray(sel)
    return sel.size == n and (n == 0 or (sel[0] == 0 and bool(np.all(np.diff(sel) == 1))))


def _whitened_rows(view: SessionView, sel: np.ndarray, s0: float) -> np.ndarray:
    """The Jacobian rows ``sel`` of a view whitened at ``s0`` (``J / (sig * s0)``): the view's
    own array when ``sel`` is every row in order and ``s0`` the one it is whitened at (read
    only: the checks do not write it), else a copy (rescaled when ``s0`` is another fit's:
    the other INS model's view, :func:`_drift_delta`)."""
    assert view.J is not None
    if s0 == view.J_s0 and _is_all(sel, view.J.shape[0]):
        return view.J
    A = view.J[sel]
    if s0 != view.J_s0:  # (numpy's division: s0 = 0 gives inf and nan, as J / (sig * 0) did)
        A *= np.float64(view.J_s0) / np.float64(s0)
    return A


def _fr(view: SessionView, sel: np.ndarray, s0: float, labels, names, jacobian: bool = True):
    """checks.FitResiduals of sightings ``sel`` of a session: z at the joint s0, the whitened
    Jacobian over the session's labels (not with ``jacobian=False``: the lag-1 and outlier
    tests read z only; none for a fit with random walks)."""
    model = LabelModel("joint", tuple(view.labels))
    s0 = s0 if s0 > 0 else 1.0  # an exact fit (s0 = 0): as checks.fit_residuals
    z = view.r[sel] / (view.sig[sel] * s0)
    A = None
    if view.J is not None and jacobian:
        A = _whitened_rows(view, sel, s0)
    return ck.FitResiduals(
        est=SimpleNamespace(model=model),
        idx=sel,
        z=z,
        A=A,
        sky_sigma=view.sig[sel],
        s0=float(s0),
        labels=np.asarray(labels)[sel],
        pass_names=list(names or []),
        t_s=np.asarray(view.session.t_s)[sel],
        row=np.asarray(view.session.row)[sel],
    )


def _where(m: int, inst: Any, n_sessions: int) -> str:
    """Group (session index ``m``, instrument) in words (:func:`inscal_fg.checks.place_text`)."""
    return ck.place_text(m + 1, inst, n_sessions)


# --------------------------------------------------------------------------------------------
# The checks
# --------------------------------------------------------------------------------------------
def noise_checks(est: Any, sessions: list[Session], views: list[SessionView]):
    """The joint noise level and each session's instruments' s0 relative to it."""
    nl = est.info.get("noise_level") or {}
    info = {
        "dof": float(est.info.get("dof") or 1),  # fractional with priors and walks
        "noise_level": nl,
        "sigma_sky_arcsec": nl.get("sigma_sky_arcsec"),
    }
    top = ck.check_noise(sessions[0], SimpleNamespace(s0=est.s0, info=info, rejected_rows=[]))
    given = sessions[0].sigma_az is not None and sessions[0].sigma_el is not None
    n_kept = max(int(est.info.get("n_used") or 1), 1)
    dof_all = float(est.info.get("dof") or 2 * n_kept)
    cells = [(v, g, idx[v.kept[idx]]) for v in views for g, idx in v.groups.items()]
    G = max(len(cells), 1)
    alpha = ck.ALPHA / G  # one-sided upper bound per group (the single check's upper 0.5 %)
    groups = []
    for v, g, sel in cells:
        n = int(sel.size)
        if n == 0:
            groups.append((ck.Check("noise_level", "not_applicable", message="no kept sightings"),
                           v.m, g))  # fmt: skip
            continue
        zz = float(np.sum((v.r[sel] / v.sig[sel]) ** 2))
        dof = max(dof_all * n / n_kept, 1.0)
        s0_g = math.sqrt(zz / dof)  # relative to the given sigmas (or the nominal 1 arcsec)
        rel = s0_g / est.s0 if est.s0 else math.nan
        hi = math.sqrt(ck.chi2_isf(alpha, dof) / dof)
        lo = math.sqrt(ck.chi2_ppf(alpha, dof) / dof)
        factor = s0_g if given else rel
        stat = {"s0": s0_g, "relative_to_joint": rel, "dof": dof, "n_used": n}
        thr = {"interval": [lo, hi], "alpha": alpha, "material_factor": ck.NOISE_MATERIAL}
        where = "its sigma columns" if given else "the common noise level of the joint fit"
        if factor > hi and factor > ck.NOISE_MATERIAL:
            groups.append((ck.Check(
                "noise_level", "failed", stat, thr,
                f"s0 {factor:.2f} relative to {where}, above its range ({lo:.3f}-{hi:.3f})",
                (f"multiply this instrument's sigma columns by {factor:.2f} in this session"
                 if given else "give sigma columns per instrument (sigma_az_arcsec, "
                 "sigma_el_arcsec), or solve this instrument or night on its own: the joint fit "
                 "weights its sightings as if they were as good as the others'"),
            ), v.m, g))  # fmt: skip
        else:
            groups.append((ck.Check(
                "noise_level", "passed", stat, thr,
                f"s0 {factor:.3f} relative to {where} (range {lo:.3f}-{hi:.3f})",
            ), v.m, g))  # fmt: skip
    return top, groups


def whiteness_checks(est: Any, views: list[SessionView]) -> list[tuple[ck.Check, int, None]]:
    """Per session: lag-1 within each instrument's passes, the random-walk test across the
    session's merged segments on its labels."""
    plan = est.plan
    out = []
    for v in views:
        kept = np.flatnonzero(v.kept)
        order = kept[np.argsort(v.session.t_s[kept], kind="stable")]
        fr = _fr(v, order, est.s0, v.segments, None)
        gid = {g: n for n, g in enumerate(v.groups)}
        gi = np.zeros(v.session.n, dtype=int)  # each sighting's group (the groups: every row)
        for g, idx in v.groups.items():
            gi[idx] = gid[g]
        code = gi * (int(v.passes.max(initial=0)) + 1) + v.passes  # a pass of one instrument
        lag_order = kept[np.lexsort((v.session.t_s[kept], gi[kept]))]
        lag = _fr(v, lag_order, est.s0, code, None, jacobian=False)
        rw = {lab: 1.0 for lab in v.labels if lab in est.series}
        c = ck.check_whiteness(fr, LabelModel(plan.model.ins_model, tuple(v.labels)), rw, lag)
        _shared_walk_advice(c, plan)
        c.details["cross_instrument"] = cross_instrument_correlation(v, est.s0, code)
        out.append((c, v.m, None))
    return out


def cross_instrument_correlation(v: SessionView, s0: float, code: np.ndarray):
    """The correlation of two instruments' residuals at the same instant (sightings of the same
    time, each instrument's pass means removed, both components pooled) and its z-score
    r sqrt(pairs), over every pair of instruments; None with one instrument or no common time.
    Reported, not tested: a correlation rho is the common part of the noise (star place,
    refraction, the attitude of that instant), and the joint sigmas of the terms the
    instruments share are then optimistic by about sqrt(1 + rho)."""
    if len(v.groups) < 2:
        return None
    kept = v.kept
    z = v.r / (v.sig * (s0 if s0 > 0 else 1.0))
    w = np.zeros_like(z)
    lab = np.unique(code[kept], return_inverse=True)[1]
    cnt = np.bincount(lab)
    mean = np.stack([np.bincount(lab, z[kept][:, c]) / cnt for c in range(2)], -1)
    w[kept] = z[kept] - mean[lab]
    num = den_a = den_b = 0.0
    pairs = 0
    names = list(v.groups)
    t = np.asarray(v.session.t_s)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            ia = v.groups[a][kept[v.groups[a]]]
            ib = v.groups[b][kept[v.groups[b]]]
            common, pa, pb = np.intersect1d(t[ia], t[ib], return_indices=True)
            if not common.size:
                continue
            wa, wb = w[ia[pa]], w[ib[pb]]
            num += float(np.sum(wa * wb))
            den_a += float(np.sum(wa**2))
            den_b += float(np.sum(wb**2))
            pairs += 2 * int(common.size)
    if pairs == 0 or den_a <= 0 or den_b <= 0:
        return None
    r = num / math.sqrt(den_a * den_b)
    return {"pairs": pairs, "correlation": r, "z": r * math.sqrt(pairs), "tested": False}


def _shared_walk_advice(c: ck.Check, plan: Any) -> None:
    """A label shared by the sessions cannot be a walk (a walk runs within a session): say how
    to make it one."""

    drifting = c.details.get("drifting", [])
    shared = [d for d in drifting if plan.n_sessions > 1 and split_label(d)[2] is None]
    if shared and c.advice:
        c.advice += (
            "; " + ", ".join(shared) + " is shared by the sessions: make it per session first "
            f"(--per-session {','.join(sorted({split_label(d)[0] for d in shared}))})"
        )


def other_model_fit(est: Any, sessions: list[Session], options: dict[str, Any]):
    """The other INS model (euler <-> level) solved jointly on the kept sightings (no robust
    kernel): ``(joint estimate, other Model, kept sessions)`` or None."""

    other = ck.other_ins_model(est.plan.model)
    if other is None:
        return None
    kept_sessions = []
    for m, s in enumerate(sessions):
        a, b = est.plan.offsets[m], est.plan.offsets[m + 1]
        kept_sessions.append(s.subset(np.flatnonzero(est.kept[a:b])))
    priors = {
        n: p
        for n, p in (options.get("priors") or {}).items()
        if joint.split_label(n)[0] in other.params
    }
    try:
        e2 = joint.solve_joint(
            kept_sessions,
            other,
            priors=priors,
            per_session=[ck._INS_EQUIVALENT.get(p, p) for p in options.get("per_session", [])],
            shared=[ck._INS_EQUIVALENT.get(p, p) for p in options.get("shared", [])],
            qualified_params=options.get("qualified_params", []),
            robust="none",
            trust_sigmas=True,
            fixed=options.get("fixed") or None,
            x0=_other_start(est),
            warm_start=False,
        )
    except (EstimationError, InputError, RuntimeError):
        return None
    return e2, other, kept_sessions


def _other_start(est: Any) -> dict[str, float]:
    """The other INS model's start at this fit's values (arcsec by label; as
    :func:`inscal_fg.checks.fit_other_model` starts its fit): each label's value, an INS
    label's under its other-model name (``droll@T1`` -> ``roll@T1``)."""
    out = {}
    for label, x in zip(est.names, est.x, strict=True):
        name, inst, sess = joint.split_label(label)
        out[make_label(ck._INS_EQUIVALENT.get(name, name), inst, sess)] = x / ARCSEC
    return out


@dataclass
class OtherFit:
    """The other INS model's joint least-squares answer by :func:`other_model_gauss_newton`:
    what :func:`ins_model_deltas` and :func:`joint_model_dependence` read of the full solve's
    :class:`inscal_fg.joint.JointEstimate` (``names``, ``x`` rad, ``cov`` rad^2 as that
    solve's (gauge held, scaled by its own noise level where the noise is estimated),
    ``identifiability``), and ``zz``: each session's sum of squared residuals whitened by the
    sky sigmas (s0 = 1) at the answer."""

    model: Model
    names: list[str]
    x: np.ndarray
    cov: np.ndarray
    identifiability: dict[str, Any]
    zz: list[float]
    steps: int
    variance_factor: float = 1.0  # what ``cov`` was multiplied by (its own s0^2, or 1)

    def sigma_arcsec(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None)) / ARCSEC


def _other_groups(est: Any, sessions: list[Session]):
    """The kept sightings of each (session, group) of a joint answer: ``(m, idx, q0)`` with
    ``idx`` the session positions (session order) and ``q0[j]`` the label term j of the group
    sees (-1: none; one group sees one set of labels, :class:`inscal_fg.labels.Plan`)."""
    plan = est.plan
    out = []
    for m, _s in enumerate(sessions):
        a, b = plan.offsets[m], plan.offsets[m + 1]
        kept = np.flatnonzero(est.kept[a:b])
        if plan.group is None:
            parts = [kept] if kept.size else []
        else:
            g = plan.group[a:b][kept]
            parts = [kept[g == u] for u in dict.fromkeys(g.tolist())]
        for idx in parts:
            out.append((m, idx, [int(cp[a + idx[0]]) for cp in plan.copy]))
    return out


def _other_gauge_pins(est, sessions, other, names, parts, x0, fixed) -> tuple[list[int], int]:
    """The labels the full solve of the other model (:func:`other_model_fit`) would hold with
    gauge priors, and its number of exactly unobservable directions: its null test on the same
    strided sample of about :data:`inscal_fg.factors.NULL_TEST_ROWS` of the kept sightings in
    its order (the groups' sightings together), at the same start, with the solver's own
    choice (:func:`inscal_fg.factors.gauge_pins`; as :func:`inscal_fg.checks._gauge_pins` for
    one session)."""
    plan = est.plan
    kept = np.flatnonzero(est.kept)
    if plan.group is not None:
        gk = plan.group[kept]
        if np.any(gk[1:] < gk[:-1]):
            kept = kept[np.argsort(gk, kind="stable")]
    sample = kept[:: max(1, kept.size // factors.NULL_TEST_ROWS)]
    subs = []
    for m, s in enumerate(sessions):
        a, b = plan.offsets[m], plan.offsets[m + 1]
        subs.append(s.subset(sample[(sample >= a) & (sample < b)] - a))
    data = combined_data(subs, NOMINAL_SIGMA_ARCSEC * ARCSEC, model=other, fixed=fixed)
    group = None if plan.group is None else plan.group[sample]
    sub_plan = Plan(other, names, parts, [np.asarray(cp)[sample] for cp in plan.copy],
                    plan.instruments, plan.n_sessions, group=group)  # fmt: skip
    fixed_rad = {k: v * ARCSEC for k, v in (fixed or {}).items()} or None
    F0, G0 = factors.information_and_geometry(
        data, other, x0, fixed_rad, layout=sub_plan.layout(), bounds=factors._group_bounds(group)
    )
    ident0 = analyze(F0, names, geometry=G0)
    n_null = sum(1 for wd in ident0["weak_directions"] if wd["null"])
    return factors.gauge_pins(ident0, names), n_null


def _other_pass(sessions, groups, other, x, held, sig, stride: int = 1):
    """One pass of the other model over the groups' sightings (every ``stride``-th) at the
    labels' values ``x``: each session's information ``H`` (K, K), gradient ``g`` (K,) and
    sum of squares ``zz`` of the residuals whitened by the sky sigmas (chunked,
    :func:`inscal_fg.checks.model_chunks`)."""
    K = x.size
    H = [np.zeros((K, K)) for _ in sessions]
    g = [np.zeros(K) for _ in sessions]
    zz = [0.0 for _ in sessions]
    for m, idx, q0 in groups:
        used = [j for j, q in enumerate(q0) if q >= 0]
        qs = [q0[j] for j in used]
        xb = np.array([x[q] if q >= 0 else 0.0 for q in q0])
        Hg = np.zeros((len(used), len(used)))
        gg = np.zeros(len(used))
        rows = idx[::stride]
        for sl, r, J in ck.model_chunks(sessions[m], rows, other, xb, held):
            w = sig[m][rows[sl]]
            z = r / w
            A = (J[:, :, used] / w[..., None]).reshape(-1, len(used))
            Hg += A.T @ A
            gg += A.T @ z.reshape(-1)
            zz[m] += float(np.sum(z**2))
        H[m][np.ix_(qs, qs)] += Hg
        g[m][qs] += gg
    return H, g, zz


def other_model_gauss_newton(
    est: Any, sessions: list[Session], options: dict[str, Any]
) -> OtherFit | None:
    """The other INS model fitted jointly to the kept sightings by the single run's shortcut
    (:func:`inscal_fg.checks.other_fit_gauss_newton`, over the labels): Gauss-Newton from this
    fit's values (:func:`_other_start`), the labels the full solve would hold as its gauge
    held (:func:`_other_gauge_pins`), a first step on a strided sample on large runs
    (:data:`inscal_fg.checks.OTHER_FIT_SAMPLE`), then full passes until a step is below
    :data:`inscal_fg.checks.OTHER_FIT_LAST_STEP_RAD` (1e-3 arcsec), the sums at the answer
    updated linearly by that last step. The same least-squares answer as
    :func:`other_model_fit`'s factor graph (both iterate to a step below 1e-3 arcsec, with the
    same gauge), without building a second graph or copying the kept sightings. None where
    the shortcut does not apply (a prior on the other model's terms, a label no kept sighting
    sees: the kept sessions' plan differs) or does not converge (a step raising the cost, too
    many steps): the caller then runs :func:`other_model_fit`."""
    other = ck.other_ins_model(est.plan.model)
    if other is None or est.kept is None or est.residuals_rad is None:
        return None
    if any(joint.split_label(n)[0] in other.params for n in options.get("priors") or {}):
        return None
    plan = est.plan
    parts = [(ck._INS_EQUIVALENT.get(b, b), i, s) for b, i, s in plan.parts]
    names = [make_label(*p) for p in parts]
    groups = _other_groups(est, sessions)
    seen = {q for _, _, q0 in groups for q in q0 if q >= 0}
    if len(seen) != plan.k or len(set(names)) != plan.k:
        return None
    start = _other_start(est)
    x = np.array([start[nm] * ARCSEC for nm in names])
    fixed = options.get("fixed") or None
    held = {k: v * ARCSEC for k, v in (fixed or {}).items()} or None
    pins, n_null = _other_gauge_pins(est, sessions, other, names, parts, x.copy(), fixed)
    free = np.array([q for q in range(plan.k) if q not in pins], dtype=int)
    sig = [ck.sky_sigma_of(s)[0] for s in sessions]
    n_kept = int(sum(idx.size for _, idx, _ in groups))
    stride = n_kept // ck.OTHER_FIT_SAMPLE

    def sample_pass(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        H, g, _ = _other_pass(sessions, groups, other, x, held, sig, stride)
        return sum(H), sum(g)

    def full_pass(x: np.ndarray):
        H, g, zz = _other_pass(sessions, groups, other, x, held, sig)
        return sum(H), sum(g), sum(zz), (H, g, zz)

    # the single run's loop (a first step on a strided sample on large runs)
    out = ck.gauss_newton_steps(x, free, full_pass, sample_pass if stride >= 4 else None)
    if out is None:
        return None
    x, dx, Ht, _, _, (H, g, zz), steps = out
    # a sum of squares: the linear update of an exact fit can round below 0
    zz = [max(z + 2.0 * float(gm @ dx) + float(dx @ Hm @ dx), 0.0)
          for z, gm, Hm in zip(zz, g, H, strict=True)]  # fmt: skip
    return _other_fit(other, names, x + dx, Ht, free, zz, n_kept, n_null, sessions, steps)


def _other_fit(other, names, x, H, free, zz, n_kept, n_null, sessions, steps) -> OtherFit:
    """The :class:`OtherFit` at the answer: the covariance as the full solve's (the gauge
    held: the free labels' block of the inverse information; times the fit's own variance
    factor where the noise is estimated, no sigma columns, as the solver scales it with
    ``trust_sigmas``), the identifiability of its information."""
    K = x.size
    cov = np.zeros((K, K))
    try:
        cov[np.ix_(free, free)] = np.linalg.inv(H[np.ix_(free, free)])
    except np.linalg.LinAlgError:
        cov[:] = np.nan
    given = all(s.sigma_az is not None and s.sigma_el is not None for s in sessions)
    factor = 1.0
    if not given:
        dof = max(2 * n_kept - (K - n_null), 1)
        factor = sum(zz) / dof
        cov *= factor
    try:
        ident = analyze(H, names)
    except Exception:  # an information the analysis cannot read: no verdict from it
        ident = {}
    return OtherFit(other, names, x, cov, ident, zz, steps, factor)


def ins_model_deltas(est: Any, sessions: list[Session], options: dict[str, Any]):
    """Each session's chi-square (s0^2 units of this fit) of this INS model and of the other
    fitted jointly: ``{"other_model", "sessions": [{session, chi2, chi2_other, delta_chi2}],
    "delta_chi2"}`` or None (no INS parameters, or the other fit failed). The other fit is
    :func:`other_model_gauss_newton`'s (``other``: ``(OtherFit, Model, None)``) where it
    applies, else :func:`other_model_fit`'s (``(JointEstimate, Model, kept sessions)``)."""
    gn = other_model_gauss_newton(est, sessions, options)
    if gn is not None:
        e2, other, kept_sessions = gn, gn.model, None
    else:
        res = other_model_fit(est, sessions, options)
        if res is None:
            return None
        e2, other, kept_sessions = res
    s0 = est.s0 or 1.0
    per = []
    for m, s in enumerate(sessions):
        a, b = est.plan.offsets[m], est.plan.offsets[m + 1]
        sel = np.flatnonzero(est.kept[a:b])
        sig, _ = ck.sky_sigma_of(s)
        c_this = float(np.sum((est.residuals_rad[a:b][sel] / (sig[sel] * s0)) ** 2))
        if gn is not None:
            c_other = gn.zz[m] / s0**2
        else:
            a2, b2 = e2.plan.offsets[m], e2.plan.offsets[m + 1]
            c_other = float(np.sum((e2.residuals_rad[a2:b2] / (sig[sel] * s0)) ** 2))
        per.append(
            {
                "session": m + 1,
                "chi2": c_this,
                "chi2_other": c_other,
                "delta_chi2": c_this - c_other,
                "n": int(sel.size),
            }
        )
    return {
        "other_model": other.ins_model,
        "other": (e2, other, kept_sessions),
        "sessions": per,
        "delta_chi2": float(sum(p["delta_chi2"] for p in per)),
    }


def _drift_delta(est: Any, e2: Any, sessions, kept_sessions, m: int) -> dict[str, Any] | None:
    """Session m's 2 x restricted log-likelihood difference (other minus this) with each
    model's own drift (as :func:`inscal_fg.checks.drift_likelihoods`)."""
    out = {}
    for key, e, ss in (("this", est, sessions), ("other", e2, kept_sessions)):
        v = session_views(e, ss)[m]
        kept = np.flatnonzero(v.kept)
        order = kept[np.argsort(v.session.t_s[kept], kind="stable")]
        st = ck.segment_stats(_fr(v, order, est.s0, v.segments, None))
        if st is None:
            return None
        res = ck.drift_search(st, list(range(len(v.labels))))
        l0, _ = ck.reml_constant(st)
        out[key] = l0 + 0.5 * res["lr"] - len(res["drifting"])
        out["walks_" + key] = [v.labels[j] for j in res["drifting"]]
    return {
        "delta_2loglik": 2.0 * (out["other"] - out["this"]),
        "walks": out["walks_this"],
        "walks_other": out["walks_other"],
    }


def joint_model_dependence(est: Any, e2: Any) -> list[dict[str, Any]]:
    """:func:`inscal_fg.checks.model_dependence` on a joint answer ``est`` and the other INS
    model's joint fit ``e2`` (labels; each entry also names its ``session``, None when
    shared). ``e2``'s sigmas are put at ``est``'s s0, as the single run's check puts them
    (:func:`inscal_fg.checks.model_dependence`: the other fit's information over ``est``'s
    s0^2): its own noise scaling, where its solve applied one (no sigma columns: the noise
    is estimated), is taken out first (:func:`_unit_sigma`)."""

    id1, id2 = est.identifiability or {}, e2.identifiability or {}
    sig1, sig2 = est.sigma_arcsec(), _unit_sigma(e2) * (est.s0 or 1.0)
    ill = set()
    for wd in id1.get("weak_directions", []):
        if not wd.get("null"):
            ill |= {n for n, a in wd.get("loadings", {}).items() if abs(a) >= 0.1}
    out = []
    for q, label in enumerate(est.names):
        base, _, sess = split_label(label)
        if base in ck.INS_ALL or label not in e2.names:
            continue
        if id1.get("status", {}).get(label) == "undetermined" or not np.isfinite(sig1[q]):
            continue
        q2 = e2.names.index(label)
        v1, v2 = float(est.x[q]) / ARCSEC, float(e2.x[q2]) / ARCSEC
        rec = {"name": label, "session": sess, "value": v1, "sigma": float(sig1[q])}
        if id2.get("status", {}).get(label) == "undetermined" or not np.isfinite(sig2[q2]):
            if label in ill:
                out.append({**rec, "value_other": None, "sigma_other": None, "z": None})
            continue
        z = abs(v1 - v2) / max(math.hypot(float(sig1[q]), float(sig2[q2])), 1e-12)
        if z > ck.INS_MODEL_SPLIT_Z:
            out.append({**rec, "value_other": v2, "sigma_other": float(sig2[q2]), "z": z})
    out.sort(key=lambda d: -(math.inf if d["z"] is None else d["z"]))
    return out


def _unit_sigma(e2: Any) -> np.ndarray:
    """The other fit's sigmas (arcsec) at a variance factor of 1: without the scaling by its own
    noise level that its solve applied where the noise was estimated (an :class:`OtherFit`'s
    ``variance_factor``; a joint solve's ``s0`` where its ``noise_level`` says ``applied``)."""
    sig = e2.sigma_arcsec()
    if isinstance(e2, OtherFit):
        return sig / math.sqrt(e2.variance_factor) if e2.variance_factor > 0 else sig
    applied = bool(((e2.info or {}).get("noise_level") or {}).get("applied"))
    return sig / e2.s0 if applied and e2.s0 else sig


def ins_model_checks(est, sessions, options, drifting: dict[int, bool]):
    """Per session: does the other INS model fit its sightings significantly better (with each
    model's drift when the session's whiteness check found drift)? Returns (groups, deltas)."""
    this = est.plan.model.ins_model
    if est.series:
        c = ck.Check("ins_model", "not_applicable", message="not tested on a fit with random walks")
        return [(c, m, None) for m in range(len(sessions))], None
    res = ins_model_deltas(est, sessions, options)
    if res is None:
        c = ck.Check(
            "ins_model",
            "not_applicable",
            message="no INS parameters estimated (or the other model could not be fitted)",
        )
        return [(c, m, None) for m in range(len(sessions))], None
    other = res["other_model"]
    e2, _, kept_sessions = res["other"]
    groups = []
    memo: list[list[dict[str, Any]]] = []
    full: list[Any] = []

    def drift_fit():  # the other fit as a JointEstimate with its kept sessions (drift only)
        if kept_sessions is not None:
            return e2, kept_sessions
        if not full:
            got = other_model_fit(est, sessions, options)
            full.append((got[0], got[2]) if got is not None else None)
        return full[0]

    def dependent() -> list[dict[str, Any]]:  # once, and only when the models tie
        if not memo:
            tie = -ck.INS_MODEL_TIE <= res["delta_chi2"] <= ck.INS_MODEL_DELTA
            memo.append(joint_model_dependence(est, e2) if tie else [])
        return memo[0]

    for p in res["sessions"]:
        m = p["session"] - 1
        delta = p["delta_chi2"]
        stat = {
            "model": this,
            "other_model": other,
            "chi2": p["chi2"],
            "chi2_other": p["chi2_other"],
            "delta_chi2": delta,
            "joint_delta_chi2": res["delta_chi2"],
        }
        with_drift = ""
        if drifting.get(m) and (fit := drift_fit()) is not None:
            dd = _drift_delta(est, fit[0], sessions, fit[1], m)
            if dd is not None:
                stat["with_drift"] = dd
                delta = dd["delta_2loglik"]
                with_drift = " with each model's drift fitted (2 x log-likelihood ratio)"
        thr = {"delta_chi2_max": ck.INS_MODEL_DELTA}
        if delta > ck.INS_MODEL_DELTA:
            c = ck.Check(
                "ins_model",
                "failed",
                stat,
                thr,
                f"the {other} INS model fits this session significantly better than {this}: "
                f"chi-square lower by {p['delta_chi2']:.1f} (s0^2 units) with as many "
                f"parameters"
                + (f"; {delta:.1f}{with_drift}" if with_drift else "")
                + f" (all sessions: {res['delta_chi2']:.1f})",
                f"rerun with --ins-model {other} (or --ins-model auto; one INS: the model is "
                "chosen for all sessions)",
            )
        elif mine := [d for d in dependent() if d["session"] in (None, m + 1)]:
            stat["model_dependent"] = mine
            thr.update(split_z_max=ck.INS_MODEL_SPLIT_Z, tie_delta_chi2=ck.INS_MODEL_TIE)
            msg, adv = ck.dependence_text(mine, this, other)
            c = ck.Check(
                "ins_model",
                "failed",
                stat,
                thr,
                msg + f" (chi-square difference {p['delta_chi2']:.1f}; all sessions: "
                f"{res['delta_chi2']:.1f})",
                adv,
            )
        else:
            c = ck.Check(
                "ins_model",
                "passed",
                stat,
                thr,
                f"{this} fits as well as or better than {other} (chi-square difference "
                f"{p['delta_chi2']:.1f}"
                + (f"; {delta:.1f}{with_drift}" if with_drift else "")
                + ")",
            )
        groups.append((c, m, None))
    return groups, res


def outlier_checks(est, views, robust: str):
    """Outliers per session and instrument, at the Bonferroni bound over all kept sightings."""
    n_all = int(sum(int(v.kept.sum()) for v in views))
    out = []
    for v in views:
        for g, idx in v.groups.items():
            sel = idx[v.kept[idx]]
            if sel.size == 0:
                out.append((ck.Check("outliers", "not_applicable", message="no kept sightings"),
                            v.m, g))  # fmt: skip
                continue
            fr = _fr(v, sel, est.s0, v.passes, v.pass_names[g], jacobian=False)
            out.append((ck.check_outliers(fr, robust, family_n=n_all), v.m, g))
    return out


def pass_checks(est, views, drifting: dict[int, bool]):
    """Passes per session and instrument (a pass: one instrument's track of one star), tested
    all at once against the joint fit (:func:`inscal_fg.checks.pass_offset_tests` on every
    kept sighting with the joint design, so a shared term fitted by the other nights cannot
    absorb one pass's offset), Bonferroni over all passes; each group's record lists its own."""
    K = est.plan.k
    z_all, a_all, lab_all = [], [], []
    meta: list[tuple[int, Any, str]] = []
    cells = []
    n_all = sum(int(v.kept[idx].sum()) for v in views for idx in v.groups.values())
    with_a = any(v.J is not None for v in views) and not est.series
    A_all = np.zeros((n_all, 2, K)) if with_a else None  # filled in place (no concatenation)
    at = 0
    for v in views:
        for g, idx in v.groups.items():
            sel = idx[v.kept[idx]]
            cells.append((v, g, sel))
            if sel.size == 0:
                continue
            w = v.sig[sel] * est.s0
            z_all.append(v.r[sel] / w)
            if v.J is not None and A_all is not None:
                for c in range(0, sel.size, ck.CHUNK_ROWS):  # (no group-sized temporaries)
                    rows = slice(at + c, at + min(c + ck.CHUNK_ROWS, sel.size))
                    A_all[rows][:, :, v.cols] = _whitened_rows(
                        v, sel[c : c + ck.CHUNK_ROWS], est.s0
                    )
                a_all.append(sel.size)
            at += sel.size
            local = v.passes[sel]
            names = v.pass_names[g]
            passes_here, local_of = np.unique(local, return_inverse=True)
            lab_all.append(len(meta) + local_of.reshape(-1))  # each pass's place in meta
            for p in passes_here:
                meta.append((v.m, g, names[p] if p < len(names) else str(p)))
    if len(meta) < 3:
        c = ck.Check("passes", "not_applicable", message="fewer than three passes")
        return [(c, v.m, g) for v, g, _ in cells]
    fr = ck.FitResiduals(
        est=None,
        idx=np.arange(sum(z.shape[0] for z in z_all)),
        z=np.concatenate(z_all),
        A=A_all if a_all else None,
        sky_sigma=np.zeros((0, 2)),
        s0=float(est.s0),
        labels=np.concatenate(lab_all),
        pass_names=[m[2] for m in meta],
        t_s=np.zeros(0),
        row=np.zeros(0, dtype=int),
    )
    crit = ck.chi2_isf(ck.ALPHA / len(meta), 2)
    T, flagged = ck.pass_offset_tests(fr, crit)
    thr = {"statistic_max": crit, "family_alpha": ck.ALPHA, "passes_in_family": len(meta)}
    out = []
    for v, g, _sel in cells:
        mine = [q for q, (m, gg, _) in enumerate(meta) if m == v.m and gg == g]
        if not mine:
            out.append((ck.Check("passes", "not_applicable", message="no kept sightings"),
                        v.m, g))  # fmt: skip
            continue
        names = [meta[q][2] for q in flagged if q in mine]
        stat = {
            "max_statistic": float(max(T[q] for q in mine)),
            "passes": len(mine),
            "count": len(names),
        }
        others = [m + 1 for m, d in sorted(drifting.items()) if d and m != v.m]
        if drifting.get(v.m):
            adv = "the drift found by the whiteness check explains pass offsets: fit it first"
        elif others:  # a drift fitted as a constant biases the shared terms everywhere
            adv = (
                f"the whiteness check finds drift in session(s) {others}: fitted as "
                "constants, it biases the terms the sessions share, which shows as pass "
                "offsets in this session too; fit the drift first (--random-walk auto)"
            )
        else:
            adv = (
                "check those passes (a misidentified star, a wrong catalogue entry, a time "
                "offset of this instrument) and drop them if they are wrong"
            )
        c = ck.passes_verdict(names, stat, thr, adv)
        out.append((c, v.m, g))
    return out


def noise_advice(references: list | None, top: ck.Check, groups: list) -> None:
    """As a single run (the advice rule of :data:`inscal_fg.check_registry.ADVICE_RULES`): a
    group whose filters' NIS is out of band (not diverged) while the noise-level check finds
    its sigma columns too small (its own group's record, else the joint one ``top``) is told to
    fix them first."""
    pair = ("filter_health", "noise_level")
    rules = [r for r in registry.ADVICE_RULES if (r.target, r.source) == pair]
    registry.apply_advice(
        {"noise_level": (top, groups), "filter_health": (None, references)}, rules
    )


# --------------------------------------------------------------------------------------------
# A joint run of the registry's checks (inscal_fg/diagnostics/check_registry.py)
# --------------------------------------------------------------------------------------------
class JointRun:
    """A joint run for :func:`inscal_fg.check_registry.run_entries`: the joint estimate, its
    sessions, the solve's options, the robust kernel, each (session, instrument) group's
    filter-health check of the references (None: they did not run) and the sessions' views.
    A check's entry without a grouped form is run on each group (:meth:`each_group`); the
    built-in checks' grouped forms are the methods named after them (each calls the grouped
    function of this module)."""

    def __init__(self, est, sessions, options, robust, references=None):
        self.est = est
        self.sessions = list(sessions)
        self.options = options
        self.robust = robust
        self.references = references
        self.views = session_views(est, self.sessions)

    def groups_of(self, entry: registry.CheckEntry, results: dict) -> registry.Grouped:
        if entry.grouped is not None:
            return entry.grouped(self, results)
        return None, self.each_group(entry, results)

    def each_group(self, entry: registry.CheckEntry, results: dict) -> list:
        """``entry.run`` on each (session, instrument) group: its kept sightings in time
        order, z at the joint s0, the group's passes (the default of a joint run)."""
        out = []
        for v in self.views:
            for g, idx in v.groups.items():
                sel = idx[v.kept[idx]]
                if sel.size == 0:
                    c = ck.Check(entry.name, "not_applicable", message="no kept sightings")
                    out.append((c, v.m, g))
                    continue
                fit = registry.Fit(
                    self.est,
                    _fr(v, sel, self.est.s0, v.passes, v.pass_names[g]),
                    self.robust,
                    self,
                    where=(v.m, g),
                    results=registry.results_at(results, v.m, g),
                    make_session=lambda v=v, idx=idx: v.session.subset(idx),
                )
                out.append((entry.run(fit), v.m, g))
        return out

    def drifting(self, results: dict) -> dict[int, bool]:
        """Each session's whiteness verdict: did it find drift?"""
        return {m: bool(c.details.get("drifting")) for c, m, _ in results["whiteness"][1] or []}

    def noise_level(self, results: dict) -> registry.Grouped:
        top, groups = noise_checks(self.est, self.sessions, self.views)
        use_top = top.failed or not any(c.failed for c, _, _ in groups)  # the joint s0 is the
        return (top if use_top else None), groups  # record unless a group alone fails

    def whiteness(self, results: dict) -> registry.Grouped:
        return None, whiteness_checks(self.est, self.views)

    def ins_model(self, results: dict) -> registry.Grouped:
        groups, _ = ins_model_checks(self.est, self.sessions, self.options, self.drifting(results))
        return None, groups

    def filter_health(self, results: dict) -> registry.Grouped:
        return None, self.references

    def outliers(self, results: dict) -> registry.Grouped:
        return None, outlier_checks(self.est, self.views, self.robust)

    def passes(self, results: dict) -> registry.Grouped:
        return None, pass_checks(self.est, self.views, self.drifting(results))


def run_joint_checks(
    est: Any,
    sessions: list[Session],
    options: dict[str, Any],
    robust: str,
    references: list | None = None,
    consider: Any = None,
) -> dict[str, Any]:
    """Every registered check on a joint answer: the JSON's ``checks`` (docs/joint.md).
    ``references``: each group's filter-health check (``(Check, session index, instrument)``
    of every group whose filters ran, :func:`inscal_fg.compare.run_references`), None when
    the references did not run. ``consider`` (``--consider``'s value: ``"auto"``, ``"off"`` or
    stated intensities; None: not asked): after the checks, on their views,
    :func:`deliver_consider` (``est.consider``, and ``est.cov`` where it fires)."""
    run = JointRun(est, sessions, options, robust, references)
    out = registry.joint_json(registry.run_entries(run), len(run.sessions))
    if consider is not None:
        deliver_consider(est, run.views, consider)
    return out


def _session_walks(v: SessionView, est: Any, spec: Any) -> tuple[dict, dict, Any]:
    """One session's part of the joint consider covariance: its kept sightings in time order
    (as the whiteness check reads them), each candidate label's walk likelihood ratio, the
    walks considered ({view column: q rad/sqrt(s)}: the ``auto`` rule over this session's
    candidates, or the stated intensities of every copy of a stated term) and ``fr``."""
    plan = est.plan
    kept = np.flatnonzero(v.kept)
    order = kept[np.argsort(v.session.t_s[kept], kind="stable")]
    fr = _fr(v, order, est.s0, v.segments, None)
    st = ck.segment_stats(fr)
    base = [plan.parts[q][0] for q in v.cols]
    idx = [j for j, b in enumerate(base) if b in cons.CANDIDATES]
    stated = {}
    if isinstance(spec, dict):
        stated = {j: spec[base[j]] * ARCSEC for j in range(len(base)) if base[j] in spec}
    if st is None:  # fewer than 3 segments: no likelihood ratios (stated walks still count)
        return {}, stated, fr
    groups = ck._equivalent_groups(st, idx)
    cand: list[int] = []
    for j in idx:
        if not any(i in cand for i in groups[j]):
            cand.append(j)
    if isinstance(spec, dict):
        rates = cons.walk_rates(st, cand, math.inf)
        walks = stated
    else:
        rates = cons.walk_rates(st, cand, cons.auto_threshold(len(cand)))
        walks = dict(rates["walks"])
    return rates["lr"], walks, fr


def deliver_consider(est: Any, views: list[SessionView], spec: Any) -> None:
    """The consider covariance of a joint constant fit (docs/sigmas_under_drift.md): each
    session's walks independent (:func:`_session_walks`: its own candidates, likelihood ratios
    and rule), their information summed over the sessions' rows into the labels'
    (``S = sum_m S_m``), ``C + C S C`` delivered where a walk is considered
    (:func:`inscal_fg.consider.apply`). Fixed mounts, sessions whose times are observation
    indices and random-walk fits have no walks. Sets ``est.consider`` (``model.consider``,
    walks and likelihood ratios keyed by label, ``sessions``: the sessions it was applied to)."""
    rule = "stated" if isinstance(spec, dict) else spec
    if spec == "off":
        est.consider = cons.not_applied("off", "--consider off: the model-based sigma")
        return
    if est.series or any(v.J is None for v in views):
        est.consider = cons.not_applied(
            rule, "the fit models its drift (random walks or processes)"
        )
        return
    K = len(est.names)
    S = np.zeros((K, K))
    lr: dict[str, float] = {}
    walks: dict[str, float] = {}
    thresholds: list[float] = []
    applied: list[int] = []
    for v in views:
        if v.session.mount == "fixed" or v.session.index_times:
            continue
        lr_v, walks_v, fr = _session_walks(v, est, spec)
        applied.append(v.m + 1)
        lr.update({v.labels[j]: float(x) for j, x in lr_v.items()})
        walks.update({v.labels[j]: float(q) / ARCSEC for j, q in walks_v.items()})
        if rule == "auto" and lr_v:  # (fewer than 3 segments of passes: no test, no walk)
            thresholds.append(cons.auto_threshold(len(lr_v)))
        if walks_v and fr.A is not None:
            S[np.ix_(v.cols, v.cols)] += cons.walk_information(fr.A, fr.t_s, walks_v)
    if not applied:
        est.consider = cons.not_applied(rule, "no ship session with times: no drift in time")
        return
    C = np.asarray(est.cov, dtype=float)
    cov = C + C @ S @ C
    fire = bool(walks) and bool(np.any(S))
    status = est.identifiability["status"]
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None)) / ARCSEC
    rec = {
        "rule": rule,
        "applied": True,
        "reason": None,
        "delivered": fire,
        "threshold": max(thresholds) if thresholds else None,
        "alpha": cons.AUTO_ALPHA if rule == "auto" else None,
        "candidates": [n for n in est.names if n in lr],
        "lr": {n: lr[n] for n in est.names if n in lr},
        "walks": {n: walks[n] for n in est.names if n in walks},
        "changed": {},
        "references": cons.REFERENCES_NOTE,
        "sessions": applied,
        "cov": cov if fire else None,
        "S": S if fire else None,
        "sigma_robust": {
            n: None if status[n] == "undetermined" else float(sig[q])
            for q, n in enumerate(est.names)
        },
    }
    cons.apply(est, rec)
    est.consider = rec


# --------------------------------------------------------------------------------------------
# --ins-model auto, --random-walk auto
# --------------------------------------------------------------------------------------------
def choose_ins_model(est, sessions, options) -> dict[str, Any]:
    """``--ins-model auto`` in a joint run: the other model fitted jointly on the kept
    sightings; switched to when the sessions' summed chi-square difference exceeds
    ``INS_MODEL_DELTA`` (one INS, one model), each session's difference reported."""
    res = ins_model_deltas(est, sessions, options)
    this = est.plan.model.ins_model
    if res is None:
        return {"chosen": this, "candidates": [this], "delta_chi2": None,
                "threshold": ck.INS_MODEL_DELTA, "sessions": [],
                "text": f"no INS parameters: {this} kept"}  # fmt: skip
    chosen = res["other_model"] if res["delta_chi2"] > ck.INS_MODEL_DELTA else this
    per = ", ".join(f"session {p['session']} {p['delta_chi2']:.1f}" for p in res["sessions"])
    return {
        "chosen": chosen,
        "candidates": [this, res["other_model"]],
        "delta_chi2": res["delta_chi2"],
        "threshold": ck.INS_MODEL_DELTA,
        "sessions": [
            {"session": p["session"], "delta_chi2": p["delta_chi2"]} for p in res["sessions"]
        ],
        "text": ck.ins_choice_text(
            chosen, this, res["other_model"], res["delta_chi2"], f" over all sessions ({per})"
        )[:-1]
        + "; one INS: one model for all sessions)",
    }


def suggest_random_walks(est, sessions, given: dict[str, float]) -> dict[str, Any]:
    """``--random-walk auto`` in a joint run: the whiteness check's maximum-likelihood search
    on each session's labels. Returns ``{"found": {LABEL: Q}, "knot_s", "sessions": [{session,
    found, tests, critical, knot_s}], "shared_drifting": [labels]}``: a label shared by the
    sessions that drifts cannot be a walk (it is listed, not fitted)."""

    plan = est.plan
    found: dict[str, float] = {}
    shared: list[str] = []
    per = []
    knots = []
    for v in session_views(est, sessions):
        kept = np.flatnonzero(v.kept)
        order = kept[np.argsort(v.session.t_s[kept], kind="stable")]
        fr = _fr(v, order, est.s0, v.segments, None)
        model = LabelModel(plan.model.ins_model, tuple(v.labels))
        sug = ck.suggest_random_walk(fr, model, {lab: 1.0 for lab in v.labels if lab in given})
        rec: dict[str, Any] = {"session": v.m + 1, "found": {}, "tests": None, "critical": None}
        if sug is not None:
            rec.update(tests=sug["tests"], critical=sug["critical"], knot_s=sug["knot_s"])
            for lab, q in sug["random_walk"].items():
                if plan.n_sessions > 1 and split_label(lab)[2] is None:
                    shared.append(lab)
                    continue
                rec["found"][lab] = q
                found[lab] = q
            if rec["found"]:
                knots.append(sug["knot_s"])
        per.append(rec)
    return {
        "found": found,
        "knot_s": min(knots) if knots else None,
        "sessions": per,
        "shared_drifting": sorted(set(shared)),
    }


def knot_budget(series: dict[str, Any], random_walk: dict[str, float], knot_s: float) -> float:
    """:func:`inscal_fg.checks.knot_s_within_budget` on a joint answer's tracks."""
    return ck.knot_s_within_budget(SimpleNamespace(series=series), random_walk, knot_s)


def auto_ins_params(priors: dict[str, Any], random_walk: dict[str, float], ins_model: str):
    """Names of priors or walks on INS parameters (they name one model: auto is refused)."""

    return [
        n for n in list(priors) + list(random_walk) if split_label(n)[0] in INS_PARAMS[ins_model]
    ]


__all__ = ["run_joint_checks", "session_views", "choose_ins_model", "suggest_random_walks"]


def choose_auto(
    sessions: list[Session],
    model: Any,
    options: dict[str, Any],
    ins_auto: bool,
    rw_auto: bool,
    auto: dict[str, Any],
) -> Any:
    """``--ins-model auto`` and ``--random-walk auto`` in a joint run (as
    :func:`inscal_fg.compare.choose_auto` in one session): the joint constant fit, the other
    INS model fitted jointly on its kept sightings (:func:`choose_ins_model`), then each
    session's random-walk search (:func:`suggest_random_walks`). Updates ``options``
    (``random_walk``, ``knot_s``, ``per_session``/``shared`` when the model changes) and
    ``auto`` (the JSON's ``model.auto``); returns the model."""

    base = {**options, "random_walk": {}, "knot_s": None}
    est = solve(sessions, model, base)
    if ins_auto:
        named = auto_ins_params(options["priors"], options["random_walk"], model.ins_model)
        if named:
            raise InputError(
                located(None, None, "--ins-model auto",
                        f"priors or random walks on INS parameters ({', '.join(named)}) name "
                        "one model", "give --ins-model euler or level")
            )  # fmt: skip
        rec = choose_ins_model(est, sessions, options)
        auto["ins_model"] = rec
        if rec["chosen"] != model.ins_model:
            model = ck.other_ins_model(model)
            for key in ("per_session", "shared"):
                options[key] = [ck._INS_EQUIVALENT.get(p, p) for p in options[key]]
            base.update(per_session=options["per_session"], shared=options["shared"])
            est = solve(sessions, model, base)
    if rw_auto and not ins_auto:  # the INS model first, on the constant fit (as in one session)
        wh = whiteness_checks(est, session_views(est, sessions))
        drifting = {m: bool(c.details.get("drifting")) for c, m, _ in wh}
        ins, _ = ins_model_checks(est, sessions, options, drifting)
        wrong = [(c, m) for c, m, _ in ins if c.failed and "model_dependent" not in c.statistic]
        if wrong:
            c, m = wrong[0]
            auto["random_walk"] = {
                "found": {},
                "knot_s": options["knot_s"],
                "sessions": [],
                "shared_drifting": [],
                "skipped": "ins_model",
                "text": f"no drift search: the INS model check fails on the constant fit "
                f"(session {m + 1}: {c.message}); rerun with --ins-model "
                f"{c.statistic['other_model']} (or --ins-model auto) --random-walk auto",
            }
            return model
    if rw_auto:
        given = dict(options["random_walk"])
        given_labels = {
            est.plan.names[q]: 1.0 for n in given for q in est.plan.expand(n, "--random-walk")
        }
        sug = suggest_random_walks(est, sessions, given_labels)
        found = sug["found"]
        options["random_walk"] = {**found, **given}
        knot_s = options["knot_s"]
        if knot_s is None and found:
            knot_s = sug["knot_s"]
            # the bridge error budget (docs/drift.md), as in one session
            first = solve(sessions, model, {**options, "knot_s": knot_s})
            knot_s = knot_budget(first.series, options["random_walk"], knot_s)
            if knot_s == sug["knot_s"]:  # the final solve, unless a prior comes in later
                options["solved"] = (first, dict(options["random_walk"]), knot_s)
        options["knot_s"] = knot_s
        shared_txt = (
            "; " + ", ".join(sug["shared_drifting"]) + " drift but are shared by the sessions "
            "(not fitted as walks: make them per session with --per-session)"
            if sug["shared_drifting"]
            else ""
        )
        auto["random_walk"] = {
            "found": found,
            "knot_s": knot_s,
            "sessions": sug["sessions"],
            "shared_drifting": sug["shared_drifting"],
            "text": (
                "no parameter drifts (constant fit kept)"
                if not found
                else ", ".join(f"{n}={q:.3g}" for n, q in found.items())
                + f" arcsec/sqrt(s), knots every {knot_s:g} s (maximum likelihood per session; "
                "knots short enough for honest track sigmas)"
            )
            + shared_txt,
        }
    return model
