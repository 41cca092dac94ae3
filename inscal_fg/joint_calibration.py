"""Calibration files of joint runs (several sessions or instruments, docs/calibrations.md).

A joint run's ``--save-calibration`` writes **one** file of schema version 2, extended by keys
only: ``params_order`` are the run's labels (``NAME@INSTRUMENT#SESSION``, docs/joint.md), the
covariance and information matrices are over the labels, and a ``joint`` block says which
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

import datetime as _dt
import math
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__, calibration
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
    choose,
    compare_terms,
    instruments,
    is_joint,
    prior_information,
    relabel,
    save_calibration,
    split,
    tpoint_groups,
    tpoint_path,
    validate,
    view,
    write_tpoint_models,
)
from .errors import InputError, located
from .factors import GaussianPrior
from .frames import ARCSEC, Model
from .outputs import same_file  # (by identity; importable from here too)
from .session import time_origin_utc


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def calibration_dict(
    est: Any,
    sessions: list[Any],
    paths: list[str],
    model: Model,
    *,
    notes: list[str] | None = None,
    extra: dict[str, Any] | None = None,
    azimuth_zero: str = "north",
) -> dict[str, Any]:
    """The ``--save-calibration`` object of a joint run (``est``: a
    :class:`inscal_fg.joint.JointEstimate`). The keys of a single-session file
    (:func:`inscal_fg.apply.calibration_dict`) with ``params_order`` = the labels, plus
    ``joint`` and, with random walks, ``session_tracks`` (docs/calibrations.md, key by key)."""
    plan = est.plan
    ident = est.identifiability
    sig = est.sigma_arcsec()
    params: dict[str, Any] = {}
    for q, (label, (base, inst, sess)) in enumerate(zip(plan.names, plan.parts, strict=True)):
        status = ident["status"][label]
        params[label] = {
            "value": float(est.x[q] / ARCSEC),
            "sigma": None if status == "undetermined" else float(sig[q]),
            "determined": status != "undetermined",
            "status": status,
            "name": base,
            "instrument": inst,
            "session": sess,
        }
        if q in est.knots:
            params[label]["random_walk"] = "mean over the sightings (track: session_tracks)"
    walks = bool(est.knots)
    cov = np.asarray(est.cov, dtype=float) / ARCSEC**2
    info = None if walks else (np.asarray(est.information_rad) * ARCSEC**2).tolist()
    r = np.asarray(est.residuals_rad) if est.residuals_rad is not None else None
    kept = np.asarray(est.kept) if est.kept is not None else None
    inst_rows = _instrument_rows(plan)
    entries = []
    for m, s in enumerate(sessions):
        a, b = plan.offsets[m], plan.offsets[m + 1]
        blk = _span(s)
        by_inst: dict[str, Any] = {}
        for inst in sorted({str(i) for i in inst_rows[a:b] if i is not None}):
            sel = (inst_rows[a:b] == inst) & (kept[a:b] if kept is not None else True)
            rr = r[a:b][sel] if r is not None else np.zeros((0, 2))
            by_inst[inst] = {
                "n_used": int(np.sum(sel)),
                "sky_rms_arcsec": (
                    float(math.sqrt(float(np.sum(rr**2)) / rr.shape[0]) / ARCSEC)
                    if rr.shape[0]
                    else None
                ),
            }
        own = [
            lab
            for q, lab in enumerate(plan.names)
            if plan.parts[q][2] == m + 1 or (plan.parts[q][2] is None and _seen(plan, q, a, b))
        ]
        block = est.sessions[m]
        entries.append(
            {
                "session": m + 1,
                "file": str(Path(paths[m]).resolve()),
                "sha256": s.sha256 or _sha256(paths[m]),  # of the bytes read
                "rows": int(s.n),
                **{k: blk[k] for k in ("t_start_s", "t_end_s", "utc_start", "utc_end")},
                "time_origin_utc": time_origin_utc(s),
                "format": s.source_format,
                "azimuth_zero": azimuth_zero if s.source_format == "tpoint" else "north",
                "ins_model": model.ins_model,
                "instruments": block["instruments"],
                "labels": own,
                "n_used": block["n_used"],
                "sky_rms_arcsec": block["sky_rms_arcsec"],
                "by_instrument": by_inst,
            }
        )
    u0 = [e["utc_start"] for e in entries if e["utc_start"]]
    u1 = [e["utc_end"] for e in entries if e["utc_end"]]
    out: dict[str, Any] = {
        "format": CALIBRATION_FORMAT,
        "version": CALIBRATION_VERSION,
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "inscal_fg_version": __version__,
        "method": "factor_graph",
        "source": {"file": None, "sha256": None, "rows": int(sum(s.n for s in sessions))},
        "model": {"ins_model": model.ins_model, "params": list(plan.names)},
        "sessions": entries,
        "span": {
            "t_start_s": None,  # each session has its own time scale: see sessions
            "t_end_s": None,
            "utc_start": min(u0) if u0 else None,
            "utc_end": max(u1) if u1 else None,
        },
        "ins_model": model.ins_model,
        "params_order": list(plan.names),
        "units": {"params": "arcsec", "covariance": "arcsec^2"},
        "params": params,
        "covariance_arcsec2": cov.tolist(),
        "information_per_arcsec2": info,
        "fixed": {str(k): float(v) for k, v in (est.info.get("fixed_arcsec") or {}).items()},
        "rms_arcsec": est.rms_arcsec,
        "s0": est.s0,
        "notes": list(notes or []),
        "extra": dict(extra or {}),
        "azimuth_zero": (
            azimuth_zero if any(s.source_format == "tpoint" for s in sessions) else "north"
        ),
        "joint": {
            "naming": NAMING,
            "n_sessions": len(sessions),
            "instruments": [i for i in plan.instruments if i is not None],
            "base_params": list(model.params),
            "labels": {
                lab: {"name": b, "instrument": i, "session": s}
                for lab, (b, i, s) in zip(plan.names, plan.parts, strict=True)
            },
            "per_session": sorted({p[0] for p in plan.parts if p[2] is not None}),
            "shared_labels": [
                lab for lab, p in zip(plan.names, plan.parts, strict=True) if p[2] is None
            ],  # fmt: skip
        },
    }
    if walks:
        out["session_tracks"] = session_tracks(est, entries)
    return out


def _span(s: Any) -> dict[str, Any]:
    """A session's first and last time (``t_s``, and UTC when it has a ``utc`` column)."""
    out: dict[str, Any] = {
        "t_start_s": float(np.min(s.t_s)) if s.n else None,
        "t_end_s": float(np.max(s.t_s)) if s.n else None,
        "utc_start": None,
        "utc_end": None,
    }
    if s.utc is not None and s.n:
        utc = np.asarray(s.utc, dtype="datetime64[ns]")
        out["utc_start"] = str(utc.min().astype("datetime64[ms]")) + "Z"
        out["utc_end"] = str(utc.max().astype("datetime64[ms]")) + "Z"
    return out


def _instrument_rows(plan: Any) -> np.ndarray:
    """Each sighting's instrument (None for an unnamed one), from the theodolite copies."""
    n = plan.offsets[-1]
    out = np.full(n, None, dtype=object)
    for cp in plan.copy:
        for q in np.unique(cp):
            if q >= 0 and plan.parts[q][1] is not None:
                out[cp == q] = plan.parts[q][1]
    return out


def _seen(plan: Any, q: int, a: int, b: int) -> bool:
    j = plan.model.index(plan.parts[q][0])
    return bool(np.any(plan.copy[j][a:b] == q))


def session_tracks(est: Any, entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per session with random walks, the tracks block of a single-session file
    (:func:`inscal_fg.drift.track_blocks`'s keys) over labels: ``block_labels`` are the
    session's constant labels and ``LABEL[j]``, ``LABEL[j+1]`` of each walk; per knot interval
    the state and its joint covariance (from the joint solve's covariance of every key)."""
    plan = est.plan
    v = np.asarray(est.key_values, dtype=float)
    C = np.asarray(est.key_cov, dtype=float)
    out = []
    for e in entries:
        m = e["session"]
        walks = [q for q in est.knots if (plan.parts[q][2] or 1) == m]
        if not walks:
            continue
        consts = [plan.names.index(lab) for lab in e["labels"]]
        consts = [q for q in consts if q not in est.knots]
        pos0, tk = est.knots[walks[0]]
        n_knots = len(tk)
        knot_s = float(tk[1] - tk[0])
        labels = [plan.names[q] for q in consts]
        for q in walks:
            labels += [f"{plan.names[q]}[j]", f"{plan.names[q]}[j+1]"]
            assert len(est.knots[q][1]) == n_knots  # one grid per session (joint._random_walks)
        z_all, c_all = [], []
        for j in range(n_knots - 1):
            keys = list(consts)
            for q in walks:
                pos = est.knots[q][0]
                keys += [int(pos[j]), int(pos[j + 1])]
            z_all.append((v[keys] / ARCSEC).tolist())
            c_all.append((C[np.ix_(keys, keys)] / ARCSEC**2).tolist())
        q_walk = est.info.get("random_walk_arcsec_per_sqrt_s") or {}
        out.append(
            {
                "session": m,
                "knot_t0_s": float(tk[0]),
                "knot_s": knot_s,
                "n_knots": n_knots,
                "random_walk_arcsec_per_sqrt_s": {
                    plan.names[q]: q_walk[plan.names[q]] for q in walks
                },  # fmt: skip
                "schuler": [],
                "schuler_period_s": 84.4 * 60.0,
                "block_labels": labels,
                "interval_state_arcsec": z_all,
                "interval_covariance_arcsec2": c_all,
                "t_start_s": e["t_start_s"],
                "t_end_s": e["t_end_s"],
                "time_origin_utc": e["time_origin_utc"],
            }
        )
    return out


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
    ``random_walk``: the run's walks (given or chosen by auto); a previous calibration cannot
    be the prior of a label that is a random walk here (its key is the walk's first knot, the
    previous value a constant): refused naming the label; the other labels take it."""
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
        both = [n for n in prior.names if n in walks]
        if both:
            raise InputError(
                located(args.prior_from, None, "params_order",
                        f"{' '.join(both)} would take the previous value as a prior and is a "
                        "random walk in this run", "drop --random-walk on it (a prior on the "
                        "other labels is fine) or drop --prior-from")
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
    object ``obj``, the calibration file and the TPOINT model files written (staged: all or
    none with the run's other outputs). Returns warnings to print."""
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
    if not (args.save_calibration or args.tpoint_model):
        return warnings
    notes = list(obj["identifiability"].get("notes", [])) + list(over["notes"])
    if est.knots:
        notes.append(
            "random-walk labels: params hold the track's mean over the label's sightings; "
            "session_tracks hold the tracks (apply interpolates them at each row's time)"
        )
    cal = calibration_dict(
        est,
        sessions,
        paths,
        model,
        notes=notes,
        extra={"prior_from": over["prior_block"]} if over["prior_block"] else None,
        azimuth_zero=getattr(args, "azimuth_zero", "north"),
    )
    if args.save_calibration:
        save_calibration(args.save_calibration, cal)
    if args.tpoint_model:
        for path, left_out in write_tpoint_models(args.tpoint_model, cal):
            if left_out:
                warnings.append(f"{path}: left out {' '.join(left_out)}")
    return warnings
