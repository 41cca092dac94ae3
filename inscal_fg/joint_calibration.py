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

import math
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, located, plain
from .frames import ARCSEC, INS_PARAMS, Model

NAMING = "NAME@INSTRUMENT#SESSION"
NO_SESSION = 0
"""``--prior-session none``: the calibration's per-session terms carry no prior."""


def is_joint(cal: dict[str, Any]) -> bool:
    """True for a calibration written by a joint run (it has a ``joint`` block)."""
    return isinstance(cal.get("joint"), dict)


def split(label: str) -> tuple[str, str | None, int | None]:
    from .joint import split_label

    return split_label(label)


def base_name(label: str) -> str:
    """The term's name of a label (``c@T1#2`` -> ``c``); a plain name is its own."""
    try:
        return split(label)[0]
    except InputError:
        return label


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
    import datetime as _dt

    from . import __version__
    from .apply import CALIBRATION_FORMAT, CALIBRATION_VERSION, _sha256
    from .compare import time_origin_utc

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


def _matrix(cal: dict[str, Any], key: str) -> np.ndarray | None:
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
    C = _matrix(cal, "covariance_arcsec2")
    out["covariance_arcsec2"] = None if C is None else C[np.ix_(take, take)].tolist()
    W = _matrix(cal, "information_per_arcsec2")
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


# --------------------------------------------------------------------------------------------
# A previous calibration in a joint run: by label
# --------------------------------------------------------------------------------------------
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
    from .calibration import prior_information
    from .factors import GaussianPrior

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
    from .calibration import compare_terms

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
def tpoint_groups(cal: dict[str, Any]) -> list[tuple[str | None, int | None]]:
    """The (instrument, session) of each TPOINT model file a joint calibration gives: one per
    instrument, and one per session for an instrument with per-session terms."""
    from .terms import is_term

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
    from .calibration import azimuth_origin, tpoint_model_text
    from .outputs import atomic_write_text
    from .terms import is_term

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


def same_file(a: str, b: str) -> bool:
    """The same file by identity (device and inode: a hard or symbolic link), or the same
    resolved path when one does not exist (:func:`inscal_fg.outputs.same_file`)."""
    from .outputs import same_file as same

    return same(a, b)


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
    from . import calibration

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
        from .apply import save_calibration

        save_calibration(args.save_calibration, cal)
    if args.tpoint_model:
        for path, left_out in write_tpoint_models(args.tpoint_model, cal):
            if left_out:
                warnings.append(f"{path}: left out {' '.join(left_out)}")
    return warnings
