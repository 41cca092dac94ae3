"""Session files: one row per sighting (columns in ``docs/conventions.md``).

A :class:`Session` holds the validated sightings in radians. Row numbers refer to the file as
a person sees it in an editor: the header is line 1, the first sighting is row 2.
"""

from __future__ import annotations

import csv
import difflib
import hashlib
import importlib
import io
import mmap
import os
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from ..model import limits
from ..model.frames import (
    LATENCY,
    Model,
    azel_to_vector,
    reading_to_level,
    residual_and_jacobian,
    wrap_2pi,
)
from ..model.limits import check_rows
from ..plumbing.errors import InputError, located, printable, quoted, shortened
from . import stdio


class _LazyPandas:
    """pandas, imported when the reader first needs it: ``import inscal_fg.compare`` (and with
    it ``compare --help``, a bad option, a missing file) does not pay pandas' and pyarrow's
    import (0.2-0.3 s); every read of a session does, at its first use of ``pd``. That first
    attribute lookup imports pandas and puts the module itself in this module's ``pd``, so
    later lookups cost nothing more than a plain ``import pandas as pd``."""

    def __getattr__(self, name: str):
        import pandas

        globals()["pd"] = pandas
        return getattr(pandas, name)


pd = _LazyPandas()


@dataclass
class Session:
    """Validated sightings, radians inside.

    Attributes (arrays of shape (N,)):
      ``row``: the file row of each sighting (header = 1), used in every report;
      ``t_s``: time in seconds (given ``t_s``, else seconds since the first ``utc``);
      ``utc``: datetime64[ns] or None; ``theo_az, theo_el``: the theodolite reading;
      ``roll, pitch, heading``: the INS-reported attitude; ``ref_az, ref_el``: the true
      local-level direction (given, or computed from the star); ``sigma_az, sigma_el``: the
      per-sighting noise of the azimuth and elevation readings (rad; azimuth as an angle, its
      sky sigma is ``sigma_az cos(el)``) or None; ``pass_id``: star pass label or None;
      ``star``: star names or None; ``extra``: the carried-through columns.
    ``sha256``: the SHA-256 (hex) of the bytes the sightings were read from (None where they
    were not read from a file by :func:`read_session`); a calibration records it.
    ``times``: ``seconds`` (``t_s`` is a time) or ``index`` (``t_s`` is the observation's index:
    a TPOINT INDAT run without sidereal times); :attr:`mount`: ``ship`` or ``fixed`` (a session
    without INS columns, a TPOINT INDAT run: docs/stars_and_tpoint.md, "Fixed mounts").
    """

    path: str | None
    row: np.ndarray
    t_s: np.ndarray
    theo_az: np.ndarray
    theo_el: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    ref_az: np.ndarray
    ref_el: np.ndarray
    utc: np.ndarray | None = None
    sigma_az: np.ndarray | None = None
    sigma_el: np.ndarray | None = None
    pass_id: np.ndarray | None = None
    star: np.ndarray | None = None
    extra: pd.DataFrame | None = None
    warnings: list[str] = field(default_factory=list)
    source_format: str = "csv"
    sha256: str | None = None
    ins_rate: np.ndarray | None = None
    """(N, 3) rates of the reported roll, pitch, heading (rad/s) from the optional columns
    ``ins_*_rate_dps``, or None (then :meth:`attitude_rates` interpolates the INS series)."""
    times: str = "seconds"
    no_ins: bool = False
    """True for a CSV session without the three INS columns: a fixed mount (attitude zero)."""
    indat_records: tuple[Session, np.ndarray] | None = field(
        default=None, repr=False, compare=False
    )
    """A TPOINT file with ';' lines: every record (the masked too) and which the file masks."""
    _rates: tuple[np.ndarray, dict] | None = field(
        default=None, init=False, repr=False, compare=False
    )
    _rate_parent: tuple[Session, np.ndarray] | None = field(
        default=None, init=False, repr=False, compare=False
    )
    _rate_parent_accel: tuple[Session, np.ndarray] | None = field(
        default=None, init=False, repr=False, compare=False
    )

    @property
    def n(self) -> int:
        return int(self.row.shape[0])

    @property
    def mount(self) -> str:
        """``fixed`` for a session without INS columns (a TPOINT INDAT run, a CSV file without
        ``ins_roll_deg``, ``ins_pitch_deg`` and ``ins_heading_deg``: a telescope or a theodolite
        on the ground, attitude zero), else ``ship``."""
        return "fixed" if self.source_format == "tpoint" or self.no_ins else "ship"

    def time_span(self) -> dict[str, Any]:
        """The session's time span as the JSON and the calibration file write it:
        ``t_start_s``, ``t_end_s``, ``span_s`` (the ``t_s`` range; None without sightings) and
        ``utc_start``, ``utc_end`` (ISO 8601 with milliseconds and ``Z``, or None)."""
        block: dict[str, Any] = {
            "t_start_s": float(np.min(self.t_s)) if self.n else None,
            "t_end_s": float(np.max(self.t_s)) if self.n else None,
            "span_s": float(np.ptp(self.t_s)) if self.n else None,
            "utc_start": None,
            "utc_end": None,
        }
        if self.utc is not None and self.n:
            utc = np.asarray(self.utc, dtype="datetime64[ns]")
            block["utc_start"] = str(utc.min().astype("datetime64[ms]")) + "Z"
            block["utc_end"] = str(utc.max().astype("datetime64[ms]")) + "Z"
        return block

    @property
    def index_times(self) -> bool:
        """True when ``t_s`` holds observation indices, not times (no time-based checks)."""
        return self.times == "index"

    def attitude_rates(self) -> np.ndarray:
        """(N, 3) rates of the reported roll, pitch and heading (rad/s), computed once and kept:
        the rate columns where the session has them, else the derivative of the cubic spline of
        each angle over ``t_s`` (:func:`interpolated_rates`); 0 where a sighting has no rate
        (:meth:`rate_info`). A subset takes its parent's rates (its neighbours are the file's)."""
        return self._rate_pair()[0]

    def rate_info(self) -> dict:
        """How :meth:`attitude_rates` were formed: ``source`` (``columns`` | ``interpolated``),
        ``n_without`` (sightings with no rate: their latency partial is 0), ``gap_s``."""
        return self._rate_pair()[1]

    def _rate_pair(self) -> tuple[np.ndarray, dict]:
        if self._rates is None:
            if self._rate_parent is not None:
                parent, mask = self._rate_parent
                rates, info = parent._rate_pair()
                without = parent._rates[1].get("_without")
                sub = {k: v for k, v in info.items() if k not in ("_without", "_accel")}
                if without is not None:
                    sub["n_without"] = int(np.count_nonzero(without[mask]))
                    sub["_without"] = without[mask]
                self._rates = (rates[mask], sub)
                self._rate_parent = None
            elif self.ins_rate is not None:
                info = {"source": "columns", "n_without": 0, "gap_s": None}
                self._rates = (np.asarray(self.ins_rate, dtype=float), info)
            else:
                seg = None if self.pass_id is None else np.asarray(self.pass_id).astype(str)
                rates, ok, gap_s = interpolated_rates(
                    self.t_s, self.roll, self.pitch, self.heading, seg
                )
                info = {
                    "source": "interpolated",
                    "n_without": int(np.count_nonzero(~ok)),
                    "gap_s": gap_s,
                    "_without": ~ok,
                }
                self._rates = (rates, info)
        return self._rates

    def attitude_accels(self) -> np.ndarray:
        """(N, 3) second derivatives of the reported roll, pitch and heading (rad/s^2), computed
        once and kept: the derivative of the cubic spline of :meth:`attitude_rates` over
        ``t_s`` (:func:`interpolated_rates` on the rates, the same segments and gaps); 0 where a
        sighting has no rate or its segment is too short. They carry the delay to second order
        (:func:`inscal_fg.frames.predict_reading`). A subset takes its parent's."""
        rates, info = self._rate_pair()
        if "_accel" not in info:
            if self._rate_parent_accel is not None:
                parent, mask = self._rate_parent_accel
                info["_accel"] = parent.attitude_accels()[mask]
            else:
                seg = None if self.pass_id is None else np.asarray(self.pass_id).astype(str)
                acc = interpolated_accels(self.t_s, rates, seg, info.get("gap_s"))
                without = info.get("_without")
                if without is not None:
                    acc[without] = 0.0
                info["_accel"] = acc
        return info["_accel"]

    def latency_rates(self, model: Model, fixed: dict | None) -> np.ndarray | None:
        """(N, 6): :meth:`attitude_rates` and :meth:`attitude_accels` side by side if the model
        estimates or holds a latency, else None (no cost: a model without latency never needs
        them). A session without times (``t_s`` indices) gets its rates alone (N, 3): first
        order."""
        if LATENCY in model.params or (fixed and fixed.get(LATENCY)):
            if self.index_times:
                return self.attitude_rates()
            return np.concatenate([self.attitude_rates(), self.attitude_accels()], axis=1)
        return None

    def sky_sigma_rad(self) -> np.ndarray | None:
        """The sigma columns on the sky, (N, 2) rad: azimuth times cos E (the theodolite's
        elevation), elevation; None when the session has no sigma columns."""
        if self.sigma_az is None or self.sigma_el is None:
            return None
        return np.stack([np.asarray(self.sigma_az) * np.cos(self.theo_el), self.sigma_el], -1)

    def residual_and_jacobian(
        self,
        x: np.ndarray,
        model: Model,
        fixed: dict[str, float] | None = None,
        jacobian: bool = True,
        rows: np.ndarray | slice = slice(None),
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """:func:`frames.residual_and_jacobian` of these sightings (or of ``rows`` of them):
        sky residual of the readings (N, 2) rad and its Jacobian (N, 2, k)."""
        rates = self.latency_rates(model, fixed)
        return residual_and_jacobian(
            self.theo_az[rows], self.theo_el[rows], self.ref_az[rows], self.ref_el[rows],
            self.roll[rows], self.pitch[rows], self.heading[rows], x, model, fixed, jacobian,
            None if rates is None else rates[rows],
        )  # fmt: skip

    def subset(self, mask: np.ndarray) -> Session:
        """The sightings selected by a boolean mask or index array (same path, warnings)."""

        def pick(a):
            return None if a is None else a[mask]

        out = Session(
            path=self.path,
            row=self.row[mask],
            t_s=self.t_s[mask],
            theo_az=self.theo_az[mask],
            theo_el=self.theo_el[mask],
            roll=self.roll[mask],
            pitch=self.pitch[mask],
            heading=self.heading[mask],
            ref_az=self.ref_az[mask],
            ref_el=self.ref_el[mask],
            utc=pick(self.utc),
            sigma_az=pick(self.sigma_az),
            sigma_el=pick(self.sigma_el),
            pass_id=pick(self.pass_id),
            star=pick(self.star),
            extra=None if self.extra is None else self.extra.iloc[np.arange(self.n)[mask]],
            warnings=list(self.warnings),
            source_format=self.source_format,
            sha256=self.sha256,
            ins_rate=pick(self.ins_rate),
            times=self.times,
            no_ins=self.no_ins,
        )
        out._rate_parent = (self, mask)  # the rates of the whole series, when asked
        out._rate_parent_accel = (self, mask)
        return out


RATE_COLUMNS: tuple[str, ...] = (
    "ins_roll_rate_dps",
    "ins_pitch_rate_dps",
    "ins_heading_rate_dps",
)
"""Optional rates of the reported attitude (deg/s), all three or none (for ``latency``)."""
MAX_RATE_DPS = 100.0
"""Largest |rate| accepted (deg/s): beyond it the cell is a unit mistake (rad/s? deg/min?)."""
RATE_GAP_FACTOR = 5.0
"""A neighbour more than this many median time steps away ends an interpolation segment."""
RATE_MIN_SAMPLES = 4
"""Fewest distinct times a segment needs for a rate (the cubic through four samples)."""


def interpolated_rates(
    t_s: np.ndarray,
    roll: np.ndarray,
    pitch: np.ndarray,
    heading: np.ndarray,
    segment: np.ndarray | None = None,
    gap_s: float | None = None,
    angles: bool = True,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Rates (N, 3) rad/s of roll, pitch and heading from the series itself, with a mask of
    the sightings that have one and the gap used.

    The series is cut into segments: by ``segment`` (the pass labels) and wherever consecutive
    times are more than ``gap_s`` apart (default ``RATE_GAP_FACTOR`` times the median step).
    In each segment every angle (heading unwrapped) is interpolated over its distinct times by
    a C2 cubic spline whose end slopes are those of the cubic through the first (last) four
    samples; the rate is the spline's derivative at each sighting's time (sightings at the same
    time share it). A segment with fewer than ``RATE_MIN_SAMPLES`` distinct times gives no rate
    (0, mask False): such a sighting says nothing about the delay. One banded solve for all
    segments at once: O(N) time and memory."""
    from scipy.linalg import solve_banded

    t = np.asarray(t_s, dtype=float)
    n = t.shape[0]
    rates = np.zeros((n, 3))
    ok = np.zeros(n, dtype=bool)
    if n == 0:
        return rates, ok, float("nan")
    in_order = bool(np.all(t[1:] >= t[:-1]))
    order = np.arange(n) if in_order else np.argsort(t, kind="stable")
    ts = t if in_order else t[order]
    dt = np.diff(ts)
    if segment is not None:  # a new segment where the label changes (in time order)
        lab = np.asarray(segment)
        lab = lab if in_order else lab[order]
        same_seg = lab[1:] == lab[:-1]
    else:
        same_seg = np.ones(n - 1, dtype=bool)
    seg = np.concatenate([[0], np.cumsum(~same_seg)])
    if gap_s is None:
        pos = dt[same_seg & (dt > 0)]
        gap_s = RATE_GAP_FACTOR * float(np.median(pos)) if pos.size else float("inf")
    new_time = np.ones(n, dtype=bool)
    new_time[1:] = ~same_seg | (dt > 0)
    knot = np.cumsum(new_time) - 1  # the distinct (segment, time) of each sorted row
    first = np.flatnonzero(new_time)
    m = first.size
    counts = np.diff(np.append(first, n))
    y = np.stack([np.asarray(a, dtype=float) for a in (roll, pitch, heading)], -1)
    if not in_order:
        y = y[order]
    if angles:  # the heading unwrapped; rates (angles=False: their derivatives) are not
        y[:, 2] = np.unwrap(y[:, 2])
    if m == n:
        yk = y
    else:  # equal times (several instruments): their mean
        yk = np.add.reduceat(y, first, axis=0) / counts[:, None]
    tk = ts[first]
    sk = seg[first]
    start = np.ones(m, dtype=bool)
    start[1:] = (sk[1:] != sk[:-1]) | (np.diff(tk) > gap_s)
    seg_id = np.cumsum(start) - 1
    seg_start = np.flatnonzero(start)
    seg_len = np.diff(np.append(seg_start, m))
    pos_in = np.arange(m) - seg_start[seg_id]
    length = seg_len[seg_id]
    good = length >= RATE_MIN_SAMPLES
    slope = np.zeros((m, 3))
    if np.any(good):
        slope = _spline_slopes(tk, yk, pos_in, length, good, solve_banded)
    if in_order and m == n:
        return slope, good, float(gap_s)
    rates[order] = slope[knot]
    ok[order] = good[knot]
    return rates, ok, float(gap_s)


def interpolated_accels(
    t_s: np.ndarray,
    rates_rad_s: np.ndarray,
    segment: np.ndarray | None = None,
    gap_s: float | None = None,
) -> np.ndarray:
    """Second derivatives (N, 3) rad/s^2 of roll, pitch and heading: the derivative of the
    cubic spline of the rates ``rates_rad_s`` (N, 3) over ``t_s`` (:func:`interpolated_rates`
    on the rates, the same segments and gaps); 0 where a segment is too short. What carries
    the INS delay to second order (:func:`inscal_fg.frames.delayed_attitude`), for the session
    reader and ``apply`` alike."""
    r = np.asarray(rates_rad_s, dtype=float)
    acc, ok, _ = interpolated_rates(t_s, r[:, 0], r[:, 1], r[:, 2], segment, gap_s, angles=False)
    acc[~ok] = 0.0
    return acc


RATE_WARN_FRACTION = 0.05
"""Share of sightings without a rate above which a latency fit says so."""
RATE_MAX_STEP_S = 1.0
"""Median time step above which interpolated rates are said to be doubtful (a roll of 8 s
period needs steps well below a second for a cubic spline to follow it)."""


def latency_warnings(session: Session) -> list[str]:
    """What a latency fit should know about the session's rates: many sightings without a rate
    (they carry no information on the delay) or a series too sparse for the interpolant."""
    info = session.rate_info()
    out = []
    where = session.path or "session"
    if info["n_without"] > RATE_WARN_FRACTION * session.n:
        out.append(
            f"{where}: {info['n_without']} of {session.n} sightings have no attitude rate "
            f"(fewer than {RATE_MIN_SAMPLES} samples between gaps of more than "
            f"{info['gap_s']:.3g} s): they carry no information on latency; log the rate "
            "columns ins_*_rate_dps or sight in longer passes"
        )
    if info["source"] == "interpolated" and session.n > 1:
        step = float(np.median(np.diff(np.sort(session.t_s))))
        if step > RATE_MAX_STEP_S:
            out.append(
                f"{where}: the INS attitude is sampled every {step:.3g} s (median): rates "
                "interpolated from it follow the ship's roll poorly; latency may be biased; "
                "log the rate columns ins_*_rate_dps"
            )
    return out


def _end_slope(tk: np.ndarray, yk: np.ndarray, idx: np.ndarray, step: int) -> np.ndarray:
    """Derivative at knots ``idx`` of the cubic through them and the next three (``step`` +1)
    or the previous three (-1): Lagrange weights ``L_j'(t_0)``."""
    nodes = [idx + step * j for j in range(4)]
    t0 = tk[nodes[0]]
    out = np.zeros((idx.size, 3))
    for j in range(4):
        tj = tk[nodes[j]]
        if j == 0:
            w = sum(1.0 / (t0 - tk[nodes[k]]) for k in range(1, 4))
        else:
            num = np.ones(idx.size)
            den = np.ones(idx.size)
            for k in range(4):
                if k != j:
                    den = den * (tj - tk[nodes[k]])
                    if k != 0:
                        num = num * (t0 - tk[nodes[k]])
            w = num / den
        out += w[:, None] * yk[nodes[j]]
    return out


def _spline_slopes(tk, yk, pos_in, length, good, solve_banded) -> np.ndarray:
    """Slopes of the C2 cubic splines of all good segments (one tridiagonal system; the rows
    of segment ends and of knots without a rate are identity rows with the given slope)."""
    m = tk.shape[0]
    ab = np.zeros((3, m))
    rhs = np.zeros((m, 3))
    if m >= 3:  # every row as an interior row first (slices: no copies of index arrays)
        h = np.diff(tk)
        d = np.diff(yk, axis=0) / h[:, None]
        h0, h1 = h[:-1], h[1:]
        ab[1, 1:-1] = 2.0 * (h0 + h1)
        ab[0, 2:] = h0  # row i, column i + 1 (upper diagonal)
        ab[2, :-2] = h1  # row i, column i - 1 (lower diagonal)
        rhs[1:-1] = 3.0 * (h1[:, None] * d[:-1] + h0[:, None] * d[1:])
    first = good & (pos_in == 0)
    last = good & (pos_in == length - 1)
    other = np.flatnonzero(~good | first | last)
    ab[1, other] = 1.0
    ab[0, other[other + 1 < m] + 1] = 0.0
    ab[2, other[other >= 1] - 1] = 0.0
    rhs[other] = 0.0
    f = np.flatnonzero(first)
    rhs[f] = _end_slope(tk, yk, f, 1)
    e = np.flatnonzero(last)
    rhs[e] = _end_slope(tk, yk, e, -1)
    return solve_banded((1, 1), ab, rhs, check_finite=False)


# ============================================================================================
# Reading and writing session files
# ============================================================================================
REQUIRED_COLUMNS: tuple[str, ...] = (
    "theo_az_deg",
    "theo_el_deg",
    "ins_roll_deg",
    "ins_pitch_deg",
    "ins_heading_deg",
)
"""Columns every session file must have (besides a time and a reference); a file without all
three INS columns is a fixed mount (:data:`INS_COLUMNS`), read with attitude zero."""
INS_COLUMNS: tuple[str, ...] = ("ins_roll_deg", "ins_pitch_deg", "ins_heading_deg")
"""The INS attitude columns: all three (a ship), or none (a fixed mount)."""
TIME_COLUMNS: tuple[str, ...] = ("utc", "t_s")
REF_COLUMNS: tuple[str, ...] = ("ref_az_deg", "ref_el_deg")
STAR_COLUMNS: tuple[str, ...] = (
    "star",
    "ra_deg",
    "dec_deg",
    "pmra_masyr",
    "pmdec_masyr",
    "parallax_mas",
)
SITE_COLUMNS: tuple[str, ...] = ("lat_deg", "lon_deg", "height_m")
WEATHER_COLUMNS: tuple[str, ...] = ("pressure_hpa", "temp_c", "rel_humidity", "wavelength_um")
EOP_COLUMNS: tuple[str, ...] = ("dut1_s", "xp_arcsec", "yp_arcsec")
SIGMA_COLUMNS: tuple[str, ...] = ("sigma_az_arcsec", "sigma_el_arcsec")
KNOWN_COLUMNS: tuple[str, ...] = (
    REQUIRED_COLUMNS
    + TIME_COLUMNS
    + REF_COLUMNS
    + STAR_COLUMNS
    + SITE_COLUMNS
    + WEATHER_COLUMNS
    + EOP_COLUMNS
    + SIGMA_COLUMNS
    + ("pass_id",)
    + (
        "ins_roll_rate_dps",
        "ins_pitch_rate_dps",
        "ins_heading_rate_dps",
    )
)
"""Every column name the reader interprets; any other column is carried through untouched."""

MAX_ROLL_PITCH_DEG = 60.0
"""Largest |roll| or |pitch| accepted: beyond it the row is a unit or column mistake."""
CONSISTENCY_LIMIT_DEG = 5.0
"""Median miss (readings through the reported attitude vs the reference) above which the
session is reported as inconsistent (units, signs or columns wrong)."""

_DEG = np.pi / 180.0
_ARCSEC = _DEG / 3600.0
_YEAR = r"^([+-]?[0-9]+)"
_TIME_HINT = "e.g. 2024-05-01T21:30:05.25Z (a time without zone is taken as UTC)"


def _one_line(text: str) -> str:
    """``text`` with every character that is not printable (line breaks, NUL, other control
    and format characters) shown as its escape (``\\x07``): a message stays one line and
    prints nothing raw on a terminal (:func:`errors.printable`)."""
    return printable(text)


def _fail(path: str | None, row: int | None, column: str | None, what: str, fix: str) -> NoReturn:
    """Raise the one-line :class:`InputError` ``FILE:ROW:COLUMN: what; fix`` (a column name as
    the file has it is shown escaped and shortened: :func:`_name`)."""
    raise InputError(_one_line(located(path, row, _name(column), what, fix)))


def _name(column: object) -> str | None:
    """A column name of the user's file for a message: non-printable characters escaped, at
    most :data:`errors.MAX_SHOWN` characters and its length beyond (a 1 MB header cell gives
    no 1 MB line)."""
    return None if column is None else shortened(column)


def _show(cell: object, limit: int = 40) -> str:
    """A cell as the user typed it, quoted, shortened (with its length said), non-printable
    characters escaped: one line (:func:`errors.quoted`)."""
    return quoted(cell, limit)


def _rows_text(rows: np.ndarray, limit: int = 10) -> str:
    shown = ", ".join(str(int(r)) for r in rows[:limit])
    return shown if len(rows) <= limit else f"{shown}, ... ({len(rows)} in all)"


# --------------------------------------------------------------------------------------------
# CSV text -> header, cells, file rows
# --------------------------------------------------------------------------------------------
def _parse_csv_text(text: str, path: str | None) -> tuple[list[str], list[list[str]], list[int]]:
    """Split CSV text into the header, the data records and each record's file line.

    Blank lines and lines starting with ``#`` are skipped but counted, so the returned line
    numbers are those an editor shows (header = 1 when it is the first line). The delimiter is
    ``,`` unless the header has none and has ``;`` or a tab.
    """
    lines = io.StringIO(text, newline="")
    first = ""
    for raw_line in io.StringIO(text, newline=""):
        if raw_line.strip() and not raw_line.lstrip().startswith("#"):
            first = raw_line
            break
    delimiter = ","
    if "," not in first:
        if "\t" in first:
            delimiter = "\t"
        elif ";" in first:
            delimiter = ";"
    reader = csv.reader(lines, delimiter=delimiter, skipinitialspace=True)
    header: list[str] | None = None
    header_line = 1
    records: list[list[str]] = []
    record_lines: list[int] = []
    previous_end = 0
    while True:
        try:
            record = next(reader)
        except StopIteration:
            break
        except csv.Error as err:
            if "field limit" in str(err):  # (Python's words: "field larger than field limit")
                _fail(
                    path, previous_end + 1, None,
                    f"a field longer than {csv.field_size_limit()} characters (a quote not "
                    "closed, or not a session file?)",
                    "close the quote; a session cell is a number, a time or a short name",
                )  # fmt: skip
            _fail(
                path,
                reader.line_num,
                None,
                f"the CSV cannot be parsed ({printable(err)})",
                "check the quotes on this line; save the file as plain comma-separated text",
            )
        start = previous_end + 1
        previous_end = reader.line_num
        if not record or all(not f.strip() for f in record) or record[0].lstrip().startswith("#"):
            continue
        if header is None:
            header = [f.strip() for f in record]
            header_line = start
            continue
        records.append([f.strip() for f in record])
        record_lines.append(start)
    if header is None:
        what = "the file is empty" if not text else "the file has only blank or comment lines"
        _fail(path, 1, None, what, "a session file needs a header line and rows")
    for j, name in enumerate(header):
        if not name:
            _fail(
                path,
                header_line,
                None,
                f"header field {j + 1} has no name",
                "name every column (or remove the stray delimiter)",
            )
    seen: dict[str, int] = {}
    for j, name in enumerate(header):
        if name in seen:
            _fail(
                path,
                header_line,
                name,
                f"column named twice (fields {seen[name] + 1} and {j + 1})",
                "rename or remove one of them",
            )
        seen[name] = j
    for rec, line in zip(records, record_lines, strict=True):
        if len(rec) != len(header):
            spread = [f for f in rec if "\n" in f or "\r" in f]
            quote = (
                f" (a quoted field runs over {spread[0].count(chr(10)) + 1} lines: a quote not "
                "closed?)"
                if spread
                else ""
            )
            _fail(
                path,
                line,
                None,
                f"the row has {len(rec)} fields, the header has {len(header)}{quote}",
                "give every row one value per column" + ("; close the quote" if spread else ""),
            )
    if not records:
        _fail(
            path,
            header_line + 1,
            None,
            "the file has a header but no sightings",
            "add one row per sighting below the header",
        )
    return header, records, record_lines


def read_session(
    path: str | os.PathLike,
    *,
    sort: bool = False,
    progress: Callable | None = None,
    digest: bool = False,
) -> Session:
    """Read and validate a session CSV file (columns: ``docs/conventions.md``).

    Angles in the file are degrees (arcseconds for sigmas); the returned :class:`Session` holds
    radians, azimuths and heading wrapped to [0, 2 pi). Row numbers are the file's lines as an
    editor shows them (header = 1). Blank lines and lines starting with ``#`` are skipped.

    ``sort``: sort the sightings by time instead of refusing a file whose times do not
    increase. Problems that do not stop the reading (exact duplicate rows dropped, sorting,
    columns that look like radians, a doubtful binary star, ...) are collected, one line each,
    in ``Session.warnings``; nothing is sent through :mod:`warnings`.

    ``progress``: optional ``progress(stage, done, total)`` callback (``compare``'s display):
    called as the file is parsed, checked and its star places computed.

    ``digest``: set ``Session.sha256`` to the SHA-256 of the bytes the sightings are read from
    (what a calibration records; about 1 s per 100 MB, so only when asked).

    Raises :class:`InputError` with one line ``FILE:ROW:COLUMN: what is wrong; what to do``.
    """
    note = progress if progress is not None else _no_progress
    path_str = os.fspath(path)
    stdio.check_input_file(path_str, "session")
    try:
        raw = _mapped(path_str)
    except FileNotFoundError:
        _fail(path_str, None, None, "no such file", "check the path")
    except IsADirectoryError:
        _fail(path_str, None, None, "this is a directory", "give the session CSV file")
    except OSError as err:
        _fail(path_str, None, None, f"cannot read the file ({err.strerror})", "check the path")

    sha = hashlib.sha256(raw).hexdigest() if digest else None  # of the bytes read
    scan = _scan(raw)
    check_rows(scan.newlines, path_str)  # before the rows are split into cells
    text = None
    if not scan.ascii:  # ASCII is UTF-8; anything else is checked before pandas sees it
        text = _decoded(raw, path_str)
    note("parsing", 0, 0)
    fast = _fast_table(raw, scan)
    if fast is not None:
        note("checking", 0, 0)
        try:
            return _hashed(session_from_frame(fast, path=path_str, sort=sort, progress=progress),
                           sha)  # fmt: skip
        except InputError:
            pass  # the careful reader below says exactly which cell, as the user typed it
        del fast
    note("parsing (careful reader)", 0, 0)
    text = _decoded(raw, path_str) if text is None else text
    return _hashed(_read_careful(text, path_str, sort, progress), sha)


def _hashed(session: Session, sha256: str | None) -> Session:
    session.sha256 = sha256
    return session


def _mapped(path: str) -> mmap.mmap | bytes:
    """The file's bytes, memory-mapped (read only, nothing copied: the pages come from the
    operating system's cache as they are read; a copy of 200 MB costs ~0.3 s on a loaded
    machine), or read as bytes where it cannot be mapped (an empty file); standard input's
    bytes for ``<stdin>`` (:mod:`inscal_fg.stdio`)."""

    if stdio.is_stdin(path):
        return stdio.data()
    with open(path, "rb") as fh:
        try:
            return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except (ValueError, OSError):  # empty, or not a regular file
            return fh.read()


@dataclass(frozen=True)
class _ByteScan:
    """What :func:`read_session` needs to know of the whole byte string before parsing."""

    newlines: int
    ascii: bool
    quote: bool
    nul: bool
    lone_cr: bool  # a CR not followed by LF: a line end for the csv module, not for the parsers


_SCAN_STEP = 1 << 22


def _scan(raw: mmap.mmap | bytes) -> _ByteScan:
    """:class:`_ByteScan` of ``raw``: bytes methods (memchr-fast), over 4 MiB slices of a
    mapped file (each slice copied into the same reused memory)."""
    if isinstance(raw, bytes):
        cr = b"\r" in raw
        return _ByteScan(
            raw.count(b"\n"), raw.isascii(), b'"' in raw, b"\x00" in raw,
            cr and raw.count(b"\r") != raw.count(b"\r\n"),
        )  # fmt: skip
    newlines, ascii_, quote, nul, crs, crlfs = 0, True, False, False, 0, 0
    for a in range(0, len(raw), _SCAN_STEP):
        # one byte more, for a CR LF across two slices (looked at twice where harmless)
        piece = raw[a : a + _SCAN_STEP + 1]
        newlines += piece.count(b"\n", 0, _SCAN_STEP)
        ascii_ = ascii_ and piece.isascii()
        quote = quote or b'"' in piece
        nul = nul or b"\x00" in piece
        if b"\r" in piece:
            crs += piece.count(b"\r", 0, _SCAN_STEP)
            crlfs += piece.count(b"\r\n")
    return _ByteScan(newlines, ascii_, quote, nul, crs != crlfs)


def _count(raw: mmap.mmap | bytes, sub: bytes, start: int = 0) -> int:
    """``raw.count(sub, start)`` of a one-byte ``sub``, for a mapped file too."""
    if isinstance(raw, bytes):
        return raw.count(sub, start)
    return sum(raw[a : a + _SCAN_STEP].count(sub) for a in range(start, len(raw), _SCAN_STEP))


def _no_progress(stage: str, done: int, total: int) -> None:
    return None


_SAVE_AS_CSV = "save the session as a UTF-8 (or ASCII) CSV text file"
_BOMS = (  # UTF-32 first: its little-endian mark begins with UTF-16's
    (b"\xff\xfe\x00\x00", "UTF-32"),
    (b"\x00\x00\xfe\xff", "UTF-32"),
    (b"\xff\xfe", "UTF-16"),
    (b"\xfe\xff", "UTF-16"),
)
_SIGNATURES = (  # (first bytes, what the file is, what to do)
    (b"\x1f\x8b", "a gzip-compressed file", "decompress it (gunzip) and give the CSV inside"),
    (b"PK\x03\x04", "a ZIP archive (an .xlsx or .ods spreadsheet, or a .zip)",
     "export the sheet as CSV UTF-8 from the spreadsheet, or unzip the CSV"),
    (b"PK\x05\x06", "an empty ZIP archive", "export the sheet as CSV UTF-8"),
    (b"\xd0\xcf\x11\xe0\xa1\xb1\x1a\xe1", "an Office document (an old .xls spreadsheet?)",
     "export the sheet as CSV UTF-8 from the spreadsheet"),
    (b"\xfd7zXZ\x00", "an xz-compressed file", "decompress it (unxz) and give the CSV inside"),
    (b"\x28\xb5\x2f\xfd", "a zstd-compressed file", "decompress it (unzstd) and give the CSV"),
    (b"7z\xbc\xaf\x27\x1c", "a 7-Zip archive", "extract the CSV and give it"),
    (b"%PDF-", "a PDF document", "give the session CSV itself"),
    (b"SQLite format 3\x00", "an SQLite database", "export the table as CSV"),
    (b"\x89HDF\r\n\x1a\n", "an HDF5 file", "write the table as CSV"),
)  # fmt: skip


def _decoded(raw: mmap.mmap | bytes, path: str) -> str:
    """The file's text: UTF-8 (a byte-order mark dropped). A file that is not text (compressed,
    an archive, a spreadsheet, ...), UTF-16 or UTF-32 (with or without a byte-order mark), a
    NUL byte, or bytes that are not UTF-8 (Latin-1, say): a one-line :class:`InputError`
    naming the line (and column) and what the file looks like, the bytes shown escaped."""
    raw = raw if isinstance(raw, bytes) else raw[:]
    _refuse_non_text(raw, path)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        _not_utf8(raw, err, path)


def _line_of(raw: bytes, pos: int) -> int:
    """The editor line (1-based) of byte ``pos``: line ends LF, CR LF or a lone CR."""
    crs = raw.count(b"\r", 0, pos)
    return raw.count(b"\n", 0, pos) + crs - (raw.count(b"\r\n", 0, pos) if crs else 0) + 1


def _refuse_non_text(raw: bytes, path: str) -> None:
    """Raise for the byte strings no CSV text begins or holds (see :func:`_decoded`)."""
    for mark, enc in _BOMS:
        if raw.startswith(mark):
            _fail(
                path, 1, None,
                f"the file is {enc} text (byte-order mark {mark.hex(' ').upper()}), not UTF-8",
                f"{_SAVE_AS_CSV} (in a spreadsheet: CSV UTF-8; iconv -f {enc} -t UTF-8)",
            )  # fmt: skip
    for magic, what, fix in _SIGNATURES:
        if raw.startswith(magic):
            _fail(path, 1, None, f"the file is {what}, not a CSV text", fix)
    nul = raw.find(b"\x00")
    if nul < 0:
        return
    head = raw[: min(len(raw), 4096) // 4 * 4] or raw
    if head.count(b"\x00") == len(head):
        _fail(
            path, None, None,
            f"the file holds only NUL bytes ({len(raw)} bytes of 0x00), not CSV text (a disk, "
            "copy or logger failure?)",
            "give the session file as the logger wrote it",
        )  # fmt: skip
    enc = _wide_encoding(head)
    if enc is not None:
        _fail(
            path, 1, None,
            f"the file looks like {enc} text without a byte-order mark (NUL bytes between the "
            "letters), not UTF-8",
            f"{_SAVE_AS_CSV} (in a spreadsheet: CSV UTF-8; iconv -f {enc} -t UTF-8)",
        )  # fmt: skip
    line, column, cell, where = _cell_at(raw, nul)
    _fail(
        path, line, column,
        f"a NUL byte (0x00, byte {nul + 1} of the file) {where} '{shortened(cell)}': this is "
        "not CSV text (a file cut or damaged in copying?)",
        f"remove the NUL bytes; {_SAVE_AS_CSV}",
    )  # fmt: skip


def _wide_encoding(head: bytes) -> str | None:
    """``"UTF-16LE"``, ``"UTF-16BE"``, ``"UTF-32LE"`` or ``"UTF-32BE"`` where the NUL bytes of
    ``head`` (a multiple of 4 bytes) fall where that encoding of mostly ASCII text puts them
    (the high bytes of each character), else None."""
    if len(head) < 4:
        return None
    share = [head[k::4].count(0) / len(head[k::4]) for k in range(4)]
    hi, lo = 0.7, 0.3
    if min(share[1:]) > hi and share[0] < lo:
        return "UTF-32LE"
    if min(share[:3]) > hi and share[3] < lo:
        return "UTF-32BE"
    if min(share[1], share[3]) > hi and max(share[0], share[2]) < lo:
        return "UTF-16LE"
    if min(share[0], share[2]) > hi and max(share[1], share[3]) < lo:
        return "UTF-16BE"
    return None


def _cell_at(raw: bytes, pos: int) -> tuple[int, str | None, str, str]:
    """Where byte ``pos`` of a file that cannot be decoded lies, for a message: (its editor
    line, the header's name of its column or None, the cell's text with bytes that are not
    UTF-8 escaped (``V\\xe9ga``), ``"in"`` or ``"in the header's field K"``)."""
    line_start = max(raw.rfind(b"\n", 0, pos), raw.rfind(b"\r", 0, pos)) + 1
    line_end = raw.find(b"\n", pos)
    line_end = len(raw) if line_end < 0 else line_end
    cr = raw.find(b"\r", pos, line_end)
    line_end = cr if cr >= 0 else line_end
    line_text = raw[line_start:line_end].decode("utf-8", errors="backslashreplace")
    before = raw[line_start:pos].decode("utf-8", errors="backslashreplace")
    header_at = _first_record_line(raw)
    header_bytes = raw[header_at[0] : header_at[1]].removeprefix(b"\xef\xbb\xbf")
    header_text = header_bytes.decode("utf-8", errors="backslashreplace")
    delimiter = "," if "," in header_text else "\t" if "\t" in header_text else ";"
    delimiter = delimiter if delimiter in header_text else ","
    fields = next(csv.reader([line_text], delimiter=delimiter), [""])
    k = max(len(next(csv.reader([before], delimiter=delimiter), [""])) - 1, 0)
    cell = fields[k].strip() if k < len(fields) else line_text
    if line_start == header_at[0]:
        return _line_of(raw, pos), None, cell, f"in the header's field {k + 1}"
    names = next(csv.reader([header_text], delimiter=delimiter), [])
    return _line_of(raw, pos), names[k].strip() if k < len(names) else None, cell, "in"


def _not_utf8(raw: bytes, err: UnicodeDecodeError, path: str) -> NoReturn:
    """The one-line error for bytes that are not UTF-8: the line, the column (the header's name
    of the field holding them), the cell with the bytes escaped (``'V\\xe9ga'``)."""
    pos = err.start
    bad = "".join(f"\\x{b:02x}" for b in raw[pos : min(err.end, pos + 4)])
    line, column, cell, where = _cell_at(raw, pos)
    follower = raw[pos + 1] if pos + 1 < len(raw) else 0
    latin = not 0x80 <= follower <= 0xBF  # a lone byte above 0x7f: one Latin-1 letter
    _fail(
        path, line, column,
        f"byte {bad} (byte {pos + 1} of the file) {where} '{shortened(cell)}' is not UTF-8"
        + (": the file looks like Latin-1 or Windows-1252 text" if latin else ""),
        _SAVE_AS_CSV + (" (in a spreadsheet: CSV UTF-8; iconv -f LATIN1 -t UTF-8)"
                        if latin else ""),
    )  # fmt: skip


def _first_record_line(raw: bytes) -> tuple[int, int]:
    """(start, end) of the first line that is not blank or a ``#`` comment (the header)."""
    start = 0
    while start < len(raw):
        end = raw.find(b"\n", start)
        end = len(raw) if end < 0 else end
        cr = raw.find(b"\r", start, end)  # (searched up to the LF only: no rescan of the file)
        end = cr if cr >= 0 else end
        text = raw[start:end].strip()
        if text and not text.startswith(b"#") and text != b"\xef\xbb\xbf":
            return start, end
        start = end + 1
    return 0, 0


def _read_careful(text: str, path: str, sort: bool, progress: Callable | None = None) -> Session:
    """The reference reader: Python's csv module, every cell kept as the text it was, each
    record's editor line counted (blank and comment lines, quoted line breaks)."""
    header, records, lines = _parse_csv_text(text, path)
    frame = pd.DataFrame(records, columns=header, dtype=object)
    rows = np.asarray(lines)
    return session_from_frame(frame, path=path, sort=sort, rows=rows, progress=progress)


def _round_trip() -> dict[str, str]:
    """pandas 3 parses floats correctly rounded by default (and deprecates the option); pandas 2
    needs ``round_trip`` for the numbers Python's ``float`` gives."""
    return {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}


_PLAIN_FIRST_BYTE = np.ones(256, dtype=bool)
_PLAIN_FIRST_BYTE[list(b"\n\r\t #")] = False
_NUMERIC_COLUMNS = frozenset(KNOWN_COLUMNS) - {"utc", "star", "pass_id"}


def _fast_table(raw: mmap.mmap | bytes, scan: _ByteScan | None = None) -> pd.DataFrame | None:
    """A plain session file through pyarrow's CSV reader (else pandas' C parser), or None
    where the careful reader is needed.

    Plain: UTF-8 (checked by the caller), the header on line 1, no quotes, no NUL, no blank or
    comment lines, line ends LF or CRLF, every line with the header's number of fields, named
    and distinct header fields, at least one row. Then every record is the next editor line
    (rows 2, 3, ...), which is what :func:`session_from_frame` assumes by default. These
    checks are searches and counts over the whole byte string, not row by row, and most of
    them are left to pyarrow's parser where it refuses the file itself (see
    :func:`_arrow_table`): the byte string is scanned by Python only for a quote, a NUL, a
    lone CR and the header (``scan``: :func:`_scan` of ``raw`` when the caller has it).
    The interpreted numeric columns are parsed as floats (correctly rounded, the same numbers
    as Python's ``float``); every other column is kept as text, stripped as the careful reader
    strips it, so the validation that follows is the same.
    A cell that cannot be read as a number leaves its column as text, and any problem the
    validation finds sends the file to the careful reader, which reports it.
    """
    scan = _scan(raw) if scan is None else scan
    start = 3 if raw[:3] == b"\xef\xbb\xbf" else 0
    body = memoryview(raw)[start:]
    if not body or scan.quote or scan.nul:
        return None
    if scan.lone_cr:
        return None  # a lone CR ends a line for the csv module
    if not _PLAIN_FIRST_BYTE[raw[start]]:
        return None  # the file starts with a blank, comment or indented line
    end = raw.find(b"\n", start)
    if end < 0:
        return None  # a header and no rows
    first = raw[start:end].decode("utf-8").rstrip("\r")
    delimiter = ","
    if "," not in first:
        delimiter = "\t" if "\t" in first else ";" if ";" in first else ","
    header = [f.strip() for f in first.split(delimiter)]
    if any(not h for h in header) or len(set(header)) != len(header):
        return None
    lines = scan.newlines + (0 if raw[-1:] == b"\n" else 1)
    records = lines - 1
    if records < 1:
        return None
    numeric = [h for h in header if h in _NUMERIC_COLUMNS]
    frame = _arrow_table(body, delimiter, header, numeric)
    if frame is not None and len(frame) == records and not _comment_lines(frame, header):
        return frame
    del frame
    return _pandas_table(raw, start, end, delimiter, header, numeric, lines)


def _comment_lines(frame: pd.DataFrame, header: list[str]) -> bool:
    """Whether a record of a table pyarrow read is a line the careful reader skips.

    pyarrow refuses a line whose field count is not the header's (an empty line is one field),
    so a blank line reaches the table only as a row of empty cells, which a numeric column
    refuses (no null values): it cannot be there when one column is numeric. A comment line
    (first field ``#...`` after spaces) is one record; a numeric first column refuses it, a
    text first column is looked at (stripped already)."""
    if not any(pd.api.types.is_float_dtype(frame[h].dtype) for h in header):
        return True  # cannot tell: pandas' path looks at every line (no session has only text)
    column = frame[header[0]]
    if pd.api.types.is_float_dtype(column.dtype):
        return False
    return bool(column.str.startswith("#").any())


def _pandas_table(
    raw: mmap.mmap | bytes,
    start: int,
    end: int,
    delimiter: str,
    header: list[str],
    numeric: list[str],
    lines: int,
) -> pd.DataFrame | None:
    """A plain file that pyarrow refused, through pandas' C parser (a cell that is not a
    number, say, which pandas keeps as text for the validation to name), after the checks
    that pyarrow made and pandas does not make: no blank, comment or indented line, every line
    with the header's number of fields."""
    data = np.frombuffer(memoryview(raw)[start:], dtype=np.uint8)
    heads = np.flatnonzero(data[:-1] == 10) + 1  # where each line after the first starts
    if not _PLAIN_FIRST_BYTE[data[heads]].all():
        return None  # a blank, comment or indented line
    del data, heads
    records = lines - 1
    # every line has the header's fields: the first row exactly (pandas would take a row one
    # field longer as an index), no row more (pandas refuses those), and the total count of
    # delimiters that of exact rows, so no row fewer either
    second = raw.find(b"\n", end + 1)
    row_one = raw[end + 1 : second if second >= 0 else len(raw)]
    sep = delimiter.encode()
    if row_one.count(sep) != len(header) - 1:
        return None
    if _count(raw, sep, start) != lines * (len(header) - 1):
        return None
    try:
        frame = pd.read_csv(
            io.BytesIO(raw),
            sep=delimiter,
            header=0,
            names=header,
            encoding="utf-8-sig",
            engine="c",
            skipinitialspace=True,
            na_filter=False,  # an empty cell stays text: the validation names it
            **_round_trip(),
            quoting=csv.QUOTE_NONE,
            dtype={h: str for h in header if h not in numeric},
            skip_blank_lines=False,
            low_memory=False,
        )
    except (ValueError, OverflowError, UnicodeDecodeError, pd.errors.ParserError):
        return None
    if len(frame) != records:
        return None
    return _strip_texts(frame, header, numeric)


def _strip_texts(frame: pd.DataFrame, header: list[str], numeric: list[str]) -> pd.DataFrame:
    """Text kept as the careful reader keeps it: stripped (pandas' ``str.strip`` of a text
    column, pyarrow's ``utf8_trim_whitespace``, trims the characters Python's ``str.strip``
    trims: tests/test_session.py checks every code point)."""
    for h in header:
        if h not in numeric and _may_need_strip(frame[h]):
            frame[h] = frame[h].str.strip()
    return frame


def _arrow_table(
    body: memoryview, delimiter: str, header: list[str], numeric: list[str]
) -> pd.DataFrame | None:
    """A file without quotes or NUL through pyarrow's CSV reader (multi-threaded; measured
    1.7 s against pandas' C parser's 2.6 s on 10^6 rows of the simulator's 17-digit floats,
    ``benchmarks/star_sessions.py``), or None when pyarrow is not there or refuses the file
    or a cell; then pandas' C parser decides, as before.

    pyarrow refuses any line whose field count is not the header's (an empty line has one
    field). The numeric columns must parse as decimal floats (spaces around them dropped, as
    ``float()`` drops them), with no empty cell (no null values at all); anything else is left
    to pandas' parser and the validation. pyarrow parses decimal text correctly rounded (the
    same doubles as Python's ``float``: tests/test_session.py checks the bits on hard cases
    and a large random sample).
    The other columns are kept as text (pandas' string dtype on pyarrow's arrays, not
    Python objects), stripped.
    """
    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv
    except ImportError:  # pragma: no cover - pyarrow is a dependency
        return None
    try:
        table = pacsv.read_csv(
            pa.py_buffer(body),
            read_options=pacsv.ReadOptions(skip_rows=1, column_names=header, encoding="utf8"),
            parse_options=pacsv.ParseOptions(
                delimiter=delimiter,
                quote_char=False,
                double_quote=False,
                escape_char=False,
                newlines_in_values=False,
                ignore_empty_lines=False,
            ),
            convert_options=pacsv.ConvertOptions(
                column_types={h: pa.float64() if h in numeric else pa.string() for h in header},
                null_values=[],
                true_values=[],
                false_values=[],
                strings_can_be_null=False,
                quoted_strings_can_be_null=False,
                check_utf8=True,
            ),
        )
        table = _arrow_stripped(table, header, numeric)
        frame = table.to_pandas(types_mapper=_arrow_text_dtype, split_blocks=True)
    except (pa.ArrowException, ValueError, TypeError, OverflowError, MemoryError):
        return None
    if list(frame.columns) != header:
        return None
    dtypes = frame.dtypes.tolist()  # (once: a frame of 10,000 columns is slow to index)
    for h, dtype in zip(header, dtypes, strict=True):  # text columns: pandas' string dtype
        if h not in numeric and not isinstance(dtype, pd.StringDtype):
            frame[h] = frame[h].astype(pd.StringDtype(na_value=np.nan))
    return frame


def _arrow_stripped(table, header: list[str], numeric: list[str]):
    """pyarrow's table with its text columns stripped as :func:`_strip_texts` strips them
    (``utf8_trim_whitespace``, only where :func:`_may_need_strip`), on pyarrow's arrays before
    pandas sees them: no pandas column looked up per column (10,000 columns: ~1 s less)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    columns = table.columns
    changed = False
    for i, h in enumerate(header):
        if h not in numeric and _may_need_strip(columns[i]):
            columns[i] = pc.utf8_trim_whitespace(columns[i])
            changed = True
    return pa.table(columns, names=header) if changed else table


def _arrow_text_dtype(arrow_type):
    """pandas' string dtype on pyarrow's own arrays for a text column (no Python objects)."""
    import pyarrow as pa

    if arrow_type in (pa.string(), pa.large_string()):
        return pd.StringDtype("pyarrow", na_value=np.nan)
    return None


# --------------------------------------------------------------------------------------------
# Cell conversion
# --------------------------------------------------------------------------------------------
def _unit_of(column: str) -> str:
    for suffix, unit in (
        ("_deg", "degrees"),
        ("_arcsec", "arcseconds"),
        ("_masyr", "mas/yr"),
        ("_mas", "mas"),
        ("_s", "seconds"),
        ("_m", "metres"),
        ("_hpa", "hPa"),
        ("_c", "degrees Celsius"),
        ("_um", "micrometres"),
    ):
        if column.endswith(suffix):
            return unit
    return "the column's unit"


class _Cells:
    """The rows of a session table and where they came from, for located messages."""

    def __init__(self, frame: pd.DataFrame, path: str | None, rows: np.ndarray):
        self.frame = frame
        self.path = path
        self.rows = rows

    def fail(self, i: int | None, column: str | None, what: str, fix: str) -> NoReturn:
        _fail(self.path, None if i is None else int(self.rows[i]), column, what, fix)

    def numbers(self, column: str) -> np.ndarray:
        """The column as finite floats; the first empty, non-numeric, NaN or inf cell fails."""
        series = self.frame[column]
        values: np.ndarray | None = None
        if series.dtype == np.float64:  # (the fast reader's columns: NaN is NaN, no copy)
            values = series.to_numpy()
        elif pd.api.types.is_numeric_dtype(series.dtype) and not pd.api.types.is_bool_dtype(
            series.dtype
        ):
            try:
                values = series.to_numpy(dtype=float, na_value=np.nan)
            except (TypeError, ValueError):
                values = None
        if values is None:
            cells = series.tolist()
            if all(isinstance(c, str) and "_" not in c and c.isascii() for c in cells):
                try:  # fast path: numpy parses the whole column like float() would
                    values = np.array(cells, dtype=float)
                except (TypeError, ValueError, OverflowError):
                    values = None
            if values is None:
                values = np.array([_as_float(c) for c in cells], dtype=float)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            i = int(bad[0])
            cell = series.iloc[i]
            text = "" if cell is None else str(cell).strip()
            unit = _unit_of(column)
            if text == "" or (not isinstance(cell, str) and pd.isna(cell)):
                what = "empty value"
            elif np.isnan(values[i]):
                what = f"{_show(text)} is not a number" if text.lower() != "nan" else "NaN value"
            else:
                what = f"infinite value {_show(text)}"
            more = f" ({bad.size} such cells in this column)" if bad.size > 1 else ""
            self.fail(i, column, what + more, f"write a finite number in {unit}")
        return values

    def texts(self, column: str, *, allow_empty: bool = False) -> np.ndarray:
        """The column as stripped text (object array); missing cells are empty."""
        codes, uniques = self.coded(column, allow_empty=allow_empty)
        return uniques[codes]

    def coded(self, column: str, *, allow_empty: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The column as stripped text, ``uniques[codes]`` (object array of the distinct texts
        in order of first appearance, integer codes): a log repeats its few star names and
        pass labels, so each distinct text is handled once. The first empty cell fails unless
        ``allow_empty``."""
        arrow = _arrow_texts(self.frame[column])
        if arrow is not None:
            encoded = arrow.dictionary_encode()
            codes = encoded.indices.to_numpy(zero_copy_only=False).astype(np.intp)
            uniques = np.array(encoded.dictionary.to_pylist(), dtype=object)
        else:
            codes, uniques = pd.factorize(_stripped(self.frame[column]).to_numpy(dtype=object))
            uniques = np.asarray(uniques, dtype=object)
        if not allow_empty:
            empty = np.flatnonzero(uniques == "")
            if empty.size:
                first = int(np.flatnonzero(codes == empty[0])[0])
                self.fail(first, column, "empty value", "fill in every row of this column")
        return codes, uniques

    def in_range(self, column: str, values: np.ndarray, lo: float, hi: float, fix: str) -> None:
        bad = np.flatnonzero((values < lo) | (values > hi))
        if bad.size:
            i = int(bad[0])
            more = f" ({bad.size} rows)" if bad.size > 1 else ""
            self.fail(i, column, f"{values[i]:g} is outside [{lo:g}, {hi:g}]{more}", fix)


def _stripped(series: pd.Series) -> pd.Series:
    """:func:`_text` of every cell: at once for a text column (the fast reader's, pandas'
    string dtype, which it keeps: pyarrow's ``utf8_trim_whitespace`` trims the characters
    ``str.strip`` trims), cell by cell for a column of mixed objects (object dtype)."""
    if isinstance(series.dtype, pd.StringDtype):
        if series.hasnans:
            series = series.fillna("")
        return series.str.strip() if _may_need_strip(series) else series
    return pd.Series([_text(c) for c in series.tolist()], index=series.index, dtype=object)


def _chunks(series: pd.Series):
    """The pyarrow arrays under a text column of pandas' string dtype (no copy), or None."""
    try:
        import pyarrow as pa

        arrow = series.array.__arrow_array__()
    except (ImportError, AttributeError, TypeError):
        return None
    return arrow if isinstance(arrow, pa.ChunkedArray) else pa.chunked_array([arrow])


_SPACES = [chr(c) for c in range(0x3001) if chr(c).isspace()]
"""The characters ``str.strip`` trims (none lies above U+3000: tests check every code point)."""
_SPACE_FIRST_BYTE = np.zeros(256, dtype=bool)
_SPACE_FIRST_BYTE[[ch.encode()[0] for ch in _SPACES]] = True
_SPACE_LAST_BYTE = np.zeros(256, dtype=bool)
_SPACE_LAST_BYTE[[ch.encode()[-1] for ch in _SPACES]] = True


def _may_need_strip(series) -> bool:
    """False when no cell of a text column begins or ends with a byte that begins or ends the
    UTF-8 of a character ``str.strip`` trims: then stripping changes nothing, and the column
    is not copied to find that out (the first and last byte of each cell, read from pyarrow's
    buffers). True when not sure."""
    spans = _cell_spans(series)
    if spans is None:
        return True
    for data, start, end in spans:
        full = end > start  # (an empty cell has no bytes)
        if (
            _SPACE_FIRST_BYTE[data[start[full]]].any()
            or _SPACE_LAST_BYTE[data[end[full] - 1]].any()
        ):
            return True
    return False


def _cell_spans(series) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    """A text column of pandas' string dtype on pyarrow as its bytes, without copying: for each
    of pyarrow's chunks, (the chunk's UTF-8 bytes, where each cell starts, where it ends); a
    missing cell may hold any bytes. None when the column is not on pyarrow strings.
    ``series`` may be pyarrow's chunked array itself (:func:`_arrow_stripped`)."""
    try:
        import pyarrow as pa
    except ImportError:  # pragma: no cover - pyarrow is a dependency
        return None
    chunks = series if isinstance(series, pa.ChunkedArray) else _chunks(series)
    if chunks is None:
        return None

    out = []
    for chunk in chunks.chunks:
        if len(chunk) == 0:
            continue
        if chunk.type == pa.string():
            wide = np.int32
        elif chunk.type == pa.large_string():
            wide = np.int64
        else:
            return None
        _, offsets_buf, data_buf = chunk.buffers()
        offsets = np.frombuffer(offsets_buf, dtype=wide)[
            chunk.offset : chunk.offset + len(chunk) + 1
        ]
        data = np.zeros(1, np.uint8) if data_buf is None else np.frombuffer(data_buf, np.uint8)
        out.append((data, offsets[:-1], offsets[1:]))
    return out


def _text(cell: object) -> str:
    """A cell as stripped text; missing values (None, NaN, NaT) are empty."""
    if isinstance(cell, str):
        return cell.strip()
    if cell is None or (np.ndim(cell) == 0 and pd.isna(cell)):
        return ""
    return str(cell).strip()


def _as_float(cell: object) -> float:
    """float of a cell, NaN when it is not a number (never raises)."""
    if cell is None:
        return np.nan
    if isinstance(cell, bool | np.bool_):
        return np.nan
    if isinstance(cell, int | float | np.integer | np.floating):
        try:
            return float(cell)
        except (OverflowError, ValueError):
            return np.nan
    text = str(cell).strip()
    if not text or "_" in text or not text.isascii():
        return np.nan  # float() accepts "1_0" and other scripts' digits; a session file should not
    try:
        return float(text)
    except (ValueError, OverflowError):
        return np.nan


def _parse_utc(cells: _Cells) -> np.ndarray:
    """The ``utc`` column as datetime64[ns] (UTC, no zone); the first bad cell fails."""
    series = cells.frame["utc"]
    if pd.api.types.is_datetime64_any_dtype(series.dtype):
        parsed = pd.to_datetime(series, utc=True)
    else:
        stripped = _stripped(series)  # (pandas' string dtype stays on pyarrow: no objects)
        texts = None
        empty = np.flatnonzero((stripped == "").to_numpy())
        if empty.size:
            cells.fail(int(empty[0]), "utc", "empty value", "fill in every row of this column")
        # the year as written: pandas' nanosecond times wrap outside 1677-2262 silently
        if not _years_in_range(stripped):
            years = pd.to_numeric(_extract(stripped, _YEAR), errors="coerce")
            cells.in_range(
                "utc", years.fillna(2000.0).to_numpy(dtype=float), *limits.UTC_YEARS,
                "give the UTC year",
            )  # fmt: skip
        quick = _utc_by_pyarrow(stripped)
        if quick is not None:
            return quick
        try:
            parsed = pd.to_datetime(stripped, format="ISO8601", utc=True, errors="coerce")
        except (ValueError, TypeError, OverflowError):
            texts = stripped.tolist()
            parsed = pd.Series([_parse_one_utc(t) for t in texts], dtype="datetime64[ns, UTC]")
        if parsed.isna().any():
            # a second, cell-by-cell pass tells exactly which cell is wrong
            texts = stripped.tolist() if texts is None else texts
            parsed = pd.Series([_parse_one_utc(t) for t in texts], dtype="datetime64[ns, UTC]")
    bad = np.flatnonzero(parsed.isna().to_numpy())
    if bad.size:
        i = int(bad[0])
        cell = cells.frame["utc"].iloc[i]
        if re.search(r"\d:60(\.\d*)?(Z|[+-]\d\d:?\d\d)?$", str(cell).strip()):
            cells.fail(
                i,
                "utc",
                f"{_show(cell)} is a leap second, which the time scale here cannot hold",
                "drop this sighting (or give its time as t_s)",
            )
        cells.fail(
            i, "utc", f"{_show(cell)} is not an ISO 8601 UTC time", f"write it as {_TIME_HINT}"
        )
    return parsed.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy(dtype="datetime64[ns]")


def _arrow_texts(series: pd.Series):
    """The column as one pyarrow string array of :func:`_text` of every cell (stripped as
    ``str.strip`` strips, a missing cell empty), or None where pyarrow cannot hold it."""
    try:
        import pyarrow as pa
        import pyarrow.compute as pc
    except ImportError:  # pragma: no cover - pyarrow is a dependency
        return None
    try:
        if isinstance(series.dtype, pd.StringDtype):
            arr = _chunks(series)
            if arr is None:  # pragma: no cover - pandas' string arrays speak pyarrow
                arr = pa.array(series.array)
            if arr.null_count:
                arr = pc.fill_null(arr, "")
            if _may_need_strip(series):
                arr = pc.utf8_trim_whitespace(arr)
        elif series.dtype == object:
            arr = pa.array(_stripped(series).tolist(), type=pa.large_string())
        else:
            return None
    except (pa.ArrowException, ValueError, TypeError, UnicodeError):  # e.g. a lone surrogate
        return None
    return arr.combine_chunks() if isinstance(arr, pa.ChunkedArray) else arr


def _years_in_range(stripped: pd.Series) -> bool:
    """Whether every cell of a text column (pandas' string dtype on pyarrow, no missing cell)
    begins with a four-digit year and a ``-`` and every such year lies in
    ``limits.UTC_YEARS``: then the year as written (the cell's leading integer,
    :data:`_YEAR`) is those four digits and passes :func:`_parse_utc`'s check, read at once
    from the first five bytes of each cell in pyarrow's buffers. False when not sure (then the
    check is made cell by cell, as before)."""
    spans = _cell_spans(stripped) if not stripped.hasnans else None
    if spans is None:
        return False
    low, high = limits.UTC_YEARS
    for data, start, end in spans:
        if np.any(end - start < 5):
            return False
        head = [data[start + k] for k in range(5)]
        if not all(np.all((h >= 48) & (h <= 57)) for h in head[:4]) or np.any(head[4] != 45):
            return False
        year = np.zeros(len(start), dtype=np.int64)
        for h in head[:4]:
            year = year * 10 + (h - 48)
        if year.min() < low or year.max() > high:
            return False
    return True


_ISO_DIGITS = (0, 1, 2, 3, 5, 6, 8, 9, 11, 12, 14, 15, 17, 18)
_ISO_MARKS = ((4, b"-"), (7, b"-"), (10, b"T "), (13, b":"), (16, b":"))


def _utc_by_pyarrow(stripped: pd.Series) -> np.ndarray | None:
    """The ``utc`` column as datetime64[ns] through pyarrow's ISO 8601 parser (C++, ~10x
    faster than pandas' here) when every cell is written ``YYYY-MM-DDTHH:MM:SS`` (``T`` or a
    space), with or without a fraction of 1-9 digits, and every cell or none ends in ``Z``
    (no other zone): the form a logger writes, checked byte by byte in pyarrow's buffers.
    For cells of that form both parsers give the same instant or both refuse the cell
    (2024-02-30, 24:00:00, a leap second :60): tests/test_session_fast_reader.py compares
    them. None otherwise, and where pyarrow refuses a cell: then pandas' parser decides and
    the cell by cell checks say which cell is wrong, as before. ``stripped``: the column of
    :func:`_stripped`, years already checked."""
    spans = _cell_spans(stripped) if not stripped.hasnans else None
    if spans is None:
        return None
    zulu = None
    for data, start, end in spans:
        z = data[np.maximum(end - 1, 0)] == 90  # "Z"
        if zulu is None:
            zulu = bool(z[0])
        if not np.all(z == zulu):
            return None  # some with Z, some without: pandas decides
        body = end - start - zulu
        if np.any((body < 19) | (body > 29) | (body == 20)):
            return None
        for k in _ISO_DIGITS:
            if not np.all((data[start + k] >= 48) & (data[start + k] <= 57)):
                return None
        for k, allowed in _ISO_MARKS:
            mark = data[start + k]
            if not np.all(np.logical_or.reduce([mark == b for b in allowed])):
                return None
        fraction = body > 19
        if np.any(data[start[fraction] + 19] != 46):  # "."
            return None
        for k in range(20, 29):
            more = body > k
            cells = data[start[more] + k]
            if not np.all((cells >= 48) & (cells <= 57)):
                return None
    try:
        import pyarrow as pa
        import pyarrow.compute as pc

        kind = pa.timestamp("ns", tz="UTC") if zulu else pa.timestamp("ns")
        times = pc.cast(_chunks(stripped), kind).cast(pa.int64())
    except (ImportError, ValueError, TypeError):  # refused (ArrowInvalid is a ValueError)
        return None
    ns = np.concatenate([c.to_numpy(zero_copy_only=False) for c in times.chunks])
    return ns.astype(np.int64, copy=False).view("datetime64[ns]")


def _extract(texts: pd.Series, pattern: str) -> pd.Series:
    """``texts.str.extract(pattern)`` (one group): through pyarrow's regular expressions
    (RE2, the same matches for a simple pattern such as ``_YEAR``; 10^6 times: ~0.1 s against
    ~1 s for Python's ``re`` cell by cell), else pandas' own."""
    try:
        arrow = texts.astype("string[pyarrow]")
    except (ImportError, TypeError, ValueError):  # pragma: no cover - pyarrow is a dependency
        return texts.str.extract(pattern, expand=False)
    out = arrow.str.extract(pattern, expand=False)
    return out.astype(object).where(out.notna(), np.nan)


def _parse_one_utc(text: str) -> pd.Timestamp | None:
    if not text or not text[:1].isdigit():
        return None
    try:
        ts = pd.to_datetime(text, format="ISO8601", utc=True)
    except (ValueError, TypeError, OverflowError):
        return None
    return None if pd.isna(ts) else ts


# --------------------------------------------------------------------------------------------
# The table -> Session
# --------------------------------------------------------------------------------------------
def session_from_frame(
    df: pd.DataFrame,
    path: str | None = None,
    sort: bool = False,
    *,
    rows: np.ndarray | None = None,
    progress: Callable | None = None,
) -> Session:
    """Validate a session table (file columns, degrees) and build a :class:`Session`.

    The common validation of :func:`read_session`, the simulator and other readers. ``df`` has
    the session file's columns, as text or numbers (a ``utc`` column may be datetime64).
    ``rows``: the file row of each table row, for messages; by default ``2, 3, ...`` (the rows
    the table would have as a CSV file with a header line). ``path`` names the file in
    messages. See :func:`read_session` for ``sort``, ``progress``, warnings and errors.
    """
    frame = df.copy(deep=False)  # the caller's table is never modified (copy on write)
    frame.columns = [str(c) for c in frame.columns]
    n_all = len(frame)
    rows = np.arange(2, n_all + 2) if rows is None else np.asarray(rows, dtype=int)
    if rows.shape != (n_all,):
        raise ValueError(f"rows has shape {rows.shape}, the table has {n_all} rows")
    if len(frame.columns) == 0:
        _fail(path, 1, None, "the table has no columns", "a session needs a header and rows")
    dup_names = frame.columns[frame.columns.duplicated()]
    if len(dup_names):
        _fail(path, 1, str(dup_names[0]), "column named twice", "rename or remove one of them")
    if n_all == 0:
        _fail(path, 2, None, "the file has a header but no sightings", "add one row per sighting")
    warnings_out: list[str] = []
    where = path if path is not None else "session"
    no_ins = not set(frame.columns) & set(INS_COLUMNS)
    if no_ins:  # a fixed mount: no INS, its attitude is zero (docs/conventions.md)
        rates = [c for c in RATE_COLUMNS if c in frame.columns]
        if rates:
            _fail(
                path,
                1,
                rates[0],
                "INS rate column in a session without INS attitude columns",
                "add ins_roll_deg, ins_pitch_deg and ins_heading_deg, or remove the rates",
            )
        frame = frame.assign(**dict.fromkeys(INS_COLUMNS, 0.0))
    columns = set(frame.columns)
    has_ref, has_radec, star_mode = _check_header(frame, path, where, warnings_out)
    frame, rows = _drop_repeated_rows(frame, rows, where, warnings_out)
    cells = _Cells(frame, path, rows)
    n = len(frame)
    v = _numbers(cells, columns)
    frame, rows, v, utc, t_s, cells = _times(
        frame, rows, v, cells, columns, path, where, sort, n, warnings_out
    )

    # ---- reference direction ----------------------------------------------------------
    resolve_names = star_mode and not has_radec  # else the star column is only a label
    star_names = cells.coded("star", allow_empty=not resolve_names) if "star" in columns else None
    if star_mode:
        ref_az, ref_el = _star_reference(cells, v, utc, star_names, where, warnings_out, progress)
    else:
        ref_az, ref_el = v["ref_az_deg"] * _DEG, v["ref_el_deg"] * _DEG

    theo_az = v["theo_az_deg"] * _DEG
    theo_el = v["theo_el_deg"] * _DEG
    roll, pitch, heading = (
        v[c] * _DEG for c in ("ins_roll_deg", "ins_pitch_deg", "ins_heading_deg")
    )
    _direction_checks(
        where, rows, v, theo_az, theo_el, roll, pitch, heading, ref_az, ref_el, star_mode,
        warnings_out,
    )  # fmt: skip

    # ---- the Session ------------------------------------------------------------------
    fields = set(REQUIRED_COLUMNS + TIME_COLUMNS + REF_COLUMNS + SIGMA_COLUMNS + RATE_COLUMNS) | {
        "star",
        "pass_id",
    }
    extra_cols = [c for c in frame.columns if c not in fields]
    extra = None
    if extra_cols:
        carried = {c: v[c] if c in v else _carried(frame[c]) for c in extra_cols}
        extra = pd.DataFrame(carried, index=pd.Index(rows, name="row"), copy=False)
    has_sigma = "sigma_az_arcsec" in v
    return Session(
        path=path,
        row=rows.astype(int),
        t_s=np.asarray(t_s, dtype=float),
        theo_az=wrap_2pi(theo_az),
        theo_el=theo_el,
        roll=roll,
        pitch=pitch,
        heading=wrap_2pi(heading),
        ref_az=wrap_2pi(ref_az),
        ref_el=np.asarray(ref_el, dtype=float),
        utc=utc,
        sigma_az=v["sigma_az_arcsec"] * _ARCSEC if has_sigma else None,
        sigma_el=v["sigma_el_arcsec"] * _ARCSEC if has_sigma else None,
        pass_id=_as_str(*cells.coded("pass_id", allow_empty=True))
        if "pass_id" in columns
        else None,
        star=None if star_names is None else _as_str(*star_names),
        extra=extra,
        warnings=warnings_out,
        source_format="csv",
        no_ins=no_ins,
        ins_rate=np.stack([v[c] * _DEG for c in RATE_COLUMNS], -1)
        if RATE_COLUMNS[0] in v
        else None,
    )


def _check_header(
    frame: pd.DataFrame, path: str | None, where: str, warnings_out: list[str]
) -> tuple[bool, bool, bool]:
    """The header's checks (required columns, a time, one reference: given directions, ra/dec
    or star names with a position, sigma columns in pairs) and the near-miss warnings of
    unknown columns. Returns (has_ref, has_radec, star_mode)."""
    columns = set(frame.columns)
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        also = f" (also missing: {' '.join(missing[1:])})" if len(missing) > 1 else ""
        _fail(
            path,
            1,
            missing[0],
            f"required column missing{also}{_misspelt(missing[0], frame.columns)}",
            "add it; header names are exact, angles in degrees (docs/conventions.md)",
        )
    if not columns & set(TIME_COLUMNS):
        _fail(
            path,
            1,
            "utc",
            "no time column",
            "add utc (ISO 8601) and/or t_s (seconds); every sighting needs a time",
        )
    has_ref = bool(columns & set(REF_COLUMNS))
    for a, b in (REF_COLUMNS, ("ra_deg", "dec_deg")):
        if (a in columns) != (b in columns):
            have, lack = (a, b) if a in columns else (b, a)
            _fail(
                path,
                1,
                lack,
                f"partial reference: {have} is given but {lack} is missing",
                f"give both {a} and {b}",
            )
    has_radec = "ra_deg" in columns
    for c in ("pmra_masyr", "pmdec_masyr", "parallax_mas"):
        if c in columns and not has_radec:
            _fail(
                path,
                1,
                c,
                "partial reference: proper motion or parallax without ra_deg and dec_deg",
                "give ra_deg and dec_deg with it, or remove the column",
            )
    star_mode = not has_ref and (has_radec or "star" in columns)
    if not has_ref and not star_mode:
        _fail(
            path,
            1,
            "ref_az_deg",
            "no reference direction",
            "give ref_az_deg and ref_el_deg, or the star (star, or ra_deg and dec_deg) "
            "with utc and lat_deg lon_deg height_m",
        )
    if star_mode:
        if "utc" not in columns:
            _fail(path, 1, "utc", "a star reference needs the utc time", f"add utc, {_TIME_HINT}")
        for c in ("lat_deg", "lon_deg"):
            if c not in columns:
                _fail(
                    path,
                    1,
                    c,
                    "a star reference needs the ship's position",
                    "add lat_deg and lon_deg (and height_m) of each sighting, or give "
                    "ref_az_deg and ref_el_deg",
                )
    rate_given = [c for c in RATE_COLUMNS if c in columns]
    if rate_given and len(rate_given) < len(RATE_COLUMNS):
        lack = [c for c in RATE_COLUMNS if c not in columns]
        _fail(
            path,
            1,
            lack[0],
            f"{' and '.join(rate_given)} given but {' and '.join(lack)} missing",
            "give all three INS rate columns (deg/s) or none",
        )
    for c in ("sigma_az_arcsec", "sigma_el_arcsec"):
        other = "sigma_el_arcsec" if c == "sigma_az_arcsec" else "sigma_az_arcsec"
        if c in columns and other not in columns:
            _fail(path, 1, other, f"{c} is given but {other} is missing", "give both or neither")
    unknown = [c for c in frame.columns if c not in KNOWN_COLUMNS]
    for c in unknown[:_NEAR_NAMES_TRIED]:  # (a file of 10,000 columns: not each looked up)
        near = _near_names(c, KNOWN_COLUMNS)
        if near:
            warnings_out.append(
                _one_line(
                    f"{where}:1:{_name(c)}: not a session column{near}; carried through unused"
                )
            )

    return has_ref, has_radec, star_mode


def _drop_repeated_rows(
    frame: pd.DataFrame, rows: np.ndarray, where: str, warnings_out: list[str]
) -> tuple[pd.DataFrame, np.ndarray]:
    """The table without the rows that repeat an earlier row exactly (said in a warning)."""
    n_all = len(frame)
    keys = frame.set_axis(range(frame.shape[1]), axis=1)  # exact duplicates: the same cells
    try:
        keep = ~_duplicated_rows(frame)
    except TypeError:  # unhashable cells: compare their text
        keys = keys.astype(str)
        keep = ~keys.duplicated(keep="first").to_numpy()
    if not keep.all():
        group = keys.groupby(list(keys.columns), sort=False, dropna=False).ngroup().to_numpy()
        _, first_of_group = np.unique(group, return_index=True)
        first = first_of_group[group]  # np.unique sorts the group ids 0, 1, ...
        dup = np.flatnonzero(first != np.arange(n_all))
        warnings_out.append(
            f"{where}: rows {_rows_text(rows[dup])} repeat rows {_rows_text(rows[first[dup]])} "
            "exactly; dropped (a logging glitch?)"
        )
        frame = frame.iloc[np.flatnonzero(keep)].reset_index(drop=True)
        rows = rows[keep]
    return frame, rows


def _numbers(cells: _Cells, columns: set[str]) -> dict[str, np.ndarray]:
    """The numeric columns, each checked against its range (file, row, column on failure)."""
    v: dict[str, np.ndarray] = {}
    numeric = [c for c in KNOWN_COLUMNS if c in columns and c not in ("utc", "star", "pass_id")]
    for c in numeric:
        v[c] = cells.numbers(c)
    el_fix = "an elevation lies in [-90, 90] degrees; check the column and its unit"
    for c in ("theo_el_deg", "ref_el_deg"):
        if c in v:
            cells.in_range(c, v[c], -90.0, 90.0, el_fix)
    for c in ("ins_roll_deg", "ins_pitch_deg"):
        cells.in_range(
            c,
            v[c],
            -MAX_ROLL_PITCH_DEG,
            MAX_ROLL_PITCH_DEG,
            "a ship does not roll or pitch beyond 60 degrees; check the unit (degrees) and "
            "that the columns are not swapped",
        )
    if "dec_deg" in v:
        cells.in_range("dec_deg", v["dec_deg"], -90.0, 90.0, "a declination lies in [-90, 90]")
    if "lat_deg" in v:
        cells.in_range("lat_deg", v["lat_deg"], -90.0, 90.0, "a latitude lies in [-90, 90]")
    for c in SIGMA_COLUMNS:
        if c in v:
            bad = np.flatnonzero(v[c] <= 0.0)
            if bad.size:
                cells.fail(
                    int(bad[0]),
                    c,
                    f"sigma {v[c][bad[0]]:g} is not positive",
                    "give each sighting's 1-sigma noise in arcseconds (> 0)",
                )
            cells.in_range(
                c, v[c], *limits.SIGMA_ARCSEC, "give each sighting's 1-sigma noise in arcseconds"
            )
    for c in ("theo_az_deg", "ref_az_deg", "ins_heading_deg", "lon_deg", "ra_deg"):
        if c in v:
            cells.in_range(
                c, v[c], -limits.ANGLE_DEG, limits.ANGLE_DEG, "give the angle in degrees"
            )
    if "t_s" in v:
        cells.in_range("t_s", v["t_s"], -limits.T_S, limits.T_S, "give the time in seconds")
    for c in RATE_COLUMNS:
        if c in v:
            cells.in_range(
                c,
                v[c],
                -MAX_RATE_DPS,
                MAX_RATE_DPS,
                "give the INS attitude rate in degrees per second (a ship turns slower than "
                f"{MAX_RATE_DPS:g} deg/s)",
            )
    ranges = {
        "pressure_hpa": (0.0, 1200.0, "pressure in hPa (0 turns refraction off)"),
        "temp_c": (-90.0, 60.0, "air temperature in degrees Celsius"),
        "rel_humidity": (0.0, 1.0, "relative humidity as a fraction 0-1 (not percent)"),
        "wavelength_um": (1e-3, 1e6, "effective wavelength in micrometres, e.g. 0.55"),
        "dut1_s": (-1.0, 1.0, "UT1-UTC in seconds, |dut1| < 1 s"),
        "height_m": (-1000.0, 20000.0, "height above the ellipsoid in metres"),
    }
    for c, (lo, hi, what) in ranges.items():
        if c in v:
            cells.in_range(c, v[c], lo, hi, f"give the {what}")

    return v


def _times(
    frame: pd.DataFrame,
    rows: np.ndarray,
    v: dict[str, np.ndarray],
    cells: _Cells,
    columns: set[str],
    path: str | None,
    where: str,
    sort: bool,
    n: int,
    warnings_out: list[str],
) -> tuple[pd.DataFrame, np.ndarray, dict[str, np.ndarray], np.ndarray | None, np.ndarray, _Cells]:
    """The times: utc parsed and bounded, the rows sorted by time if asked, times increasing
    (per instrument), and the seconds ``t_s``. Returns the (maybe reordered) table, rows,
    numbers, utc, t_s and cells."""
    utc = _parse_utc(cells) if "utc" in columns else None
    if utc is not None:
        years = utc.astype("datetime64[Y]").astype(np.int64) + 1970  # (a time given as such)
        cells.in_range("utc", years, *limits.UTC_YEARS, "give a UTC time in these years")
    order_key = v["t_s"] if "t_s" in v else utc
    moved = 0
    if sort:
        order = np.argsort(order_key, kind="stable")
        moved = int(np.count_nonzero(order != np.arange(n)))
        if moved:
            warnings_out.append(
                f"{where}: sightings sorted by {'t_s' if 't_s' in v else 'utc'} "
                f"({moved} rows moved; row numbers still refer to the file)"
            )
    if moved:  # (in file order already: nothing to copy)
        rows = rows[order]
        frame = frame.iloc[order].reset_index(drop=True)
        v = {c: a[order] for c, a in v.items()}
        if utc is not None:
            utc = utc[order]
    cells = _Cells(frame, path, rows)
    # rows of different instruments (the optional ``instrument`` column, docs/joint.md) may
    # share a time; the rows of one instrument may not
    same_inst = (
        _stripped(frame["instrument"].astype(str)).to_numpy()
        if "instrument" in frame.columns
        else None
    )
    for c, t in (("t_s", v.get("t_s")), ("utc", utc)):
        if t is None:
            continue
        tie = t[1:] == t[:-1]
        if same_inst is not None:
            tie &= same_inst[1:] == same_inst[:-1]
        bad = np.flatnonzero((t[1:] < t[:-1]) | tie)
        if bad.size:
            i = int(bad[0]) + 1
            same = t[i] == t[i - 1]
            now, before = (
                (f"{t[i]:.10g}", f"{t[i - 1]:.10g}")
                if c == "t_s"
                else (str(np.datetime_as_string(t[i])), str(np.datetime_as_string(t[i - 1])))
            )
            what = (
                f"time not increasing: the same {c} ({now}) as row {rows[i - 1]}"
                if same
                else f"time not increasing: {c} {now} is before row {rows[i - 1]}'s {before}"
            )
            fix = (
                "two sightings cannot share a time; remove or correct one"
                if same or sort
                else "sort the rows by time, or read with sort=True (--sort)"
            )
            cells.fail(i, c, what, fix)
    if "t_s" in v:
        t_s = v["t_s"]
    else:
        t_s = (utc - utc[0]).astype("timedelta64[ns]").astype(np.int64) / 1e9

    return frame, rows, v, utc, t_s, cells


def _as_str(codes: np.ndarray, uniques: np.ndarray) -> np.ndarray:
    """``uniques[codes].astype(str)`` (numpy text), converting each distinct text once."""
    return uniques.astype(str)[codes]


def _duplicated_rows(frame: pd.DataFrame) -> np.ndarray:
    """``keys.duplicated(keep="first")``, cheaply where no row can repeat: two equal rows are
    equal in every column, so a column without a repeated cell (a time column, usually) rules
    them out; the whole rows are compared only when each column tried has repeats."""
    names = [c for c in ("t_s", "utc", "theo_az_deg", "theo_el_deg") if c in frame.columns]
    for c in names or [frame.columns[0]]:  # (two instruments share the times, not the angles)
        column = frame[c]
        if column.dtype == np.float64:  # increasing numbers repeat none (NaN: not increasing)
            values = column.to_numpy()
            if np.all(values[1:] > values[:-1]):
                return np.zeros(len(frame), dtype=bool)
        if not column.duplicated().any():
            return np.zeros(len(frame), dtype=bool)
    return frame.duplicated(keep="first").to_numpy()


def _carried(series: pd.Series) -> np.ndarray:
    """An unrecognised column as it came: text columns that are all numbers become floats."""
    values = series.to_numpy()
    if values.dtype != object:
        return values
    cells = values.tolist()
    first = next((c for c in cells if str(c).strip() != ""), None)
    if first is not None and not np.isfinite(_as_float(first)) and not _numpy_number(first):
        return values  # a text column (an instrument's name): the loop below would say so there
    if all(isinstance(c, str) and c.strip() and "_" not in c and c.isascii() for c in cells):
        try:  # numpy parses the whole column like float() would (as in _Cells.numbers)
            numbers = np.array(cells, dtype=float)
        except (TypeError, ValueError, OverflowError):
            numbers = None
        if numbers is not None and np.all(np.isfinite(numbers)):
            return numbers
    numbers = np.empty(len(cells))
    blank = np.zeros(len(cells), dtype=bool)
    for i, c in enumerate(cells):  # the first cell that is text decides (a text column)
        if str(c).strip() == "":
            blank[i], numbers[i] = True, np.nan
            continue
        numbers[i] = _as_float(c)
        if not np.isfinite(numbers[i]):
            return values
    return values if blank.all() else np.where(blank, np.nan, numbers)


def _numpy_number(cell: object) -> bool:
    """Whether numpy reads ``cell`` as a finite number (as :func:`_carried`'s whole-column
    parse would)."""
    if not (isinstance(cell, str) and cell.strip() and "_" not in cell and cell.isascii()):
        return False
    try:
        return bool(np.isfinite(np.array([cell], dtype=float)[0]))
    except (TypeError, ValueError, OverflowError):
        return False


def _misspelt(missing: str, columns) -> str:
    """For a missing column: the file's own column that looks like a misspelling of it (one
    that is not a session column itself), as ``" (the file has X: rename it to MISSING?)"``."""
    own = [str(c) for c in columns if str(c) not in KNOWN_COLUMNS]
    lower = {c.lower(): c for c in own}
    close = difflib.get_close_matches(missing.lower(), list(lower), n=1, cutoff=0.75)
    return f" (the file has {_name(lower[close[0]])}: rename it to {missing}?)" if close else ""


def _near_names(name: str, candidates) -> str:
    close = difflib.get_close_matches(name.lower(), [str(c) for c in candidates], n=1, cutoff=0.75)
    close = [c for c in close if c != name]
    return f" (did you mean {close[0]}?)" if close else ""


def _star_reference(
    cells: _Cells,
    v: dict[str, np.ndarray],
    utc: np.ndarray,
    star_names: tuple[np.ndarray, np.ndarray] | None,
    where: str,
    warnings_out: list[str],
    progress: Callable | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Local-level az/el (rad) of the stars of each sighting, from the catalogue or ra/dec."""
    try:
        astrometry = importlib.import_module("inscal_fg.astrometry")
        catalog = None if "ra_deg" in v else importlib.import_module("inscal_fg.catalog")
    except ImportError as err:
        cells.fail(
            None,
            "star",
            f"star references need the astrometry of inscal_fg ({err})",
            "reinstall the package, or give ref_az_deg and ref_el_deg",
        )
    n = len(cells.rows)
    if "ra_deg" in v:
        ra, dec = v["ra_deg"], v["dec_deg"]
        pmra = v.get("pmra_masyr", np.zeros(n))
        pmdec = v.get("pmdec_masyr", np.zeros(n))
        plx = v.get("parallax_mas", np.zeros(n))
    else:
        # the distinct names (as numpy text, as before), sorted: each resolved once
        codes0, uniques0 = star_names
        codes1, uniques = pd.factorize(uniques0.astype(str))
        codes = codes1[codes0]
        by_name = np.argsort(uniques.astype(str), kind="stable")
        names = uniques.astype(str)[by_name]
        rank = np.empty_like(by_name)
        rank[by_name] = np.arange(by_name.size)
        inverse = rank[codes]
        # the first row of each name: factorize's codes appear in order, so code c first
        # appears where the running maximum of the codes reaches c
        top = np.maximum.accumulate(codes)
        first_of_code = np.flatnonzero(np.diff(top, prepend=-1) > 0)
        first = first_of_code[by_name]
        places = np.empty((names.size, 5))
        for k, name in enumerate(names):
            try:
                s = catalog.resolve_star(name)
            except KeyError as err:
                said = err.args[0] if err.args and isinstance(err.args[0], str) else ""
                if "; " in said:  # the catalogue's own "what; what to do"
                    what, fix = said.split("; ", 1)
                else:
                    what = f"unknown star {_show(name)}" + (
                        f" ({said})" if said and said != name else ""
                    )
                    fix = "use a catalogue name or HIP number, or give ra_deg and dec_deg"
                cells.fail(int(first[k]), "star", what, fix)
            places[k] = s.ra_deg, s.dec_deg, s.pmra_masyr, s.pmdec_masyr, s.parallax_mas
            if s.binary_warning:
                row = int(cells.rows[first[k]])
                warnings_out.append(
                    _one_line(f"{where}:{row}:star: {shortened(name)}: {s.binary_warning}")
                )
        ra, dec, pmra, pmdec, plx = (column[inverse] for column in places.T)
    if "height_m" in v:
        height = v["height_m"]
    else:
        height = np.zeros(n)
        warnings_out.append(f"{where}:1:height_m: no height_m column; the ship is taken at 0 m")
    optional = {c: v.get(c) for c in WEATHER_COLUMNS + EOP_COLUMNS}
    try:
        az, el, notes = astrometry.star_azel(
            ra,
            dec,
            pmra,
            pmdec,
            plx,
            utc,
            v["lat_deg"],
            v["lon_deg"],
            height,
            **optional,
            progress=progress,
        )
    except ValueError as err:
        cells.fail(
            None,
            None,
            f"the star positions cannot be computed ({err})",
            "check utc, the position and weather columns",
        )
    warnings_out.extend(_one_line(f"{where}: {_index_to_rows(str(m), cells.rows)}") for m in notes)
    az = np.asarray(az, dtype=float)
    el = np.asarray(el, dtype=float)
    return az, el


def _index_to_rows(note: str, rows: np.ndarray) -> str:
    """Astrometry names sightings by array index ("(index 0, 3, ...)"); say file rows."""

    def repl(m: re.Match) -> str:
        idx = [int(t) for t in re.findall(r"\d+", m.group(1))]
        if any(i >= len(rows) for i in idx):
            return m.group(0)
        tail = ", ..." if "..." in m.group(1) else ""
        return "(file rows " + ", ".join(str(int(rows[i])) for i in idx) + tail + ")"

    return re.sub(r"\(index ([\d, .]+)\)", repl, note)


def _circular_span_deg(angles_rad: np.ndarray) -> float:
    """Smallest arc (degrees) containing all the angles."""
    a = np.sort(np.mod(angles_rad, 2 * np.pi))
    if a.size < 2:
        return 0.0
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))
    return float(360.0 - np.max(gaps) / _DEG)


_NEAR_NAMES_TRIED = 100
"""Unknown columns looked up for a near session column name (the first ones of the header)."""

_CHUNK_ROWS = 1 << 13
"""Rows evaluated at a time by the direction checks: their (rows, 3, 3) temporaries stay in
the cache (measured 1.4x faster at 10^6 rows than one pass over all rows)."""


def _median_miss_deg(
    theo_az, theo_el, roll, pitch, heading, ref_az, ref_el, *, within_deg: float | None = None
) -> float:
    """Median angle (deg) between the readings carried into the level frame with the reported
    attitude (no error model) and the reference directions (each row as it comes, in chunks
    of :data:`_CHUNK_ROWS` rows).

    ``within_deg``: only whether the median is at most that is wanted; the rows are evaluated
    until more than half of all rows miss by at most ``within_deg`` (then the median does too:
    the middle row, or both middle rows and their mean, lie within), and then ``-inf`` is
    returned; otherwise the median of all rows, as without it."""
    n = len(theo_az)
    miss = np.empty(n)
    need, within = n // 2 + 1, 0
    for a in range(0, n, _CHUNK_ROWS):
        c = slice(a, a + _CHUNK_ROWS)
        az, el = reading_to_level(theo_az[c], theo_el[c], roll[c], pitch[c], heading[c])
        u_ref = azel_to_vector(ref_az[c], ref_el[c])
        cos_sep = np.einsum("...i,...i->...", azel_to_vector(az, el), u_ref)
        miss[c] = np.arccos(np.clip(cos_sep, -1.0, 1.0))
        if within_deg is not None:
            within += int(np.count_nonzero(miss[c] / _DEG <= within_deg))
            if within >= need:
                return -np.inf
    return float(np.median(miss) / _DEG)


def _direction_checks(
    where, rows, v, theo_az, theo_el, roll, pitch, heading, ref_az, ref_el, star_mode, out
) -> None:
    """Warn about angle columns that look like radians, and about a session whose readings do
    not fit the reference at all (wrong units, signs or columns)."""
    if len(rows) < 2:
        return
    given = {"theo_az_deg": theo_az}
    if np.any(v["ins_heading_deg"] != 0.0):  # all zero (a fixed mount) is zero in any unit
        given["ins_heading_deg"] = heading
    if not star_mode:
        given["ref_az_deg"] = ref_az
    suspects = [c for c in given if np.all(np.abs(v[c]) <= 2 * np.pi)]
    angles = {"theo_az_deg": theo_az, "ins_heading_deg": heading, "ref_az_deg": ref_az}
    theo_el_ = theo_el

    def miss(within_deg: float | None = None, **as_radians) -> float:
        a = dict(angles)
        a.update(as_radians)
        return _median_miss_deg(
            a["theo_az_deg"], theo_el_, roll, pitch, a["ins_heading_deg"], a["ref_az_deg"],
            ref_el, within_deg=within_deg,
        )  # fmt: skip

    as_given = miss(within_deg=CONSISTENCY_LIMIT_DEG)  # (-inf: within, seen on half the rows)
    if as_given <= CONSISTENCY_LIMIT_DEG:
        return
    explained = False
    trials = [[c] for c in suspects] + ([suspects] if len(suspects) > 1 else [])
    for cols in trials:
        m = miss(**{c: v[c] for c in cols})  # the numbers read as radians
        if m <= CONSISTENCY_LIMIT_DEG:
            out.append(
                f"{where}: {' '.join(cols)}: every value lies within +/-2 pi and read as "
                f"radians the readings fit the reference (median miss {m:.3g} deg instead of "
                f"{as_given:.3g} deg): the column looks like radians; convert it to degrees"
            )
            explained = True
            break
    if not explained:
        span = _circular_span_deg(ref_az if "ref_az_deg" not in suspects else theo_az)
        for c in suspects:
            if span > 30.0:
                out.append(
                    f"{where}: {c}: every value lies within +/-2 pi while the sightings span "
                    f"{span:.0f} deg of azimuth: radians by mistake? convert to degrees"
                )
                explained = True
    if not explained:
        out.append(
            f"{where}: the readings carried through the INS attitude miss the reference by a "
            f"median {as_given:.3g} deg: check units, signs and columns against "
            "docs/conventions.md"
        )


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def _utc_text(utc: np.ndarray) -> list[str]:
    """ISO 8601 with a Z, to the coarsest unit that loses nothing."""
    ns = utc.astype("datetime64[ns]").astype(np.int64)
    unit = "ns"
    for u, step in (("s", 10**9), ("ms", 10**6), ("us", 10**3)):
        if np.all(ns % step == 0):
            unit = u
            break
    return [s + "Z" for s in np.datetime_as_string(utc.astype("datetime64[ns]"), unit=unit)]


def session_to_frame(session: Session) -> pd.DataFrame:
    """The session as a table in file columns (degrees, arcsec), ready for a CSV.

    The reference is written as ``ref_az_deg ref_el_deg`` (a star session's computed
    directions are frozen); ``star``, ``pass_id`` and the extra columns are kept.
    """
    out: dict[str, object] = {}
    if session.utc is not None:
        out["utc"] = _utc_text(session.utc)
    out["t_s"] = session.t_s
    out["theo_az_deg"] = session.theo_az / _DEG
    out["theo_el_deg"] = session.theo_el / _DEG
    out["ins_roll_deg"] = session.roll / _DEG
    out["ins_pitch_deg"] = session.pitch / _DEG
    out["ins_heading_deg"] = session.heading / _DEG
    out["ref_az_deg"] = session.ref_az / _DEG
    out["ref_el_deg"] = session.ref_el / _DEG
    if session.sigma_az is not None and session.sigma_el is not None:
        out["sigma_az_arcsec"] = session.sigma_az / _ARCSEC
        out["sigma_el_arcsec"] = session.sigma_el / _ARCSEC
    if session.ins_rate is not None:
        for i, c in enumerate(RATE_COLUMNS):
            out[c] = session.ins_rate[:, i] / _DEG
    if session.star is not None:
        out["star"] = session.star
    if session.pass_id is not None:
        out["pass_id"] = session.pass_id
    frame = pd.DataFrame(out)
    if session.extra is not None:
        for c in session.extra.columns:
            if c not in frame.columns:
                frame[c] = session.extra[c].to_numpy()
    return frame


def write_session_csv(
    df_or_session: pd.DataFrame | Session, path: str | os.PathLike, *, overwrite: bool = False
) -> None:
    """Write a session table (file columns) or a :class:`Session` as CSV, atomically.

    The file appears complete or not at all (written to a temporary file beside it, then
    moved into place). An existing file is kept unless ``overwrite=True`` (then
    :class:`InputError`). Floats are written with full precision, so reading the file back
    gives the same numbers.
    """
    frame = session_to_frame(df_or_session) if isinstance(df_or_session, Session) else df_or_session
    target = Path(os.fspath(path))
    if target.exists() and not overwrite:
        _fail(
            str(target),
            None,
            None,
            "the file exists",
            "choose another name, or pass overwrite=True",
        )
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        _fail(str(target), None, None, "its directory does not exist", "create it first")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as fh:
            frame.to_csv(fh, index=False, lineterminator="\n")
            fh.flush()
            os.fsync(fh.fileno())
        if overwrite:
            os.replace(tmp, target)
        else:
            try:
                os.link(tmp, target)  # atomic, and fails if someone created the file meanwhile
            except FileExistsError:
                _fail(str(target), None, None, "the file exists", "choose another name")
            except OSError:
                os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def time_origin_utc(session: Session) -> str | None:
    """The UTC of ``t_s = 0`` of a session with a ``utc`` column (ISO 8601, ns), else None: how
    ``apply`` puts a log's ``utc`` on the session's ``t_s`` scale."""
    if session.utc is None or not session.n:
        return None
    utc = np.asarray(session.utc, dtype="datetime64[ns]")
    origin = utc[0] - np.timedelta64(int(round(float(session.t_s[0]) * 1e9)), "ns")
    return str(origin) + "Z"
