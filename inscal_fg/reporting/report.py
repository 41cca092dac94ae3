"""Reports of a comparison run: the table, the JSON object, the residuals CSV and the figures.

Everything here works on a :class:`Comparison` (the session, the model, and one
:class:`MethodRun` per estimator) and on :mod:`inscal_fg.frames` for the residuals; nothing here
estimates anything. Conventions:

* values are printed and written in arcseconds (``A_c`` in degrees), radians inside;
* a sky residual is observed minus predicted reading, ``(daz cos(obs_el), del)``
  (:func:`inscal_fg.frames.residual_and_jacobian`);
* "rms" is the root mean square over both sky components of the sightings the factor graph kept
  (its rejected sightings left out for every method, so the methods are held to the same data);
  ``rms_all_arcsec`` includes every sighting;
* output files are written atomically (a temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import json
import math
import os
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pandas loads in residual_table, not with import inscal_fg.compare
    import pandas as pd

from .. import __version__
from ..estimation.results import (
    METHOD_LABELS,
    Estimate,
    fixed_of,
    kept_mask,
    per_sighting_x,
    sky_residuals,
)
from ..inputs.session import Session
from ..inputs.stdio import check_input_file
from ..model.frames import ARCSEC, PARAM_UNITS, Model, tilt_polar
from ..model.identifiability import status_of
from ..model.terms import is_term, lookup, tpoint_sign
from ..plumbing.errors import InputError, located
from ..plumbing.outputs import _jsonable, atomic_write, atomic_write_text

METHOD_ORDER: tuple[str, ...] = ("factor_graph", "kalman_paper", "ekf")
IMAGE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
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
# Atomic output
# --------------------------------------------------------------------------------------------
RESULT_SCHEMA = "result.schema.json"
"""The JSON Schema of ``compare``'s result object, package data (``inscal_fg/data``)."""
CHECK_SCHEMA_ENV = "INSCAL_FG_CHECK_SCHEMA"
"""Set to ``1``, every result JSON is validated against the schema before it is written (a
violation is a defect: exit 1, nothing written); set to a file path instead, each violation is
also appended to that file as one line. The tests set it (tests/conftest.py)."""


class SchemaViolation(RuntimeError):
    """A result JSON that does not follow :data:`RESULT_SCHEMA` (a defect: exit 1)."""


def result_schema() -> dict[str, Any]:
    """The result JSON's schema (JSON Schema draft 2020-12)."""
    import importlib.resources

    return json.loads((importlib.resources.files("inscal_fg") / "data" / RESULT_SCHEMA).read_text())


def validate_result(obj: Any) -> None:
    """Raise :class:`SchemaViolation` naming the first place (``$.a.b``) where ``obj`` does
    not follow the result schema. Needs ``jsonschema`` (the test extra)."""
    import jsonschema

    schema = result_schema()
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(obj), key=lambda e: list(map(str, e.absolute_path)))
    if errors:
        e = errors[0]
        where = "$" + "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in e.absolute_path)
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise SchemaViolation(
            f"the result JSON does not follow inscal_fg/data/{RESULT_SCHEMA} at {where}: "
            f"{e.message}{more}"
        )


def check_result(obj: Any) -> None:
    """:func:`validate_result` when the environment asks for it (:data:`CHECK_SCHEMA_ENV`)."""
    flag = os.environ.get(CHECK_SCHEMA_ENV, "")
    if flag in ("", "0"):
        return
    try:
        validate_result(obj)
    except SchemaViolation as err:
        if flag != "1":
            with open(flag, "a", encoding="utf-8") as log:
                log.write(str(err).replace("\n", " ") + "\n")
        raise


def result_text(obj: Any) -> str:
    """The text of ``compare``'s result JSON (``--json``), checked by :func:`check_result`."""
    plain = _jsonable(obj)
    check_result(plain)
    return json.dumps(plain, indent=2, allow_nan=False) + "\n"


def write_result(target: str | os.PathLike, obj: Any) -> None:
    """Write ``compare``'s result JSON (one run, single or joint) to ``target`` atomically,
    or to stdout when ``target`` is ``-`` (staged like any output, copied there when the run
    commits, :mod:`inscal_fg.outputs`): the one writer of that object."""
    atomic_write_text(target, result_text(obj))  # '-': stdout, when the run commits


# --------------------------------------------------------------------------------------------
# Truth files written by the simulator
# --------------------------------------------------------------------------------------------
def truth_path_for(session_file: str | os.PathLike) -> Path:
    """``dir/NAME.truth.json`` for a session ``dir/NAME.csv`` (any suffix)."""
    p = Path(session_file)
    return p.with_name(p.stem + ".truth.json")


def load_truth(path: str | os.PathLike) -> dict[str, Any]:
    """Read a simulator truth file: ``{"ins_model", "params": {NAME: arcsec}, ...}``."""

    check_input_file(path, "truth file")
    try:
        with open(path, encoding="utf-8") as f:
            truth = json.load(f)
    except OSError as err:
        raise InputError(
            located(str(path), None, None, f"cannot read ({err.strerror})", "check the file")
        ) from None
    except UnicodeDecodeError:
        raise InputError(
            located(str(path), None, None, "not UTF-8 text", "give the truth file as UTF-8 JSON")
        ) from None
    except json.JSONDecodeError as err:
        raise InputError(
            located(
                str(path),
                err.lineno,
                None,
                f"not valid JSON ({err.msg})",
                "fix or remove the truth file",
            )
        ) from None
    params = truth.get("params") if isinstance(truth, dict) else None
    if not isinstance(params, dict) or not all(
        isinstance(v, int | float) and math.isfinite(v) for v in params.values()
    ):
        raise InputError(
            located(
                str(path),
                None,
                "params",
                "a truth file needs 'params': {NAME: value in arcsec}",
                "fix or remove the truth file",
            )
        )
    return truth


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
def process_text(name: str, p: dict[str, Any]) -> str:
    """One process's settings in words: ``tilt_bow gm2 (zeta 0.1, period 8 s, sigma 5
    arcsec, knots every 0.5 s)``."""
    if p["kind"] == "gm1":
        what = f"tau {p['tau_s']:g} s"
    else:
        what = f"zeta {p['zeta']:g}, period {p['period_s']:.4g} s"
    return (
        f"{name} {p['kind']} ({what}, sigma {p['sigma_arcsec']:g} arcsec, knots every "
        f"{p['knot_s']:.4g} s)"
    )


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
    """The time span of a session as the JSON writes it: ``t_start_s``, ``t_end_s``,
    ``span_s`` (the ``t_s`` range) and ``utc_start``, ``utc_end`` (ISO 8601 or None)."""
    block: dict[str, Any] = {
        "t_start_s": float(s.t_s[0]) if s.n else None,
        "t_end_s": float(s.t_s[-1]) if s.n else None,
        "span_s": float(s.t_s[-1] - s.t_s[0]) if s.n else None,
        "utc_start": None,
        "utc_end": None,
    }
    if s.utc is not None and s.n:
        utc = np.asarray(s.utc, dtype="datetime64[ns]")
        block["utc_start"] = str(utc.min().astype("datetime64[ms]")) + "Z"
        block["utc_end"] = str(utc.max().astype("datetime64[ms]")) + "Z"
    return block


def _session_block(comp: Comparison) -> dict[str, Any]:
    s = comp.session
    return {
        "file": comp.session_file,
        "bundled_example": comp.bundled,
        "format": s.source_format,
        "rows": s.n,
        **session_span(s),
        "warnings": list(s.warnings),
    }


def label_records(comp: Comparison, fg: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """The JSON's ``parameters`` of a single run: the factor graph's answer (``fg``, its
    ``estimators.factor_graph`` entry) in the joint JSON's record shape, keyed by label (a
    single session's labels are the names): ``value``, ``sigma`` (null when undetermined, as in a
    joint run), ``status``, ``name``, ``instrument`` and ``session`` (null: one instrument, no
    session suffix), ``truth``/``error`` with a truth file, ``random_walk`` for a random walk.
    ``{}`` when the factor graph gave no answer."""
    if comp.reference is None or fg is None or fg.get("status") != "ok":
        return {}
    ref = truth_reference(comp) if comp.truth is not None else {}
    out: dict[str, dict[str, Any]] = {}
    for name, p in fg["params"].items():
        und = p["status"] == "undetermined"
        rec: dict[str, Any] = {
            "value": None if und else p["value"],
            "sigma": None if und else p["sigma"],
            "status": p["status"],
            "name": name,
            "instrument": None,
            "session": None,
        }
        if "unit" in p:
            rec["unit"] = p["unit"]
        proc = (fg.get("details") or {}).get("process") or {}
        if name in proc:  # a constant plus a process: its settings and its track
            rec["process"] = dict(proc[name])
            if und:  # its constant is a gauge value, not an estimate
                rec["process"]["constant"] = {"value": None, "sigma": None}
        elif name in (fg.get("series") or {}):
            rec["random_walk"] = {
                "value_is": "the value at the last sighting",
                "series": fg["series"][name],
            }
        if name in ref:
            rec["truth"] = ref[name]
            if rec["value"] is not None:
                rec["error"] = rec["value"] - ref[name]
        out[name] = rec
    return out


def session_entries(comp: Comparison, obj: dict[str, Any]) -> list[dict[str, Any]]:
    """The JSON's ``sessions`` of a single run: one entry with the joint JSON's per-session
    fields (the factor graph's sightings used and rejected, its sky RMS; no instruments) and
    the time span of ``session``."""
    s = comp.session
    fg = obj["estimators"].get("factor_graph") if comp.reference is not None else None
    n_used = (fg or {}).get("details", {}).get("n_used")
    if n_used is None:
        n_used = int(kept_mask(s, comp.reference).sum())
    return [
        {
            "session": 1,
            "path": s.path,
            "n_sightings": int(s.n),
            "n_used": int(n_used),
            "rejected_rows": list(fg["rejected_rows"]) if fg else [],
            "sky_rms_arcsec": fg["sky_rms_arcsec"] if fg else None,
            "instruments": [],
            "file": comp.session_file,
            "truth_file": comp.truth_file if comp.truth is not None else None,
            "format": s.source_format,
            **session_span(s),
            "warnings": list(s.warnings),
            "parameters": dict(obj["parameters"]),
        }
    ]


def build_json(comp: Comparison) -> dict[str, Any]:
    """The ``--json`` object (shape documented in docs/compare.md)."""
    ref = comp.reference
    ident = ref.identifiability if ref is not None and ref.identifiability else {}
    obj: dict[str, Any] = {
        "inscal_fg_version": __version__,
        "command": list(comp.command),
        "session": _session_block(comp),
        "model": {
            "ins_model": comp.model.ins_model,
            "params": list(comp.model.params),
            "robust": comp.robust,
            "priors": {n: {"value": v, "sigma": s} for n, (v, s) in comp.priors.items()},
            "random_walk": dict(comp.random_walk),
            "knot_s": comp.knot_s,
            **(
                {"process": {n: p.to_json() for n, p in comp.process.items()}}
                if comp.process
                else {}
            ),  # noqa: E501  # fmt: skip
            "auto": dict(comp.auto),
            "labels": list(comp.model.params),
        },
        "estimators": {name: method_numbers(comp, run) for name, run in comp.runs.items()},
        "identifiability": {
            "weak_directions": ident.get("weak_directions", []),
            "notes": ident.get("notes", []),
            **{k: v for k, v in ident.items() if k not in ("weak_directions", "notes")},
        },
    }
    obj["parameters"] = label_records(comp, obj["estimators"].get("factor_graph"))
    obj["sessions"] = session_entries(comp, obj)
    if comp.checks is not None:
        from ..diagnostics.checks import checks_json

        obj["checks"] = checks_json(comp.checks, comp.delivered or comp.primary_method)
    terms = tpoint_terms(comp)
    if terms is not None:
        obj["tpoint_terms"] = {"azimuth_zero": comp.azimuth_zero, "terms": terms}
    if comp.truth is not None:
        obj["truth"] = {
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
    return _jsonable(obj)


# --------------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------------
SHORT_LABELS: dict[str, str] = {"factor_graph": "FG", "kalman_paper": "KF", "ekf": "EKF"}


def _fmt(v: float | None, width: int, prec: int = 2) -> str:
    return ("-" if v is None else f"{v:.{prec}f}").rjust(width)


def pm_text(value: float, sigma: float | None, prec: int = 2) -> str:
    """``VALUE +- SIGMA`` with ``prec`` decimals, or more where the sigma needs them: a sigma
    below ``10^-prec`` gets two significant digits (never ``+- 0.00``) and the value as many
    decimals (at most 6)."""
    d = prec
    if sigma is not None and math.isfinite(sigma) and 0 < sigma < 10.0**-prec:
        d = max(prec, 1 - math.floor(math.log10(sigma)))
    if d > 6:  # a sigma below 1e-6: two significant digits in exponent form
        return f"{value:.6f} +- {sigma:.2g}"
    text = f"{value:.{d}f}"
    if sigma is not None:
        text += f" +- {sigma:.{d}f}"
    return text


def _fmt_pm(value: float | None, sigma: float | None, width: int, prec: int = 2) -> str:
    if value is None:
        return "-".rjust(width)
    return pm_text(value, sigma, prec).rjust(width)


def _tpoint_has_times(session: Session) -> bool:
    """Whether a TPOINT session's ``t_s`` are times (every line had a sidereal time) rather
    than the observation index (:func:`inscal_fg.tpoint.read_indat`)."""
    extra = getattr(session, "extra", None)
    if extra is None or "lst_h" not in getattr(extra, "columns", ()):
        return False
    return bool(np.all(np.isfinite(np.asarray(extra["lst_h"], dtype=float))))


def _wrap(text: str, first: str, rest: str, width: int = 100) -> list[str]:
    return textwrap.wrap(text, width=width, initial_indent=first, subsequent_indent=rest) or [first]


def combination_text(c: Any, truth: dict[str, float] | None = None) -> str:
    """A determined combination as text: ``EXPR = VALUE +- SIGMA arcsec`` (identifiability's
    ``determined_combinations`` entries), with the true value of the combination when known."""
    if isinstance(c, str):
        return c
    if not isinstance(c, dict):
        return str(c)
    text = str(c.get("expression") or c.get("text") or c)
    value = c.get("value_arcsec", c.get("value"))
    sigma = c.get("sigma_arcsec", c.get("sigma"))
    if value is not None:
        text += f" = {pm_text(value, sigma)} arcsec"
    coef = c.get("coefficients")
    if truth is not None and isinstance(coef, dict) and all(n in truth for n in coef):
        text += f" (truth {sum(float(a) * truth[n] for n, a in coef.items()):.2f})"
    return text


def format_table(comp: Comparison, numbers: dict[str, Any] | None = None) -> str:
    """The people-facing report: the parameter table, then residual RMS, rejected sightings,
    identifiability warnings and run times. ``numbers`` is :func:`build_json`'s object (built
    here when not given). Values in arcsec (A_c in degrees); ``+-`` is the 1-sigma."""
    obj = numbers if numbers is not None else build_json(comp)
    ests = obj["estimators"]
    methods = [m for m in ests if ests[m]["status"] == "ok"]  # the others are listed below
    truth = obj.get("truth")
    s = obj["session"]
    lines: list[str] = []
    checks = obj.get("checks")
    if checks is not None:  # the verdict first: can these numbers be believed?
        lines.append(checks["summary"])
    name = Path(s["file"]).name if s["file"] else "(in memory)"
    if s.get("bundled_example"):
        name += " (the bundled example)"
    span = f" over {s['span_s']:.0f} s" if s["span_s"] is not None else ""
    ins = f"INS model {obj['model']['ins_model']}; "
    if s["format"] == "tpoint":  # a fixed mount: no attitude; times only from sidereal times
        ins = "fixed mount; " + (
            "times are observation indices; " if comp.session.index_times else ""
        )
        real = _tpoint_has_times(comp.session)
        span = f" over {s['span_s']:.0f} s of sidereal time" if real and s["span_s"] else ""
    lines += _wrap(
        f"inscal_fg compare: {name}: {s['rows']} sightings{span}; {s['format']}; "
        f"{ins}robust {obj['model']['robust']}",
        "",
        "  ",
    )
    if obj["model"]["priors"]:
        pri = ", ".join(
            f"{n} = {p['value']:g} +- {p['sigma']:g}" for n, p in obj["model"]["priors"].items()
        )
        ms = "".join(f"; {n} {u}" for n, u in PARAM_UNITS.items() if n in obj["model"]["priors"])
        lines.append(f"priors (arcsec{ms}): {pri}")
    for what, choice in (obj["model"].get("auto") or {}).items():
        lines += _wrap(f"{what} auto: {choice.get('text', '')}", "", "  ")
    if obj["model"]["random_walk"]:
        rw = ", ".join(f"{n} {q:.3g}" for n, q in obj["model"]["random_walk"].items())
        knots = obj["model"]["knot_s"]
        lines.append(
            f"random walks (arcsec/sqrt(s)): {rw}" + (f"; knots every {knots:g} s" if knots else "")
        )
    for n, p in (obj["model"].get("process") or {}).items():
        lines += _wrap(f"process: {process_text(n, p)}", "", "  ")
    lines.append("")

    w_name, w_val, w_t, w_e = 10, 17, 8, 8
    head = ["parameter".ljust(w_name)]
    head += [METHOD_LABELS.get(m, m).rjust(w_val) for m in methods]
    if truth:
        head.append("truth".rjust(w_t))
        head += [("err " + SHORT_LABELS.get(m, m)).rjust(w_e) for m in methods]
    lines.append(" ".join(head))
    lines.append("-" * len(" ".join(head)))

    params = list(obj["model"]["params"])  # a method's other parameters are in the JSON only
    errors = truth["errors"] if truth else {}
    undetermined: list[str] = []
    weak_shown = False
    for p in params + ["I", "A_c_deg"]:
        derived = p in ("I", "A_c_deg")
        mark = "*" if p in obj["model"]["random_walk"] else ""
        mark = "~" if p in (obj["model"].get("process") or {}) else mark
        label = "A_c (deg)" if p == "A_c_deg" else p + mark
        if p in PARAM_UNITS:  # latency: milliseconds, not arcsec
            label += " " + PARAM_UNITS[p]
        row = [label.ljust(w_name)]
        shown = False
        for m in methods:
            e = ests[m]
            if e["status"] != "ok":
                row.append(("(" + e["status"].replace("_", " ") + ")").rjust(w_val))
                continue
            ent = (e["derived"] if derived else e["params"]).get(p)
            if ent is None:
                row.append("".rjust(w_val))
            elif ent.get("determined") is False:
                row.append("undetermined".rjust(w_val))
                if m == "factor_graph" and not derived:
                    undetermined.append(p)
                shown = True
            elif ent.get("status") == "weak":  # value and sigma shown, flagged
                row.append(_fmt_pm(ent["value"], ent["sigma"], w_val - 1) + "!")
                weak_shown = True
                shown = True
            else:
                row.append(_fmt_pm(ent["value"], ent["sigma"], w_val))
                shown = True
        if not shown:
            continue
        if truth:
            row.append(_fmt(truth["reference"].get(p), w_t))
            for m in methods:
                ent = (ests[m]["derived"] if derived else ests[m]["params"]).get(p, {})
                err = errors.get(m, {}).get(p) if ent.get("determined") is not False else None
                row.append(_fmt(err, w_e))
        lines.append(" ".join(row).rstrip())
    lines.append(
        "(arcsec"
        + "".join(f", {n} in {u}" for n, u in PARAM_UNITS.items() if n in params)
        + "; +- is 1 sigma"
        + ("; the paper's pipeline gives no sigma" if "kalman_paper" in methods else "")
        + ("; '-' no value" if truth else "")
        + ")"
    )
    if weak_shown:
        thr = next(
            (e["details"].get("weak_sigma_arcsec") for e in ests.values() if e["details"]), None
        )
        lines += _wrap(
            f"! weak: determined, but the sigma exceeds {thr or 60:g} arcsec (--weak-sigma-arcsec);"
            " the notes below say why",
            "",
            "  ",
        )

    if obj["model"].get("process"):
        lines += _wrap(
            "~ constant plus a process: the constant (the static value; its sigma counts the "
            "process); the track (constant + process at each knot, with sigmas) is in the JSON's "
            "parameters and in series.png",
            "",
            "  ",
        )
        fg = ests.get("factor_graph") or {}
        for p, rec in ((fg.get("details") or {}).get("process") or {}).items():
            pts = rec["series"]
            if pts:
                sd = float(np.sqrt(np.mean([q["sigma"] ** 2 for q in pts])))
                v = np.array([q["value"] for q in pts]) - rec["constant"]["value"]
                rms = float(np.sqrt(np.mean(v**2)))
                lines += _wrap(
                    f"{p}: track of {len(pts)} knots, process RMS {rms:.2f} arcsec, RMS sigma "
                    f"{sd:.2f} arcsec",
                    "  ",
                    "    ",
                )
    if obj["model"]["random_walk"]:
        lines += _wrap(
            "* random walk: the value at the last sighting (and the truth there); the whole "
            "track is in the JSON's series and in series.png",
            "",
            "  ",
        )
        track = truth.get("track_rms_error", {}) if truth else {}
        for p in obj["model"]["random_walk"]:
            errs = [
                f"{METHOD_LABELS.get(m, m)} {track[m][p]['all']:.2f} / "
                + _fmt(track[m][p]["second_half"], 0)
                for m in methods
                if p in track.get(m, {})
            ]
            if errs:
                lines += _wrap(
                    f"{p}: RMS error of the track against the truth (all sightings / second "
                    "half): " + ", ".join(errs),
                    "  ",
                    "    ",
                )

    if "tpoint_terms" in obj:
        tp = obj["tpoint_terms"]
        lines.append(
            f"in TPOINT's terms (file azimuth zero {tp['azimuth_zero']}; sigmas scaled as "
            "TPOINT scales them):"
        )
        units = [
            f"{t} undetermined" if v["value"] is None else f"{t} {pm_text(v['value'], v['sigma'])}"
            for t, v in tp["terms"].items()
        ]
        row = " "
        for u in units:  # whole terms per line
            if len(row) + len(u) + 3 > 100:
                lines.append(row.rstrip())
                row = " "
            row += "  " + u + ","
        lines.append(row.rstrip(","))

    ident = obj["identifiability"]
    combos = ident.get("determined_combinations") or ident.get("combinations") or []
    if undetermined:
        lines.append("")
        if combos:
            lines += _wrap(
                f"undetermined by this session: {', '.join(undetermined)}; the factor graph "
                "determines only:",
                "",
                "  ",
            )
            truth_params = truth["params"] if truth else None
            for c in combos:
                lines += _wrap(combination_text(c, truth_params), "  ", "    ")
        else:
            lines += _wrap(
                f"undetermined by this session: {', '.join(undetermined)}; no combination of "
                "them is determined either (see the notes below)",
                "",
                "  ",
            )

    lines.append("")
    lines.append("residual RMS on the sky (arcsec, over the sightings the factor graph kept):")
    before = next(
        (ests[m]["rms_before_arcsec"] for m in methods if ests[m]["rms_before_arcsec"]), None
    )
    lines.append(f"  {'before calibration':22s}{_fmt(before, 9, 3)}")
    for m in methods:
        e = ests[m]
        if e["status"] == "ok":
            extra = ""
            if e["sky_rms_arcsec"] is not None:
                extra = f"   (sky RMS per sighting, TPOINT style: {e['sky_rms_arcsec']:.3f})"
            label = "after " + METHOD_LABELS.get(m, m)
            lines.append(f"  {label:22s}{_fmt(e['rms_arcsec'], 9, 3)}{extra}")

    fg = ests.get("factor_graph")
    if fg is not None and fg["status"] == "ok":
        rej = fg["rejected_rows"]
        if rej:
            shown_rows = ", ".join(str(r) for r in rej[:15]) + (", ..." if len(rej) > 15 else "")
            lines += _wrap(
                f"rejected sightings ({len(rej)} of {s['rows']}): rows {shown_rows}", "", "  "
            )
        else:
            lines.append("rejected sightings: none")

    notes = list(ident.get("notes", []))
    if notes:
        lines.append("")
        lines.append("identifiability (factor graph):")
        for note in notes:
            lines += _wrap(note, "  ! ", "    ")

    method_warnings = [
        (m, w) for m, e in ests.items() for w in (e["details"].get("warnings") or []) if w
    ]
    if method_warnings:
        lines.append("")
        for m, w in method_warnings:
            lines += _wrap(f"{METHOD_LABELS.get(m, m)}: {w}", "", "  ")

    problems = [(m, e) for m, e in ests.items() if e["status"] != "ok"]
    if problems:
        lines.append("")
        for m, e in problems:
            lines += _wrap(
                f"{METHOD_LABELS.get(m, m)}: {e['status'].replace('_', ' ')}: {e['error']}",
                "",
                "  ",
            )

    if checks is not None and checks["failed"]:
        lines.append("")
        lines.append("model checks that failed (details in the JSON's checks):")
        refs = checks.get("failed_references", [])
        mine = checks.get("failed_delivered", checks["failed"])
        for nm in checks["failed"]:
            item = checks["items"][nm]
            tag = ""  # a reference's health is reported beside the delivered estimate's checks
            if nm in refs:
                tag = (
                    " (the delivered estimate and a reference)"
                    if nm in mine
                    else " (a reference beside the delivered estimate: counts for the exit "
                    "status only with --strict-references)"
                )
            lines += _wrap(f"{nm}{tag}: {item['message']}", "  ! ", "    ")
            if item.get("advice"):
                lines += _wrap(f"advice: {item['advice']}", "    ", "      ")

    lines.append("")
    lines.append(
        "run time: "
        + ", ".join(
            f"{METHOD_LABELS.get(m, m)} {e['time_s']:.2f} s"
            for m, e in ests.items()
            if e["status"] != "not_applicable"
        )
    )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Residuals CSV
# --------------------------------------------------------------------------------------------
RESIDUAL_COLUMNS: tuple[str, ...] = (
    "row",
    "t_s",
    "ref_az_deg",
    "ref_el_deg",
    "theo_az_deg",
    "theo_el_deg",
    "res_az_before_arcsec",
    "res_el_before_arcsec",
    "res_az_after_arcsec",
    "res_el_after_arcsec",
    "res_before_arcsec",
    "res_after_arcsec",
    "weight",
    "rejected",
)


def sighting_columns(s: Session, r0: np.ndarray, r1: np.ndarray) -> dict[str, np.ndarray]:
    """The columns of a residual CSV every run writes alike (the single session's and the
    joint one's): the session row, time, reference and theodolite az/el (deg), and the sky
    residuals ``r0`` before and ``r1`` after the calibration ((n, 2) arcsec), per component
    and their norms."""
    return {
        "row": s.row.astype(int),
        "t_s": s.t_s,
        "ref_az_deg": np.degrees(s.ref_az),
        "ref_el_deg": np.degrees(s.ref_el),
        "theo_az_deg": np.degrees(s.theo_az),
        "theo_el_deg": np.degrees(s.theo_el),
        "res_az_before_arcsec": r0[:, 0],
        "res_el_before_arcsec": r0[:, 1],
        "res_az_after_arcsec": r1[:, 0],
        "res_el_after_arcsec": r1[:, 1],
        "res_before_arcsec": np.hypot(r0[:, 0], r0[:, 1]),
        "res_after_arcsec": np.hypot(r1[:, 0], r1[:, 1]),
    }


def residual_table(comp: Comparison) -> pd.DataFrame:
    """One row per sighting: the session row, the reference az/el used, the sky residuals
    before and after the factor graph's calibration (arcsec; after the first method that ran
    when the factor graph did not), its robust weight and whether it rejected the sighting
    (1/0). ``utc``, ``star`` and ``pass_id`` follow when the session has them."""
    import pandas as pd

    s = comp.session
    est = comp.primary
    model = est.model if est is not None else comp.model
    r0 = sky_residuals(s, model, None) / ARCSEC
    if est is not None:
        r1 = sky_residuals(s, est.model, per_sighting_x(est, s.t_s), fixed_of(est)) / ARCSEC
        w = np.ones(s.n) if est.weights is None else np.asarray(est.weights, dtype=float)
    else:
        r1 = np.full_like(r0, np.nan)
        w = np.full(s.n, np.nan)
    df = pd.DataFrame(
        {
            **sighting_columns(s, r0, r1),
            "weight": w,
            "rejected": (~kept_mask(s, comp.reference)).astype(int),
        }
    )
    if s.utc is not None:
        df["utc"] = pd.to_datetime(np.asarray(s.utc)).strftime("%Y-%m-%dT%H:%M:%S.%f")
    if s.star is not None:
        df["star"] = s.star
    if s.pass_id is not None:
        df["pass_id"] = s.pass_id
    return df


def write_residuals_csv(path: str | os.PathLike, df: pd.DataFrame) -> None:
    """Write a residual table atomically (12 significant digits): ``--residuals`` of every run
    (:func:`residual_table` of a single session, :func:`inscal_fg.joint_outputs.
    residual_table` of a joint run)."""
    atomic_write(path, lambda tmp: df.to_csv(tmp, index=False, float_format="%.12g"))


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def sky_grid(ax) -> None:
    """A polar sky plot's grid (r = zenith distance, deg): elevation rings at 90, 60, 30 and 0
    deg, the horizon at the rim, N/E/S/W on the rim (the report's sky map and the pointing
    figure's vector map)."""
    ax.set_rlim(0, 90)
    ax.set_rticks([0, 30, 60, 90])
    ax.set_yticklabels(["90", "60", "30", "0"], fontsize=7)
    ax.set_xticks(np.radians([0, 90, 180, 270]))
    ax.set_xticklabels(["N", "E", "S", "W"])


def _save(fig, path: Path) -> None:
    """Write ``fig`` to ``path`` (atomically) and close it, also when the path is refused or
    the write fails: pyplot keeps every figure it made until it is closed, so a caller that
    catches the error (a library user, a test harness running many commands in one process)
    would otherwise keep the figure and, after 20 of them, get matplotlib's warning."""
    try:
        suffix = path.suffix.lower() or ".png"
        if suffix not in IMAGE_SUFFIXES:  # matplotlib's own error would be a ValueError
            raise InputError(
                located(str(path), None, None, f"a figure cannot be a {suffix} file",
                        f"give one of {', '.join(IMAGE_SUFFIXES)}")
            )  # fmt: skip

        def write(tmp: str) -> None:
            fig.savefig(tmp, dpi=110, format=suffix.lstrip("."))

        atomic_write(path, write)
    finally:
        _pyplot().close(fig)


def figure_residuals(comp: Comparison, path: Path) -> None:
    """Sky residuals against the theodolite's (deck) azimuth and elevation, on which its errors
    depend, and against time: the top two rows before calibration, the bottom two after the
    factor graph's (each row on its own scale); rejected sightings as red crosses."""
    plt = _pyplot()
    df = residual_table(comp)
    rej = df["rejected"].to_numpy().astype(bool)
    xs = [
        (df["theo_az_deg"], "theodolite azimuth, deck (deg)"),
        (df["theo_el_deg"], "theodolite elevation, deck (deg)"),
        (df["t_s"], "time (s)"),
    ]
    method = METHOD_LABELS.get(comp.primary.method, comp.primary.method) if comp.primary else ""
    rows = [
        ("res_az_before_arcsec", "azimuth x cos(el)\nbefore", "0.5"),
        ("res_el_before_arcsec", "elevation\nbefore", "0.5"),
        ("res_az_after_arcsec", f"azimuth x cos(el)\nafter {method}", "C0"),
        ("res_el_after_arcsec", f"elevation\nafter {method}", "C0"),
    ]
    fig, axes = plt.subplots(4, 3, figsize=(13, 10), sharex="col")
    for i, (col, label, color) in enumerate(rows):
        y = df[col].to_numpy(dtype=float)
        kept = y[~rej]
        for j, (x, xname) in enumerate(xs):
            ax = axes[i, j]
            ax.plot(x[~rej], y[~rej], ".", ms=2, color=color, rasterized=True)
            ax.axhline(0.0, color="k", lw=0.5)
            lim = None
            if kept.size and np.all(np.isfinite(kept)):
                lim = 1.1 * max(np.abs(kept).max(), 1e-3)
                ax.set_ylim(-lim, lim)
            if rej.any() and i >= 2:
                yr = y[rej]
                off = lim is not None and bool(np.any(np.abs(yr) > lim))
                if lim is not None:  # outliers drawn on the axis edge, not off scale
                    yr = np.clip(yr, -0.97 * lim, 0.97 * lim)
                label = "rejected (beyond the axis: at its edge)" if off else "rejected"
                ax.plot(x[rej], yr, "x", ms=4, color="C3", label=label)
            ax.tick_params(labelsize=8)
            if i == 3:
                ax.set_xlabel(xname)
            if j == 0:
                ax.set_ylabel(f"{label}\n(arcsec)", fontsize=9)
        rms = float(np.sqrt(np.mean(kept**2))) if kept.size else float("nan")
        axes[i, 2].text(
            0.99,
            0.95,
            f"RMS {rms:.2f}",
            transform=axes[i, 2].transAxes,
            ha="right",
            va="top",
            fontsize=8,
            bbox={"facecolor": "white", "alpha": 0.8, "lw": 0},
        )
    if rej.any():
        axes[2, 0].legend(loc="lower right", fontsize=8)
    name = Path(comp.session_file).name if comp.session_file else ""
    fig.suptitle(f"Sky residuals before / after calibration ({method}): {name}")
    fig.tight_layout()
    _save(fig, path)


def figure_convergence(comp: Comparison, path: Path) -> bool:
    """Each parameter against the number of sightings for every method with a history, the
    factor graph's 1-sigma band shaded, the truth dashed. False when no method has a history."""
    runs = {m: r for m, r in comp.ok_runs().items() if r.estimate.history}
    if not runs:
        return False
    plt = _pyplot()
    params = list(comp.model.params)
    for r in runs.values():
        params += [p for p in r.estimate.model.params if p not in params]
    ncol = 3
    nrow = math.ceil(len(params) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(13, 2.6 * nrow), squeeze=False)
    for ax, p in zip(axes.flat, params, strict=False):
        late: list[np.ndarray] = []  # the last quarter (in n) of each curve sets the y range
        for k, (m, r) in enumerate(runs.items()):
            est = r.estimate
            if p not in est.model.params:
                continue
            j = est.model.index(p)
            h = est.history
            n = np.asarray(h["n"], dtype=float)
            # at most ~400 log-spaced points per curve: the figure stays light for long runs
            keep = np.unique(np.geomspace(1, n.size, min(n.size, 400)).astype(int) - 1)
            n = n[keep]
            x = np.asarray(h["x"], dtype=float)[keep, j] / ARCSEC
            ax.plot(n, x, "-", color=f"C{k}", lw=1.2, label=METHOD_LABELS.get(m, m))
            late.append(x[n >= 0.25 * n.max()])
            sig = h.get("sigma")
            if m == "factor_graph" and sig is not None:
                s = np.asarray(sig, dtype=float)[keep, j] / ARCSEC
                ok = np.isfinite(s)
                ax.fill_between(n[ok], (x - s)[ok], (x + s)[ok], color=f"C{k}", alpha=0.2)
                if ok.any():
                    i_last = np.flatnonzero(ok)[-1]
                    late.append(x[i_last] + np.array([-3.0, 3.0]) * s[i_last])
        t = truth_value(comp.truth, comp.model, p)
        if t is not None:
            ax.axhline(t, color="k", ls="--", lw=0.8, label="truth")
            late.append(np.array([t]))
        vals = np.concatenate(late) if late else np.array([])
        vals = vals[np.isfinite(vals)]
        if vals.size:
            lo, hi = vals.min(), vals.max()
            pad = max(0.5 * (hi - lo), 1.0)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_xscale("log")
        ref = comp.reference
        undetermined = (
            ref is not None
            and ref.determined is not None
            and p in ref.model.params
            and not ref.determined[ref.model.index(p)]
        )
        ax.set_title(p + ("  (undetermined: curves arbitrary)" if undetermined else ""), fontsize=9)
        ax.tick_params(labelsize=8)
    for ax in list(axes.flat)[len(params) :]:
        ax.set_visible(False)
    axes[0, 0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("number of sightings")
    fig.suptitle("Convergence (arcsec); shaded: factor graph 1-sigma")
    fig.tight_layout()
    _save(fig, path)
    return True


def figure_series(comp: Comparison, path: Path) -> bool:
    """Bias time series of the time-varying parameters (every method with a series, the
    factor graph's 1-sigma band, the truth track when the truth file has one)."""
    names: list[str] = []
    for r in comp.ok_runs().values():
        names += [n for n in (r.estimate.series or {}) if n not in names]
    if not names:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(len(names), 1, figsize=(11, 2.8 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=True):
        curves = []
        for k, (m, r) in enumerate(comp.ok_runs().items()):
            pts = (r.estimate.series or {}).get(name)
            if not pts:
                continue
            t = np.array([q["t_s"] for q in pts], dtype=float)
            v = np.array([q["value"] for q in pts], dtype=float)
            s = np.array([np.nan if q.get("sigma") is None else q["sigma"] for q in pts])
            curves.append((k, m, t, v, s))
        tr = (comp.truth or {}).get("series", {}).get(name)
        lo, hi = series_limits(curves, tr)
        clipped = False
        for k, m, t, v, s in curves:
            out = (v < lo) | (v > hi)
            clipped |= bool(out.any())
            ax.plot(t, np.clip(v, lo, hi), "-", color=f"C{k}", lw=1.2,
                    label=METHOD_LABELS.get(m, m))  # fmt: skip
            if out.any():  # a filter's start-up swing: clipped to the axis and marked
                ax.plot(t[v > hi], np.full(int((v > hi).sum()), hi), "^", ms=3, color=f"C{k}")
                ax.plot(t[v < lo], np.full(int((v < lo).sum()), lo), "v", ms=3, color=f"C{k}")
            if m == "factor_graph" and np.isfinite(s).any():
                ax.fill_between(t, v - s, v + s, color=f"C{k}", alpha=0.2)
        if tr:
            ax.plot(tr["t_s"], tr["value"], "k--", lw=0.8, label="truth")
        ax.set_ylim(lo, hi)
        if clipped:
            ax.plot([], [], "^", ms=3, color="0.4", label="beyond the axis (clipped)")
        ax.set_ylabel(f"{name} (arcsec)")
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle("Time-varying parameters")
    fig.tight_layout()
    _save(fig, path)
    return True


def series_limits(
    curves: list[tuple[Any, str, np.ndarray, np.ndarray, np.ndarray]],
    truth: dict[str, Any] | None = None,
) -> tuple[float, float]:
    """A robust y range for the series figure: set by the factor graph's track with its
    2-sigma band and the true track (a filter's start-up swing from its broad prior does not
    stretch it), else by the 1-99 % range of every curve; padded by 15 %."""
    core: list[np.ndarray] = []
    for _, m, _, v, s in curves:
        if m == "factor_graph":
            band = np.where(np.isfinite(s), 2.0 * s, 0.0)
            core += [v - band, v + band]
    if truth:
        core.append(np.asarray(truth["value"], dtype=float))
    if not core:
        core = [np.nanpercentile(v, [1.0, 99.0]) for _, _, _, v, _ in curves if v.size]
    vals = np.concatenate(core) if core else np.zeros(1)
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return -1.0, 1.0
    lo, hi = float(vals.min()), float(vals.max())
    pad = max(0.15 * (hi - lo), 0.5)
    return lo - pad, hi + pad


def write_figures(target: str | os.PathLike, comp: Comparison) -> list[Path]:
    """``--plot``: a file name with an image suffix gets the residual figure; any other path is
    a folder (created if needed) that gets ``residuals.png``, ``convergence.png`` (when a method
    has a history) and ``series.png`` (time-varying parameters). Returns the files written."""
    target = Path(target)
    if target.suffix.lower() in IMAGE_SUFFIXES:
        figure_residuals(comp, target)
        return [target]
    target.mkdir(parents=True, exist_ok=True)
    written = [target / "residuals.png"]
    figure_residuals(comp, written[0])
    if figure_convergence(comp, target / "convergence.png"):
        written.append(target / "convergence.png")
    if figure_series(comp, target / "series.png"):
        written.append(target / "series.png")
    return written
