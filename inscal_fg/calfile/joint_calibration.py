"""Calibration files of joint runs (several sessions or instruments, docs/calibrations.md).

A joint run's ``--save-calibration`` writes **one** file of schema version 2 (written by the
one writer of every run, :func:`inscal_fg.calibration.calibration_dict`, of which a single
session is the one-group case), extended by keys only: ``params_order`` are the run's labels
(``NAME@INSTRUMENT#SESSION``, docs/joint.md), the covariance and information matrices are
over the labels, and a ``joint`` block says which
label is which term of which instrument and session; ``sessions`` has one entry per session
(file, SHA-256, time span, INS model, its labels, sightings used and sky RMS per instrument);
``session_tracks`` holds the random-walk tracks of each session with walks. One file, not one
per session: the shared instrument terms are correlated with every night's INS terms, and only
the covariance over all labels propagates that (into ``apply``'s sigmas, a ``--prior-from``).

Every consumer of a single-session calibration takes a *view* of a joint file
(:func:`view`): the labels of one instrument and one session renamed to plain names, their
covariance (the sub-matrix) and their information (the others marginalized,
``W_ss - W_so W_oo^+ W_os``), so the single-session code paths (``apply``, ``--prior-from``,
``--previous``, the TPOINT model file) run unchanged on it. Which instrument and which session
is always explicit: a choice that the file leaves open is refused in one line naming the
option that settles it.

Conventions: values arcsec, covariances arcsec^2, information matrices arcsec^-2.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..estimation.factors import GaussianPrior
from ..model.frames import Model
from ..plumbing.errors import InputError, located
from ..plumbing.outputs import same_file  # (by identity; importable from here too)
from . import calibration
from .calibration import (  # noqa: F401 (re-exported: callers import them from here)
    CALIBRATION_FORMAT,
    CALIBRATION_VERSION,
    NAMING,
    NO_SESSION,
    _joint_matrix,
    _parts,
    _sha256,
    _track_view,
    base_name,
    calibration_dict,
    choose,
    compare_terms,
    instruments,
    is_joint,
    prior_information,
    relabel,
    save_calibration,
    session_tracks,
    split,
    tpoint_groups,
    tpoint_path,
    validate,
    view,
    write_tpoint_models,
)

# --------------------------------------------------------------------------------------------
# Reading: validation and views
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# A previous calibration in a joint run: by label
# --------------------------------------------------------------------------------------------


def prior_from_labels(
    cal: dict[str, Any],
    target: list[str],
    ins_model: str,
    inflate: float = 1.0,
    *,
    instrument: str | None = None,
    where: str = "--prior-from",
) -> tuple[Any, list[str]]:
    """The joint Gaussian prior a previous calibration gives on this joint run's labels
    (:func:`relabel`): its values and information, the labels not carried marginalized out,
    sigmas times ``inflate`` (as :func:`inscal_fg.calibration.prior_from`)."""
    W, how = prior_information(cal, inflate, where)
    mapping, notes = relabel(cal, target, ins_model, instrument=instrument, where=where)
    if not mapping:
        raise InputError(
            located(where, None, "params_order",
                    f"no label in common with this run ({' '.join(target)})",
                    "estimate the same terms, or name the previous file's instrument with "
                    "--prior-instrument")
        )  # fmt: skip
    order = list(cal["params_order"])
    s = [order.index(lab) for lab in mapping]
    o = [q for q in range(len(order)) if q not in s]
    Wm = W[np.ix_(s, s)]
    if o:
        Wm = Wm - W[np.ix_(s, o)] @ np.linalg.pinv(W[np.ix_(o, o)]) @ W[np.ix_(o, s)]
    mean = np.array([float(cal["params"][lab]["value"]) for lab in mapping])
    names = tuple(mapping.values())
    notes = [
        f"prior from {where}: {' '.join(names)} (values and {how}"
        + (f", sigmas times {inflate:g}" if inflate != 1 else "")
        + ")"
    ] + notes
    return GaussianPrior(names, mean, 0.5 * (Wm + Wm.T) / inflate**2), notes


def previous_block(
    obj: dict[str, Any],
    cal: dict[str, Any],
    *,
    file: str,
    threshold: float,
    instrument: str | None,
    prior_inflate: float | None,
) -> dict[str, Any]:
    """``--previous`` in a joint run: :func:`inscal_fg.calibration.compare_terms` by label
    (:func:`relabel`); per-session labels of either run are not compared (another night)."""
    target = list(obj["model"]["labels"])
    mapping, _ = relabel(cal, target, obj["model"]["ins_model"], instrument=instrument)
    prev = dict(cal)
    prev["params_order"] = [mapping.get(lab, lab) for lab in cal["params_order"]]
    prev["params"] = {mapping.get(lab, lab): p for lab, p in cal["params"].items()}
    new = {}
    for lab, p in obj["parameters"].items():
        new[lab] = {
            "value": p["value"],
            "sigma": p["sigma"],
            "determined": p["status"] != "undetermined" and p["value"] is not None,
        }
    block = compare_terms(
        new, obj["model"]["ins_model"], prev, threshold=threshold, prior_inflate=prior_inflate,
        file=file,
    )  # fmt: skip
    for lab, row in block["terms"].items():
        if "#" in lab and row["verdict"] != "not compared":
            row.update(
                difference=None,
                sigma_difference=None,
                z=None,
                verdict="not compared",
                reason="a per-session term: session N of another run is another night",
            )
        elif "#" in lab and row.get("reason") in (None, "not in the previous"):
            row["reason"] = "a per-session term: session N of another run is another night"
    block["changed"] = [n for n, r in block["terms"].items() if r["verdict"] == "changed"]
    return block


# --------------------------------------------------------------------------------------------
# TPOINT model files: one per instrument (and per session where its terms are per session)
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# compare's options
# --------------------------------------------------------------------------------------------
def prior_session(text: str | None) -> int | None:
    """``--prior-session N|none``: a session number (>= 1), :data:`NO_SESSION`, or None."""
    if text is None:
        return None
    t = str(text).strip().lower()
    if t == "none":
        return NO_SESSION
    try:
        n = int(t)
    except ValueError:
        n = -1
    if n < 1:
        raise InputError(
            located(None, None, "--prior-session", f"{text!r} is not a session number",
                    "give N >= 1 (the calibration's session) or none")
        )  # fmt: skip
    return n


def single_view(cal: dict[str, Any], args: Any, model: Model, where: str) -> dict[str, Any]:
    """A previous calibration as a single-session run uses it (``--prior-from``,
    ``--previous``): a joint one through :func:`view` with ``--prior-instrument`` and
    ``--prior-session``; a single-session one as it is (those options refused)."""
    inst = getattr(args, "prior_instrument", None)
    sess = prior_session(getattr(args, "prior_session", None))
    if not is_joint(cal):
        if inst is not None or sess is not None:
            opt = "--prior-instrument" if inst is not None else "--prior-session"
            raise InputError(
                located(where, None, "joint", f"{opt}: this calibration is of one session and "
                        "instrument", f"drop {opt}")
            )  # fmt: skip
        return cal
    return view(cal, inst, sess, where=where, need=list(model.params))


def over_time(
    args: Any,
    sessions: list[Any],
    model: Model,
    plan: Any,
    random_walk: dict[str, float] | None = None,
) -> dict[str, Any]:
    """``--prior-from`` / ``--previous`` of a joint run: the previous calibrations read and
    the prior on this run's labels built; ``{"prior", "prior_block", "previous", "notes"}``.
    ``random_walk``: the run's walks (given or chosen by auto); a label that is a random walk
    here takes no prior from a previous calibration (its key is the walk's first knot, the
    previous value a constant): its information marginalized out, a note naming it
    (:func:`inscal_fg.calibration.walks_out_of_prior`); the other labels take theirs."""
    out: dict[str, Any] = {"prior": None, "prior_block": None, "previous": None, "notes": []}
    calibration.check_previous_options(args)
    if getattr(args, "prior_session", None) is not None:
        raise InputError(
            located(None, None, "--prior-session", "a joint run carries the previous terms by "
                    "label; per-session terms of another run carry nothing", "drop it")
        )  # fmt: skip
    inst = getattr(args, "prior_instrument", None)
    if inst is not None and not (args.prior_from or args.previous):
        raise InputError(
            located(None, None, "--prior-instrument", "given without --prior-from/--previous",
                    "add one or drop it")
        )  # fmt: skip
    if inst is not None and inst not in plan.instruments:
        raise InputError(
            located(None, None, "--prior-instrument", f"no instrument {inst!r} in this run "
                    f"({' '.join(str(i) for i in plan.instruments)})", "name one of them")
        )  # fmt: skip
    if args.prior_from:
        cal = calibration.read(args.prior_from)
        k = 1.0 if args.prior_inflate is None else float(args.prior_inflate)
        prior, notes = prior_from_labels(
            cal, list(plan.names), model.ins_model, k, instrument=inst, where=args.prior_from
        )
        walks = {plan.names[q] for name in (random_walk or {}) for q in plan.expand(
            name, "--random-walk")}  # fmt: skip
        prior, note = calibration.walks_out_of_prior(prior, walks, args.prior_from)
        notes = notes + ([note] if note else [])
        if prior is None:
            raise InputError(
                located(args.prior_from, None, "params_order",
                        "every label it carries is a random walk in this run, so nothing is "
                        "left of the prior", "drop --prior-from or a --random-walk")
            )  # fmt: skip
        out["prior"] = prior
        out["notes"] += notes
        out["prior_block"] = calibration.prior_block(args.prior_from, cal, k, prior, notes)
    if args.previous:
        prev = calibration.read(args.previous)
        if not relabel(prev, list(plan.names), model.ins_model, instrument=inst)[0]:
            raise InputError(
                located(args.previous, None, "params_order",
                        f"no label in common with this run ({' '.join(plan.names)})",
                        "estimate the same terms, or name the previous file's instrument with "
                        "--prior-instrument")
            )  # fmt: skip
        out["previous"] = prev
        out["previous_file"] = str(args.previous)
        out["same_as_prior"] = bool(args.prior_from) and same_file(args.previous, args.prior_from)
        out["threshold"] = args.change_threshold or calibration.CHANGE_THRESHOLD
        out["inflate"] = 1.0 if args.prior_inflate is None else float(args.prior_inflate)
    return out


def finish(
    args: Any,
    over: dict[str, Any],
    est: Any,
    obj: dict[str, Any],
    sessions: list[Any],
    paths: list[str],
    model: Model,
) -> list[str]:
    """After a joint solve: the ``prior_from`` and ``previous`` blocks added to the JSON
    object ``obj``. Returns warnings to print. The calibration file and the TPOINT model files
    are written by their registered writers (:mod:`inscal_fg.writers`), as every output."""
    warnings: list[str] = []
    if over["prior_block"] is not None:
        obj["prior_from"] = over["prior_block"]
    if over["previous"] is not None:
        obj["previous"] = previous_block(
            obj,
            over["previous"],
            file=over["previous_file"],
            threshold=over["threshold"],
            instrument=getattr(args, "prior_instrument", None),
            prior_inflate=over["inflate"] if over["same_as_prior"] else None,
        )
    return warnings
