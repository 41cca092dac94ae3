"""TPOINT INDAT: the MMT pointing run against its published TPOINT fit, and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from inscal_fg.errors import InputError
from inscal_fg.session import Session
from inscal_fg.tpoint import looks_like_indat, read_indat, read_indat_header, write_indat
from scipy.optimize import least_squares

from inscal_fg import frames

DATA = Path(__file__).parent / "data"
K_AND_E = DATA / "k_and_e.dat"

TERMS = ("g", "h", "c", "b", "tilt_bow", "tilt_stbd", "tf", "tx")
# TPOINT's fit of k_and_e.dat as published with pytelpoint (notebooks/dev.ipynb "truths"), arcsec
TPOINT = dict(IA=1209.2612, IE=-2.9933, NPAE=-3.4724, CA=-5.9455)
TPOINT.update(AN=2.4950, AW=-10.3347, TF=21.4118, TX=-2.7165)
# TPOINT's sigmas of the same fit (sky-RMS scaled), arcsec
TPOINT_SIGMA = dict(g=1.29, h=0.30, c=1.87, b=1.55, tilt_bow=0.12, tilt_stbd=0.12, tf=0.89, tx=0.28)


def _tpoint_in_our_terms(azimuth_flip: bool) -> dict[str, float]:
    """docs/conventions.md's mapping g = IA, c = CA, b = NPAE, h = -IE, tilt_bow = AN,
    tilt_stbd = -AW; reading a south-based file north-based (A = 180 - A_file) flips IA, CA,
    NPAE, AN."""
    f = -1.0 if azimuth_flip else 1.0
    t = TPOINT
    return dict(
        g=f * t["IA"],
        h=-t["IE"],
        c=f * t["CA"],
        b=f * t["NPAE"],
        tilt_bow=f * t["AN"],
        tilt_stbd=-t["AW"],
        tf=t["TF"],
        tx=t["TX"],
    )


def _least_squares_fit(session: Session, terms: tuple[str, ...]):
    """Plain Gauss-Newton/LM fit of the exact model through frames.residual_and_jacobian
    (an independent reference implementation with scipy: the reader and the model are
    tested here without the factor graph).
    Returns (values_arcsec, sigma_s0_arcsec, sky_rms_arcsec, s0_arcsec)."""
    model = frames.Model("euler", terms)

    def rj(x):
        return frames.residual_and_jacobian(
            session.theo_az,
            session.theo_el,
            session.ref_az,
            session.ref_el,
            session.roll,
            session.pitch,
            session.heading,
            x,
            model,
        )

    res = least_squares(
        lambda x: rj(x)[0].ravel(),
        np.zeros(model.k),
        jac=lambda x: rj(x)[1].reshape(-1, model.k),
        method="lm",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    r, J = rj(res.x)
    J = J.reshape(-1, model.k)
    n_res = r.size  # 2N
    s0 = np.sqrt(
        np.sum(r**2) / (n_res - model.k)
    )  # docs/conventions.md: a-posteriori variance factor
    sky_rms = np.sqrt(np.sum(r**2) / session.n)  # TPOINT's sky RMS
    sigma = s0 * np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
    values = frames.params_dict(model, res.x)
    return (
        values,
        dict(zip(terms, sigma / frames.ARCSEC, strict=True)),
        sky_rms / frames.ARCSEC,
        s0 / frames.ARCSEC,
    )


@pytest.fixture(scope="module")
def k_and_e() -> Session:
    return read_indat(K_AND_E, azimuth_zero="south")


def test_k_and_e_reads_as_static_mount(k_and_e):
    s = k_and_e
    assert s.n == 80 and s.source_format == "tpoint"
    np.testing.assert_array_equal(s.row, np.arange(21, 101))  # file lines 21..100
    assert not s.roll.any() and not s.pitch.any() and not s.heading.any()
    # line 21: "192.3860283 77.3468410111111 -167.2778909 77.3475476", S = 0, E = 90
    assert np.degrees(s.ref_az[0]) == pytest.approx((180.0 - 192.3860283) % 360.0, abs=1e-9)
    assert np.degrees(s.theo_az[0]) == pytest.approx(180.0 + 167.2778909, abs=1e-9)
    assert np.degrees(s.ref_el[0]) == pytest.approx(77.3468410111111, abs=1e-12)
    assert np.degrees(s.theo_el[0]) == pytest.approx(77.3475476, abs=1e-12)
    assert s.warnings == []
    h = read_indat_header(K_AND_E)
    assert h.caption == "MMT Pointing Data from 08/21/2021" and h.options == ["ALTAZ"]
    assert h.lat_deg == pytest.approx(31 + 41 / 60 + 19.6 / 3600)
    assert (h.date, h.temp_c, h.pressure_hpa, h.height_m, h.rel_humidity) == (
        (2021, 8, 21),
        13.0,
        741.0,
        2608.0,
        0.75,
    )
    assert s.extra["pressure_hpa"].iloc[0] == 741.0


def test_north_reading_of_a_south_file_is_flagged():
    s = read_indat(K_AND_E)
    assert any("south-based" in w for w in s.warnings)


def test_k_and_e_fit_reproduces_tpoint(k_and_e):
    """The eight-term fit of the exact model reproduces TPOINT's published coefficients (in
    our north-based frame and names) to 0.05 arcsec, the sky RMS, and TPOINT's sigmas once
    ours (scaled by s0) are multiplied by sqrt((2N - k)/N)."""
    values, sigma, sky_rms, s0 = _least_squares_fit(k_and_e, TERMS)
    expected = _tpoint_in_our_terms(azimuth_flip=True)
    assert expected["g"] == pytest.approx(-1209.2612)  # the brief's numbers
    for name in TERMS:
        assert values[name] == pytest.approx(expected[name], abs=0.05), name
    assert sky_rms == pytest.approx(0.93, abs=0.01)
    n, k = k_and_e.n, len(TERMS)
    assert s0 == pytest.approx(sky_rms * np.sqrt(n / (2 * n - k)), rel=1e-12)
    for name in TERMS:
        tpoint_style = sigma[name] * np.sqrt((2 * n - k) / n)
        assert tpoint_style == pytest.approx(TPOINT_SIGMA[name], abs=0.006), name
        assert sigma[name] < TPOINT_SIGMA[name]


def test_reading_north_based_gives_tpoint_signs():
    """Read in the file's own azimuth sense, the same data give TPOINT's signs directly."""
    values, _, _, _ = _least_squares_fit(read_indat(K_AND_E, azimuth_zero="north"), TERMS)
    expected = _tpoint_in_our_terms(azimuth_flip=False)
    for name in TERMS:
        assert values[name] == pytest.approx(expected[name], abs=0.05), name


# --------------------------------------------------------------------------------------------
# Formats, masks, round trip, detection
# --------------------------------------------------------------------------------------------
HEAD = "! test file\nTest run\n: ALTAZ\n: NODA\n+31 41 19.6 2021 8 21 13.0 741 2608.0 0.75\n"


def _write(tmp_path: Path, text: str, name: str = "run.dat") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_dms_masked_end_and_sidereal_time(tmp_path):
    text = HEAD + (
        "10 30 00 45 00 00 10 30 36 45 00 18 1 00\n"  # line 6: d m s x4 + LST 1h00m
        "; 11 00 00 46 00 00 11 00 36 46 00 18 1 10\n"  # line 7: masked
        "-0 30 00 -0 10 00 359 30 36 -0 09 42 1 20 30 Vega\n"  # line 8: -0 deg handled
        "END\n"
    )
    s = read_indat(_write(tmp_path, text))
    np.testing.assert_array_equal(s.row, [6, 8])
    np.testing.assert_allclose(np.degrees(s.ref_az), [10.5, 359.5], atol=1e-12)
    np.testing.assert_allclose(np.degrees(s.ref_el), [45.0, -1 / 6], atol=1e-12)
    np.testing.assert_allclose(np.degrees(s.theo_el), [45.005, -(9 / 60 + 42 / 3600)], atol=1e-12)
    assert s.t_s[1] == pytest.approx(20.5 * 60 / 1.002737909350795)
    assert s.extra["indat_rest"].tolist() == ["", "Vega"]
    assert any("1 masked observation" in w and "7" in w for w in s.warnings)


BAD = [
    ("3 numbers", HEAD + "10 20 30\n", 6, "leading numbers"),
    ("elevation", HEAD + "10 95 10 45\n", 6, "outside -90..90"),
    ("minutes", HEAD + "10 61 00 45 00 00 10 30 36 45 00 18\n", 6, "deg min sec"),
    ("no altaz", "Run\n: NODA\n+31 41 19.6\n1 2 3 4\n", 3, "ALTAZ"),
    ("equat", "Run\n: EQUAT\n+31 41 19.6\n1 2 3 4\n", 3, "equatorial"),
    ("option first", ": ALTAZ\nRun\n", 1, "caption"),
    ("site", "Run\n: ALTAZ\nlatitude 31\n1 2 3 4\n", 3, "latitude"),
    ("humidity", "Run\n: ALTAZ\n+31 41 19.6 2021 8 21 13.0 741 2608.0 75\n1 2 3 4\n", 3, "0-1"),
    ("after end", HEAD + "10 20 30 40\nEND\n10 20 30 40\n", 8, "after END"),
    ("late option", HEAD + "10 20 30 40\n: ALTAZ\n", 7, "option line"),
    ("empty", HEAD, 5, "no observations"),
]


@pytest.mark.parametrize("label,text,line,what", BAD, ids=[b[0] for b in BAD])
def test_bad_lines_name_file_and_line(tmp_path, label, text, line, what):
    p = _write(tmp_path, text)
    with pytest.raises(InputError) as e:
        read_indat(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:{line}: "), msg
    assert what in msg and ";" in msg and "\n" not in msg


def test_write_read_round_trip(tmp_path, k_and_e):
    for zero in ("south", "north"):
        out = tmp_path / f"rt_{zero}.dat"
        write_indat(k_and_e, out, azimuth_zero=zero, caption="round trip")
        back = read_indat(out, azimuth_zero=zero)
        for f in ("ref_az", "ref_el", "theo_az", "theo_el"):
            d = np.angle(np.exp(1j * (getattr(back, f) - getattr(k_and_e, f))))
            assert np.abs(d).max() < 1e-9, f  # 7 decimals of a degree
        h = read_indat_header(out)
        assert h.caption == "round trip" and h.options == ["ALTAZ", "NODA"]
        assert h.lat_deg == pytest.approx(31.6887778, abs=1e-6)
        assert (h.temp_c, h.pressure_hpa, h.height_m, h.rel_humidity) == (13, 741, 2608, 0.75)
        assert looks_like_indat(out)


def test_write_refuses_a_moving_ship(k_and_e):
    moving = k_and_e.subset(np.arange(3))
    moving.roll = moving.roll + 0.01
    with pytest.raises(ValueError, match="static mount"):
        write_indat(moving, "/nonexistent/x.dat")


def test_looks_like_indat(tmp_path):
    assert looks_like_indat(K_AND_E)
    csv = _write(tmp_path, "theo_az_deg,theo_el_deg,t_s\n1,2,3\n", "s.csv")
    assert not looks_like_indat(csv)
    assert not looks_like_indat(tmp_path / "missing.dat")
    assert not looks_like_indat(_write(tmp_path, "Caption\n: ALTAZ\n", "short.dat"))


def test_missing_file_is_an_input_error(tmp_path):
    p = tmp_path / "nope.dat"
    with pytest.raises(InputError, match=rf"^{p}: cannot read"):
        read_indat(p)
    with pytest.raises(ValueError, match="azimuth_zero"):
        read_indat(K_AND_E, azimuth_zero="west")
