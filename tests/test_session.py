"""Tests of the session reader and writer (inscal_fg.session).

Every bad-input case asserts a one-line message that names the file, the row (header = 1, first
sighting = 2, as an editor shows them) and the column. Good sessions are built with the exact
forward model of frames.py, so the reader's consistency checks see real physics.
"""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from inscal_fg.errors import InputError
from inscal_fg.session import (
    REQUIRED_COLUMNS,
    Session,
    read_session,
    session_from_frame,
    session_to_frame,
    write_session_csv,
)

from inscal_fg import frames

DEG = np.pi / 180.0


def good_table(n: int = 12, seed: int = 0) -> pd.DataFrame:
    """A consistent session table: readings predicted from the references with small errors."""
    rng = np.random.default_rng(seed)
    ref_az = rng.uniform(0.0, 2 * np.pi, n)
    ref_el = rng.uniform(10 * DEG, 70 * DEG, n)
    roll = rng.uniform(-6 * DEG, 6 * DEG, n)
    pitch = rng.uniform(-3 * DEG, 3 * DEG, n)
    heading = rng.uniform(0.0, 2 * np.pi, n)
    model = frames.Model("euler")
    x = frames.params_vector(model, {"droll": 40.0, "dheading": -25.0, "g": 15.0, "h": -8.0})
    az, el, _ = frames.predict_reading(ref_az, ref_el, roll, pitch, heading, x, model)
    utc = pd.date_range("2024-05-01T20:00:00", periods=n, freq="7s")
    return pd.DataFrame(
        {
            "utc": utc.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "theo_az_deg": az / DEG,
            "theo_el_deg": el / DEG,
            "ins_roll_deg": roll / DEG,
            "ins_pitch_deg": pitch / DEG,
            "ins_heading_deg": heading / DEG,
            "ref_az_deg": ref_az / DEG,
            "ref_el_deg": ref_el / DEG,
        }
    )


def write(tmp_path: Path, df: pd.DataFrame, name: str = "s.csv") -> str:
    path = tmp_path / name
    df.to_csv(path, index=False)
    return str(path)


def write_text(tmp_path: Path, text: str, name: str = "s.csv") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


def set_cell(df: pd.DataFrame, i: int, column: str, value: object) -> pd.DataFrame:
    out = df.astype(object)
    out.loc[i, column] = value
    return out


def assert_located(excinfo, path: str, row: int, column: str | None) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg and "\r" not in msg, msg
    prefix = f"{path}:{row}:{column}: " if column else f"{path}:{row}: "
    assert msg.startswith(prefix), msg
    assert "; " in msg[len(prefix) :], msg  # what is wrong; what to do
    return msg


# --------------------------------------------------------------------------------------------
# Good files
# --------------------------------------------------------------------------------------------
def test_good_file_round_trip(tmp_path):
    df = good_table(15, seed=1)
    df["sigma_az_arcsec"] = 2.0
    df["sigma_el_arcsec"] = 3.0
    df["pass_id"] = ["p1"] * 8 + ["p2"] * 7
    path = write(tmp_path, df)
    s = read_session(path)
    assert s.n == 15 and s.path == path and s.warnings == []
    np.testing.assert_array_equal(s.row, np.arange(2, 17))
    np.testing.assert_allclose(s.theo_az, frames.wrap_2pi(df["theo_az_deg"] * DEG), atol=1e-15)
    np.testing.assert_allclose(s.ref_el, df["ref_el_deg"] * DEG, atol=1e-15)
    np.testing.assert_allclose(s.heading, df["ins_heading_deg"] * DEG, atol=1e-15)
    np.testing.assert_allclose(s.t_s, 7.0 * np.arange(15))  # from utc: seconds since the first
    assert s.utc.dtype == np.dtype("datetime64[ns]")
    assert str(s.utc[0]) == "2024-05-01T20:00:00.000000000"
    np.testing.assert_allclose(s.sigma_az, 2.0 * frames.ARCSEC)
    np.testing.assert_allclose(s.sigma_el, 3.0 * frames.ARCSEC)
    assert list(s.pass_id[:2]) == ["p1", "p1"] and s.pass_id[-1] == "p2"
    assert s.extra is None
    # Session -> CSV -> Session gives the same numbers
    path2 = str(tmp_path / "again.csv")
    write_session_csv(s, path2)
    s2 = read_session(path2)
    for name in ("row", "t_s", "theo_az", "theo_el", "roll", "pitch", "heading", "ref_az"):
        np.testing.assert_allclose(getattr(s2, name), getattr(s, name), atol=1e-14, rtol=0)
    np.testing.assert_array_equal(s2.utc, s.utc)
    np.testing.assert_array_equal(s2.pass_id, s.pass_id)
    np.testing.assert_allclose(s2.sigma_el, s.sigma_el, rtol=1e-14)


def test_session_from_frame_numeric_and_datetime_columns():
    df = good_table(6)
    df["utc"] = pd.to_datetime(df["utc"])
    df["t_s"] = np.arange(6) * 2.5
    s = session_from_frame(df, path="sim")
    np.testing.assert_array_equal(s.row, np.arange(2, 8))
    np.testing.assert_allclose(s.t_s, np.arange(6) * 2.5)  # a given t_s is kept
    assert s.utc is not None and s.utc.dtype == np.dtype("datetime64[ns]")
    s = session_from_frame(df, rows=np.arange(10, 16))
    assert list(s.row) == list(range(10, 16))


def test_utc_with_zone_offset_is_converted_to_utc(tmp_path):
    df = good_table(3)
    df["utc"] = ["2024-05-02T04:00:00+08:00", "2024-05-01T20:00:10Z", "2024-05-01T20:00:20.5"]
    s = read_session(write(tmp_path, df))
    assert str(s.utc[0]) == "2024-05-01T20:00:00.000000000"
    np.testing.assert_allclose(s.t_s, [0.0, 10.0, 20.5])


def test_azimuths_in_any_range_are_wrapped(tmp_path):
    df = good_table(5)
    df.loc[0, "theo_az_deg"] -= 360.0
    df.loc[1, "ins_heading_deg"] += 720.0
    df.loc[2, "ref_az_deg"] -= 720.0
    df.loc[3, "theo_az_deg"] = -10.0 if df.loc[3, "theo_az_deg"] > 350 else df.loc[3, "theo_az_deg"]
    s = read_session(write(tmp_path, df))
    ref = good_table(5)
    for name, col in (("theo_az", "theo_az_deg"), ("heading", "ins_heading_deg")):
        vals = getattr(s, name)
        assert np.all((vals >= 0) & (vals < 2 * np.pi))
        np.testing.assert_allclose(vals[:3], frames.wrap_2pi(ref[col][:3] * DEG), atol=1e-12)
    assert 0 <= s.ref_az[2] < 2 * np.pi
    np.testing.assert_allclose(s.ref_az[2], ref["ref_az_deg"][2] * DEG, atol=1e-12)
    s = read_session(write_text(tmp_path, _csv_with(theo_az="-10"), "neg.csv"))
    np.testing.assert_allclose(s.theo_az[0], 350 * DEG, atol=1e-13)


def _csv_with(theo_az: str = "12.5") -> str:
    return (
        "t_s,theo_az_deg,theo_el_deg,ins_roll_deg,ins_pitch_deg,ins_heading_deg,ref_az_deg,ref_el_deg\n"
        f"0,{theo_az},30,0,0,0,350,30\n"
        "1,20,31,0,0,0,20,31\n"
    )


def test_extra_columns_carried_through(tmp_path):
    df = good_table(4)
    df["operator"] = ["ann", "bob", "ann", "cy"]
    df["air_temp_k"] = [280.0, 281.5, 282.0, 283.25]
    s = read_session(write(tmp_path, df))
    assert list(s.extra.columns) == ["operator", "air_temp_k"]
    assert list(s.extra["operator"]) == ["ann", "bob", "ann", "cy"]
    np.testing.assert_allclose(s.extra["air_temp_k"].to_numpy(dtype=float), df["air_temp_k"])
    assert list(s.extra.index) == [2, 3, 4, 5]
    # and they survive writing the session back
    path2 = str(tmp_path / "back.csv")
    write_session_csv(s, path2)
    assert list(read_session(path2).extra["operator"]) == ["ann", "bob", "ann", "cy"]
    # subset keeps them aligned
    sub = s.subset(np.array([False, True, False, True]))
    assert list(sub.extra["operator"]) == ["bob", "cy"]


def test_comments_blank_lines_and_row_numbers_as_in_an_editor(tmp_path):
    text = (
        "# ship log, 2024-05-01\n"
        "t_s,theo_az_deg,theo_el_deg,ins_roll_deg,ins_pitch_deg,ins_heading_deg,ref_az_deg,ref_el_deg\n"
        "0,10,30,0,0,0,10,30\n"
        "\n"
        "# a note\n"
        "1,20,31,0,0,0,20,31\n"
        "2,30,abc,0,0,0,30,32\n"
    )
    path = write_text(tmp_path, text)
    with pytest.raises(InputError) as e:
        read_session(path)
    assert_located(e, path, 7, "theo_el_deg")
    s = read_session(write_text(tmp_path, text.replace("abc", "32"), "ok.csv"))
    assert list(s.row) == [3, 6, 7]


def test_semicolon_delimited_file(tmp_path):
    s = read_session(write_text(tmp_path, _csv_with().replace(",", ";")))
    assert s.n == 2


def test_duplicate_rows_dropped_with_a_warning_naming_them(tmp_path):
    df = good_table(6)
    dup = pd.concat([df.iloc[:3], df.iloc[[1]], df.iloc[3:], df.iloc[[4]]], ignore_index=True)
    path = write(tmp_path, dup)
    s = read_session(path)
    assert s.n == 6
    assert list(s.row) == [2, 3, 4, 6, 7, 8]  # file rows 5 and 9 were the repeats
    (w,) = [w for w in s.warnings if "repeat" in w]
    assert "rows 5, 9 repeat rows 3, 7" in w and w.startswith(path)


def test_radians_by_mistake_warns(tmp_path):
    df = good_table(20, seed=3)
    ok = read_session(write(tmp_path, df, "ok.csv"))
    assert ok.warnings == []
    bad = df.copy()
    bad["ins_heading_deg"] = frames.wrap_pi(bad["ins_heading_deg"] * DEG)  # radians, +/-pi
    s = read_session(write(tmp_path, bad, "rad.csv"))
    (w,) = s.warnings
    assert "ins_heading_deg" in w and "radians" in w
    bad = df.copy()
    bad["theo_az_deg"] = bad["theo_az_deg"] * DEG
    (w,) = read_session(write(tmp_path, bad, "rad2.csv")).warnings
    assert "theo_az_deg" in w and "radians" in w


def test_inconsistent_session_warns(tmp_path):
    df = good_table(20, seed=4)
    df["ins_heading_deg"] = -df["ins_heading_deg"] + 40.0  # a heading with the wrong sense
    (w,) = read_session(write(tmp_path, df)).warnings
    assert "miss the reference" in w


def test_misspelled_optional_column_warns(tmp_path):
    df = good_table(4)
    df["sigma_az_arcsecs"] = 1.0
    s = read_session(write(tmp_path, df))
    assert any("sigma_az_arcsecs" in w and "did you mean sigma_az_arcsec" in w for w in s.warnings)


def test_sort_on_request(tmp_path):
    df = good_table(6)
    df["t_s"] = [0.0, 1.0, 3.0, 2.0, 4.0, 5.0]
    df = df.drop(columns="utc")
    path = write(tmp_path, df)
    with pytest.raises(InputError) as e:
        read_session(path)
    msg = assert_located(e, path, 5, "t_s")
    assert "not increasing: t_s 2 is before row 4's 3" in msg and "sort" in msg
    s = read_session(path, sort=True)
    assert list(s.row) == [2, 3, 5, 4, 6, 7]
    np.testing.assert_allclose(s.t_s, np.arange(6.0))
    np.testing.assert_allclose(s.theo_az[2], frames.wrap_2pi(df["theo_az_deg"][3] * DEG))
    assert any("sorted" in w for w in s.warnings)


# --------------------------------------------------------------------------------------------
# Bad input: one test per case
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("column", REQUIRED_COLUMNS)
def test_missing_required_column(tmp_path, column):
    path = write(tmp_path, good_table(3).drop(columns=column))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "required column missing" in assert_located(e, path, 1, column)


def test_missing_column_suggests_the_near_name(tmp_path):
    path = write(tmp_path, good_table(3).rename(columns={"theo_el_deg": "Theo_El_deg"}))
    with pytest.raises(InputError) as e:
        read_session(path)
    # the file's own misspelt column, and what to rename it to (not the other way round)
    msg = assert_located(e, path, 1, "theo_el_deg")
    assert "the file has Theo_El_deg: rename it to theo_el_deg" in msg


@pytest.mark.parametrize(
    "value, words",
    [
        ("abc", "not a number"),
        ("nan", "NaN"),
        ("inf", "infinite"),
        ("-inf", "infinite"),
        ("", "empty"),
        ("1,5", "not a number"),
    ],
)
def test_bad_numeric_value(tmp_path, value, words):
    path = write(tmp_path, set_cell(good_table(5), 2, "ins_pitch_deg", value))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert words in assert_located(e, path, 4, "ins_pitch_deg")


@pytest.mark.parametrize("column", ["theo_el_deg", "ref_el_deg"])
def test_elevation_outside_range(tmp_path, column):
    path = write(tmp_path, set_cell(good_table(5), 3, column, 91.0))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "[-90, 90]" in assert_located(e, path, 5, column)


@pytest.mark.parametrize("column, value", [("ins_roll_deg", 61.0), ("ins_pitch_deg", -75.0)])
def test_roll_or_pitch_beyond_60_degrees(tmp_path, column, value):
    path = write(tmp_path, set_cell(good_table(5), 1, column, value))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "60" in assert_located(e, path, 3, column)


def test_time_not_increasing_utc(tmp_path):
    df = good_table(5)
    df.loc[3, "utc"] = "2024-05-01T19:59:00Z"
    path = write(tmp_path, df)
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "not increasing" in assert_located(e, path, 5, "utc")


def test_equal_times_refused_even_when_sorting(tmp_path):
    df = good_table(4).drop(columns="utc")
    df["t_s"] = [0.0, 1.0, 1.0, 2.0]
    path = write(tmp_path, df)
    with pytest.raises(InputError) as e:
        read_session(path, sort=True)
    assert "same t_s (1) as row 3" in assert_located(e, path, 4, "t_s")


def test_empty_file(tmp_path):
    for text in ("", "\n\n", "# only a comment\n"):
        path = write_text(tmp_path, text)
        with pytest.raises(InputError) as e:
            read_session(path)
        assert "empty" in assert_located(e, path, 1, None)


def test_header_only(tmp_path):
    path = write_text(tmp_path, ",".join(good_table(1).columns) + "\n")
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "no sightings" in assert_located(e, path, 2, None)


def test_unparseable_utc(tmp_path):
    path = write(tmp_path, set_cell(good_table(5), 2, "utc", "yesterday 9pm"))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "ISO 8601" in assert_located(e, path, 4, "utc")
    path = write(tmp_path, set_cell(good_table(5), 1, "utc", "2016-12-31T23:59:60.5Z"), "leap.csv")
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "leap second" in assert_located(e, path, 3, "utc")


@pytest.mark.parametrize(
    "drop, lacking",
    [("ref_el_deg", "ref_el_deg"), ("ref_az_deg", "ref_az_deg")],
)
def test_partial_reference_columns(tmp_path, drop, lacking):
    path = write(tmp_path, good_table(3).drop(columns=drop))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "partial reference" in assert_located(e, path, 1, lacking)


def test_partial_star_coordinates(tmp_path):
    df = good_table(3).drop(columns=["ref_az_deg", "ref_el_deg"])
    df["ra_deg"] = 10.0
    path = write(tmp_path, df)
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "partial reference" in assert_located(e, path, 1, "dec_deg")
    df = good_table(3)
    df["pmra_masyr"] = 1.0
    path = write(tmp_path, df, "pm.csv")
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "partial reference" in assert_located(e, path, 1, "pmra_masyr")


def test_no_reference_and_no_time(tmp_path):
    path = write(tmp_path, good_table(3).drop(columns=["ref_az_deg", "ref_el_deg"]))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "no reference" in assert_located(e, path, 1, "ref_az_deg")
    path = write(tmp_path, good_table(3).drop(columns=["utc"]), "t.csv")
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "no time" in assert_located(e, path, 1, "utc")


def test_row_with_wrong_field_count(tmp_path):
    text = _csv_with() + "2,30,32,0,0,0,30\n"
    path = write_text(tmp_path, text)
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "7 fields" in assert_located(e, path, 4, None)


def test_column_named_twice(tmp_path):
    text = _csv_with().replace("ref_el_deg", "theo_el_deg", 1)
    path = write_text(tmp_path, text)
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "twice" in assert_located(e, path, 1, "theo_el_deg")


def test_not_utf8_and_missing_file(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes(_csv_with().replace("0,12.5", "0,12\xb0").encode("latin-1"))
    with pytest.raises(InputError) as e:
        read_session(path)
    msg = assert_located(e, str(path), 2, "theo_az_deg")  # the cell's column named too
    assert "'12\\xb0' is not UTF-8" in msg and "Latin-1" in msg
    with pytest.raises(InputError) as e:
        read_session(tmp_path / "nope.csv")
    assert str(e.value).startswith(str(tmp_path / "nope.csv") + ": no such file;")


def test_bad_sigmas(tmp_path):
    df = good_table(4)
    df["sigma_az_arcsec"] = [1.0, 1.0, 0.0, 1.0]
    df["sigma_el_arcsec"] = 1.0
    path = write(tmp_path, df)
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "not positive" in assert_located(e, path, 4, "sigma_az_arcsec")
    path = write(tmp_path, df.drop(columns="sigma_el_arcsec"), "one.csv")
    with pytest.raises(InputError) as e:
        read_session(path)
    assert_located(e, path, 1, "sigma_el_arcsec")


# --------------------------------------------------------------------------------------------
# Star references (catalogue and astrometry stand-ins until the real modules land)
# --------------------------------------------------------------------------------------------
class FakeStar:
    def __init__(self, name, hip, ra_deg, dec_deg, binary_warning=None):
        self.name, self.hip, self.ra_deg, self.dec_deg = name, hip, ra_deg, dec_deg
        self.pmra_masyr, self.pmdec_masyr, self.parallax_mas = 1.0, -2.0, 3.0
        self.binary_warning = binary_warning


@pytest.fixture
def fake_astro(monkeypatch):
    """Stand-ins: star 'A' at (ra 10, dec 20), 'B' (a binary) at (30, 40). star_azel returns
    az = ra + lon, el = dec (degrees -> rad), and records its arguments."""
    calls = {}
    stars = {"A": FakeStar("A", 1, 10.0, 20.0), "B": FakeStar("B", 2, 30.0, 40.0, "B is double")}
    catalog = types.ModuleType("inscal_fg.catalog")

    def resolve_star(name):
        if name not in stars:
            raise KeyError(name)
        return stars[name]

    catalog.resolve_star = resolve_star
    astrometry = types.ModuleType("inscal_fg.astrometry")

    def star_azel(ra, dec, pmra, pmdec, plx, utc, lat, lon, height, **kw):
        calls.update(
            ra=ra,
            dec=dec,
            pmra=pmra,
            pmdec=pmdec,
            plx=plx,
            utc=utc,
            lat=lat,
            lon=lon,
            height=height,
            **kw,
        )
        return (
            (np.asarray(ra) + lon) * DEG,
            np.asarray(dec) * DEG,
            ["IERS table: predictive", "1 sighting(s) (index 1) low"],
        )

    astrometry.star_azel = star_azel
    monkeypatch.setitem(sys.modules, "inscal_fg.catalog", catalog)
    monkeypatch.setitem(sys.modules, "inscal_fg.astrometry", astrometry)
    return calls


def star_table(stars=("A", "B", "A", "B")) -> pd.DataFrame:
    n = len(stars)
    ra = np.array([10.0 if s == "A" else 30.0 for s in stars])
    dec = np.array([20.0 if s == "A" else 40.0 for s in stars])
    lon = np.full(n, 5.0)
    az, el = (ra + lon) * DEG, dec * DEG
    zero = np.zeros(n)
    return pd.DataFrame(
        {
            "utc": pd.date_range("2024-05-01T20:00:00", periods=n, freq="10s").strftime(
                "%Y-%m-%dT%H:%M:%S.%fZ"
            ),
            "star": list(stars),
            "theo_az_deg": az / DEG,
            "theo_el_deg": el / DEG,
            "ins_roll_deg": zero,
            "ins_pitch_deg": zero,
            "ins_heading_deg": zero,
            "lat_deg": 43.0,
            "lon_deg": lon,
            "height_m": 12.0,
            "pressure_hpa": 1010.0,
            "temp_c": 15.0,
        }
    )


def test_star_names_resolved_through_catalogue_and_astrometry(tmp_path, fake_astro):
    path = write(tmp_path, star_table())
    s = read_session(path)
    np.testing.assert_allclose(s.ref_az, [15 * DEG, 35 * DEG, 15 * DEG, 35 * DEG], atol=1e-14)
    np.testing.assert_allclose(s.ref_el, [20 * DEG, 40 * DEG, 20 * DEG, 40 * DEG], atol=1e-14)
    assert list(s.star) == ["A", "B", "A", "B"]
    np.testing.assert_allclose(fake_astro["pmdec"], -2.0)
    np.testing.assert_allclose(fake_astro["plx"], 3.0)
    np.testing.assert_allclose(fake_astro["height"], 12.0)
    np.testing.assert_allclose(fake_astro["pressure_hpa"], 1010.0)
    assert fake_astro["rel_humidity"] is None and fake_astro["dut1_s"] is None
    assert fake_astro["utc"].dtype == np.dtype("datetime64[ns]")
    assert any(w.startswith(f"{path}:3:star: B: B is double") for w in s.warnings)
    assert any("IERS table: predictive" in w for w in s.warnings)
    assert f"{path}: 1 sighting(s) (file rows 3) low" in s.warnings
    assert list(s.extra.columns) == ["lat_deg", "lon_deg", "height_m", "pressure_hpa", "temp_c"]


def test_ra_dec_columns_take_the_place_of_the_catalogue(tmp_path, fake_astro):
    df = star_table().drop(columns="star")
    df["ra_deg"] = [10.0, 30.0, 10.0, 30.0]
    df["dec_deg"] = [20.0, 40.0, 20.0, 40.0]
    s = read_session(write(tmp_path, df))
    np.testing.assert_allclose(s.ref_el, [20 * DEG, 40 * DEG, 20 * DEG, 40 * DEG], atol=1e-14)
    np.testing.assert_allclose(fake_astro["pmra"], 0.0)  # absent proper motion = 0
    assert s.star is None


def test_star_column_as_a_label_may_have_gaps(tmp_path, fake_astro):
    df = good_table(4)
    df["star"] = ["Vega", "", "Deneb", ""]
    s = read_session(write(tmp_path, df))
    assert list(s.star) == ["Vega", "", "Deneb", ""]
    path = write(tmp_path, star_table().assign(star=["A", "", "B", "A"]), "gap.csv")
    with pytest.raises(InputError) as e:
        read_session(path)  # but a star to be looked up must be named
    assert "empty" in assert_located(e, path, 3, "star")


def test_unknown_star_name(tmp_path, fake_astro):
    path = write(tmp_path, star_table(("A", "B", "Vegaa", "A")))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "unknown star 'Vegaa'" in assert_located(e, path, 4, "star")


@pytest.mark.parametrize("column", ["lat_deg", "lon_deg"])
def test_star_needs_the_position(tmp_path, fake_astro, column):
    path = write(tmp_path, star_table().drop(columns=column))
    with pytest.raises(InputError) as e:
        read_session(path)
    assert "position" in assert_located(e, path, 1, column)


def test_star_needs_utc(tmp_path, fake_astro):
    df = star_table().drop(columns="utc")
    df["t_s"] = np.arange(4.0)
    path = write(tmp_path, df)
    with pytest.raises(InputError) as e:
        read_session(path)
    assert_located(e, path, 1, "utc")


def test_real_catalogue_and_astrometry(tmp_path):
    """With the real modules: a star session gives the references astrometry computes."""
    catalog = pytest.importorskip("inscal_fg.catalog")
    astrometry = pytest.importorskip("inscal_fg.astrometry")
    star = catalog.resolve_star("Vega")
    utc = pd.date_range("2024-08-01T20:00:00", periods=3, freq="60s")
    lat, lon, h = 39.9, 116.4, 50.0
    az, el, _ = astrometry.star_azel(
        np.full(3, star.ra_deg), np.full(3, star.dec_deg), np.full(3, star.pmra_masyr),
        np.full(3, star.pmdec_masyr), np.full(3, star.parallax_mas),
        utc.to_numpy(dtype="datetime64[ns]"), np.full(3, lat), np.full(3, lon), np.full(3, h),
    )  # fmt: skip
    zero = np.zeros(3)
    df = pd.DataFrame(
        {
            "utc": utc.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "star": "Vega",
            "theo_az_deg": np.asarray(az) / DEG,
            "theo_el_deg": np.asarray(el) / DEG,
            "ins_roll_deg": zero,
            "ins_pitch_deg": zero,
            "ins_heading_deg": zero,
            "lat_deg": lat,
            "lon_deg": lon,
            "height_m": h,
        }
    )
    s = read_session(write(tmp_path, df))
    np.testing.assert_allclose(s.ref_az, frames.wrap_2pi(az), atol=1e-12)
    np.testing.assert_allclose(s.ref_el, el, atol=1e-12)
    assert not any("miss the reference" in w for w in s.warnings)
    path = write(tmp_path, df.assign(star="No Such Star 123"), "bad.csv")
    with pytest.raises(InputError) as e:
        read_session(path)
    assert_located(e, path, 2, "star")


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def test_write_refuses_to_overwrite_and_is_atomic(tmp_path):
    df = good_table(3)
    path = tmp_path / "out.csv"
    write_session_csv(df, path)
    first = path.read_bytes()
    with pytest.raises(InputError) as e:
        write_session_csv(good_table(4), path)
    assert "exists" in str(e.value) and "overwrite=True" in str(e.value)
    assert path.read_bytes() == first  # untouched
    write_session_csv(good_table(4), path, overwrite=True)
    assert read_session(path).n == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]  # no temp file left


def test_write_failure_leaves_no_file(tmp_path):
    class Boom(pd.DataFrame):
        def to_csv(self, *a, **k):
            raise OSError("disk full")

    path = tmp_path / "out.csv"
    with pytest.raises(OSError):
        write_session_csv(Boom(good_table(2)), path)
    assert list(tmp_path.iterdir()) == []


def test_session_to_frame_columns():
    s = session_from_frame(good_table(3))
    assert isinstance(s, Session)
    frame = session_to_frame(s)
    assert list(frame.columns[:3]) == ["utc", "t_s", "theo_az_deg"]
    assert frame["utc"][0] == "2024-05-01T20:00:00Z"


def test_arrow_reader_parses_floats_as_python_float_bit_for_bit():
    """pyarrow's CSV numbers are the doubles Python's float gives (correct rounding), on hard
    cases (17-25 significant digits, halfway cases, subnormals, huge exponents) and a random
    sample of 20,000 cells; spaces around a number are dropped (as float() and the careful
    reader drop them); a cell that is not a number leaves the file to pandas' parser."""
    from inscal_fg.session import _arrow_table

    rng = np.random.default_rng(20261216)
    bits = rng.integers(0, 2**63 - 2**52, size=8000, dtype=np.int64)  # finite positive doubles
    doubles = bits.view(np.float64)
    cells = [repr(float(d)) for d in doubles]
    cells += [f"{float(d):.25e}" for d in doubles[:2000]]  # more digits than a double holds
    cells += [f"{d:.17g}" for d in rng.uniform(-360.0, 360.0, 4000)]  # the simulator's angles
    digits = rng.integers(0, 10, size=(4000, 21))
    cells += ["".join(map(str, r[:10])) + "." + "".join(map(str, r[10:])) for r in digits]
    cells += ["2.2250738585072011e-308", "2.2250738585072012e-308", "4.9406564584124654e-324",
              "1.7976931348623157e308", "9007199254740993", "9007199254740993.0000000001",
              "0.1", "-0.0", "1e-400", "5e-324", "7.00000000000000088817841970012523e-1",
              "1.00000000000000011102230246251565404236316680908203125",
              "123456789012345678901"]  # fmt: skip
    n = len(cells)
    body = "x_deg,star\n" + "".join(f"{c},S\n" for c in cells)
    frame = _arrow_table(memoryview(body.encode()), ",", ["x_deg", "star"], ["x_deg"])
    assert frame is not None and len(frame) == n
    got = frame["x_deg"].to_numpy(dtype=float)
    want = np.array([float(c) for c in cells])
    assert np.array_equal(got.view(np.int64), want.view(np.int64))
    assert list(frame["star"].unique()) == ["S"]
    spaced = "x_deg,star\n 1.5,S\n2.5 ,S\n"
    frame = _arrow_table(memoryview(spaced.encode()), ",", ["x_deg", "star"], ["x_deg"])
    assert frame["x_deg"].tolist() == [1.5, 2.5]
    for bad in ("", "1_0", "abc", "0x10", "1,5"):
        text = f"x_deg,star\n1.0,S\n{bad},S\n"
        assert _arrow_table(memoryview(text.encode()), ",", ["x_deg", "star"], ["x_deg"]) is None


def test_median_miss_decided_on_half_the_rows_agrees_with_the_full_median():
    """The consistency check stops once more than half of the rows are within the limit; on
    sessions whose misses straddle the limit that decision is the full median's, and where
    the median is beyond the limit the full median itself is returned."""
    from inscal_fg.session import _CHUNK_ROWS, _median_miss_deg

    rng = np.random.default_rng(17)
    for trial in range(12):
        n = int(rng.integers(2, 3 * _CHUNK_ROWS))
        ref_az, ref_el = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.1, 1.4, n)
        off = np.radians(rng.uniform(4.0, 6.0) * rng.uniform(0.5, 1.5, n))  # around 5 deg
        args = (ref_az + off, ref_el, np.zeros(n), np.zeros(n), np.zeros(n), ref_az, ref_el)
        full = _median_miss_deg(*args)
        for limit in (full, np.nextafter(full, 0.0), 5.0):
            quick = _median_miss_deg(*args, within_deg=limit)
            assert (quick <= limit) == (full <= limit), (trial, n, limit)
            assert quick == -np.inf or quick == full
