"""The registry of model checks: every check is one entry, run by one orchestration in both
kinds of run (docs/architecture.md, "Checks: one registry"; docs/compare.md, "Model checks").

An entry (:class:`CheckEntry`) is a check's ``name`` (its key in the JSON's ``checks.items``),
its ``order`` there, a one-line ``doc`` naming the section that documents it, ``run``: the
function computing it on one fit (a :class:`Fit`: a single session's factor-graph fit, or one
(session, instrument) group of a joint run), and how a joint run gets and combines its
per-group results: ``grouped`` (default: ``run`` on each (session, instrument) group) and
``combine`` (default: :func:`aggregate`, failed where any group failed). The built-in checks
are registered at the end of this module; their grouped forms are the joint run's
(:class:`inscal_fg.joint_checks.JointRun`: its methods named after them call the grouped
functions of inscal_fg/diagnostics/joint_checks.py).

The orchestration (:func:`run_entries`) asks every entry in order for its groups (a single
run is the one-group case: one record, the whole run), then applies the cross-check advice
rules (:data:`ADVICE_RULES`, written once: e.g. a wrong INS model looks like drift) to the
groups, then builds the JSON: a single run's shape (:func:`inscal_fg.checks.checks_json`) or a
joint run's (:func:`joint_json`), whose verdict (judges, scope, ``failed_delivered``,
``failed_references``, the summary line) is :func:`inscal_fg.checks.verdict` in both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from ..estimation.results import METHOD_LABELS
from . import checks as ck
from . import sky_checks as sky
from .resonance import check_resonance

Group = tuple[ck.Check, "int | None", Any]
"""One group's record: the check, its session index (0-based; None: the whole run) and its
instrument (None: every instrument, or no instrument column)."""
Grouped = tuple["ck.Check | None", "list[Group] | None"]
"""A check's results over a run: the record of the whole run when there is one (the joint
noise level), and each group's (None: the check did not run, e.g. the references)."""


@dataclass
class Fit:
    """What a check's ``run`` reads of one fit: ``est`` (the estimate: a single run's factor
    graph :class:`inscal_fg.results.Estimate`, or the joint estimate), ``fr`` (its kept
    sightings' normalized residuals, :class:`inscal_fg.checks.FitResiduals`, at the fit's s0),
    ``robust`` (the kernel), ``where`` ((session index, instrument) of the group; (None, None)
    in a single run), ``results`` (the checks before this one on the same group, by name),
    ``run`` (the run: :class:`SingleRun`, or the joint run) and ``session`` (the group's
    sightings as a :class:`inscal_fg.session.Session`, made when asked for)."""

    est: Any
    fr: Any
    robust: str
    run: Any
    where: tuple[int | None, Any] = (None, None)
    results: dict[str, ck.Check] = field(default_factory=dict)
    make_session: Callable[[], Any] | None = None

    @cached_property
    def session(self) -> Any:
        return self.make_session() if self.make_session is not None else None


@dataclass(frozen=True)
class CheckEntry:
    """One check (module docstring). ``judges``: ``"fit"`` (the factor graph's estimate) or
    ``"references"`` (the Kalman references with innovation statistics in its ``statistic``:
    its failure counts for ``--strict-references``, not ``--strict``). ``needs_fit``: not
    applicable when the factor graph did not run (a single run's ``--methods ekf``).
    ``grouped(run, results) -> (top, groups)``: a joint run's per-group results when they are
    not ``run`` on each group (``results``: the earlier entries' :data:`Grouped` by name).
    ``combine(name, top, groups, n_sessions) -> (record, places)``: the item's record (without
    ``judges``/``scope``) and where it failed (``{session, instrument, methods}``)."""

    name: str
    order: float
    doc: str
    run: Callable[[Fit], ck.Check]
    grouped: Callable[[Any, dict[str, Grouped]], Grouped] | None = None
    combine: Callable[..., tuple[dict[str, Any], list[dict[str, Any]]]] | None = None
    judges: str = "fit"
    needs_fit: bool = True
    applies: Callable[[Any], bool] | None = None
    """Whether the check belongs to a run at all (None: every run); a run it does not apply to
    has no item of it (e.g. ``sky_structure``: fixed mounts only)."""
    in_time: bool = False
    """A test in time: not applicable on a session whose times are observation indices (a
    TPOINT file without sidereal times, :data:`inscal_fg.sky_checks.IN_TIME`)."""


CHECKS: dict[str, CheckEntry] = {}
"""The registry: every check by name (:func:`register`)."""


def register(entry: CheckEntry) -> CheckEntry:
    """Add ``entry`` to :data:`CHECKS` (replacing one of the same name)."""
    if entry.judges not in ("fit", "references"):
        raise ValueError(f"check {entry.name}: judges must be 'fit' or 'references'")
    CHECKS[entry.name] = entry
    if entry.judges == "references":
        ck.REFERENCE_CHECKS.add(entry.name)
    return entry


def entries() -> list[CheckEntry]:
    """The registered checks in their order (the JSON's ``checks.items`` order)."""
    return sorted(CHECKS.values(), key=lambda e: e.order)


# --------------------------------------------------------------------------------------------
# Cross-check advice: one check's failure explains another's
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AdviceRule:
    """When ``applies(target, source)`` on a group, ``prefix(source)`` goes before the target
    check's advice. The source is the group's own record of ``source`` (same session and
    instrument), else its session's record (instrument None), else the record of the whole run
    (the joint noise level)."""

    target: str
    source: str
    doc: str
    applies: Callable[[ck.Check, ck.Check], bool]
    prefix: Callable[[ck.Check], str]


ADVICE_RULES: list[AdviceRule] = [
    AdviceRule(
        "whiteness",
        "ins_model",
        "a wrong INS model looks like drift and structure: fix the model first",
        lambda t, s: t.failed and s.failed and "model_dependent" not in s.statistic,
        lambda s: (
            f"the INS model check fails too: rerun with --ins-model "
            f"{s.statistic['other_model']} first, then look at this check again; "
        ),
    ),
    AdviceRule(
        "resonance",
        "ins_model",
        "a wrong INS model leaves residuals at the roll period: fix the model first",
        lambda t, s: t.failed and s.failed and "model_dependent" not in s.statistic,
        lambda s: (
            f"the INS model check fails too: rerun with --ins-model "
            f"{s.statistic['other_model']} first, then look at this check again; "
        ),
    ),
    AdviceRule(
        "filter_health",
        "noise_level",
        "the filters use the sigma columns the noise check finds too small: fix them first",
        lambda t, s: (
            t.failed and not t.details.get("diverged") and s.failed and "s0" in s.statistic
        ),
        lambda s: (
            f"the filters use the session's sigma columns, which the noise-level check "
            f"finds {s.statistic['s0']:.2f} times too small: fix them first; "
        ),
    ),
]
"""The cross-check advice, applied in both kinds of run (:func:`apply_advice`)."""


def apply_advice(results: dict[str, Grouped], rules: list[AdviceRule] | None = None) -> None:
    """Each rule on each group of its target check (module docstring)."""
    for rule in ADVICE_RULES if rules is None else rules:
        if rule.target not in results or rule.source not in results:
            continue
        top, sources = results[rule.source]
        at = {(m, i): c for c, m, i in sources or []}
        for c, m, i in results[rule.target][1] or []:
            # the group's own record, else its session's (a joint INS model check is per
            # session, the resonance check per session and instrument), else the run's
            for s in (at.get((m, i)), at.get((m, None)) if i is not None else None, top):
                if c is not None and s is not None and rule.applies(c, s):
                    c.advice = rule.prefix(s) + (c.advice or "")
                    break


# --------------------------------------------------------------------------------------------
# The orchestration
# --------------------------------------------------------------------------------------------
def run_entries(run: Any, checks: list[CheckEntry] | None = None) -> dict[str, Grouped]:
    """Every entry's results on ``run`` (in order: a check may read the earlier ones'), the
    advice rules applied. ``run`` has ``groups_of(entry, results) -> Grouped``."""
    results: dict[str, Grouped] = {}
    todo = entries() if checks is None else checks
    ck.REFERENCE_CHECKS.update(e.name for e in todo if e.judges == "references")  # one rule
    for entry in todo:
        if entry.applies is not None and not entry.applies(run):
            continue
        top, groups = run.groups_of(entry, results)
        if entry.in_time and groups is not None:
            groups = [
                (sky.not_in_time(entry.name) if run.sessions[m or 0].index_times else c, m, i)
                for c, m, i in groups
            ]
        results[entry.name] = (top, groups)
    apply_advice(results)
    return results


class SingleRun:
    """A single session's run (a :class:`inscal_fg.report.Comparison` ``comp``): one group, the
    whole run, fitted by the factor graph (``comp.reference``)."""

    def __init__(self, comp: Any):
        self.comp = comp
        self.sessions = [comp.session]
        self.est = comp.reference
        self.fr = ck.fit_residuals(comp.session, self.est) if self.est is not None else None

    def groups_of(self, entry: CheckEntry, results: dict[str, Grouped]) -> Grouped:
        if entry.needs_fit and self.est is None:
            c = ck.Check(entry.name, "not_applicable", message="the factor graph did not run")
        else:
            fit = Fit(
                self.est,
                self.fr,
                self.comp.robust,
                self,
                results=results_at(results, None, None),
                make_session=lambda: self.comp.session,
            )
            c = entry.run(fit)
        return None, [(c, None, None)]


def run_checks(comp: Any, run: SingleRun | None = None) -> list[ck.Check]:
    """Every registered check on a single compare run (a :class:`inscal_fg.report.Comparison`),
    in order: the one-group case of :func:`run_entries` (its JSON:
    :func:`inscal_fg.checks.checks_json`). ``run``: the run's :class:`SingleRun` when the caller
    reads its residuals after the checks (compare's consider covariance)."""
    run = SingleRun(comp) if run is None else run
    return [groups[0][0] for _, groups in run_entries(run).values() if groups]


def results_at(results: dict[str, Grouped], m: int | None, g: Any) -> dict[str, ck.Check]:
    """The earlier checks' records of group (m, g), by name: its own, else its session's
    (m, None), else the whole run's."""
    out = {}
    for name, (top, groups) in results.items():
        at = {(mm, gg): c for c, mm, gg in groups or []}
        c = at.get((m, g), at.get((m, None), top))
        if c is not None:
            out[name] = c
    return out


# --------------------------------------------------------------------------------------------
# A joint run's items: the groups combined
# --------------------------------------------------------------------------------------------
def group_record(check: ck.Check, m: int | None, inst: Any) -> dict[str, Any]:
    """One group's record in an item's ``groups``."""
    return {"session": None if m is None else m + 1, "instrument": inst, **check.as_dict()}


def aggregate(name: str, groups: list[Group], n_sessions: int, top: ck.Check | None = None):
    """One check's record over its groups: failed where any group failed (the message names
    them), not applicable where all are, else passed (``top``, the whole run's record, when
    given); returns (record :class:`inscal_fg.checks.Check`, the groups' records, the places
    it failed ``{session, instrument, methods}``)."""
    recs = [group_record(c, m, i) for c, m, i in groups]
    failed = [(c, m, i) for c, m, i in groups if c.failed]
    if top is not None:
        base = top
    elif failed:
        c0 = failed[0][0]
        base = ck.Check(
            name,
            "failed",
            {"groups_tested": len(groups), "groups_failed": len(failed)},
            c0.threshold,
            "; ".join(f"{ck.place_text(m + 1, i, n_sessions)}: {c.message}" for c, m, i in failed),
            c0.advice,
        )
    elif groups and all(c.status == "not_applicable" for c, _, _ in groups):
        base = ck.Check(name, "not_applicable", message=groups[0][0].message)
    else:
        ok = [c for c, _, _ in groups if c.status == "passed"]
        base = ck.Check(
            name,
            "passed",
            {"groups_tested": len(groups), "groups_failed": 0},
            ok[0].threshold if ok else {},
            f"passed in every session and instrument ({len(groups)} tested)",
        )
    places = [
        {"session": None if m is None else m + 1, "instrument": i, "methods": ck.failed_methods(c)}
        for c, m, i in failed
    ]
    if top is not None and top.failed and not places:
        places = [{"session": None, "instrument": None, "methods": ck.failed_methods(top)}]
    return base, recs, places


def combine_groups(name: str, top: ck.Check | None, groups: list[Group] | None, n: int):
    """The default ``combine``: :func:`aggregate`'s record with ``session``/``instrument`` null
    (the record is over the whole run) and the groups' records."""
    base, recs, places = aggregate(name, groups or [], n, top)
    return {**base.as_dict(), "session": None, "instrument": None, "groups": recs}, places


def combine_health(name: str, top: ck.Check | None, groups: list[Group] | None, n: int):
    """``filter_health``'s ``combine``: each group's check of its Kalman references aggregated
    as the other checks are, with the filters that ``diverged``, the groups' ``notes`` and the
    ``failed_methods`` (those found wanting); not applicable when the references did not run
    (``groups`` None) or none has innovation statistics."""
    if groups is None:
        check = ck.Check(
            name,
            "not_applicable",
            {},
            {},
            "the filter-health check tests the innovations (NIS) of the Kalman references (the "
            "paper's filter and the EKF), which did not run (--methods leaves them out); the "
            "factor graph's fit is tested by the other checks",
        )
        return {**check.as_dict(), "diverged": [], "notes": [], "session": None,
                "instrument": None, "groups": [], "failed_methods": []}, []  # fmt: skip
    groups = [(c, m, i) for c, m, i in groups if c is not None]
    base, recs, places = aggregate(name, groups, n)
    if groups and all(c.status == "not_applicable" for c, _, _ in groups):
        base = ck.Check(name, "not_applicable", message=groups[0][0].message)
    elif not groups:
        base = ck.Check(name, "not_applicable", message="no filter with innovation statistics ran")
    wanting = {m for c, _, _ in groups for m in ck.failed_methods(c)}
    rec = {
        **base.as_dict(),
        "diverged": sorted({m for c, _, _ in groups for m in c.details.get("diverged", [])}),
        "notes": [
            f"{ck.place_text(m + 1, i, n)}: {t}"
            for c, m, i in groups
            for t in c.details.get("notes", [])
        ],
        "session": None,
        "instrument": None,
        "groups": recs,
        "failed_methods": [m for m in METHOD_LABELS if m in wanting],
    }
    return rec, places


def item_judges(entry: CheckEntry, status: str, checks: list[ck.Check]) -> list[str]:
    """The estimates a joint item tests: the factor graph's (none when not applicable), or
    for a check of the references, every filter one of its groups tested."""
    if entry.name not in ck.REFERENCE_CHECKS:  # as checks.judged_methods in a single run
        return [] if status == "not_applicable" else ["factor_graph"]
    tested = {m for c in checks for m in ck.judged_methods(c)}
    return [n for n in METHOD_LABELS if n in tested] + sorted(tested - set(METHOD_LABELS))


def joint_json(results: dict[str, Grouped], n_sessions: int) -> dict[str, Any]:
    """A joint run's ``checks`` (docs/joint.md, "Model checks in a joint run"): each entry's
    groups combined into its item, the verdict of :func:`inscal_fg.checks.verdict` with the
    places each check failed."""
    delivered = "factor_graph"  # the joint answer is the estimate the run delivers
    items: dict[str, Any] = {}
    records = []
    for entry in [CHECKS[n] for n in results]:
        top, groups = results[entry.name]
        rec, places = (entry.combine or combine_groups)(entry.name, top, groups, n_sessions)
        judges = item_judges(entry, rec["status"], [c for c, _, _ in groups or []])
        rec.update(judges=judges, scope=ck.scope_of(judges, delivered))
        items[entry.name] = rec
        records.append((entry.name, rec["status"], places))
    v = ck.verdict(records, delivered, n_sessions)
    return {
        "all_passed": not v["failed"],
        "failed": v["failed"],
        "failed_at": v["failed_at"],
        "summary": v["summary"],
        "items": items,
        "delivered": delivered,
        "failed_delivered": v["failed_delivered"],
        "failed_references": v["failed_references"],
        "failed_references_at": v["failed_references_at"],
    }


# --------------------------------------------------------------------------------------------
# The checks (docs/compare.md, "Model checks"; docs/joint.md, "Model checks in a joint run")
# --------------------------------------------------------------------------------------------
# ``run``: on one fit (a single run's; the functions of inscal_fg/diagnostics/checks.py).
# ``grouped``: a joint run's per-group form (inscal_fg/diagnostics/joint_checks.py, through
# its JointRun's method of the same name). A new check whose joint form is "the same test on
# each (session, instrument) group" needs only ``run``.
def _noise(fit: Fit) -> ck.Check:
    return ck.check_noise(fit.session, fit.est)


def _whiteness(fit: Fit) -> ck.Check:  # the latency test is carried in the whiteness check
    wh = ck.check_whiteness(fit.fr, fit.est.model, fit.run.comp.random_walk)
    ck.merge_latency(wh, ck.check_latency(fit.session, fit.fr, fit.est.model))
    return wh


def _ins_model(fit: Fit) -> ck.Check:
    drifting = bool(fit.results["whiteness"].details.get("drifting"))
    c = ck.check_ins_model(fit.session, fit.est, fit.run.comp.priors, drifting, fr=fit.fr)
    return sky.fixed_ins(c, fit.session.mount)


def _ins_model_grouped(run: Any, results: dict[str, Grouped]) -> Grouped:
    top, groups = run.ins_model(results)
    return top, [(sky.fixed_ins(c, run.sessions[m].mount), m, i) for c, m, i in groups or []]


def _sky(fit: Fit) -> ck.Check:
    m = fit.where[0]
    if m is None:
        return sky.check_sky(fit.session, fit.fr, fit.est.model.params)
    if fit.est.series:
        return ck.Check(sky.NAME, "not_applicable", message="a time-varying fit")
    view = fit.run.views[m]  # fit.fr indexes the view's session (joint_checks._fr)
    return sky.check_sky(view.session, fit.fr, list(view.labels))


def _resonance(fit: Fit) -> ck.Check:  # dynamic deck flexure (docs/drift.md)
    wh = fit.results.get("whiteness")
    latency = bool(wh is not None and (wh.details.get("latency") or {}).get("status") == "failed")
    model = fit.est.plan.model if hasattr(fit.est, "plan") else fit.est.model  # joint: its plan's
    return check_resonance(fit.fr, tuple(model.params), latency)


def _any_ship(run: Any) -> bool:
    return any(s.mount != "fixed" for s in run.sessions)


def _any_fixed(run: Any) -> bool:
    return any(s.mount == "fixed" for s in run.sessions)


def _filters(fit: Fit) -> ck.Check:
    return ck.check_filters(fit.run.comp.runs)


def _outliers(fit: Fit) -> ck.Check:
    return ck.check_outliers(fit.fr, fit.robust)


def _passes(fit: Fit) -> ck.Check:
    wh = fit.results.get("whiteness")
    return ck.check_passes(fit.fr, drifting=bool(wh and wh.details.get("drifting")))


DOCS = "docs/compare.md#model-checks; joint run: docs/joint.md#model-checks-in-a-joint-run"
for _entry in (
    CheckEntry("noise_level", 10, f"s0 against its chi-square interval ({DOCS})", _noise,
               grouped=lambda run, res: run.noise_level(res)),
    CheckEntry("whiteness", 20, f"latency, lag-1 autocorrelation, drift across passes ({DOCS})",
               _whiteness, grouped=lambda run, res: run.whiteness(res), in_time=True),
    CheckEntry("ins_model", 30, f"the other INS model on the same sightings ({DOCS})",
               _ins_model, grouped=_ins_model_grouped),
    CheckEntry("filter_health", 40, f"the Kalman references' NIS and movement ({DOCS})",
               _filters, grouped=lambda run, res: run.filter_health(res),
               combine=combine_health, judges="references", needs_fit=False),
    CheckEntry("outliers", 50, f"kept sightings beyond the Bonferroni bound ({DOCS})",
               _outliers, grouped=lambda run, res: run.outliers(res)),
    CheckEntry("passes", 60, f"a mean offset of one pass ({DOCS})", _passes,
               grouped=lambda run, res: run.passes(res), in_time=True),
    CheckEntry("resonance", 65, "a deck mode in the residuals: dynamic flexure (docs/compare"
               ".md#model-checks; docs/drift.md#gauss-markov-processes-dynamic-deck-flexure-"
               "issue-23)",
               _resonance, applies=_any_ship, in_time=True),
    CheckEntry("sky_structure", 70, "a fixed mount's residuals against low-harmonic TPOINT "
               "terms (docs/compare.md#model-checks; docs/stars_and_tpoint.md#4-fixed-mounts)",
               _sky, applies=_any_fixed),
):  # fmt: skip
    register(_entry)
