"""Calibrations over time: a previous calibration as the prior of a new solve, the new one held
against the previous one, and the TPOINT model file of a calibration.

The calibration file itself (``compare --save-calibration``) is written by
:func:`calibration_dict` (every run: one session is the one-group case of a joint run's file)
and read by :func:`load`, the one strict reader of
every command (``apply``'s :func:`~inscal_fg.apply.load_calibration` builds its arrays from
what it gives); this module works on what those give.

Conventions: values arcsec, covariances arcsec^2, information matrices arcsec^-2.

*Prior from a previous calibration* (``compare --prior-from CAL.json [--prior-inflate K]``):
the previous answer's values ``mu`` and information ``W`` (its saved
``information_per_arcsec2``; else the inverse of its covariance over the determined terms)
become one joint Gaussian prior ``(x - mu)^T W (x - mu) / K^2`` on the terms both calibrations
estimate (a sigma times K). With K = 1 and a sound previous calibration this is the previous
session's likelihood to first order, so the answer equals the joint solve of both sessions.

*Change against a previous calibration* (``compare --previous CAL.json``): per term
``d = new - previous`` with ``sigma_d = sqrt(sigma_new^2 + sigma_prev^2)`` (independent
sessions), or ``sqrt(K^2 sigma_prev^2 - sigma_new^2)`` when the same file was also the prior (a
Gaussian update: the new value already contains the previous one); ``z = d / sigma_d``;
verdict ``changed`` when ``|z| > threshold`` (default 3: a false alarm rate of 0.27 % per
unchanged term for Gaussian errors, detection 97.7 % of a 5-sigma change).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..estimation.factors import GaussianPrior
from ..estimation.joint import split_label
from ..estimation.results import Estimate
from ..inputs import stdio
from ..inputs.session import time_origin_utc as _time_origin
from ..inputs.stdio import check_input_file
from ..inputs.tpoint import (
    ModTerm,
    TpointModelFile,
    model_from_record,
    model_from_terms,
    model_record,
    model_text,
    noise_estimated,
)
from ..model.frames import ARCSEC, INS_PARAMS, LATENCY, Model
from ..model.limits import PARAM_ARCSEC
from ..model.terms import from_tpoint, is_term, lookup, tpoint_sign
from ..plumbing.errors import EstimationError, InputError, located, plain
from ..plumbing.guard import run
from ..plumbing.outputs import (
    _jsonable,
    atomic_write_text,
    check_paths,
    human_text_off,
    protect,
    stdout_taken,
    to_stdout,
    write_json,
)

CHANGE_THRESHOLD = 3.0
"""|new - previous| / sigma of the difference above which a term is reported as changed."""


CALIBRATION_FORMAT = "inscal_fg.calibration"


CALIBRATION_VERSION = 2


READABLE_VERSIONS = (1, 2)
"""Schema versions :func:`load_calibration` reads: 1 (no ``model``/``sessions``/``span`` blocks;
unambiguous, its ``ins_model`` and ``params_order`` say the model) and 2 (this version)."""


def _sha256(path: str | os.PathLike) -> str | None:
    if stdio.is_stdin(path):
        return hashlib.sha256(stdio.data()).hexdigest()
    try:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return h.hexdigest()
    except OSError:
        return None


def calibration_dict(
    estimate: Any,
    session_file: str | None = None,
    rows: int = 0,
    fixed_arcsec: dict[str, float] | None = None,
    notes: list[str] | None = None,
    *,
    sessions: list[Any] | None = None,
    extra: dict[str, Any] | None = None,
    time_origin_utc: str | None = None,
    azimuth_zero: str = "north",
    tpoint_model: dict[str, Any] | None = None,
    sha256: str | None = None,
    paths: list[str] | None = None,
    model: Model | None = None,
) -> dict[str, Any]:
    """The ``--save-calibration`` object of any run: one writer, one set of top-level keys, of
    which a single session is the one-group case (docs/calibrations.md, key by key).

    ``estimate``: the factor graph's :class:`~inscal_fg.results.Estimate` of one session, or a
    joint solve's :class:`inscal_fg.joint.JointEstimate` (several sessions or instruments).
    One session: ``session_file``, ``rows``, ``fixed_arcsec``, ``sessions`` (its one record:
    ``file``, ``sha256``, ``rows``, span; default: the ``source``), ``time_origin_utc``,
    ``tpoint_model`` (:func:`tpoint_model_block`) and ``sha256`` (of the bytes the session was
    read from, :attr:`inscal_fg.session.Session.sha256`; None: the file's as it is now). A
    joint solve: ``sessions`` (the :class:`~inscal_fg.session.Session` objects read),
    ``paths`` (their files) and ``model`` (the run's model over base names).

    Keys: ``format`` ("inscal_fg.calibration"), ``version`` (2), ``created_utc`` (ISO 8601),
    ``inscal_fg_version``, ``method`` (the estimator), ``source`` (``file``, ``sha256``,
    ``rows``), ``ins_model``, ``params_order`` (the names, or the labels of a joint run
    ``NAME@INSTRUMENT#SESSION``: the order of the covariance), ``units``
    (``{"params": "arcsec", "covariance": "arcsec^2"}``), ``params`` (``{NAME: {"value",
    "sigma", "determined"}}`` arcsec; sigma null where undetermined; a joint run's records add
    ``status``, ``name``, ``instrument``, ``session``), ``covariance_arcsec2`` (k x k list of
    lists, null entries where not finite, or null), ``fixed`` (``{NAME: arcsec}`` held-fixed
    values), ``rms_arcsec``, ``s0``, ``notes`` (identifiability warnings in plain words).
    Version 2 adds ``model`` (``ins_model``, ``params``: what ``apply`` checks), ``sessions``
    (one entry per session: ``file``, ``sha256``, ``rows``, ``t_start_s``, ``t_end_s``,
    ``utc_start``, ``utc_end``; a joint run's add ``session``, ``time_origin_utc``, ``format``,
    ``azimuth_zero``, ``ins_model``, ``instruments``, ``labels``, ``n_used``,
    ``sky_rms_arcsec``, ``by_instrument``), ``span`` (first and last time over the sessions;
    ``t_start_s``/``t_end_s`` null with several sessions, each having its own time scale),
    ``information_per_arcsec2`` (the information matrix of the solve, k x k, or null; exact
    also along undetermined directions, where the covariance is gauge-fixed) and ``extra``
    (e.g. ``prior_from``). A random-walk solve of one session adds ``tracks``
    (:func:`inscal_fg.drift.track_blocks`: the knot grid ``knot_t0_s knot_s n_knots``,
    ``random_walk_arcsec_per_sqrt_s``, ``schuler`` and ``schuler_period_s``,
    ``block_labels``, per knot interval the state ``interval_state_arcsec`` and its
    covariance ``interval_covariance_arcsec2``, the calibrated span ``t_start_s t_end_s`` and
    ``time_origin_utc``, the UTC of ``t_s = 0`` or null), which ``apply`` interpolates at
    each row's time; ``params`` and ``covariance_arcsec2`` are then the values at the last
    sighting; a joint one adds ``session_tracks`` (:func:`session_tracks`, the same block per
    session over labels). Added since (old files without them mean north and no block):
    ``azimuth_zero`` (``north`` or ``south``: the origin the session's TPOINT file was read
    with, ``--azimuth-zero``; ``north`` for a CSV session; it changes only the TPOINT signs of
    ``--tpoint-model``, the terms themselves are in the project's convention),
    ``tpoint_model`` (:func:`tpoint_model_block`, or null: what the fit's TPOINT model file is
    written from, so that ``python -m inscal_fg.calibration CAL.json --tpoint-model`` writes
    the file ``compare --save-tpoint-model`` wrote; null in a joint file, whose model files are
    written from the views of :func:`write_tpoint_models`) and ``joint`` (null for one session
    without an instrument column; else which label is which term of which instrument and
    session: ``naming``, ``n_sessions``, ``instruments``, ``base_params``, ``labels``,
    ``per_session``, ``shared_labels``; a file with this block is read through a view,
    :func:`view`).
    """
    if hasattr(estimate, "plan"):  # a joint solve: several sessions or instruments
        part = _joint_part(estimate, list(sessions or []), list(paths or []), model, azimuth_zero)
        walks = {"session_tracks": part.pop("session_tracks")} if estimate.knots else {}
    else:
        part = _one_session_part(
            estimate, session_file, rows, fixed_arcsec, sessions, sha256, azimuth_zero
        )
        walks = (
            {"tracks": {**estimate.tracks, "time_origin_utc": time_origin_utc}}
            if estimate.tracks
            else {}
        )
        part["tpoint_model"] = tpoint_model
    entries = part["sessions"]
    t0 = [s.get("t_start_s") for s in entries if s.get("t_start_s") is not None]
    t1 = [s.get("t_end_s") for s in entries if s.get("t_end_s") is not None]
    u0 = [s.get("utc_start") for s in entries if s.get("utc_start")]
    u1 = [s.get("utc_end") for s in entries if s.get("utc_end")]
    one = len(entries) == 1  # several sessions: each has its own time scale (see sessions)
    order = part["params_order"]
    return {
        "format": CALIBRATION_FORMAT,
        "version": CALIBRATION_VERSION,
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "inscal_fg_version": __version__,
        "method": part["method"],
        "source": part["source"],
        "model": {"ins_model": part["ins_model"], "params": list(order)},
        "sessions": entries,
        "span": {
            "t_start_s": min(t0) if t0 and one else None,
            "t_end_s": max(t1) if t1 and one else None,
            "utc_start": min(u0) if u0 else None,
            "utc_end": max(u1) if u1 else None,
        },
        "ins_model": part["ins_model"],
        "params_order": list(order),
        "units": {"params": "arcsec", "covariance": "arcsec^2"},
        "params": part["params"],
        "covariance_arcsec2": part["covariance_arcsec2"],
        "information_per_arcsec2": part["information_per_arcsec2"],
        "fixed": part["fixed"],
        "rms_arcsec": part["rms_arcsec"],
        "s0": part["s0"],
        "notes": list(notes or []),
        "extra": dict(extra or {}),
        "azimuth_zero": part["azimuth_zero"],
        "tpoint_model": part.get("tpoint_model"),
        "joint": part.get("joint"),
        **walks,
    }


def _one_session_part(
    estimate: Estimate,
    session_file: str | None,
    rows: int,
    fixed_arcsec: dict[str, float] | None,
    sessions: list[dict[str, Any]] | None,
    sha256: str | None,
    azimuth_zero: str,
) -> dict[str, Any]:
    """The parts of :func:`calibration_dict` that a single session's estimate gives."""
    k = estimate.model.k
    det = np.ones(k, dtype=bool) if estimate.determined is None else np.asarray(estimate.determined)
    cov = None
    if estimate.cov is not None:
        cov = np.asarray(estimate.cov, dtype=float) / ARCSEC**2
    params = estimate.params_arcsec()
    for j, name in enumerate(estimate.model.params):
        params[name]["determined"] = bool(det[j])
    info_rad = (estimate.info or {}).get("information_rad")
    source = {
        "file": None if session_file is None else str(Path(session_file).resolve()),
        "sha256": sha256 if sha256 is not None or session_file is None else _sha256(session_file),
        "rows": int(rows),
    }
    return {
        "method": estimate.method,
        "source": source,
        "sessions": list(sessions) if sessions else [dict(source)],
        "ins_model": estimate.model.ins_model,
        "params_order": list(estimate.model.params),
        "params": params,
        "covariance_arcsec2": None if cov is None else cov.tolist(),
        "information_per_arcsec2": (
            None if info_rad is None else (np.asarray(info_rad) * ARCSEC**2).tolist()
        ),
        "fixed": dict(fixed_arcsec or {}),
        "rms_arcsec": estimate.rms_arcsec,
        "s0": estimate.s0,
        "azimuth_zero": azimuth_zero,
        "joint": None,
    }


def _joint_part(
    est: Any, sessions: list[Any], paths: list[str], model: Model | None, azimuth_zero: str
) -> dict[str, Any]:
    """The parts of :func:`calibration_dict` that a joint solve gives (``est``: a
    :class:`inscal_fg.joint.JointEstimate`): the records over the labels, the covariance and
    information over the labels, one ``sessions`` entry per session, the ``joint`` block and
    the ``session_tracks``."""
    plan = est.plan
    model = model if model is not None else plan.model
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
    cov = np.asarray(est.cov, dtype=float) / ARCSEC**2
    info = None if est.knots else (np.asarray(est.information_rad) * ARCSEC**2).tolist()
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
                "time_origin_utc": _time_origin(s),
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
    return {
        "method": "factor_graph",
        "source": {"file": None, "sha256": None, "rows": int(sum(s.n for s in sessions))},
        "sessions": entries,
        "ins_model": model.ins_model,
        "params_order": list(plan.names),
        "params": params,
        "covariance_arcsec2": cov.tolist(),
        "information_per_arcsec2": info,
        "fixed": {str(k): float(v) for k, v in (est.info.get("fixed_arcsec") or {}).items()},
        "rms_arcsec": est.rms_arcsec,
        "s0": est.s0,
        "azimuth_zero": (
            azimuth_zero if any(s.source_format == "tpoint" for s in sessions) else "north"
        ),
        "tpoint_model": None,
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
        "session_tracks": session_tracks(est, entries) if est.knots else [],
    }


def _span(s: Any) -> dict[str, Any]:
    """A session's first and last time (``t_s``, and UTC when it has a ``utc`` column): its
    :meth:`~inscal_fg.session.Session.time_span` without the ``span_s`` the JSON adds."""
    return {k: v for k, v in s.time_span().items() if k != "span_s"}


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


def save_calibration(path: str | os.PathLike, calibration: dict[str, Any]) -> None:
    """Write a calibration object atomically, after the reader's checks on it as it will be
    read (:func:`inscal_fg.calibration.check`): a file this version writes is one it reads.
    A solve whose answer the reader would refuse (a sigma beyond 180 deg, ...) is an
    EstimationError (exit 3) and nothing is written."""
    try:
        check(json.loads(json.dumps(_jsonable(calibration), allow_nan=False)), str(path))
    except InputError as err:
        raise EstimationError(
            f"the calibration is not saved, it would not be readable: {err}"
        ) from None
    write_json(path, calibration)


def load_calibration(
    path: str | os.PathLike, joint_ok: bool = False
) -> tuple[Model | None, np.ndarray, np.ndarray | None, dict[str, float], dict[str, Any]]:
    """Read ``CAL.json``: ``(model, x_rad (k,), cov_rad2 (k, k) or None, fixed_rad, raw dict)``.

    The file is read by :func:`inscal_fg.calibration.load`, the one strict reader of every
    command (types, ranges, finite numbers, known names; one line naming the key otherwise).
    A joint calibration (several sessions or instruments, :mod:`inscal_fg.joint_calibration`)
    is refused unless ``joint_ok``; then ``model`` is None and ``x`` and ``cov`` are over its
    labels (``params_order``): take a view of one instrument and session to use it
    (:func:`inscal_fg.joint_calibration.view`).

    Non-finite (null) covariance entries are set to zero. For undetermined parameters the
    factor graph's covariance is the gauge-fixed one (nearly zero along the unobservable
    direction, the determined combination's uncertainty carried by the other parameters), so
    the propagated sigma is that of the determined combinations."""
    where = str(path)
    cal = load(path)
    joint = is_joint(cal)
    if joint and not joint_ok:
        raise InputError(
            located(where, None, "joint", "a joint calibration (several sessions or "
                    "instruments) where one of one session is needed",
                    "take a view: inscal_fg.joint_calibration.view")
        )  # fmt: skip
    order = list(cal["params_order"])
    model = None if joint else Model(cal["ins_model"], tuple(order))
    x = np.array([cal["params"][n]["value"] for n in order], dtype=float) * ARCSEC
    fixed = {n: v * ARCSEC for n, v in (cal.get("fixed") or {}).items()}
    cov = None
    if cal.get("covariance_arcsec2") is not None:
        raw = [[math.nan if v is None else v for v in r] for r in cal["covariance_arcsec2"]]
        cov = np.array(raw, dtype=float) * ARCSEC**2
        cov[~np.isfinite(cov)] = 0.0
    return model, x, cov, fixed, cal


# --------------------------------------------------------------------------------------------
# Reading what a calibration file holds
# --------------------------------------------------------------------------------------------
def read(path: str | os.PathLike) -> dict[str, Any]:
    """The calibration object of a file (single-session or joint), read by :func:`load`."""
    return load(path)


def terms(cal: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{NAME: {"value", "sigma", "determined"}}`` arcsec of a calibration object."""
    out = {}
    for name in cal["params_order"]:
        p = cal["params"][name]
        out[name] = {
            "value": float(p["value"]),
            "sigma": None if p.get("sigma") is None else float(p["sigma"]),
            "determined": bool(p.get("determined", True)),
        }
    return out


def _matrix(cal: dict[str, Any], key: str) -> np.ndarray | None:
    """:func:`_joint_matrix`, kept only when it is (k, k) over ``params_order``."""
    m = _joint_matrix(cal, key)
    k = len(cal["params_order"])
    return m if m is None or m.shape == (k, k) else None


def information(cal: dict[str, Any]) -> tuple[np.ndarray | None, str]:
    """The calibration's information matrix (k, k) arcsec^-2 in ``params_order`` and where it
    came from: the saved ``information_per_arcsec2`` (version 2), else the inverse of the
    covariance over the determined terms (zero rows and columns for the undetermined ones,
    whose gauge-fixed covariance says nothing), else None."""
    W = _matrix(cal, "information_per_arcsec2")
    if W is not None and np.all(np.isfinite(W)):
        return 0.5 * (W + W.T), "the saved information matrix"
    C = _matrix(cal, "covariance_arcsec2")
    if C is None:
        return None, "no covariance in the file"
    det = np.array([t["determined"] for t in terms(cal).values()])
    W = np.zeros_like(C)
    idx = np.flatnonzero(det)
    sub = C[np.ix_(idx, idx)]
    if idx.size == 0 or not np.all(np.isfinite(sub)):
        return None, "no finite covariance of determined terms"
    W[np.ix_(idx, idx)] = np.linalg.inv(sub)
    how = "the inverse covariance"
    if idx.size < det.size:
        how += " of the determined terms (the undetermined ones carry no prior)"
    return 0.5 * (W + W.T), how


# --------------------------------------------------------------------------------------------
# The one strict reader of calibration files (docs/calibrations.md, "Reading a calibration")
# --------------------------------------------------------------------------------------------
MAX_JSON_DEPTH = 16
"""Deepest nesting of arrays and objects a calibration file may have (the deepest the writers
make is 6: ``session_tracks[i].interval_covariance_arcsec2[j][a][b]``)."""
MAX_INT_DIGITS = 18
"""Longest integer literal read (a count of sightings or knots has far fewer digits)."""
MAX_SIGMA_ARCSEC = 180.0 * 3600.0
"""Largest sigma a calibration may hold: 180 deg. A variance (and any covariance entry) is
at most its square, ``(3600 * 180)^2 = 4.2e11`` arcsec^2; a larger one says nothing a
direction can use (and 1e300 made ``apply`` print sigmas of 4.4e150 arcsec)."""
MAX_VARIANCE_ARCSEC2 = MAX_SIGMA_ARCSEC**2
MIN_SIGMA_ARCSEC = 1e-30
"""Smallest sigma of a determined term: 0 (or 1e-200, whose square is 0) claims an exact value
(``history`` divided by it); the fit of a noiseless simulated session stays far above."""
MAX_INFORMATION_PER_ARCSEC2 = MIN_SIGMA_ARCSEC**-2
"""Largest entry of an information matrix, 1e60 arcsec^-2: that of the smallest sigma (1e300
would overflow the marginalization's products)."""
_FIX = "give a file written by compare --save-calibration"
_STATUSES = ("determined", "weak", "undetermined")


class _Literal:
    """A number literal the reader refuses (NaN, Infinity, 1e400, a 5,000-digit integer),
    kept in place so that the refusal can name its key."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text


class _Object(dict):
    """A JSON object; ``dup`` names a key given twice (JSON leaves that open)."""

    dup: str | None = None


def _object(pairs: list[tuple[str, Any]]) -> _Object:
    out = _Object(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        out.dup = next(k for k, _ in pairs if k in seen or seen.add(k))  # type: ignore[func-returns-value]
    return out


def _int_literal(text: str) -> int | _Literal:
    return _Literal(text) if len(text.lstrip("-")) > MAX_INT_DIGITS else int(text)


def _float_literal(text: str) -> float | _Literal:
    v = float(text)
    return v if math.isfinite(v) else _Literal(text)


def _key(path: str, k: Any) -> str:
    return f"{path}[{k}]" if isinstance(k, int) else (f"{path}.{k}" if path else str(k))


def _clean_json(where: str, text: str) -> Any:
    """``text`` parsed, with every number finite and every integer short, no key twice and no
    nesting deeper than :data:`MAX_JSON_DEPTH`; one-line InputError naming the key."""
    try:
        obj = json.loads(
            text, parse_constant=_Literal, parse_int=_int_literal, parse_float=_float_literal,
            object_pairs_hook=_object,
        )  # fmt: skip
    except RecursionError:
        raise InputError(
            located(where, None, None, f"nested deeper than {MAX_JSON_DEPTH} levels", _FIX)
        ) from None
    except json.JSONDecodeError as err:
        what = f"not valid JSON ({err.msg})"
        raise InputError(located(where, err.lineno, None, what, _FIX)) from None
    stack: list[tuple[Any, str, int]] = [(obj, "", 0)]
    while stack:
        v, path, depth = stack.pop()
        if isinstance(v, _Literal):
            what = (
                f"the integer literal of {len(v.text)} digits is longer than {MAX_INT_DIGITS}"
                if v.text.lstrip("-").isdigit()
                else f"{v.text[:20]} is not finite (a number of a calibration is finite)"
            )
            raise InputError(located(where, None, path or None, what, _FIX))
        if isinstance(v, (dict, list)):
            if depth >= MAX_JSON_DEPTH:
                raise InputError(
                    located(where, None, path or None,
                            f"nested deeper than {MAX_JSON_DEPTH} levels", _FIX)
                )  # fmt: skip
            if isinstance(v, _Object) and v.dup is not None:
                raise InputError(
                    located(where, None, _key(path, v.dup), "the key is given twice",
                            "give it once")
                )  # fmt: skip
            items = v.items() if isinstance(v, dict) else enumerate(v)
            for k, w in items:
                if isinstance(w, (dict, list, _Literal)):
                    stack.append((w, _key(path, k), depth + 1))
    return obj


class _Checker:
    """Type and range checks without coercion (a bool is not a number, ``"12"`` is not 12),
    each refusal one line ``FILE:KEY.PATH: what; what to do``."""

    def __init__(self, where: str) -> None:
        self.where = where

    def bad(self, path: str, what: str, fix: str = _FIX) -> None:
        raise InputError(located(self.where, None, path, what, fix))

    @staticmethod
    def _show(v: Any) -> str:
        if isinstance(v, (dict, list)):
            return "an object" if isinstance(v, dict) else "a list"
        return json.dumps(v)[:40]

    def obj(self, d: Any, key: str, path: str, *, null: bool = True) -> dict | None:
        v = d.get(key) if isinstance(d, dict) else None
        if v is None and null:
            return None
        if not isinstance(v, dict):
            self.bad(_key(path, key), f"{self._show(v)} is not an object {{...}}")
        return v

    def lst(self, d: Any, key: str, path: str, *, null: bool = True) -> list | None:
        v = d.get(key)
        if v is None and null:
            return None
        if not isinstance(v, list):
            self.bad(_key(path, key), f"{self._show(v)} is not a list [...]")
        return v

    def num(self, v: Any, path: str, *, null: bool = True, lo: float | None = None,
            hi: float | None = None, above: float | None = None) -> float | None:  # fmt: skip
        if v is None and null:
            return None
        if type(v) not in (int, float):
            self.bad(path, f"{self._show(v)} is not a number")
        if (lo is not None and v < lo) or (above is not None and not v > above):
            self.bad(path, f"{v!r} is not {'>=' if lo is not None else '>'} "
                     f"{lo if lo is not None else above:g}")  # fmt: skip
        if hi is not None and abs(v) > hi:
            self.bad(path, f"{v:g} is beyond +-{hi:g}")
        return float(v)

    def whole(self, v: Any, path: str, *, null: bool = True, lo: int = 0) -> int | None:
        if v is None and null:
            return None
        if type(v) is not int:
            self.bad(path, f"{self._show(v)} is not a whole number")
        if v < lo:
            self.bad(path, f"{v} is not >= {lo}")
        return v

    def text(self, v: Any, path: str, *, null: bool = True,
             choices: tuple[str, ...] | None = None) -> str | None:  # fmt: skip
        if v is None and null:
            return None
        if not isinstance(v, str):
            self.bad(path, f"{self._show(v)} is not a text")
        if choices is not None and v not in choices:
            self.bad(path, f"{v!r} is not one of {', '.join(choices)}")
        return v

    def flag(self, v: Any, path: str, *, null: bool = True) -> bool | None:
        if v is None and null:
            return None
        if type(v) is not bool:
            self.bad(path, f"{self._show(v)} is not true or false")
        return v

    def texts(self, v: Any, path: str, *, null: bool = True) -> list[str] | None:
        if v is None and null:
            return None
        if not isinstance(v, list):
            self.bad(path, f"{self._show(v)} is not a list of texts")
        for i, s in enumerate(v):
            self.text(s, _key(path, i), null=False)
        return v

    def time(self, v: Any, path: str) -> None:
        """Null or an ISO 8601 UTC string (``history`` orders and labels calibrations by it)."""
        if v is None:
            return
        ok = isinstance(v, str)
        if ok:
            try:
                np.datetime64(v[:-1] if v.endswith("Z") else v)
            except ValueError:
                ok = False
        if not ok:
            self.bad(path, f"{self._show(v)} is not a UTC time (ISO 8601, e.g. "
                     "2026-03-20T19:30:00Z)")  # fmt: skip

    def array(self, v: Any, path: str, shape: tuple[int, ...], *, nulls: bool = False,
              bound: float | None = None, unit: str = "") -> np.ndarray:  # fmt: skip
        """A nested list of that shape of numbers (null where ``nulls``: NaN in the array),
        each within +-``bound``."""

        def walk(a: Any, p: str, dims: tuple[int, ...]) -> None:
            if not isinstance(a, list):
                self.bad(p, f"{self._show(a)} is not a list (a malformed matrix)")
            if len(a) != dims[0]:
                self.bad(p, f"a malformed matrix: {len(a)} entries, expected {dims[0]}")
            if len(dims) > 1:
                for i, r in enumerate(a):
                    walk(r, _key(p, i), dims[1:])
                return
            if all(type(x) is float or type(x) is int for x in a):
                return
            for i, x in enumerate(a):
                if not (x is None and nulls):
                    self.num(x, _key(p, i), null=False)

        walk(v, path, shape)
        m = np.array(v, dtype=float) if not nulls else np.array(
            [math.nan if x is None else x for x in np.ravel(np.array(v, dtype=object))],
            dtype=float,
        ).reshape(shape)  # fmt: skip
        if bound is not None and m.size and np.nanmax(np.abs(m)) > bound:
            idx = np.unravel_index(int(np.nanargmax(np.abs(m))), shape)
            p = path + "".join(f"[{i}]" for i in idx)
            self.bad(p, f"{m[idx]:g}{unit} is beyond +-{bound:g}{unit}")
        return m


def load(path: str | os.PathLike) -> dict[str, Any]:
    """Read a calibration file (single-session or joint, schema 1 or 2) strictly: the one
    reader of every command that reads a calibration (``apply``, ``compare --previous`` and
    ``--prior-from``, ``history``, ``python -m inscal_fg.calibration``). The JSON with finite
    numbers only, short integers, no key twice, bounded nesting; every key of the schema of
    its type (no coercion), range and known names (:func:`check`). One-line InputError
    ``FILE:KEY.PATH: what; what to do`` otherwise."""
    where = str(path)
    check_input_file(where, "calibration")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as err:
        raise InputError(
            located(where, None, None, f"cannot read ({err.strerror})", "check the path")
        ) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        what = "not UTF-8 text (not valid JSON)"
        raise InputError(located(where, line, None, what, _FIX)) from None
    cal = _clean_json(where, text)
    check(cal, where)
    return cal


def check(cal: Any, where: str) -> None:
    """The schema of a calibration object (docs/calibrations.md): every key of its type,
    range and known names; one-line InputError naming the file and key otherwise."""
    c = _Checker(where)
    if not isinstance(cal, dict) or cal.get("format") != CALIBRATION_FORMAT:
        c.bad("format", "not an inscal_fg calibration file",
              "give a file written by compare --save-calibration")  # fmt: skip
    v = cal.get("version")
    if type(v) is not int:
        c.bad("version", f"{c._show(v)} is not a schema version (a whole number: "
              f"{', '.join(map(str, READABLE_VERSIONS))})")  # fmt: skip
    if v not in READABLE_VERSIONS:
        c.bad("version", f"calibration schema version {v!r}; inscal_fg {__version__} reads "
              f"versions {', '.join(map(str, READABLE_VERSIONS))}", "use the inscal_fg "
              "version that wrote it, or re-run compare --save-calibration")  # fmt: skip
    for key in ("created_utc",):
        c.time(cal.get(key), key)
    for key in ("inscal_fg_version", "method"):
        c.text(cal.get(key), key)
    ins_model = c.text(cal.get("ins_model"), "ins_model", null=False)
    if ins_model not in INS_PARAMS:
        c.bad("ins_model", f"model {ins_model!r} is not one this version knows (euler, level)",
              "use the inscal_fg version that wrote it")  # fmt: skip
    order = c.texts(cal.get("params_order"), "params_order", null=False)
    if not order:
        c.bad("params_order", "no parameter")
    if len(set(order)) != len(order):
        twice = next(n for i, n in enumerate(order) if n in order[:i])
        c.bad("params_order", f"{twice} is listed twice")
    joint = isinstance(cal.get("joint"), dict)
    if not joint:
        try:
            Model(ins_model, tuple(order))
        except ValueError as err:
            c.bad("params_order", f"model {ins_model!r} with parameters {order} is not one this "
                  f"version knows ({err})", "use the inscal_fg version that wrote it")  # fmt: skip
    declared = c.obj(cal, "model", "")
    if declared is not None and (
        declared.get("ins_model") != ins_model or declared.get("params") != order
    ):
        c.bad("model", f"the model block {json.dumps(declared)[:80]} disagrees with "
              f"ins_model/params_order ({ins_model!r}, {order})",
              "the file was edited by hand: re-run compare --save-calibration")  # fmt: skip
    # the terms
    params = c.obj(cal, "params", "", null=False)
    for n in params:
        if n not in order:
            c.bad(f"params.{n}", "not in params_order")
    for n in order:
        p = f"params.{n}"
        e = c.obj(params, n, "params", null=False)
        c.num(e.get("value"), f"{p}.value", null=False)
        if abs(e["value"]) > PARAM_ARCSEC:
            c.bad(f"{p}.value", f"{e['value']:g} arcsec is beyond +-{PARAM_ARCSEC:g}")
        det = c.flag(e.get("determined"), f"{p}.determined")
        sig = c.num(e.get("sigma"), f"{p}.sigma", lo=0.0, hi=MAX_SIGMA_ARCSEC)
        if sig is not None and sig < MIN_SIGMA_ARCSEC and det is not False:
            what = "0" if sig == 0 else f"{sig:g} arcsec, below {MIN_SIGMA_ARCSEC:g},"
            c.bad(f"{p}.sigma", f"{what} for a determined term (no fit determines a term "
                  "exactly)", "give its sigma, or move the term to fixed if it was "
                  "held")  # fmt: skip
        c.text(e.get("status"), f"{p}.status", choices=_STATUSES)
        for key in ("name", "instrument", "random_walk"):
            c.text(e.get(key), f"{p}.{key}")
        c.whole(e.get("session"), f"{p}.session", lo=1)
    k = len(order)
    cov = cal.get("covariance_arcsec2")
    if cov is not None:
        C = c.array(cov, "covariance_arcsec2", (k, k), nulls=True, bound=MAX_VARIANCE_ARCSEC2,
                    unit=" arcsec^2")  # fmt: skip
        _symmetric(c, C, "covariance_arcsec2")
        d = np.diag(C)
        if np.any(d < 0):
            j = int(np.flatnonzero(d < 0)[0])
            c.bad(f"covariance_arcsec2[{j}][{j}]", f"variance of {order[j]} < 0")
    info = cal.get("information_per_arcsec2")
    if info is not None:
        W = c.array(info, "information_per_arcsec2", (k, k), nulls=True,
                    bound=MAX_INFORMATION_PER_ARCSEC2, unit=" arcsec^-2")  # fmt: skip
        _symmetric(c, W, "information_per_arcsec2")
    fixed = cal.get("fixed")
    if fixed is not None:
        if not isinstance(fixed, dict):
            c.bad("fixed", f"{c._show(fixed)} is not an object {{NAME: arcsec}}")
        ins_names = INS_PARAMS["euler"] + INS_PARAMS["level"]
        for n, val in fixed.items():
            if n not in ins_names and n != LATENCY and not is_term(n):
                try:
                    lookup(n)
                    why = f"unknown term {n!r}"
                except ValueError as err:
                    why = str(err)
                c.bad(f"fixed.{n}", why, "name a term of docs/terms.md or an INS parameter")
            if n in order:
                c.bad(f"fixed.{n}", "both fixed and estimated (in params_order)")
            c.num(val, f"fixed.{n}", null=False, hi=PARAM_ARCSEC)
    c.num(cal.get("rms_arcsec"), "rms_arcsec", lo=0.0)
    c.num(cal.get("s0"), "s0", above=0.0)
    c.texts(cal.get("notes"), "notes")
    c.obj(cal, "extra", "")
    units = c.obj(cal, "units", "")
    if units is not None:
        for key, want in (("params", "arcsec"), ("covariance", "arcsec^2")):
            c.text(units.get(key), f"units.{key}", choices=(want,))
    c.text(cal.get("azimuth_zero"), "azimuth_zero", choices=("north", "south"))
    src = c.obj(cal, "source", "")
    if src is not None:
        _file_entry(c, src, "source")
    span = c.obj(cal, "span", "")
    if span is not None:
        for key in ("t_start_s", "t_end_s"):
            c.num(span.get(key), f"span.{key}")
        for key in ("utc_start", "utc_end"):
            c.time(span.get(key), f"span.{key}")
    for i, e in enumerate(c.lst(cal, "sessions", "") or []):
        p = f"sessions[{i}]"
        if not isinstance(e, dict):
            c.bad(p, f"{c._show(e)} is not an object {{...}}")
        _file_entry(c, e, p)
        c.whole(e.get("session"), f"{p}.session", lo=1)
        for key in ("t_start_s", "t_end_s"):
            c.num(e.get(key), f"{p}.{key}")
        for key in ("utc_start", "utc_end", "time_origin_utc"):
            c.time(e.get(key), f"{p}.{key}")
        c.text(e.get("format"), f"{p}.format", choices=("csv", "tpoint"))
        c.text(e.get("azimuth_zero"), f"{p}.azimuth_zero", choices=("north", "south"))
        c.text(e.get("ins_model"), f"{p}.ins_model", choices=tuple(INS_PARAMS))
        c.texts(e.get("instruments"), f"{p}.instruments")
        c.texts(e.get("labels"), f"{p}.labels")
        c.whole(e.get("n_used"), f"{p}.n_used")
        c.num(e.get("sky_rms_arcsec"), f"{p}.sky_rms_arcsec", lo=0.0)
        for inst, st in (c.obj(e, "by_instrument", p) or {}).items():
            q = f"{p}.by_instrument.{inst}"
            if not isinstance(st, dict):
                c.bad(q, f"{c._show(st)} is not an object {{...}}")
            c.whole(st.get("n_used"), f"{q}.n_used")
            c.num(st.get("sky_rms_arcsec"), f"{q}.sky_rms_arcsec", lo=0.0)
    tpm = c.obj(cal, "tpoint_model", "")
    if tpm is not None:
        _tpoint_block(c, tpm)
    tracks = c.obj(cal, "tracks", "")
    if tracks is not None:
        _tracks(c, tracks, "tracks", order, plain=True)
    if joint:
        jb = cal["joint"]
        c.text(jb.get("naming"), "joint.naming")
        c.whole(jb.get("n_sessions"), "joint.n_sessions", lo=1)
        for key in ("instruments", "base_params", "per_session", "shared_labels"):
            c.texts(jb.get(key), f"joint.{key}")
        for lab, rec in (c.obj(jb, "labels", "joint", null=False)).items():
            q = f"joint.labels.{lab}"
            if not isinstance(rec, dict):
                c.bad(q, f"{c._show(rec)} is not an object {{...}}")
            c.text(rec.get("name"), f"{q}.name")
            c.text(rec.get("instrument"), f"{q}.instrument")
            c.whole(rec.get("session"), f"{q}.session", lo=1)
        for i, tr in enumerate(c.lst(cal, "session_tracks", "") or []):
            p = f"session_tracks[{i}]"
            if not isinstance(tr, dict):
                c.bad(p, f"{c._show(tr)} is not an object {{...}}")
            c.whole(tr.get("session"), f"{p}.session", null=False, lo=1)
            _tracks(c, tr, p, order, plain=False)

        validate(where, cal)
    azimuth_origin(cal, where)  # north, south, or one line naming the key


def _symmetric(c: _Checker, M: np.ndarray, path: str) -> None:
    A = np.where(np.isfinite(M), M, 0.0)
    scale = float(np.max(np.abs(np.diag(A)))) if A.size else 0.0
    if not np.allclose(A, A.T, rtol=1e-6, atol=1e-9 * scale):
        i, j = np.unravel_index(int(np.argmax(np.abs(A - A.T))), A.shape)
        c.bad(f"{path}[{i}][{j}]", f"not symmetric ({A[i, j]:g} against {A[j, i]:g} at [{j}][{i}])")


def _file_entry(c: _Checker, e: dict, p: str) -> None:
    c.text(e.get("file"), f"{p}.file")
    sha = c.text(e.get("sha256"), f"{p}.sha256")
    if sha is not None and not (len(sha) == 64 and all(ch in "0123456789abcdef" for ch in sha)):
        c.bad(f"{p}.sha256", f"{sha[:70]!r} is not a SHA-256 (64 hex digits)")
    c.whole(e.get("rows"), f"{p}.rows")


def _tpoint_block(c: _Checker, b: dict) -> None:
    c.whole(b.get("n_used"), "tpoint_model.n_used", null=False)
    c.num(b.get("sky_rms_arcsec"), "tpoint_model.sky_rms_arcsec", null=False, lo=0.0)
    c.flag(b.get("noise_estimated"), "tpoint_model.noise_estimated", null=False)
    c.text(b.get("caption"), "tpoint_model.caption")
    t = c.obj(b, "template", "tpoint_model")
    if t is None:
        return
    p = "tpoint_model.template"
    c.text(t.get("caption"), f"{p}.caption")
    c.text(t.get("method"), f"{p}.method")
    c.whole(t.get("n_obs"), f"{p}.n_obs")
    c.num(t.get("sky_rms_arcsec"), f"{p}.sky_rms_arcsec", lo=0.0)
    if t.get("refraction") is not None:
        c.array(t["refraction"], f"{p}.refraction", (2,), bound=MAX_SIGMA_ARCSEC)
    for i, term in enumerate(c.lst(t, "terms", p, null=False)):
        q = f"{p}.terms[{i}]"
        if not isinstance(term, dict):
            c.bad(q, f"{c._show(term)} is not an object {{...}}")
        name = c.text(term.get("tpoint"), f"{q}.tpoint", null=False)
        try:
            from_tpoint(name)
        except (ValueError, InputError) as err:
            c.bad(f"{q}.tpoint", str(err), "name a TPOINT term of docs/terms.md")
        c.num(term.get("value_arcsec"), f"{q}.value_arcsec", null=False, hi=PARAM_ARCSEC)
        c.num(term.get("sigma_arcsec"), f"{q}.sigma_arcsec", lo=0.0, hi=MAX_SIGMA_ARCSEC)
        c.flag(term.get("fixed"), f"{q}.fixed")
        c.flag(term.get("parallel"), f"{q}.parallel")


def _tracks(c: _Checker, tr: dict, p: str, order: list[str], *, plain: bool) -> None:
    """A random-walk ``tracks`` block (or a joint file's ``session_tracks`` entry): the knot
    grid, the walks of terms the file estimates, each state and covariance of its shape."""
    c.num(tr.get("knot_t0_s"), f"{p}.knot_t0_s", null=False)
    c.num(tr.get("knot_s"), f"{p}.knot_s", null=False, above=0.0)
    n_knots = c.whole(tr.get("n_knots"), f"{p}.n_knots", null=False, lo=2)
    labels = c.texts(tr.get("block_labels"), f"{p}.block_labels", null=False)
    q = c.obj(tr, "random_walk_arcsec_per_sqrt_s", p, null=False)
    for n, val in q.items():
        c.num(val, f"{p}.random_walk_arcsec_per_sqrt_s.{n}", null=False, lo=0.0,
              hi=MAX_SIGMA_ARCSEC)  # fmt: skip
        if n not in order or f"{n}[j]" not in labels or f"{n}[j+1]" not in labels:
            c.bad(f"{p}.random_walk_arcsec_per_sqrt_s.{n}", f"{n} has no knots in block_labels")
    sch = c.texts(tr.get("schuler"), f"{p}.schuler") or []
    for n in sch:
        if f"{n}.sin" not in labels or f"{n}.cos" not in labels:
            c.bad(f"{p}.schuler", f"{n} has no .sin/.cos in block_labels")
    if plain:  # apply evaluates every parameter from the block
        for n in order:
            if n not in q and n not in labels:
                c.bad(f"{p}.block_labels", f"{n} is not among them")
    c.num(tr.get("schuler_period_s"), f"{p}.schuler_period_s", above=0.0)
    m = len(labels)
    c.array(tr.get("interval_state_arcsec"), f"{p}.interval_state_arcsec", (n_knots - 1, m),
            bound=PARAM_ARCSEC)  # fmt: skip
    if tr.get("interval_covariance_arcsec2") is not None:
        c.array(tr["interval_covariance_arcsec2"], f"{p}.interval_covariance_arcsec2",
                (n_knots - 1, m, m), bound=MAX_VARIANCE_ARCSEC2, unit=" arcsec^2")  # fmt: skip
    t0 = c.num(tr.get("t_start_s"), f"{p}.t_start_s", null=plain is False)
    t1 = c.num(tr.get("t_end_s"), f"{p}.t_end_s", null=plain is False)
    if t0 is not None and t1 is not None and t1 < t0:
        c.bad(f"{p}.t_end_s", f"{t1:g} is before t_start_s {t0:g}")
    c.time(tr.get("time_origin_utc"), f"{p}.time_origin_utc")


# --------------------------------------------------------------------------------------------
# A previous calibration as the prior
# --------------------------------------------------------------------------------------------
def check_previous_options(args: Any) -> None:
    """The checks every run with ``--prior-from`` / ``--previous`` options makes first (the
    single-session and the joint run): ``--prior-inflate`` needs ``--prior-from``,
    ``--change-threshold`` needs ``--previous`` and must be a finite number > 0."""
    if args.prior_inflate is not None and not args.prior_from:
        raise InputError(
            located(None, None, "--prior-inflate", "given without --prior-from", "add it")
        )
    if args.change_threshold is not None and not args.previous:
        raise InputError(
            located(None, None, "--change-threshold", "given without --previous", "add it")
        )
    if args.change_threshold is not None and not (
        math.isfinite(args.change_threshold) and args.change_threshold > 0
    ):
        raise InputError(located(None, None, "--change-threshold", "must be > 0", "e.g. 3"))


def prior_information(cal: dict[str, Any], inflate: float, where: str) -> tuple[np.ndarray, str]:
    """The information matrix (1/arcsec^2, over ``cal["params_order"]``) of a previous
    calibration used as a prior, after the checks both prior builders make: ``inflate`` a
    finite number > 0, the file carrying a covariance (:func:`information`); one-line
    InputError otherwise. Returns ``(W, how)``, ``how`` saying what W was made of."""
    if not (math.isfinite(inflate) and inflate > 0):
        raise InputError(located(None, None, "--prior-inflate", f"{inflate} is not > 0", "e.g. 2"))
    W, how = information(cal)
    if W is None:
        raise InputError(
            located(where, None, "covariance_arcsec2", how, "give a calibration with covariance")
        )
    return W, how


def prior_block(path: Any, cal: dict[str, Any], inflate: float, prior: Any, notes: list[str]):
    """The JSON's ``prior_block`` of a run with ``--prior-from`` (docs/calibrations.md): the
    file, its source's sha256, the inflation, the prior's labels and mean (arcsec), ``notes``."""
    return {
        "file": str(path),
        "sha256": (cal.get("source") or {}).get("sha256"),
        "inflate": inflate,
        "params": list(prior.names),
        "mean_arcsec": [float(v) for v in prior.mean_arcsec],
        "notes": list(notes),
    }


def walks_out_of_prior(
    prior: GaussianPrior | None, walks: Any, where: Any
) -> tuple[GaussianPrior | None, str | None]:
    """A previous calibration beside this run's random walks: a label that walks here takes
    no prior (the previous value is a constant, over another session; the walk's key here is
    its first knot, tonight's start), the previous information on it marginalized out
    (:meth:`GaussianPrior.without`), the other labels keep theirs. The prior left (None when
    nothing is) and the note saying which labels took none (None when no walk had one). The
    rule of single and joint runs alike."""
    if prior is None:
        return None, None
    both = [n for n in prior.names if n in set(walks)]
    if not both:
        return prior, None
    note = (
        f"prior from {where}: no prior carried to {' '.join(both)}, a random walk in this run "
        "(the previous value is a constant over another session, the walk starts anew); its "
        "information marginalized out of the others'"
    )
    return prior.without(both), note


def prior_from(
    cal: dict[str, Any], model: Model, inflate: float = 1.0, where: str = "--prior-from"
) -> tuple[GaussianPrior, list[str]]:
    """The joint prior a previous calibration gives on ``model``'s parameters and notes saying
    what was used. Terms of the INS model only carry over within the same INS model; terms the
    previous calibration did not estimate get no prior (the information is marginalized onto
    the shared terms: ``W_ss - W_so W_oo^+ W_os``)."""
    W, how = prior_information(cal, inflate, where)
    order = list(cal["params_order"])
    same_ins = cal["ins_model"] == model.ins_model
    shared = [
        n
        for n in order
        if n in model.params and (same_ins or n not in INS_PARAMS[cal["ins_model"]])
    ]
    if not shared:
        raise InputError(
            located(
                where,
                None,
                "params_order",
                f"no parameter in common with this solve ({' '.join(model.params)})",
                "calibrate the same terms or drop --prior-from",
            )
        )
    s = [order.index(n) for n in shared]
    o = [i for i in range(len(order)) if i not in s]
    Wm = W[np.ix_(s, s)]
    if o:  # marginalize the terms this solve does not estimate
        Wm = Wm - W[np.ix_(s, o)] @ np.linalg.pinv(W[np.ix_(o, o)]) @ W[np.ix_(o, s)]
    mean = np.array([float(cal["params"][n]["value"]) for n in shared])
    notes = [
        f"prior from {where}: {' '.join(shared)} (values and {how}"
        + (f", sigmas times {inflate:g}" if inflate != 1 else "")
        + ")"
    ]
    dropped = [n for n in order if n not in shared]
    if dropped:
        notes.append(f"prior from {where}: no prior carried to {' '.join(dropped)}")
    return GaussianPrior(tuple(shared), mean, 0.5 * (Wm + Wm.T) / inflate**2), notes


# --------------------------------------------------------------------------------------------
# New against previous
# --------------------------------------------------------------------------------------------
def compare_terms(
    new: dict[str, dict[str, Any]],
    new_ins_model: str,
    previous: dict[str, Any],
    *,
    threshold: float = CHANGE_THRESHOLD,
    prior_inflate: float | None = None,
    file: str | None = None,
) -> dict[str, Any]:
    """The ``previous`` JSON block: per term ``{"new", "previous", "difference",
    "sigma_difference", "z", "verdict"}`` (arcsec; verdict ``unchanged``, ``changed``, or
    ``not compared`` with a ``reason``). ``new`` is ``{NAME: {"value", "sigma", "determined"}}``
    (the factor graph's JSON params); ``prior_inflate`` is K when ``previous`` was also the
    prior of the new solve (None otherwise)."""
    prev = terms(previous)
    same_ins = previous["ins_model"] == new_ins_model
    out: dict[str, Any] = {}
    for name in list(new) + [n for n in prev if n not in new]:
        a, b = new.get(name), prev.get(name)
        row: dict[str, Any] = {
            "new": None if a is None else a["value"],
            "previous": None if b is None else b["value"],
            "difference": None,
            "sigma_difference": None,
            "z": None,
            "verdict": "not compared",
            "reason": None,
        }
        ins_term = base_name(name) in INS_PARAMS["euler"] + INS_PARAMS["level"]
        if a is None or b is None:
            row["reason"] = "not in the new calibration" if a is None else "not in the previous"
        elif ins_term and not same_ins:
            row["reason"] = f"INS model {new_ins_model} now, {previous['ins_model']} before"
        elif not (a["determined"] and b["determined"]) or a["sigma"] is None or b["sigma"] is None:
            row["reason"] = "undetermined " + ("now" if not a["determined"] else "before")
        else:
            d = a["value"] - b["value"]
            if prior_inflate is None:
                var = a["sigma"] ** 2 + b["sigma"] ** 2
            else:
                var = (prior_inflate * b["sigma"]) ** 2 - a["sigma"] ** 2
            if not var > 0:
                row["reason"] = "no variance left for the difference (the prior dominates)"
            else:
                sd = math.sqrt(var)
                row.update(difference=d, sigma_difference=sd, z=d / sd)
                row["verdict"] = "changed" if abs(d / sd) > threshold else "unchanged"
        out[name] = row
    changed = [n for n, r in out.items() if r["verdict"] == "changed"]
    return {
        "file": file,
        "created_utc": previous.get("created_utc"),
        "span": previous.get("span"),
        "threshold_sigma": threshold,
        "difference_sigma": "independent" if prior_inflate is None else "prior_update",
        "terms": out,
        "changed": changed,
    }


def format_previous(block: dict[str, Any]) -> str:
    """The ``--previous`` table as text (appended to the compare table). Each column is as
    wide as its widest cell, and columns are always separated by at least one space (a z of
    1e6 or a difference of 1e5 arcsec no longer runs into the next column)."""

    def f(v: Any, p: int = 2) -> str:
        return "-" if v is None else f"{v:.{p}f}"

    heads = ("new", "previous", "new-prev", "sigma", "z")
    mins = (10, 10, 10, 8, 7)  # the widths the table always had
    rows = []
    for name, r in block["terms"].items():
        verdict = r["verdict"] + (f" ({r['reason']})" if r.get("reason") else "")
        cells = (f(r["new"]), f(r["previous"]), f(r["difference"]),
                 f(r["sigma_difference"]), f(r["z"], 1))  # fmt: skip
        rows.append((name, cells, verdict))
    w = max([10] + [len(n) + 1 for n, _, _ in rows])  # labels such as tilt_stbd@T1
    widths = [
        max(m, len(h) + 1, *(len(c[i]) + 1 for _, c, _ in rows))
        for i, (h, m) in enumerate(zip(heads, mins, strict=True))
    ]
    lines = [
        f"against the previous calibration {block['file'] or ''} "
        f"(changed: |difference| > {block['threshold_sigma']:g} sigma):",
        f"  {'parameter':<{w}}"
        + "".join(h.rjust(k) for h, k in zip(heads, widths, strict=True))
        + "  verdict",
    ]
    for name, cells, verdict in rows:
        lines.append(
            f"  {name:<{w}}"
            + "".join(c.rjust(k) for c, k in zip(cells, widths, strict=True))
            + f"  {verdict}"
        )
    lines.append(
        "  changed: " + (", ".join(block["changed"]) if block["changed"] else "none") + "\n"
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# TPOINT model file
# --------------------------------------------------------------------------------------------
AZIMUTH_ZEROS = ("north", "south")


def azimuth_origin(cal: dict[str, Any], where: str = "calibration") -> str:
    """The azimuth origin of the TPOINT files a calibration was fitted on: its
    ``azimuth_zero`` key; a file without it (written before the key was added), the origin its
    ``sessions`` entries record (joint files have it per session), else ``north`` (CSV sessions
    and TPOINT files read north-based, TPOINT's own convention). One-line InputError for a
    value that is neither, or sessions of different origins (one TPOINT model cannot hold
    both)."""

    def text(v: Any) -> str:
        return v if isinstance(v, str) else repr(v)  # a hand-edited list stays hashable

    if cal.get("azimuth_zero") is not None:
        zeros = {text(cal["azimuth_zero"])}
        key = "azimuth_zero"
    else:
        sessions = cal.get("sessions") if isinstance(cal.get("sessions"), list) else []
        zeros = {text(e["azimuth_zero"]) for e in sessions
                 if isinstance(e, dict) and e.get("azimuth_zero") is not None}  # fmt: skip
        key = "sessions"
    bad = [z for z in zeros if z not in AZIMUTH_ZEROS]
    if bad:
        raise InputError(
            located(where, None, key, f"azimuth origin {bad[0]!r} is not north or south",
                    "give a file written by compare --save-calibration")
        )  # fmt: skip
    if len(zeros) > 1:
        raise InputError(
            located(where, None, key, "sessions of both azimuth origins (north and south)",
                    "one TPOINT model holds one origin: calibrate them separately")
        )  # fmt: skip
    return zeros.pop() if zeros else "north"


def tpoint_model_text(
    cal: dict[str, Any],
    caption: str | None = None,
    azimuth_zero: str | None = None,
    where: str = "calibration",
) -> tuple[str, list[str]]:
    """A saved calibration's theodolite terms as a TPOINT model file (one writer for every
    model file: :func:`inscal_fg.tpoint.model_text`; TPOINT's names and signs from the term
    table, :func:`inscal_fg.terms.tpoint_sign`), and the names of the terms left out
    (undetermined, or with no TPOINT equivalent: the INS terms).

    Signs: for the azimuth origin of the TPOINT files the calibration was fitted on
    (``azimuth_zero``; None: the file's own, :func:`azimuth_origin`, ``north`` when it records
    none; ``south``: TPOINT's coefficients of a south-based file, a term with no such multiple
    left out).

    A single-session file that has the ``tpoint_model`` block (what the fit's own writer
    needs: ``n_used``, ``sky_rms_arcsec``, ``noise_estimated``, ``caption``, ``template``)
    goes through the same function as ``compare --save-tpoint-model``
    (:func:`inscal_fg.tpoint.model_from_terms`): the same file, TPOINT's sigma convention, a
    ``--model`` file's order, spelling, fixed and ``&`` terms. Without it (a joint view, an
    older file) the sigmas are the calibration's own (s0-scaled; how the noise was obtained is
    not recorded), the ``T`` line counts ``source.rows`` with the sky RMS
    ``sqrt(2) rms_arcsec``, the refraction fields are 0 (not estimated) and fixed values are
    written as ``=`` terms."""
    az0 = azimuth_zero if azimuth_zero is not None else azimuth_origin(cal, where)
    t = terms(cal)
    block = cal.get("tpoint_model")
    if block is not None:
        try:
            template = block.get("template")
            mod, left_out = model_from_terms(
                {n: (v["value"], v["sigma"], v["determined"]) for n, v in t.items()},
                int(block["n_used"]),
                noise_estimated=bool(block["noise_estimated"]),
                sky_rms_arcsec=float(block["sky_rms_arcsec"]),
                azimuth_zero=az0,
                caption=caption or str(block.get("caption") or ""),
                template=None if template is None else model_from_record(template),
                fixed_arcsec={str(n): float(v) for n, v in (cal.get("fixed") or {}).items()},
            )
        except (AttributeError, KeyError, TypeError, ValueError) as err:
            raise InputError(
                located(where, None, "tpoint_model", f"malformed ({plain(err)})",
                        "give a file written by compare --save-calibration")
            ) from None  # fmt: skip
        if not mod.fitted():
            raise InputError("no determined theodolite term maps to TPOINT's; nothing to write")
        return model_text(mod), left_out
    left_out: list[str] = []
    rows: list[ModTerm] = []
    for name in t:
        if not is_term(name) or lookup(name).tpoint is None:
            left_out.append(name)
            continue
        if not t[name]["determined"] or t[name]["sigma"] is None:
            left_out.append(name)
            continue
        sign = tpoint_sign(name, az0)
        if sign is None:
            left_out.append(name)
            continue
        rows.append(ModTerm(lookup(name).tpoint, sign * t[name]["value"], t[name]["sigma"]))
    if not rows:
        raise InputError("no determined theodolite term maps to TPOINT's; nothing to write")
    for name, value in (cal.get("fixed") or {}).items():
        sign = tpoint_sign(name, az0) if is_term(name) else None
        if sign is not None and lookup(name).tpoint is not None:
            rows.append(ModTerm(lookup(name).tpoint, sign * float(value), fixed=True))
    rows_n = int((cal.get("source") or {}).get("rows") or 0)
    sky = cal.get("rms_arcsec")
    sky_rms = 0.0 if sky is None else float(sky) * math.sqrt(2.0)  # per sighting, TPOINT style
    cap = caption or f"inscal_fg {cal.get('inscal_fg_version', '')} {cal.get('created_utc', '')}"
    mod = TpointModelFile(caption=cap, terms=rows, n_obs=rows_n, sky_rms_arcsec=sky_rms)
    return model_text(mod), left_out


def tpoint_model_block(
    estimate: Any, n_used: int, caption: str, template: Any = None
) -> dict[str, Any]:
    """A single-session calibration's ``tpoint_model`` block: what ``compare
    --save-tpoint-model`` writes the fit's TPOINT model file from, besides the terms
    (docs/calibrations.md): ``n_used`` (sightings the fit kept), ``sky_rms_arcsec``
    (TPOINT's per-sighting RMS), ``noise_estimated`` (the noise from the residuals, not the
    session's sigmas: TPOINT's sigma convention then rescales), ``caption`` and ``template``
    (the ``--model`` file, :func:`inscal_fg.tpoint.model_record`, or null)."""
    sky = estimate.sky_rms_arcsec
    return {
        "n_used": int(n_used),
        "sky_rms_arcsec": float(sky) if sky is not None else 0.0,
        "noise_estimated": noise_estimated(estimate),
        "caption": caption[:80],
        "template": None if template is None else model_record(template),
    }


def write_tpoint_model(
    path: str | os.PathLike, cal: dict[str, Any], where: str = "calibration"
) -> list[str]:
    """Write :func:`tpoint_model_text` atomically; returns the terms left out."""
    text, left_out = tpoint_model_text(cal, where=where)
    atomic_write_text(path, text)
    return left_out


def _main(args: argparse.Namespace) -> int:
    outs = {"--tpoint-model": args.tpoint_model}
    check_paths(outs)
    with human_text_off(stdout_taken(outs)):  # '-': the model file alone on stdout
        return _show(args)


def _show(args: argparse.Namespace) -> int:
    cal = read(args.calibration)
    span = cal.get("span") or {}
    print(
        f"{args.calibration}: schema {cal['version']}, inscal_fg "
        f"{cal.get('inscal_fg_version')}, INS model {cal['ins_model']}, created "
        f"{cal.get('created_utc')}, span {span.get('utc_start')} .. {span.get('utc_end')}, "
        f"azimuth zero {azimuth_origin(cal, args.calibration)}"
    )
    for name, t in terms(cal).items():
        sig = (
            "undetermined"
            if not t["determined"]
            else ("sigma unknown" if t["sigma"] is None else f"+- {t['sigma']:.2f}")
        )
        print(f"  {name:<10}{t['value']:10.2f} {sig}")
    if args.tpoint_model:
        protect(args.calibration)

        if is_joint(cal):  # one file per instrument (and session): docs/calibrations.md
            if to_stdout(args.tpoint_model):
                raise InputError(
                    f"--tpoint-model {args.tpoint_model}: a joint calibration writes one model "
                    "file per instrument (and session); give a file name"
                )
            for path, left_out in write_tpoint_models(args.tpoint_model, cal):
                print(f"wrote {path}; left out: {' '.join(left_out) or 'none'}")
            return 0
        left_out = write_tpoint_model(args.tpoint_model, cal, where=args.calibration)
        print(f"wrote {args.tpoint_model}; left out: {' '.join(left_out) or 'none'}")
    return 0


def main(argv: list[str] | None = None, prog: str = "python -m inscal_fg.calibration") -> int:
    """``python -m inscal_fg.calibration CAL.json [--tpoint-model OUT.mod]``: print a saved
    calibration's terms; optionally write its TPOINT model file."""
    p = argparse.ArgumentParser(
        prog=prog,
        description="Print a saved calibration's terms; optionally write its TPOINT model file.",
    )
    p.add_argument("calibration", metavar="CAL.json")
    p.add_argument(
        "--tpoint-model",
        metavar="OUT.mod",
        help="write TPOINT's model file ('-': standard output, without the listing)",
    )
    return run(p, _main, list(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    from ..plumbing.allocator import tune_for_command

    tune_for_command()  # the command line's allocator settings (docs/compare.md)
    sys.exit(main())


NAMING = "NAME@INSTRUMENT#SESSION"


NO_SESSION = 0
"""``--prior-session none``: the calibration's per-session terms carry no prior."""


def is_joint(cal: dict[str, Any]) -> bool:
    """True for a calibration written by a joint run (it has a ``joint`` block)."""
    return isinstance(cal.get("joint"), dict)


def split(label: str) -> tuple[str, str | None, int | None]:
    return split_label(label)


def base_name(label: str) -> str:
    """The term's name of a label (``c@T1#2`` -> ``c``); a plain name is its own."""
    try:
        return split(label)[0]
    except InputError:
        return label


def validate(where: str, cal: dict[str, Any]) -> None:
    """A joint file's own checks (beyond the schema's): the labels parse, the ``joint`` block
    names each of them, the ``model`` block and the matrices agree with ``params_order``.
    One-line InputError naming the file and key."""
    fix = "give a file written by compare --save-calibration"
    try:
        order = [str(n) for n in cal["params_order"]]
        jb = cal["joint"]
        labels = jb["labels"]
        insts = jb.get("instruments") or []
        if not (isinstance(insts, list) and all(isinstance(i, str) for i in insts)):
            raise ValueError("joint.instruments is not a list of names")
        if not isinstance(jb.get("n_sessions", 1), int) or int(jb.get("n_sessions", 1)) < 1:
            raise ValueError("joint.n_sessions is not a positive whole number")
        if not all(isinstance(cal["params"][n], dict) for n in order):
            raise ValueError("a params entry is not an object")
        if set(labels) != set(order) or len(set(order)) != len(order):
            raise ValueError("joint.labels and params_order name different labels")
        declared = cal.get("model") or {}
        if [str(n) for n in declared.get("params", [])] != order:
            raise ValueError("the model block disagrees with params_order")
        Model(str(cal["ins_model"]), tuple(jb["base_params"]))
        for lab in order:
            b, i, s = split(lab)
            rec = labels[lab]
            if (rec.get("name"), rec.get("instrument"), rec.get("session")) != (b, i, s):
                raise ValueError(f"joint.labels[{lab!r}] does not match the label")
            if b not in jb["base_params"]:
                raise ValueError(f"{lab}: {b} is not in joint.base_params")
            float(cal["params"][lab]["value"])
        k = len(order)
        for key in ("covariance_arcsec2", "information_per_arcsec2"):
            m = cal.get(key)
            if m is not None and np.array(
                [[math.nan if x is None else float(x) for x in r] for r in m]
            ).shape != (k, k):
                raise ValueError(f"{key} is not {k} x {k}")
        for e in cal.get("sessions") or []:
            int(e["session"])
            for key in ("n_used", "sky_rms_arcsec"):
                if e.get(key) is not None:
                    float(e[key])
            for st in (e.get("by_instrument") or {}).values():
                if st.get("n_used") is not None:
                    int(st["n_used"])
                if st.get("sky_rms_arcsec") is not None:
                    float(st["sky_rms_arcsec"])
        for tr in cal.get("session_tracks") or []:
            int(tr["session"])
            n_int = int(tr["n_knots"]) - 1
            n_lab = len(tr["block_labels"])
            if not (float(tr["knot_s"]) > 0 and n_int >= 1):
                raise ValueError("session_tracks: the knot grid is empty")
            if np.asarray(tr["interval_state_arcsec"], dtype=float).shape != (n_int, n_lab):
                raise ValueError(f"session_tracks: the states are not {n_int} x {n_lab}")
            cb = tr.get("interval_covariance_arcsec2")
            if cb is not None and np.asarray(cb, dtype=float).shape != (n_int, n_lab, n_lab):
                raise ValueError("session_tracks: the interval covariances do not match")
            for lab in tr["random_walk_arcsec_per_sqrt_s"]:
                if f"{lab}[j]" not in tr["block_labels"] or lab not in order:
                    raise ValueError(f"session_tracks: {lab} has no knots")
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, InputError) as err:
        raise InputError(
            located(where, None, "joint", f"malformed joint calibration ({plain(err)})", fix)
        ) from None


def _joint_matrix(cal: dict[str, Any], key: str) -> np.ndarray | None:
    """The matrix under ``key`` as floats (null entries NaN), or None when the file has none."""
    raw = cal.get(key)
    if raw is None:
        return None
    return np.array([[math.nan if v is None else float(v) for v in r] for r in raw], dtype=float)


def instruments(cal: dict[str, Any]) -> list[str]:
    return list(cal["joint"].get("instruments") or [])


def _parts(cal: dict[str, Any]) -> dict[str, tuple[str, str | None, int | None]]:
    return {lab: split(lab) for lab in cal["params_order"]}


def choose(
    cal: dict[str, Any],
    instrument: str | None,
    session: int | None,
    *,
    where: str,
    need: list[str] | None = None,
    inst_opt: str = "--prior-instrument",
    sess_opt: str = "--prior-session",
    allow_none: bool = True,
) -> tuple[str | None, int | None]:
    """The instrument and session a view takes: as given, or the only one the file has;
    InputError (one line naming the option) when the file leaves the choice open for a term
    in ``need`` (base names; None: every term) or names one it does not have."""
    parts = _parts(cal)
    insts = instruments(cal)
    want = set(need) if need is not None else None

    def needed(b: str) -> bool:
        return want is None or b in want

    if instrument is not None and instrument not in insts:
        raise InputError(
            located(where, None, "joint.instruments",
                    f"no instrument {instrument!r} in the calibration "
                    f"({' '.join(insts) or 'no instrument column'})",
                    f"give {inst_opt} one of them")
        )  # fmt: skip
    if instrument is None:
        qualified = [lab for lab, (b, i, _) in parts.items() if i is not None and needed(b)]
        if len(insts) == 1:
            instrument = insts[0]
        elif qualified:
            raise InputError(
                located(where, None, "joint.instruments",
                        f"the calibration has instruments {' '.join(insts)}: which one's terms "
                        "is ambiguous", f"give {inst_opt} NAME")
            )  # fmt: skip
    n_sessions = int(cal["joint"].get("n_sessions") or 1)
    if session == NO_SESSION and not allow_none:
        raise InputError(located(None, None, sess_opt, "0 is not a session number", "give N >= 1"))
    if session is not None and session != NO_SESSION and not 1 <= session <= n_sessions:
        raise InputError(
            located(where, None, "sessions",
                    f"no session {session} in the calibration (it has {n_sessions})",
                    f"give {sess_opt} 1..{n_sessions}")
        )  # fmt: skip
    if session is None:
        per = sorted(
            {
                s
                for b, i, s in parts.values()
                if s is not None and needed(b) and (i is None or i == instrument)
            }
        )
        if len(per) == 1:
            session = per[0]
        elif per:
            terms = sorted({b for b, i, s in parts.values() if s is not None and needed(b)})
            alt = f", or {sess_opt} none (they carry no prior)" if allow_none else ""
            raise InputError(
                located(where, None, "sessions",
                        f"the calibration's {' '.join(terms)} are per session "
                        f"({' '.join(map(str, per))}): which session's is ambiguous",
                        f"give {sess_opt} N{alt}")
            )  # fmt: skip
    return instrument, session


def view(
    cal: dict[str, Any],
    instrument: str | None = None,
    session: int | None = None,
    *,
    where: str = "calibration",
    need: list[str] | None = None,
    inst_opt: str = "--prior-instrument",
    sess_opt: str = "--prior-session",
    allow_none: bool = True,
) -> dict[str, Any]:
    """A joint calibration as the single-session calibration of one instrument and one
    session (:func:`choose`): the labels ``NAME``, ``NAME@I``, ``NAME#S``, ``NAME@I#S`` of that
    instrument I and session S, renamed ``NAME``; their covariance (the sub-matrix: the
    marginal) and information (the other labels marginalized out); ``tracks`` of that
    session's random walks; ``source.rows`` and ``rms_arcsec`` of that instrument's sightings
    (for the TPOINT model's ``T`` line). ``view["view_of"]`` records the choice."""
    instrument, session = choose(
        cal, instrument, session, where=where, need=need, inst_opt=inst_opt, sess_opt=sess_opt,
        allow_none=allow_none,
    )  # fmt: skip
    order = list(cal["params_order"])
    take: list[int] = []
    names: list[str] = []
    for q, lab in enumerate(order):
        b, i, s = split(lab)
        if (i is None or i == instrument) and (s is None or s == session):
            take.append(q)
            names.append(b)
    if not take:
        raise InputError(
            located(where, None, "params_order", "no term of that instrument and session",
                    f"check {inst_opt} and {sess_opt}")
        )  # fmt: skip
    out = {k: v for k, v in cal.items() if k not in ("joint", "session_tracks")}
    out["params_order"] = names
    out["model"] = {"ins_model": cal["ins_model"], "params": names}
    out["params"] = {b: dict(cal["params"][order[q]]) for b, q in zip(names, take, strict=True)}
    C = _joint_matrix(cal, "covariance_arcsec2")
    out["covariance_arcsec2"] = None if C is None else C[np.ix_(take, take)].tolist()
    W = _joint_matrix(cal, "information_per_arcsec2")
    if W is not None and np.all(np.isfinite(W)):
        o = [q for q in range(len(order)) if q not in take]
        Wm = W[np.ix_(take, take)]
        if o:
            Wm = Wm - W[np.ix_(take, o)] @ np.linalg.pinv(W[np.ix_(o, o)]) @ W[np.ix_(o, take)]
        out["information_per_arcsec2"] = (0.5 * (Wm + Wm.T)).tolist()
    else:
        out["information_per_arcsec2"] = None
    out["view_of"] = {
        "labels": [order[q] for q in take],
        "instrument": instrument,
        "session": None if session in (None, NO_SESSION) else session,
    }
    # the instrument's sightings (TPOINT's T line) and the session's tracks
    rows, sq = 0, 0.0
    for e in cal.get("sessions") or []:
        if session not in (None, NO_SESSION) and int(e["session"]) != session:
            continue
        st = (e.get("by_instrument") or {}).get(instrument) if instrument else None
        n_used = st.get("n_used") if st else e.get("n_used")
        rms = st.get("sky_rms_arcsec") if st else e.get("sky_rms_arcsec")
        if n_used and rms is not None:
            rows += int(n_used)
            sq += float(rms) ** 2 * int(n_used)
    src = cal.get("source")
    out["source"] = {**(src if isinstance(src, dict) else {}), "rows": rows}
    out["rms_arcsec"] = math.sqrt(sq / rows) / math.sqrt(2.0) if rows else cal.get("rms_arcsec")
    tracks = [t for t in cal.get("session_tracks") or [] if int(t["session"]) == session]
    walk_names = [b for b, q in zip(names, take, strict=True) if "random_walk" in
                  cal["params"][order[q]]]  # fmt: skip
    if walk_names and not tracks:
        raise InputError(
            located(
                where,
                None,
                "session_tracks",
                f"the random-walk tracks of session {session} are missing",
                "re-run --save-calibration",
            )
        )
    if tracks:
        out["tracks"] = _track_view(tracks[0], dict(zip([order[q] for q in take], names,
                                                        strict=True)))  # fmt: skip
        e = [s for s in cal.get("sessions") or [] if int(s["session"]) == session]
        if e:
            out["span"] = {k: e[0].get(k) for k in ("t_start_s", "t_end_s", "utc_start",
                                                    "utc_end")}  # fmt: skip
    return out


def _track_view(tr: dict[str, Any], rename: dict[str, str]) -> dict[str, Any]:
    """A session's tracks block over the chosen labels only, renamed to plain names."""
    keep, labels = [], []
    for p, lab in enumerate(tr["block_labels"]):
        stem, bracket = (lab.split("[", 1) + [""])[:2]
        if stem in rename:
            keep.append(p)
            labels.append(rename[stem] + (f"[{bracket}" if bracket else ""))
    Z = np.asarray(tr["interval_state_arcsec"], dtype=float)[:, keep]
    Cb = tr.get("interval_covariance_arcsec2")
    out = {k: v for k, v in tr.items() if k != "session"}
    out["block_labels"] = labels
    out["interval_state_arcsec"] = Z.tolist()
    if Cb is not None:
        Cb = np.asarray(Cb, dtype=float)[:, keep][:, :, keep]
        out["interval_covariance_arcsec2"] = Cb.tolist()
    out["random_walk_arcsec_per_sqrt_s"] = {
        rename[k]: v for k, v in tr["random_walk_arcsec_per_sqrt_s"].items() if k in rename
    }
    return out


def relabel(
    cal: dict[str, Any],
    target: list[str],
    ins_model: str,
    *,
    instrument: str | None = None,
    where: str = "--prior-from",
) -> tuple[dict[str, str], list[str]]:
    """Which label of the previous calibration ``cal`` (joint or not) is which label of this
    joint run (``target``): ``({previous label: new label}, notes)``. A label carries over
    under its own name when this run estimates it (``c@T1``; an unqualified ``c`` of a run
    without the column); ``instrument`` qualifies the previous file's unqualified theodolite
    terms (a single-session calibration of one theodolite: ``c`` -> ``c@T1``). A per-session
    label of the previous calibration (``#N``) carries nothing: session N of another run is
    another night (its INS biases changed with the power cycle). INS terms carry over only
    within the same INS model."""
    same_ins = cal["ins_model"] == ins_model
    ins_names = set(INS_PARAMS["euler"] + INS_PARAMS["level"])
    mapping: dict[str, str] = {}
    dropped: list[str] = []
    for lab in cal["params_order"]:
        b, i, s = split(lab)
        new = lab
        if instrument is not None and i is None and s is None and b not in ins_names:
            new = f"{b}@{instrument}"
        if s is not None or new not in target or (b in ins_names and not same_ins):
            dropped.append(lab)
            continue
        mapping[lab] = new
    notes = []
    if dropped:
        why = " (per-session terms of another run carry nothing)" if any(
            "#" in d for d in dropped) else ""  # fmt: skip
        notes.append(f"{where}: nothing carried from {' '.join(dropped)}{why}")
    return mapping, notes


def tpoint_groups(cal: dict[str, Any]) -> list[tuple[str | None, int | None]]:
    """The (instrument, session) of each TPOINT model file a joint calibration gives: one per
    instrument, and one per session for an instrument with per-session terms."""
    parts = _parts(cal)
    insts = instruments(cal) or [None]
    out = []
    for inst in insts:
        sess = sorted(
            {s for b, i, s in parts.values() if i == inst and s is not None and is_term(b)}
        )
        out += [(inst, s) for s in sess] if sess else [(inst, None)]
    return out


def tpoint_path(out: str, instrument: str | None, session: int | None) -> str:
    """``OUT`` = ``DIR/STEM.SUFFIX`` -> ``DIR/STEM-INSTRUMENT-sN.SUFFIX`` (the parts that
    apply; ``.mod`` when OUT has no suffix); the plain ``OUT`` with neither."""
    p = Path(out)
    suffix = p.suffix or ".mod"
    stem = p.stem if p.suffix else p.name
    tail = (f"-{instrument}" if instrument else "") + (f"-s{session}" if session else "")
    if not tail:
        return out
    return str(p.with_name(stem + tail + suffix))


def write_tpoint_models(out: str, cal: dict[str, Any], where: str = "--tpoint-model"):
    """Write the TPOINT model file of every instrument (and session) of a joint calibration
    (:func:`tpoint_groups`, :func:`tpoint_path`); returns ``[(path, left out)]``. A
    random-walk theodolite term is refused (a TPOINT model holds constants)."""
    walks = [lab for lab, p in cal["params"].items()
             if "random_walk" in p and is_term(base_name(lab))]  # fmt: skip
    if walks:
        raise InputError(
            f"{where}: {' '.join(walks)} drift (random walks); a TPOINT model holds constant "
            "terms only: drop --random-walk on theodolite terms or drop the option"
        )
    done = []
    paths = []
    az0 = azimuth_origin(cal, where)  # TPOINT files: the files' own origin
    for inst, sess in tpoint_groups(cal):
        v = view(cal, inst, sess if sess is not None else NO_SESSION, where=where)
        caption = "inscal_fg joint fit" + (f", instrument {inst}" if inst else "") + (
            f", session {sess}" if sess else "")  # fmt: skip
        try:
            text, left_out = tpoint_model_text(v, caption=caption, azimuth_zero=az0)
        except InputError as err:
            raise InputError(f"{where}: {tpoint_path(out, inst, sess)}: {err}") from None
        path = tpoint_path(out, inst, sess)
        if path in paths:
            raise InputError(f"{where}: two model files would be {path}; rename an instrument")
        paths.append(path)
        done.append((path, text, left_out))
    for path, text, _ in done:
        atomic_write_text(path, text)
    ins = [lab for lab in cal["params_order"] if not is_term(base_name(lab))]
    # the INS terms (no TPOINT equivalent) are in no file: named once, with the first
    return [(p, (ins if n == 0 else []) + [t for t in lo if t not in ins])
            for n, (p, _, lo) in enumerate(done)]  # fmt: skip
