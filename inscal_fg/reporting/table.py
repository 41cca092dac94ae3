"""The table ``compare`` prints: one writer for every run, of which a single session is the
one-group case.

:func:`format_table` reads the result object (:mod:`inscal_fg.result_object`) and writes what
every run's table has once: the checks' verdict first (can these numbers be believed?) and the
checks that failed last, with their advice (:func:`verdict_lines`, :func:`failed_check_lines`).
Between them is the kind's own body: a single run's parameter table of every method beside the
truth, its RMS figures and notes (:func:`single_lines`, then :func:`run_time_lines`); a joint
run's shared and per-session terms and the Kalman references of each (session, instrument)
group (:func:`joint_lines`, :func:`reference_lines`). Values in arcsec (``A_c`` in degrees,
``latency`` in ms); ``+-`` is the 1-sigma.
"""

from __future__ import annotations

import math
import os
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from ..estimation.results import METHOD_LABELS
from ..inputs.session import Session
from ..model.frames import PARAM_UNITS

REFERENCES: tuple[str, ...] = ("kalman_paper", "ekf")
"""The reference filters a joint run runs on each (session, instrument) group."""


def format_table(obj: dict[str, Any], session: Session | None = None) -> str:
    """The people-facing report of any run: the verdict, the kind's body (a single session:
    :func:`single_lines`; several sessions or instruments: :func:`joint_lines`), the checks
    that failed, and a single run's run times. ``session``: a single run's session as read
    (:func:`single_lines`)."""
    joint = "joint" in obj
    lines = verdict_lines(obj)
    lines += joint_lines(obj) if joint else single_lines(obj, session)
    lines += failed_check_lines(obj)
    if not joint:
        lines += run_time_lines(obj)
    return "\n".join(lines) + "\n"


def verdict_lines(obj: dict[str, Any]) -> list[str]:
    """The table's first line: the checks' summary (none when the checks did not run)."""
    checks = obj.get("checks")
    return [checks["summary"]] if checks is not None else []


def failed_check_lines(obj: dict[str, Any]) -> list[str]:
    """Every failed check, where it failed (a joint run: each failed group's session and
    instrument) with its message and advice; a check that failed on a reference beside the
    delivered estimate says so (it counts only with ``--strict-references``)."""
    checks = obj.get("checks")
    if checks is None or not checks["failed"]:
        return []
    lines = ["", "model checks that failed (details in the JSON's checks):"]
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
        for g in item.get("groups") or [item]:  # a single run: the item is its one group
            if g["status"] != "failed":
                continue
            where = " ".join(
                x for x in (
                    f"session {g['session']}" if g.get("session") else "",
                    g.get("instrument") or "",
                ) if x
            )  # fmt: skip
            lines += _wrap(f"{nm}{' (' + where + ')' if where else ''}{tag}: {g['message']}",
                           "  ! ", "    ")  # fmt: skip
            if g.get("advice"):
                lines += _wrap(f"advice: {g['advice']}", "    ", "      ")
    return lines


def _first(obj: dict[str, Any], key: str) -> Any:
    """The first session's ``key`` (``mount``: ``ship`` or ``fixed``; ``times``: ``seconds``
    or ``index``), when the JSON has it (the table of a session not at hand)."""
    return (obj.get("sessions") or [{}])[0].get(key)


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


def single_lines(obj: dict[str, Any], session: Session | None = None) -> list[str]:
    """A single run's body of the table: the header (file, sightings, span, format, INS model
    or fixed mount, priors, auto choices, random walks, processes), the parameter table of
    every method beside the truth, its footnotes, TPOINT's terms, the undetermined terms and
    the combinations determined, the residual RMS of each method, the rejected sightings, the
    identifiability notes, the methods' warnings and failures. ``session`` (the session as
    read) tells a fixed mount's index times and sidereal times; without it they are read from
    the JSON's ``sessions`` entry."""
    ests = obj["estimators"]
    methods = [m for m in ests if ests[m]["status"] == "ok"]  # the others are listed below
    truth = obj.get("truth")
    s = obj["session"]
    lines: list[str] = []
    name = Path(s["file"]).name if s["file"] else "(in memory)"
    if s.get("bundled_example"):
        name += " (the bundled example)"
    span = f" over {s['span_s']:.0f} s" if s["span_s"] is not None else ""
    ins = f"INS model {obj['model']['ins_model']}; "
    fixed = session.mount == "fixed" if session is not None else _first(obj, "mount") == "fixed"
    if fixed:  # no attitude (a TPOINT run or a CSV without INS)
        index = session.index_times if session is not None else _first(obj, "times") == "index"
        ins = "fixed mount; " + ("times are observation indices; " if index else "")
    if s["format"] == "tpoint":  # its times only from sidereal times
        real = (
            _tpoint_has_times(session) if session is not None else _first(obj, "times") == "seconds"
        )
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

    lines += consider_lines(obj)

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

    return lines


def consider_lines(obj: dict[str, Any]) -> list[str]:
    """The line saying where the delivered sigma is the consider covariance's (undetected slow
    walks, docs/sigmas_under_drift.md): the walks, their likelihood ratios (``auto``) and each
    sigma it widened by more than 1 %; nothing where the model-based sigma was kept."""
    rec = obj["model"].get("consider") or {}
    if not rec.get("delivered"):
        return []
    walks = rec["walks"]
    lr = rec.get("lr") or {}
    stated = rec["rule"] == "stated"
    parts = [
        f"{n} {q:.3g}" + ("" if stated or n not in lr else f" (LR {lr[n]:.1f})")
        for n, q in walks.items()
    ]
    what = ("stated walk" if stated else "walk") + ("s " if len(walks) > 1 else " ")
    changed = ", ".join(f"{n} x{r:.2f}" for n, r in rec["changed"].items()) or "none by > 1 %"
    return _wrap(
        f"sigma: consider covariance taken ({what}{', '.join(parts)} arcsec/sqrt(s)): {changed}",
        "",
        "  ",
    )


def run_time_lines(obj: dict[str, Any]) -> list[str]:
    """A single run's last line: each method's run time."""
    ests = obj["estimators"]
    return [
        "",
        "run time: "
        + ", ".join(
            f"{METHOD_LABELS.get(m, m)} {e['time_s']:.2f} s"
            for m, e in ests.items()
            if e["status"] != "not_applicable"
        ),
    ]


# --------------------------------------------------------------------------------------------
# A joint run's body
# --------------------------------------------------------------------------------------------
def joint_lines(obj: dict[str, Any]) -> list[str]:
    """A joint run's body of the table: the joint solve (sessions, instruments, INS model or
    fixed mount, sightings, s0, RMS), each session's figures, the shared terms once and each
    session's own terms (beside the truth), the Kalman references of each group, the
    undetermined labels and their combinations, the notes and the auto choices."""
    jn = obj["joint"]
    mount = (
        "fixed mount" if obj.get("mount") == "fixed" else f"{obj['model']['ins_model']} INS model"
    )
    lines = [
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
        if p.get("unit"):  # latency: milliseconds, not the section's arcsec (as a single table)
            label += " " + p["unit"]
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
    if consider_lines(obj):
        lines += [""] + consider_lines(obj)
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
    if "process" in auto:  # --process NAME=gm2:auto: the fitted hyperparameters
        lines += _wrap(f"process auto: {auto['process']['text']}", "", "  ")
    return lines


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
