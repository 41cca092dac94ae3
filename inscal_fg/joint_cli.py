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
from typing import Any

import numpy as np

from . import __version__, joint, joint_calibration, writers
from .calibration import format_previous
from .checks import to_ins_model
from .command import STRICT_EXIT, check_outputs, read_input
from .errors import InputError, located
from .frames import ARCSEC, DEFAULT_PARAMS, INS_PARAMS, THEODOLITE_PARAMS, Model, is_param
from .guard import hold_warning, release_warnings
from .identifiability import WEAK_SIGMA_ARCSEC
from .joint import solve  # noqa: F401
from .joint_checks import choose_auto, run_joint_checks
from .outputs import protect, same_file, to_stdout
from .priors import parse_prior
from .report import (
    _wrap,
    combination_text,
    load_truth,
    session_span,
    tilt_derived,
    truth_path_for,
)
from .stdio import STDIN_NAME, resolve
from .tpoint import model_params, read_model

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


def check_options(args: argparse.Namespace, n_sessions: int) -> None:
    """Refuse, in one line naming the option, what a joint run cannot honour (an option is
    never silently ignored: tests/test_options.py walks them all): ``--methods`` naming a
    Kalman reference (a joint run solves the factor graph only), ``--per-session`` and
    ``--shared`` with one session file (they say which terms each session has of its own)."""
    if args.methods is not None:
        refs = [m.strip() for m in args.methods.split(",") if m.strip() not in ("", "factor_graph")]
        if refs:
            raise InputError(
                located(None, None, "--methods", f"{','.join(refs)} is not available for "
                        f"{JOINT_RUNS} yet: they solve the factor graph only",
                        "give --methods factor_graph or drop the option")
            )  # fmt: skip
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
    over the labels. ``params`` carries each label's ``value``, ``sigma`` and ``status`` of the
    joint ``parameters`` (null when undetermined) and ``determined``; ``derived`` the tilt
    magnitude and azimuth of each instrument's pair (``I@T1``, ``A_c_deg@T1``); the noise
    figures are the ``joint`` block's. No ``rejected_rows``: row numbers are per session
    (``sessions[].rejected_rows``)."""

    ident = est.identifiability
    weak = float(ident.get("weak_sigma_arcsec", WEAK_SIGMA_ARCSEC))
    out_params = {
        lab: {
            "value": rec["value"],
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
            if not det:  # as the labels: no value for what the data do not determine
                rec = {**rec, "value": None, "sigma": None}
            derived[key + suffix] = rec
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
        "details": {k: info[k] for k in ("dof", "n_used", "noise_level", "warnings") if k in info}
        | {"weak_sigma_arcsec": weak},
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
    lines += [
        f"Joint factor-graph solve: {jn['n_sessions']} session(s), "
        f"{len(jn['instruments']) or 1} instrument(s) "
        f"{'(' + ' '.join(jn['instruments']) + ')' if jn['instruments'] else ''}, "
        f"{obj['model']['ins_model']} INS model, names NAME@INSTRUMENT#SESSION",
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
                lines += _wrap(f"{nm}{' (' + where + ')' if where else ''}: {g['message']}",
                               "  ! ", "    ")  # fmt: skip
                if g.get("advice"):
                    lines += _wrap(f"advice: {g['advice']}", "    ", "      ")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """The joint run of ``compare`` (see the module docstring); returns the exit code."""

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
    }

    auto: dict[str, Any] = {}
    if ins_auto or rw_auto:  # chosen on the sessions alone (before any --prior-from)
        model = choose_auto(sessions, model, options, ins_auto, rw_auto, auto)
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
    checks = run_joint_checks(est, sessions, options, args.robust)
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
    obj["model"]["random_walk"] = dict(random_walk)
    obj["model"]["knot_s"] = options["knot_s"] if random_walk else None
    obj["model"]["auto"] = auto
    obj["checks"] = checks
    for w in joint_calibration.finish(args, over, est, obj, sessions, paths, model):
        print(f"warning: {w}", file=sys.stderr)
    result = writers.RunResult(obj, args, est=est, sessions=sessions, paths=paths, model=model,
                               notes=over["notes"])  # fmt: skip
    writers.write_all(result)  # every output asked for, each by its one registered writer
    if not args.quiet:  # (quiet too when an output goes to standard output)
        sys.stdout.write(format_table(obj))
        if "previous" in obj:
            sys.stdout.write("\n" + format_previous(obj["previous"]))
    if checks["failed_delivered"]:  # the joint answer's checks (no reference runs here)
        print(f"warning: model checks failed: {checks['summary'][len('checks: FAILED '):]}",
              file=sys.stderr)  # fmt: skip
        if args.strict or getattr(args, "strict_references", False):
            return STRICT_EXIT
    return 0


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
