"""Apply a saved calibration to any theodolite log: ``python -m inscal_fg.apply``.

::

    python -m inscal_fg.apply CAL.json TRACK.csv --out CORRECTED.csv

``CAL.json`` is written by ``python -m inscal_fg.compare SESSION --save-calibration CAL.json``
(:func:`calibration_dict` documents its keys). ``TRACK.csv`` is any log with the theodolite
reading and the INS-reported attitude, one row per sample — ``theo_az_deg theo_el_deg
ins_roll_deg ins_pitch_deg ins_heading_deg``; a time column is optional and no star or
reference direction is needed (a tracked rocket, a satellite, a flare). A calibration of
drifting (random-walk) parameters needs each row's time (``t_s`` on the calibration session's
scale, or ``utc``) and is interpolated there; rows outside the calibrated span need
``--extrapolate``. Every input column is carried through, and five are added:

``level_az_deg, level_el_deg``
    the corrected local-level direction (North-East-Down frame: azimuth from North toward
    East in [0, 360), elevation above the horizon), :func:`inscal_fg.frames.correct_reading`;
``level_sigma_az_arcsec, level_sigma_el_arcsec``
    its 1-sigma from the calibration's covariance (azimuth as an angle; its sky sigma is
    ``level_sigma_az_arcsec * cos(level_el)``), ``Sigma_out = J Sigma_cal J^T`` with ``J``
    the Jacobian of the correction with respect to the parameters (central differences);
``level_corr_azel``
    the correlation of the two.

The reading's own noise is not in the sigma (it is the calibration's contribution only).

A joint calibration (several sessions or instruments, :mod:`inscal_fg.joint_calibration`)
corrects each row with its instrument's terms (the log's ``instrument`` column, or
``--instrument NAME``) and the INS terms of ``--session N`` when they are per session; a choice
the file leaves open is refused in one line naming the option.
Exit codes: 0 done, 2 bad input (one line naming file, row and column), 3 the correction failed.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..calfile.calibration import (  # noqa: F401 (re-exported: callers import them from here)
    CALIBRATION_FORMAT,
    CALIBRATION_VERSION,
    READABLE_VERSIONS,
    _sha256,
    calibration_dict,
    load_calibration,
    save_calibration,
)
from ..calfile.joint_calibration import instruments, view
from ..inputs import stdio
from ..inputs.session import (
    MAX_RATE_DPS,
    MAX_ROLL_PITCH_DEG,
    RATE_COLUMNS,
    _Cells,
    _fail,
    _parse_csv_text,
    _parse_utc,
    interpolated_accels,
    interpolated_rates,
)
from ..inputs.stdio import check_input_file, resolve
from ..model.frames import ARCSEC, LATENCY, Model, bridge_variance, correct_reading, wrap_pi
from ..plumbing.errors import EstimationError, InputError, located
from ..plumbing.guard import run
from ..plumbing.outputs import atomic_write, check_paths, protect, same_file, stdout_taken

TRACK_COLUMNS: tuple[str, ...] = (
    "theo_az_deg",
    "theo_el_deg",
    "ins_roll_deg",
    "ins_pitch_deg",
    "ins_heading_deg",
)
OUTPUT_COLUMNS: tuple[str, ...] = (
    "level_az_deg",
    "level_el_deg",
    "level_sigma_az_arcsec",
    "level_sigma_el_arcsec",
    "level_corr_azel",
)
_STEP_RAD = 1.0 * ARCSEC  # central-difference step; the correction is nearly linear in x


# --------------------------------------------------------------------------------------------
# The calibration file
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# Reading a track log
# --------------------------------------------------------------------------------------------
def read_track(path: str | os.PathLike) -> tuple[pd.DataFrame, dict[str, np.ndarray]]:
    """Read a theodolite log: ``(table of the cells as text, {column: values in rad})`` for the
    five required columns.

    Tolerant of everything else (no time or reference needed; other columns are carried
    through as written), strict about the five: present, finite numbers, elevation within
    [-90, 90] deg, roll and pitch within +-60 deg. The file is split exactly as a session file
    is (:mod:`inscal_fg.session`'s CSV reader: UTF-8, ``,`` or ``;`` or tab, blank and ``#``
    lines skipped), and errors name ``FILE:ROW:COLUMN`` with the rows an editor shows."""

    where = os.fspath(path)

    check_input_file(where, "track log")

    try:
        raw = stdio.data() if stdio.is_stdin(where) else Path(where).read_bytes()
    except FileNotFoundError:
        _fail(where, None, None, "no such file", "check the path")
    except IsADirectoryError:
        _fail(where, None, None, "this is a directory", "give the log's CSV file")
    except OSError as err:
        _fail(where, None, None, f"cannot read the file ({err.strerror})", "check the path")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        _fail(where, line, None, "the file is not UTF-8 text", "save it as UTF-8 CSV")
    header, records, lines = _parse_csv_text(text, where)
    missing = [c for c in TRACK_COLUMNS if c not in header]
    if missing:
        _fail(
            where,
            1,
            missing[0],
            f"missing column(s) {' '.join(missing)}",
            f"a log needs {' '.join(TRACK_COLUMNS)}",
        )
    clash = [c for c in OUTPUT_COLUMNS if c in header]
    if clash:
        _fail(
            where,
            1,
            clash[0],
            "column already present (is this an output file?)",
            "give the uncorrected log",
        )
    df = pd.DataFrame(records, columns=header, dtype=object)
    df.attrs["file_lines"] = np.asarray(lines)  # the line an editor shows for each row
    df.attrs["path"] = where
    cells = _Cells(df, where, np.asarray(lines))
    values = {c: cells.numbers(c) for c in TRACK_COLUMNS}
    cells.in_range("theo_el_deg", values["theo_el_deg"], -90.0, 90.0, "give degrees")
    for col in ("ins_roll_deg", "ins_pitch_deg"):
        cells.in_range(
            col,
            values[col],
            -MAX_ROLL_PITCH_DEG,
            MAX_ROLL_PITCH_DEG,
            "check the column's units (degrees) and sign",
        )
    return df, {c: np.radians(v) for c, v in values.items()}


# --------------------------------------------------------------------------------------------
# The correction and its sigma
# --------------------------------------------------------------------------------------------
def correct_with_sigma(
    read_az: np.ndarray,
    read_el: np.ndarray,
    roll: np.ndarray,
    pitch: np.ndarray,
    heading: np.ndarray,
    model: Model,
    x: np.ndarray,
    cov: np.ndarray | None,
    fixed: dict[str, float] | None = None,
    rates: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Corrected local-level (az, el) (rad, :func:`frames.correct_reading`) and their 2x2
    covariance (N, 2, 2) rad^2 from the calibration covariance: ``C = J cov J^T`` with
    ``J = d(az, el)/dx`` by central differences (step 1 arcsec, wrapped azimuth), vectorized
    over the rows. ``x`` (k,) or per row (N, k), ``cov`` (k, k) or per row (N, k, k) (a
    time-varying calibration, :func:`track_state`). None without a covariance. ``rates``
    (N, 3) rad/s: the attitude rates that carry a calibrated ``latency``."""
    args = (read_az, read_el, roll, pitch, heading)
    az, el = correct_reading(*args, x, model, fixed, rates=rates)
    if cov is None:
        return az, el, None
    n = np.atleast_1d(az).shape[0]
    J = np.zeros((n, 2, model.k))
    for j in range(model.k):
        dx = np.zeros(model.k)
        dx[j] = _STEP_RAD
        az_p, el_p = correct_reading(*args, x + dx, model, fixed, rates=rates)
        az_m, el_m = correct_reading(*args, x - dx, model, fixed, rates=rates)
        J[:, 0, j] = wrap_pi(az_p - az_m) / (2 * _STEP_RAD)
        J[:, 1, j] = (el_p - el_m) / (2 * _STEP_RAD)
    if np.ndim(cov) == 3:
        C = np.einsum("nik,nkl,njl->nij", J, cov, J)
    else:
        C = np.einsum("nik,kl,njl->nij", J, cov, J)
    return az, el, C


def track_rates(
    df: pd.DataFrame, v: dict[str, np.ndarray], time_origin_utc: str | None, warnings: list[str]
) -> np.ndarray:
    """The attitude rates (N, 3) rad/s a calibrated ``latency`` needs, with their derivatives
    after them (N, 6) where the log has times (second order): the log's rate columns
    ``ins_*_rate_dps`` (all three or none), else the session reader's interpolant over the
    log's times (:func:`inscal_fg.session.interpolated_rates`: a cubic spline per segment,
    gaps of 5 median steps; rows without a rate get no delay correction, said in a warning)."""
    where = df.attrs.get("path")
    lines = df.attrs.get("file_lines", np.arange(len(df)) + 2)
    given = [c for c in RATE_COLUMNS if c in df.columns]
    if given:
        if len(given) < len(RATE_COLUMNS):
            lack = [c for c in RATE_COLUMNS if c not in df.columns]
            _fail(where, 1, lack[0], f"{' and '.join(given)} given but {lack[0]} missing",
                  "give all three INS rate columns (deg/s) or none")  # fmt: skip
        cells = _Cells(df, where, np.asarray(lines))
        out = []
        for c in RATE_COLUMNS:
            r = cells.numbers(c)
            cells.in_range(c, r, -MAX_RATE_DPS, MAX_RATE_DPS, "give the rate in deg/s")
            out.append(np.radians(r))
        rates = np.stack(out, -1)
        t = track_times(df, time_origin_utc)
        return rates if t is None else _with_accels(t, rates, None)
    t = track_times(df, time_origin_utc)
    if t is None:
        _fail(where, 1, "t_s", "the calibration has latency (the INS time delay), so each row "
              "needs its time or its attitude rates",
              "add t_s or utc, or the columns ins_roll_rate_dps ins_pitch_rate_dps "
              "ins_heading_rate_dps")  # fmt: skip
    rates, ok, gap = interpolated_rates(
        t, v["ins_roll_deg"], v["ins_pitch_deg"], v["ins_heading_deg"]
    )
    if not ok.all():
        warnings.append(
            f"{where}: {int((~ok).sum())} rows have no attitude rate (fewer than 4 samples "
            f"between gaps of more than {gap:.3g} s): corrected without the delay"
        )
    return _with_accels(t, rates, gap)


def _with_accels(t: np.ndarray, rates: np.ndarray, gap: float | None) -> np.ndarray:
    """(N, 6): the rates and their derivatives (rad/s^2,
    :func:`inscal_fg.session.interpolated_accels`, as the session reader's), which carry the
    delay to second order."""
    return np.concatenate([rates, interpolated_accels(t, rates, None, gap)], axis=1)


def track_times(df: pd.DataFrame, time_origin_utc: str | None) -> np.ndarray | None:
    """Each row's time on the calibration session's ``t_s`` scale: the ``t_s`` column, else
    ``utc`` minus the calibration's ``time_origin_utc``; None when the log has neither."""

    where = df.attrs.get("path")
    cells = _Cells(df, where, df.attrs.get("file_lines", np.arange(len(df)) + 2))
    if "t_s" in df.columns:
        return cells.numbers("t_s")
    if "utc" in df.columns:
        if time_origin_utc is None:
            _fail(
                where, 1, "utc",
                "the calibration session had no utc, so its times are t_s only",
                "give the log a t_s column on the session's time scale",
            )  # fmt: skip
        utc = _parse_utc(cells)
        origin = np.datetime64(str(time_origin_utc).rstrip("Z"), "ns")
        return (utc - origin).astype("timedelta64[ns]").astype(np.int64) / 1e9
    return None


def track_state(
    tracks: dict[str, Any], model: Model, t_s: np.ndarray, extrapolate: bool = False
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The parameters (N, k) rad and their covariance (N, k, k) rad^2 (None without one) of a
    random-walk calibration at times ``t_s``, and a mask of the rows outside the calibrated
    span (``t_start_s .. t_end_s`` of the session).

    Inside the knot grid: ``x(t) = A(t) z_j`` with the state ``z_j`` of the interval around
    ``t`` (constants, Schuler pairs, the two knots of every walk) and
    ``A = [1 | sin(omega t), cos(omega t) | 1 - w, w]``, ``Cov x(t) = A C_j A^T`` (the
    smoother's joint covariance of the two knots) plus, between knots, the walk's own
    Brownian-bridge variance ``q^2 knot_s w (1 - w)`` about that straight line
    (:func:`inscal_fg.frames.bridge_variance`; zero at the knots). Outside the grid
    (``extrapolate``): a random walk keeps its end value and its variance grows by
    ``q^2 |t - t_end knot|``, as a random walk does; constants and Schuler terms are as
    inside."""
    t = np.asarray(t_s, dtype=float)
    n = t.shape[0]
    labels = list(tracks["block_labels"])
    m = len(labels)
    t0, dk, n_knots = float(tracks["knot_t0_s"]), float(tracks["knot_s"]), int(tracks["n_knots"])
    t_last = t0 + dk * (n_knots - 1)
    u = (t - t0) / dk
    j = np.clip(np.floor(u).astype(np.int64), 0, n_knots - 2)
    w = np.clip(u - j, 0.0, 1.0)
    q = {k: float(v) * ARCSEC for k, v in tracks["random_walk_arcsec_per_sqrt_s"].items()}
    omega = 2.0 * np.pi / float(tracks["schuler_period_s"])
    A = np.zeros((n, model.k, m))
    for p, name in enumerate(model.params):
        if name in q:
            A[:, p, labels.index(f"{name}[j]")] = 1.0 - w
            A[:, p, labels.index(f"{name}[j+1]")] = w
        else:
            A[:, p, labels.index(name)] = 1.0
        if name in tracks.get("schuler", []):
            A[:, p, labels.index(f"{name}.sin")] = np.sin(omega * t)
            A[:, p, labels.index(f"{name}.cos")] = np.cos(omega * t)
    Z = np.asarray(tracks["interval_state_arcsec"], dtype=float) * ARCSEC  # (n_int, m)
    x = np.einsum("npm,nm->np", A, Z[j])
    cov = None
    if tracks.get("interval_covariance_arcsec2") is not None:
        Cb = np.asarray(tracks["interval_covariance_arcsec2"], dtype=float) * ARCSEC**2
        cov = np.einsum("npm,nmr,nqr->npq", A, Cb[j], A)
        beyond = np.where(t > t_last, t - t_last, np.where(t < t0, t0 - t, 0.0))
        inside = beyond == 0.0
        for p, name in enumerate(model.params):
            if name in q:
                cov[:, p, p] += q[name] ** 2 * beyond  # the walk goes on: q^2 per second
                # between knots the walk strays from the straight line: its Brownian bridge
                cov[inside, p, p] += bridge_variance(q[name], dk, w[inside])
    outside = (t < float(tracks["t_start_s"])) | (t > float(tracks["t_end_s"]))
    return x, cov, outside


def apply_calibration(
    cal_path: str | os.PathLike,
    track_path: str | os.PathLike,
    extrapolate: bool = False,
    *,
    session: int | None = None,
    instrument: str | None = None,
) -> tuple[pd.DataFrame, list[str]]:
    """The corrected table (input columns + :data:`OUTPUT_COLUMNS`) and warnings to print.

    A calibration with random-walk ``tracks`` is evaluated at each row's time
    (:func:`track_times`, :func:`track_state`); rows outside the calibrated span are refused
    unless ``extrapolate`` (then the sigma grows as the random walk says).

    A joint calibration (several sessions or instruments, docs/calibrations.md) corrects each
    row with its instrument's terms (the log's ``instrument`` column, else ``instrument``, else
    the calibration's only instrument) and the INS terms of ``session`` (needed when the
    calibration's INS terms, or that instrument's, are per session; the shared ones
    otherwise); its sigma is propagated from the covariance of the labels used."""
    if session is not None and not session >= 1:
        raise InputError(
            located(None, None, "--session", f"{session} is not a session number",
                    "give N >= 1 (the calibration's session)")
        )  # fmt: skip
    model, x, cov, fixed, cal = load_calibration(cal_path, joint_ok=True)
    df, v = read_track(track_path)
    lines = df.attrs.get("file_lines", np.arange(len(df)) + 2)
    warnings: list[str] = []
    if model is None:
        az, el, C = _apply_joint(
            cal, cal_path, track_path, df, v, lines, extrapolate, session, instrument, warnings
        )
    else:
        if session is not None or instrument is not None:
            raise InputError(
                located(str(cal_path), None, None,
                        "--session/--instrument: a calibration of one session and instrument",
                        "drop the option")
            )  # fmt: skip
        az, el, C = _correct(
            model, x, cov, fixed, cal, cal_path, track_path, df, v, lines, extrapolate, warnings
        )
    return _output(df, az, el, C), warnings


def _apply_joint(
    cal: dict[str, Any],
    cal_path: str | os.PathLike,
    track_path: str | os.PathLike,
    df: pd.DataFrame,
    v: dict[str, np.ndarray],
    lines: np.ndarray,
    extrapolate: bool,
    session: int | None,
    instrument: str | None,
    warnings: list[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`apply_calibration` on a joint calibration: each instrument's rows corrected with
    the view (:func:`inscal_fg.joint_calibration.view`) of its terms and the chosen session."""

    insts = instruments(cal)
    n = len(df)
    where = str(track_path)
    if "instrument" in df.columns and insts:
        if instrument is not None:
            raise InputError(
                located(where, 1, "instrument", "--instrument given and the log has an "
                        "instrument column", "drop --instrument (each row names its own)")
            )  # fmt: skip
        names = np.array([str(c).strip() for c in df["instrument"]], dtype=object)
        bad = np.flatnonzero(~np.isin(names, insts))
        if bad.size:
            i = int(bad[0])
            raise InputError(
                located(where, int(lines[i]), "instrument",
                        f"instrument {names[i]!r} is not in the calibration "
                        f"({' '.join(insts)}; {bad.size} row(s))",
                        "correct these rows with a calibration of that instrument")
            )  # fmt: skip
    elif insts and instrument is None and len(insts) > 1:
        raise InputError(
            located(where, 1, "instrument",
                    f"the calibration has instruments {' '.join(insts)} and the log no "
                    "instrument column", "add an instrument column or give --instrument NAME")
        )  # fmt: skip
    else:
        if "instrument" in df.columns:
            warnings.append(
                f"{where}: the calibration's sessions had no instrument column; the log's "
                "instrument column is ignored (one instrument)"
            )
        one = instrument if instrument is not None else (insts[0] if insts else None)
        names = np.full(n, one, dtype=object)
    az = np.full(n, np.nan)
    el = np.full(n, np.nan)
    C: np.ndarray | None = None
    for inst in dict.fromkeys(names.tolist()):
        rows = np.flatnonzero(names == inst)
        vw = view(
            cal, inst, session, where=str(cal_path), inst_opt="--instrument",
            sess_opt="--session", allow_none=False,
        )  # fmt: skip
        model = Model(str(cal["ins_model"]), tuple(vw["params_order"]))
        x = np.array([float(vw["params"][nm]["value"]) for nm in model.params]) * ARCSEC
        cov = None
        if vw.get("covariance_arcsec2") is not None:
            cov = np.array(vw["covariance_arcsec2"], dtype=float) * ARCSEC**2
            cov[~np.isfinite(cov)] = 0.0
        sub = df.iloc[rows].copy()
        sub.attrs = dict(df.attrs)
        sub.attrs["file_lines"] = np.asarray(lines)[rows]
        held = {str(k): float(h) * ARCSEC for k, h in (vw.get("fixed") or {}).items()}
        a, e, c = _correct(
            model, x, cov, held, vw, cal_path, track_path, sub, {k: w[rows] for k, w in v.items()},
            np.asarray(lines)[rows], extrapolate, warnings,
        )  # fmt: skip
        az[rows], el[rows] = a, e
        if c is not None:
            if C is None:
                C = np.full((n, 2, 2), np.nan)
            C[rows] = c
    return az, el, C


def _correct(
    model: Model,
    x: np.ndarray,
    cov: np.ndarray | None,
    fixed: dict[str, float],
    cal: dict[str, Any],
    cal_path: str | os.PathLike,
    track_path: str | os.PathLike,
    df: pd.DataFrame,
    v: dict[str, np.ndarray],
    lines: np.ndarray,
    extrapolate: bool,
    warnings: list[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The corrected (az, el) rad and their covariance (N, 2, 2) rad^2 of a log's rows with
    one calibration (a random-walk one at each row's time)."""
    tracks = cal.get("tracks")
    if tracks:
        t_rows = track_times(df, tracks.get("time_origin_utc"))
        if t_rows is None:
            raise InputError(
                located(
                    str(track_path),
                    1,
                    "t_s",
                    "the calibration has random-walk tracks, so each row needs its time",
                    "add t_s (the calibration session's time scale) or utc",
                )  # fmt: skip
            )
        x, cov_rows, outside = track_state(tracks, model, t_rows, extrapolate)
        if outside.any() and not extrapolate:
            i = int(np.flatnonzero(outside)[0])
            raise InputError(
                located(
                    str(track_path),
                    int(lines[i]),
                    "t_s" if "t_s" in df.columns else "utc",
                    f"t_s = {t_rows[i]:.1f} s is outside the calibrated span "
                    f"{tracks['t_start_s']:.1f}-{tracks['t_end_s']:.1f} s ({int(outside.sum())} "
                    "rows)",
                    "give --extrapolate to carry the random walks beyond it (the sigma grows)",
                )  # fmt: skip
            )
        if outside.any():
            warnings.append(
                f"{track_path}: {int(outside.sum())} rows outside the calibrated span "
                f"{tracks['t_start_s']:.1f}-{tracks['t_end_s']:.1f} s, extrapolated "
                "(random walks held at their end values, sigma growing as q sqrt(dt))"
            )
        cov = cov_rows
    und = [n for n in model.params if cal["params"][n].get("determined", True) is False]
    if und:
        warnings.append(
            f"{cal_path}: {', '.join(und)} were undetermined in the calibration session; the "
            "correction and its sigma hold for the combinations that session determined "
            "(droll/tilt_stbd: on any geometry; others: on geometry like that session's)"
        )
    if cov is None:
        warnings.append(f"{cal_path}: no covariance; sigma columns left empty")
    rates = None
    if LATENCY in model.params or (fixed or {}).get(LATENCY):
        rates = track_rates(df, v, tracks.get("time_origin_utc") if tracks else None, warnings)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # checked below
        az, el, C = correct_with_sigma(
            v["theo_az_deg"],
            v["theo_el_deg"],
            v["ins_roll_deg"],
            v["ins_pitch_deg"],
            v["ins_heading_deg"],
            model,
            x,
            cov,
            fixed,
            rates,
        )
    if not (np.all(np.isfinite(az)) and np.all(np.isfinite(el))):
        bad = int(np.flatnonzero(~(np.isfinite(az) & np.isfinite(el)))[0])
        raise EstimationError(
            located(
                str(track_path),
                int(lines[bad]),
                None,
                "the correction is not finite here",
                "check the reading (elevation near +-90 deg or 0 with tx?)",
            )
        )
    return az, el, C


def _output(df: pd.DataFrame, az: np.ndarray, el: np.ndarray, C: np.ndarray | None) -> pd.DataFrame:
    """The input columns and :data:`OUTPUT_COLUMNS`."""
    out = df.copy()
    out["level_az_deg"] = np.degrees(az)
    out["level_el_deg"] = np.degrees(el)
    if C is None:
        out["level_sigma_az_arcsec"] = np.nan
        out["level_sigma_el_arcsec"] = np.nan
        out["level_corr_azel"] = np.nan
    else:
        s_az = np.sqrt(np.clip(C[:, 0, 0], 0, None))
        s_el = np.sqrt(np.clip(C[:, 1, 1], 0, None))
        with np.errstate(invalid="ignore", divide="ignore"):
            rho = np.where(s_az * s_el > 0, C[:, 0, 1] / (s_az * s_el), 0.0)
        out["level_sigma_az_arcsec"] = s_az / ARCSEC
        out["level_sigma_el_arcsec"] = s_el / ARCSEC
        out["level_corr_azel"] = rho
    return out


def main(argv: list[str] | None = None, prog: str = "python -m inscal_fg.apply") -> int:
    """``python -m inscal_fg.apply CAL.json TRACK.csv --out CORRECTED.csv``; returns the exit
    code."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Correct a theodolite log (readings + INS attitude) with a saved "
        "calibration: writes the local-level az/el of each row with its propagated sigma.",
    )
    parser.add_argument(
        "calibration", metavar="CAL.json", help="written by compare --save-calibration"
    )
    parser.add_argument(
        "track",
        metavar="TRACK.csv",
        help="log with " + " ".join(TRACK_COLUMNS) + " ('-': standard input)",
    )
    parser.add_argument(
        "--out", required=True, metavar="CORRECTED.csv", help="output CSV ('-': standard output)"
    )
    parser.add_argument(
        "--extrapolate",
        action="store_true",
        help="a random-walk calibration: correct rows outside the calibrated span too (the "
        "walks held at their end values, the sigma growing as the random walk says)",
    )
    parser.add_argument(
        "--session",
        type=int,
        metavar="N",
        help="a joint calibration whose INS (or instrument) terms are per session: use "
        "session N's (docs/calibrations.md)",
    )
    parser.add_argument(
        "--instrument",
        metavar="NAME",
        help="a joint calibration of several instruments and a log without an instrument "
        "column: the log's instrument",
    )
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")

    return run(parser, _main, argv)


def _main(args: argparse.Namespace) -> int:

    check_paths({"--out": args.out})
    quiet = args.quiet or stdout_taken({"--out": args.out})  # '-': the CSV alone on stdout
    args.track = resolve(args.track, "track log")  # '-': standard input, named <stdin>
    protect(args.calibration, args.track)
    for inp in (args.calibration, args.track):
        if same_file(args.out, inp):
            raise InputError(
                located(
                    args.out,
                    None,
                    None,
                    "the output would overwrite an input",
                    "choose another --out",
                )
            )
    out, warnings = apply_calibration(
        args.calibration,
        args.track,
        args.extrapolate,
        session=args.session,
        instrument=args.instrument,
    )
    atomic_write(args.out, lambda tmp: out.to_csv(tmp, index=False, float_format="%.15g"))
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    if not quiet:
        print(f"wrote {args.out} ({len(out)} rows)")
    return 0


if __name__ == "__main__":
    from ..plumbing.allocator import tune_for_command

    tune_for_command()  # the command line's allocator settings (docs/compare.md)
    sys.exit(main())
