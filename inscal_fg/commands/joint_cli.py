"""``compare`` on several sessions or instruments: one joint factor graph (docs/joint.md).

``python -m inscal_fg.compare A.csv B.csv ...`` (or one session with an ``instrument`` column)
comes here: the sessions are read as ``compare`` reads one, solved jointly by
:func:`inscal_fg.joint.solve_joint`, and printed as a table (the shared terms once, then each
session's own terms) or written as JSON (one object per session under ``sessions``).
"""

from __future__ import annotations

import argparse
import os
import stat
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from .. import __version__
from ..calfile import joint_calibration
from ..calfile.calibration import format_previous
from ..diagnostics.checks import to_ins_model
from ..diagnostics.joint_checks import choose_auto, instruments_of, run_joint_checks
from ..estimation import joint
from ..estimation.joint import solve  # noqa: F401
from ..estimation.results import METHOD_LABELS
from ..inputs.stdio import STDIN_NAME, resolve
from ..inputs.tpoint import model_params, read_model
from ..model.frames import ARCSEC, DEFAULT_PARAMS, INS_PARAMS, THEODOLITE_PARAMS, Model, is_param
from ..model.identifiability import WEAK_SIGMA_ARCSEC
from ..model.priors import parse_prior
from ..plumbing.errors import InputError, located
from ..plumbing.guard import hold_warning, release_warnings
from ..plumbing.outputs import protect, same_file, to_stdout
from ..reporting import writers
from ..reporting.report import (
    METHOD_ORDER,
    Comparison,
    MethodRun,
    _wrap,
    combination_text,
    load_truth,
    method_numbers,
    pm_text,
    session_span,
    tilt_derived,
    truth_path_for,
)
from . import command
from .command import check_outputs, masked_session, mount_numbers, read_input

UNSUPPORTED: tuple[tuple[str, str], ...] = ()
"""Options of ``compare`` not available with several sessions or instruments in this version
(none since ``--report``, the last one, renders the joint report)."""


_HEADER_PEEK = 1 << 24
"""Most characters of a session's first line looked at for an ``instrument`` column."""


def _has_instrument_column(path: str | None) -> bool:
    """Whether a CSV session's header names an ``instrument`` column (a peek at line 1; any
    problem reading it is left to the reader, which reports it properly)."""
    if path is None:
        return False
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            return False  # a pipe or a device may have no end (the reader refuses it)
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            head = f.readline(_HEADER_PEEK)
    except OSError:
        return False
    return joint.INSTRUMENT_COLUMN in [c.strip().strip('"') for c in head.split(",")]


def wants_joint(args: argparse.Namespace) -> bool:
    """True when the run is a joint one: several sessions, ``--per-session``/``--shared``, or a
    session with an ``instrument`` column. A single session without it never is."""
    return bool(
        getattr(args, "more_sessions", None)
        or getattr(args, "per_session", None)
        or getattr(args, "shared", None)
        or (args.format != "tpoint" and _has_instrument_column(args.session))
    )


JOINT_RUNS = "joint runs (several sessions or instruments)"
"""How a refusal names the kind of run (docs/compare.md, the option table)."""


REFERENCES: tuple[str, ...] = ("kalman_paper", "ekf")
"""The reference filters a joint run runs on each (session, instrument) group."""


def joint_methods(args: argparse.Namespace) -> list[str]:
    """The methods of a joint run, in the table's order: ``--methods`` as a single run reads
    it (default: every method); the joint factor graph must be among them (it is the answer
    a joint run delivers; the references run beside it, on each group)."""
    text = ",".join(METHOD_ORDER) if args.methods is None else args.methods
    requested = [m.strip() for m in text.split(",") if m.strip()]
    methods = [m for m in METHOD_ORDER if m in requested]  # unknown names: refused by compare
    if "factor_graph" not in methods:
        raise InputError(
            located(None, None, "--methods", f"{','.join(methods)} without factor_graph in a "
                    "joint run: the joint factor graph is the answer it delivers (the "
                    "references run beside it, per session and instrument)",
                    "keep factor_graph in the list")
        )  # fmt: skip
    return methods


def check_options(args: argparse.Namespace, n_sessions: int) -> None:
    """Refuse, in one line naming the option, what a joint run cannot honour (an option is
    never silently ignored: tests/test_options.py walks them all): ``--methods`` without the
    factor graph (:func:`joint_methods`), ``--per-session`` and ``--shared`` with one
    session file (they say which terms each session has of its own)."""
    joint_methods(args)
    if n_sessions == 1:
        for opt, value in (("--per-session", args.per_session), ("--shared", args.shared)):
            if value:
                raise InputError(
                    located(None, None, opt, "needs several session files (it says which "
                            "terms each session has of its own)", "drop it for one session")
                )  # fmt: skip


def model_from_file(args: argparse.Namespace, sessions: list) -> tuple[Model, dict[str, float]]:
    """``--model FILE.mod`` of a joint run: the file's fitted terms become the theodolite terms
    of every instrument (``c@T1``, ``c@T2``, ...), after the INS model's three parameters when a
    session has INS attitude, and its ``=`` terms are held at their values for every instrument
    (``{NAME: arcsec}``, one held at zero is simply not fitted), as
    :func:`inscal_fg.compare.build_model` does for one session. Returns (model, held values)."""

    if args.params:
        raise InputError(located(None, None, "--model", "given with --params", "give one of them"))
    mod = read_model(args.model)
    names, fixed = model_params(mod, args.azimuth_zero, args.model)
    if not names:
        raise InputError(located(args.model, None, None, "every term is fixed", "fit one"))
    moving = any(np.any(a != 0) for s in sessions for a in (s.roll, s.pitch, s.heading))
    if moving:  # a ship: the INS biases are unknowns too
        names = INS_PARAMS[args.ins_model] + tuple(names)
    try:
        return Model(args.ins_model, tuple(names)), fixed
    except ValueError as err:
        raise InputError(located(args.model, None, None, str(err), "fix the file")) from None


def _names(text: str | None, option: str) -> list[str]:
    if not text:
        return []
    out = [n.strip() for n in text.replace(" ", ",").split(",") if n.strip()]
    if not out:
        raise InputError(located(None, None, option, "empty list", "name parameters"))
    return out


def parse_params(args: argparse.Namespace, tpoint: bool) -> tuple[Model, list[str]]:
    """``--params`` with qualified names: (model of the base names, the ``NAME@INSTR`` items)."""
    items = _names(args.params, "--params")
    if not items:
        names = list(THEODOLITE_PARAMS if tpoint else DEFAULT_PARAMS[args.ins_model])
        return Model(args.ins_model, tuple(names)), []
    bases: list[str] = []
    qualified: list[str] = []
    for item in items:
        base, inst, sess = joint.split_label(item)
        if sess is not None:
            raise InputError(
                located(None, None, "--params", f"{item}: a session number in --params",
                        "name the term; make it per session with --per-session")
            )  # fmt: skip
        if inst is not None:
            qualified.append(item)
        if base not in bases:
            bases.append(base)
    plain = {joint.split_label(i)[0] for i in items if "@" not in i}
    qualified = [q for q in qualified if joint.split_label(q)[0] not in plain]
    try:
        return Model(args.ins_model, tuple(bases)), qualified
    except ValueError as err:
        raise InputError(located(None, None, "--params", str(err), "fix the list")) from None


def parse_priors(items: list[str]) -> dict[str, tuple[float, float]]:
    """``--prior LABEL=VALUE+-SIGMA``: priors.parse_prior's checks on the base name."""

    out: dict[str, tuple[float, float]] = {}
    for item in items:
        name, sep, rest = item.partition("=")
        label = name.strip()
        base = joint.split_label(label)[0] if sep and label else label
        _, value, sigma = parse_prior(base + sep + rest)
        if label in out:
            raise InputError(located(None, None, "--prior", f"{label} given twice", "give it once"))
        out[label] = (float(value), float(sigma))
    return out


def truth_table(truths: list[dict | None], plan: joint.Plan) -> dict[str, float]:
    """True values of the labels from the sessions' truth files (``params`` by unqualified
    INS name and ``NAME@INSTRUMENT``, or plain names for one unnamed instrument)."""
    out: dict[str, float] = {}
    for label, (base, inst, sess) in zip(plan.names, plan.parts, strict=True):
        pool = [truths[sess - 1]] if sess else truths
        vals = []
        for t in pool:
            if t is None:
                vals = []
                break
            p = t.get("params", {})
            key = joint.make_label(base, inst, None)
            if key in p:
                vals.append(float(p[key]))
            elif inst is None and base in p:
                vals.append(float(p[base]))
            else:
                vals = []
                break
        if vals and max(vals) - min(vals) < 1e-9:
            out[label] = vals[0]
    return out


def build_json(
    est: joint.JointEstimate,
    *,
    command: list[str],
    model: Model,
    robust: str,
    paths: list[str],
    truths: list[dict | None],
    truth_files: list[str | None],
    per_session: list[str],
    shared: list[str],
    reads: list | None = None,
) -> dict[str, Any]:
    """The joint ``--json`` object (docs/joint.md, key by key); ``reads``, the sessions as
    read, add each session's span, format and warnings to its ``sessions`` entry."""
    ident = est.identifiability
    sig = est.sigma_arcsec()
    truth = truth_table(truths, est.plan)
    params: dict[str, Any] = {}
    for q, (label, (base, inst, sess)) in enumerate(zip(est.names, est.plan.parts, strict=True)):
        status = ident["status"][label]
        rec = {
            "value": float(est.x[q] / ARCSEC) if status != "undetermined" else None,
            "sigma": float(sig[q]) if status != "undetermined" else None,
            "status": status,
            "name": base,
            "instrument": inst,
            "session": sess,
        }
        if label in est.series:
            rec["random_walk"] = {
                "value_is": "mean over the sightings",
                "series": est.series[label],
            }
        if label in (est.info.get("process") or {}):  # a constant plus a process
            rec["process"] = dict(est.info["process"][label])
            if status == "undetermined":  # its constant is a gauge value, not an estimate
                rec["process"]["constant"] = {"value": None, "sigma": None}
        if label in truth:
            rec["truth"] = truth[label]
            if rec["value"] is not None:
                rec["error"] = rec["value"] - truth[label]
        params[label] = rec
    sessions = []
    for m, block in enumerate(est.sessions):
        own = [
            lab
            for lab, (_, inst, sess) in zip(est.names, est.plan.parts, strict=True)
            if sess == m + 1 or (sess is None and _seen(est.plan, lab, m))
        ]
        sessions.append(
            {
                **block,
                "file": paths[m],
                "truth_file": truth_files[m],
                "parameters": {lab: params[lab] for lab in own},
            }
        )
    shared_labels = [lab for lab, p in zip(est.names, est.plan.parts, strict=True) if p[2] is None]
    if reads is not None:  # the sessions' span, format and reader warnings, as one session's
        for entry, s in zip(sessions, reads, strict=True):
            entry.update(
                {"format": s.source_format, **session_span(s), "warnings": list(s.warnings)}
            )
    return {
        "inscal_fg_version": __version__,
        "command": list(command),
        "joint": {
            "n_sessions": len(paths),
            "instruments": [i for i in est.plan.instruments if i is not None],
            "naming": "NAME@INSTRUMENT#SESSION",
            "per_session": sorted({p[0] for p in est.plan.parts if p[2] is not None}),
            "shared_labels": shared_labels,
            "n_sightings": est.info["n_sightings"],
            "n_used": est.info["n_used"],
            "dof": est.info["dof"],
            "s0": est.s0,
            "sky_rms_arcsec": est.sky_rms_arcsec,
            "rms_arcsec": est.rms_arcsec,
            "rms_before_arcsec": est.info["rms_before_arcsec"],
            "noise_level": est.info["noise_level"],
            "warnings": est.info["warnings"],
        },
        "model": {
            "ins_model": model.ins_model,
            "params": list(model.params),
            "labels": list(est.names),
            "robust": robust,
            "priors": est.info["priors"],
            "per_session_option": list(per_session),
            "shared_option": list(shared),
        },
        "parameters": params,
        "sessions": sessions,
        "estimators": {"factor_graph": estimator_entry(est, params)},
        "identifiability": ident,
    }


def estimator_entry(est: joint.JointEstimate, params: dict[str, Any]) -> dict[str, Any]:
    """``estimators.factor_graph`` of a joint run: the single run's entry (docs/compare.md)
    over the labels. ``params`` carries each label's ``value``, ``sigma`` and ``status`` and
    ``determined``, as a single run's entry does: an undetermined label's ``value`` is the
    value the solver held it at (its sigma null), where the joint ``parameters`` block has
    null; ``derived`` the tilt magnitude and azimuth of each instrument's pair (``I@T1``,
    ``A_c_deg@T1``), likewise; the noise figures are the ``joint`` block's. No
    ``rejected_rows``: row numbers are per session (``sessions[].rejected_rows``)."""

    ident = est.identifiability
    weak = float(ident.get("weak_sigma_arcsec", WEAK_SIGMA_ARCSEC))
    out_params = {
        lab: {
            "value": float(est.x[est.names.index(lab)] / ARCSEC),
            "sigma": rec["sigma"],
            "status": rec["status"],
            "determined": rec["status"] != "undetermined",
        }
        for lab, rec in params.items()
    }
    derived: dict[str, Any] = {}
    for q, (base, inst, sess) in enumerate(est.plan.parts):
        if base != "tilt_bow":
            continue
        other = joint.make_label("tilt_stbd", inst, sess)
        if other not in params:
            continue
        j = est.names.index(other)
        det = out_params[est.names[q]]["determined"] and out_params[other]["determined"]
        C = np.asarray(est.cov)[np.ix_([q, j], [q, j])]
        pair = tilt_derived(float(est.x[q]), float(est.x[j]), C, det, weak)
        suffix = est.names[q][len("tilt_bow") :]
        for key, rec in pair.items():
            derived[key + suffix] = rec  # (undetermined: the held values', as a single run's)
    r = est.residuals_rad
    info = est.info
    return {
        "status": "ok",
        "error": None,
        "method": "factor_graph_joint",
        "params": out_params,
        "derived": derived,
        "rms_arcsec": est.rms_arcsec,
        "rms_all_arcsec": (
            float(np.sqrt(np.mean(r**2))) / ARCSEC if r is not None and np.size(r) else None
        ),
        "rms_before_arcsec": info.get("rms_before_arcsec"),
        "sky_rms_arcsec": est.sky_rms_arcsec,
        "s0": est.s0,
        "iterations": info.get("iterations"),
        "time_s": info.get("time_s"),
        "series": dict(est.series),
        "details": {
            k: info[k] for k in ("dof", "n_used", "noise_level", "warnings", "process") if k in info
        }
        | {"weak_sigma_arcsec": weak},
    }


# --------------------------------------------------------------------------------------------
# The Kalman references on each (session, instrument) group (docs/joint.md)
# --------------------------------------------------------------------------------------------
@dataclass
class ReferenceGroup:
    """One (session, instrument) group of a joint run: the single-session problem the paper's
    filter and the EKF solve. ``rows``: its sightings' positions in session ``session``
    (1-based); ``model``: the joint model restricted to the group's terms (None: none);
    ``keys``: each term's key in ``estimators.<method>.params`` (NAME + :attr:`qualifier`);
    ``joint_labels``: the joint factor graph's label of the same term for these sightings."""

    session: int
    instrument: str | None
    qualifier: str
    rows: np.ndarray
    sub: Any
    model: Model | None
    keys: dict[str, str]
    joint_labels: dict[str, str]
    opts: dict[str, Any] = field(default_factory=dict)
    runs: dict[str, MethodRun] = field(default_factory=dict)
    health: Any = None
    entries: dict[str, dict[str, Any]] = field(default_factory=dict)
    rejected: list[int] = field(default_factory=list)
    """The rows of the group's session the joint factor graph rejected."""


def group_qualifier(instrument: str | None, session: int, plan: joint.Plan) -> str:
    """The key suffix of a group's terms: ``@INSTRUMENT`` when the run names instruments,
    ``#SESSION`` when it has several sessions (``@T1``, ``#2``, ``@T1#2``)."""
    named = any(i is not None for i in plan.instruments)
    several = plan.n_sessions > 1
    return joint.make_label("", instrument if named else None, session if several else None)


def _by_group(values: dict[str, Any], plan: joint.Plan, labels: dict[str, str]) -> dict[str, Any]:
    """Options keyed by joint label (``--prior``, ``--random-walk``) for one group: ``{NAME:
    value}`` for each of the group's terms whose joint label the option's name stands for (an
    exact label before a name that stands for several copies)."""
    out: dict[str, Any] = {}
    where = {lab: base for base, lab in labels.items()}
    for name in sorted(values, key=lambda n: n in plan.names):  # the exact labels last: they win
        try:
            hits = plan.expand(name, "option")
        except InputError:
            continue
        for q in hits:
            if plan.names[q] in where:
                out[where[plan.names[q]]] = values[name]
    return out


def reference_groups(
    est: joint.JointEstimate, sessions: list, model: Model, options: dict[str, Any]
) -> list[ReferenceGroup]:
    """Every (session, instrument) group of the joint problem, in session then instrument
    order, with its sightings (``Session.subset``), its terms (those the joint plan gives
    its sightings) and the run's held values, priors and random walks on them."""
    plan = est.plan
    out: list[ReferenceGroup] = []
    for m, (s, inst_rows) in enumerate(zip(sessions, instruments_of(sessions), strict=True)):
        a = plan.offsets[m]
        for inst in plan.instruments:
            rows = np.flatnonzero(inst_rows == inst) if inst is not None else np.arange(s.n)
            if inst is not None and rows.size == 0:
                continue
            if inst is None and any(i is not None for i in inst_rows):
                continue
            qual = group_qualifier(inst, m + 1, plan)
            names: list[str] = []
            labels: dict[str, str] = {}
            for j, base in enumerate(plan.model.params):
                cp = plan.copy[j][a + rows]
                if rows.size and cp[0] >= 0:
                    names.append(base)
                    labels[base] = plan.names[int(cp[0])]
            try:
                gmodel = Model(model.ins_model, tuple(names)) if names else None
            except ValueError:
                gmodel = None
            opts = {
                "priors": _by_group(options["priors"], plan, labels),
                "robust": options["robust"],
                "sigma_arcsec": None,
                "random_walk": _by_group(options["random_walk"], plan, labels),
                "knot_s": options["knot_s"],
                "trust_sigmas": options["trust_sigmas"],
                "weak_sigma_arcsec": options["weak_sigma_arcsec"],
                "fixed": dict(options.get("fixed") or {}),
                "prior_gaussian": None,  # --prior-from is the factor graph's (as in one session)
            }
            out.append(
                ReferenceGroup(
                    session=m + 1,
                    instrument=inst,
                    qualifier=qual,
                    rows=rows,
                    sub=s.subset(rows),
                    model=gmodel,
                    keys={n: n + qual for n in names},
                    joint_labels=labels,
                    opts=opts,
                )
            )
    return out


def too_small(g: ReferenceGroup, method: str) -> str | None:
    """Why a group cannot give ``method`` an estimate, or None: no estimated term, or fewer
    measurements (two per sighting) than the filter's unknowns (the group's terms; the
    paper's pipeline: its INS terms), which no filter can determine."""
    if g.model is None:
        return "the group has no estimated term"
    ins = [p for p in g.model.params if p in INS_PARAMS[g.model.ins_model]]
    k = len(ins) if method == "kalman_paper" else g.model.k
    if method == "kalman_paper" and not ins:
        return None  # run_methods says why (no INS offsets in --params)
    if 2 * g.sub.n < k:
        return (
            f"{g.sub.n} sighting(s) ({2 * g.sub.n} measurements) cannot determine the group's "
            f"{k} unknowns; the filter needs at least {(k + 1) // 2} sightings of this group"
        )
    return None


RunReferences = Callable[[Any, Model, list[str], dict[str, Any]], tuple[dict[str, MethodRun], Any]]
""":func:`inscal_fg.compare.run_references`: the single run's filter runner and health check."""


def run_reference_groups(
    groups: list[ReferenceGroup],
    methods: list[str],
    run_references: RunReferences,
    est: joint.JointEstimate,
) -> None:
    """Run the reference ``methods`` on every group (:func:`inscal_fg.compare.run_references`,
    the single run's runner: a filter's failure is its status, never the run's) and fill each
    group's ``runs``, ``health`` (its filter-health check) and ``entries`` (the single run's
    ``estimators.<method>`` entry of the group, :func:`inscal_fg.report.method_numbers`, its
    RMS figures over the sightings the joint factor graph kept)."""
    for g in groups:
        skipped = {m: MethodRun(m, status="not_applicable", error=why)
                   for m in methods if (why := too_small(g, m))}  # fmt: skip
        todo = [m for m in methods if m not in skipped]
        ran: dict[str, MethodRun] = {}
        if todo:
            assert g.model is not None
            ran, g.health = run_references(g.sub, g.model, todo, g.opts)
        g.runs = {m: ran[m] if m in ran else skipped[m] for m in methods}
        g.rejected = [int(r) for r in est.sessions[g.session - 1].get("rejected_rows") or []]
        # what method_numbers reads of the factor graph's estimate: its rejected rows (the
        # RMS figures are over the sightings it kept, as in a single run)
        fg = MethodRun("factor_graph", estimate=SimpleNamespace(rejected_rows=g.rejected))  # type: ignore[arg-type]
        comp = Comparison(
            session=g.sub,
            model=g.model or Model("euler", ()),
            runs={"factor_graph": fg, **g.runs},
            robust=g.opts["robust"],
            priors=g.opts["priors"],
            random_walk=g.opts["random_walk"],
            knot_s=g.opts["knot_s"],
        )
        g.entries = {m: method_numbers(comp, run) for m, run in g.runs.items()}


STATUS_ORDER = ("ok", "diverged", "failed", "not_applicable")


def _where_text(g: ReferenceGroup, n_sessions: int) -> str:
    parts = []
    if n_sessions > 1 or g.instrument is None:
        parts.append(f"session {g.session}")
    if g.instrument is not None:
        parts.append(str(g.instrument))
    return " ".join(parts)


def reference_entry(method: str, groups: list[ReferenceGroup], n_sessions: int) -> dict[str, Any]:
    """``estimators.<method>`` of a joint run for a reference filter (docs/joint.md): the
    single run's keys over every group, ``params``/``derived``/``series`` keyed by NAME plus
    the group's qualifier (``droll@T1``, ``c@T1``, ``I@T1``), and ``groups`` (each group's
    own entry, plain names). ``status``: the groups' one status, else ``ok`` when a group
    has an estimate (``error`` names the groups that have none), else the first of
    diverged, failed, not_applicable. ``iterations``: summed over the groups; ``s0``: the
    group's with one group (else null: each group has its own)."""
    recs = [(g, g.entries[method]) for g in groups if method in g.entries]
    statuses = [e["status"] for _, e in recs]
    if len(set(statuses)) == 1:
        status = statuses[0]
    elif "ok" in statuses:
        status = "ok"
    else:
        status = next(s for s in STATUS_ORDER if s in statuses)
    errors = [
        f"{_where_text(g, n_sessions)}: {e['status'].replace('_', ' ')}: {e['error']}"
        for g, e in recs
        if e["status"] != "ok"
    ]
    params: dict[str, Any] = {}
    derived: dict[str, Any] = {}
    series: dict[str, Any] = {}
    for g, e in recs:
        params.update({n + g.qualifier: rec for n, rec in e["params"].items()})
        derived.update({n + g.qualifier: rec for n, rec in e["derived"].items()})
        series.update({n + g.qualifier: pts for n, pts in e["series"].items()})

    def pooled(key: str, weight: Callable[[ReferenceGroup, dict[str, Any]], int]) -> float | None:
        pts = [(weight(g, e), e[key]) for g, e in recs if e.get(key) is not None]
        n = sum(w for w, _ in pts)
        return float(np.sqrt(sum(w * v * v for w, v in pts) / n)) if n else None

    def kept(g: ReferenceGroup, e: dict[str, Any]) -> int:
        return int(np.count_nonzero(~np.isin(g.sub.row, np.asarray(g.rejected, dtype=int))))

    methods = [e["method"] for _, e in recs if e.get("method")]
    its = [int(e["iterations"]) for _, e in recs if e.get("iterations") is not None]
    return {
        "status": status,
        "error": "; ".join(errors) if errors else None,
        "method": methods[0] if methods else None,
        "params": params,
        "derived": derived,
        "rms_arcsec": pooled("rms_arcsec", kept),
        "rms_all_arcsec": pooled("rms_all_arcsec", lambda g, e: int(g.sub.n)),
        "rms_before_arcsec": pooled("rms_before_arcsec", kept),
        "sky_rms_arcsec": pooled("sky_rms_arcsec", kept),
        "s0": recs[0][1]["s0"] if len(recs) == 1 else None,  # one s0 per group
        "iterations": sum(its) if its else None,
        "time_s": float(sum(e.get("time_s") or 0.0 for _, e in recs)),
        "series": series,
        "details": {"n_groups": len(recs), "statuses": statuses},
        "groups": [group_record(g, e) for g, e in recs],
    }


def group_record(g: ReferenceGroup, entry: dict[str, Any]) -> dict[str, Any]:
    """One entry of ``estimators.<method>.groups``: the group (``session``, ``instrument``,
    ``qualifier``, ``n_sightings``), the single run's estimator entry on its sightings (plain
    names) and ``keys`` / ``joint_labels`` (each name's key in the method's ``params``: the
    group's terms and any further term the method reports, as the paper's pipeline its three
    INS offsets; and the joint factor graph's label it stands beside, when it has one)."""
    return {
        "session": g.session,
        "instrument": g.instrument,
        "qualifier": g.qualifier,
        "n_sightings": int(g.sub.n),
        **entry,
        "keys": {**g.keys, **{n: n + g.qualifier for n in entry["params"]}},
        "joint_labels": dict(g.joint_labels),
    }


def _seen(plan: joint.Plan, label: str, m: int) -> bool:
    """Whether session m's sightings see the (shared) label."""
    q = plan.names.index(label)
    j = plan.model.index(plan.parts[q][0])
    a, b = plan.offsets[m], plan.offsets[m + 1]
    return bool(np.any(plan.copy[j][a:b] == q))


def format_table(obj: dict[str, Any]) -> str:
    """The people-facing joint report: shared terms once, then each session's own terms."""
    jn = obj["joint"]
    checks = obj.get("checks")
    lines = [checks["summary"]] if checks is not None else []  # the verdict first
    mount = (
        "fixed mount" if obj.get("mount") == "fixed" else f"{obj['model']['ins_model']} INS model"
    )
    lines += [
        f"Joint factor-graph solve: {jn['n_sessions']} session(s), "
        f"{len(jn['instruments']) or 1} instrument(s) "
        f"{'(' + ' '.join(jn['instruments']) + ')' if jn['instruments'] else ''}, "
        f"{mount}, names NAME@INSTRUMENT#SESSION",
        f"  sightings {jn['n_sightings']} ({jn['n_used']} used), s0 {jn['s0']:.3f}, sky RMS "
        f"{jn['sky_rms_arcsec']:.2f} arcsec (before {jn['rms_before_arcsec']:.1f})",
    ]
    for s in obj["sessions"]:
        rms = s["sky_rms_arcsec"]
        lines.append(
            f"  session {s['session']}: {s['file']}  {s['n_sightings']} sightings, "
            f"{s['n_used']} used, sky RMS {'-' if rms is None else f'{rms:.2f}'} arcsec"
            + (f", rejected rows {s['rejected_rows'][:10]}" if s["rejected_rows"] else "")
        )
    params = obj["parameters"]
    has_truth = any("truth" in p for p in params.values())

    def row(label: str, p: dict[str, Any]) -> str:
        v = "-" if p["value"] is None else f"{p['value']:.2f} +- {p['sigma']:.2f}"
        text = f"  {label:<18s} {v:>20s}  {p['status']:<12s}"
        if has_truth:
            t = p.get("truth")
            text += "" if t is None else f" {t:10.2f}"
            if t is not None and p["value"] is not None and p["sigma"]:
                text += f" {(p['value'] - t) / p['sigma']:8.2f}"
        if "random_walk" in p:
            text += "  (random walk: its mean; track in the JSON)"
        return text.rstrip()

    head = f"  {'parameter':<18s} {'value +- sigma':>20s}  {'status':<12s}"
    if has_truth:
        head += f" {'truth':>10s} {'err/sigma':>8s}"
    shared = [lab for lab, p in params.items() if p["session"] is None]
    lines += [
        "",
        "Shared by all sessions (arcsec)" if jn["n_sessions"] > 1 else "Parameters (arcsec)",
    ]
    lines += [head] + [row(lab, params[lab]) for lab in shared]
    for s in obj["sessions"]:
        own = [lab for lab in s["parameters"] if params[lab]["session"] == s["session"]]
        if own:
            lines += ["", f"Session {s['session']} only ({os.path.basename(s['file'])})", head]
            lines += [row(lab, params[lab]) for lab in own]
    lines += reference_lines(obj)
    ident = obj["identifiability"]
    combos = ident.get("determined_combinations") or []
    if ident.get("undetermined"):
        lines += [
            "",
            "Undetermined (only combinations are determined): " + " ".join(ident["undetermined"]),
        ]

        for c in combos:
            lines.append("  " + combination_text(c))
    if ident.get("weak"):
        lines.append("Weak: " + " ".join(ident["weak"]))
    for note in ident.get("notes", []):
        lines.append("note: " + note)
    auto = obj["model"].get("auto") or {}
    for key in ("ins_model", "random_walk"):
        if key in auto:
            lines.append(f"{key.replace('_', '-')} auto: {auto[key]['text']}")
    if checks is not None and checks["failed"]:
        lines += ["", "model checks that failed (details in the JSON's checks):"]
        mine = checks.get("failed_delivered", checks["failed"])
        for nm in checks["failed"]:
            for g in checks["items"][nm]["groups"] or [checks["items"][nm]]:
                if g["status"] != "failed":
                    continue
                where = " ".join(
                    x for x in (
                        f"session {g['session']}" if g.get("session") else "",
                        g.get("instrument") or "",
                    ) if x
                )  # fmt: skip
                tag = (" (a reference beside the delivered estimate: counts for the exit status "
                       "only with --strict-references)") if nm not in mine else ""  # fmt: skip
                lines += _wrap(f"{nm}{' (' + where + ')' if where else ''}{tag}: {g['message']}",
                               "  ! ", "    ")  # fmt: skip
                if g.get("advice"):
                    lines += _wrap(f"advice: {g['advice']}", "    ", "      ")
    return "\n".join(lines) + "\n"


def _cell(rec: dict[str, Any] | None, sigma: bool, width: int) -> str:
    if rec is None or rec.get("value") is None or rec.get("status") == "undetermined":
        return "-".rjust(width)
    return pm_text(rec["value"], rec.get("sigma") if sigma else None).rjust(width)


def reference_lines(obj: dict[str, Any]) -> list[str]:
    """The table's block of the Kalman references: per (session, instrument) group, each
    term's joint factor-graph value beside the paper's filter's and the EKF's on the group's
    sightings alone (as a single run's table shows them; ``-``: undetermined, or the method
    gave no estimate: its status and reason are below the group's heading)."""
    est = obj["estimators"]
    refs = [m for m in REFERENCES if m in est]
    if not refs:
        return []
    params = obj["parameters"]
    lines = ["", "Kalman references on each session and instrument alone (arcsec; beside the "
             "joint factor graph)"]  # fmt: skip
    head = f"  {'parameter':<18s} {'factor graph':>20s}" + "".join(
        f" {METHOD_LABELS.get(m, m):>20s}" for m in refs
    )
    n_groups = max(len(est[m].get("groups", [])) for m in refs)
    for k in range(n_groups):
        recs = {m: est[m]["groups"][k] for m in refs if k < len(est[m].get("groups", []))}
        g = next(iter(recs.values()))
        where = " ".join(
            x for x in (
                f"session {g['session']}" if obj["joint"]["n_sessions"] > 1 or not g["instrument"]
                else "", g["instrument"] or "",
            ) if x
        )  # fmt: skip
        state = ", ".join(
            f"{METHOD_LABELS.get(m, m)} {r['status'].replace('_', ' ')}" for m, r in recs.items()
        )
        lines += ["", f"{where} ({g['n_sightings']} sightings): {state}", head]
        keys = {n: k for r in recs.values() for n, k in r["keys"].items()}
        for name, key in keys.items():
            fg = params.get(g["joint_labels"].get(name, ""))
            row = f"  {key:<18s} {_cell(fg, True, 20)}"
            for m in refs:
                r = recs.get(m)
                ok = r is not None and r["status"] == "ok"
                p = r["params"].get(name) if ok else None
                row += " " + _cell(p, m != "kalman_paper", 20)
            lines.append(row.rstrip())
        for m, r in recs.items():
            if r["status"] != "ok" and r.get("error"):
                lines += _wrap(f"{METHOD_LABELS.get(m, m)}: {r['status'].replace('_', ' ')}: "
                               f"{r['error']}", "  ", "    ")  # fmt: skip
    return lines


def run(
    args: argparse.Namespace, argv: list[str], run_references: RunReferences | None = None
) -> int:
    """The joint run of ``compare`` (see the module docstring); returns the exit code.
    ``run_references`` (:func:`inscal_fg.compare.run_references`) runs the Kalman references
    on each group; without it only the factor graph runs."""

    for attr, opt in UNSUPPORTED:
        if getattr(args, attr, None):
            raise InputError(
                f"{opt}: not supported with several sessions or an instrument column in this "
                "version; run without it (docs/joint.md)"
            )
    ins_auto = args.ins_model == "auto"
    if ins_auto:
        args.ins_model = "euler"

        for attr in ("params", "per_session", "shared"):  # either model's INS names
            items = _names(getattr(args, attr, None), "--" + attr.replace("_", "-"))
            if items:
                bases = [joint.split_label(i) for i in items]
                mapped = to_ins_model([b for b, _, _ in bases], "euler")
                setattr(args, attr, ",".join(
                    joint.make_label(m, inst, sess)
                    for m, (_, inst, sess) in zip(mapped, bases, strict=True)
                ))  # fmt: skip
    rw_auto = "auto" in [v.strip() for v in args.random_walk or []]
    args.random_walk = [v for v in args.random_walk or [] if v.strip() != "auto"]
    if args.session is None:
        raise InputError("several sessions: give every SESSION file")
    given = [args.session] + list(args.more_sessions or [])
    for i, a in enumerate(given):  # by identity: a hard or symbolic link is the same night
        for b in given[i + 1 :]:
            if a == b or (STDIN_NAME not in (a, b) and same_file(a, b)):
                raise InputError(
                    f"{b}: the same session file as {a} (given twice, or a link to it); give "
                    "each session once"
                )
    paths = [str(resolve(p)) for p in given]  # '-': standard input, named <stdin>
    check_options(args, len(paths))
    truth_files, given_truth = joint_truth_files(args, paths, truth_path_for)
    inputs = paths + [t for t in truth_files if t]
    inputs += [f for f in (args.prior_from, args.previous, getattr(args, "model", None)) if f]
    outs = writers.requested(args)  # every registered output (inscal_fg.writers)
    check_outputs(outs, inputs)
    if any(to_stdout(o) for o in outs.values()):  # that output is stdout: no table
        args.quiet = True
    protect(*inputs)
    digest = bool(args.save_calibration)  # the SHA-256 of the bytes read, for the calibration
    sessions = [read_input(p, args.format, args.azimuth_zero, args.sort, digest=digest)
                for p in paths]  # fmt: skip
    masks = []
    for m, s in enumerate(sessions):
        sessions[m], rec = masked_session(s, args, args.random_walk, rw_auto)
        masks.append(rec)
    for s in sessions:
        for w in s.warnings:  # printed once every input is accepted (guard.hold_warning)
            hold_warning(w)
        if s.n == 0:
            raise InputError(
                located(s.path, None, None, "no sightings", "give a session with data")
            )
    truths: list[dict | None] = []
    for t in truth_files:
        try:
            truths.append(load_truth(t) if t else None)  # the reader of one session's truth
        except (InputError, OSError, ValueError) as err:
            if given_truth:  # named by --truth: a bad file is an error, as in one session
                raise
            hold_warning(f"{err} -- not a truth file of this tool, ignored (--no-truth "
                         "silences this)")  # fmt: skip
            truths.append(None)
    tpoint = all(s.source_format == "tpoint" for s in sessions)
    held: dict[str, float] = {}
    if args.model:  # the file's terms for every instrument, its '=' terms held
        (model, held), qualified = model_from_file(args, sessions), []
    else:
        model, qualified = parse_params(args, tpoint)
    per_session = _names(args.per_session, "--per-session")
    shared = _names(args.shared, "--shared")
    for nm in per_session + shared:
        if not is_param(nm):
            raise InputError(
                located(
                    None,
                    None,
                    "--per-session/--shared",
                    f"{nm}: unknown",
                    "name a term of --params",
                )
            )
    priors = parse_priors(args.prior)
    random_walk: dict[str, float] = {}
    for item in args.random_walk or []:
        name, sep, q = item.partition("=")
        try:
            value = float(q)
        except ValueError:
            value = float("nan")
        if not sep or not name.strip() or not np.isfinite(value) or value <= 0:
            raise InputError(
                located(None, None, "--random-walk", f"{item!r}: not NAME=Q with Q > 0",
                        "e.g. --random-walk eps_n#2=0.05 (arcsec/sqrt(s)), or auto")
            )  # fmt: skip
        random_walk[name.strip()] = value
    if args.knot_s is not None and not (random_walk or rw_auto):
        raise InputError(located(None, None, "--knot-s", "given without --random-walk", "drop it"))
    from ..estimation.process import parse_process

    process = parse_process(getattr(args, "process", None) or [])
    for what, bad in (
        ("--random-walk", random_walk or rw_auto),
        ("--ins-model auto", ins_auto),
        ("--prior-from", args.prior_from),
    ):
        if process and bad:
            raise InputError(
                located(None, None, "--process", f"given with {what}",
                        "give one of the two (a term is a random walk or a process; choose the "
                        "INS model; --prior-from with --process is not supported yet)")
            )  # fmt: skip
    options = {
        "priors": priors,
        "per_session": per_session,
        "shared": shared,
        "qualified_params": qualified,
        "robust": args.robust,
        "trust_sigmas": bool(args.trust_sigmas),
        "weak_sigma_arcsec": float(args.weak_sigma_arcsec),
        "random_walk": random_walk,
        "knot_s": float(args.knot_s) if args.knot_s is not None else None,
        "prior_gaussian": None,
        "fixed": held,
        "process": process,
    }

    auto: dict[str, Any] = {}
    if ins_auto or rw_auto:  # chosen on the sessions alone (before any --prior-from)
        model = choose_auto(sessions, model, options, ins_auto, rw_auto, auto)
        per_session, shared = options["per_session"], options["shared"]
    command.refuse_instruments(args, sessions)
    selected = None
    if getattr(args, "selection_candidates", None) is not None:  # one term set for every night
        if qualified:
            raise InputError(
                located(
                    None,
                    None,
                    "--select-terms",
                    "with instrument-qualified --params",
                    "name the terms without @INSTRUMENT",
                )
            )
        model, selected = select_model(sessions, model, options, args)
        per_session, shared = options["per_session"], options["shared"]
    random_walk = options["random_walk"]
    over = joint_calibration.over_time(
        args,
        sessions,
        model,
        joint.plan_params(
            sessions, model, per_session=per_session, shared=shared, qualified_params=qualified
        ),
        random_walk,
    )
    release_warnings()  # the inputs are accepted: the reading's warnings, before the solve
    options["prior_gaussian"] = over["prior"]
    solved = options.pop("solved", None)  # --random-walk auto's last solve, when it is this one
    if (
        solved is not None
        and over["prior"] is None
        and solved[1:]
        == (
            random_walk,
            options["knot_s"],
        )
    ):
        est = solved[0]
    else:
        est = solve(sessions, model, options)
    refs = [m for m in joint_methods(args) if m in REFERENCES] if run_references else []
    groups = reference_groups(est, sessions, model, options) if refs else []
    if refs:
        assert run_references is not None
        run_reference_groups(groups, refs, run_references, est)
    health = [(g.health, g.session - 1, g.instrument) for g in groups if g.health is not None]
    checks = run_joint_checks(
        est, sessions, options, args.robust, references=health if refs else None
    )
    obj = build_json(
        est,
        command=["inscal_fg.compare"] + list(argv),
        model=model,
        robust=args.robust,
        paths=paths,
        truths=truths,
        truth_files=truth_files,
        per_session=per_session,
        shared=shared,
        reads=sessions,
    )
    for m in refs:  # beside the joint answer, in the table's order (docs/joint.md)
        obj["estimators"][m] = reference_entry(m, groups, len(paths))
    obj["model"]["random_walk"] = dict(random_walk)
    obj["model"]["knot_s"] = options["knot_s"] if random_walk else None
    if process:
        obj["model"]["process"] = {n: p.to_json() for n, p in process.items()}
    obj["model"]["auto"] = auto
    obj["checks"] = checks
    if selected is not None:
        obj["term_selection"] = selected
    if getattr(args, "cross_validate", False):
        obj["cross_validation"] = cross_validate(sessions, est, options, args)
    mount_numbers(obj, sessions, masks)
    for w in joint_calibration.finish(args, over, est, obj, sessions, paths, model):
        print(f"warning: {w}", file=sys.stderr)
    result = writers.RunResult(obj, args, est=est, sessions=sessions, paths=paths, model=model,
                               notes=over["notes"])  # fmt: skip
    writers.write_all(result)  # every output asked for, each by its one registered writer
    if not args.quiet:  # (quiet too when an output goes to standard output)
        sys.stdout.write(format_table(obj))
        if "term_selection" in obj or "cross_validation" in obj:
            from ..estimation.selection import format_lines

            sys.stdout.write(format_lines(obj))
        if getattr(args, "list_stars", False):
            from ..reporting.pointing import joint_star_rows, star_list_text

            rows = joint_star_rows(result.residual_table(), sessions, est.s0)
            sys.stdout.write("\n" + star_list_text(rows))
        if "previous" in obj:
            sys.stdout.write("\n" + format_previous(obj["previous"]))
    return strict_exit(checks, args)


def _per_session_names(model: Model, options: dict[str, Any]) -> list[str]:
    """The names a joint plan estimates once per session (labels.plan_params' rule): the INS
    terms unless shared, the others named by --per-session."""
    ins = INS_PARAMS[model.ins_model]
    return [
        n
        for n in model.params
        if (n in ins and n not in options["shared"])
        or (n not in ins and n in options["per_session"])
    ]


def select_model(
    sessions: list, model: Model, options: dict[str, Any], args: argparse.Namespace
) -> tuple[Model, dict[str, Any]]:
    """``--select-terms`` on several nights of one instrument: one term set for every night
    (the search of inscal_fg/estimation/selection.py on every session's kept sightings, the
    per-session terms one column per night), repeated on the sightings the chosen model's
    joint fit keeps until they are the ones searched on. Returns the chosen model (and
    narrows ``options``' per-session/shared lists to it) and the ``term_selection`` object."""
    from ..estimation import selection

    def kept_of(m: Model) -> list[np.ndarray]:
        opts = {
            **options,
            "per_session": [n for n in options["per_session"] if n in m.params],
            "shared": [n for n in options["shared"] if n in m.params],
        }
        return command.kept_by_fit(solve(sessions, m, opts), sessions)

    kept = kept_of(model)
    weak = float(args.weak_sigma_arcsec)
    passes = 0
    for passes in range(1, selection.MAX_PASSES + 1):  # noqa: B007 (reported)
        data = selection.run_data(
            sessions,
            kept,
            model.ins_model,
            options["fixed"],
            _per_session_names(model, options),
            k=args.cv_k,
        )
        names, block = selection.search_run(
            data, model.params, args.selection_candidates, k=args.cv_k, weak_sigma_arcsec=weak
        )
        chosen = Model(model.ins_model, tuple(names))
        again = kept_of(chosen)
        if all(np.array_equal(a, b) for a, b in zip(again, kept, strict=True)):
            break
        kept = again
    block["passes"] = passes
    block["rejected_rows"] = [
        int(r) for s, k in zip(sessions, kept, strict=True) for r in s.row[~k]
    ]
    block["rejected_sessions"] = [
        m + 1 for m, k in enumerate(kept) for _ in range(int(np.sum(~np.asarray(k, dtype=bool))))
    ]
    options["per_session"] = [n for n in options["per_session"] if n in names]
    options["shared"] = [n for n in options["shared"] if n in names]
    return chosen, block


def cross_validate(
    sessions: list, est: joint.JointEstimate, options: dict[str, Any], args: argparse.Namespace
) -> dict[str, Any]:
    """``--cross-validate`` of a joint run: the CV sky RMS of its model on the sightings the
    joint fit kept, from its estimate (the folds by star over every night)."""
    from ..estimation import selection

    model = est.plan.model
    data = selection.run_data(
        sessions,
        command.kept_by_fit(est, sessions),
        model.ins_model,
        options["fixed"],
        _per_session_names(model, options),
        k=args.cv_k,
    )
    x0 = dict(zip(est.names, (float(v) for v in est.x), strict=True))
    return selection.cross_validation_block(data, model.params, x0, k=args.cv_k)


def strict_exit(checks: dict[str, Any], args: argparse.Namespace) -> int:
    """The exit status of a joint run's checks (:func:`inscal_fg.command.strict_exit`), its
    warnings naming where each check failed (the text of ``checks["summary"]``)."""
    head, _, theirs = checks["summary"].partition("; references: FAILED ")
    text = head[len("checks: FAILED ") :] if head.startswith("checks: FAILED ") else head
    return command.strict_exit(checks, args, mine_text=text, refs_text=theirs or None)


def joint_truth_files(
    args: argparse.Namespace, paths: list[str], truth_path_for: Any
) -> tuple[list[str | None], bool]:
    """The truth file of each session: ``--truth`` given once per session, in session order
    (every one must exist), or else ``NAME.truth.json`` beside each session when it is there
    (none with ``--no-truth``). Returns (files, whether --truth named them)."""
    given = list(args.truth or [])
    if given:
        if len(given) != len(paths):
            raise InputError(
                located(None, None, "--truth", f"given {len(given)} time(s) for {len(paths)} "
                        "sessions", "give one truth file per session, in session order")
            )  # fmt: skip
        for t in given:
            if not os.path.isfile(t):
                raise InputError(located(t, None, None, "no such file", "check --truth"))
        return list(given), True
    out: list[str | None] = []
    for p in paths:
        if p == "<stdin>":  # no file beside standard input
            out.append(None)
            continue
        t = str(truth_path_for(p))
        out.append(t if os.path.isfile(t) and not args.no_truth else None)
    return out, False


__all__ = ["run", "wants_joint", "build_json", "format_table", "INS_PARAMS"]
