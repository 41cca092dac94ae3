"""``python -m inscal_fg.compare [SESSION]``: factor graph and Kalman references side by side.

Reads a session CSV (or a TPOINT INDAT file), runs the factor graph (:mod:`inscal_fg.factors`),
the paper's Kalman pipeline and the error-state EKF (:mod:`inscal_fg.kalman_ref`) on the same
sightings, and prints one table: per parameter each method's value (+- sigma where the method
has one), and with a ``NAME.truth.json`` beside the session the truth and every method's error.
Below it: residual RMS before/after, rejected sightings, identifiability warnings, run times.
With no SESSION it runs on the bundled example session. The user guide is docs/compare.md.

Model checks (:mod:`inscal_fg.checks`) run by default: their verdict is the table's first line
and the JSON's ``checks``.

Exit codes: 0 success, 2 bad input (one line, no traceback), 3 the estimate could not be formed,
4 a model check of the delivered estimate (the factor graph's) failed and ``--strict`` was given
(a reference filter's check too with ``--strict-references``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.resources
import inspect
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..estimation.results import Estimate
from ..inputs.session import (
    Session,
    latency_warnings,
    time_origin_utc,  # noqa: F401
)
from ..inputs.stdio import STDIN_NAME, resolve
from ..inputs.tpoint import model_params, read_model
from ..model.frames import (
    ARCSEC,
    DEFAULT_PARAMS,
    INS_PARAMS,
    LATENCY,
    THEODOLITE_PARAMS,
    Model,
)
from ..model.limits import check_weak_sigma
from ..model.priors import parse_prior
from ..model.terms import term_list_text
from ..plumbing import guard
from ..plumbing.errors import EstimationError, InputError, located
from ..plumbing.guard import hold_warning, release_warnings
from ..plumbing.outputs import protect, same_file, to_stdout
from ..reporting import writers
from ..reporting.report import IMAGE_SUFFIXES, load_truth, truth_path_for
from ..reporting.result_object import METHOD_ORDER, Comparison, MethodRun, build_json
from ..reporting.table import format_table
from .command import (  # noqa: F401
    FIGURE_OPTIONS,
    STRICT_EXIT,
    check_consider,
    check_outputs,
    kept_by_fit,
    masked_session,
    parse_consider,
    read_input,
    refuse_instruments,
    selection_options,
    strict_exit,
)

ROBUST_CHOICES = ("huber", "cauchy", "tukey", "none")
HISTORY_POINTS = 20
"""Growing-prefix solutions the factor graph computes for the convergence figure (--plot)."""
PROGRESS_AFTER_S = 2.0
"""Exit code of a run with ``--strict`` whose model checks failed."""
DEFAULT_KNOT_S = 60.0
"""Knot spacing (s) of random walks when --knot-s is not given (the drift module's default)."""


# --------------------------------------------------------------------------------------------
# Option parsing
# --------------------------------------------------------------------------------------------
def build_parser(prog: str = "python -m inscal_fg.compare") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Calibrate the INS and the theodolite from one session with the factor "
        "graph and the Kalman references, and print them side by side.",
        epilog="Exit codes: 0 success, 2 bad input, 3 the estimate could not be formed, "
        "4 a model check of the delivered estimate failed (with --strict; a reference "
        "filter's too with --strict-references). See docs/compare.md.",
    )
    p.add_argument(
        "session",
        nargs="?",
        metavar="SESSION",
        help="session CSV or TPOINT INDAT file (default: the bundled example session)",
    )
    p.add_argument(
        "more_sessions",
        nargs="*",
        metavar="MORE",
        help="more sessions (nights) solved jointly with the first (docs/joint.md)",
    )
    g = p.add_argument_group("model")
    g.add_argument(
        "--params",
        metavar="LIST",
        help="parameters to estimate, comma separated (default: the INS model's usual set; for "
        "a TPOINT file the eight theodolite terms); --list-terms shows the theodolite terms, "
        "TPOINT's among them",
    )
    g.add_argument(
        "--model",
        metavar="FILE.mod",
        help="take the terms to fit (and the values of its '=' fixed terms) from a TPOINT model "
        "file, in TPOINT's names (docs/terms.md); instead of --params",
    )
    g.add_argument(
        "--select-terms",
        nargs="?",
        const="",
        default=None,
        metavar="CANDIDATES",
        help="choose the terms by evidence: a stepwise search over the candidates (term names "
        "or families, comma separated; default basic,low_harmonics) that adds a term only when "
        "it is significant and lowers the cross-validated sky RMS (docs/term_selection.md); "
        "the chosen model is what the run fits and reports",
    )
    g.add_argument(
        "--cross-validate",
        action="store_true",
        help="report the cross-validated sky RMS of the run's model (k folds over stars, the "
        "folds of --select-terms) beside the in-sample one",
    )
    g.add_argument(
        "--cv-folds",
        type=int,
        metavar="K",
        help="folds of --select-terms and --cross-validate (default 5)",
    )
    g.add_argument(
        "--list-terms",
        action="store_true",
        help="print the theodolite terms (names, readings, TPOINT names) and exit",
    )
    g.add_argument(
        "--ins-model",
        choices=tuple(INS_PARAMS) + ("auto",),
        default="euler",
        help="INS error model (default euler); auto: fit both, keep level only when it fits "
        "significantly better, and report the choice",
    )
    g.add_argument(
        "--prior",
        action="append",
        default=[],
        metavar="NAME=VALUE+-SIGMA",
        help="prior on a parameter in arcsec, e.g. tilt_stbd=0+-5 (repeatable)",
    )
    g.add_argument("--robust", choices=ROBUST_CHOICES, default="huber")
    g.add_argument(
        "--random-walk",
        action="append",
        default=[],
        metavar="NAME=Q",
        help="make NAME a random walk of intensity Q arcsec/sqrt(s) (repeatable); 'auto': find "
        "the drifting parameters and their Q from the data (maximum likelihood)",
    )
    g.add_argument("--knot-s", type=float, metavar="S", help="knot spacing of random walks (s)")
    g.add_argument(
        "--consider",
        metavar="auto|off|NAME=Q,...",
        help="sigmas under undetected slow drift (the consider covariance of the constant fit; "
        "docs/sigmas_under_drift.md): auto (default: walks of INS terms and tilts whose "
        "likelihood ratio passes a Bonferroni test), off (the model-based sigma), or stated "
        "intensities NAME=Q arcsec/sqrt(s) of INS terms and tilts, e.g. eps_n=0.008,eps_e=0.008",
    )
    g.add_argument(
        "--process",
        action="append",
        default=[],
        metavar="NAME=KIND:K=V,...",
        help="make NAME its constant plus a Gauss-Markov process (repeatable): gm1:tau_s=S,"
        "sigma_arcsec=A or gm2:zeta=Z,period_s=S,sigma_arcsec=A (optional knot_s=S), e.g. "
        "tilt_bow=gm2:zeta=0.1,period_s=8,sigma_arcsec=5 (dynamic deck flexure; docs/drift.md)",
    )
    g.add_argument(
        "--per-session",
        metavar="LIST",
        help="several sessions: terms estimated per session (default: the INS terms); "
        "docs/joint.md",
    )
    g.add_argument(
        "--shared",
        metavar="LIST",
        help="several sessions: INS terms shared by all sessions (default: per session)",
    )
    g.add_argument(
        "--trust-sigmas",
        action="store_true",
        help="keep the session's sigma columns even when the residuals say they are too small "
        "(by default the covariance is then scaled by s0^2)",
    )
    g.add_argument(
        "--weak-sigma-arcsec",
        type=float,
        default=60.0,
        metavar="S",
        help="a determined parameter whose sigma exceeds S arcsec is flagged weak (default 60)",
    )
    g.add_argument(
        "--methods",
        default=None,  # None: every method (a joint run tells a given list from the default)
        metavar="LIST",
        help=f"estimators to run (default: {','.join(METHOD_ORDER)})",
    )
    i = p.add_argument_group("input")
    i.add_argument("--format", choices=("auto", "csv", "tpoint"), default="auto")
    i.add_argument(
        "--azimuth-zero",
        choices=("north", "south"),
        default="north",
        help="azimuth origin of a TPOINT file (TPOINT's own default is north)",
    )
    i.add_argument("--sort", action="store_true", help="sort sightings by time if not in order")
    i.add_argument(
        "--truth",
        action="append",
        metavar="TRUTH.json",
        help="truth file (default: NAME.truth.json); several sessions: one per session, in "
        "session order (repeat the option)",
    )
    i.add_argument("--no-truth", action="store_true", help="ignore a truth file beside the session")
    i.add_argument(
        "--mask",
        metavar="N,M,...",
        help="leave these records out of the fit: INDAT record numbers (1-based, as TPOINT "
        "counts; ';' lines count), a CSV's data rows (docs/stars_and_tpoint.md)",
    )
    i.add_argument(
        "--unmask",
        metavar="N,...",
        help="bring back records the INDAT file masks (its ';' lines), by record number",
    )
    i.add_argument(
        "--list-stars",
        action="store_true",
        help="print every star's residuals before and after the fit, in units of the fit's "
        "sigma (flagged beyond 3)",
    )
    c = p.add_argument_group("calibrations over time (docs/compare.md)")
    c.add_argument(
        "--prior-from",
        metavar="CAL.json",
        help="a previous calibration (values and full covariance) as the factor graph's prior",
    )
    c.add_argument(
        "--prior-inflate",
        type=float,
        metavar="K",
        help="multiply the --prior-from sigmas by K (default 1: the previous session as it was)",
    )
    c.add_argument(
        "--prior-instrument",
        metavar="NAME",
        help="a joint calibration (several instruments) in --prior-from/--previous: take this "
        "instrument's terms; in a joint run: the instrument of a one-instrument calibration",
    )
    c.add_argument(
        "--prior-session",
        metavar="N|none",
        help="a joint calibration of several sessions in --prior-from/--previous of one "
        "session: take session N's per-session (INS) terms, or none of them",
    )
    c.add_argument(
        "--previous",
        metavar="CAL.json",
        help="hold the new calibration against a previous one: difference, its sigma, verdict",
    )
    c.add_argument(
        "--change-threshold",
        type=float,
        metavar="Z",
        help="--previous: |difference| / sigma above which a term is changed (default 3)",
    )
    o = p.add_argument_group("output")
    o.add_argument(
        "--json",
        metavar="OUT.json",
        help="write every number as one JSON object ('-': to stdout, instead of the table)",
    )
    o.add_argument("--residuals", metavar="OUT.csv", help="write the per-sighting residuals")
    o.add_argument(
        "--plot", metavar="OUT.png|DIR", help="residual figure, or a folder for all figures"
    )
    o.add_argument(
        "--save-calibration",
        metavar="CAL.json",
        help="write the factor graph's parameters, covariance and model for inscal_fg.apply",
    )
    o.add_argument(
        "--report",
        metavar="OUT.html",
        help="one self-contained HTML report (figures embedded) to hand in; prints to PDF",
    )
    o.add_argument(
        "--save-tpoint-model",
        "--tpoint-model",
        dest="tpoint_model",
        metavar="OUT.mod",
        help="write the factor graph's theodolite terms as a TPOINT model file: TPOINT's names, "
        "signs and sigma convention, --model's order, fixed and '&' terms",
    )
    o.add_argument(
        "--strict",
        action="store_true",
        help="exit with code 4 when a model check of the delivered estimate (the factor "
        "graph's) fails (for pipelines); the references' health is reported, not counted",
    )
    o.add_argument(
        "--strict-references",
        action="store_true",
        help="as --strict, and the reference filters' checks (paper KF, EKF) count too",
    )
    o.add_argument(
        "--quiet",
        action="store_true",
        help="no table, no progress (errors and warnings still go to stderr)",
    )
    return p


def parse_priors(items: list[str]) -> dict[str, tuple[float, float]]:
    """``--prior`` values -> ``{NAME: (value_arcsec, sigma_arcsec)}`` via priors.parse_prior."""
    if not items:
        return {}

    out: dict[str, tuple[float, float]] = {}
    for item in items:
        name, value, sigma = parse_prior(item)
        if name in out:
            raise InputError(located(None, None, "--prior", f"{name} given twice", "give it once"))
        out[name] = (float(value), float(sigma))
    return out


def build_model(
    args: argparse.Namespace, session: Session, tpoint_model: Any = None
) -> tuple[Model, dict[str, float]]:
    """The parameter set and the fixed values (``{NAME: arcsec}``): ``--model``'s terms (after
    the INS model's three parameters when the session has INS attitude: TPOINT has no INS
    terms), else ``--params``, else the usual set of the INS model, else (TPOINT, a static
    mount) the eight theodolite terms."""
    if tpoint_model is not None:
        if args.params:
            raise InputError(
                located(None, None, "--model", "given with --params", "give one of them")
            )
        names, fixed = model_params(tpoint_model, args.azimuth_zero, args.model)
        if not names:
            raise InputError(located(args.model, None, None, "every term is fixed", "fit one"))
        moving = any(np.any(a != 0) for a in (session.roll, session.pitch, session.heading))
        if moving:  # a ship: the INS biases are unknowns too
            names = INS_PARAMS[args.ins_model] + tuple(names)
        try:
            return Model(args.ins_model, names), fixed
        except ValueError as err:
            raise InputError(located(args.model, None, None, str(err), "fix the file")) from None
    if args.params:
        names = tuple(n.strip() for n in args.params.replace(" ", ",").split(",") if n.strip())
        if not names:
            raise InputError(located(None, None, "--params", "empty list", "name parameters"))
    elif session.mount == "fixed":  # no INS: the theodolite's (the mount's) terms only
        names = THEODOLITE_PARAMS
    else:
        names = DEFAULT_PARAMS[args.ins_model]
    try:
        return Model(args.ins_model, names), {}
    except ValueError as err:
        raise InputError(located(None, None, "--params", str(err), "fix the list")) from None


# --------------------------------------------------------------------------------------------
# Reading the input
# --------------------------------------------------------------------------------------------
@contextlib.contextmanager
def session_path(arg: str | None) -> Iterator[tuple[str, bool]]:
    """The session file to read (the bundled example when ``arg`` is None) and whether it is
    the bundled one."""
    if arg is not None and not arg.strip():
        raise InputError("SESSION is an empty path; give a session file (or none for the example)")
    if arg is not None:
        yield str(resolve(arg)), False  # '-': standard input, read once, named <stdin>
        return
    res = importlib.resources.files("inscal_fg") / "data" / "example_session.csv"
    if not res.is_file():
        raise InputError(
            "the bundled example session is missing from this installation; give a SESSION file"
        )
    with importlib.resources.as_file(res) as p:
        yield str(p), True


# --------------------------------------------------------------------------------------------
# Running the estimators
# --------------------------------------------------------------------------------------------
class Progress:
    """Elapsed-time display on stderr for long steps: shown only when stderr is a terminal
    and a step has run longer than :data:`PROGRESS_AFTER_S`; erased when the step ends.

    ``with progress.step(label) as note:`` -- ``note(stage, done, total)`` (the signature of
    ``factors.solve``'s ``progress``) adds the estimator's own stage to the line. A background
    thread refreshes the line between the estimator's callbacks (GTSAM holds the GIL while it
    optimizes, so the clock may pause during a long iteration)."""

    def __init__(self, enabled: bool, stream: Any = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()

    @contextlib.contextmanager
    def step(self, label: str) -> Iterator[Callable[[str, int, int], None]]:
        state = {"detail": "", "width": 0}
        lock = threading.Lock()
        t0 = time.perf_counter()

        def show() -> None:
            dt = time.perf_counter() - t0
            if dt < PROGRESS_AFTER_S:
                return
            with lock:
                text = f"  {label}{state['detail']} ... {dt:5.1f} s"
                self.stream.write("\r" + text.ljust(state["width"]))
                self.stream.flush()
                state["width"] = max(state["width"], len(text))

        def note(stage: str, done: int, total: int) -> None:
            state["detail"] = f" ({stage} {done}/{total})" if total else f" ({stage})"
            show()

        if not self.enabled:
            yield lambda stage, done, total: None
            return
        stop = threading.Event()

        def loop() -> None:
            while not stop.wait(0.25):
                show()

        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        try:
            yield note
        finally:
            stop.set()
            thread.join()
            if state["width"]:
                self.stream.write("\r" + " " * state["width"] + "\r")
                self.stream.flush()


def _accepted_kwargs(fn: Callable[..., Any], kwargs: dict[str, Any]) -> tuple[dict, list[str]]:
    """Split kwargs into those ``fn`` accepts and the names it does not."""
    params = inspect.signature(fn).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return kwargs, []
    ok = {k: v for k, v in kwargs.items() if k in params}
    return ok, [k for k in kwargs if k not in params]


def _not_supported(method: str, missing: list[str]) -> InputError:
    opts = ", ".join("--" + m.replace("_", "-") for m in missing)
    return InputError(
        f"{opts}: not supported yet by the {method} estimator in this version; run without it"
    )


def run_factor_graph(session: Session, model: Model, opts: dict[str, Any]) -> Estimate:
    """``factors.solve`` with the options of this run; with random walks,
    ``drift.solve_drift`` (batch smoothing over knots: the one solver, ``factors.solve_problem``,
    on the session's labelled problem, each walk reported at the last sighting); with
    processes, ``joint.solve_process`` (the same solver)."""
    from ..estimation import factors

    common: dict[str, Any] = {  # what every one of the three solves takes from the options
        "priors": opts["priors"] or None,
        "robust": opts["robust"],
        "sigma_arcsec": opts["sigma_arcsec"],
        "trust_sigmas": opts.get("trust_sigmas", False),
        "weak_sigma_arcsec": opts.get("weak_sigma_arcsec", 60.0),
    }
    if opts.get("process"):  # constants plus processes: the labelled problem, the one solver
        from ..estimation.joint import solve_process

        est = solve_process(
            session,
            model,
            opts["process"],
            **common,
            fixed=opts.get("fixed") or None,
            prior_gaussian=opts.get("prior_gaussian"),
        )
        if opts.get("fixed"):
            est.info.setdefault("fixed_arcsec", dict(opts["fixed"]))
        return est
    if opts["random_walk"]:
        try:
            from ..estimation.drift import solve_drift
        except ImportError:
            raise _not_supported("factor_graph", ["random_walk"]) from None
        return solve_drift(
            session,
            model,
            opts["random_walk"],
            opts["knot_s"],
            **common,
            progress=opts.get("progress"),
            **({"fixed": opts["fixed"]} if opts.get("fixed") else {}),
            prior_gaussian=opts.get("prior_gaussian"),
        )
    kwargs: dict[str, Any] = {**common, "progress": opts.get("progress")}
    if opts.get("fixed"):
        kwargs["fixed"] = opts["fixed"]
    if opts.get("prior_gaussian") is not None:
        kwargs["prior_gaussian"] = opts["prior_gaussian"]
    if opts["history"]:
        kwargs["history_points"] = HISTORY_POINTS
    ok, _ = _accepted_kwargs(factors.solve, kwargs)
    try:
        est = factors.solve(session, model, **ok)
        if opts.get("fixed"):
            est.info.setdefault("fixed_arcsec", dict(opts["fixed"]))
        return est
    except RuntimeError as err:
        if "history_points" not in ok:
            raise
        # the solver's own growing-prefix solutions (for the convergence figure) failed: solve
        # without them, then build the history from full solves of the prefixes, and say so
        ok.pop("history_points")
        est = factors.solve(session, model, **ok)
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        est.info["history_note"] = (
            "the convergence figure's prefixes were solved one by one (the solver's own "
            f"history failed: {first})"
        )
        est.history = prefix_history(session, model, est, opts["priors"] or None)
        return est


def prefix_history(
    session: Session,
    model: Model,
    final: Estimate,
    priors: dict[str, tuple[float, float]] | None,
    points: int = 12,
) -> dict[str, Any]:
    """The factor graph on growing time-ordered prefixes of the sightings it kept
    (``points`` log-spaced sizes, least squares warm-started from the previous prefix):
    ``{"n", "x", "sigma"}`` for the convergence figure; NaN where a prefix cannot be solved or
    leaves a parameter undetermined."""
    from ..estimation import factors

    kept = ~np.isin(session.row, np.asarray(final.rejected_rows, dtype=int))
    order = np.argsort(session.t_s, kind="stable")
    order = order[kept[order]]
    n_min = min(order.size, max(2 * model.k, 10))
    ns = np.unique(np.round(np.geomspace(n_min, order.size, points)).astype(int))
    xs, sigmas = [], []
    x = np.zeros(model.k)
    for n in ns:
        try:
            e = factors.solve(session.subset(order[:n]), model, priors=priors, robust="none", x0=x)
            x = e.x
            sig = e.sigma() if e.cov is not None else np.full(model.k, np.nan)
            xs.append(np.where(e.determined if e.determined is not None else True, x, np.nan))
        except (EstimationError, RuntimeError):
            xs.append(np.full(model.k, np.nan))
            sig = np.full(model.k, np.nan)
        sigmas.append(sig)
    return {"n": ns, "x": np.array(xs), "sigma": np.array(sigmas)}


def run_kalman_paper(session: Session, model: Model, opts: dict[str, Any]) -> Estimate:
    """The paper's pipeline (INS offsets only; theodolite taken as calibrated, i.e. zero)."""
    from ..estimation.kalman_ref import paper_pipeline as fn

    heading = INS_PARAMS[model.ins_model][2]  # dheading | eps_d: the paper's second calibration
    kwargs = {"ins_model": model.ins_model, "estimate_heading": heading in model.params}
    ok, _ = _accepted_kwargs(fn, kwargs)
    est = fn(session, **ok)
    est.weak_sigma_arcsec = float(opts.get("weak_sigma_arcsec", 60.0))
    if opts.get("process"):
        est.info["process_note"] = PROCESS_IGNORED
    if LATENCY in model.params or (opts.get("fixed") or {}).get(LATENCY):
        est.info["latency"] = (
            "ignored: the paper's pipeline has no time-delay term (it takes the logged attitude "
            "as the attitude at the sighting)"
        )
    return est


def run_ekf(session: Session, model: Model, opts: dict[str, Any]) -> Estimate:
    """The error-state EKF on the same parameter set and priors as the factor graph."""
    from ..estimation.kalman_ref import ekf as fn

    kwargs: dict[str, Any] = {
        "priors": opts["priors"] or None,
        "sigma_arcsec": opts["sigma_arcsec"],
        "weak_sigma_arcsec": opts.get("weak_sigma_arcsec", 60.0),
    }
    if opts["random_walk"]:
        kwargs["random_walk"] = opts["random_walk"]  # the track comes back per sighting
    if opts.get("fixed"):
        kwargs["fixed_arcsec"] = opts["fixed"]
    ok, missing = _accepted_kwargs(fn, kwargs)
    if "random_walk" in missing:
        raise _not_supported("ekf", ["random_walk"])
    est = fn(session, model, **ok)
    if opts["random_walk"]:
        keep_per_sighting_track(est, session, opts["knot_s"] or DEFAULT_KNOT_S)
    if opts.get("process"):
        est.info["process_note"] = PROCESS_IGNORED
    return est


PROCESS_IGNORED = (
    "--process ignored: this filter fits the terms as constants (the factor graph models the "
    "processes)"
)


def keep_per_sighting_track(est: Estimate, session: Session, knot_s: float) -> None:
    """A filter's per-sighting track: keep it exactly for the residuals
    (``est.info["x_per_sighting_rad"]``, (N, k), what the filter held at each sighting) and thin
    the reported ``series`` to the last sighting of each ``knot_s`` interval."""
    x = np.tile(np.asarray(est.x, dtype=float), (session.n, 1))
    cell = np.floor((session.t_s - session.t_s.min()) / knot_s)
    last = np.flatnonzero(np.r_[cell[1:] != cell[:-1], True])
    for name, pts in list(est.series.items()):
        if name not in est.model.params or len(pts) != session.n:
            continue  # already thinned (or not per sighting): keep as given
        x[:, est.model.index(name)] = np.array([q["value"] for q in pts], dtype=float) * ARCSEC
        est.series[name] = [pts[i] for i in last]
    est.info["x_per_sighting_rad"] = x


RUNNERS: dict[str, Callable[[Session, Model, dict[str, Any]], Estimate]] = {
    "factor_graph": run_factor_graph,
    "kalman_paper": run_kalman_paper,
    "ekf": run_ekf,
}


def run_methods(
    session: Session, model: Model, methods: list[str], opts: dict[str, Any], progress: Progress
) -> dict[str, MethodRun]:
    """Run each method; a filter's estimation error (or crash) is reported in its entry, not
    raised (the factor graph's is raised: exit 3). Bad options (InputError) are raised for
    every method."""
    runs: dict[str, MethodRun] = {}
    for name in methods:
        if name == "kalman_paper" and not any(
            p in INS_PARAMS[model.ins_model] for p in model.params
        ):
            runs[name] = MethodRun(
                name,
                status="not_applicable",
                error=(
                    "the paper's pipeline estimates attitude offsets; a fixed mount has none"
                    if session.mount == "fixed"
                    else "the paper's pipeline estimates INS offsets and none are in --params"
                ),
            )
            continue
        t0 = time.perf_counter()
        try:
            with progress.step(f"running {name}") as note:
                est = RUNNERS[name](session, model, {**opts, "progress": note})
        except EstimationError as err:
            if name == "factor_graph":
                raise EstimationError(f"factor graph: {err}") from None
            runs[name] = MethodRun(
                name, status="failed", error=str(err), time_s=time.perf_counter() - t0
            )
            continue
        except InputError:
            raise
        except ImportError as err:
            runs[name] = MethodRun(
                name, status="not_applicable", error=f"not available in this installation ({err})"
            )
            continue
        except Exception as err:  # a reference filter's crash must not hide the factor graph
            if name == "factor_graph":
                raise
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            runs[name] = MethodRun(
                name,
                status="failed",
                error=f"internal error ({type(err).__name__}: {first}); please report it",
                time_s=time.perf_counter() - t0,
            )
            continue
        runs[name] = MethodRun(name, estimate=est, time_s=time.perf_counter() - t0)
    return runs


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None, prog: str = "python -m inscal_fg.compare") -> int:
    """Run the comparison; returns the exit code (0, 2 bad input, 3 estimation failed, 4 a
    model check failed with ``--strict``)."""

    words = list(sys.argv[1:] if argv is None else argv)
    return guard.run(build_parser(prog), lambda args: _main(args, words), words)


def _main(args: argparse.Namespace, argv: list[str]) -> int:
    """parse -> problem -> solve -> check -> write (a joint run, after the parse: the same
    steps in :func:`inscal_fg.joint_cli.run`, with the same solver)."""
    if args.list_terms:
        sys.stdout.write(term_list_text())
        return 0
    opt = parse_options(args)
    selection_options(args, opt.rw_auto, opt.ins_auto)
    if args.cross_validate and "factor_graph" not in opt.methods:
        raise InputError(
            "--cross-validate evaluates the factor graph's model; keep factor_graph in --methods"
        )
    from .joint_cli import wants_joint

    if wants_joint(args):  # several sessions or instruments: one joint graph (docs/joint.md)
        from .joint_cli import run as run_joint

        args.random_walk = args.random_walk + (["auto"] if opt.rw_auto else [])
        args.ins_model = "auto" if opt.ins_auto else args.ins_model
        args.truth = opt.truths
        return run_joint(args, argv, run_references)
    problem = read_problem(args, opt)
    refuse_instruments(args, [problem.session])
    selected = select_model(problem, args) if args.selection_candidates is not None else None
    comp, progress = solve(problem, opt, args, argv)
    model_count_warning(problem, comp, args.model)
    with progress.step("model checks"):
        comp.checks = run_model_checks(comp, opt.consider)
    numbers = build_json(comp)
    over_time_numbers(problem.over_time, numbers)
    if selected is not None:
        numbers["term_selection"] = selected
    if args.cross_validate:
        numbers["cross_validation"] = cross_validate(problem, comp, args)
    return write(numbers, comp, problem, args, progress)


def select_model(problem: Problem, args: argparse.Namespace) -> dict[str, Any]:
    """``--select-terms``: the search (inscal_fg/estimation/selection.py) on the sightings a
    fit of the run's model keeps (``--robust`` as given), from that model; the chosen model
    replaces it (a ``--model`` file's layout is then not the output's: the chosen terms are
    written in TPOINT's order). Returns the ``term_selection`` object."""
    from ..estimation import factors, selection

    session, model = problem.session, problem.model

    def kept_of(m: Model) -> list[np.ndarray]:
        est = factors.solve(
            session,
            m,
            robust=args.robust,
            fixed=problem.fixed or None,
            weak_sigma_arcsec=float(args.weak_sigma_arcsec),
        )
        return kept_by_fit(est, [session])

    kept = kept_of(model)
    passes = 0
    for passes in range(1, selection.MAX_PASSES + 1):  # noqa: B007 (reported)
        data = selection.run_data([session], kept, model.ins_model, problem.fixed, k=args.cv_k)
        names, block = selection.search_run(
            data,
            model.params,
            args.selection_candidates,
            k=args.cv_k,
            weak_sigma_arcsec=float(args.weak_sigma_arcsec),
        )
        again = kept_of(Model(model.ins_model, tuple(names)))  # the sightings searched on
        if all(np.array_equal(a, b) for a, b in zip(again, kept, strict=True)):
            break
        kept = again
    block["passes"] = passes
    block["rejected_rows"] = [int(r) for r in session.row[~kept[0]]]
    problem.model = Model(model.ins_model, tuple(names))
    problem.tpoint_model = None
    return block


def cross_validate(problem: Problem, comp: Comparison, args: argparse.Namespace) -> dict:
    """``--cross-validate``: the cross-validated sky RMS of the factor graph's model on the
    sightings it kept (its rejected rows left out), from its estimate."""
    from ..estimation import selection

    est = comp.runs["factor_graph"].estimate
    data = selection.run_data(
        [problem.session],
        kept_by_fit(est, [problem.session]),
        est.model.ins_model,
        problem.fixed,
        k=args.cv_k,
    )
    x0 = dict(zip(est.model.params, (float(v) for v in est.x), strict=True))
    return selection.cross_validation_block(data, est.model.params, x0, k=args.cv_k)


def model_count_warning(problem: Problem, comp: Comparison, model_path: str | None) -> None:
    """A ``--model`` file whose header counts another number of stars than the fit uses: one
    warning naming both (issue 24: "16 when 17 records are read")."""
    from ..inputs.masks import header_count_warning

    mod, est = problem.tpoint_model, comp.reference
    if mod is None or est is None:
        return
    n_used = int(problem.session.n - len(est.rejected_rows))
    text = header_count_warning(str(model_path), mod.n_obs, problem.session.n, n_used)
    if text:
        print(f"warning: {text}", file=sys.stderr)


@dataclass
class Options:
    """What the command line asks, checked before any input is read: the methods (the table's
    order), the ``auto`` requests of ``--random-walk`` and ``--ins-model`` and the truth files;
    the random walks and priors of a single run (parsed after the joint branch)."""

    methods: list[str]
    rw_auto: bool
    ins_auto: bool
    truths: list[str]
    random_walk: dict[str, float] = field(default_factory=dict)
    priors: dict[str, tuple[float, float]] = field(default_factory=dict)
    process: dict[str, Any] = field(default_factory=dict)
    """``--process``: {NAME: :class:`inscal_fg.process.ProcessSpec`}."""
    masks: dict[str, Any] = field(default_factory=dict)
    consider: Any = "auto"
    """``--consider``: ``"auto"``, ``"off"`` or stated intensities ``{NAME: Q arcsec/sqrt(s)}``
    (:func:`parse_consider`)."""


def parse_options(args: argparse.Namespace) -> Options:
    """The options' own checks (one line, exit 2, before any file is read); ``args`` is
    normalized in place (``--random-walk auto`` and ``--ins-model auto`` taken out, the
    ``--params`` of auto in euler's names, one ``--truth`` as a path)."""
    text = ",".join(METHOD_ORDER) if args.methods is None else args.methods
    requested = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in requested if m not in METHOD_ORDER]
    methods = [m for m in METHOD_ORDER if m in requested]  # the table's order is fixed
    if unknown or not methods:
        raise InputError(
            located(
                None,
                None,
                "--methods",
                f"unknown method(s) {unknown}",
                f"choose from {','.join(METHOD_ORDER)}",
            )
        )
    if args.save_calibration and "factor_graph" not in methods:
        raise InputError(
            "--save-calibration saves the factor graph's estimate; keep factor_graph in --methods"
        )
    rw_auto = "auto" in [v.strip() for v in args.random_walk]
    args.random_walk = [v for v in args.random_walk if v.strip() != "auto"]
    ins_auto = args.ins_model == "auto"
    if ins_auto:
        args.ins_model = "euler"
        if args.params:  # either model's INS names: auto starts from euler's (and maps back)
            from ..diagnostics.checks import to_ins_model

            names = [n.strip() for n in args.params.replace(" ", ",").split(",") if n.strip()]
            args.params = ",".join(to_ins_model(names, "euler"))
    if args.knot_s is not None and not (args.random_walk or rw_auto):
        raise InputError(
            located(
                None,
                None,
                "--knot-s",
                "given without --random-walk",
                "declare a random walk, e.g. --random-walk dheading=0.05",
            )
        )
    if args.knot_s is not None and not (np.isfinite(args.knot_s) and args.knot_s > 0):
        raise InputError(
            located(
                None, None, "--knot-s", "must be a positive number of seconds", "e.g. --knot-s 60"
            )
        )
    from ..estimation.process import parse_process

    process = parse_process(args.process, allow_auto=True)
    if process and (args.random_walk or rw_auto):
        raise InputError(
            located(None, None, "--process", "given with --random-walk",
                    "give one of the two (a term is a random walk or a process)")
        )  # fmt: skip
    if process and ins_auto:
        raise InputError(
            located(None, None, "--process", "given with --ins-model auto",
                    "choose the INS model (--ins-model euler or level)")
        )  # fmt: skip
    if process and args.prior_from:
        raise InputError(
            located(None, None, "--process", "with --prior-from is not supported yet",
                    "drop one of them")
        )  # fmt: skip
    args.weak_sigma_arcsec = check_weak_sigma(args.weak_sigma_arcsec)
    if args.truth and args.no_truth:
        raise InputError(
            located(None, None, "--no-truth", "given with --truth", "give one of the two")
        )
    truths = list(args.truth or [])
    args.truth = truths[0] if len(truths) == 1 else None
    consider = parse_consider(args.consider)
    if isinstance(consider, dict) and (process or args.random_walk or rw_auto):
        raise InputError(
            located(None, None, "--consider", "stated walks with --random-walk or --process",
                    "the fit models its drift there; drop one of them")
        )  # fmt: skip
    return Options(methods, rw_auto, ins_auto, truths, process=process, consider=consider)


@dataclass
class Problem:
    """A single run's inputs, read and accepted: the session (``path`` as given, ``bundled``
    the example), its truth (or None), the TPOINT model file (or None), the model and its held
    values, the calibrations over time (``--prior-from``, ``--previous``)."""

    path: str
    bundled: bool
    session: Session
    truth: dict[str, Any] | None
    truth_file: str
    has_truth: bool
    tpoint_model: Any
    model: Model
    fixed: dict[str, float]
    over_time: dict[str, Any]


def read_problem(args: argparse.Namespace, opt: Options) -> Problem:
    """Read the session (and its truth, the model file, the previous calibrations), check the
    output paths against the inputs, build the model; the reading's warnings are released
    once every input is accepted."""
    if len(opt.truths) > 1:
        raise InputError(
            located(None, None, "--truth", f"given {len(opt.truths)} times for one session",
                    "give it once (one truth file per session)")
        )  # fmt: skip
    from ..estimation.drift import parse_random_walk

    opt.random_walk = parse_random_walk(args.random_walk)
    opt.priors = parse_priors(args.prior)

    with session_path(args.session) as (path, bundled):
        truth_file = args.truth or str(truth_path_for(path))
        has_truth = os.path.isfile(truth_file) and not args.no_truth
        if path == STDIN_NAME and not args.truth:  # no file beside standard input
            has_truth = False
        if args.truth and not has_truth:
            raise InputError(located(args.truth, None, None, "no such file", "check --truth"))
        inputs = [path] + ([truth_file] if has_truth else [])
        outputs = writers.requested(args)  # every registered output (inscal_fg.writers)
        inputs += [f for f in (args.prior_from, args.previous, args.model) if f]
        check_outputs(outputs, inputs)

        if any(to_stdout(o) for o in outputs.values()):  # that output is stdout: no table
            args.quiet = True
        protect(*inputs)
        with Progress(enabled=not args.quiet).step("reading the session") as note:
            session = read_input(path, args.format, args.azimuth_zero, args.sort, note,
                                 digest=bool(args.save_calibration))  # fmt: skip
        truth = None
        if has_truth and args.truth:
            truth = load_truth(truth_file)
        elif has_truth:  # a file that happens to sit beside the session: never blocks the run
            try:
                truth = load_truth(truth_file)
            except InputError as err:
                hold_warning(
                    f"{err} -- not a truth file of this tool, ignored (--no-truth silences this)"
                )
                has_truth = False
    session, opt.masks = masked_session(session, args, opt.random_walk, opt.rw_auto)
    for w in session.warnings:  # printed once every input is accepted (guard.hold_warning)
        hold_warning(w)
    if session.n == 0:
        raise InputError(located(path, None, None, "no sightings", "give a session with data"))

    tpoint_model = None
    if args.model:
        tpoint_model = read_model(args.model)
    model, fixed = build_model(args, session, tpoint_model)
    if LATENCY in model.params or (fixed or {}).get(LATENCY):
        for w in latency_warnings(session):
            hold_warning(w)
    for name in list(opt.priors) + list(opt.random_walk) + list(opt.process):
        if name not in model.params:
            raise InputError(
                located(
                    None,
                    None,
                    "--prior"
                    if name in opt.priors
                    else ("--random-walk" if name in opt.random_walk else "--process"),
                    f"{name} is not an estimated parameter ({' '.join(model.params)})",
                    "add it to --params or drop the option",
                )
            )
    check_consider(opt.consider, model, [session])
    over_time = calibrations_over_time(args, model, opt.methods)
    release_warnings()  # the inputs are accepted: the reading's warnings, before the work
    return Problem(
        path, bundled, session, truth, truth_file, has_truth, tpoint_model, model, fixed, over_time
    )


def walks_left_in_prior(problem: Problem, random_walk: dict[str, float], where: Any) -> Any:
    """``--prior-from`` beside random walks (given, or chosen by auto): a walking parameter
    takes no prior, the rest keep theirs, as in a joint run
    (:func:`inscal_fg.calibration.walks_out_of_prior`); the JSON's ``prior_from`` block says
    what was used. Refused in one line when every parameter the prior carried walks."""
    from ..calfile.calibration import walks_out_of_prior

    left, note = walks_out_of_prior(problem.over_time["prior_gaussian"], list(random_walk), where)
    if note is None:
        return left
    if left is None:
        raise InputError(
            located(where, None, "params_order",
                    "every parameter it carries is a random walk in this run, so nothing is "
                    "left of the prior", "drop --prior-from or a --random-walk")
        )  # fmt: skip
    problem.over_time["prior_gaussian"] = left
    block = problem.over_time.get("prior_block")
    if block is not None:
        block["params"] = list(left.names)
        block["mean_arcsec"] = [float(v) for v in left.mean_arcsec]
        block["notes"].append(note)
    return left


def solve(
    problem: Problem, opt: Options, args: argparse.Namespace, argv: list[str]
) -> tuple[Comparison, Progress]:
    """Every method asked for on the problem (the model chosen first under ``auto``); the
    runs as a :class:`~inscal_fg.report.Comparison`. EstimationError when none gives an
    estimate."""
    session, model = problem.session, problem.model
    opts = {
        "prior_gaussian": problem.over_time["prior_gaussian"],
        "priors": opt.priors,
        "robust": args.robust,
        "sigma_arcsec": None,
        "random_walk": opt.random_walk,
        "process": opt.process,
        "knot_s": args.knot_s,
        "trust_sigmas": bool(args.trust_sigmas),
        "weak_sigma_arcsec": float(args.weak_sigma_arcsec),
        "fixed": problem.fixed,
        "history": bool(args.report)
        or (bool(args.plot) and Path(args.plot).suffix.lower() not in IMAGE_SUFFIXES),
    }
    progress = Progress(enabled=not args.quiet)
    auto: dict[str, Any] = {}
    random_walk = opt.random_walk
    if opt.ins_auto or opt.rw_auto:
        with progress.step("choosing the model (auto)"):
            model, knot_s = choose_auto(session, model, opts, opt.ins_auto, opt.rw_auto, auto)
        opts["knot_s"] = knot_s
        random_walk = opts["random_walk"]
    if any(spec.auto for spec in opt.process.values()):
        with progress.step("fitting the processes' hyperparameters (auto)"):
            opts["process"] = choose_process_auto(session, model, opts, auto)
    if opts["prior_gaussian"] is not None and random_walk:  # given or chosen by auto
        opts["prior_gaussian"] = walks_left_in_prior(problem, random_walk, args.prior_from)
    runs = run_methods(session, model, opt.methods, opts, progress)
    for name, run in runs.items():
        if run.estimate is not None and run.estimate.info.get("history_note"):
            print(f"warning: {name}: {run.estimate.info['history_note']}", file=sys.stderr)
    if not any(r.status == "ok" for r in runs.values()):
        why = "; ".join(f"{m}: {r.error}" for m, r in runs.items())
        raise EstimationError(f"no method produced an estimate ({why})")
    comp = Comparison(
        session=session,
        model=model,
        runs=runs,
        session_file=str(problem.path),
        bundled=problem.bundled,
        robust=args.robust,
        priors=opt.priors,
        random_walk=random_walk,
        knot_s=args.knot_s,
        process=dict(opts["process"]),
        truth=problem.truth,
        truth_file=problem.truth_file if problem.has_truth else None,
        command=["inscal_fg.compare"] + argv,
        azimuth_zero=args.azimuth_zero,
        auto=auto,
        masks=opt.masks,
    )
    comp.knot_s = opts["knot_s"]
    return comp, progress


def write(
    numbers: dict[str, Any],
    comp: Comparison,
    problem: Problem,
    args: argparse.Namespace,
    progress: Progress,
) -> int:
    """Every output asked for, each by its one registered writer (inscal_fg.writers), the
    table unless quiet; the exit status the checks give."""
    result = writers.RunResult(numbers, args, comp=comp, fixed=problem.fixed,
                               template=problem.tpoint_model,
                               notes=problem.over_time["notes"],
                               progress=progress.step)  # fmt: skip
    writers.write_all(result)  # every output asked for, each by its one registered writer
    if not args.quiet:  # (quiet too when an output goes to standard output)
        sys.stdout.write(format_table(numbers, comp.session))
        if "term_selection" in numbers or "cross_validation" in numbers:
            from ..estimation.selection import format_lines

            sys.stdout.write(format_lines(numbers))
        if args.list_stars:
            from ..reporting.pointing import star_list_text, star_rows

            sys.stdout.write("\n" + star_list_text(star_rows(comp)))
        if "previous" in numbers:
            from ..calfile.calibration import format_previous

            sys.stdout.write("\n" + format_previous(numbers["previous"]))
    return strict_exit(numbers["checks"], args)


def calibrations_over_time(
    args: argparse.Namespace, model: Model, methods: list[str]
) -> dict[str, Any]:
    """``--prior-from`` / ``--previous``: the previous calibrations read and the joint prior
    built (:mod:`inscal_fg.calibration`); ``{"prior_gaussian", "prior_block", "previous",
    "notes"}``."""
    out: dict[str, Any] = {"prior_gaussian": None, "prior_block": None, "previous": None}
    out["notes"] = []
    from ..calfile import calibration

    calibration.check_previous_options(args)
    for opt, value in (("--prior-instrument", args.prior_instrument),
                       ("--prior-session", args.prior_session)):  # fmt: skip
        if value is not None and not (args.prior_from or args.previous):
            raise InputError(
                located(None, None, opt, "given without --prior-from/--previous", "add one")
            )
    if (args.prior_from or args.previous) and "factor_graph" not in methods:
        raise InputError("--prior-from/--previous work on the factor graph; keep it in --methods")
    if args.tpoint_model and "factor_graph" not in methods:
        raise InputError(
            "--save-tpoint-model writes the factor graph's terms; keep it in --methods"
        )
    if args.prior_from:
        from ..calfile.joint_calibration import single_view

        cal = single_view(calibration.read(args.prior_from), args, model, args.prior_from)
        k = 1.0 if args.prior_inflate is None else float(args.prior_inflate)
        prior, notes = calibration.prior_from(cal, model, k, where=args.prior_from)
        out["prior_gaussian"] = prior
        out["notes"] += notes + [
            "--prior-from is used by the factor graph only (the EKF and the paper's pipeline "
            "run without it)"
        ]
        out["prior_block"] = calibration.prior_block(args.prior_from, cal, k, prior, out["notes"])
    if args.previous:
        from ..calfile.joint_calibration import single_view

        out["previous"] = single_view(calibration.read(args.previous), args, model, args.previous)
        out["previous_file"] = str(args.previous)
        out["same_as_prior"] = bool(args.prior_from) and same_file(args.previous, args.prior_from)
        out["threshold"] = args.change_threshold or calibration.CHANGE_THRESHOLD
        out["inflate"] = 1.0 if args.prior_inflate is None else float(args.prior_inflate)
    return out


def over_time_numbers(over_time: dict[str, Any], numbers: dict[str, Any]) -> None:
    """Add the ``prior_from`` and ``previous`` blocks to the JSON object (when given)."""
    from ..calfile.calibration import compare_terms

    if over_time["prior_block"] is not None:
        numbers["prior_from"] = over_time["prior_block"]
    fg = numbers["estimators"].get("factor_graph", {})
    if over_time["previous"] is not None and fg.get("status") == "ok":
        numbers["previous"] = compare_terms(
            fg["params"],
            numbers["model"]["ins_model"],
            over_time["previous"],
            threshold=over_time["threshold"],
            prior_inflate=over_time["inflate"] if over_time["same_as_prior"] else None,
            file=over_time["previous_file"],
        )


def run_model_checks(comp: Comparison, consider: Any = "auto") -> list[Any]:
    """The model checks (every entry of the registry, inscal_fg/diagnostics/check_registry.py,
    on this one session); a filter the filter-health check finds diverged gets the status
    ``diverged`` (never ``ok``). Then the consider covariance (``consider``: ``--consider``'s
    value; :func:`deliver_consider`) on the checks' own residuals: the checks judge the fit
    with its model-based covariance, every output after them reads the delivered one."""
    from ..diagnostics.check_registry import SingleRun, run_checks

    comp.delivered = comp.primary_method  # before a diverged filter loses its "ok"
    run = SingleRun(comp)
    checks = run_checks(comp, run)  # a fixed mount: the sky, not the times (the registry)
    for c in checks:
        if c.name == "filter_health":
            mark_diverged(comp.runs, c)
    deliver_consider(comp, run.fr, consider)
    return checks


def deliver_consider(comp: Comparison, fr: Any, spec: Any) -> None:
    """``--consider`` (docs/sigmas_under_drift.md): on a constant factor-graph fit of a ship
    session with times, the consider covariance of :func:`inscal_fg.consider.deliver` replaces
    the estimate's covariance where its rule fires (:func:`inscal_fg.consider.apply`; the
    model-based one stays beside it); elsewhere a record of why it was not applied. Sets
    ``comp.consider``."""
    from ..diagnostics import consider as cons

    est, session = comp.reference, comp.session
    rule = "stated" if isinstance(spec, dict) else spec
    why = None
    if est is None:
        why = "the factor graph did not run"
    elif session.mount == "fixed":
        why = "a fixed mount: no INS or deck drift in time"
    elif session.index_times:
        why = "the times are observation indices: no drift in time"
    elif comp.random_walk or comp.process or est.series:
        why = "the fit models its drift (random walks or processes)"
    if why is not None and spec != "off":
        comp.consider = cons.not_applied(rule, why)
        return
    rec = cons.deliver(fr, spec)
    cons.apply(est, rec)
    comp.consider = rec


def mark_diverged(runs: dict[str, MethodRun], check: Any) -> None:
    """Give each filter the filter-health ``check`` found diverged the status ``diverged``
    and the reason (its NIS, its movement)."""
    for name in check.details.get("diverged", []):
        run = runs[name]
        h = check.statistic[name]
        run.status = "diverged"
        run.error = (
            f"mean NIS {h['mean_nis_last_half']:.3g} over the second half (expected "
            f"{h['dof_per_innovation']})"
            + (
                f", estimate moved {h['max_move_sigma']:.1f} of its sigmas after the half mark"
                if h.get("max_move_sigma")
                else ""
            )
            + "; its numbers are in the JSON only"
        )


def run_references(
    session: Session, model: Model, methods: list[str], opts: dict[str, Any]
) -> tuple[dict[str, MethodRun], Any]:
    """The reference filters ``methods`` (kalman_paper, ekf) on one session, as a single run
    runs them (:func:`run_methods`), and their filter-health check
    (:func:`inscal_fg.checks.check_filters`), a diverged one marked as in a single run. A
    joint run calls it on each (session, instrument) group (inscal_fg/commands/joint_cli.py)."""
    from ..diagnostics.checks import check_filters

    runs = run_methods(session, model, methods, {"history": False, **opts}, Progress(False))
    check = check_filters(runs)
    mark_diverged(runs, check)
    return runs, check


def choose_process_auto(
    session: Session, model: Model, opts: dict[str, Any], auto: dict[str, Any]
) -> dict[str, Any]:
    """``--process NAME=gm2:auto``: the factor graph's constant fit, then the processes'
    hyperparameters by restricted maximum likelihood on it
    (:func:`inscal_fg.process_auto.auto_single`). Sets ``auto["process"]`` (the JSON's
    ``model.auto.process``) and returns the processes with their fitted settings."""
    from ..diagnostics.process_auto import auto_single

    est = run_factor_graph(session, model, {**opts, "process": {}, "history": False})
    fitted, rec = auto_single(session, est, opts["process"])
    auto["process"] = rec
    return fitted


def choose_auto(
    session: Session,
    model: Model,
    opts: dict[str, Any],
    ins_auto: bool,
    rw_auto: bool,
    auto: dict[str, Any],
) -> tuple[Model, float | None]:
    """``--ins-model auto`` and ``--random-walk auto``: the factor graph's constant fit, the
    other INS model on its kept sightings (:func:`inscal_fg.checks.fit_other_model`: kept only
    when it lowers chi-square by more than ``INS_MODEL_DELTA``), then the random-walk search
    (:func:`inscal_fg.checks.suggest_random_walk`). Updates ``opts["random_walk"]`` and
    ``auto`` (the JSON's ``model.auto``); returns the model and the knot spacing."""
    from ..diagnostics import checks

    base = {**opts, "random_walk": {}, "history": False}
    est = run_factor_graph(session, model, base)
    if ins_auto:
        ins_given = [
            n
            for n in list(opts["priors"]) + list(opts["random_walk"])
            if n in INS_PARAMS[model.ins_model]
        ]
        if ins_given:
            raise InputError(
                located(
                    None,
                    None,
                    "--ins-model auto",
                    f"priors or random walks on INS parameters ({', '.join(ins_given)}) name "
                    "one model",
                    "give --ins-model euler or level",
                )
            )
        res = checks.fit_other_model(session, est, opts["priors"])
        chosen = model
        if res is not None and res["delta"] > checks.INS_MODEL_DELTA:
            chosen = res["model"]
        auto["ins_model"] = {
            "chosen": chosen.ins_model,
            "candidates": [model.ins_model] + ([] if res is None else [res["model"].ins_model]),
            "delta_chi2": None if res is None else res["delta"],
            "threshold": checks.INS_MODEL_DELTA,
            "text": (
                "no INS parameters: euler kept"
                if res is None
                else checks.ins_choice_text(
                    chosen.ins_model, model.ins_model, res["model"].ins_model, res["delta"]
                )
            ),
        }
        if chosen is not model:
            model = chosen
            est = run_factor_graph(session, model, base)
    knot_s = opts["knot_s"]
    fr = None
    if rw_auto and not ins_auto:  # the INS model first, on the constant fit (drift fits a
        # wrong model's structure as walks of nonsense intensity on knots seconds apart)
        given = dict(opts["random_walk"])
        fr = checks.fit_residuals(session, est)
        wh = checks.check_whiteness(fr, model, given)
        ins = checks.check_ins_model(
            session, est, opts["priors"], bool(wh.details.get("drifting")), fr=fr
        )
        if ins.failed and "model_dependent" not in ins.statistic:
            other = ins.statistic["other_model"]
            auto["random_walk"] = {
                "found": {},
                "knot_s": knot_s,
                "tests": None,
                "critical": None,
                "skipped": "ins_model",
                "text": f"no drift search: the INS model check fails on the constant fit "
                f"({ins.message}); rerun with --ins-model {other} (or --ins-model auto) "
                "--random-walk auto",
            }
            return model, knot_s
    if rw_auto:
        given = dict(opts["random_walk"])
        if fr is None:
            fr = checks.fit_residuals(session, est)
        sug = checks.suggest_random_walk(fr, model, given)  # the whiteness check's search again
        found = {} if sug is None else dict(sug["random_walk"])
        opts["random_walk"] = {**found, **given}
        if knot_s is None and sug is not None and found:
            knot_s = sug["knot_s"]
            # the bridge error budget (docs/drift.md): shorter knots where the straight line
            # between knots would leave out more than half a knot sigma of the walk
            first = run_factor_graph(session, model, {**opts, "knot_s": knot_s})
            knot_s = checks.knot_s_within_budget(first, opts["random_walk"], knot_s)
        auto["random_walk"] = {
            "found": found,
            "knot_s": knot_s,
            "tests": None if sug is None else sug["tests"],
            "critical": None if sug is None else sug["critical"],
            "text": (
                "fewer than three passes: no drift test"
                if sug is None
                else (
                    "no parameter drifts (constant fit kept)"
                    if not found
                    else ", ".join(f"{n}={q:.3g}" for n, q in found.items())
                    + f" arcsec/sqrt(s), knots every {knot_s:g} s (maximum likelihood; knots "
                    "short enough for honest track sigmas)"
                )
            ),
        }
    return model, knot_s


if __name__ == "__main__":
    from ..plumbing.allocator import tune_for_command

    tune_for_command()  # the command line's allocator settings (docs/compare.md)
    sys.exit(main())
