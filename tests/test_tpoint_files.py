"""TPOINT files as bad input and as the writer's own output (issue 25).

The model file's count line and every number in it are parsed strictly (a count of 1e400 was
an OverflowError, exit 1); every term's value, held (``=``) or fitted, is within the range of a
calibration parameter (``=CA 1e308`` was accepted, then blamed on the fit); the writer's output
always reads back (``T10000`` and values or sigmas too wide for TPOINT's columns ran into the
field before them); a file that is not ASCII/UTF-8 text (UTF-16, NUL bytes, invalid UTF-8) is
one printable line, as is every error that quotes a line of the file.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from inscal_fg.compare import main as compare_main
from inscal_fg.errors import InputError

from inscal_fg import terms, tpoint

DATA = Path(__file__).resolve().parent / "data"
K_AND_E = DATA / "k_and_e.dat"

MOD = """\
a model written for this test
T   53   1.3005    0.000   0.0000
  IA       -291.2637     0.97020
 =IE         +0.0000
& HSCA5CE8   -6.8105     2.00053
  CA        +90.1588     0.70038
END
"""


def _error(path: Path) -> str:
    with pytest.raises(InputError) as err:
        tpoint.read_model(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.isprintable(), repr(msg)
    return msg


# --------------------------------------------------------------------------------------------
# The count line and the numbers
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "second, what",
    [
        ("T 1e400   1.3005    0.000   0.0000", "observation count '1e400' is not a whole number"),
        ("T 53.5   1.3005    0.000   0.0000", "observation count '53.5'"),
        ("T 5.3e1   1.3005    0.000   0.0000", "observation count '5.3e1'"),
        ("T -53   1.3005    0.000   0.0000", "observation count '-53'"),
        ("T 2000000000 1.3005 0.000 0.0000", "observation count '2000000000'"),
        ("T 53 1e400 0.000 0.0000", "sky RMS (arcsec) 1e400 is outside"),
        ("T 53 -1.0 0.000 0.0000", "sky RMS (arcsec) -1.0 is outside"),
        ("T 53 1.3 1e400 0.0000", "refraction A 1e400 is outside"),
        ("T 53 1.3 0.0 -1e6", "refraction B -1e6 is outside"),
        ("T 53 1.3", "is not 'T|S nobs skyrms refA refB'"),
    ],
)
def test_count_line_numbers_are_parsed_strictly(tmp_path, second, what):
    p = tmp_path / "m.mod"
    p.write_text(MOD.replace("T   53   1.3005    0.000   0.0000", second))
    msg = _error(p)
    assert msg.startswith(f"{p}:2: ") and what in msg


@pytest.mark.parametrize(
    "line, what",
    [
        (" =CA 1e12", "held term CA = 1e12 arcsec is beyond +-36000 arcsec"),
        (" =CA 1e308", "held term CA = 1e308 arcsec is beyond +-36000 arcsec"),
        (" =CA 1e400", "held term CA = 1e400 arcsec is beyond"),
        (" =CA -36000.0001", "held term CA = -36000.0001 arcsec is beyond"),
        ("  CA 1e5 0.7", "term CA = 1e5 arcsec is beyond +-36000 arcsec"),
        ("  CA 90.1 -0.7", "sigma -0.7 of CA is not a finite number >= 0"),
        ("  CA 90.1 1e400", "sigma 1e400 of CA is not a finite number >= 0"),
    ],
)
def test_term_values_are_range_checked(tmp_path, line, what):
    p = tmp_path / "m.mod"
    p.write_text(MOD.replace("  CA        +90.1588     0.70038", line))
    msg = _error(p)
    assert msg.startswith(f"{p}:6: ") and what in msg


def test_values_at_the_bound_are_read(tmp_path):
    p = tmp_path / "m.mod"
    p.write_text(MOD.replace("  CA        +90.1588     0.70038", " =CA -36000.0000"))
    assert tpoint.read_model(p).terms[-1].value_arcsec == -36000.0


def test_held_term_beyond_the_range_is_blamed_on_its_value_by_compare(tmp_path, capsys):
    p = tmp_path / "held.mod"
    p.write_text(MOD.replace("  CA        +90.1588     0.70038", " =CA 1e308"))
    assert compare_main([str(K_AND_E), "--model", str(p), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"error: {p}:6: held term CA = 1e308 arcsec") and "elevation" not in err
    p.write_text(MOD.replace("T   53", "T 1e400"))
    assert compare_main([str(K_AND_E), "--model", str(p), "--quiet"]) == 2
    assert "observation count '1e400'" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# The writer's output reads back
# --------------------------------------------------------------------------------------------
def test_the_writer_keeps_tpoints_columns_where_the_numbers_fit(tmp_path):
    p = tmp_path / "m.mod"
    p.write_text(MOD)
    assert tpoint.model_text(tpoint.read_model(p)) == MOD


def test_the_writer_separates_fields_too_wide_for_tpoints_columns(tmp_path):
    mod = tpoint.TpointModelFile(
        "wide",
        [
            tpoint.ModTerm("HSCA5CE8", 1234.5678, 123456.78901, parallel=True),
            tpoint.ModTerm("IA", -35999.9999, 100000.0),
            tpoint.ModTerm("NPAE", 12345.6789, None, fixed=True),
        ],
        n_obs=10000,
        sky_rms_arcsec=1234.5,
        refraction=(-12345.678, 35999.0),
    )
    text = tpoint.model_text(mod)
    lines = text.splitlines()
    assert lines[1] == "T 10000 1234.5000 -12345.678 35999.0000"
    assert lines[2] == "& HSCA5CE8 +1234.5678 123456.78901"
    assert lines[3] == "  IA      -35999.9999 100000.00000"
    assert lines[4] == " =NPAE    +12345.6789"
    out = tmp_path / "wide.mod"
    tpoint.write_model(out, mod)
    back = tpoint.read_model(out)
    assert (back.n_obs, back.sky_rms_arcsec, back.refraction) == (
        10000,
        1234.5,
        (-12345.678, 35999.0),
    )
    assert [
        (t.tpoint, t.value_arcsec, t.sigma_arcsec, t.fixed, t.parallel) for t in back.terms
    ] == [
        ("HSCA5CE8", 1234.5678, 123456.78901, False, True),
        ("IA", -35999.9999, 100000.0, False, False),
        ("NPAE", 12345.6789, None, True, False),
    ]


def test_tpoints_own_full_columns_are_read(tmp_path):
    """TPOINT's fixed columns at their widths: the count (I5) right after the letter, a sky RMS
    of 1000 or more right after the count, an 8-letter name right before its value."""
    p = tmp_path / "t.mod"
    p.write_text(
        "TPOINT at full width\nT123451000.0000    0.000   0.0000\n"
        "& HSCA5CE8+1234.5678     2.00053\n  IA       -291.2637     0.97020\nEND\n"
    )
    mod = tpoint.read_model(p)
    assert (mod.n_obs, mod.sky_rms_arcsec) == (12345, 1000.0)
    assert [(t.tpoint, t.value_arcsec, t.parallel) for t in mod.terms] == [
        ("HSCA5CE8", 1234.5678, True),
        ("IA", -291.2637, False),
    ]


@pytest.mark.parametrize(
    "change, what",
    [
        (dict(value=1e5), "term IA = 100000 arcsec is beyond +-36000"),
        (dict(value=math.nan), "term IA = nan arcsec"),
        (dict(sigma=math.inf), "sigma inf of IA"),
        (dict(n_obs=10**10), "observation count 10000000000"),
        (dict(n_obs=53.0), "observation count 53.0"),
        (dict(sky=1e6), "sky RMS 1e+06 arcsec"),
        (dict(name="IH"), "IH"),
    ],
)
def test_the_writer_refuses_what_its_reader_would(tmp_path, change, what):
    term = tpoint.ModTerm(
        change.get("name", "IA"), change.get("value", 1.0), change.get("sigma", 0.5)
    )
    mod = tpoint.TpointModelFile(
        "x", [term], n_obs=change.get("n_obs", 53), sky_rms_arcsec=change.get("sky", 1.0)
    )
    out = tmp_path / "out.mod"
    with pytest.raises(InputError) as err:
        tpoint.write_model(out, mod)
    msg = str(err.value)
    assert msg.startswith(f"{out}: ") and what in msg and "not written" in msg and "\n" not in msg
    assert not out.exists()


def test_a_template_record_beyond_the_ranges_is_malformed():
    """A calibration's tpoint_model.template goes through the same checks (ValueError, which
    the calibration reader reports as malformed; 1e400 was an OverflowError)."""
    mod = tpoint.TpointModelFile("x", [tpoint.ModTerm("IA", 1.0, 0.5)], n_obs=53)
    rec = tpoint.model_record(mod)
    assert tpoint.model_from_record(rec) == mod
    for key, bad in (("n_obs", 1e400), ("n_obs", 53.5), ("n_obs", 10**400)):
        with pytest.raises(ValueError, match="n_obs|observation count"):
            tpoint.model_from_record({**rec, key: bad})
    rec["terms"][0]["value_arcsec"] = 10**400
    with pytest.raises(ValueError):
        tpoint.model_from_record(rec)
    rec["terms"][0]["value_arcsec"] = 1e12
    with pytest.raises(ValueError, match="beyond"):
        tpoint.model_from_record(rec)


_NAMES = sorted(
    {terms.from_tpoint(n): n for n in [t.tpoint for t in terms.TERMS.values() if t.tpoint]}.values()
) + ["HASA2", "HECE3", "HSCA5CE8", "HZSA999", "HESE", "HSSA6CE6", "HACA2"]  # one name per term


def _magnitude(lo_exp: int, bound: float):
    """Floats across magnitudes 10^lo_exp .. bound (a mantissa and a decimal exponent), either
    sign, and 0."""
    hi_exp = math.floor(math.log10(bound))
    mags = st.tuples(st.floats(1.0, 9.999), st.integers(lo_exp, hi_exp)).map(
        lambda p: min(p[0] * 10.0 ** p[1], bound)
    )
    return st.one_of(st.just(0.0), mags, mags.map(lambda v: -v))


@st.composite
def _models(draw):
    names = draw(st.lists(st.sampled_from(_NAMES), min_size=1, max_size=12, unique=True))
    out = []
    for n in names:
        fixed = draw(st.booleans())
        value = draw(_magnitude(-5, 36000.0))
        sigma = None if fixed else abs(draw(_magnitude(-6, 1e9)))
        out.append(tpoint.ModTerm(n, value, sigma, fixed, draw(st.booleans())))
    return tpoint.TpointModelFile(
        draw(st.text(st.sampled_from("abc XYZ019#!,:"), min_size=1, max_size=90)),
        out,
        method=draw(st.sampled_from("TS")),
        n_obs=draw(st.one_of(st.integers(0, 10**7), st.sampled_from([9999, 10000, 99999, 10**5]))),
        sky_rms_arcsec=abs(draw(_magnitude(-5, 648000.0))),
        refraction=(draw(_magnitude(-4, 36000.0)), draw(_magnitude(-4, 36000.0))),
    )


_EDGE = tpoint.TpointModelFile(
    "edges",
    [
        tpoint.ModTerm("HSCA5CE8", -36000.0, 99999.99999, parallel=True),
        tpoint.ModTerm("IA", 36000.0, 1e5),
        tpoint.ModTerm("HZSA999", 999.99995, 1e9),
        tpoint.ModTerm("NPAE", -1000.0, None, fixed=True, parallel=True),
    ],
    n_obs=10**7,
    sky_rms_arcsec=648000.0,
    refraction=(-36000.0, 36000.0),
)


@settings(
    max_examples=120,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(mod=_models())
@example(mod=_EDGE)
def test_write_then_read_gives_the_model_back(tmp_path, mod):
    """Any model within the reader's ranges, values and sigmas across magnitudes, counts up to
    10^7: write -> read gives the same terms, flags, count and numbers to the written
    precision (values 0.0001, sigmas 0.00001 arcsec)."""
    p = tmp_path / "prop.mod"
    p.write_text(tpoint.model_text(mod))  # write_model is this text, written atomically
    back = tpoint.read_model(p)
    assert back.method == mod.method and back.n_obs == mod.n_obs
    assert back.sky_rms_arcsec == float(f"{mod.sky_rms_arcsec:.4f}")
    assert back.refraction == (
        float(f"{mod.refraction[0]:.3f}"),
        float(f"{mod.refraction[1]:.4f}"),
    )
    assert [(t.tpoint, t.fixed, t.parallel) for t in back.terms] == [
        (t.tpoint, t.fixed, t.parallel) for t in mod.terms
    ]
    for got, want in zip(back.terms, mod.terms, strict=True):
        assert got.value_arcsec == float(f"{want.value_arcsec:.4f}")
        if want.fixed:
            assert got.sigma_arcsec is None
        else:
            assert got.sigma_arcsec == float(f"{want.sigma_arcsec:.5f}")
    assert tpoint.model_text(back) == p.read_text()  # and it writes the same text again


# --------------------------------------------------------------------------------------------
# Encodings and unprintable characters
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "encode, what",
    [
        (lambda t: t.encode("utf-16"), "UTF-16 text (byte-order mark"),
        (lambda t: t.encode("utf-16-le"), "UTF-16 text without a byte-order mark"),
        (lambda t: t.encode("utf-16-be"), "UTF-16 text without a byte-order mark"),
        (lambda t: t.encode("utf-32"), "UTF-32 text (byte-order mark"),
        (lambda t: t.replace("IA ", "IA\x00").encode(), "a NUL byte"),
        (lambda t: t.replace("a model", "a mod\xe8le").encode("latin-1"), "invalid UTF-8 \\xe8"),
    ],
)
@pytest.mark.parametrize("reader", ["model", "indat"])
def test_a_file_that_is_not_utf8_text_is_one_printable_line(tmp_path, encode, what, reader):
    text = MOD if reader == "model" else K_AND_E.read_text().replace("MMT", "a model MMT IA ")
    p = tmp_path / ("m.mod" if reader == "model" else "run.dat")
    p.write_bytes(encode(text))
    with pytest.raises(InputError) as err:
        (tpoint.read_model if reader == "model" else tpoint.read_indat)(p)
    msg = str(err.value)
    assert msg.isprintable() and "\x00" not in msg, repr(msg)
    assert msg.startswith(f"{p}:") and what in msg and "ASCII or UTF-8" in msg


def test_a_utf16_model_file_through_compare_prints_no_nul(tmp_path, capsys):
    p = tmp_path / "m.mod"
    p.write_bytes(MOD.encode("utf-16-le"))
    assert compare_main([str(K_AND_E), "--model", str(p), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "\x00" not in err and err.strip().splitlines()[-1].startswith(f"error: {p}:1: ")


def test_a_utf8_bom_is_read(tmp_path):
    p = tmp_path / "m.mod"
    p.write_bytes(b"\xef\xbb\xbf" + MOD.encode())
    assert tpoint.read_model(p).caption == "a model written for this test"


@pytest.mark.parametrize(
    "reader, old, new, shown",
    [
        ("model", "T   53", "T\x1b[31m53", "\\x1b[31m53"),
        ("model", "  CA        +90.1588", "  CA   \x07     +x90.1588", "\\x07"),
        ("model", "  CA ", "  C\x7fA ", "C\\x7fA"),
        ("indat", "192.3860283 77.3468410111111", "192.3860283 \x1b]0;x\x07", "\\x1b]0;x\\x07"),
    ],
)
def test_quoted_lines_show_control_characters_escaped(tmp_path, reader, old, new, shown):
    p = tmp_path / ("m.mod" if reader == "model" else "run.dat")
    base = MOD if reader == "model" else K_AND_E.read_text()
    assert old in base
    p.write_text(base.replace(old, new, 1))
    with pytest.raises(InputError) as err:
        (tpoint.read_model if reader == "model" else tpoint.read_indat)(p)
    msg = str(err.value)
    assert msg.isprintable() and shown in msg, repr(msg)
