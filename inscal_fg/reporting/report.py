"""Reports of a comparison run: the result JSON's schema and writer, the truth file, the
residuals CSV and the figures.

The result object itself is built by :mod:`inscal_fg.result_object` (one builder for every
run) and the table by :mod:`inscal_fg.table` (one writer); their names are importable from
here as before (``report.build_json``, ``report.format_table``, ``report.Comparison``, ...).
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
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pandas loads in residual_table, not with import inscal_fg.compare
    import pandas as pd

from ..estimation.results import (  # noqa: F401 (re-exported: callers import them from here)
    METHOD_LABELS,
    fixed_of,
    kept_mask,
    per_sighting_x,
    sky_residuals,
)
from ..inputs.session import Session
from ..inputs.stdio import check_input_file
from ..model.frames import ARCSEC
from ..plumbing.errors import InputError, located
from ..plumbing.outputs import _jsonable, atomic_write, atomic_write_text
from . import table
from .result_object import (  # noqa: F401 (re-exported: the public names of report)
    DETAIL_KEYS,
    METHOD_ORDER,
    TPOINT_TERMS,
    Comparison,
    MethodRun,
    build_json,
    method_numbers,
    rms_arcsec,
    session_span,
    tilt_derived,
    tpoint_terms,
    track_rms_errors,
    truth_errors,
    truth_reference,
    truth_value,
)
from .table import (  # noqa: F401 (re-exported: the public names of report)
    SHORT_LABELS,
    _fmt,
    _wrap,
    combination_text,
    pm_text,
    process_text,
)

IMAGE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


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


def format_table(comp: Comparison, numbers: dict[str, Any] | None = None) -> str:
    """A single run's table: :func:`inscal_fg.table.format_table` of its result object
    (``numbers``, :func:`build_json`'s object, built here when not given)."""
    return table.format_table(numbers if numbers is not None else build_json(comp), comp.session)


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
