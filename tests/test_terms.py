"""Tests of the term table (inscal_fg/model/terms.py) and of the reading model built from it.

References: central differences (every basis derivative, the forward model's Jacobian with
azimuth-dependent terms), TPOINT's own definitions as written in its term routines
(tptPterms.c / tptPtermg.c, P. T. Wallace 2000: south-based azimuth A', observed = raw +
correction) evaluated independently here and converted to the project's convention, the
project's published sign table (docs/conventions.md), and round trips.
"""

from __future__ import annotations

import numpy as np
import pytest
from inscal_fg.frames import ARCSEC, Model

from inscal_fg import frames, terms

DEG = np.pi / 180.0

# every harmonic name in the AuxTel TPOINT fits used by tests/test_tpoint_models.py, and the
# issue's examples
FIT_HARMONICS = (
    "HACA2 HASA7 HESACE HESA2 HESA3 HESE HESE5 HESE7 HECE7 HESE8 HECE8 HSCA5CE8 HSSA6CE6 "
    "HSCE3 HSSE8 HSCE8 HASA2 HACA3 HECA2 HECA4 HECE3 HSSE5 HZCZ4"
).split()


def _angles(rng: np.random.Generator, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    return rng.uniform(0.0, 2 * np.pi, n), rng.uniform(8 * DEG, 80 * DEG, n)


def _arr(v, n):
    return np.broadcast_to(np.asarray(v, dtype=float), (n,))


@pytest.mark.parametrize("name", list(terms.TERMS) + FIT_HARMONICS + ["HZSE12", "HECA120"])
def test_every_basis_derivative_matches_central_differences(name):
    rng = np.random.default_rng(11)
    az, el = _angles(rng)
    term = terms.lookup(name)
    d = [_arr(v, az.size) for v in term.derivative(terms.Angles(az, el))]
    h = 1e-6
    fa_p, fe_p = term.basis(terms.Angles(az + h, el))
    fa_m, fe_m = term.basis(terms.Angles(az - h, el))
    ga_p, ge_p = term.basis(terms.Angles(az, el + h))
    ga_m, ge_m = term.basis(terms.Angles(az, el - h))
    num = [
        (_arr(fa_p, az.size) - _arr(fa_m, az.size)) / (2 * h),
        (_arr(ga_p, az.size) - _arr(ga_m, az.size)) / (2 * h),
        (_arr(fe_p, az.size) - _arr(fe_m, az.size)) / (2 * h),
        (_arr(ge_p, az.size) - _arr(ge_m, az.size)) / (2 * h),
    ]
    scale = max(1.0, max(float(np.max(np.abs(x))) for x in num))
    for analytic, numeric in zip(d, num, strict=True):
        np.testing.assert_allclose(analytic, numeric, atol=1e-6 * scale, rtol=0)


# TPOINT's definitions, in its own convention (A' south-based; (dA', dE) per unit coefficient),
# transcribed from the comments of tptPterms.c: the independent reference of the table.
def _tpoint_definition(name: str, a: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = np.zeros_like(a)
    o = np.ones_like(a)
    return {
        "IA": (o, z),
        "IE": (z, o),
        "CA": (1 / np.cos(e), z),
        "NPAE": (np.tan(e), z),
        "AN": (np.sin(a) * np.tan(e), np.cos(a)),
        "AW": (-np.cos(a) * np.tan(e), np.sin(a)),
        "TF": (z, -np.cos(e)),
        "TX": (z, -1 / np.tan(e)),
        "NRX": (o, -np.sin(e)),
        "NRY": (np.tan(e), np.cos(e)),
        "ACES": (np.sin(a), z),
        "ACEC": (np.cos(a), z),
        "ECES": (z, np.sin(e)),
        "ECEC": (z, np.cos(e)),
        "CRX": (np.cos(a + e) / np.cos(e), -np.sin(a + e)),
        "CRY": (np.sin(a + e) / np.cos(e), np.cos(a + e)),
    }[name]


def _tpoint_harmonic(name: str, a: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """tptPtermg's harmonic term, parsed here by hand from its name (independent of
    terms.harmonic_spec): result letter, then (S|C)(A|E|Z)[digits] factors."""
    import re

    result, rest = name[1], name[2:]
    f = np.ones_like(a)
    for func, coord, digits in re.findall(r"([SC])([AEZ])(\d*)", rest):
        w = {"A": a, "E": e, "Z": np.pi / 2 - e}[coord] * (int(digits) if digits else 1)
        f = f * (np.sin(w) if func == "S" else np.cos(w))
    z = np.zeros_like(a)
    return {"A": (f, z), "S": (f / np.cos(e), z), "E": (z, f), "Z": (z, -f)}[result]


def _to_project(p_a: np.ndarray, p_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TPOINT's (dA', dE) at A' = 180 deg - A -> the project's reading change (fA, fE):
    observed = raw + correction and A' = 180 deg - A give A_read = A_T + dA', E_read = E_T - dE."""
    return p_a, -p_e


@pytest.mark.parametrize(
    "tp",
    ["IA", "IE", "CA", "NPAE", "AN", "AW", "TF", "TX"] + [t.name for t in terms.TPOINT_FIXED_TERMS],
)
def test_table_matches_tpoint_definitions_with_its_sign(tp):
    rng = np.random.default_rng(5)
    az, el = _angles(rng)
    name = terms.from_tpoint(tp)
    term = terms.lookup(name)
    fa, fe = (_arr(v, az.size) for v in term.basis(terms.Angles(az, el)))
    ref_a, ref_e = _to_project(*_tpoint_definition(tp, np.pi - az, el))
    s = term.tpoint_sign  # value = s * TPOINT coefficient  ->  basis = ref / s
    np.testing.assert_allclose(fa, ref_a / s, atol=1e-12)
    np.testing.assert_allclose(fe, ref_e / s, atol=1e-12)


@pytest.mark.parametrize(
    "name", FIT_HARMONICS + ["HESACE", "HZCZ4", "HSSE5", "HECE12SA", "HASA123"]
)
def test_harmonic_terms_match_tptptermg_and_round_trip(name):
    spec = terms.harmonic_spec(name)
    assert terms.harmonic_name(spec) == name  # name -> basis spec -> name
    assert terms.from_tpoint(name) == name and terms.to_tpoint(name) == name
    rng = np.random.default_rng(3)
    az, el = _angles(rng)
    fa, fe = (_arr(v, az.size) for v in terms.lookup(name).basis(terms.Angles(az, el)))
    ref_a, ref_e = _to_project(*_tpoint_harmonic(name, np.pi - az, el))
    np.testing.assert_allclose(fa, ref_a, atol=1e-12)
    np.testing.assert_allclose(fe, ref_e, atol=1e-12)


def test_hesace_and_hasa2_by_hand():
    """Two terms written out: HESACE (dE = c sin A' cos E) and HASA2 (dA' = c sin 2A'), at
    A = 30 deg (A' = 150 deg), E = 40 deg."""
    t = terms.Angles(np.array([30 * DEG]), np.array([40 * DEG]))
    _, fe = terms.lookup("HESACE").basis(t)
    np.testing.assert_allclose(fe, -np.sin(150 * DEG) * np.cos(40 * DEG))
    fa, _ = terms.lookup("HASA2").basis(t)
    np.testing.assert_allclose(fa, np.sin(300 * DEG))


@pytest.mark.parametrize(
    "name, what",
    [
        ("foo", "unknown term 'foo'"),
        ("IA", "TPOINT's name for 'g'"),
        ("IE", "h = -IE"),
        ("G", "did you mean 'g'"),
        ("HXSA2", "equatorial or rotator"),
        ("HASH2", "hour angle"),
        ("HASA1", "write HASA"),
        ("HASA0", "multiplier"),
        ("HASA2CE", "cannot read a factor"),  # 'C' 'E' ok ... then nothing: fine? see below
        ("HSCA12CE8", "at most 8 characters"),
        ("HASA1234", "at most 3 digits"),
        ("HA", "not a harmonic term"),
        ("HASASESA", "one or two factors"),
    ],
)
def test_unknown_or_malformed_names_are_errors(name, what):
    if name == "HASA2CE":  # a valid two-factor name: sin 2A' cos E
        assert terms.is_term(name)
        return
    with pytest.raises(ValueError, match=what.replace("(", r"\(").replace(")", r"\)")):
        terms.lookup(name)
    with pytest.raises(ValueError, match="unknown parameter"):
        Model("euler", ("g", name))


def test_unknown_fixed_name_is_an_error_not_a_silent_tx():
    """The old model gave any unlisted name tx's Jacobian; now it is an error everywhere."""
    model = Model("euler", ("g",))
    z = np.zeros(3)
    with pytest.raises(ValueError, match="unknown term"):
        frames.predict_reading(z, z + 0.5, z, z, z, np.zeros(1), model, fixed={"tz": 1e-5})


ALL_KINDS = (
    "tilt_bow",
    "tilt_stbd",
    "g",
    "h",
    "c",
    "b",
    "tf",
    "tx",
    "NRX",
    "NRY",
    "ACES",
    "ACEC",
    "ECES",
    "ECEC",
    "CRX",
    "CRY",
    "HASA2",
    "HESACE",
    "HSCA5CE8",
    "HZCZ4",
    "HECA2",
)


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_forward_jacobian_with_azimuth_terms_matches_central_differences(ins_model):
    """Terms that depend on the azimuth make d(reading)/d(A_T) differ from 1 and
    d(E_read)/d(A_T) non-zero: the INS and tilt columns go through that 2x2 slope."""
    rng = np.random.default_rng(21)
    n = 60
    ref_az = rng.uniform(0, 2 * np.pi, n)
    ref_el = rng.uniform(15 * DEG, 70 * DEG, n)
    roll, pitch = rng.uniform(-5 * DEG, 5 * DEG, (2, n))
    heading = rng.uniform(0, 2 * np.pi, n)
    params = frames.INS_PARAMS[ins_model] + ALL_KINDS
    model = Model(ins_model, params)
    x = rng.uniform(-600, 600, model.k) * ARCSEC  # up to 10 arcmin: second-order effects show
    fixed = {"ECEC": 40 * ARCSEC, "HACA3": -70 * ARCSEC}
    _, _, J = frames.predict_reading(ref_az, ref_el, roll, pitch, heading, x, model, fixed, True)
    h = 1e-7
    for j in range(model.k):
        dx = np.zeros(model.k)
        dx[j] = h
        ap, ep, _ = frames.predict_reading(
            ref_az, ref_el, roll, pitch, heading, x + dx, model, fixed
        )
        am, em, _ = frames.predict_reading(
            ref_az, ref_el, roll, pitch, heading, x - dx, model, fixed
        )
        np.testing.assert_allclose(J[:, 0, j], frames.wrap_pi(ap - am) / (2 * h), atol=2e-6)
        np.testing.assert_allclose(J[:, 1, j], (ep - em) / (2 * h), atol=2e-6)


def test_correct_reading_inverts_the_model_with_harmonic_terms():
    rng = np.random.default_rng(8)
    n = 50
    ref_az = rng.uniform(0, 2 * np.pi, n)
    ref_el = rng.uniform(10 * DEG, 75 * DEG, n)
    roll, pitch = rng.uniform(-3 * DEG, 3 * DEG, (2, n))
    heading = rng.uniform(0, 2 * np.pi, n)
    model = Model("level", ("eps_n", "eps_e", "eps_d") + ALL_KINDS)
    x = rng.uniform(-300, 300, model.k) * ARCSEC
    ra, re_, _ = frames.predict_reading(ref_az, ref_el, roll, pitch, heading, x, model)
    az, el = frames.correct_reading(ra, re_, roll, pitch, heading, x, model)
    assert np.max(np.abs(frames.wrap_pi(az - ref_az))) / ARCSEC < 1e-7
    assert np.max(np.abs(el - ref_el)) / ARCSEC < 1e-7


def test_reading_terms_add_their_basis_exactly():
    """At zero INS and tilt, the reading is the direction plus sum x basis (first order by
    definition: the terms are the model, not an approximation of one)."""
    rng = np.random.default_rng(4)
    az, el = _angles(rng, 40)
    names = ("g", "c", "HASA2", "NRX", "CRY", "HZCZ4")
    model = Model("euler", names)
    x = np.array([30.0, -20.0, 5.0, 8.0, -4.0, 3.0]) * ARCSEC
    z = np.zeros_like(az)
    ra, re_, _ = frames.predict_reading(az, el, z, z, z, x, model)
    ea = np.zeros_like(az)
    ee = np.zeros_like(az)
    for name, v in zip(names, x, strict=True):
        fa, fe = terms.lookup(name).basis(terms.Angles(az, el))
        ea += v * fa
        ee += v * fe
    np.testing.assert_allclose(frames.wrap_pi(ra - az), ea, atol=1e-15)
    np.testing.assert_allclose(re_ - el, ee, atol=1e-15)


def test_south_signs_match_the_published_table():
    """docs/stars_and_tpoint.md's table (derived by hand, checked on the MMT run) against the
    signs the table derives by reflecting each basis."""
    published = {
        "g": (1, -1), "h": (-1, -1), "c": (1, -1), "b": (1, -1),
        "tilt_bow": (1, -1), "tilt_stbd": (-1, -1), "tf": (1, 1), "tx": (1, 1),
    }  # fmt: skip
    for name, (north, south) in published.items():
        assert terms.tpoint_sign(name, "north") == north
        assert terms.tpoint_sign(name, "south") == south
    # reflection: sin kA' terms keep or flip sign with k; NRX's parts reflect differently
    assert terms.tpoint_sign("HASA2", "south") == 1.0  # sin(2(pi - A)) = -sin 2A, azimuth flips
    assert terms.tpoint_sign("HESA2", "south") == -1.0
    assert terms.tpoint_sign("HECE3", "south") == 1.0
    assert terms.tpoint_sign("NRX", "south") is None
    assert terms.tpoint_sign("CRX", "south") is None


def test_docs_table_is_the_generated_one():
    """docs/terms.md carries the table generated from the declarations (python -m
    inscal_fg.terms); a declaration changed without regenerating it fails here."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "terms.md").read_text()
    begin, end = "<!-- TERMS:BEGIN -->\n", "<!-- TERMS:END -->"
    block = text[text.index(begin) + len(begin) : text.index(end)]
    assert block == terms.markdown_table()


@pytest.mark.parametrize(
    "harmonic, fixed, sign",
    [("HASA", "ACES", 1), ("HACA", "ACEC", 1), ("HESE", "ECES", 1), ("HECE", "ECEC", 1),
     ("HSCE", "g", 1), ("HSSE", "b", 1), ("HZSZ", "tf", 1)],
)  # fmt: skip
def test_harmonic_names_that_are_fixed_terms(harmonic, fixed, sign):
    """docs/terms.md names these pairs as the same function (fit one of each)."""
    rng = np.random.default_rng(2)
    t = terms.Angles(*_angles(rng, 30))
    for a, b in zip(terms.lookup(harmonic).basis(t), terms.lookup(fixed).basis(t), strict=True):
        np.testing.assert_allclose(_arr(a, 30), sign * _arr(b, 30), atol=1e-12)


def test_ship_theodolite_with_circle_and_bearing_harmonics_recovers_truth():
    """A simulated cruise (ship motion, four headings, 3-arcsec noise) whose theodolite has a
    horizontal-circle error sin 2A' (HASA2) and a bearing wobble in elevation (HESA2, HECA2)
    beside the usual errors: fitted with those terms every determined parameter is within
    3 sigma of the truth, and leaving them out leaves a misfit the noise cannot explain."""
    from inscal_fg.session import session_from_frame

    from inscal_fg import factors
    from inscal_fg import simulate as sim

    harmonics = {"HASA2": 8.0, "HESA2": 6.0, "HECA2": -5.0}
    sc = sim.preset(
        "cruise",
        n=1500,
        pass_duration_s=10.0,
        drift_arcsec_per_sqrt_s={},
        sky="fixed",
        ref_az_deg=(10.0, 75.0, 140.0, 205.0, 270.0, 335.0),
        ref_el_deg=(25.0, 60.0, 40.0, 70.0, 30.0, 50.0),
    )
    sc = sim.Scenario(**{**sc.__dict__, "params_arcsec": {**sc.params_arcsec, **harmonics}})
    table, truth = sim.simulate(sc, 5)
    session = session_from_frame(table)
    names = frames.DEFAULT_PARAMS["euler"] + tuple(harmonics)
    est = factors.solve(session, Model("euler", names), robust="none")
    p = est.params_arcsec()
    checked = 0
    for j, name in enumerate(names):
        if est.determined is not None and not est.determined[j]:
            continue
        sig = p[name]["sigma"]
        assert abs(p[name]["value"] - truth["params"][name]) < 3 * sig, (name, p[name])
        checked += 1
    assert checked >= 8 and all(est.determined[names.index(h)] for h in harmonics)
    base = factors.solve(session, Model("euler", frames.DEFAULT_PARAMS["euler"]), robust="none")
    assert base.rms_arcsec > 1.2 * est.rms_arcsec
