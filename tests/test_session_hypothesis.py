"""Property tests of the session reader: whatever a file holds, reading it either gives a valid
Session or raises InputError with one line — never another exception, never a traceback.

Derandomized (the examples are the same on every run) with modest example counts.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np
import pandas as pd
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from inscal_fg.errors import InputError
from inscal_fg.session import REQUIRED_COLUMNS, read_session, session_from_frame

SETTINGS = settings(
    max_examples=120,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def read_bytes(data: bytes, sort: bool = False):
    """read_session on a temporary file holding ``data``."""
    fd, path = tempfile.mkstemp(suffix=".csv")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        return path, read_session(path, sort=sort)
    except InputError as err:
        return path, err
    finally:
        os.unlink(path)


def check_outcome(path: str, out) -> None:
    """A Session must be valid; an InputError must be one line naming the file."""
    if isinstance(out, InputError):
        msg = str(out)
        assert msg.startswith(path), msg
        assert not any(ch in msg for ch in "\r\n\x0b\x0c\x85\u2028\u2029"), repr(msg)
        return
    s = out
    n = s.n
    assert n >= 1
    for name in ("t_s", "theo_az", "theo_el", "roll", "pitch", "heading", "ref_az", "ref_el"):
        a = getattr(s, name)
        assert a.shape == (n,) and np.all(np.isfinite(a)), name
    for name in ("theo_az", "heading", "ref_az"):
        a = getattr(s, name)
        assert np.all((a >= 0) & (a < 2 * np.pi)), name
    assert np.all(np.abs(s.theo_el) <= np.pi / 2) and np.all(np.abs(s.ref_el) <= np.pi / 2)
    assert np.all(np.abs(s.roll) <= np.pi / 3 + 1e-12)
    assert np.all(np.diff(s.t_s) > 0)
    assert len(set(s.row.tolist())) == n and np.all(s.row >= 2)
    if s.extra is not None:
        assert len(s.extra) == n
    for w in s.warnings:
        assert "\n" not in w


@SETTINGS
@given(st.binary(max_size=400))
def test_arbitrary_bytes(data):
    check_outcome(*read_bytes(data))


@SETTINGS
@given(st.text(max_size=400))
def test_arbitrary_text(text):
    check_outcome(*read_bytes(text.encode("utf-8")))


# cells that look like what real logs hold, and what they hold by mistake
numbers = st.floats(allow_nan=True, allow_infinity=True).map(repr) | st.integers(
    -(10**20), 10**20
).map(str)
angles = st.floats(-400.0, 400.0).map(lambda x: f"{x:.6f}")
times = st.datetimes(
    min_value=pd.Timestamp("1990-01-01").to_pydatetime(),
    max_value=pd.Timestamp("2040-01-01").to_pydatetime(),
).map(lambda d: d.isoformat() + st_choice_zone(d))
junk = st.text(max_size=12) | st.sampled_from(
    ["", " ", "nan", "NaN", "inf", "-inf", "1e400", "1,5", "--", '"', "Vega", "HIP 32349", "Sirius",
     "2024-13-01T00:00:00", "2024-05-01T25:00:00Z", "23:59:60", "0x10", "1_0", "\u2028"]
)  # fmt: skip


def st_choice_zone(d) -> str:
    return ["", "Z", "+08:00"][d.microsecond % 3]


cells = st.one_of(angles, angles, numbers, times, junk)


def floats_text(lo: float, hi: float) -> st.SearchStrategy[str]:
    return st.floats(lo, hi).map(repr)


GOOD_CELLS: dict[str, st.SearchStrategy[str]] = {
    "theo_az_deg": floats_text(-720, 720),
    "ins_heading_deg": floats_text(-720, 720),
    "ref_az_deg": floats_text(-720, 720),
    "ra_deg": floats_text(0, 360),
    "theo_el_deg": floats_text(-90, 90),
    "ref_el_deg": floats_text(-90, 90),
    "dec_deg": floats_text(-90, 90),
    "ins_roll_deg": floats_text(-60, 60),
    "ins_pitch_deg": floats_text(-60, 60),
    "lat_deg": floats_text(-90, 90),
    "lon_deg": floats_text(-360, 360),
    "height_m": floats_text(-10, 5000),
    "pressure_hpa": floats_text(0, 1100),
    "temp_c": floats_text(-40, 45),
    "rel_humidity": floats_text(0, 1),
    "wavelength_um": floats_text(0.3, 2.0),
    "dut1_s": floats_text(-0.9, 0.9),
    "xp_arcsec": floats_text(-1, 1),
    "yp_arcsec": floats_text(-1, 1),
    "sigma_az_arcsec": floats_text(0.01, 30),
    "sigma_el_arcsec": floats_text(0.01, 30),
    "pmra_masyr": floats_text(-2000, 2000),
    "pmdec_masyr": floats_text(-2000, 2000),
    "parallax_mas": floats_text(0, 800),
    "star": st.sampled_from(["Vega", "Sirius", "HIP 32349", "polaris", "Arcturus", "Vegaa"]),
    "pass_id": st.text(max_size=5),
}
STRAY = ("note", "x_deg", "Theo_Az_deg", "sigma_az", "pressure_mbar")


def one_in(draw, k: int) -> bool:
    """True with probability about 1/k. Hypothesis favours the ends of a range, so the True
    case sits in the middle."""
    return draw(st.sampled_from([False] * (k // 2) + [True] + [False] * (k - k // 2 - 1)))


@st.composite
def csv_files(draw):
    """Mostly well-formed session files (unique columns, a time, one kind of reference,
    plausible cells) with a few broken cells, rows, quotes, comments and blank lines."""
    columns = [c for c in REQUIRED_COLUMNS if not one_in(draw, 20)]
    time_cols = draw(st.sampled_from([["utc", "t_s"], ["t_s"], ["utc"], ["t_s"], []]))
    ref = draw(st.sampled_from(["ref", "star", "ref", "radec", "ref", "half", "none"]))
    if ref in ("star", "radec") and not one_in(draw, 10):
        time_cols = ["utc"] + time_cols
    ref_cols = {
        "ref": ["ref_az_deg", "ref_el_deg"],
        "star": ["star", "lat_deg", "lon_deg", "height_m"][: 4 - one_in(draw, 8) * 2],
        "radec": ["ra_deg", "dec_deg", "pmra_masyr", "lat_deg", "lon_deg"],
        "none": [],
        "half": ["ref_az_deg"],
    }[ref]
    optional = draw(
        st.lists(
            st.sampled_from(
                ("sigma_az_arcsec", "sigma_el_arcsec", "pass_id", "pressure_hpa", "temp_c",
                 "rel_humidity", "wavelength_um", "dut1_s", "xp_arcsec", "yp_arcsec", "star")
                + STRAY
            ),
            unique=True,
            max_size=4,
        )
    )  # fmt: skip
    columns = list(dict.fromkeys(columns + time_cols + ref_cols + optional))
    if one_in(draw, 20):
        columns.append(draw(st.sampled_from(columns + [""])))  # a repeated or empty name
    draw(st.randoms(use_true_random=False)).shuffle(columns)
    n = 0 if one_in(draw, 40) else draw(st.integers(1, 7))
    start = pd.Timestamp(draw(st.integers(631152000, 2208988800)), unit="s")
    step_s = draw(st.sampled_from([1.0, 7.5, 60.0, 0.0, -3.0]))
    lines = [",".join(columns)]
    for i in range(n):
        broken = one_in(draw, 6)
        row = []
        for c in columns:
            if broken and one_in(draw, 4):
                row.append(draw(cells))
            elif c == "t_s":
                row.append(repr(i * step_s))
            elif c == "utc":
                t = start + pd.Timedelta(seconds=i * step_s)
                row.append(t.isoformat() + draw(st.sampled_from(["", "Z", "+08:00"])))
            elif c in GOOD_CELLS:
                row.append(draw(GOOD_CELLS[c]))
            else:
                row.append(draw(st.text("abcxyz 0123456789.-", max_size=8)))
        quote = draw(st.booleans())
        line = ",".join(f'"{c}"' if quote and ("," in c or '"' in c) else c for c in row)
        if broken and one_in(draw, 5):
            line += ",extra"
        lines.append(line)
        if one_in(draw, 10):
            lines.append(draw(st.sampled_from(["", "# comment", lines[-1]])))
    return "\n".join(lines) + draw(st.sampled_from(["\n", "", "\r\n"]))


@SETTINGS
@given(csv_files(), st.booleans())
def test_structured_csv_files(text, sort):
    check_outcome(*read_bytes(text.encode("utf-8"), sort=sort))


@SETTINGS
@given(
    st.integers(1, 8).flatmap(
        lambda n: st.lists(
            st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=n, max_size=n),
            min_size=8,
            max_size=8,
        )
    )
)
def test_numeric_frames(columns_values):
    """session_from_frame on numeric tables (as the simulator passes them)."""
    names = REQUIRED_COLUMNS + ("t_s", "ref_az_deg", "ref_el_deg")
    df = pd.DataFrame(dict(zip(names, columns_values, strict=True)))
    df["t_s"] = np.sort(np.nan_to_num(df["t_s"].to_numpy()))
    try:
        out = session_from_frame(df, path="frame")
    except InputError as err:
        out = err
    check_outcome("frame", out)


@st.composite
def valid_tables(draw):
    """Well-formed session tables: every cell in range, times increasing."""
    n = draw(st.integers(1, 8))

    def column(lo: float, hi: float) -> list[float]:
        return draw(st.lists(st.floats(lo, hi), min_size=n, max_size=n))

    steps = draw(st.lists(st.floats(0.001, 1e4), min_size=n, max_size=n))
    return pd.DataFrame(
        {
            "t_s": np.cumsum(steps) - steps[0],
            "theo_az_deg": column(-1000, 1000),
            "theo_el_deg": column(-90, 90),
            "ins_roll_deg": column(-60, 60),
            "ins_pitch_deg": column(-60, 60),
            "ins_heading_deg": column(-1000, 1000),
            "ref_az_deg": column(-1000, 1000),
            "ref_el_deg": column(-90, 90),
            "note": draw(st.lists(st.text("abc ,\"'", max_size=4), min_size=n, max_size=n)),
        }
    )


@SETTINGS
@given(valid_tables())
def test_valid_tables_read_back_exactly(df):
    """Any in-range table written as CSV reads back with the same values (radians, wrapped)."""
    df = df.drop_duplicates(subset=[c for c in df.columns if c != "note"])
    df = df[np.diff(df["t_s"].to_numpy(), prepend=-1.0) > 0]
    fd, path = tempfile.mkstemp(suffix=".csv")
    os.close(fd)
    try:
        df.to_csv(path, index=False)
        s = read_session(path)
    finally:
        os.unlink(path)
    d = np.pi / 180.0
    assert s.n == len(df)
    np.testing.assert_allclose(s.t_s, df["t_s"], rtol=1e-15, atol=0)
    for name, col in (("theo_az", "theo_az_deg"), ("heading", "ins_heading_deg")):
        got = getattr(s, name)
        want = np.mod(df[col].to_numpy() * d, 2 * np.pi)
        diff = np.abs(np.mod(got - want + np.pi, 2 * np.pi) - np.pi)
        assert np.all(diff < 1e-12) and np.all((got >= 0) & (got < 2 * np.pi))
    np.testing.assert_allclose(s.theo_el, df["theo_el_deg"] * d, rtol=1e-15, atol=1e-300)
    np.testing.assert_allclose(s.roll, df["ins_roll_deg"] * d, rtol=1e-15, atol=1e-300)
    assert list(s.extra["note"]) == [t.strip() for t in df["note"]]  # text, carried through


@settings(max_examples=40, derandomize=True, database=None, deadline=None)
@given(
    st.lists(st.sampled_from(["Vega", "Sirius", "Polaris", "HIP 32349", "Arcturus"]), min_size=1,
             max_size=5),
    st.floats(-90, 90),
    st.floats(-180, 360),
    st.integers(631152000, 2208988800),
    st.sampled_from([None, 0.0, 1013.0]),
)  # fmt: skip
def test_star_sessions_with_the_real_astrometry(stars, lat, lon, start_s, pressure):
    """Star references through the real catalogue and ERFA, any site and date 1990-2040:
    a Session or an InputError, nothing else."""
    try:
        import inscal_fg.astrometry  # noqa: F401
        import inscal_fg.catalog  # noqa: F401
    except ImportError:
        return
    n = len(stars)
    utc = pd.Timestamp(start_s, unit="s") + pd.to_timedelta(np.arange(n) * 30.0, unit="s")
    df = pd.DataFrame(
        {
            "utc": utc.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "star": stars,
            "theo_az_deg": np.linspace(0, 300, n),
            "theo_el_deg": 30.0,
            "ins_roll_deg": 0.0,
            "ins_pitch_deg": 0.0,
            "ins_heading_deg": 0.0,
            "lat_deg": lat,
            "lon_deg": lon,
            "height_m": 10.0,
        }
    )
    if pressure is not None:
        df["pressure_hpa"] = pressure
        df["temp_c"] = 10.0
    try:
        out = session_from_frame(df, path="stars")
    except InputError as err:
        out = err
    check_outcome("stars", out)


def _outcome(out) -> object:
    """What a reading gave, comparable: the error text, or the session's arrays and warnings."""
    if isinstance(out, InputError):
        return ("error", str(out))
    s = out
    arrays = {
        k: getattr(s, k)
        for k in ("row", "t_s", "theo_az", "theo_el", "roll", "pitch", "heading", "ref_az")
    }
    arrays.update(ref_el=s.ref_el, utc=s.utc, pass_id=s.pass_id, star=s.star)
    extra = None if s.extra is None else s.extra.astype(str).to_dict("list")
    return ("session", {k: None if v is None else v.tolist() for k, v in arrays.items()},
            extra, s.warnings)  # fmt: skip


@SETTINGS
@given(csv_files(), st.booleans())
def test_fast_reader_gives_what_the_careful_reader_gives(text, sort):
    """The fast reader (pandas' C parser, whole-column validation) and the careful one (the
    csv module, every cell as text) give the same session, the same warnings, or the same
    error message, on the structured files above (most of them plain enough for the fast
    path, some with quotes, comments, blank lines or broken rows that the careful reader
    takes)."""
    from inscal_fg.session import _read_careful

    path, out = read_bytes(text.encode("utf-8"), sort=sort)
    try:
        careful = _read_careful(text.removeprefix("\ufeff"), path, sort)
    except InputError as err:
        careful = err
    assert _outcome(out) == _outcome(careful)
