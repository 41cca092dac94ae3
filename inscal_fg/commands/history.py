"""``python -m inscal_fg.history CAL1.json CAL2.json ...``: a fleet view of calibrations over
time, each term's value with its sigma, as a table and a control chart, with changes flagged.

The calibrations (files written by ``compare --save-calibration``, any readable schema) are put
in time order (the start of their sessions, ``span.utc_start``; else the date given with
``--date CAL.json=WHEN``; else ``created_utc``, when the file was saved; else the order given).
For each term and each calibration after the first:

* the step from the calibration before, ``d = x_k - x_(k-1)``, ``sigma_d = sqrt(s_k^2 +
  s_(k-1)^2)``, ``z = d / sigma_d`` — flagged ``changed`` when ``|z|`` exceeds the threshold
  (default 3, as ``compare --previous``): a change from one calibration to the next;
* for the chart, the control line of each term is the inverse-variance weighted mean of the
  calibrations up to its first flagged change (the term's baseline), with the 3-sigma limits
  of each point around it, ``+- 3 sqrt(s_k^2 + s_mean^2)``; points outside them are ``out``.

A term that is undetermined (or not estimated, or from another INS model than the first
calibration's) in a calibration has no point there. Exit codes: 0 done (changes or not),
2 bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..calfile import calibration
from ..calfile.calibration import CHANGE_THRESHOLD
from ..calfile.joint_calibration import base_name
from ..model.frames import INS_PARAMS
from ..plumbing.errors import InputError, located
from ..plumbing.guard import run
from ..plumbing.outputs import check_paths, protect, same_file, stdout_taken, write_json
from ..reporting.report import _pyplot, _save

DATE_KEY = "_history_date"
"""Where :func:`load_all` keeps a ``--date`` given for a calibration (not a file key)."""


def _when_and_source(cal: dict[str, Any]) -> tuple[str | None, str | None]:
    """The calibration's time and where it came from: ``span.utc_start`` (its sessions'
    start), else a ``--date`` given for it, else ``created_utc`` (when it was saved), else
    none."""
    span = cal.get("span") or {}
    if span.get("utc_start"):
        return span["utc_start"], "span.utc_start"
    if cal.get(DATE_KEY):
        return cal[DATE_KEY], "--date"
    if cal.get("created_utc"):
        return cal["created_utc"], "created_utc"
    return None, None


def _when(cal: dict[str, Any]) -> str | None:
    return _when_and_source(cal)[0]


def _instant(text: str) -> np.datetime64:
    return np.datetime64(text[:-1] if text.endswith("Z") else text, "ns")


def parse_dates(items: list[str], paths: list[str]) -> dict[str, str]:
    """``--date CAL.json=WHEN`` items -> ``{path as given: WHEN}``: CAL.json one of the
    calibrations given (the same file by another path counts), WHEN an ISO 8601 UTC time or
    date (``2026-03-20``, ``2026-03-20T19:30Z``). One-line InputError otherwise."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, when = item.rpartition("=")
        if not sep or not name or not when:
            raise InputError(
                f"--date {item!r}: expected CAL.json=WHEN, e.g. --date cal3.json=2026-03-20"
            )
        match = [p for p in paths if p == name or same_file(p, name)]
        if not match:
            raise InputError(
                f"--date {item!r}: {name} is not one of the calibrations given; name one of them"
            )
        try:
            _instant(when.strip())
        except ValueError:
            raise InputError(
                f"--date {item!r}: {when!r} is not a UTC time (ISO 8601, e.g. 2026-03-20 or "
                "2026-03-20T19:30:00Z)"
            ) from None
        for p in match:
            if p in out:
                raise InputError(f"--date: {name} given twice; give it once")
            out[p] = when.strip()
    return out


def load_all(
    paths: list[str], dates: dict[str, str] | None = None
) -> list[tuple[str, dict[str, Any]]]:
    """``[(path, calibration)]`` in time order (stable: files without a time keep their
    place after the dated ones). ``dates`` (:func:`parse_dates`): the time of a calibration
    whose sessions had no UTC (its ``span.utc_start`` is null); refused for one that has it."""
    cals = [(p, calibration.read(p)) for p in paths]
    if len(cals) < 2:
        raise InputError("history needs at least two calibration files")
    for p, c in cals:
        if p in (dates or {}):
            own = (c.get("span") or {}).get("utc_start")
            if own:
                raise InputError(
                    located(p, None, "span.utc_start", f"--date given, but the calibration's "
                            f"sessions have their own UTC ({own})", "drop --date for it")
                )  # fmt: skip
            c[DATE_KEY] = dates[p]
    dated = [c for c in cals if _when(c[1])]
    undated = [c for c in cals if not _when(c[1])]
    return sorted(dated, key=lambda c: _instant(str(_when(c[1])))) + undated


def tick_labels(whens: list[str | None]) -> list[str]:
    """The chart's tick label of each calibration: its date; with the time of day (to the
    minute, else the second) when two dated calibrations share a date; ``[k]`` for one
    without a time (and after a label two calibrations still share)."""

    def cut(n: int) -> list[str | None]:
        return [None if w is None else w[:n].replace("T", " ") for w in whens]

    labels = cut(10)
    for n in (16, 19):
        dated = [x for x in labels if x is not None]
        if len(set(dated)) == len(dated):
            break
        labels = cut(n)
    out = []
    for k, x in enumerate(labels):
        if x is None:
            out.append(f"[{k + 1}]")
        elif labels.count(x) > 1:
            out.append(f"{x} [{k + 1}]")
        else:
            out.append(x)
    return out


def build(
    cals: list[tuple[str, dict[str, Any]]], threshold: float = CHANGE_THRESHOLD
) -> dict[str, Any]:
    """The history object (the ``--json`` output): ``calibrations`` (``file``, ``when``,
    ``ins_model``), ``threshold_sigma`` and ``terms``: per term ``points`` (one per
    calibration: ``value``, ``sigma`` or null), ``steps`` (one per calibration after the first:
    ``difference``, ``sigma_difference``, ``z``, ``verdict``), ``baseline`` (``value``,
    ``sigma``, ``n``), ``out`` (indices outside the control limits), ``changed_at`` (indices of
    flagged steps) and ``changed`` (bool)."""
    ins_model = cals[0][1]["ins_model"]
    names: list[str] = []
    for _, c in cals:
        names += [n for n in c["params_order"] if n not in names]
    out: dict[str, Any] = {
        "calibrations": [
            {
                "file": p,
                "when": _when(c),
                "when_from": _when_and_source(c)[1],
                "ins_model": c["ins_model"],
            }
            for p, c in cals  # fmt: skip
        ],
        "threshold_sigma": threshold,
        "terms": {},
    }
    for name in names:
        pts: list[dict[str, float | None]] = []
        for _, c in cals:
            t = calibration.terms(c).get(name)
            base = base_name(name)
            other_ins = base in INS_PARAMS[c["ins_model"]] and c["ins_model"] != ins_model
            ok = t is not None and t["determined"] and t["sigma"] is not None and not other_ins
            pts.append({"value": t["value"] if ok else None, "sigma": t["sigma"] if ok else None})
        steps: list[dict[str, Any]] = []
        changed_at: list[int] = []
        for k in range(1, len(pts)):
            a, b = pts[k - 1], pts[k]
            step: dict[str, Any] = {
                "difference": None,
                "sigma_difference": None,
                "z": None,
                "verdict": "not compared",
            }
            if a["value"] is not None and b["value"] is not None:
                d = b["value"] - a["value"]
                sd = math.hypot(a["sigma"], b["sigma"])
                step.update(difference=d, sigma_difference=sd, z=d / sd)
                step["verdict"] = "changed" if abs(d / sd) > threshold else "unchanged"
                if step["verdict"] == "changed":
                    changed_at.append(k)
            steps.append(step)
        first = changed_at[0] if changed_at else len(pts)
        base = [p for p in pts[:first] if p["value"] is not None]
        baseline: dict[str, Any] = {"value": None, "sigma": None, "n": len(base)}
        outside: list[int] = []
        if base:
            w = np.array([1.0 / p["sigma"] ** 2 for p in base])
            v = np.array([p["value"] for p in base])
            mean, s_mean = float(np.sum(w * v) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))
            baseline.update(value=mean, sigma=s_mean)
            for k, p in enumerate(pts):
                if p["value"] is not None:
                    lim = 3.0 * math.hypot(p["sigma"], s_mean)
                    if abs(p["value"] - mean) > lim:
                        outside.append(k)
        out["terms"][name] = {
            "points": pts,
            "steps": steps,
            "baseline": baseline,
            "out": outside,
            "changed_at": changed_at,
            "changed": bool(changed_at),
        }
    return out


def format_history(hist: dict[str, Any]) -> str:
    """The printed table: one row per term, one column per calibration (value +- sigma, a
    ``*`` after a value that changed from the calibration before), then the flagged changes."""
    cals = hist["calibrations"]
    lines = ["calibrations (in time order):"]
    saved = []
    for k, c in enumerate(cals, 1):
        src = {"--date": " (--date)", "created_utc": " (saved)"}.get(c.get("when_from"), "")
        lines.append(f"  [{k}] {c['when'] or '-'}{src}  {c['file']}")
        if c.get("when_from") in ("created_utc", None):
            saved.append(c["file"])
    if saved:
        lines.append(
            "  (saved: the sessions had no UTC, so the time is when the file was written; "
            "give --date CAL.json=WHEN for the date of the sessions)"
        )
    header = f"{'term':<10}" + "".join(f"{'[' + str(k) + ']':>17}" for k in range(1, len(cals) + 1))
    lines += ["", header, "-" * len(header)]
    for name, t in hist["terms"].items():
        row = f"{name:<10}"
        for k, p in enumerate(t["points"]):
            if p["value"] is None:
                cell = "-"
            else:
                mark = "*" if k in t["changed_at"] else " "
                cell = f"{p['value']:.2f} +- {p['sigma']:.2f}{mark}"
            row += f"{cell:>17}"
        lines.append(row)
    lines.append(
        f"(arcsec; * : changed from the calibration before, |z| > {hist['threshold_sigma']:g})"
    )
    lines.append("")
    flagged = [(n, t) for n, t in hist["terms"].items() if t["changed"]]
    if not flagged:
        lines.append("changes: none")
    for name, t in flagged:
        for k in t["changed_at"]:
            s = t["steps"][k - 1]
            lines.append(
                f"changed: {name} from [{k}] to [{k + 1}]: {s['difference']:+.2f} +- "
                f"{s['sigma_difference']:.2f} arcsec (z = {s['z']:+.1f})"
            )
    return "\n".join(lines) + "\n"


def control_chart(hist: dict[str, Any], path: str) -> None:
    """The control chart (PNG, or the format of the suffix): one panel per term, each
    calibration's value with 1-sigma bars, the baseline (control line) and its 3-sigma limits,
    changed and out-of-limit points in red."""

    plt = _pyplot()
    names = list(hist["terms"])
    ncol = 3
    nrow = math.ceil(len(names) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(13, 2.7 * nrow), squeeze=False, sharex=True)
    labels = tick_labels([c["when"] for c in hist["calibrations"]])
    x = np.arange(len(labels))
    for ax, name in zip(axes.flat, names, strict=False):
        t = hist["terms"][name]
        v = np.array([np.nan if p["value"] is None else p["value"] for p in t["points"]])
        s = np.array([np.nan if p["sigma"] is None else p["sigma"] for p in t["points"]])
        base = t["baseline"]
        if base["value"] is not None:
            lim = 3.0 * np.hypot(s, base["sigma"])
            ax.axhline(base["value"], color="k", lw=0.8)
            ax.fill_between(x, base["value"] - lim, base["value"] + lim, color="0.85", step="mid")
        bad = np.zeros(x.size, bool)
        bad[list(set(t["out"]) | set(t["changed_at"]))] = True
        ok = np.isfinite(v)
        ax.errorbar(x[ok & ~bad], v[ok & ~bad], yerr=s[ok & ~bad], fmt="o", color="C0", ms=4)
        if (ok & bad).any():
            ax.errorbar(x[ok & bad], v[ok & bad], yerr=s[ok & bad], fmt="o", color="C3", ms=5)
        for k in t["changed_at"]:
            ax.annotate("changed", (x[k], v[k]), textcoords="offset points", xytext=(4, 6),
                        color="C3", fontsize=8)  # fmt: skip
        ax.set_title(name + ("  (changed)" if t["changed"] else ""), fontsize=9,
                     color="C3" if t["changed"] else "k")  # fmt: skip
        ax.set_ylabel("arcsec", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(names) :]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=30, ha="right")
    fig.suptitle(
        "Calibrations over time: value +- 1 sigma; line: baseline (weighted mean before the "
        f"first change), grey: its 3-sigma limits; red: changed (|z| > "
        f"{hist['threshold_sigma']:g}) or outside the limits",
        fontsize=9,
    )
    fig.tight_layout()
    _save(fig, Path(path))


def build_parser(prog: str = "python -m inscal_fg.history") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Each term's value with sigma over a series of saved calibrations, as a "
        "table and a control chart; flags the terms that changed.",
    )
    p.add_argument("calibrations", nargs="+", metavar="CAL.json")
    p.add_argument("--plot", metavar="OUT.png", help="write the control chart")
    p.add_argument(
        "--json", metavar="OUT.json", help="write the history as JSON ('-': standard output)"
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=CHANGE_THRESHOLD,
        metavar="Z",
        help=f"|z| above which a step is a change (default {CHANGE_THRESHOLD:g})",
    )
    p.add_argument(
        "--date",
        action="append",
        default=[],
        metavar="CAL.json=WHEN",
        help="the date (ISO 8601 UTC, e.g. 2026-03-20 or 2026-03-20T19:30Z) of a calibration "
        "whose sessions had no UTC (else its save time orders it); repeat per file",
    )
    p.add_argument("--quiet", action="store_true", help="no table")
    return p


def _main(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.threshold) and args.threshold > 0):
        raise InputError("--threshold must be a positive number, e.g. 3")

    outs = {"--json": args.json, "--plot": args.plot}
    check_paths(outs, no_stdout=("--plot",))
    args.quiet = args.quiet or stdout_taken(outs)  # '-': the JSON alone on stdout
    protect(*args.calibrations)
    dates = parse_dates(args.date, args.calibrations)
    hist = build(load_all(args.calibrations, dates), args.threshold)
    if args.json:
        write_json(args.json, hist)
    if args.plot:
        control_chart(hist, args.plot)
    if not args.quiet:
        sys.stdout.write(format_history(hist))
    return 0


def main(argv: list[str] | None = None, prog: str = "python -m inscal_fg.history") -> int:
    """Run the history command; returns the exit code."""

    words = list(sys.argv[1:] if argv is None else argv)
    return run(build_parser(prog), _main, words)


if __name__ == "__main__":
    from ..plumbing.allocator import tune_for_command

    tune_for_command()  # the command line's allocator settings (docs/compare.md)
    sys.exit(main())
