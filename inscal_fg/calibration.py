"""Calibrations over time: a previous calibration as the prior of a new solve, the new one held
against the previous one, and the TPOINT model file of a calibration.

The calibration file itself (``compare --save-calibration``) is written and read by
:mod:`inscal_fg.apply` (:func:`~inscal_fg.apply.calibration_dict`,
:func:`~inscal_fg.apply.load_calibration`); this module works on what those give.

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
import math
import os
import sys
from typing import Any

import numpy as np

from .errors import InputError, located, plain
from .factors import GaussianPrior
from .frames import INS_PARAMS, Model

CHANGE_THRESHOLD = 3.0
"""|new - previous| / sigma of the difference above which a term is reported as changed."""


# --------------------------------------------------------------------------------------------
# Reading what a calibration file holds
# --------------------------------------------------------------------------------------------
def read(path: str | os.PathLike) -> dict[str, Any]:
    """The raw calibration object, validated by :func:`inscal_fg.apply.load_calibration`."""
    from .apply import load_calibration

    return load_calibration(path, joint_ok=True)[4]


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
    raw = cal.get(key)
    if raw is None:
        return None
    m = np.array([[math.nan if v is None else float(v) for v in r] for r in raw], dtype=float)
    k = len(cal["params_order"])
    return m if m.shape == (k, k) else None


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
def _base(name: str) -> str:
    """A label's term name (``eps_n#2`` -> ``eps_n``; docs/joint.md); a plain name itself."""
    from .joint_calibration import base_name

    return base_name(name)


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
        ins_term = _base(name) in INS_PARAMS["euler"] + INS_PARAMS["level"]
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
    """The ``--previous`` table as text (appended to the compare table)."""
    w = max([10] + [len(n) + 1 for n in block["terms"]])  # labels such as tilt_stbd@T1
    lines = [
        f"against the previous calibration {block['file'] or ''} "
        f"(changed: |difference| > {block['threshold_sigma']:g} sigma):",
        f"  {'parameter':<{w}}{'new':>10}{'previous':>10}{'new-prev':>10}{'sigma':>8}"
        f"{'z':>7}  verdict",
    ]
    for name, r in block["terms"].items():

        def f(v, w, p=2):
            return ("-" if v is None else f"{v:.{p}f}").rjust(w)

        verdict = r["verdict"] + (f" ({r['reason']})" if r.get("reason") else "")
        lines.append(
            f"  {name:<{w}}{f(r['new'], 10)}{f(r['previous'], 10)}{f(r['difference'], 10)}"
            f"{f(r['sigma_difference'], 8)}{f(r['z'], 7, 1)}  {verdict}"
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
    from .terms import is_term, lookup, tpoint_sign
    from .tpoint import ModTerm, TpointModelFile, model_from_record, model_from_terms, model_text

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
    from .tpoint import model_record, noise_estimated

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
    from .report import atomic_write_text

    text, left_out = tpoint_model_text(cal, where=where)
    atomic_write_text(path, text)
    return left_out


def _main(args: argparse.Namespace) -> int:
    from .outputs import check_paths, human_text_off, stdout_taken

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
        from .outputs import protect

        protect(args.calibration)
        from .joint_calibration import is_joint, write_tpoint_models

        if is_joint(cal):  # one file per instrument (and session): docs/calibrations.md
            from .outputs import to_stdout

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
    from .guard import run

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
    from .allocator import tune_for_command

    tune_for_command()  # the command line's allocator settings (docs/compare.md)
    sys.exit(main())
