"""Issue 25: hand-made hostile sessions through ``compare``, and the session reader's messages.

Every session here is written by hand (a few rows of the bundled example session, edited), run
through the real entry point in-process (``compare.main(argv)``) and held to the exit-code
contract: 0, 2 (bad input) or 3 (no estimate), never 1; no traceback; a failed run prints one
``error:`` line (bad input: that line alone), printable (control characters escaped) and of
bounded length, and writes no output. The FIFO and ``/dev/zero`` run in a subprocess with a
timeout (a hang there would otherwise stop the test run)."""

from __future__ import annotations

import gzip
import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from inscal_fg.catalog import resolve_star
from inscal_fg.errors import InputError, quoted, shortened
from inscal_fg.session import read_session

from inscal_fg import compare
from inscal_fg import session as session_mod

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "inscal_fg" / "data" / "example_session.csv"
MAX_LINE = 600
"""The longest stderr line accepted here (a 100,000-character cell gives no longer message)."""


@pytest.fixture(scope="module")
def example() -> pd.DataFrame:
    """The first 40 rows of the example session, every cell as the text in the file."""
    return pd.read_csv(EXAMPLE, dtype=str, nrows=40, keep_default_na=False)


def _text(df: pd.DataFrame) -> str:
    return df.to_csv(index=False, lineterminator="\n")


def _write(tmp_path: Path, data: str | bytes, name: str = "s.csv") -> str:
    p = tmp_path / name
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    return str(p)


def _run(capsys, tmp_path: Path, path: str, *more: str) -> tuple[int, str]:
    """``compare PATH --quiet --json OUT MORE...``: (exit code, stderr), held to the contract."""
    out = tmp_path / "out.json"
    out.unlink(missing_ok=True)
    capsys.readouterr()
    rc = compare.main([path, "--quiet", "--json", str(out), *more])
    err = capsys.readouterr().err
    assert rc in (0, 2, 3), (rc, err)
    assert "Traceback" not in err, err
    lines = err.splitlines()
    for ln in lines:
        assert ln.isprintable(), ln  # control characters escaped, never raw
        assert len(ln) <= MAX_LINE, ln[:300]
    if rc == 0:
        assert out.is_file()
        return rc, err
    assert not out.exists(), "an output written by a failed run"
    assert lines and lines[-1].startswith("error: "), err
    assert sum(ln.startswith("error:") for ln in lines) == 1, err
    if rc == 2:  # refused input: the error's line alone
        assert len(lines) == 1, err
    else:  # no estimate: the reading's warnings may come first (they say why)
        assert all(ln.startswith("warning: ") for ln in lines[:-1]), err
    return rc, lines[-1]


def _edit(df: pd.DataFrame, row: int, column: str, value: str) -> pd.DataFrame:
    out = df.copy()
    out.loc[row, column] = value
    return out


# ---- 1. user text in messages: escaped, bounded ----------------------------------------------
def test_a_control_character_in_a_header_name_is_shown_escaped(tmp_path, capsys, example):
    """The colleague's case: header ``theo_az_deg<BEL>`` was printed raw."""
    df = example.rename(columns={"theo_az_deg": "theo_az_deg\x07"})
    rc, msg = _run(capsys, tmp_path, _write(tmp_path, _text(df)))
    assert rc == 2
    assert "(the file has theo_az_deg\\x07: rename it to theo_az_deg?)" in msg
    assert "\x07" not in msg


def test_an_escape_sequence_in_an_unknown_column_is_escaped_in_its_warning(
    tmp_path, capsys, example
):
    df = example.rename(columns={"temp_c": "temp_c\x1b"})
    rc, err = _run(capsys, tmp_path, _write(tmp_path, _text(df)), "--methods", "kalman_paper")
    assert rc == 0
    assert ":1:temp_c\\x1b: not a session column (did you mean temp_c?)" in err
    assert "\x1b" not in err


def test_a_megabyte_header_cell_gives_a_short_line(tmp_path, capsys, example):
    text = _text(example).replace("theo_az_deg", "theo_az_deg" + "x" * 1_000_000, 1)
    rc, msg = _run(capsys, tmp_path, _write(tmp_path, text))
    assert rc == 2
    assert ":1: a field longer than 131072 characters (a quote not closed" in msg


def test_a_long_column_name_given_twice_is_shortened_with_its_length(tmp_path, capsys, example):
    long = "n" * 100_000
    head, *rows = _text(example).splitlines()
    text = "\n".join([f"{head},{long},{long}"] + [f"{r},1,2" for r in rows]) + "\n"
    rc, msg = _run(capsys, tmp_path, _write(tmp_path, text))
    assert rc == 2
    assert f":1:{'n' * 57}... (100000 characters): column named twice" in msg


@pytest.mark.parametrize(
    "column, value, says",
    [
        ("star", "E" * 100_000, "star 'EEEEEE"),
        ("theo_az_deg", "x" + "9" * 100_000, "'x99999"),
        ("theo_az_deg", "9" * 100_000, "infinite value '99999"),
        ("utc", "2" * 100_000, "is not an ISO 8601 UTC time"),
    ],
)
def test_a_100000_character_cell_is_shown_short_with_its_length(
    tmp_path, capsys, example, column, value, says
):
    rc, msg = _run(capsys, tmp_path, _write(tmp_path, _text(_edit(example, 3, column, value))))
    assert rc == 2
    assert f":5:{column}: " in msg and says in msg and f"({len(value)} characters)" in msg


@pytest.mark.parametrize("star", ["HIP " + "1" * 5000, "1" * 5000])
def test_a_5000_digit_hip_number_is_bad_input_not_a_crash(tmp_path, capsys, example, star):
    """``int()`` of more than 4,300 digits raises ValueError: it was exit 1."""
    rc, msg = _run(capsys, tmp_path, _write(tmp_path, _text(_edit(example, 0, "star", star))))
    assert rc == 2
    assert ":2:star: HIP 1111" in msg and "(5000 characters) is not in the bundled" in msg


def test_quoted_and_shortened_helpers():
    assert quoted("ab\x07") == "'ab\\x07'"
    assert quoted("x" * 10, limit=6) == "'xxx...' (10 characters)"
    assert quoted("it's" * 20, limit=8) == '"it\'si..." (80 characters)'
    assert shortened("a\u202eb\n") == "a\\u202eb\\n"
    assert shortened("y" * 100, limit=10) == "yyyyyyy... (100 characters)"
    with pytest.raises(KeyError, match=r"star '\\x07\\x1b' is not"):
        resolve_star("\x07\x1b")


# ---- 2. files that are not UTF-8 CSV text, and files that are -------------------------------
def _zip_bytes() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("xl/workbook.xml", "<workbook/>")
    return buf.getvalue()


NOT_CSV = {  # name: (the file's bytes from the session text, row, what the message says)
    "utf-16le, no BOM": (lambda t: t.encode("utf-16-le"), 1, "UTF-16LE text without a byte-order"),
    "utf-16be, no BOM": (lambda t: t.encode("utf-16-be"), 1, "UTF-16BE text without a byte-order"),
    "utf-16, BOM": (lambda t: t.encode("utf-16"), 1, "UTF-16 text (byte-order mark FF FE)"),
    "utf-32le, no BOM": (lambda t: t.encode("utf-32-le"), 1, "UTF-32LE text without a byte-order"),
    "utf-32, BOM": (lambda t: t.encode("utf-32"), 1, "UTF-32 text (byte-order mark FF FE 00 00)"),
    "gzip": (lambda t: gzip.compress(t.encode()), 1, "a gzip-compressed file, not a CSV text"),
    "xlsx": (lambda t: _zip_bytes(), 1, "a ZIP archive (an .xlsx or .ods spreadsheet, or a .zip)"),
    "zeros": (lambda t: b"\x00" * 5000, None, "only NUL bytes (5000 bytes of 0x00)"),
    "a NUL in a cell": (
        lambda t: t.replace("Eltanin", "Elt\x00anin", 1).encode(),
        2,
        "star: a NUL byte (0x00, byte",
    ),
    "latin-1 cell": (
        lambda t: t.replace("Eltanin", "Elt\xe4nin", 1).encode("latin-1"),
        2,
        "star: byte \\xe4 (byte",
    ),
    "latin-1 header": (
        lambda t: t.replace("pass_id", "pass_\xefd", 1).encode("latin-1"),
        1,
        "byte \\xef (byte 14 of the file) in the header's field 3 'pass_\\xefd' is not UTF-8",
    ),
    "empty": (lambda t: b"", 1, "the file is empty"),
    "only blank lines": (lambda t: b"\n\n\r\n", 1, "only blank or comment lines"),
    "header only": (lambda t: t.split("\n")[0].encode(), 2, "a header but no sightings"),
    "unclosed quote": (
        lambda t: t.replace("Eltanin", '"Eltanin', 1).encode(),
        2,
        "(a quoted field runs over 40 lines: a quote not closed?)",
    ),
}


@pytest.mark.parametrize("case", list(NOT_CSV))
def test_a_file_that_is_not_a_csv_session_is_one_clear_line(tmp_path, capsys, example, case):
    make, row, says = NOT_CSV[case]
    path = _write(tmp_path, make(_text(example)))
    rc, msg = _run(capsys, tmp_path, path)
    assert rc == 2
    assert msg.startswith(f"error: {path}:{row}:" if row else f"error: {path}: "), msg
    assert says in msg, msg
    if "UTF" in says or "Latin" in msg:
        assert "UTF-8" in msg


@pytest.mark.parametrize(
    "case, make",
    [
        ("UTF-8 with BOM", lambda t: b"\xef\xbb\xbf" + t.encode()),
        ("CRLF", lambda t: t.replace("\n", "\r\n").encode()),
        ("CR only (old Mac)", lambda t: t.replace("\n", "\r").encode()),
        (
            "mixed CRLF and LF",
            lambda t: "".join(
                ln + ("\r\n" if i % 2 else "\n") for i, ln in enumerate(t.splitlines())
            ).encode(),
        ),
    ],
)
def test_line_ends_and_a_utf8_bom_are_read_as_the_plain_file(tmp_path, example, case, make):
    plain = read_session(_write(tmp_path, _text(example), "plain.csv"))
    other = read_session(_write(tmp_path, make(_text(example)), "other.csv"))
    assert other.n == plain.n == 40
    assert list(other.row) == list(plain.row) == list(range(2, 42))
    for name in ("t_s", "theo_az", "theo_el", "roll", "pitch", "heading", "ref_az", "ref_el"):
        np.testing.assert_array_equal(getattr(other, name), getattr(plain, name))
    assert list(other.star) == list(plain.star)


def test_a_folder_and_dev_null_are_one_line(tmp_path, capsys):
    rc, msg = _run(capsys, tmp_path, str(tmp_path))
    assert rc == 2 and "is a folder" in msg
    rc, msg = _run(capsys, tmp_path, "/dev/null")
    assert rc == 2 and "not a regular file" in msg


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_a_fifo_and_dev_zero_are_refused_not_read_for_ever(tmp_path):
    """The peek at the header for an ``instrument`` column opened a FIFO (waiting for a writer
    for ever) and read /dev/zero without end (exit 3, out of memory, or swap)."""
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    code = (
        "import sys; from inscal_fg import compare\n"
        "for p in sys.argv[1:]:\n"
        "    print(compare.main([p, '--quiet']), flush=True)\n"
    )
    paths = [str(fifo)] + (["/dev/zero"] if os.path.exists("/dev/zero") else [])
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run(
        [sys.executable, "-c", code, *paths], capture_output=True, text=True, timeout=120, env=env
    )
    assert done.stdout.split() == ["2"] * len(paths), done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == len(paths) and all("not a regular file" in ln for ln in lines), lines


# ---- 3. hand-made hostile sessions through compare ------------------------------------------
ALL_METHODS = ([], ["--methods", "ekf"], ["--methods", "kalman_paper"], ["--random-walk", "auto"])

HOSTILE_CELLS = [  # (column, value, exit codes allowed, words of the message when refused)
    ("theo_az_deg", "1e308", {2}, "is outside [-36000, 36000]"),
    ("theo_az_deg", "-0.0", {0, 3}, ""),
    ("theo_az_deg", "360.0", {0, 3}, ""),
    ("ins_heading_deg", "-0.0", {0, 3}, ""),
    ("ins_heading_deg", "360.0", {0, 3}, ""),
    ("ins_roll_deg", "1e-320", {0, 3}, ""),
    ("ins_pitch_deg", "4.9e-324", {0, 3}, ""),
    ("theo_el_deg", "90", {0, 3}, ""),
    ("theo_el_deg", "-90", {0, 3}, ""),
    ("ins_roll_deg", "89.999", {2}, "is outside [-60, 60]"),
    ("lat_deg", "-90", {0, 3}, ""),
    ("pressure_hpa", "1e-320", {0, 3}, ""),
    ("t_s", "1e15", {2}, "t_s: 1e+15 is outside"),
    ("pass_id", "1e300", {0}, ""),
    ("star", "Nosuchstar", {2}, "star 'Nosuchstar' is not in the bundled catalogue"),
    ("star", "\u0412\u0435\u0433\u0430", {2}, "star '\u0412\u0435\u0433\u0430' is not in"),
    ("star", "\u7e54\u5973\u4e00", {2}, "is not in the bundled catalogue"),
    ("star", "\U0001f31f", {2}, "is not in the bundled catalogue"),
    ("star", "\u202eageV", {2}, "star '\\u202eageV' is not in"),
    ("utc", "9999-01-01T00:00:00Z", {2}, "utc: 9999 is outside [1800, 2200]"),
    ("utc", "1000-01-01T00:00:00Z", {2}, "utc: 1000 is outside [1800, 2200]"),
]


@pytest.mark.parametrize("column, value, codes, says", HOSTILE_CELLS)
def test_a_hostile_cell(tmp_path, capsys, example, column, value, codes, says):
    path = _write(tmp_path, _text(_edit(example, 5, column, value)))
    for more in ALL_METHODS[:2] if codes != {2} else ALL_METHODS[:1]:  # (all four: SHAPES)
        rc, said = _run(capsys, tmp_path, path, *more)
        assert rc in codes, (more, said)
        if rc == 2:
            assert f":7:{column}: " in said and says in said, said


def _all_rows_like_the_first(df: pd.DataFrame, keep_time: bool) -> pd.DataFrame:
    out = pd.concat([df.iloc[[0]]] * len(df), ignore_index=True)
    if keep_time:
        out["t_s"], out["utc"] = df["t_s"], df["utc"]
    return out


VEGA_RU = "\u0412\u0435\u0433\u0430"

SHAPES = {  # name: (the session from the example's rows, options, exit codes, message words)
    "all rows identical": (lambda d: _all_rows_like_the_first(d, False), [], {0, 3}, "1 sight"),
    "identical but the time": (lambda d: _all_rows_like_the_first(d, True), [], {0, 3}, ""),
    "identical, sigma columns": (
        lambda d: _all_rows_like_the_first(d, True).assign(
            sigma_az_arcsec="3", sigma_el_arcsec="3"
        ),
        [],
        {0, 3},
        "",
    ),
    "two rows": (lambda d: d.iloc[:2], [], {0, 3}, "2 sightings give 4 residuals"),
    "times all equal": (
        lambda d: d.assign(t_s="5", utc=d["utc"].iloc[0]),
        [],
        {2},
        ":3:t_s: time not increasing: the same t_s (5) as row 2",
    ),
    "times decreasing": (
        lambda d: d.iloc[::-1].reset_index(drop=True),
        [],
        {2},
        ":3:t_s: time not increasing",
    ),
    "times decreasing, --sort": (
        lambda d: d.iloc[::-1].reset_index(drop=True),
        ["--sort"],
        {0},
        "",
    ),
    "t_s of 1e15": (
        lambda d: d.assign(t_s=[repr(1e15 + k) for k in range(len(d))]),
        [],
        {2},
        ":2:t_s: 1e+15 is outside [-1e+10, 1e+10] (40 rows)",
    ),
    "ra_deg 400 (wrapped: 40 deg)": (
        lambda d: d.assign(ra_deg="400", dec_deg="51.48"),
        [],
        {0, 3},
        "",
    ),
    "a duplicate header name": (
        lambda d: d.rename(columns={"temp_c": "theo_el_deg"}),
        [],
        {2},
        ":1:theo_el_deg: column named twice",
    ),
    "a 100,000-character extra cell": (lambda d: d.assign(note="n" * 100_000), [], {0}, ""),
    "unicode pass labels": (
        lambda d: d.assign(pass_id=[VEGA_RU, "\u7e54", "\U0001f31f", "\u202e"] * 10),
        [],
        {0},
        "",
    ),
}


@pytest.mark.parametrize("shape", list(SHAPES))
def test_a_hostile_session_shape(tmp_path, capsys, example, shape):
    make, options, codes, says = SHAPES[shape]
    path = _write(tmp_path, _text(make(example)))
    for more in ALL_METHODS if codes != {2} else ALL_METHODS[:1]:
        rc, said = _run(capsys, tmp_path, path, *options, *more)
        assert rc in codes, (more, said)
        if more == [] and says:  # the factor graph's answer: refused, or no estimate
            assert rc != 0 and says in said, said


def test_ten_thousand_columns(tmp_path, capsys, example):
    """10,000 carried-through columns (numbers and text) are read in seconds, not minutes: the
    near-name look-up is made for the first columns only, a text column is recognised at its
    first cell, and a number column is parsed at once."""
    wide = pd.concat(
        [
            example.iloc[:20],
            pd.DataFrame(
                {f"c{k}": "1.5" if k % 2 else "a" for k in range(10_000)}, index=range(20)
            ),
        ],
        axis=1,
    )
    rc, _ = _run(capsys, tmp_path, _write(tmp_path, _text(wide)), "--methods", "kalman_paper")
    assert rc == 0
    assert json.loads((tmp_path / "out.json").read_text())["session"]["rows"] == 20


def test_carried_columns_are_what_they_were(tmp_path):
    """The faster :func:`session._carried` gives what the cell-by-cell one gave."""

    def old(series):
        values = series.to_numpy()
        if values.dtype != object:
            return values
        numbers = np.array([session_mod._as_float(c) for c in values], dtype=float)
        blank = np.array([str(c).strip() == "" for c in values])
        if not blank.all() and np.all(np.isfinite(numbers) | blank):
            return np.where(blank, np.nan, numbers)
        return values

    columns = [
        ["1", " 2.5 ", "-3e2"],
        ["1", "", "2"],
        ["", " ", ""],
        ["1", "x", "2"],
        ["1", "nan", "2"],
        ["1", "inf", "2"],
        ["1_0", "2", "3"],
        ["\u0661", "2", "3"],
        ["0x10", "1", "2"],
        [None, "1", "2"],
        [1.5, "2", None],
        [float("nan"), "1", "2"],
        ["1e400", "1", "2"],
        ["T1", "T2", "T1"],  # an instrument column: text from its first cell
        ["", "T1", "2"],
        [None, "T2", "T1"],
        ["T1", "1", "2"],
        ["nan", "1", "2"],
        [" ", "inf", "T1"],
    ]
    for cells in columns:
        series = pd.Series(cells, dtype=object)
        a, b = session_mod._carried(series), old(series)
        assert a.dtype == b.dtype, cells
        if a.dtype == object:
            assert list(a) == list(b), cells
        else:
            np.testing.assert_array_equal(a, b)


def test_read_errors_are_input_errors_for_every_not_csv_case(tmp_path, example):
    """The byte-level refusals are :class:`InputError` s from :func:`read_session` itself (what
    ``simulate``, ``drift`` and the joint run call too)."""
    for case, (make, _, says) in NOT_CSV.items():
        path = _write(tmp_path, make(_text(example)), "r.csv")
        with pytest.raises(InputError) as e:
            read_session(path)
        assert says in str(e.value), case
        assert str(e.value).isprintable(), case


def test_repeated_times_of_two_instruments_are_not_compared_row_by_row(monkeypatch):
    """Two instruments sighting at the same epochs repeat every time (``t_s``, ``utc``) but no
    angle: the angle columns rule out repeated rows without comparing whole rows (the slow
    ``DataFrame.duplicated``); a row that does repeat is still found."""
    frame = pd.DataFrame(
        {
            "t_s": [0.0, 0.0, 1.0, 1.0],
            "utc": ["a", "a", "b", "b"],
            "theo_az_deg": [10.0, 11.0, 12.0, 13.0],
            "instrument": ["T1", "T2", "T1", "T2"],
        }
    )

    def whole_rows(*a, **k):
        raise AssertionError("whole rows compared")

    with monkeypatch.context() as m:
        m.setattr(pd.DataFrame, "duplicated", whole_rows)
        assert not session_mod._duplicated_rows(frame).any()
    frame.loc[3, "theo_az_deg"] = 12.0
    frame.loc[3, "instrument"] = "T1"
    assert session_mod._duplicated_rows(frame).tolist() == [False, False, False, True]
