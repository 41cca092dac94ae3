"""TPOINT INDAT pointing files (alt-az mounts): read them as a session, write them back.

An INDAT file, as TPOINT (P. T. Wallace) reads it with its ``INDAT`` command::

    ! comment lines start with '!' (also '#' here)
    MMT Pointing Data from 08/21/2021          <- caption: the first non-comment line
    : ALTAZ                                    <- option lines start with ':' (ALTAZ, NODA, ...)
    +31 41 19.6 2021 8 21 13.0 741 2608.0 0.75 <- run parameters: latitude d m s, then
                                                  optionally date y m d, temperature C,
                                                  pressure hPa, height m, humidity 0-1,
                                                  wavelength um, lapse rate K/m
    192.3860283 77.3468410 -167.2778909 77.3475476   <- one line per star: observed az, el,
    ...                                                 then raw (encoder) az, el; decimal
    ; 193.38 77.28 -166.27 77.28               <- masked observation (skipped)
    END                                        <- optional

The angles of a data line are four decimal numbers or four ``deg min sec`` triplets (12
numbers); two or three more numbers after them are taken as the sidereal time ``h m [s]``.

A pointing run is a **static mount**: the session has INS attitude zero (roll = pitch =
heading = 0, so the deck frame is the local level frame), the reference direction is the
observed az/el and the theodolite reading is the raw az/el. Azimuths are converted to the
project's North = 0, East = 90 convention: ``azimuth_zero="south"`` reads files whose azimuth
is S = 0, E = 90 (as MMT's files say of themselves) as ``A = 180 deg - A_file``, which flips
the signs of the azimuth-odd terms (IA, CA, NPAE, AN in TPOINT's names).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..model.limits import PARAM_ARCSEC, UTC_YEARS
from ..model.terms import from_tpoint, is_term, lookup, tpoint_sign
from ..plumbing.errors import InputError, located, printable
from ..plumbing.outputs import atomic_write_text
from . import stdio
from .session import Session
from .stdio import check_input_file

AZIMUTH_ZEROS = ("north", "south")
_NUMBER = re.compile(r"^[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?$")  # ASCII digits only
_SOUTH_HINT = re.compile(r"south\s*=\s*0", re.IGNORECASE)
SIDEREAL_PER_SI = 1.002737909350795
"""Sidereal seconds per SI second (IERS Conventions ratio of UT1 to sidereal rate)."""


@dataclass
class IndatHeader:
    """The caption, options and run parameters of an INDAT file (None where absent)."""

    caption: str
    options: list[str] = field(default_factory=list)
    lat_deg: float | None = None
    date: tuple[int, int, int] | None = None
    temp_c: float | None = None
    pressure_hpa: float | None = None
    height_m: float | None = None
    rel_humidity: float | None = None
    wavelength_um: float | None = None
    lapse_rate_kpm: float | None = None


def _is_number(tok: str) -> bool:
    return bool(_NUMBER.match(tok))


def _dms(tokens: list[str], where: tuple[str, int], what: str) -> float:
    """``d m s`` tokens to degrees; the sign is the degrees token's (``-0 30 0`` works)."""
    d, m, s = (float(t) for t in tokens)
    if not (0.0 <= m < 60.0 and 0.0 <= s < 60.0) or tokens[1].startswith(("-", "+")):
        raise InputError(
            located(
                where[0],
                where[1],
                None,
                f"{what} '{' '.join(tokens)}' is not 'deg min sec' (minutes and seconds must "
                "be 0-59.99...)",
                "write each angle as decimal degrees or as deg min sec",
            )
        )
    sign = -1.0 if tokens[0].lstrip().startswith("-") else 1.0
    return sign * (abs(d) + m / 60.0 + s / 3600.0)


def _clean(line: str) -> str:
    return line.strip().replace("\t", " ")


def _is_comment(text: str) -> bool:
    return not text or text.startswith(("!", "#"))


_SITE_RANGES = {  # docs/conventions.md "Ranges and bounds" (as for session columns)
    "temp_c": (-90.0, 60.0, "temperature (C)"),
    "pressure_hpa": (0.0, 1200.0, "pressure (hPa)"),
    "height_m": (-1000.0, 20000.0, "height (m)"),
    "rel_humidity": (0.0, 1.0, "relative humidity"),
    "wavelength_um": (1e-3, 1e6, "wavelength (um)"),
    "lapse_rate_kpm": (0.0, 0.1, "lapse rate (K/m)"),
}
_SITE_FIX = (
    "the run-parameters line is latitude (d m s), year month day, temperature C, pressure hPa, "
    "height m, humidity 0-1, wavelength um, lapse rate K/m"
)


def _parse_site(text: str, where: tuple[str, int]) -> IndatHeader:
    toks = text.split()
    nums = []
    for t in toks:
        if not _is_number(t):
            break
        nums.append(t)
    if len(nums) < 3:
        raise InputError(
            located(
                *where,
                None,
                f"run-parameters line '{text}' does not start with the latitude as 'deg min sec'",
                "put the site line (e.g. '+31 41 19.6 2021 8 21 13.0 741 2608 0.75') after the "
                "caption and option lines",
            )
        )
    h = IndatHeader(caption="")
    h.lat_deg = _dms(nums[:3], where, "latitude")
    if abs(h.lat_deg) > 90.0:
        raise InputError(located(*where, None, f"latitude {h.lat_deg} deg", "give |lat| <= 90"))
    rest = [float(t) for t in nums[3:]]
    if len(rest) >= 3:
        y, mo, d = rest[:3]
        if not (y == int(y) and 1 <= mo <= 12 and 1 <= d <= 31):
            raise InputError(
                located(
                    *where,
                    None,
                    f"date '{y:g} {mo:g} {d:g}' is not 'year month day'",
                    "give the date as year month day after the latitude",
                )
            )
        if not UTC_YEARS[0] <= y <= UTC_YEARS[1]:
            raise InputError(
                located(
                    *where,
                    None,
                    f"year {y:g} is outside {UTC_YEARS[0]}-{UTC_YEARS[1]}",
                    "give the date as year month day after the latitude",
                )
            )
        h.date = (int(y), int(mo), int(d))
        rest = rest[3:]
    names = ("temp_c", "pressure_hpa", "height_m", "rel_humidity", "wavelength_um")
    for name, v in zip(names + ("lapse_rate_kpm",), rest, strict=False):
        lo, hi, what = _SITE_RANGES[name]
        if not lo <= v <= hi:
            raise InputError(
                located(*where, None, f"{what} {v:g} is outside [{lo:g}, {hi:g}]", _SITE_FIX)
            )
        setattr(h, name, v)
    if h.pressure_hpa is not None and h.pressure_hpa < 0:
        raise InputError(located(*where, None, "negative pressure", "give hPa (mbar) >= 0"))
    if h.rel_humidity is not None and not 0.0 <= h.rel_humidity <= 1.0:
        raise InputError(
            located(
                *where,
                None,
                f"relative humidity {h.rel_humidity:g} is not in 0-1",
                "give the humidity as a fraction 0-1",
            )
        )
    return h


def _parse_data(text: str, where: tuple[str, int]) -> tuple[list[float], float | None, str]:
    """Observed az, el, raw az, el (deg, file convention), sidereal time (h) or None, and the
    rest of the line."""
    toks = text.split()
    nums = []
    for t in toks:
        if not _is_number(t):
            break
        nums.append(t)
    n = len(nums)
    if 12 <= n <= 15:
        angles = [_dms(nums[3 * i : 3 * i + 3], where, "angle") for i in range(4)]
        extra = nums[12:]
    elif 4 <= n <= 7:
        angles = [float(t) for t in nums[:4]]
        extra = nums[4:]
    else:
        raise InputError(
            located(
                *where,
                None,
                f"observation line has {n} leading numbers ('{text[:60]}')",
                "give observed az, el, raw az, el as 4 decimal degrees or 4 'deg min sec' "
                "triplets (12 numbers), optionally followed by the sidereal time 'h m [s]'; "
                "mask a line with ';'",
            )
        )
    lst = None
    if len(extra) in (2, 3):
        hms = [float(t) for t in extra] + [0.0] * (3 - len(extra))
        if 0 <= hms[0] < 24 and 0 <= hms[1] < 60 and 0 <= hms[2] < 60:
            lst = hms[0] + hms[1] / 60.0 + hms[2] / 3600.0
        else:
            raise InputError(
                located(
                    *where,
                    None,
                    f"sidereal time '{' '.join(extra)}' is not 'h m [s]' within 0-24 h",
                    "give the sidereal time as hours 0-23, minutes and seconds 0-59.99",
                )
            )
    tail = extra if lst is None else []
    rest = " ".join(tail + toks[len(nums) :])
    for label, el in (("observed elevation", angles[1]), ("raw elevation", angles[3])):
        if not -90.0 <= el <= 90.0:
            raise InputError(
                located(
                    *where,
                    None,
                    f"{label} {el:g} deg is outside -90..90",
                    "check the column order: observed az, el, raw az, el",
                )
            )
    for label, az in (("observed azimuth", angles[0]), ("raw azimuth", angles[2])):
        if not -720.0 <= az <= 720.0:
            raise InputError(
                located(
                    *where,
                    None,
                    f"{label} {az:g} deg is not an azimuth",
                    "give azimuths in degrees",
                )
            )
    return angles, lst, rest


def _convert_az(az_deg: np.ndarray, azimuth_zero: str) -> np.ndarray:
    """File azimuth (deg) to the project's north-based azimuth (rad, [0, 2 pi))."""
    a = 180.0 - az_deg if azimuth_zero == "south" else az_deg
    return np.radians(np.mod(a, 360.0))


def read_indat_header(path: str | Path) -> IndatHeader:
    """Only the caption, options and run parameters of an INDAT file."""
    return _read(path, "north")[1]


def read_indat(path: str | Path, azimuth_zero: str = "north") -> Session:
    """Read a TPOINT INDAT alt-az file as a static-mount session (see the module docstring).

    ``azimuth_zero``: ``"north"`` (N = 0, E = 90, TPOINT's own convention) or ``"south"``
    (S = 0, E = 90: A = 180 deg - A_file). ``row`` is the file line of each observation,
    ``t_s`` the sidereal time of the lines turned into SI seconds since the first (when every
    line has one) or else the observation index. The run parameters go into ``extra`` as
    ``lat_deg temp_c pressure_hpa height_m rel_humidity`` (and ``indat_date``) columns, the
    sidereal time as ``lst_h`` and any further text of a line as ``indat_rest``. Malformed
    lines raise :class:`~inscal_fg.errors.InputError` ``FILE:LINE: what is wrong; what to do``.
    """
    return _read(path, azimuth_zero)[0]


def _read_lines(name: str, digest: list[str] | None = None) -> list[str]:
    """The lines of the TPOINT file ``name`` (an INDAT or a model file), after the input-file
    checks; a file that cannot be read, or is not ASCII/UTF-8 text (:func:`_text`; standard
    input too), is an :class:`~inscal_fg.errors.InputError`. ``digest``: the SHA-256 (hex) of
    the bytes read is appended to it (a calibration file records the bytes the sightings came
    from, not the file as it is when the calibration is saved)."""
    check_input_file(name, "TPOINT file")
    if stdio.is_stdin(name):
        raw = stdio.data()
    else:
        try:
            raw = Path(name).read_bytes()
        except OSError as e:
            raise InputError(
                located(name, None, None, f"cannot read: {e.strerror}", "check the path")
            ) from e
    if digest is not None:
        digest.append(hashlib.sha256(raw).hexdigest())
    return _text(raw, name).splitlines()


_NOT_TEXT_FIX = "save it as ASCII or UTF-8 text (TPOINT's own files are ASCII)"


def _text(raw: bytes, name: str) -> str:
    """``raw`` decoded as UTF-8 (a UTF-8 byte-order mark dropped). A UTF-16 or UTF-32 file
    (byte-order mark, or NUL bytes between ASCII ones), any NUL byte or an invalid UTF-8 byte
    sequence is a one-line InputError naming the file and line, the bytes shown escaped."""
    boms = (
        (b"\xff\xfe\x00\x00", "UTF-32"),
        (b"\x00\x00\xfe\xff", "UTF-32"),
        (b"\xff\xfe", "UTF-16"),
        (b"\xfe\xff", "UTF-16"),
    )
    for bom, enc in boms:
        if raw.startswith(bom):
            mark = bom.hex(" ").upper()
            what = f"the file is {enc} text (byte-order mark {mark}), not ASCII/UTF-8"
            raise InputError(located(name, 1, None, what, _NOT_TEXT_FIX))
    nul = raw.find(b"\x00")
    if nul >= 0:
        line = raw.count(b"\n", 0, nul) + 1
        head = raw[:64]
        if head.count(b"\x00") * 2 >= len(head) - 1:  # every other byte: UTF-16 without a BOM
            what = "the file looks like UTF-16 text without a byte-order mark, not ASCII/UTF-8"
        else:
            what = f"a NUL byte (byte {nul + 1}): the file is not ASCII/UTF-8 text"
        raise InputError(located(name, line, None, what, _NOT_TEXT_FIX))
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw.count(b"\n", 0, err.start) + 1
        bad = "".join(f"\\x{b:02x}" for b in raw[err.start : min(err.end, err.start + 4)])
        what = f"invalid UTF-8 {bad} (byte {err.start + 1}): the file is not ASCII/UTF-8 text"
        raise InputError(located(name, line, None, what, _NOT_TEXT_FIX)) from None


def _read(path: str | Path, azimuth_zero: str) -> tuple[Session, IndatHeader]:
    if azimuth_zero not in AZIMUTH_ZEROS:
        raise ValueError(f"azimuth_zero must be 'north' or 'south', not {azimuth_zero!r}")
    try:
        return _read_indat(str(path), azimuth_zero)
    except InputError as err:  # a quoted line or the path may hold control characters
        raise InputError(printable(str(err))) from None


def _read_indat(name: str, azimuth_zero: str) -> tuple[Session, IndatHeader]:
    sha256: list[str] = []
    lines = _read_lines(name, sha256)
    header: IndatHeader | None = None
    caption = None
    options: list[str] = []
    rows, obs, lsts, rests, masked = [], [], [], [], []
    file_masked: list[bool] = []
    south_hint = False
    ended = False
    for i, raw in enumerate(lines, start=1):
        text = _clean(raw)
        where = (name, i)
        if _is_comment(text):
            south_hint |= bool(_SOUTH_HINT.search(text))
            continue
        if ended:
            raise InputError(located(*where, None, "text after END", "delete it or END"))
        if caption is None:
            if text.startswith(":"):
                raise InputError(
                    located(
                        *where,
                        None,
                        "option line before the caption",
                        "INDAT starts with a caption line (any title), then ': ALTAZ'",
                    )
                )
            caption = text
            continue
        if header is None and text.startswith(":"):
            options.extend(w.upper() for w in text[1:].split())
            continue
        if header is None:
            if "EQUAT" in options or "ALTAZ" not in options:
                what = (
                    "equatorial pointing data (': EQUAT')"
                    if "EQUAT" in options
                    else "no ': ALTAZ' option line"
                )
                raise InputError(
                    located(
                        *where,
                        None,
                        f"{what}: only alt-az files are read",
                        "give an alt-az run with a ': ALTAZ' line after the caption",
                    )
                )
            header = _parse_site(text, where)
            header.caption, header.options = caption, options
            continue
        if text.upper() == "END":
            ended = True
            continue
        if text.startswith(";"):
            masked.append(i)
            try:  # a masked observation still counts as a record (--unmask brings it back)
                m_angles, m_lst, m_rest = _parse_data(text[1:].strip(), where)
            except InputError:
                continue
            rows.append(i)
            obs.append(m_angles)
            lsts.append(m_lst)
            rests.append(m_rest)
            file_masked.append(True)
            continue
        if text.startswith(":"):
            raise InputError(
                located(
                    *where,
                    None,
                    "option line among the observations",
                    "put option lines right after the caption",
                )
            )
        angles, lst, rest = _parse_data(text, where)
        rows.append(i)
        obs.append(angles)
        lsts.append(lst)
        rests.append(rest)
        file_masked.append(False)
    if header is None:
        raise InputError(
            located(
                name,
                len(lines),
                None,
                "no caption, ': ALTAZ' and run-parameters lines",
                "is this a TPOINT INDAT file? give --format to choose the reader",
            )
        )
    if not obs or all(file_masked):
        raise InputError(
            located(
                name, len(lines), None, "no observations", "add lines 'obs_az obs_el raw_az raw_el'"
            )
        )
    full = _session_of(name, header, rows, obs, lsts, rests, masked, south_hint, azimuth_zero,
                       sha256[0], None)  # fmt: skip
    fm = np.array(file_masked, dtype=bool)
    if not fm.any():
        session = full
    else:  # as before: the file's masked records left out; they stay at hand for --unmask
        keep = ~fm
        session = _session_of(
            name, header, [r for r, k in zip(rows, keep, strict=True) if k],
            [o for o, k in zip(obs, keep, strict=True) if k],
            [v for v, k in zip(lsts, keep, strict=True) if k],
            [v for v, k in zip(rests, keep, strict=True) if k],
            masked, south_hint, azimuth_zero, sha256[0], np.flatnonzero(keep) + 1,
        )  # fmt: skip
        full.warnings = []
        session.indat_records = (full, fm)
    return session, header


def _session_of(
    name: str,
    header: IndatHeader,
    rows: list[int],
    obs: list,
    lsts: list,
    rests: list,
    masked: list[int],
    south_hint: bool,
    azimuth_zero: str,
    sha256: str,
    records: np.ndarray | None,
) -> Session:
    """The session of the observation lines ``rows`` (``records``: their 1-based record
    numbers, default 1..n: every observation line, masked ones too, counts)."""
    a = np.array(obs, dtype=float)
    n = a.shape[0]
    warnings: list[str] = []
    if masked:
        shown = ", ".join(str(m) for m in masked[:8]) + (", ..." if len(masked) > 8 else "")
        warnings.append(f"{name}: {len(masked)} masked observation(s) (';' lines {shown}) left out")
    if south_hint and azimuth_zero == "north":
        warnings.append(
            f"{name}: its comments say the azimuth is south-based (S = 0) but it was read as "
            "north-based; read it with azimuth_zero='south' (--azimuth-zero south) if so"
        )
    if all(v is not None for v in lsts):
        lst_s = np.unwrap(np.array(lsts) * (2 * np.pi / 24.0)) * (86400.0 / (2 * np.pi))
        t_s = (lst_s - lst_s[0]) / SIDEREAL_PER_SI
        times = "seconds"
    else:
        t_s = np.arange(n, dtype=float)
        times = "index"  # no time stamps: t_s is the observation's index
    site = {
        "lat_deg": header.lat_deg,
        "temp_c": header.temp_c,
        "pressure_hpa": header.pressure_hpa,
        "height_m": header.height_m,
        "rel_humidity": header.rel_humidity,
    }
    import pandas as pd  # (the session's extra columns; not loaded by import inscal_fg.compare)

    extra = pd.DataFrame({k: np.full(n, np.nan if v is None else v) for k, v in site.items()})
    if header.date is not None:
        extra["indat_date"] = "{:04d}-{:02d}-{:02d}".format(*header.date)
    if any(v is not None for v in lsts):
        extra["lst_h"] = [np.nan if v is None else v for v in lsts]
    if any(rests):
        extra["indat_rest"] = rests
    extra["indat_record"] = np.arange(1, n + 1) if records is None else np.asarray(records)
    zeros = np.zeros(n)
    session = Session(
        path=name,
        row=np.array(rows, dtype=int),
        t_s=t_s,
        theo_az=_convert_az(a[:, 2], azimuth_zero),
        theo_el=np.radians(a[:, 3]),
        roll=zeros.copy(),
        pitch=zeros.copy(),
        heading=zeros.copy(),
        ref_az=_convert_az(a[:, 0], azimuth_zero),
        ref_el=np.radians(a[:, 1]),
        extra=extra,
        warnings=warnings,
        source_format="tpoint",
        sha256=sha256,
        times=times,
    )
    return session


def looks_like_indat(path: str | Path) -> bool:
    """True if the file reads like a TPOINT INDAT file: a caption line, then option lines
    starting with ':', then a line starting with three numbers (the latitude). Never raises."""

    if stdio.is_stdin(path):
        lines = stdio.data()[: 1 << 20].decode(errors="replace").splitlines()
        head = [_clean(line) for line in lines[:200]]
    elif not Path(path).is_file():  # a device or a pipe is not read here (no end)
        return False
    else:
        try:
            with open(path, errors="replace") as f:
                head = [_clean(line) for _, line in zip(range(200), f, strict=False)]
        except OSError:
            return False
    body = [t for t in head if not _is_comment(t)]
    if len(body) < 3 or body[0].startswith(":") or not body[1].startswith(":"):
        return False
    j = 1
    while j < len(body) and body[j].startswith(":"):
        j += 1
    if j >= len(body):
        return False
    toks = body[j].split()
    return len(toks) >= 3 and all(_is_number(t) for t in toks[:3])


def _site_from_extra(session: Session, name: str) -> float | None:
    if session.extra is not None and name in session.extra and len(session.extra):
        v = float(session.extra[name].iloc[0])
        return None if math.isnan(v) else v
    return None


def _fmt_dms(deg: float) -> str:
    sign = "-" if deg < 0 else "+"
    x = abs(deg)
    d = int(x)
    m = int((x - d) * 60.0)
    s = (x - d - m / 60.0) * 3600.0
    if s >= 59.995:
        s, m = 0.0, m + 1
    if m >= 60:
        m, d = 0, d + 1
    return f"{sign}{d:02d} {m:02d} {s:05.2f}"


def write_indat(
    session: Session,
    path: str | Path,
    azimuth_zero: str = "north",
    caption: str | None = None,
    lat_deg: float | None = None,
) -> None:
    """Write a static-mount session as a TPOINT INDAT alt-az file (decimal degrees, 7
    decimals = 0.0004 arcsec): observed = ``ref_az ref_el``, raw = ``theo_az theo_el``.

    The run parameters come from ``session.extra`` (as :func:`read_indat` leaves them) unless
    ``lat_deg`` is given. Raises ``ValueError`` for a session with INS attitude (not a static
    mount) or without a latitude."""
    if azimuth_zero not in AZIMUTH_ZEROS:
        raise ValueError(f"azimuth_zero must be 'north' or 'south', not {azimuth_zero!r}")
    if np.any(session.roll != 0) or np.any(session.pitch != 0) or np.any(session.heading != 0):
        raise ValueError(
            "INDAT holds a static mount; this session has non-zero INS attitude: correct the "
            "readings to the level frame first (frames.reading_to_level)"
        )
    lat = lat_deg if lat_deg is not None else _site_from_extra(session, "lat_deg")
    if lat is None:
        raise ValueError("write_indat needs the site latitude: give lat_deg")
    site = [_fmt_dms(lat)]
    weather = [_site_from_extra(session, k) for k in ("temp_c", "pressure_hpa", "height_m")]
    rh = _site_from_extra(session, "rel_humidity")
    day = None
    if session.utc is not None and len(session.utc):
        day = np.datetime64(session.utc[0], "D").item()
    elif session.extra is not None and "indat_date" in session.extra and len(session.extra):
        day = np.datetime64(str(session.extra["indat_date"].iloc[0]), "D").item()
    if day is not None:
        site.append(f"{day.year} {day.month} {day.day}")
    if day is not None and all(v is not None for v in weather):  # weather needs the date
        site.append(" ".join(f"{v:g}" for v in weather))
        if rh is not None:
            site.append(f"{rh:g}")

    def az_out(a: np.ndarray) -> np.ndarray:
        d = np.degrees(a)
        return np.mod(180.0 - d if azimuth_zero == "south" else d, 360.0)

    lines = [
        f"! written by inscal_fg.tpoint.write_indat from {session.path or 'a session'}",
        f"! azimuth zero: {azimuth_zero} (east = 90); observed az el, then raw az el (deg)",
        caption or f"inscal_fg session {Path(session.path).name if session.path else ''}",
        ": ALTAZ",
        ": NODA",
        " ".join(site),
    ]
    oa, ra = az_out(session.ref_az), az_out(session.theo_az)
    oe, re_ = np.degrees(session.ref_el), np.degrees(session.theo_el)
    for i in range(session.n):
        lines.append(f"{oa[i]:.7f} {oe[i]:.7f} {ra[i]:.7f} {re_[i]:.7f}")
    lines.append("END")
    Path(path).write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------
# TPOINT model files (.mod)
# --------------------------------------------------------------------------------------------
@dataclass
class ModTerm:
    """One term line of a TPOINT model file: TPOINT's name and coefficient (arcsec, TPOINT's
    sign), its sigma (None for a fixed term), ``fixed`` (``=NAME``: held at the value) and
    ``parallel`` (``&NAME``: TPOINT evaluates it where the preceding term was)."""

    tpoint: str
    value_arcsec: float
    sigma_arcsec: float | None = None
    fixed: bool = False
    parallel: bool = False

    @property
    def name(self) -> str:
        """The project's parameter name (``IA`` -> ``g``, ``TX10`` -> ``tx``, ``HASA2``)."""

        return from_tpoint(self.tpoint)


@dataclass
class TpointModelFile:
    """A TPOINT model file: the caption, the method letter of the second line (``T``: the
    telescope adjusted to the stars; ``S``: the stars adjusted), the number of observations
    and sky RMS (arcsec) of the fit, TPOINT's two refraction terms, and the terms in order."""

    caption: str
    terms: list[ModTerm]
    method: str = "T"
    n_obs: int = 0
    sky_rms_arcsec: float = 0.0
    refraction: tuple[float, float] = (0.0, 0.0)

    def fitted(self) -> list[ModTerm]:
        return [t for t in self.terms if not t.fixed]

    def fixed_terms(self) -> list[ModTerm]:
        return [t for t in self.terms if t.fixed]


MODEL_OBS_MAX = 10**9
"""Largest observation count of a model file's ``T`` line (TPOINT's own I5 column holds 99,999;
the writer widens it, and a count beyond this is no pointing run)."""
SKY_RMS_MAX_ARCSEC = 648000.0
"""Largest sky RMS of a model file (arcsec): 180 deg, no sky residual is larger."""
_COUNT = re.compile(r"^[0-9]+$")  # TPOINT writes the count as an integer (I5)
_T_COLUMNS = ((0, 1), (1, 6), (6, 15), (15, 24), (24, 33))
"""TPOINT's columns of the second line: method A1, count I5, sky RMS F9.4, refraction A F9.3,
refraction B F9.4 (a count of 10,000 or more runs into the letter: ``T10000``)."""
_MODEL_FIX = (
    "the second line is 'T nobs skyrms refA refB': the number of observations (a whole number), "
    "the sky RMS and TPOINT's two refraction terms in arcsec"
)


def _second_line(text: str) -> list[str] | None:
    """The five fields of the second line (letter and four numbers), split at blanks, else
    in TPOINT's columns (:data:`_T_COLUMNS`, for its ``T10000`` or ``T   531000.0000``), else
    None."""
    toks = text.split()
    if len(toks) >= 5 and toks[0] in ("T", "S") and all(_is_number(t) for t in toks[1:5]):
        return toks[:5]
    cols = [text[a:b].strip() for a, b in _T_COLUMNS]
    if (
        (len(text) <= _T_COLUMNS[-1][1] or not text[_T_COLUMNS[-1][1] :].strip())
        and cols[0] in ("T", "S")
        and all(_is_number(c) for c in cols[1:])
    ):
        return cols
    return None


def _bounded(tok: str, lo: float, hi: float, where: tuple[str, int], what: str, fix: str) -> float:
    """The number ``tok`` (already :func:`_is_number`) when finite and in [lo, hi], else a
    one-line InputError naming the field."""
    v = float(tok)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise InputError(located(*where, None, f"{what} {tok} is outside [{lo:g}, {hi:g}]", fix))
    return v


def _term_value(tname: str, tok: str, where: tuple[str, int], fixed: bool) -> float:
    """A term's value (arcsec): within the range of a calibration parameter
    (:data:`inscal_fg.limits.PARAM_ARCSEC`, as ``--prior`` and ``--fixed`` values)."""

    v = float(tok)
    if not (math.isfinite(v) and abs(v) <= PARAM_ARCSEC):
        held = "held " if fixed else ""
        raise InputError(
            located(
                *where,
                None,
                f"{held}term {tname} = {tok} arcsec is beyond +-{PARAM_ARCSEC:g} arcsec (10 deg), "
                "the range of a pointing term",
                "give the term's value in arcsec (is it in another unit?)",
            )
        )
    return v


def read_model(path: str | Path) -> TpointModelFile:
    """Read a TPOINT model file (the layout of TPOINT's OUTMOD, as RTS2's ``TPointModel::load``
    also reads it)::

        LSST Auxiliary Telescope, 2022 4 18 UTC 20 9 51     <- caption
        T   53   1.3005    0.000   0.0000                   <- method, obs, sky RMS, refraction A B
          IA       -291.2637     0.97020                    <- fitted: name value sigma (arcsec)
         =IE         +0.0000                                <- fixed: =name value
        & HASA2      -1.1554     0.37209                    <- parallel (&), fitted or fixed
        END

    Blank lines and lines starting with ``!`` or ``#`` are skipped. Every term name is checked
    against the term table (:func:`inscal_fg.terms.from_tpoint`): an unknown or equatorial term
    is an :class:`~inscal_fg.errors.InputError` naming the file and line. The numbers are
    checked too: the count a whole number 0-:data:`MODEL_OBS_MAX`, the sky RMS 0-180 deg, the
    refraction terms and every term's value (fitted or held) within +-10 deg
    (:data:`inscal_fg.limits.PARAM_ARCSEC`), sigmas finite and >= 0. The file must be ASCII or
    UTF-8 text (a UTF-16 file, a NUL byte, invalid UTF-8: one line, the bytes shown escaped).
    TPOINT's own forms where its fixed columns are full are read too: ``T10000`` (10,000 or
    more observations) and an 8-letter name run into its value (``HSCA5CE8+1234.5678``)."""
    try:
        return _read_model(str(path))
    except InputError as err:  # a quoted line or the path may hold control characters
        raise InputError(printable(str(err))) from None


def _read_model(name: str) -> TpointModelFile:

    lines = _read_lines(name)
    body = [(i, _clean(t)) for i, t in enumerate(lines, start=1)]
    body = [(i, t) for i, t in body if t and not t.startswith(("!", "#"))]
    if len(body) < 2:
        raise InputError(
            located(
                name,
                len(lines) or None,
                None,
                "not a TPOINT model file (a caption, the 'T nobs rms refA refB' line, terms, END)",
                "give the .mod file TPOINT wrote (OUTMOD)",
            )
        )
    caption = body[0][1]
    i2, second = body[1]
    fields = _second_line(second)
    if fields is None:
        raise InputError(
            located(
                name,
                i2,
                None,
                f"second line '{second[:60]}' is not 'T|S nobs skyrms refA refB'",
                "is this a TPOINT model file? its second line starts with T (or S) and four "
                "numbers",
            )
        )
    where2 = (name, i2)
    if not _COUNT.match(fields[1]) or int(fields[1]) > MODEL_OBS_MAX:
        raise InputError(
            located(
                *where2,
                None,
                f"observation count '{fields[1]}' is not a whole number 0-{MODEL_OBS_MAX}",
                _MODEL_FIX,
            )
        )
    model = TpointModelFile(
        caption=caption,
        terms=[],
        method=fields[0],
        n_obs=int(fields[1]),
        sky_rms_arcsec=_bounded(
            fields[2], 0.0, SKY_RMS_MAX_ARCSEC, where2, "sky RMS (arcsec)", _MODEL_FIX
        ),
        refraction=(
            _bounded(fields[3], -PARAM_ARCSEC, PARAM_ARCSEC, where2, "refraction A", _MODEL_FIX),
            _bounded(fields[4], -PARAM_ARCSEC, PARAM_ARCSEC, where2, "refraction B", _MODEL_FIX),
        ),
    )
    seen: dict[str, int] = {}
    ended = False
    for i, text in body[2:]:
        if ended:
            raise InputError(located(name, i, None, "text after END", "delete it or END"))
        if text.upper() == "END":
            ended = True
            continue
        parallel = text.startswith("&")
        rest = text[1:].lstrip() if parallel else text
        fixed = rest.startswith("=")
        rest = rest[1:].lstrip() if fixed else rest
        if rest.startswith("&"):  # "=&NAME" as well as "&=NAME"
            parallel, rest = True, rest[1:].lstrip()
        parts = rest.split()
        if parts and re.match(r"^[A-Za-z0-9]+[+-]", parts[0]):  # TPOINT's "HSCA5CE8+1234.5678"
            cut = re.search(r"[+-]", parts[0]).start()  # type: ignore[union-attr]
            parts[0:1] = [parts[0][:cut], parts[0][cut:]]
        need = 2 if fixed else 3
        if len(parts) < need or not all(_is_number(p) for p in parts[1:need]):
            form = "=NAME value" if fixed else "NAME value sigma"
            raise InputError(
                located(
                    name,
                    i,
                    None,
                    f"term line '{text[:60]}' is not '{form}'",
                    "fix the line (a blank between the fields)",
                )
            )
        tname = parts[0].upper()
        try:
            pname = ModTerm(tname, 0.0).name
        except ValueError as err:
            raise InputError(
                located(name, i, None, str(err), "remove the term or name an alt-az term")
            ) from None
        if pname in seen:
            raise InputError(
                located(
                    name,
                    i,
                    None,
                    f"{tname} is the same term as line {seen[pname]}",
                    "give each term once",
                )
            )
        seen[pname] = i
        value = _term_value(tname, parts[1], (name, i), fixed)
        sigma = None
        if not fixed:
            sigma = float(parts[2])
            if not (math.isfinite(sigma) and sigma >= 0.0):
                raise InputError(
                    located(
                        name,
                        i,
                        None,
                        f"sigma {parts[2]} of {tname} is not a finite number >= 0",
                        "give the term's sigma in arcsec",
                    )
                )
        model.terms.append(ModTerm(tname, value, sigma, fixed, parallel))
    if not ended:
        raise InputError(
            located(name, len(lines), None, "no END line", "end the term list with END")
        )
    if not model.terms:
        raise InputError(located(name, len(lines), None, "no terms", "list at least one term"))
    return model


def _joined(*fields: str) -> str:
    """``fields`` run together as TPOINT's fixed columns do, with one blank put in wherever
    two of them would otherwise touch (a number too wide for its column)."""
    out = ""
    for f in fields:
        if out and not out.endswith(" ") and not f.startswith(" "):
            out += " "
        out += f
    return out


def _writable(
    model: TpointModelFile, where: str, fix: str = "not written: check the fit (a unit or sign?)"
) -> str:
    """The caption to write (one printable line that does not read as a comment), after
    checking that every number of ``model`` is one :func:`read_model` accepts: a one-line
    InputError ``WHERE: what; FIX`` naming the field otherwise (nothing is written)."""

    def refuse(what: str) -> None:
        raise InputError(located(where, None, None, what, fix))

    if model.method not in ("T", "S"):
        refuse(f"method {model.method!r} is not T or S")
    n = model.n_obs
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= MODEL_OBS_MAX:
        shown = repr(n) if len(repr(n)) <= 20 else repr(n)[:16] + "..."
        refuse(f"observation count {shown} is not a whole number 0-{MODEL_OBS_MAX}")
    rms = float(model.sky_rms_arcsec)
    if not (math.isfinite(rms) and 0.0 <= rms <= SKY_RMS_MAX_ARCSEC):
        refuse(f"sky RMS {rms:g} arcsec is outside [0, {SKY_RMS_MAX_ARCSEC:g}]")
    for label, r in zip("AB", model.refraction, strict=True):
        if not (math.isfinite(float(r)) and abs(float(r)) <= PARAM_ARCSEC):
            refuse(f"refraction {label} {float(r):g} is beyond +-{PARAM_ARCSEC:g}")
    seen: set[str] = set()
    for t in model.terms:
        try:
            pname = from_tpoint(t.tpoint)
        except ValueError as err:
            refuse(str(err))
        if pname in seen:
            refuse(f"{t.tpoint} is given twice")
        seen.add(pname)
        v = float(t.value_arcsec)
        if not (math.isfinite(v) and abs(v) <= PARAM_ARCSEC):
            refuse(
                f"term {t.tpoint} = {v:g} arcsec is beyond +-{PARAM_ARCSEC:g} arcsec (10 deg), "
                "the range of a pointing term"
            )
        s = 0.0 if t.sigma_arcsec is None else float(t.sigma_arcsec)
        if not t.fixed and not (math.isfinite(s) and s >= 0.0):
            refuse(f"sigma {s:g} of {t.tpoint} is not a finite number >= 0")
    cap = "".join(c if c.isprintable() else " " for c in model.caption).strip()[:80]
    return cap if cap and not cap.startswith(("!", "#")) else f"inscal_fg model {cap}"[:80].strip()


def model_text(model: TpointModelFile, where: str = "TPOINT model file") -> str:
    """The text of a TPOINT model file in TPOINT's column layout (see :func:`read_model`):
    values to 0.0001 arcsec, sigmas to 0.00001 arcsec.

    The columns are TPOINT's (method A1, count I5, sky RMS F9.4, refraction F9.3 and F9.4;
    flags A2, name A8, value F10.4, sigma F12.5), byte for byte wherever a number fits its
    column with a blank before it. Where TPOINT's column would be full and run into the field
    before it (10,000 or more observations, ``T10000``; a sky RMS of 1000 arcsec or more; an
    8-letter name with a value of 1000 arcsec or more; a sigma of 1e5 arcsec or more), one
    blank is put in and the number written whole: readers that split at blanks (this one,
    RTS2's) read every line, and the fields are never run together. A number :func:`read_model`
    would refuse (a value beyond +-10 deg, a count above :data:`MODEL_OBS_MAX`, a sky RMS above
    180 deg, a non-finite or negative sigma, an unknown or repeated term) is a one-line
    InputError naming ``where``, and nothing is written."""
    lines = [
        _writable(model, where),
        _joined(
            model.method,
            f"{int(model.n_obs):5d}",
            f"{float(model.sky_rms_arcsec):9.4f}",
            f"{float(model.refraction[0]):9.3f}",
            f"{float(model.refraction[1]):9.4f}",
        ),
    ]
    for t in model.terms:
        flag = ("&" if t.parallel else " ") + ("=" if t.fixed else " ")
        fields = [(flag + t.tpoint).ljust(10), f"{float(t.value_arcsec):+10.4f}"]
        if not t.fixed:
            fields.append(f"{float(t.sigma_arcsec or 0.0):12.5f}")
        lines.append(_joined(*fields))
    lines.append("END")
    return "\n".join(lines) + "\n"


def write_model(path: str | Path, model: TpointModelFile) -> None:
    """Write :func:`model_text` to ``path`` atomically (complete or not at all)."""

    atomic_write_text(path, model_text(model, where=str(path)))


def model_params(
    model: TpointModelFile, azimuth_zero: str = "north", path: str | None = None
) -> tuple[tuple[str, ...], dict[str, float]]:
    """The project's parameter list (the fitted terms, in file order) and fixed values
    (``{NAME: arcsec}``, the ``=`` terms, in the project's sign) of a model file, for a session
    whose azimuth was read with ``azimuth_zero``. A fixed term held at zero is simply left out
    of the fit (it is zero in the model anyway). Raises InputError for a term with no
    equivalent in that convention (NRX, NRY, CRX, CRY of a south-based file)."""

    params: list[str] = []
    fixed: dict[str, float] = {}
    for t in model.terms:
        sign = tpoint_sign(t.name, azimuth_zero)
        if sign is None:
            raise InputError(
                located(
                    path,
                    None,
                    None,
                    f"TPOINT's {t.tpoint} on a file read with --azimuth-zero {azimuth_zero} is "
                    "not a term of the reflected azimuth (its azimuth and elevation parts "
                    "change differently)",
                    "read the INDAT file north-based (TPOINT's own convention) or drop the term",
                )
            )
        if t.fixed:
            if t.value_arcsec != 0.0:
                fixed[t.name] = sign * t.value_arcsec
        else:
            params.append(t.name)
    return tuple(params), fixed


def fit_model(
    estimate: Any,
    n_used: int,
    azimuth_zero: str = "north",
    caption: str = "",
    template: TpointModelFile | None = None,
    fixed_arcsec: dict[str, float] | None = None,
) -> tuple[TpointModelFile, list[str]]:
    """A fit as a TPOINT model file in TPOINT's names, signs and sigma convention, and the
    parameters left out (INS terms, terms without a TPOINT name, undetermined ones): the
    estimate's terms through :func:`model_from_terms` (which a saved calibration's
    ``--tpoint-model`` uses too, so the two routes write the same file)."""
    model = estimate.model
    params = estimate.params_arcsec()
    det = (
        [True] * model.k
        if estimate.determined is None
        else [bool(d) for d in np.asarray(estimate.determined)]
    )
    terms = {
        name: (params[name]["value"], params[name]["sigma"], det[j])
        for j, name in enumerate(model.params)
    }
    sky = estimate.sky_rms_arcsec
    return model_from_terms(
        terms,
        n_used,
        noise_estimated=noise_estimated(estimate),
        sky_rms_arcsec=float(sky) if sky is not None else 0.0,
        azimuth_zero=azimuth_zero,
        caption=caption,
        template=template,
        fixed_arcsec=fixed_arcsec,
    )


def noise_estimated(estimate: Any) -> bool:
    """Whether a fit's noise level was estimated from its residuals (``info["noise"]``
    "estimated ..."), not taken from the session's sigmas: TPOINT's sigma convention then
    rescales the sigmas (:func:`model_from_terms`)."""
    return str((estimate.info or {}).get("noise", "estimated")).startswith("estimated")


def model_from_terms(
    terms: dict[str, tuple[float, float | None, bool]],
    n_used: int,
    *,
    noise_estimated: bool,
    sky_rms_arcsec: float,
    azimuth_zero: str = "north",
    caption: str = "",
    template: TpointModelFile | None = None,
    fixed_arcsec: dict[str, float] | None = None,
) -> tuple[TpointModelFile, list[str]]:
    """The TPOINT model file of a fit's terms ``{NAME: (value, sigma, determined)}`` (arcsec,
    the project's signs, every parameter of the fit in its order, INS terms included), and
    the parameters left out (INS terms, terms without a TPOINT name, undetermined ones).

    Signs: :func:`inscal_fg.terms.tpoint_sign` for the sessions' ``azimuth_zero``. Sigmas:
    TPOINT's printed sigma is ``sqrt(diag((J^T J)^-1))`` times its sky RMS
    ``sqrt(sum r^2 / N)``; ours, when the noise was estimated (``noise_estimated``), is that
    times ``s0 = sqrt(sum r^2 / (2N - k))``, so ours are multiplied by ``sqrt((2N - k) / N)``
    (``N = n_used`` sightings, ``k`` parameters). With sigmas given in the session the
    session's sigmas are kept (TPOINT has no such mode). The ``T`` line carries ``n_used`` and
    the sky RMS. With a ``template`` (the ``--model`` file) the terms keep its order, spelling
    (``TX10``) and ``&`` flags, its fixed terms are written as fixed (``=``); terms fitted
    beyond it follow."""

    k = len(terms)
    scale = math.sqrt((2 * n_used - k) / n_used) if noise_estimated and n_used > 0 else 1.0
    out: dict[str, ModTerm] = {}
    left_out: list[str] = []
    for name, (value, sig, det) in terms.items():
        if not _is_term_name(name):
            left_out.append(name)  # the INS terms: TPOINT has none
            continue
        term = lookup(name)
        sign = tpoint_sign(name, azimuth_zero)
        if term.tpoint is None or sign is None or not det or sig is None:
            left_out.append(name)
            continue
        out[name] = ModTerm(term.tpoint, sign * value, sig * scale)
    fixed_terms: dict[str, ModTerm] = {}
    for name, value in (fixed_arcsec or {}).items():
        if not _is_term_name(name):
            continue
        sign = tpoint_sign(name, azimuth_zero)
        tp = lookup(name).tpoint
        if sign is not None and tp is not None:
            fixed_terms[name] = ModTerm(tp, sign * value, None, fixed=True)
    ordered: list[ModTerm] = []
    if template is not None:
        for t in template.terms:
            name = t.name
            if name in out:
                m = out.pop(name)
                ordered.append(ModTerm(t.tpoint, m.value_arcsec, m.sigma_arcsec, False, t.parallel))
            elif t.fixed:
                ft = fixed_terms.pop(name, None)
                value = ft.value_arcsec if ft is not None else t.value_arcsec
                ordered.append(ModTerm(t.tpoint, value, None, True, t.parallel))
    ordered.extend(out.values())
    ordered.extend(fixed_terms.values())
    mod = TpointModelFile(
        caption=(caption or (template.caption if template else "inscal_fg fit"))[:80],
        terms=ordered,
        method=template.method if template else "T",
        n_obs=int(n_used),
        sky_rms_arcsec=float(sky_rms_arcsec),
        refraction=template.refraction if template else (0.0, 0.0),
    )
    return mod, left_out


def model_record(model: TpointModelFile) -> dict[str, Any]:
    """A model file as a JSON object (a calibration's ``tpoint_model.template``: the
    ``--model`` file the fit took its terms from); :func:`model_from_record` reads it back."""
    return {
        "caption": model.caption,
        "method": model.method,
        "n_obs": int(model.n_obs),
        "sky_rms_arcsec": float(model.sky_rms_arcsec),
        "refraction": [float(model.refraction[0]), float(model.refraction[1])],
        "terms": [
            {
                "tpoint": t.tpoint,
                "value_arcsec": float(t.value_arcsec),
                "sigma_arcsec": None if t.sigma_arcsec is None else float(t.sigma_arcsec),
                "fixed": bool(t.fixed),
                "parallel": bool(t.parallel),
            }
            for t in model.terms
        ],
    }


def model_from_record(rec: dict[str, Any]) -> TpointModelFile:
    """:func:`model_record` read back (ValueError, KeyError or TypeError when malformed: also
    for a number :func:`read_model` would refuse, such as a value beyond +-10 deg or a count
    that is not a whole number)."""

    terms = []
    try:
        for t in rec["terms"]:
            sig = t.get("sigma_arcsec")
            term = ModTerm(
                str(t["tpoint"]),
                float(t["value_arcsec"]),
                None if sig is None else float(sig),
                bool(t.get("fixed", False)),
                bool(t.get("parallel", False)),
            )
            from_tpoint(term.tpoint)  # an unknown name is malformed
            terms.append(term)
        a, b = rec.get("refraction") or (0.0, 0.0)
        n_obs = rec.get("n_obs", 0)
        if isinstance(n_obs, bool) or not isinstance(n_obs, int):
            raise ValueError(f"n_obs {n_obs!r} is not a whole number")
        model = TpointModelFile(
            caption=str(rec.get("caption", "")),
            terms=terms,
            method=str(rec.get("method", "T")),
            n_obs=n_obs,
            sky_rms_arcsec=float(rec.get("sky_rms_arcsec", 0.0)),
            refraction=(float(a), float(b)),
        )
    except OverflowError as err:  # float() of an integer beyond 1e308
        raise ValueError(str(err)) from None
    _writable(model, "template", "a model file's record holds what read_model accepts")
    return model


def _is_term_name(name: str) -> bool:

    return is_term(name)
