"""The fast session reader (pyarrow's CSV reader, text kept on pyarrow's arrays, whole-column
checks) against the careful one (Python's csv module, every cell as text) and against the
per-cell code it replaces: the same sessions, warnings and one-line errors.

Each file is read both ways: :func:`read_session` (which takes the fast path when the file is
plain) and :func:`inscal_fg.session._read_careful` (the reference reader). Where a file must go
the fast way, the careful reader is switched off to prove it.
"""

from __future__ import annotations

import random

import numpy as np
import pandas as pd
import pytest
from inscal_fg.errors import InputError
from inscal_fg.session import _Cells, _parse_utc, _read_careful, _stripped, read_session

from inscal_fg import frames, limits
from inscal_fg import session as session_mod

DEG = np.pi / 180.0
TEXT = pd.StringDtype("pyarrow", na_value=np.nan)  # what the fast reader gives a text column


def base_table(n: int = 8, seed: int = 3) -> pd.DataFrame:
    """A consistent session table (readings predicted from the references) with text columns:
    ``utc`` first, a pass label and a star label (the reference is given, so the star column is
    only carried)."""
    rng = np.random.default_rng(seed)
    ref_az = rng.uniform(0.0, 2 * np.pi, n)
    ref_el = rng.uniform(10 * DEG, 70 * DEG, n)
    roll = rng.uniform(-5 * DEG, 5 * DEG, n)
    pitch = rng.uniform(-3 * DEG, 3 * DEG, n)
    heading = rng.uniform(0.0, 2 * np.pi, n)
    model = frames.Model("euler")
    x = frames.params_vector(model, {"droll": 30.0, "g": 12.0})
    az, el, _ = frames.predict_reading(ref_az, ref_el, roll, pitch, heading, x, model)
    utc = pd.date_range("2024-05-01T20:00:00", periods=n, freq="3s")
    return pd.DataFrame(
        {
            "utc": utc.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
            "pass_id": [f"p{i // 3}" for i in range(n)],
            "star": ["Vega", "Deneb", "Altair", "Vega"] * (n // 4) + ["Vega"] * (n % 4),
            "theo_az_deg": az / DEG,
            "theo_el_deg": el / DEG,
            "ins_roll_deg": roll / DEG,
            "ins_pitch_deg": pitch / DEG,
            "ins_heading_deg": heading / DEG,
            "ref_az_deg": ref_az / DEG,
            "ref_el_deg": ref_el / DEG,
        }
    )


def csv_text(df: pd.DataFrame, sep: str = ",", eol: str = "\n") -> str:
    return df.to_csv(index=False, sep=sep, lineterminator=eol)


def outcome(out) -> object:
    """What a reading gave, comparable bit for bit: the error text, or every array (bytes and
    dtype), the extra columns and the warnings."""
    if isinstance(out, InputError):
        return ("error", str(out))
    s = out
    arrays = {}
    for k in ("row", "t_s", "theo_az", "theo_el", "roll", "pitch", "heading", "ref_az", "ref_el",
              "utc", "sigma_az", "sigma_el", "pass_id", "star"):  # fmt: skip
        a = getattr(s, k)
        arrays[k] = None if a is None else (a.dtype.str, a.tolist(), a.tobytes())
    extra = None if s.extra is None else s.extra.astype(str).to_dict("list")
    return ("session", arrays, extra, s.warnings)


def both_ways(tmp_path, data: bytes, name: str = "s.csv"):
    """(read_session's outcome, the careful reader's outcome) of a file holding ``data``."""
    path = tmp_path / name
    path.write_bytes(data)
    try:
        fast = read_session(path)
    except InputError as err:
        fast = err
    try:
        text = data.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError:
        return outcome(fast), None
    try:
        careful = _read_careful(text, str(path), False)
    except InputError as err:
        careful = err
    return outcome(fast), outcome(careful)


def no_careful_reader(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the careful reader was used")

    monkeypatch.setattr(session_mod, "_read_careful", refuse)


def with_utc(texts: list[str]) -> pd.DataFrame:
    df = base_table(len(texts))
    df["utc"] = texts
    return df


# --------------------------------------------------------------------------------------------
# Files plain enough for the fast path: the same session as the careful reader, no fallback
# --------------------------------------------------------------------------------------------
PLAIN = {
    "plain": lambda: csv_text(base_table()).encode(),
    "bom": lambda: b"\xef\xbb\xbf" + csv_text(base_table()).encode(),
    "crlf": lambda: csv_text(base_table(), eol="\r\n").encode(),
    "no final newline": lambda: csv_text(base_table()).rstrip("\n").encode(),
    "semicolons": lambda: csv_text(base_table(), sep=";").encode(),
    "tabs": lambda: csv_text(base_table(), sep="\t").encode(),
    "spaces around cells": lambda: csv_text(base_table()).replace(",", " , ").encode(),
    "indented lines": lambda: csv_text(base_table()).replace("\n2024", "\n  2024").encode(),
    "unicode labels and spaces": lambda: csv_text(
        base_table().assign(star=["\u00a0V\u00e9ga\u3000", "Deneb\u2009", "\u03b1 Lyr", "x"] * 2)
    ).encode(),
    "fractions of every length": lambda: csv_text(
        with_utc([f"2024-05-01T20:00:0{i}{'.' + '7' * i if i else ''}Z" for i in range(8)])
    ).encode(),
    "zones and no zone": lambda: csv_text(
        with_utc(
            [
                "2024-05-01T20:00:00Z",
                "2024-05-01T22:00:01+02:00",
                "2024-05-01 20:00:02",
                "2024-05-01T15:30:03-0430",
                "2024-05-01T21:00:04.5+01",
                "2024-05-01T20:00:05",
                "2024-05-01T20:00:06.123456789Z",
                "2024-05-01T20:00:07.25",
            ]
        )  # fmt: skip
    ).encode(),
    "unicode spaces around times": lambda: csv_text(
        base_table().assign(utc=lambda d: "\u00a0" + d["utc"] + "\u2003")
    ).encode(),
    "empty star labels": lambda: csv_text(
        base_table().assign(star=["", "A", "", "B"] * 2)
    ).encode(),
}


@pytest.mark.parametrize("case", list(PLAIN))
def test_plain_files_read_fast_give_the_careful_readers_session(tmp_path, monkeypatch, case):
    data = PLAIN[case]()
    fast, careful = both_ways(tmp_path, data)
    assert fast[0] == "session", fast
    assert fast == careful
    no_careful_reader(monkeypatch)
    assert outcome(read_session(tmp_path / "s.csv")) == fast  # no fallback was needed


# --------------------------------------------------------------------------------------------
# Files the fast path must leave to the careful reader, or refuse with the same message
# --------------------------------------------------------------------------------------------
def _lines(df: pd.DataFrame) -> list[str]:
    return csv_text(df).splitlines(keepends=True)


def _insert(df: pd.DataFrame, at: int, line: str) -> bytes:
    lines = _lines(df)
    return "".join(lines[:at] + [line] + lines[at:]).encode()


def _comment_with_fields(df: pd.DataFrame) -> str:
    """A comment line with the header's number of fields whose first field is text."""
    return "# 2024-05-01T19:59:59Z," + ",".join(["0"] * (df.shape[1] - 1)) + "\n"


OTHERS = {
    "quoted fields": lambda: csv_text(base_table()).replace("Deneb", '"Deneb"').encode(),
    "quoted line break": lambda: csv_text(base_table()).replace("Deneb", '"Den\neb"').encode(),
    "blank line": lambda: _insert(base_table(), 3, "\n"),
    "blank line crlf": lambda: (
        csv_text(base_table(), eol="\r\n").replace("\r\n", "\r\n\r\n", 2).encode()
    ),
    "spaces-only line": lambda: _insert(base_table(), 3, "   \t \n"),
    "delimiters-only line": lambda: _insert(base_table(), 3, "," * 9 + "\n"),
    "trailing blank lines": lambda: csv_text(base_table()).encode() + b"\n\n",
    "comment line": lambda: _insert(base_table(), 2, "# a note\n"),
    "comment first": lambda: _insert(base_table(), 0, "# ship log\n"),
    "comment line with all fields, text first": lambda: _insert(
        base_table(), 4, _comment_with_fields(base_table())
    ),
    "indented comment with all fields": lambda: _insert(
        base_table(), 4, "   " + _comment_with_fields(base_table())
    ),
    "comment with all fields, label first": lambda: (
        csv_text(base_table()[["pass_id"] + [c for c in base_table().columns if c != "pass_id"]])
        .replace("\np1,", "\n#p1,", 1)
        .encode()
    ),
    "lone CR": lambda: csv_text(base_table()).replace("\n", "\r", 3).encode(),
    "a row one field short": lambda: csv_text(base_table()).replace(",Deneb,", ",", 1).encode(),
    "a row one field long": lambda: (
        csv_text(base_table()).replace(",Deneb,", ",Deneb,,", 1).encode()
    ),
    "latin-1": lambda: csv_text(base_table().assign(star="V\u00e9ga")).encode("latin-1"),
    "NUL": lambda: csv_text(base_table()).replace("Deneb", "Den\x00eb").encode(),
}


def _cell(df: pd.DataFrame, i: int, column: str, value: str) -> bytes:
    out = df.astype(object)
    out.loc[i, column] = value
    return csv_text(out).encode()


BAD_CELLS = [
    ("theo_el_deg", ""),
    ("theo_el_deg", "nan"),
    ("theo_el_deg", "NaN"),
    ("ins_roll_deg", "inf"),
    ("ins_roll_deg", "-Infinity"),
    ("ref_az_deg", "1_0"),
    ("ref_az_deg", "0x10"),
    ("ref_az_deg", "\u0661\u0662"),  # other scripts' digits: float() takes them, we do not
    ("ref_el_deg", "95"),
    ("utc", ""),
    ("utc", "   "),
    ("utc", "yesterday"),
    ("utc", "2024-02-30T20:00:00Z"),
    ("utc", "2024-05-01T24:00:00Z"),
    ("utc", "2016-12-31T23:59:60Z"),
    ("utc", "2016-12-31T23:59:60.5+00:00"),
    ("utc", "1700-05-01T20:00:00Z"),
    ("utc", "2300-05-01T20:00:00Z"),
    ("utc", "+2024-05-01T20:00:00Z"),
    ("utc", "02024-05-01T20:00:00Z"),
    ("utc", "2024-05-01t20:00:00z"),
    ("utc", "2024-05-01T20:00:00+25:00"),
    ("utc", "2024-05-01T20:00:00,5Z"),
    ("utc", "2024-05-01T20:00:00.Z"),
    ("utc", "2024-05-01T20:00:00.1234567891Z"),
    ("utc", "2024-05-01"),
    ("utc", "2024-5-1T20:00:00"),
    ("utc", "20240501T200000Z"),
    ("utc", "1e9"),
    ("pass_id", ""),
    ("star", "  "),
]


@pytest.mark.parametrize("case", list(OTHERS))
def test_other_files_give_what_the_careful_reader_gives(tmp_path, case):
    fast, careful = both_ways(tmp_path, OTHERS[case]())
    if careful is None:  # not UTF-8: only read_session can say so
        assert fast[0] == "error" and "not UTF-8" in fast[1]
    elif case == "NUL":  # a NUL byte is not text: refused before either reader
        assert fast[0] == "error" and ":3:star: a NUL byte (0x00, byte " in fast[1]
        assert "in 'Den\\x00eb': this is not CSV text" in fast[1]
    else:
        assert fast == careful


@pytest.mark.parametrize("column, value", BAD_CELLS)
@pytest.mark.parametrize("row", [0, 5])
def test_odd_cells_give_what_the_careful_reader_gives(tmp_path, column, value, row):
    """Each odd cell in the first row and in a later one: the same session (the cell was fine
    after all) or the same one-line message naming the same row and column."""
    fast, careful = both_ways(tmp_path, _cell(base_table(), row, column, value))
    assert fast == careful
    if fast[0] == "error":
        assert f"s.csv:{row + 2}:" in fast[1] and "\n" not in fast[1]


def test_times_written_many_ways_in_one_column(tmp_path, monkeypatch):
    """Fractions of 0-9 digits, zones Z, +HH:MM, -HHMM, +HH and none, T or a space, in one
    column: read fast, the careful reader's session (pandas' ISO 8601 parser cell by cell),
    and the instants written, to the nanosecond."""
    rng = np.random.default_rng(7)
    start = np.datetime64("2024-05-01T20:00:00", "ns").astype(np.int64)
    texts, want = [], []
    for i in range(60):
        digits = int(rng.integers(0, 10))
        step = 10 ** (9 - digits)  # the instant has exactly the digits written
        t_ns = start + i * 10**9 + int(rng.integers(0, 10**9 // step)) * step
        zone_h, zone_m = int(rng.integers(-12, 13)), int(rng.choice([0, 30, 45]))
        kind = i % 5
        if kind in (0, 4):  # "Z" or no zone: UTC
            zone_h = zone_m = 0
        if kind == 3:  # "+HH": whole hours
            zone_m = 0
        sign = -1 if zone_h < 0 else 1
        local = t_ns + sign * (abs(zone_h) * 3600 + zone_m * 60) * 10**9
        whole = str(np.datetime64(int(local // 10**9), "s")).replace("T", "T" if i % 2 else " ")
        fraction = f"{int(local % 10**9):09d}"[:digits]
        zs = "+" if sign > 0 else "-"
        zone = ["Z", f"{zs}{abs(zone_h):02d}:{zone_m:02d}", f"{zs}{abs(zone_h):02d}{zone_m:02d}",
                f"{zs}{abs(zone_h):02d}", ""][kind]  # fmt: skip
        texts.append(whole + ("." + fraction if digits else "") + zone)
        want.append(t_ns)
    fast, careful = both_ways(tmp_path, csv_text(with_utc(texts)).encode())
    assert fast == careful and fast[0] == "session"
    no_careful_reader(monkeypatch)
    s = read_session(tmp_path / "s.csv")
    assert np.array_equal(s.utc.astype(np.int64), np.array(want)), texts


# --------------------------------------------------------------------------------------------
# The pieces: pyarrow's text kernels against the per-cell Python they replace
# --------------------------------------------------------------------------------------------
def test_pyarrow_strip_trims_exactly_what_str_strip_trims():
    """Every code point of the Basic Multilingual Plane and a sample beyond it, alone and
    around text, on both sides: pandas' ``str.strip`` on pyarrow's strings (the fast reader's)
    is Python's ``str.strip`` (the careful reader's)."""
    points = [c for c in range(0x10000) if not 0xD800 <= c < 0xE000]
    points += list(range(0x10000, 0x110000, 997))
    cells = [chr(c) for c in points] + [chr(c) + "a b" + chr(c) for c in points]
    got = _stripped(pd.Series(cells, dtype=TEXT)).tolist()
    assert got == [c.strip() for c in cells]


def test_strip_skipped_only_where_it_changes_nothing():
    """:func:`_may_need_strip` (the first and last byte of each cell) says False only when
    ``str.strip`` changes no cell: its byte tables hold the UTF-8 ends of every character
    ``str.strip`` trims (all of them: every code point is looked at), and on columns of pyarrow
    strings (sliced, chunked, with missing and empty cells) it agrees with stripping."""
    import pyarrow as pa

    spaces = [chr(c) for c in range(0x110000) if chr(c).isspace()]
    assert spaces == session_mod._SPACES
    for ch in spaces:
        assert session_mod._SPACE_FIRST_BYTE[ch.encode()[0]]
        assert session_mod._SPACE_LAST_BYTE[ch.encode()[-1]]
    rng = np.random.default_rng(5)
    alphabet = ["a", "\u00e9", "\u4e2d", "\U0001f600", " ", "\t", "\u00a0", "\u3000", "\u2029",
                "\u00c2", "\u0160", "\u20ac", ""]  # fmt: skip
    for _ in range(300):
        cells = ["".join(rng.choice(alphabet, size=int(rng.integers(0, 4)))) for _ in range(6)]
        cells = [None if rng.random() < 0.1 else c for c in cells]
        arrow = pa.chunked_array(
            [pa.array(cells[:3], pa.string()), pa.array(cells[3:], pa.string())]
        )
        if rng.random() < 0.5:
            arrow = arrow.cast(pa.large_string())
        series = pd.Series(pd.array(arrow, dtype=TEXT)).iloc[int(rng.integers(0, 2)) :]
        changes = any(c is not None and c.strip() != c for c in series.tolist() if c == c)
        if changes:
            assert session_mod._may_need_strip(series), cells
        assert _stripped(series).tolist() == [
            "" if c is None or c != c else c.strip() for c in series.tolist()
        ]


def test_coded_text_columns_are_the_stripped_cells(monkeypatch):
    """:meth:`_Cells.coded` (pyarrow's dictionary encoding) gives ``uniques[codes]`` equal to
    the stripped cells, the distinct texts in order of first appearance, for pyarrow strings,
    Python objects (missing cells, numbers) and texts that meet only once stripped."""
    cells = [" Vega", "Vega", "Deneb\u00a0", None, "", "\u3000Altair", "Vega ", 7, "Deneb", np.nan]
    for series in (pd.Series(cells, dtype=object), pd.Series(cells[:7], dtype=TEXT)):
        c = _Cells(pd.DataFrame({"star": series}), "f.csv", np.arange(len(series)) + 2)
        codes, uniques = c.coded("star", allow_empty=True)
        want = _stripped(series).tolist()
        assert uniques[codes].tolist() == want
        assert uniques.tolist() == list(dict.fromkeys(want))
        with pytest.raises(InputError) as e:
            c.coded("star")
        assert str(e.value).startswith("f.csv:5:star: empty value")
    # without pyarrow's strings (a lone surrogate cannot be UTF-8) pandas' factorize decides
    odd = pd.Series(["a\udc80", "b", "a\udc80 "], dtype=object)
    c = _Cells(pd.DataFrame({"star": odd}), "f.csv", np.arange(3) + 2)
    codes, uniques = c.coded("star")
    assert uniques[codes].tolist() == ["a\udc80", "b", "a\udc80"]


def _old_year_check(stripped: pd.Series) -> bool:
    """The per-cell check of the year as written, as :func:`_parse_utc` makes it."""
    years = pd.to_numeric(session_mod._extract(stripped, session_mod._YEAR), errors="coerce")
    values = years.fillna(2000.0).to_numpy(dtype=float)
    lo, hi = limits.UTC_YEARS
    return bool(np.all((values >= lo) & (values <= hi)))


def test_years_in_range_only_when_the_cell_by_cell_check_passes():
    rng = np.random.default_rng(11)
    samples = []
    for _ in range(300):
        year = int(rng.choice([1799, 1800, 1801, 2024, 2199, 2200, 2201, 99, 12024]))
        sep = str(rng.choice(["-", "", "/", "T"]))
        sign = str(rng.choice(["", "", "+", "-", " "]))
        samples.append(f"{sign}{year:04d}{sep}05-01T20:00:00Z")
    samples += ["", "x2024-05-01", "2024", "2024-", "\u0662\u0660\u0662\u0664-05-01"]
    for _ in range(60):
        column = list(rng.choice(samples, size=int(rng.integers(1, 6))))
        stripped = pd.Series(column, dtype=TEXT).str.strip()
        fast = session_mod._years_in_range(stripped)
        if fast:
            assert _old_year_check(stripped), column
        plain = all(len(c) > 4 and c[:4].isascii() and c[:4].isdigit() and c[4] == "-"
                    for c in stripped.tolist())  # fmt: skip
        if plain:  # then the quick check is sure either way
            assert fast == _old_year_check(stripped), column
    assert session_mod._years_in_range(pd.Series(["2024-05-01T20:00:00Z"], dtype=object)) is False


def test_parse_utc_on_pyarrow_strings_is_parse_utc_on_python_strings():
    """The fast reader hands :func:`_parse_utc` pyarrow strings, the careful one Python
    strings: the same instants or the same message, cell for cell."""
    cells = ["2024-05-01T20:00:00Z", "2024-05-01 20:00:00.5", "2024-05-01T22:00:00+02:00",
             "2024-05-01T20:00:00.123456789", "2024-05-01T20:00:00.1234567899Z",
             "2024-05-01T20:00:00.", "2024-05-01T20", "2024-05-01", "2024-5-1T20:00:00",
             "2024-05-01T20:00:00 +01:00", "2024-05-01T20:00:00-00:00"]  # fmt: skip
    refused = ["2024-02-30T00:00:00", "2016-12-31T23:59:60Z", "2024-05-01T20:00:00UTC",
               "tomorrow", "2024-05-01T20:00:00+24:00", "1677-01-01T00:00:00"]  # fmt: skip

    def parse(values, dtype):
        series = pd.Series(values, dtype=dtype)
        c = _Cells(pd.DataFrame({"utc": series}), "f.csv", np.arange(len(series)) + 2)
        try:
            return _parse_utc(c).tolist()
        except InputError as err:
            return str(err)

    for values in [cells] + [cells[:3] + [bad] for bad in refused]:
        assert parse(values, TEXT) == parse(values, object), values


def _logger_times(rng, n: int, zulu: bool, valid: bool = False) -> list[str]:
    """Times in the logger form ``YYYY-MM-DD[T ]HH:MM:SS[.f]``: fields at and beyond their
    limits (day 0-32 in every month, hour 24, minute 60, leap seconds, leap years), or
    ``valid`` ones only. ``rng``: a seeded ``random.Random``."""
    out = []
    for _ in range(n):
        year = rng.choice([1800, 1900, 2000, 2023, 2024, 2100, 2200, rng.randint(1800, 2200)])
        if valid:
            month, day = rng.randint(1, 12), rng.randint(1, 28)
            hour, minute, second = rng.randint(0, 23), rng.randint(0, 59), rng.randint(0, 59)
        else:
            month, day = rng.randint(0, 13), rng.choice([0, 1, 15, 28, 29, 30, 31, 32])
            hour, minute, second = (rng.choice([0, 12, lim - 1, lim]) for lim in (24, 60, 60))
        digits = rng.randint(0, 9)
        fraction = "." + "".join(rng.choice("0123456789") for _ in range(digits)) if digits else ""
        sep = "T" if rng.random() < 0.7 else " "
        text = f"{year:04d}-{month:02d}-{day:02d}{sep}{hour:02d}:{minute:02d}:{second:02d}"
        out.append(text + fraction + ("Z" if zulu else ""))
    return out


def test_utc_by_pyarrow_is_pandas_parser_on_the_logger_form():
    """Cell by cell and in columns: pyarrow's parser accepts a time of the logger form exactly
    when pandas' ISO 8601 parser does (the reader's reference), and gives the same instant."""
    from inscal_fg.session import _utc_by_pyarrow

    def pandas_ns(cells):
        parsed = pd.to_datetime(pd.Series(cells, dtype=object), format="ISO8601", utc=True,
                                errors="coerce")  # fmt: skip
        if parsed.isna().any():
            return None
        return parsed.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy(dtype="datetime64[ns]")

    rng = random.Random(2024)
    accepted = 0
    for zulu in (False, True):
        cells = _logger_times(rng, 250, zulu)
        each = pd.to_datetime(
            pd.Series(cells, dtype=object), format="ISO8601", utc=True, errors="coerce"
        )  # fmt: skip (each cell on its own)
        for cell, want in zip(cells, each, strict=True):
            quick = _utc_by_pyarrow(pd.Series([cell], dtype=TEXT))
            assert (quick is None) == pd.isna(want), cell
            if quick is not None:
                assert quick[0] == want.tz_convert(None).to_datetime64(), cell
                accepted += 1
        for _ in range(30):
            column = _logger_times(rng, 200, zulu, valid=True)
            if rng.random() < 0.5:
                column += _logger_times(rng, 2, zulu)
            quick = _utc_by_pyarrow(pd.Series(column, dtype=TEXT))
            want = pandas_ns(column)
            assert (quick is None) == (want is None), column
            if quick is not None:
                assert np.array_equal(quick, want)
    assert accepted > 50  # (the edges refused, the rest read by pyarrow)
    # other forms and mixtures are left to pandas' parser
    others = [["2024-05-01T20:00:00Z", "2024-05-01T20:00:01"], ["2024-05-01T20:00:00+00:00"],
              ["2024-05-01T20:00:00."], ["2024-05-01T20:00:00.1234567890"], ["2024-05-01"],
              ["2024-05-01T20:00"], ["2024-05-01t20:00:00"], ["2024-5-01T20:00:00"]]  # fmt: skip
    for column in others:
        assert _utc_by_pyarrow(pd.Series(column, dtype=TEXT)) is None, column


def test_star_names_resolved_once_each_with_the_first_row_of_each(tmp_path):
    """A catalogue session: each distinct name looked up once; an unknown name is reported at
    its first row, a double star's warning names its first row (as before: rows of the file)."""
    n = 12
    df = pd.DataFrame(
        {
            "utc": pd.date_range("2024-05-01T20:00:00", periods=n, freq="5s").strftime(
                "%Y-%m-%dT%H:%M:%SZ"
            ),
            "star": ["Vega", " Deneb", "Vega", "Sirius", "Deneb ", "Vega"] * 2,
            "theo_az_deg": 10.0,
            "theo_el_deg": 30.0,
            "ins_roll_deg": 0.0,
            "ins_pitch_deg": 0.0,
            "ins_heading_deg": 0.0,
            "lat_deg": 43.0,
            "lon_deg": 5.0,
            "height_m": 10.0,
        }
    )
    fast, careful = both_ways(tmp_path, csv_text(df).encode())
    assert fast == careful and fast[0] == "session"
    assert any(":5:star: Sirius:" in w for w in fast[3])
    assert fast[1]["star"][1][:6] == ["Vega", "Deneb", "Vega", "Sirius", "Deneb", "Vega"]
    bad = df.astype(object)
    bad.loc[[7, 9], "star"] = "Vegaa"
    fast, careful = both_ways(tmp_path, csv_text(bad).encode(), "bad.csv")
    assert fast == careful
    assert fast[1].startswith(f"{tmp_path / 'bad.csv'}:9:star: star 'Vegaa' is not in")


def test_scan_of_a_mapped_file_in_slices_is_the_scan_of_its_bytes(tmp_path, monkeypatch):
    """:func:`_scan` over a memory-mapped file in slices (tiny slices here, so that CR LF pairs,
    quotes and non-ASCII bytes fall on their edges) gives what the bytes methods give on the
    whole byte string; so does :func:`_count`."""
    import mmap

    rng = random.Random(13)
    alphabet = [b"a", b",", b"\r", b"\n", b"\r\n", b'"', b"\x00", "\u00e9".encode(), b" "]
    path = tmp_path / "bytes.csv"
    for _ in range(150):
        data = b"".join(rng.choice(alphabet) for _ in range(rng.randint(1, 40)))
        path.write_bytes(data)
        with open(path, "rb") as fh:
            mapped = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        for step in (1, 2, 3, 5, 64):
            monkeypatch.setattr(session_mod, "_SCAN_STEP", step)
            assert session_mod._scan(mapped) == session_mod._scan(data), (data, step)
            for start in (0, 1, 4):
                assert session_mod._count(mapped, b",", start) == data.count(b",", start)
        mapped.close()
    assert session_mod._mapped(str(path)).__class__ is mmap.mmap
    path.write_bytes(b"")
    assert session_mod._mapped(str(path)) == b""  # an empty file cannot be mapped
