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
from typing import Any

import numpy as np

from ..calfile import joint_calibration
from ..calfile.calibration import format_previous
from ..diagnostics.checks import to_ins_model
from ..diagnostics.joint_checks import choose_auto, instruments_of, run_joint_checks
from ..estimation import joint
from ..estimation.joint import solve  # noqa: F401
from ..inputs.masks import joint_header_count_warning
from ..inputs.stdio import STDIN_NAME, resolve
from ..inputs.tpoint import model_params, read_model
from ..model.frames import DEFAULT_PARAMS, INS_PARAMS, THEODOLITE_PARAMS, Model, is_param
from ..model.priors import parse_prior
from ..plumbing.errors import InputError, located
from ..plumbing.guard import hold_warning, release_warnings
from ..plumbing.outputs import protect, same_file, to_stdout
from ..reporting import writers
from ..reporting.report import METHOD_ORDER, MethodRun, load_truth, truth_path_for
from ..reporting.result_object import (  # noqa: F401 (truth_table: re-exported)
    ReferenceGroup,
    build_joint_json,
    consider_json,
    truth_table,
)
from ..reporting.result_object import build_joint_json as build_json  # noqa: F401
from ..reporting.table import REFERENCES, format_table, reference_lines  # noqa: F401
from . import command
from .command import check_consider, check_outputs, masked_session, parse_consider, read_input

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


# --------------------------------------------------------------------------------------------
# The Kalman references on each (session, instrument) group (docs/joint.md)
# --------------------------------------------------------------------------------------------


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
    group's ``runs``, ``health`` (its filter-health check) and ``rejected`` (the rows the joint
    factor graph rejected; the result object's entries of the group are the reporting
    layer's, :func:`inscal_fg.result_object.group_entries`)."""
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
    consider = parse_consider(getattr(args, "consider", None))
    if isinstance(consider, dict) and (args.random_walk or args.process):
        raise InputError(
            located(None, None, "--consider", "stated walks with --random-walk or --process",
                    "the fit models its drift there; drop one of them")
        )  # fmt: skip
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
    tpoint = all(s.mount == "fixed" for s in sessions)  # the mount's terms by default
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

    process = parse_process(getattr(args, "process", None) or [], allow_auto=True)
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
    if any(spec.auto for spec in process.values()):  # --process NAME=gm2:auto
        from ..diagnostics.process_auto import auto_joint

        constant = solve(sessions, model, {**options, "process": {}})
        process, auto["process"] = auto_joint(constant, sessions, process)
        options["process"] = process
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
    check_consider(consider, model, sessions)
    checks = run_joint_checks(
        est, sessions, options, args.robust, references=health if refs else None,
        consider=consider,
    )  # fmt: skip
    obj = build_joint_json(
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
        groups=groups,
        references=refs,
        random_walk=random_walk,
        knot_s=options["knot_s"],
        process=process,
        auto=auto,
        checks=checks,
        masks=masks,
        consider=consider_json(est.consider),
    )
    if selected is not None:
        obj["term_selection"] = selected
    if getattr(args, "cross_validate", False):
        obj["cross_validation"] = cross_validate(sessions, est, options, args)
    model_count_warning(args, sessions, est)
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


def model_count_warning(args: argparse.Namespace, sessions: list, est: Any) -> None:
    """``--model FILE.mod`` whose header counts a number of stars that is neither one session's
    records used by the fit nor all of them: one warning naming the counts, as a single run's
    (:func:`inscal_fg.compare.model_count_warning`; issue 24)."""
    if not args.model or est.kept is None:
        return
    n_header = read_model(args.model).n_obs
    if n_header is None:
        return
    o = est.plan.offsets
    used = [int(np.count_nonzero(est.kept[a:b])) for a, b in zip(o[:-1], o[1:], strict=True)]
    text = joint_header_count_warning(str(args.model), n_header, [s.n for s in sessions], used)
    if text:
        print(f"warning: {text}", file=sys.stderr)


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
