"""``compare ... --report OUT.html``: the calibration as a document to hand in.

One self-contained HTML file rendered with Jinja2 from ``templates/report.html.j2``, the one
template of every run (a single session is its one-group case; a joint run's parts render when
the JSON has a ``joint`` block: :func:`render`): the
figures are PNGs embedded as ``data:`` URIs, the style sheet is inline, there is no script and
no reference to anything outside the file, so it reads offline and prints to PDF from any
browser (A4 portrait, no figure or table row split across pages).

It renders what the compare JSON object (:func:`inscal_fg.result_object.build_json` or
:func:`inscal_fg.result_object.build_joint_json`, plus the ``previous`` / ``prior_from`` blocks and
whatever other keys later versions add, e.g. ``checks``) holds, and, for the figures, the
:class:`~inscal_fg.report.Comparison` of a single session (and its per-pass table) or the joint
residual table. Every number shown in the estimate, per-method and comparison tables carries a
``data-json`` attribute with its path in the JSON object (``estimators.factor_graph.params.
dpitch.value``), so a reader (and ``tests/test_html_report.py``) can hold the page against the
JSON. Nothing here estimates anything.
"""

from __future__ import annotations

import base64
import contextvars
import datetime as _dt
import math
import shlex
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..model.frames import ARCSEC
from .joint_outputs import write_figure
from .report import (
    METHOD_LABELS,
    Comparison,
    _pyplot,
    _save,
    atomic_write_text,
    combination_text,
    figure_convergence,
    figure_residuals,
    figure_series,
    kept_mask,
    residual_table,
    sky_grid,
)

STATUS_WORDS_GOOD = {"pass", "passed", "ok", "true", "determined", "unchanged", "consistent"}
STATUS_WORDS_BAD = {"fail", "failed", "false", "undetermined", "changed", "diverged", "error"}
STATUS_WORDS_WARN = {"weak", "warn", "warning", "not compared", "not_applicable", "skipped"}


# --------------------------------------------------------------------------------------------
# Numbers as the page shows them
# --------------------------------------------------------------------------------------------
def fmt(value: Any, prec: int = 2) -> str:
    """A number as the page prints it: fixed ``prec`` decimals; ``-`` for a missing one."""
    if value is None or isinstance(value, bool):
        return "-" if value is None else str(value).lower()
    if isinstance(value, int | float) and math.isfinite(float(value)):
        return f"{float(value):.{prec}f}"
    return str(value)


def status_class(value: Any) -> str:
    """CSS class of a status word (``good``, ``bad``, ``warn`` or ``plain``)."""
    text = str(value).strip().lower()
    if text in STATUS_WORDS_GOOD:
        return "good"
    if text in STATUS_WORDS_BAD:
        return "bad"
    if text in STATUS_WORDS_WARN:
        return "warn"
    return "plain"


def param_status(entry: dict[str, Any]) -> str:
    """A parameter's status: the JSON's ``status`` when the estimator gives one
    (determined / weak / undetermined), else from ``determined``."""
    if entry.get("status"):
        return str(entry["status"])
    return "determined" if entry.get("determined", True) else "undetermined"


# --------------------------------------------------------------------------------------------
# The per-pass table
# --------------------------------------------------------------------------------------------
def pass_table(comp: Comparison) -> list[dict[str, Any]]:
    """One row per star pass (``pass_id``; without one, runs of sightings separated by more
    than ten times the median time step): star, first time, mean INS heading (deg, circular
    mean), reference elevation range (deg), sightings kept / rejected by the factor graph, and
    the mean of each sky-residual component and the RMS over both after calibration (arcsec,
    kept sightings)."""
    s = comp.session
    df = residual_table(comp)
    if s.n == 0:
        return []
    if s.pass_id is not None:
        keys = np.asarray(s.pass_id).astype(str)
    else:
        dt = np.diff(s.t_s)
        gap = 10.0 * float(np.median(dt)) if dt.size else 0.0
        keys = np.concatenate([[0], np.cumsum(dt > gap)]).astype(int).astype(str)
        keys = np.array([str(int(k) + 1) for k in keys])
    order: list[str] = []
    for k in keys:
        if not order or order[-1] != k:
            if k not in order:
                order.append(k)
    heading = np.asarray(s.heading, dtype=float)
    rows = []
    for k in order:
        m = keys == k
        sub = df[m]
        kept = sub["rejected"].to_numpy() == 0
        az = sub["res_az_after_arcsec"].to_numpy(dtype=float)[kept]
        el = sub["res_el_after_arcsec"].to_numpy(dtype=float)[kept]
        h = heading[m]
        mean_h = math.degrees(math.atan2(np.mean(np.sin(h)), np.mean(np.cos(h)))) % 360.0
        star = sorted(set(np.asarray(s.star)[m].astype(str))) if s.star is not None else []
        start = (
            str(sub["utc"].iloc[0])[:19].replace("T", " ")
            if "utc" in sub
            else f"t = {float(sub['t_s'].iloc[0]):.1f} s"
        )
        rms = float(np.sqrt(np.mean(np.r_[az, el] ** 2))) if kept.any() else None
        rows.append(
            {
                "pass_id": k,
                "star": ", ".join(star) if star else "-",
                "start": start,
                "heading_deg": mean_h,
                "el_min_deg": float(sub["ref_el_deg"].min()),
                "el_max_deg": float(sub["ref_el_deg"].max()),
                "kept": int(kept.sum()),
                "rejected": int((~kept).sum()),
                "mean_az_arcsec": float(np.mean(az)) if kept.any() else None,
                "mean_el_arcsec": float(np.mean(el)) if kept.any() else None,
                "rms_arcsec": rms,
            }
        )
    return rows


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------
def figure_sky_map(comp: Comparison, path: Path) -> None:
    """The sightings on the sky: reference azimuth (North up, East right) and elevation
    (zenith at the centre, the horizon at the rim), one colour per pass, rejected sightings as
    red crosses."""

    plt = _pyplot()
    s = comp.session
    fig = plt.figure(figsize=(6.4, 6.4))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)  # azimuth grows toward East, clockwise seen from below
    r = 90.0 - np.degrees(s.ref_el)
    kept = kept_mask(s, comp.reference)
    groups = np.asarray(s.pass_id).astype(str) if s.pass_id is not None else np.zeros(s.n, str)
    for i, g in enumerate(dict.fromkeys(groups)):
        m = (groups == g) & kept
        ax.plot(s.ref_az[m], r[m], ".", ms=3, color=f"C{i % 10}", rasterized=True)
    if (~kept).any():
        ax.plot(s.ref_az[~kept], r[~kept], "x", ms=5, color="red", label="rejected")
        ax.legend(loc="lower left", fontsize=8)
    sky_grid(ax)
    ax.set_title("Sky map of the sightings (elevation rings in deg)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def figures(comp: Comparison) -> list[dict[str, str]]:
    """The report's figures, each ``{"id", "title", "caption", "src"}`` with the PNG as a
    ``data:`` URI (drawn in a temporary folder that is removed afterwards). The drawing runs
    in an empty context, outside the run's output transaction (:mod:`inscal_fg.outputs`): these
    scratch files are not outputs and must be readable at once."""
    return contextvars.Context().run(_figures, comp)


def _figures(comp: Comparison) -> list[dict[str, str]]:
    out = []
    with tempfile.TemporaryDirectory(prefix="inscal_fg_report_") as tmp:
        folder = Path(tmp)
        figure_residuals(comp, folder / "residuals.png")
        out.append(
            {
                "id": "fig-residuals",
                "title": "Residuals before and after calibration",
                "caption": "Sky residuals (azimuth times cos(el), and elevation; arcsec) "
                "against the theodolite's deck azimuth and elevation and against time: the "
                "top two rows before calibration, the bottom two after the factor graph's; "
                "rejected sightings as red crosses.",
                "src": _data_uri(folder / "residuals.png"),
            }
        )
        if figure_convergence(comp, folder / "convergence.png"):
            out.append(
                {
                    "id": "fig-convergence",
                    "title": "Convergence of each method",
                    "caption": "Each parameter against the number of sightings (the factor "
                    "graph re-solved on growing prefixes, the filters after each sighting); "
                    "shaded: the factor graph's 1-sigma; dashed: the truth of a simulated "
                    "session.",
                    "src": _data_uri(folder / "convergence.png"),
                }
            )
        if figure_series(comp, folder / "series.png"):
            out.append(
                {
                    "id": "fig-drift",
                    "title": "Drift tracks",
                    "caption": "Time-varying parameters over time (random walks, and a "
                    "constant plus a process: its track), every method; shaded: the "
                    "factor graph's 1-sigma band; dashed: the true track of a simulated "
                    "session.",
                    "src": _data_uri(folder / "series.png"),
                }
            )
        from .pointing import figure_pointing

        figure_pointing(residual_table(comp), folder / "pointing.png", "Pointing residuals")
        out.append(
            {
                "id": "fig-pointing",
                "title": "Pointing residuals",
                "caption": "The residuals after the fit as TPOINT shows them: on the sky (one "
                "arrow per star, azimuth x cos(el) and elevation, North up, zenith at the "
                "centre), against azimuth, against elevation, and the scatter of the two "
                "components (arcsec); left-out sightings as red crosses.",
                "src": _data_uri(folder / "pointing.png"),
            }
        )
        figure_sky_map(comp, folder / "sky.png")
        out.append(
            {
                "id": "fig-sky",
                "title": "Sky map",
                "caption": "Reference directions of the sightings (North up, East right, "
                "zenith at the centre), one colour per pass.",
                "src": _data_uri(folder / "sky.png"),
            }
        )
    return out


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------
def environment():
    """The Jinja2 environment of the package's templates (autoescaping on)."""
    import jinja2

    env = jinja2.Environment(
        loader=jinja2.PackageLoader("inscal_fg", "templates"),
        autoescape=jinja2.select_autoescape(["html", "j2"]),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = fmt
    env.filters["status_class"] = status_class
    env.globals["param_status"] = param_status
    env.globals["method_label"] = lambda m: METHOD_LABELS.get(m, m)
    env.globals["combination_text"] = combination_text
    env.globals["entries"] = entries
    env.globals["group_columns"] = GROUP_COLUMNS
    return env


GROUP_COLUMNS = ("n_sightings", "rms_arcsec", "sky_rms_arcsec", "s0")
"""The numbers of a method's per-group answers (``estimators.METHOD.groups``) the report shows
beside each group's status; the rest is in the JSON."""

KNOWN_KEYS = frozenset(
    {
        "inscal_fg_version",
        "command",
        "session",
        "sessions",
        "joint",
        "model",
        "parameters",
        "estimators",
        "identifiability",
        "truth",
        "tpoint_terms",
        "previous",
        "prior_from",
        "checks",
        "mount",
        "masks",
        "term_selection",
        "cross_validation",
    }
)
"""The JSON keys the report lays out in its own sections; any other key is shown generically
under "Further results"."""


def entries(obj: Any) -> list[tuple[Any, Any]]:
    """``(key, item)`` pairs of a mapping, or ``(index, item)`` of a list (the template's
    walk over ``estimators.METHOD.groups``, whichever shape it has)."""
    if isinstance(obj, dict):
        return list(obj.items())
    if isinstance(obj, list | tuple):
        return list(enumerate(obj))
    return []


def row_labels(numbers: dict[str, Any]) -> list[str]:
    """The estimate table's rows: the model's names (a single run) or labels (a joint run),
    then any other name or label a method answers for, in first-seen order."""
    model = numbers["model"]
    rows = list(model.get("labels") or []) if "joint" in numbers else []
    rows = rows or list(model["params"])
    for e in numbers["estimators"].values():
        if e.get("status") == "ok":
            rows += [p for p in (e.get("params") or {}) if p not in rows]
    return rows


def derived_rows(ests: dict[str, Any], fg: dict[str, Any] | None) -> list[str]:
    """The estimate table's derived rows (the tilt magnitude and azimuth, per instrument in a
    joint run): the factor graph's, then any other a method gives, in first-seen order."""
    rows = list((fg or {}).get("derived", {}))
    for e in ests.values():
        if e.get("status") == "ok":
            rows += [d for d in (e.get("derived") or {}) if d not in rows]
    return rows


def render(
    numbers: dict[str, Any],
    comp: Comparison | None = None,
    table: Any = None,
    stars: list[dict[str, Any]] | None = None,
) -> str:
    """The report's HTML text, of any run, from its JSON object (``numbers``: the ``--json``
    object with the ``checks``, ``previous`` and ``prior_from`` blocks and whatever keys later
    versions add) and what the figures are drawn from: ``comp`` (the
    :class:`~inscal_fg.report.Comparison` of a single session: the per-pass table and its
    figures) or ``table`` (the joint residual table,
    :func:`inscal_fg.joint_outputs.residual_table`: the sky RMS per session and instrument,
    and the figures). One template, ``report.html.j2``, of which one session is the one-group
    case: the joint parts render when the JSON has a ``joint`` block. ``stars``: the star
    listing's rows of a joint run (:func:`inscal_fg.pointing.joint_star_rows`, each with its
    ``session``); a single run's are made from ``comp``."""
    ests = numbers["estimators"]
    ok = [m for m, e in ests.items() if e.get("status") == "ok"]
    fg = ests.get("factor_graph") if ests.get("factor_graph", {}).get("status") == "ok" else None
    ident = numbers.get("identifiability", {})
    corr = ident.get("correlation") or []
    corr_names = ident.get("params") or (fg["params"].keys() if fg else [])
    checks = numbers.get("checks")
    if "joint" in numbers:
        session_name = ", ".join(Path(s["file"]).name for s in numbers["sessions"])
        title = f"Joint calibration report: {session_name}"
    else:
        session_name = Path(comp.session_file).name if comp and comp.session_file else None
        session_name = session_name or "(in memory)"
        title = f"Calibration report: {session_name}"
    fixed = numbers.get("mount") == "fixed"
    if fixed:  # a telescope or theodolite on the ground: its pointing model, no INS
        title = title.replace("calibration report", "pointing model report").replace(
            "Calibration report", "Pointing model report"
        )
    stars = list(stars or [])
    if not stars and comp is not None and (fixed or wants_stars(numbers)):
        from .pointing import star_rows

        stars = star_rows(comp)
    params = numbers.get("parameters") or {}
    shared = [lab for lab, p in params.items() if p.get("session") is None]
    per_session = []
    for s in numbers.get("sessions") or []:
        own = [
            lab
            for lab in s.get("parameters") or {}
            if lab in params and params[lab].get("session") == s["session"]
        ]
        per_session.append({"session": s, "labels": own})
    if comp is not None:
        figs = figures(comp)
    else:
        figs = joint_figures(table, checks) if table is not None else []
    ctx = {
        "title": title,
        "session_name": session_name,
        "n": numbers,
        "methods": ok,
        "failed": {m: e for m, e in ests.items() if e.get("status") != "ok"},
        "fg": fg,
        "params": row_labels(numbers),
        "derived": derived_rows(ests, fg),
        "correlation": corr,
        "corr_names": list(corr_names),
        "shared": shared,
        "per_session": per_session,
        "passes": pass_table(comp) if comp is not None else [],
        "rms_rows": joint_rms_table(table) if table is not None else [],
        "figures": figs,
        "checks": checks,
        "fixed_mount": fixed,
        "stars": stars,
        "other": {k: v for k, v in numbers.items() if k not in KNOWN_KEYS},
        "command": shlex.join(["python", "-m"] + list(numbers.get("command", []))),
        "version": numbers.get("inscal_fg_version", __version__),
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "arcsec": ARCSEC,
    }
    return environment().get_template("report.html.j2").render(**ctx)


def wants_stars(numbers: dict[str, Any]) -> bool:
    """Whether the report lists the stars: a fixed mount's always, a ship's with
    ``--list-stars``."""
    return numbers.get("mount") == "fixed" or "--list-stars" in numbers.get("command", [])


def write_report(
    path: str,
    numbers: dict[str, Any],
    comp: Comparison | None = None,
    table: Any = None,
    stars: list[dict[str, Any]] | None = None,
) -> None:
    """Render the report (:func:`render`) and write it atomically (UTF-8; an output of the
    run's transaction, all or none with the others)."""
    atomic_write_text(path, render(numbers, comp, table, stars))


# --------------------------------------------------------------------------------------------
# The parts of a joint run's report (several sessions or instruments; docs/joint.md)
# --------------------------------------------------------------------------------------------
def joint_rms_table(table: Any) -> list[dict[str, Any]]:
    """One row per session and instrument of the joint residual table
    (:func:`inscal_fg.joint_outputs.residual_table`): sightings, used, and the sky RMS over the
    used ones (arcsec, per sighting: sqrt(mean(az^2 + el^2)), as ``sky_rms_arcsec``)."""
    rows = []
    for m, inst in dict.fromkeys(zip(table["session"], table["instrument"], strict=True)):
        d = table[(table["session"] == m) & (table["instrument"] == inst)]
        used = d["used"].to_numpy().astype(bool)
        r = d["res_after_arcsec"].to_numpy(dtype=float)[used]
        rows.append(
            {
                "session": int(m),
                "instrument": str(inst),
                "n_sightings": len(d),
                "n_used": int(used.sum()),
                "sky_rms_arcsec": float(np.sqrt(np.mean(r**2))) if r.size else None,
            }
        )
    return rows


def joint_figures(table: Any, checks: dict[str, Any] | None) -> list[dict[str, str]]:
    """The joint report's figures: one residual figure per session and instrument (the
    ``--plot`` figure of a joint run, :func:`inscal_fg.joint_outputs.write_figure`, drawn on
    that session's and instrument's rows), each ``{"id", "title", "caption", "src"}`` with the
    PNG as a ``data:`` URI; drawn outside the run's output transaction, as :func:`figures`."""
    return contextvars.Context().run(_joint_figures, table, checks)


def _joint_figures(table: Any, checks: dict[str, Any] | None) -> list[dict[str, str]]:

    out = []
    keys = list(dict.fromkeys(zip(table["session"], table["instrument"], strict=True)))
    with tempfile.TemporaryDirectory(prefix="inscal_fg_report_") as tmp:
        for i, (m, inst) in enumerate(keys):
            d = table[(table["session"] == m) & (table["instrument"] == inst)]
            png = write_figure(Path(tmp) / f"residuals_{i}.png", d, checks)
            where = f"session {int(m)}" + (f", instrument {inst}" if inst else "")
            out.append(
                {
                    "id": f"fig-residuals-{int(m)}" + (f"-{inst}" if inst else ""),
                    "title": f"Residuals after the joint calibration: {where}",
                    "caption": "Sky residuals (azimuth times cos(el), and elevation; arcsec) "
                    "after the joint calibration against time and against the deck "
                    "elevation; rejected sightings as red crosses (clipped to the panel); the "
                    "failed checks of this session or instrument in the row's label.",
                    "src": _data_uri(png),
                }
            )
    return out
