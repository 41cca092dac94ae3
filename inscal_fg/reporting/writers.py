"""The outputs of a ``compare`` run: one registry of writers, each serving every kind of run.

Each output format is one :class:`Writer` in :data:`WRITERS`: its name, its command-line option
(and the ``argparse`` destination that holds the path), a one-line description, and one
function that takes the run's one result (:class:`RunResult`) and the path and writes the
file, returning the warnings to print. ``compare`` (one session) and
:mod:`inscal_fg.joint_cli` (several sessions or instruments) both check the requested paths
with :func:`requested` and write them with :func:`write_all`: neither has its own list of
outputs. A single session is the one-group case: a writer asks the result for what it needs
(the JSON object, the residual table, the calibration object), and the result gives it from a
single session's :class:`~inscal_fg.report.Comparison` or from a joint solve.

Adding an output is one function here and one entry in :data:`WRITERS` (and its option in
``compare.build_parser``, its docs in docs/compare.md): docs/architecture.md, "Outputs".

Every write goes through :mod:`inscal_fg.outputs`' transaction (all or none); the heavy
modules (the HTML report with Jinja2, matplotlib, pandas for the joint residual table, the
calibration files, which load GTSAM with :mod:`inscal_fg.factors`) load inside the writer that
needs them, so that ``import inscal_fg.compare`` loads none of them.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..inputs.masks import caption_note
from ..inputs.session import time_origin_utc
from ..inputs.stdio import is_stdin
from ..inputs.tpoint import fit_model, write_model
from ..plumbing.errors import InputError
from ..plumbing.outputs import to_stdout
from .report import (
    IMAGE_SUFFIXES,
    kept_mask,
    residual_table,
    write_figures,
    write_residuals_csv,
    write_result,
)


# --------------------------------------------------------------------------------------------
# The one result every writer takes
# --------------------------------------------------------------------------------------------
@dataclass
class RunResult:
    """What a run's outputs are written from.

    ``numbers``: the ``--json`` object (every run); ``args``: the parsed command line. A single
    session: ``comp`` (its :class:`~inscal_fg.report.Comparison`), ``fixed`` (the held values
    of ``--model``'s ``=`` terms, rad) and ``template`` (the ``--model`` file read, or None). A
    joint run: ``est`` (the :class:`~inscal_fg.joint.JointEstimate`), ``sessions`` (read),
    ``paths`` and ``model``. ``notes``: the calibration file's notes besides the
    identifiability notes (the ``--prior-from`` notes); ``progress``: a context-manager factory
    ``progress(label)`` shown around slow writers (None: none)."""

    numbers: dict[str, Any]
    args: Any
    comp: Any = None
    est: Any = None
    sessions: list[Any] = field(default_factory=list)
    paths: list[str] = field(default_factory=list)
    model: Any = None
    fixed: dict[str, float] | None = None
    template: Any = None
    notes: list[str] = field(default_factory=list)
    progress: Callable[[str], Any] | None = None
    _cache: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def joint(self) -> bool:
        """True for a joint run (several sessions or instruments)."""
        return self.est is not None

    def residual_table(self) -> Any:
        """The residual table, once: one row per sighting (a single session's,
        :func:`inscal_fg.report.residual_table`; a joint run's with its session, file,
        instrument and ``used`` columns, :func:`inscal_fg.joint_outputs.residual_table`)."""
        if "table" not in self._cache:
            if self.joint:
                from .joint_outputs import residual_table as joint_table  # pandas: outputs only

                self._cache["table"] = joint_table(self.est, self.sessions, self.paths)
            else:
                self._cache["table"] = residual_table(self.comp)
        return self._cache["table"]

    def calibration(self) -> dict[str, Any]:
        """The calibration object (:func:`inscal_fg.calibration.calibration_dict`), once: what
        ``--save-calibration`` writes and a joint run's ``--save-tpoint-model`` reads."""
        if "calibration" not in self._cache:
            self._cache["calibration"] = (
                _joint_calibration(self) if self.joint else _single_calibration(self)
            )
        return self._cache["calibration"]

    def step(self, label: str) -> Any:
        return self.progress(label) if self.progress is not None else contextlib.nullcontext()


def tpoint_caption(path: str) -> str:
    """The caption line of a run's TPOINT model file (``--save-tpoint-model``, and the
    calibration file's ``tpoint_model.caption``)."""
    return f"inscal_fg fit of {Path(path).name}"


def session_record(path: str, block: dict[str, Any], sha256: str | None = None) -> dict[str, Any]:
    """One ``sessions`` entry of a single session's calibration file: the file, its SHA-256
    (``sha256``: of the bytes read, :attr:`inscal_fg.session.Session.sha256`; None: of the
    file as it is now), rows and span."""
    from ..calfile.calibration import _sha256  # (calibration loads GTSAM: for these outputs only)

    return {
        "file": path if is_stdin(path) else str(Path(path).resolve()),
        "sha256": sha256 if sha256 is not None else _sha256(path),
        "rows": block["rows"],
        **{k: block[k] for k in ("t_start_s", "t_end_s", "utc_start", "utc_end")},
    }


def _single_calibration(res: RunResult) -> dict[str, Any]:
    from ..calfile.calibration import calibration_dict, tpoint_model_block

    comp, numbers, args = res.comp, res.numbers, res.args
    session, path = comp.session, comp.session_file
    est = comp.runs["factor_graph"].estimate
    assert est is not None
    fixed = est.info.get("fixed_arcsec") if est.info else None
    notes = list(numbers["identifiability"]["notes"])
    if comp.random_walk:
        notes.append(
            f"random-walk parameters {', '.join(comp.random_walk)}: the values at the last "
            f"sighting (t_s = {float(np.max(session.t_s)):.1f} s), as they were when the "
            "session ended"
        )
    cal = calibration_dict(
        est,
        path,
        session.n,
        fixed,
        notes + list(res.notes),
        sessions=[session_record(path, numbers["session"], session.sha256)],
        extra={"prior_from": numbers.get("prior_from")} if args.prior_from else None,
        time_origin_utc=time_origin_utc(session),
        azimuth_zero=args.azimuth_zero,
        tpoint_model=tpoint_model_block(
            est,
            int(kept_mask(session, est).sum()),
            tpoint_caption(path) + caption_note(numbers.get("masks")),
            res.template,
        ),
        sha256=session.sha256,
    )
    return mounted(cal, numbers)


def mounted(cal: dict[str, Any], numbers: dict[str, Any]) -> dict[str, Any]:
    """The calibration file's ``mount`` and ``masks`` (a single run's; each session entry's
    ``masks`` and ``mount`` in a joint run), from the run's JSON (issue 24)."""
    cal["mount"] = numbers.get("mount", "ship")
    if "masks" in numbers:
        cal["masks"] = numbers["masks"]
    for entry, rec in zip(cal.get("sessions") or [], numbers.get("sessions") or [], strict=False):
        for key in ("mount", "masks"):
            if key in rec:
                entry[key] = rec[key]
    if cal["mount"] == "fixed":  # no attitude: the notes say "mount", not the INS's words
        cal["notes"] = [n.replace("INS", "mount") for n in cal.get("notes") or []]
    return cal


def _joint_calibration(res: RunResult) -> dict[str, Any]:
    from ..calfile.calibration import calibration_dict

    obj, est = res.numbers, res.est
    notes = list(obj["identifiability"].get("notes", [])) + list(res.notes)
    if est.knots:
        notes.append(
            "random-walk labels: params hold the track's mean over the label's sightings; "
            "session_tracks hold the tracks (apply interpolates them at each row's time)"
        )
    prior_block = obj.get("prior_from")
    cal = calibration_dict(
        est,
        notes=notes,
        sessions=res.sessions,
        paths=res.paths,
        model=res.model,
        extra={"prior_from": prior_block} if prior_block else None,
        azimuth_zero=getattr(res.args, "azimuth_zero", "north"),
    )
    return mounted(cal, obj)


# --------------------------------------------------------------------------------------------
# The writers
# --------------------------------------------------------------------------------------------
def write_json(res: RunResult, path: str) -> list[str]:
    """``--json``: the result object ('-': standard output, copied there when the run
    commits)."""
    write_result(path, res.numbers)
    return []


def write_residuals(res: RunResult, path: str) -> list[str]:
    """``--residuals``: one row per sighting (docs/compare.md; a joint run's rows add
    ``session``, ``file``, ``instrument``, ``used``: docs/joint.md)."""
    write_residuals_csv(path, res.residual_table())
    return []


def write_plot(res: RunResult, path: str) -> list[str]:
    """``--plot``: the residual figure (or a folder of every figure); one row of panels per
    session and instrument in a joint run."""
    with res.step("drawing figures"):
        if res.joint:
            from .joint_outputs import write_figure

            write_figure(path, res.residual_table(), res.numbers.get("checks"))
        else:
            write_figures(path, res.comp)
        if Path(path).suffix.lower() not in IMAGE_SUFFIXES:  # a folder: TPOINT's figures too
            from .pointing import figure_pointing

            figure_pointing(res.residual_table(), Path(path) / "pointing.png",
                            "Pointing residuals after the fit")  # fmt: skip
    return []


def write_calibration(res: RunResult, path: str) -> list[str]:
    """``--save-calibration``: the calibration file (docs/calibrations.md), the one writer of
    every run (:func:`inscal_fg.calibration.calibration_dict`)."""
    from ..calfile.calibration import save_calibration

    save_calibration(path, res.calibration())
    return []


def write_tpoint(res: RunResult, path: str) -> list[str]:
    """``--save-tpoint-model``: TPOINT's model file of the fit; in a joint run one per
    instrument (and session, for per-session terms) from the calibration's views."""
    if res.joint:
        from ..calfile.calibration import write_tpoint_models

        return [
            f"{p}: left out {' '.join(left_out)}"
            for p, left_out in write_tpoint_models(path, res.calibration())
            if left_out
        ]
    comp = res.comp
    est = comp.runs["factor_graph"].estimate
    mod, left_out = fit_model(
        est,
        int(kept_mask(comp.session, est).sum()),
        res.args.azimuth_zero,
        caption=tpoint_caption(comp.session_file) + caption_note(res.numbers.get("masks")),
        template=res.template,
        fixed_arcsec=res.fixed,
    )
    if not mod.terms:
        raise InputError(
            "--save-tpoint-model: no determined theodolite term has a TPOINT name; nothing to write"
        )
    write_model(path, mod)
    if left_out:
        where = "--save-tpoint-model" if to_stdout(path) else path
        return [f"{where}: left out {' '.join(left_out)}"]
    return []


def write_html_report(res: RunResult, path: str) -> list[str]:
    """``--report``: the HTML report (one template for every run: docs/calibrations.md)."""
    from .html_report import wants_stars, write_report  # the report stack: --report only

    with res.step("writing the report"):
        if res.joint:
            stars = None
            if wants_stars(res.numbers):  # every session's stars, numbered by session
                from .pointing import joint_star_rows

                stars = joint_star_rows(res.residual_table(), res.sessions, res.est.s0)
            write_report(path, res.numbers, table=res.residual_table(), stars=stars)
        else:
            write_report(path, res.numbers, res.comp)
    return []


# --------------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Writer:
    """One output format: ``name``, its ``option`` on ``compare``'s command line, ``dest``
    (the argparse attribute that holds the path), ``write(result, path) -> warnings`` and a
    one-line ``doc``."""

    name: str
    option: str
    dest: str
    write: Callable[[RunResult, str], list[str]]
    doc: str


WRITERS: tuple[Writer, ...] = (
    Writer("json", "--json", "json", write_json, "the result object (docs/compare.md)"),
    Writer("residuals", "--residuals", "residuals", write_residuals,
           "the per-sighting residuals CSV"),
    Writer("plot", "--plot", "plot", write_plot, "the residual figure, or a folder of figures"),
    Writer("calibration", "--save-calibration", "save_calibration", write_calibration,
           "the calibration file (docs/calibrations.md)"),
    Writer("tpoint_model", "--save-tpoint-model", "tpoint_model", write_tpoint,
           "TPOINT's model file of the fit (one per instrument in a joint run)"),
    Writer("report", "--report", "report", write_html_report,
           "the self-contained HTML report"),
)  # fmt: skip
"""Every output of ``compare``, in the order they are written (the slow report last)."""


def requested(args: Any) -> dict[str, str | None]:
    """``{option: path or None}`` of every registered output (what
    :func:`inscal_fg.command.check_outputs` checks before any work)."""
    return {w.option: getattr(args, w.dest, None) for w in WRITERS}


def write_all(res: RunResult) -> None:
    """Write every output the command line asks for, in registry order; each writer's
    warnings are printed (``warning: ...`` on standard error)."""
    for w in WRITERS:
        path = getattr(res.args, w.dest, None)
        if path:
            for msg in w.write(res, path):
                print(f"warning: {msg}", file=sys.stderr)


__all__ = ["WRITERS", "Writer", "RunResult", "requested", "write_all"]
