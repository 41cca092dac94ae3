"""The result object of every run: one builder, of which a single session is the one-group case.

``compare``'s ``--json`` object, the input of the table (:mod:`inscal_fg.table`), the HTML
report and every other writer, is built here, once, for both kinds of run: a single session
(:func:`build_json`, from a :class:`Comparison`) and a joint run of several sessions and/or
instruments (:func:`build_joint_json`, from a :class:`inscal_fg.joint.JointEstimate` and the
Kalman references of its (session, instrument) groups, :class:`ReferenceGroup`). Each of the two
only gathers its numbers -- each label's value, sigma and status (:class:`LabelRow`), each
session's figures (:class:`SessionPart`), the ``estimators`` entries, the identifiability, the
checks -- and hands them to :func:`build_result`, which writes what every run has once: the
per-label ``parameters`` records (:func:`parameter_record`: value, sigma, status, name,
instrument, session, unit, truth, error, random_walk, process), the ``sessions`` list
(:func:`session_entry`), the ``model`` block (:func:`model_block`), ``estimators``,
``identifiability`` (:func:`identifiability_block`), ``checks``. What is genuinely one kind's
stays a named block: a single run's ``session`` (:func:`session_block`), name-keyed
``estimators.<method>.params``, ``tpoint_terms`` and ``truth``; a joint run's ``joint``
(:func:`joint_block`) and its references' ``groups``. The keys: inscal_fg/data/
result.schema.json, docs/compare.md and docs/joint.md.

Values are written in arcseconds (``A_c`` in degrees, ``latency`` in ms), radians inside;
nothing here estimates anything.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from .. import __version__
from ..estimation.results import Estimate, fixed_of, kept_mask, per_sighting_x, sky_residuals
from ..inputs.session import Session
from ..model.frames import ARCSEC, PARAM_UNITS, Model, tilt_polar
from ..model.identifiability import WEAK_SIGMA_ARCSEC, status_of
from ..model.terms import is_term, lookup, tpoint_sign
from ..plumbing.outputs import _jsonable

METHOD_ORDER: tuple[str, ...] = ("factor_graph", "kalman_paper", "ekf")
DETAIL_KEYS = (
    "noise",  # factor graph
    "sigma_sky_arcsec",
    "robust",
    "dof",
    "n_used",
    "knot_s",
    "n_knots",
    "noise_level",  # factor graph / drift: s0, its dof and chi-square test, whether applied
    "weak_sigma_arcsec",
    "warm_start",  # factor graph, large sessions: the subsample the solve started from
    "process",  # factor graph with --process: each process term's settings, constant, track
    "process_note",  # the filters with --process: they fit constants
    "sigma_source",  # EKF
    "noise_sigma_arcsec",
    "mean_nis",
    "mean_nis_last_half",
    "dSa_arcsec",  # paper pipeline: the level offsets of section 2.3 and their direction
    "dPs_arcsec",
    "level_tilt_arcsec",
    "level_tilt_azimuth_deg",
    "warnings",
)
"""Keys of an estimator's ``Estimate.info`` copied into the JSON's ``details`` when present."""


# --------------------------------------------------------------------------------------------
# Containers
# --------------------------------------------------------------------------------------------
@dataclass
class MethodRun:
    """One estimator's run: its :class:`Estimate`, or the reason it gave none.

    ``status`` is ``"ok"``, ``"diverged"`` (a filter the model checks found diverged: its
    numbers are kept in the JSON but not shown as an answer), ``"failed"`` (the method raised
    an estimation error) or
    ``"not_applicable"`` (the method cannot estimate this parameter set, e.g. the paper's INS
    pipeline on a static mount); ``time_s`` is the wall-clock time of the call.
    """

    name: str
    estimate: Estimate | None = None
    status: str = "ok"
    error: str | None = None
    time_s: float = 0.0


@dataclass
class Comparison:
    """Everything one ``compare`` run produced, the input of every report here."""

    session: Session
    model: Model
    runs: dict[str, MethodRun]
    session_file: str | None = None
    bundled: bool = False
    robust: str = "huber"
    priors: dict[str, tuple[float, float]] = field(default_factory=dict)
    random_walk: dict[str, float] = field(default_factory=dict)
    knot_s: float | None = None
    process: dict[str, Any] = field(default_factory=dict)
    """``--process``: {NAME: :class:`inscal_fg.process.ProcessSpec`}."""
    truth: dict[str, Any] | None = None
    truth_file: str | None = None
    command: list[str] = field(default_factory=list)
    azimuth_zero: str = "north"
    checks: list[Any] | None = None
    """The model checks (:func:`inscal_fg.check_registry.run_checks`), None when not run."""
    auto: dict[str, Any] = field(default_factory=dict)
    """What ``--ins-model auto`` / ``--random-walk auto`` chose (the JSON's ``model.auto``)."""
    delivered: str | None = None
    """The method of the estimate the run delivers (:attr:`primary_method` before the checks
    marked a filter diverged): its checks decide ``--strict``."""
    consider: dict[str, Any] | None = None
    """The consider covariance's record (:func:`inscal_fg.consider.deliver`, the JSON's
    ``model.consider``); None: not made (the factor graph did not run)."""
    masks: dict[str, Any] | None = None
    """The record masks of the session (``--mask``, ``--unmask``, a TPOINT file's own ``;``
    records: :func:`inscal_fg.command.masked_session`); with them the JSON writes ``mount``
    and ``masks`` (:func:`mount_numbers`)."""

    def ok_runs(self) -> dict[str, MethodRun]:
        return {k: r for k, r in self.runs.items() if r.status == "ok" and r.estimate is not None}

    @property
    def reference(self) -> Estimate | None:
        """The factor graph's estimate (its rejections and weights define the kept sightings)."""
        run = self.runs.get("factor_graph")
        return run.estimate if run is not None and run.status == "ok" else None

    @property
    def primary_method(self) -> str | None:
        """The method of :attr:`primary` (None when no method produced an estimate)."""
        if self.reference is not None:
            return "factor_graph"
        return next(iter(self.ok_runs()), None)

    @property
    def primary(self) -> Estimate | None:
        """The estimate the residual CSV and figure show: the factor graph's, else the first
        method that produced one."""
        if self.reference is not None:
            return self.reference
        ok = self.ok_runs()
        return next(iter(ok.values())).estimate if ok else None


# --------------------------------------------------------------------------------------------
# Truth
# --------------------------------------------------------------------------------------------
def truth_value(
    truth: dict[str, Any] | None, model: Model, name: str, t_s: float | None = None
) -> float | None:
    """The true value (arcsec) of ``name``, None unless the truth uses the same INS model for
    INS terms. With ``t_s`` and a true track of the parameter (``truth["series"][name]``,
    ``{"t_s": [...], "value": [...]}``), the track's value at that time (linear interpolation,
    as the simulator made it); else ``truth["params"][name]`` (for a drifting parameter the
    simulator's mean over the sightings: what a constant fit should find)."""
    if truth is None or name not in truth.get("params", {}):
        return None
    ins_names = ("droll", "dpitch", "dheading", "eps_n", "eps_e", "eps_d")
    if name in ins_names and truth.get("ins_model", model.ins_model) != model.ins_model:
        return None
    track = (truth.get("series") or {}).get(name)
    if t_s is not None and track:
        return float(np.interp(t_s, track["t_s"], track["value"]))
    return float(truth["params"][name])


# --------------------------------------------------------------------------------------------
# Residuals
# --------------------------------------------------------------------------------------------
def rms_arcsec(r: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """Root mean square (arcsec) over both components of the selected sky residuals."""
    if mask is not None:
        r = r[mask]
    if r.size == 0:
        return None
    return float(np.sqrt(np.mean(r * r)) / ARCSEC)


# --------------------------------------------------------------------------------------------
# Numbers per method
# --------------------------------------------------------------------------------------------
def _tilt_derived(est: Estimate) -> dict[str, dict[str, float | None]] | None:
    """Derived tilt magnitude I (arcsec) and its deck azimuth A_c (deg), with sigmas from the
    covariance of (tilt_bow, tilt_stbd) by first-order propagation."""
    p = est.model.params
    if "tilt_bow" not in p or "tilt_stbd" not in p:
        return None
    i, j = est.model.index("tilt_bow"), est.model.index("tilt_stbd")
    det = est.determined is None or bool(est.determined[i] and est.determined[j])
    C = None if est.cov is None else np.asarray(est.cov)[np.ix_([i, j], [i, j])]
    return tilt_derived(float(est.x[i]), float(est.x[j]), C, det, est.weak_sigma_arcsec)


def tilt_derived(
    tb: float, ts: float, C: np.ndarray | None, det: bool, weak_sigma_arcsec: float
) -> dict[str, dict[str, float | None]]:
    """``{"I": {value, sigma, determined, status}, "A_c_deg": {...}}`` of one tilt pair
    (``tb``, ``ts`` rad, ``C`` their 2x2 covariance rad^2 or None, ``det`` whether both are
    determined): the magnitude and its deck azimuth, sigmas by first-order propagation."""
    mag, az = tilt_polar(tb, ts)
    s_mag = s_az = None
    if C is not None and det:
        C = np.asarray(C, dtype=float)
        if mag > 0 and np.all(np.isfinite(C)):
            g_mag = np.array([tb, ts]) / mag  # dI/d(tb, ts)
            g_az = np.array([-ts, tb]) / mag**2  # dA_c/d(tb, ts)
            s_mag = float(np.sqrt(max(g_mag @ C @ g_mag, 0.0)) / ARCSEC)
            s_az = float(np.degrees(np.sqrt(max(g_az @ C @ g_az, 0.0))))
    status = status_of(det, s_mag, weak_sigma_arcsec)  # A_c follows the tilt's magnitude
    return {
        "I": {"value": mag / ARCSEC, "sigma": s_mag, "determined": det, "status": status},
        "A_c_deg": {
            "value": float(np.degrees(az)),
            "sigma": s_az,
            "determined": det,
            "status": status,
        },
    }


def method_numbers(comp: Comparison, run: MethodRun) -> dict[str, Any]:
    """The JSON entry ``estimators.<method>`` of one run (see docs/compare.md)."""
    out: dict[str, Any] = {
        "status": run.status,
        "error": run.error,
        "method": None if run.estimate is None else run.estimate.method,
        "params": {},
        "derived": {},
        "rms_arcsec": None,
        "rms_all_arcsec": None,
        "rms_before_arcsec": None,
        "sky_rms_arcsec": None,
        "s0": None,
        "iterations": None,
        "time_s": run.time_s,
        "rejected_rows": [],
        "series": {},
        "details": {},
    }
    est = run.estimate
    if run.status not in ("ok", "diverged") or est is None:
        return out  # a diverged filter's numbers stay in the JSON, marked by its status
    mask = kept_mask(comp.session, comp.reference)
    fixed = fixed_of(est)
    x_after = per_sighting_x(est, comp.session.t_s)
    fm = getattr(est, "final_model", None)  # the solve's own residuals (factors.FinalModel)
    if fm is not None and np.ndim(x_after) == 1 and fm.serves(comp.session, x_after, fixed):
        r_after = fm.residuals()
    else:
        r_after = sky_residuals(comp.session, est.model, x_after, fixed)
    if fm is not None and not fm.fixed and fm.row is comp.session.row and not np.any(fm.x_start):
        r_before = fm.r_start  # at zero, nothing held: what sky_residuals(..., None) gives
    else:
        r_before = sky_residuals(comp.session, est.model, None)
    out["params"] = est.params_arcsec()  # value, sigma, status (the three-way rule)
    for j, name in enumerate(est.model.params):
        det = True if est.determined is None else bool(est.determined[j])
        out["params"][name]["determined"] = det  # kept for compatibility: status != undetermined
    out["derived"] = _tilt_derived(est) or {}
    out["rms_arcsec"] = rms_arcsec(r_after, mask)
    out["rms_all_arcsec"] = rms_arcsec(r_after)
    out["rms_before_arcsec"] = rms_arcsec(r_before, mask)
    kept_r = r_after[mask]
    out["sky_rms_arcsec"] = (
        float(np.sqrt(np.sum(kept_r**2) / kept_r.shape[0]) / ARCSEC) if kept_r.size else None
    )
    out["s0"] = est.s0
    out["iterations"] = int(est.iterations)
    out["rejected_rows"] = [int(v) for v in est.rejected_rows]
    out["series"] = est.series or {}
    info = est.info or {}
    out["details"] = {k: info[k] for k in DETAIL_KEYS if k in info}
    return out


def truth_reference(comp: Comparison) -> dict[str, float]:
    """The true value each method's estimate is compared with (arcsec): for a parameter
    declared a random walk, the true track at the last sighting (where ``x`` of a smoother or
    filter is); otherwise the truth file's ``params``."""
    out: dict[str, float] = {}
    t_end = float(np.max(comp.session.t_s)) if comp.session.n else None
    for p in comp.model.params:
        v = truth_value(comp.truth, comp.model, p, t_end if p in comp.random_walk else None)
        if v is not None:
            out[p] = v
    if "tilt_bow" in out and "tilt_stbd" in out:  # the derived tilt, as the table shows it
        mag, az = tilt_polar(out["tilt_bow"] * ARCSEC, out["tilt_stbd"] * ARCSEC)
        out["I"] = mag / ARCSEC
        out["A_c_deg"] = float(np.degrees(az))
    return out


def truth_errors(comp: Comparison) -> dict[str, dict[str, float]]:
    """``{method: {NAME: estimate - truth (arcsec)}}`` against :func:`truth_reference`."""
    ref = truth_reference(comp)
    out: dict[str, dict[str, float]] = {}
    for name, run in comp.ok_runs().items():
        est = run.estimate
        assert est is not None
        errs = {
            p: float(est.x[j] / ARCSEC) - ref[p] for j, p in enumerate(est.model.params) if p in ref
        }
        derived = _tilt_derived(est)
        if derived and "I" in ref:
            errs["I"] = derived["I"]["value"] - ref["I"]
            errs["A_c_deg"] = (derived["A_c_deg"]["value"] - ref["A_c_deg"] + 180.0) % 360.0 - 180.0
        out[name] = errs
    return out


def track_rms_errors(comp: Comparison) -> dict[str, dict[str, dict[str, float | None]]]:
    """``{method: {NAME: {"all", "second_half"}}}``: RMS over the sightings (all of them, and
    those of the second half of the session's time span, after a filter's start-up) of
    (estimate - truth), arcsec, for every random-walk parameter with a true track: the
    method's value at each sighting
    (:func:`per_sighting_x`: a smoother's knots interpolated, a filter's value at that
    sighting, start-up included; a method without a track is held at its constant) against the
    true track there."""
    out: dict[str, dict[str, float]] = {}
    if comp.truth is None or not comp.session.n:
        return out
    t = comp.session.t_s
    for name, run in comp.ok_runs().items():
        est = run.estimate
        assert est is not None
        x = np.broadcast_to(per_sighting_x(est, t), (t.size, est.model.k))
        errs = {}
        for j, p in enumerate(est.model.params):
            track = (comp.truth.get("series") or {}).get(p)
            if (
                p not in comp.random_walk
                or not track
                or truth_value(comp.truth, est.model, p) is None
            ):
                continue
            true = np.interp(t, np.asarray(track["t_s"], float), np.asarray(track["value"], float))
            e2 = (x[:, j] / ARCSEC - true) ** 2
            late = t >= 0.5 * (t.min() + t.max())
            errs[p] = {
                "all": float(np.sqrt(np.mean(e2))),
                "second_half": float(np.sqrt(np.mean(e2[late]))) if late.any() else None,
            }
        if errs:
            out[name] = errs
    return out


# TPOINT's names for our terms: (ours, sign with the file read north-based, sign read with
# azimuth_zero="south"); docs/stars_and_tpoint.md derives the signs.
TPOINT_TERMS: tuple[tuple[str, str, float, float], ...] = (
    ("IA", "g", 1.0, -1.0),
    ("IE", "h", -1.0, -1.0),
    ("CA", "c", 1.0, -1.0),
    ("NPAE", "b", 1.0, -1.0),
    ("AN", "tilt_bow", 1.0, -1.0),
    ("AW", "tilt_stbd", -1.0, -1.0),
    ("TF", "tf", 1.0, 1.0),
    ("TX", "tx", 1.0, 1.0),
)


def tpoint_terms(comp: Comparison) -> dict[str, dict[str, float | None]] | None:
    """The factor graph's theodolite terms in TPOINT's names and signs (for a TPOINT input):
    ``{TERM: {"value", "sigma"}}`` arcsec, the sigma rescaled to TPOINT's convention (its
    sky RMS sqrt(sum r^2 / N) instead of our s0 = sqrt(sum r^2 / (2N - k)): times
    sqrt((2N - k) / N)) when the noise was estimated from the residuals."""
    est = comp.reference
    if comp.session.source_format != "tpoint" or est is None:
        return None
    params = est.params_arcsec()
    n = int(kept_mask(comp.session, est).sum())
    k = est.model.k
    estimated = (est.info or {}).get("noise", "estimated").startswith("estimated")
    scale = math.sqrt((2 * n - k) / n) if estimated and n > 0 else 1.0
    south = comp.azimuth_zero == "south"
    out: dict[str, dict[str, float | None]] = {}
    determined = dict(zip(est.model.params, _determined(est), strict=True))
    basic = [(term, name, sn, ss) for term, name, sn, ss in TPOINT_TERMS if name in params]

    further = [  # TPOINT's other terms of the term table (NRX ..., harmonic terms), in model order
        (lookup(n).tpoint, n, tpoint_sign(n, "north"), tpoint_sign(n, "south"))
        for n in est.model.params
        if n not in {b[1] for b in TPOINT_TERMS} and is_term(n) and lookup(n).tpoint
    ]
    for term, name, sign_north, sign_south in basic + further:
        sign = sign_south if south else sign_north
        sig = params[name]["sigma"]
        ok = determined[name] and sign is not None  # undetermined: no value to hold against
        out[term] = {
            "value": sign * params[name]["value"] if ok else None,
            "sigma": None if sig is None or not ok else sig * scale,
        }
    return out


def _determined(est: Estimate) -> list[bool]:
    if est.determined is None:
        return [True] * est.model.k
    return [bool(d) for d in est.determined]


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------
def session_span(s: Session) -> dict[str, Any]:
    """The time span of a session as the JSON writes it (:meth:`Session.time_span`)."""
    return s.time_span()


# --------------------------------------------------------------------------------------------
# The one builder: what every run writes
# --------------------------------------------------------------------------------------------
@dataclass
class LabelRow:
    """One label's answer as a run gathers it, the input of :func:`parameter_record`:
    ``value``/``sigma`` (arcsec; ms for ``latency``), ``status``, the base ``name``, its
    ``instrument`` and ``session`` (None: one instrument / shared by the sessions), its
    ``walk`` (a track written as ``random_walk``, with ``value_is``: what the value is) and its
    ``process`` record (a constant plus a process: settings and track)."""

    label: str
    value: float | None
    sigma: float | None
    status: str
    name: str
    instrument: str | None = None
    session: int | None = None
    walk: list[dict[str, Any]] | None = None
    value_is: str = ""
    process: dict[str, Any] | None = None
    sigma_model: float | None = None
    """The model-based sigma (``sigma`` where the consider covariance was not delivered)."""
    sigma_robust: float | None = None
    """The consider sigma (docs/sigmas_under_drift.md); None where it was not computed."""


def parameter_record(row: LabelRow, truth: float | None) -> dict[str, Any]:
    """One entry of the JSON's ``parameters`` (and of each ``sessions[].parameters``), the same
    for every run: ``value``, ``sigma`` (both null when undetermined), ``status``, ``name``,
    ``instrument``, ``session``; ``unit`` for a term not in arcsec (``latency``: ms);
    ``random_walk`` (``value_is``, ``series``) for a track; ``process`` for a constant plus a
    process (its constant null when undetermined: a gauge value, not an estimate); ``truth``
    with a true value, and ``error`` (value - truth) when there is a value."""
    und = row.status == "undetermined"
    rec: dict[str, Any] = {
        "value": None if und else row.value,
        "sigma": None if und else row.sigma,
        "sigma_model": None if und else row.sigma_model,
        "sigma_robust": None if und else row.sigma_robust,
        "status": row.status,
        "name": row.name,
        "instrument": row.instrument,
        "session": row.session,
    }
    if row.name in PARAM_UNITS:  # latency: its value and sigma in ms
        rec["unit"] = PARAM_UNITS[row.name]
    if row.walk is not None:
        rec["random_walk"] = {"value_is": row.value_is, "series": row.walk}
    if row.process is not None:
        rec["process"] = dict(row.process)
        if und:  # its constant is a gauge value, not an estimate
            rec["process"]["constant"] = {"value": None, "sigma": None}
    if truth is not None:
        rec["truth"] = truth
        if rec["value"] is not None:
            rec["error"] = rec["value"] - truth
    return rec


@dataclass
class SessionPart:
    """One session as a run gathers it, the input of :func:`session_entry`: ``figures`` (the
    factor graph's per-session fields: ``session``, ``path``, ``n_sightings``, ``n_used``,
    ``rejected_rows``, ``sky_rms_arcsec``, ``instruments``), its ``file`` and ``truth_file``,
    the session as read (``read``: its format, span and warnings; None: not given) and the
    ``labels`` its sightings see."""

    figures: dict[str, Any]
    file: str | None
    truth_file: str | None
    read: Session | None
    labels: list[str]


def session_entry(part: SessionPart, params: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One entry of the JSON's ``sessions``, the same for every run: the session's figures,
    ``file``, ``truth_file``, ``format``, the time span (:func:`session_span`), the reader's
    ``warnings`` and the ``parameters`` records of the labels it sees."""
    entry = {**part.figures, "file": part.file, "truth_file": part.truth_file}
    if part.read is not None:
        s = part.read
        entry.update(format=s.source_format, **session_span(s), warnings=list(s.warnings))
    entry["parameters"] = {lab: params[lab] for lab in part.labels}
    return entry


def model_block(
    model: Model,
    labels: list[str],
    *,
    robust: str,
    priors: dict[str, Any],
    random_walk: dict[str, float],
    knot_s: float | None,
    process: dict[str, Any],
    auto: dict[str, Any],
    extra: dict[str, Any] | None = None,
    consider: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON's ``model``, the same for every run: the INS model, the base ``params``, the
    ``robust`` kernel, ``priors`` (``{LABEL: {value, sigma}}``), ``random_walk``, ``knot_s``,
    ``process`` (with ``--process``), what ``auto`` chose, the ``labels``; ``extra``: a joint
    run's ``per_session_option`` and ``shared_option``; ``consider``: the consider covariance's
    record (docs/sigmas_under_drift.md)."""
    return {
        "ins_model": model.ins_model,
        "params": list(model.params),
        "robust": robust,
        "priors": priors,
        "random_walk": dict(random_walk),
        "knot_s": knot_s,
        **({"process": {n: p.to_json() for n, p in process.items()}} if process else {}),
        "auto": dict(auto),
        "labels": list(labels),
        **(extra or {}),
        **({"consider": consider} if consider is not None else {}),
    }


def identifiability_block(ident: dict[str, Any] | None) -> dict[str, Any]:
    """The JSON's ``identifiability`` (the factor graph's, :func:`inscal_fg.identifiability.
    analyze`), the same for every run: ``weak_directions`` and ``notes`` always (empty when
    the factor graph gave no answer), then the rest of the analysis."""
    ident = ident or {}
    return {
        "weak_directions": ident.get("weak_directions", []),
        "notes": ident.get("notes", []),
        **{k: v for k, v in ident.items() if k not in ("weak_directions", "notes")},
    }


def build_result(
    *,
    command: list[str],
    kind: tuple[str, dict[str, Any]],
    model: dict[str, Any],
    estimators: dict[str, dict[str, Any]],
    identifiability: dict[str, Any] | None,
    rows: list[LabelRow],
    truth: dict[str, float],
    sessions: list[SessionPart],
    checks: dict[str, Any] | None,
    extra: dict[str, Any] | None = None,
    mounts: tuple[list[Session], list[dict]] | None = None,
) -> dict[str, Any]:
    """The result object of every run (docs/compare.md, docs/joint.md), in one order:
    ``inscal_fg_version``, ``command``, the kind's own block (``kind``: ``("session", ...)``
    for one session, ``("joint", ...)`` for a joint run), ``model``, ``estimators``,
    ``identifiability``, ``parameters`` (one :func:`parameter_record` per label of ``rows``,
    ``truth`` by label), ``sessions`` (one :func:`session_entry` each), ``checks`` (when run),
    ``extra`` (a single run's ``tpoint_terms`` and ``truth``) and, with ``mounts`` (the
    sessions as read and their record masks), ``mount`` and ``masks`` (:func:`mount_numbers`)."""
    params = {r.label: parameter_record(r, truth.get(r.label)) for r in rows}
    obj: dict[str, Any] = {
        "inscal_fg_version": __version__,
        "command": list(command),
        kind[0]: kind[1],
        "model": model,
        "estimators": estimators,
        "identifiability": identifiability_block(identifiability),
        "parameters": params,
        "sessions": [session_entry(p, params) for p in sessions],
    }
    if checks is not None:
        obj["checks"] = checks
    obj.update(extra or {})
    if mounts is not None:
        mount_numbers(obj, *mounts)
    return obj


def mount_numbers(obj: dict[str, Any], sessions: list[Session], masks: list[dict]) -> None:
    """The JSON's ``mount`` (``fixed`` when every session is a fixed mount, else ``ship``) and
    ``masks`` (a single run's; a joint run's per session), and each ``sessions`` entry's."""
    mounts = [s.mount for s in sessions]
    obj["mount"] = "fixed" if all(m == "fixed" for m in mounts) else "ship"
    if len(sessions) == 1:
        obj["masks"] = masks[0]
    for entry, s, rec in zip(obj.get("sessions", []), sessions, masks, strict=False):
        entry.update(mount=s.mount, times=s.times, masks=rec)


# --------------------------------------------------------------------------------------------
# A single session: the one-group case
# --------------------------------------------------------------------------------------------
def session_block(comp: Comparison) -> dict[str, Any]:
    """A single run's ``session`` block: the file, whether it is the bundled example, its
    format and rows, its span and the reader's warnings."""
    s = comp.session
    return {
        "file": comp.session_file,
        "bundled_example": comp.bundled,
        "format": s.source_format,
        "rows": s.n,
        **session_span(s),
        "warnings": list(s.warnings),
    }


def single_rows(comp: Comparison, fg: dict[str, Any] | None) -> list[LabelRow]:
    """A single run's labels (its names: one instrument, no session suffix) from the factor
    graph's entry ``fg``; none when the factor graph gave no answer. A random walk's value is
    the value at the last sighting."""
    if comp.reference is None or fg is None or fg.get("status") != "ok":
        return []
    proc = (fg.get("details") or {}).get("process") or {}
    series = fg.get("series") or {}
    est = comp.reference
    sm = est.sigma_model()
    robust = (comp.consider or {}).get("sigma_robust") or {}

    def model_sigma(name: str, sigma: float | None) -> float | None:
        s = None if sm is None else float(sm[est.model.index(name)])
        return sigma if est.cov_model is None or s is None or not np.isfinite(s) else s / ARCSEC

    return [
        LabelRow(
            name,
            p["value"],
            p["sigma"],
            p["status"],
            name,
            walk=series[name] if name in series and name not in proc else None,
            value_is="the value at the last sighting",
            process=proc.get(name),
            sigma_model=model_sigma(name, p["sigma"]),
            sigma_robust=robust.get(name),
        )
        for name, p in fg["params"].items()
    ]


def single_sessions(comp: Comparison, fg: dict[str, Any] | None) -> list[SessionPart]:
    """A single run's one ``sessions`` entry: the factor graph's sightings used and rejected
    and its sky RMS (no instruments), every label."""
    s = comp.session
    fg = fg if comp.reference is not None else None
    n_used = (fg or {}).get("details", {}).get("n_used")
    if n_used is None:
        n_used = int(kept_mask(s, comp.reference).sum())
    figures = {
        "session": 1,
        "path": s.path,
        "n_sightings": int(s.n),
        "n_used": int(n_used),
        "rejected_rows": list(fg["rejected_rows"]) if fg else [],
        "sky_rms_arcsec": fg["sky_rms_arcsec"] if fg else None,
        "instruments": [],
    }
    truth_file = comp.truth_file if comp.truth is not None else None
    labels = [r.label for r in single_rows(comp, fg)]
    return [SessionPart(figures, comp.session_file, truth_file, s, labels)]


def single_truth(comp: Comparison) -> dict[str, Any]:
    """A single run's ``truth`` block: the truth file's values, the reference each method is
    compared with, the errors and the tracks' RMS errors."""
    assert comp.truth is not None
    return {
        "file": comp.truth_file,
        "ins_model": comp.truth.get("ins_model"),
        "params": {k: float(v) for k, v in comp.truth["params"].items()},
        "reference": truth_reference(comp),
        "errors": truth_errors(comp),
        "track_rms_error": track_rms_errors(comp),
        **{
            k: v
            for k, v in comp.truth.items()
            if k in ("sigma_arcsec", "scenario", "seed", "series", "outlier_rows")
        },
    }


CONSIDER_INTERNAL = ("cov", "S", "sigma_robust")
"""The consider record's keys that stay out of the JSON (matrices in radians; the sigmas are
written per parameter)."""


def consider_json(rec: dict[str, Any] | None) -> dict[str, Any] | None:
    """The JSON's ``model.consider`` of a consider record (:func:`inscal_fg.consider.deliver`)."""
    if rec is None:
        return None
    return {k: v for k, v in rec.items() if k not in CONSIDER_INTERNAL}


def build_json(comp: Comparison) -> dict[str, Any]:
    """The ``--json`` object of a single session (docs/compare.md): :func:`build_result` with
    the session's one group; plain JSON types (its table reads them)."""
    ref = comp.reference
    estimators = {name: method_numbers(comp, run) for name, run in comp.runs.items()}
    fg = estimators.get("factor_graph")
    checks = None
    if comp.checks is not None:
        from ..diagnostics.checks import checks_json

        checks = checks_json(comp.checks, comp.delivered or comp.primary_method)
    extra: dict[str, Any] = {}
    terms = tpoint_terms(comp)
    if terms is not None:
        extra["tpoint_terms"] = {"azimuth_zero": comp.azimuth_zero, "terms": terms}
    if comp.truth is not None:
        extra["truth"] = single_truth(comp)
    priors = {n: {"value": v, "sigma": s} for n, (v, s) in comp.priors.items()}
    obj = build_result(
        command=comp.command,
        kind=("session", session_block(comp)),
        model=model_block(
            comp.model,
            list(comp.model.params),
            robust=comp.robust,
            priors=priors,
            random_walk=comp.random_walk,
            knot_s=comp.knot_s,
            process=comp.process,
            auto=comp.auto,
            consider=consider_json(comp.consider),
        ),
        estimators=estimators,
        identifiability=ref.identifiability if ref is not None else None,
        rows=single_rows(comp, fg),
        truth=truth_reference(comp) if comp.truth is not None else {},
        sessions=single_sessions(comp, fg),
        checks=checks,
        extra=extra,
        mounts=([comp.session], [comp.masks]) if comp.masks is not None else None,
    )
    return _jsonable(obj)


# --------------------------------------------------------------------------------------------
# A joint run: several sessions and/or instruments
# --------------------------------------------------------------------------------------------
def truth_table(truths: list[dict | None], plan: Any) -> dict[str, float]:
    """True values of the labels from the sessions' truth files (``params`` by unqualified
    INS name and ``NAME@INSTRUMENT``, or plain names for one unnamed instrument)."""
    from ..estimation.labels import make_label

    out: dict[str, float] = {}
    for label, (base, inst, sess) in zip(plan.names, plan.parts, strict=True):
        pool = [truths[sess - 1]] if sess else truths
        vals = []
        for t in pool:
            if t is None:
                vals = []
                break
            p = t.get("params", {})
            key = make_label(base, inst, None)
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


def joint_rows(est: Any) -> list[LabelRow]:
    """A joint run's labels from its estimate (``NAME@INSTRUMENT#SESSION``). A random walk's
    value is its mean over the sightings."""
    status = est.identifiability["status"]
    sig = est.sigma_arcsec()
    cm = getattr(est, "cov_model", None)
    sig_model = sig if cm is None else np.sqrt(np.clip(np.diag(cm), 0.0, None)) / ARCSEC
    robust = (getattr(est, "consider", None) or {}).get("sigma_robust") or {}
    proc = est.info.get("process") or {}
    return [
        LabelRow(
            label,
            float(est.x[q] / ARCSEC),
            float(sig[q]),
            status[label],
            base,
            inst,
            sess,
            walk=est.series[label] if label in est.series else None,
            value_is="mean over the sightings",
            process=proc.get(label),
            sigma_model=float(sig_model[q]),
            sigma_robust=robust.get(label),
        )
        for q, (label, (base, inst, sess)) in enumerate(zip(est.names, est.plan.parts, strict=True))
    ]


def _seen(plan: Any, label: str, m: int) -> bool:
    """Whether session m's sightings see the (shared) label."""
    q = plan.names.index(label)
    j = plan.model.index(plan.parts[q][0])
    a, b = plan.offsets[m], plan.offsets[m + 1]
    return bool(np.any(plan.copy[j][a:b] == q))


def joint_sessions(
    est: Any, paths: list[str], truth_files: list[str | None], reads: list | None
) -> list[SessionPart]:
    """A joint run's ``sessions``: each session's figures from the joint solve, its file and
    truth file, the session as read, and the labels its sightings see (its own, and the
    shared ones it sees)."""
    out = []
    for m, block in enumerate(est.sessions):
        own = [
            lab
            for lab, (_, _, sess) in zip(est.names, est.plan.parts, strict=True)
            if sess == m + 1 or (sess is None and _seen(est.plan, lab, m))
        ]
        read = reads[m] if reads is not None else None
        out.append(SessionPart(dict(block), paths[m], truth_files[m], read, own))
    return out


def joint_block(est: Any, n_sessions: int) -> dict[str, Any]:
    """A joint run's ``joint`` block: the sessions, instruments and naming, the shared labels,
    the joint solve's sightings, dof, s0, RMS figures, noise level and warnings."""
    plan = est.plan
    shared = [lab for lab, p in zip(est.names, plan.parts, strict=True) if p[2] is None]
    return {
        "n_sessions": n_sessions,
        "instruments": [i for i in plan.instruments if i is not None],
        "naming": "NAME@INSTRUMENT#SESSION",
        "per_session": sorted({p[0] for p in plan.parts if p[2] is not None}),
        "shared_labels": shared,
        "n_sightings": est.info["n_sightings"],
        "n_used": est.info["n_used"],
        "dof": est.info["dof"],
        "s0": est.s0,
        "sky_rms_arcsec": est.sky_rms_arcsec,
        "rms_arcsec": est.rms_arcsec,
        "rms_before_arcsec": est.info["rms_before_arcsec"],
        "noise_level": est.info["noise_level"],
        "warnings": est.info["warnings"],
    }


def estimator_entry(est: Any, params: dict[str, Any]) -> dict[str, Any]:
    """``estimators.factor_graph`` of a joint run: the single run's entry (docs/compare.md)
    over the labels. ``params`` carries each label's ``value``, ``sigma`` and ``status`` and
    ``determined``, as a single run's entry does: an undetermined label's ``value`` is the
    value the solver held it at (its sigma null), where the joint ``parameters`` block has
    null; ``derived`` the tilt magnitude and azimuth of each instrument's pair (``I@T1``,
    ``A_c_deg@T1``), likewise; the noise figures are the ``joint`` block's. No
    ``rejected_rows``: row numbers are per session (``sessions[].rejected_rows``)."""
    from ..estimation.labels import make_label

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
        other = make_label("tilt_stbd", inst, sess)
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


@dataclass
class ReferenceGroup:
    """One (session, instrument) group of a joint run: the single-session problem the paper's
    filter and the EKF solve. ``rows``: its sightings' positions in session ``session``
    (1-based); ``model``: the joint model restricted to the group's terms (None: none);
    ``keys``: each term's key in ``estimators.<method>.params`` (NAME + :attr:`qualifier`);
    ``joint_labels``: the joint factor graph's label of the same term for these sightings;
    ``runs``: each reference method's run on the group, ``health`` its filter-health check,
    ``rejected`` the rows of the group's session the joint factor graph rejected (the command
    fills these); ``entries`` each method's single-run ``estimators`` entry on the group
    (:func:`group_entries`, filled here)."""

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


def group_entries(g: ReferenceGroup) -> dict[str, dict[str, Any]]:
    """Each reference method's ``estimators.<method>`` entry on the group's sightings: the
    single run's entry (:func:`method_numbers`, a single session being the one-group case),
    its RMS figures over the sightings the joint factor graph kept."""
    # what method_numbers reads of the factor graph's estimate: its rejected rows (the RMS
    # figures are over the sightings it kept, as in a single run)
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
    return {m: method_numbers(comp, run) for m, run in g.runs.items()}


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


def build_joint_json(
    est: Any,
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
    groups: list[ReferenceGroup] | None = None,
    references: list[str] | None = None,
    random_walk: dict[str, float] | None = None,
    knot_s: float | None = None,
    process: dict[str, Any] | None = None,
    auto: dict[str, Any] | None = None,
    checks: dict[str, Any] | None = None,
    masks: list[dict] | None = None,
    consider: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``--json`` object of a joint run (docs/joint.md, key by key): :func:`build_result`
    with the joint solve's labels and sessions, its ``joint`` block, the factor graph's entry
    over the labels and, for each method of ``references``, the Kalman references of the
    ``groups`` beside it; ``reads``, the sessions as read, add each session's span, format and
    warnings to its ``sessions`` entry, and with ``masks`` (each session's record masks) the
    ``mount`` and ``masks`` keys. ``knot_s`` is written only with a random walk."""
    random_walk = dict(random_walk or {})
    rows = joint_rows(est)
    truth = truth_table(truths, est.plan)
    records = {r.label: parameter_record(r, truth.get(r.label)) for r in rows}
    estimators = {"factor_graph": estimator_entry(est, records)}
    for g in groups or []:
        if not g.entries:
            g.entries = group_entries(g)
    for m in references or []:  # beside the joint answer, in the table's order (docs/joint.md)
        estimators[m] = reference_entry(m, groups or [], len(paths))
    return build_result(
        command=command,
        kind=("joint", joint_block(est, len(paths))),
        model=model_block(
            model,
            list(est.names),
            robust=robust,
            priors=est.info["priors"],
            random_walk=random_walk,
            knot_s=knot_s if random_walk else None,
            process=process or {},
            auto=auto or {},
            extra={"per_session_option": list(per_session), "shared_option": list(shared)},
            consider=consider,
        ),
        estimators=estimators,
        identifiability=est.identifiability,
        rows=rows,
        truth=truth,
        sessions=joint_sessions(est, paths, truth_files, reads),
        checks=checks,
        mounts=(reads, masks) if reads is not None and masks is not None else None,
    )
