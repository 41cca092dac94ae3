"""TPOINT model files (.mod) and real fits with TPOINT's harmonic terms.

References: TPOINT's own published fits of Rubin Observatory AuxTel pointing runs (the .mod
files TPOINT wrote, lsst-ts/ts_analysis_notebooks, notebooks/auxtel/atptg/pointing_model/data/,
commit a0fa51071f927cc07e13f029559eab560edda5a6; the coefficients are quoted below as published
results, see tests/data/README.md), fitted here from the INDAT runs in
../shared/validation/auxtel/ (GPL-3.0: read from there, never copied; the tests skip when the
folder is absent); TPOINT's sequential application of its terms re-implemented here from its
documented behaviour (tptPterms.c / tptPtappl.c: each term evaluated where the previous ones
left the position, a '&' term where the preceding one was); the MMT run in tests/data.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from inscal_fg.compare import main as compare_main
from inscal_fg.errors import InputError
from inscal_fg.frames import ARCSEC, Model

from inscal_fg import factors, terms, tpoint

_ROOT = Path(__file__).resolve().parents[1]
AUXTEL = (
    next(
        (p for p in (_ROOT.parent / "shared", _ROOT.parent.parent / "shared") if p.is_dir()),
        _ROOT.parent / "shared",
    )
    / "validation"
    / "auxtel"
)  # ../shared beside the checkout (or one level up, for a worktree)
DATA = Path(__file__).resolve().parent / "data"

# TPOINT's published fits: "T nobs skyrms" then the terms, as TPOINT wrote them ('=' fixed,
# '&' parallel; value and sigma in arcsec).
PUBLISHED = {
    "20220406_fauto": (
        "AT_point_data_20220406_tw004_corr.dat",
        "T 53 1.3005;IA -291.2637 0.97020;=IE +0.0000;& HASA2 -1.1554 0.37209;"
        "& HACA3 +2.9538 0.39631;& HESA2 +1.3085 0.24789;& HECA2 +0.7709 0.26679;"
        "& HESA3 -2.0721 0.24733;& HECA4 -1.2308 0.29626;& HESE -208.3190 1.55860;"
        "& HECE3 -21.2576 1.77366;=NPAE +0.0000;CA +90.1588 0.70038;& HSSE5 -0.8957 0.31384;"
        "AN +39.2040 0.21342;AW +71.0621 0.21159;TF +86.8792 3.28420;TX10 +11.9248 1.77798",
    ),
    "20220406_basic": (
        "AT_point_data_20220406_tw004_corr.dat",
        "T 54 3.1416;IA -292.0063 2.16741;IE -213.0469 0.90851;AN +39.1647 0.50375;"
        "AW +70.8896 0.49754;TX10 -6.8641 0.72265;CA +90.9256 1.51859",
    ),
    "20200314_fauto": (
        "AT_point_file_20200315T022713.dat",
        "T 44 5.4571;IA -269.5012 2.56775;=IE +0.0000;& HACA2 -11.8900 1.98195;"
        "& HASA7 -12.2818 1.97042;& HESACE -11.5542 2.69614;& HESA2 +2.8510 1.29124;"
        "& HESA3 -2.5314 1.11570;& HESE -223.2137 17.81603;& HESE5 -239.9755 85.83131;"
        "& HESE7 -191.7763 55.37118;& HECE7 -228.0964 108.50756;& HESE8 +136.2314 62.53789;"
        "& HECE8 -46.3245 19.07539;NPAE -50.9698 3.61369;=CA +0.0000;"
        "& HSCA5CE8 -6.8105 2.00053;& HSSA6CE6 -4.8632 1.92878;& HSCE3 -7.3873 2.83888;"
        "& HSSE8 -5.4889 1.40593;& HSCE8 -5.8167 1.36759;AN +44.2612 1.12958;"
        "AW +69.8947 1.42829;TF +491.2659 131.17930;TX10 -126.6896 50.73971",
    ),
    "20200219_manual": (
        "AT_point_file_20200219T031756.dat",
        "T 18 22.2663;IE -274.0004 76.78306;IA -169.0691 107.22997;CA -58.4260 61.26591;"
        "AN +47.4471 6.16151;AW +61.2971 5.95706;NRX -4.8653 66.85447;NRY -19.3969 52.23864",
    ),
    "20200219_fauto": (
        "AT_point_file_20200219T031756.dat",
        "T 18 23.2020;IA -213.2994 13.35831;IE -279.3958 5.67797;NPAE -69.0157 9.04990;"
        "=CA +0.0000;AN +49.0853 6.26479;AW +60.3376 6.15091",
    ),
    "20200125_try1": (
        "AT_point_file_20200125.dat",
        "T 17 14.2722;IA -237.8780 10.19440;IE -297.6057 15.38386;NPAE -35.9904 9.25612;"
        "AN +55.2681 4.37479;AW +65.7502 4.08730;TF -122.7134 56.55782;TX10 +35.8847 23.91829",
    ),
    "20200125_same": (
        "AT_point_file_20200125.dat",
        "T 17 16.1403;IA -238.5398 11.53241;IE -268.9222 8.88802;NPAE -36.0711 10.44930;"
        "AN +57.5915 4.78041;AW +65.7287 4.62127;TX10 -13.7374 8.01194",
    ),
}


def _published(key: str) -> tuple[str, tpoint.TpointModelFile]:
    data, text = PUBLISHED[key]
    items = text.split(";")
    _, n, sky = items[0].split()
    out = []
    for item in items[1:]:
        parallel = item.startswith("&")
        item = item.lstrip("& ")
        fixed = item.startswith("=")
        parts = item.lstrip("=").split()
        sigma = None if fixed else float(parts[2])
        out.append(tpoint.ModTerm(parts[0], float(parts[1]), sigma, fixed, parallel))
    mod = tpoint.TpointModelFile("LSST Auxiliary Telescope", out, "T", int(n), float(sky))
    return data, mod


def _auxtel(name: str):
    path = AUXTEL / name
    if not path.is_file():
        pytest.skip(f"validation data {path} absent (GPL-3.0, not shipped)")
    return tpoint.read_indat(path)


def _fit(session, mod, robust="none"):
    params, fixed = tpoint.model_params(mod)
    est = factors.solve(
        session, Model("euler", params), robust=robust, fixed=fixed or None,
        weak_sigma_arcsec=1e5,  # TPOINT reports every fitted term
    )  # fmt: skip
    n_used = session.n - len(est.rejected_rows)
    fm, left_out = tpoint.fit_model(est, n_used, template=mod)
    assert left_out == []
    return est, fm, n_used


def _z(fm, mod) -> dict[str, float]:
    got = {t.tpoint: t for t in fm.terms}
    return {t.tpoint: (got[t.tpoint].value_arcsec - t.value_arcsec) / t.sigma_arcsec
            for t in mod.fitted()}  # fmt: skip


# --------------------------------------------------------------------------------------------
# The file format
# --------------------------------------------------------------------------------------------
MOD_TEXT = """\
a model written for this test
T   53   1.3005    0.000   0.0000
  IA       -291.2637     0.97020
 =IE         +0.0000
& HASA2      -1.1554     0.37209
& HSCA5CE8   -6.8105     2.00053
 =NPAE       +3.5000
  CA        +90.1588     0.70038
  AN        +39.2040     0.21342
  AW        +71.0621     0.21159
  TX10      +11.9248     1.77798
END
"""


def test_model_file_reads_and_writes_back_byte_for_byte(tmp_path):
    p = tmp_path / "m.mod"
    p.write_text(MOD_TEXT)
    mod = tpoint.read_model(p)
    assert (mod.method, mod.n_obs, mod.sky_rms_arcsec) == ("T", 53, 1.3005)
    assert [t.tpoint for t in mod.terms] == "IA IE HASA2 HSCA5CE8 NPAE CA AN AW TX10".split()
    assert [t.name for t in mod.terms] == "g h HASA2 HSCA5CE8 b c tilt_bow tilt_stbd tx".split()
    assert [t.fixed for t in mod.terms] == [False, True, False, False, True] + [False] * 4
    assert [t.parallel for t in mod.terms] == [False, False, True, True] + [False] * 5
    assert tpoint.model_text(mod) == MOD_TEXT
    params, fixed = tpoint.model_params(mod)
    assert params == ("g", "HASA2", "HSCA5CE8", "c", "tilt_bow", "tilt_stbd", "tx")
    assert fixed == {"b": 3.5}  # IE = 0 is left out: zero anyway
    # a file read south-based: the azimuth-odd fixed term changes sign, NRX cannot be used
    assert tpoint.model_params(mod, "south")[1] == {"b": -3.5}
    p.write_text(MOD_TEXT.replace("  AN ", "  NRX"))
    with pytest.raises(InputError, match="NRX on a file read with --azimuth-zero south"):
        tpoint.model_params(tpoint.read_model(p), "south")


@pytest.mark.parametrize(
    "change, line, what",
    [
        (("  AN ", "  IH "), 9, "not an alt-az term"),
        (("  AN ", "  HDSA2"), 9, "harmonic term 'HDSA2'"),
        (("  AW        +71.0621", "  TX        +71.0621"), 11, "TX10 is the same term as line 10"),
        (("END\n", ""), 11, "no END line"),
        (("T   53", "X   53"), 2, "is not 'T|S nobs skyrms refA refB'"),
        (("END\n", "END\n  IA 1 2\n"), 13, "text after END"),
        (("  CA        +90.1588     0.70038", "  CA        +90.1588"), 8, "not 'NAME value sigma'"),
    ],
)
def test_model_file_errors_name_file_and_line(tmp_path, change, line, what):
    p = tmp_path / "bad.mod"
    p.write_text(MOD_TEXT.replace(*change))
    with pytest.raises(InputError) as err:
        tpoint.read_model(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}:{line}:") and what in msg and "\n" not in msg


# --------------------------------------------------------------------------------------------
# Real fits
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "key",
    ["20220406_basic", "20200219_manual", "20200219_fauto", "20200125_try1", "20200125_same"],
)
def test_auxtel_basic_fits_reproduce_tpoint(key):
    """The basic terms (and NRX, NRY on 2020-02-19): every coefficient within 0.3 published
    sigma (measured: <= 0.06), sigmas within 1 %, sky RMS within 1 % (measured: <= 0.2 %)."""
    data, mod = _published(key)
    s = _auxtel(data)
    assert s.n == mod.n_obs
    est, fm, n = _fit(s, mod)
    z = _z(fm, mod)
    assert max(abs(v) for v in z.values()) < 0.3, z
    got = {t.tpoint: t for t in fm.terms}
    for t in mod.fitted():
        assert got[t.tpoint].sigma_arcsec == pytest.approx(t.sigma_arcsec, rel=0.01)
    assert fm.sky_rms_arcsec == pytest.approx(mod.sky_rms_arcsec, rel=0.01)


def test_auxtel_2022_harmonic_fit_reproduces_tpoint():
    """The 2022-04-06 run with TPOINT's 16-term model (8 harmonic terms, IE and NPAE fixed at
    0): the default robust solve rejects one star (file line 18, an 11-arcsec outlier among
    ~1-arcsec residuals), leaving the 53 of TPOINT's T line; every coefficient within 0.3
    published sigma (measured: 0.17, in AW), sigmas within 2 %, sky RMS within 1 % (0.28 %)."""
    data, mod = _published("20220406_fauto")
    s = _auxtel(data)
    est, fm, n = _fit(s, mod, robust="huber")
    assert est.rejected_rows == [18] and n == mod.n_obs == 53
    z = _z(fm, mod)
    assert max(abs(v) for v in z.values()) < 0.3, z
    got = {t.tpoint: t for t in fm.terms}
    for t in mod.fitted():
        assert got[t.tpoint].sigma_arcsec == pytest.approx(t.sigma_arcsec, rel=0.02)
    assert fm.sky_rms_arcsec == pytest.approx(mod.sky_rms_arcsec, rel=0.01)
    assert [t.tpoint for t in fm.terms] == [t.tpoint for t in mod.terms]  # TX10, '=' and '&' kept
    assert [(t.fixed, t.parallel) for t in fm.terms] == [(t.fixed, t.parallel) for t in mod.terms]


def _tpoint_sequential_residuals(session, mod, values=None) -> np.ndarray:
    """TPOINT's residuals (arcsec: the azimuth ones times cos E, then the elevation ones) of a
    model, applying the terms as TPOINT does (tptPterms.c/tptPtappl.c): from the raw (encoder)
    position, each term's correction (observed = raw + c (pA, pE), TPOINT's south-based
    A' = 180 deg - A) evaluated where the previous terms left the position, a '&' term where the
    preceding one was evaluated. Written from TPOINT's definitions via the table's bases
    (pA = fA / sign, pE = -fE / sign). ``values``: the fitted terms' coefficients (TPOINT's
    names and signs, arcsec) in the file's order; default the file's own."""
    fitted = iter(values) if values is not None else None
    a, e = session.theo_az.copy(), session.theo_el.copy()
    wa, we = a.copy(), e.copy()
    for t in mod.terms:
        if not t.parallel:
            wa, we = a.copy(), e.copy()
        term = terms.lookup(t.name)
        fa, fe = (np.broadcast_to(v, a.shape) for v in term.basis(terms.Angles(wa, we)))
        value = t.value_arcsec if fitted is None or t.fixed else next(fitted)
        c = value * ARCSEC
        a = a - c * fa / term.tpoint_sign  # A = 180 deg - A': dA = -dA' = -c pA
        e = e + c * (-fe / term.tpoint_sign)  # dE = c pE
    da = np.angle(np.exp(1j * (session.ref_az - a))) * np.cos(session.ref_el)
    de = session.ref_el - e
    return np.concatenate([da, de]) / ARCSEC


def _tpoint_sequential_rms(session, mod, values=None) -> float:
    """TPOINT's sky RMS sqrt(sum r^2 / N) of the residuals above (N stars)."""
    r = _tpoint_sequential_residuals(session, mod, values)
    return math.sqrt(float(np.sum(r**2)) / session.n)


def test_auxtel_2020_03_harmonic_fit_against_tpoint():
    """The 2020-03-14 run with TPOINT's 24-term model (16 harmonic terms) on 44 stars.

    (1) TPOINT's published coefficients, applied as TPOINT applies them, give its published
    sky RMS (5.4573 vs 5.4571 arcsec): the 22 fitted terms' definitions and signs hold on real
    data. (2) Our fit (every term at the instrument-frame direction) has a sky RMS within 1 % of
    TPOINT's (0.6 % lower). (3) 15 of the 22 coefficients are within 0.3 published sigma; the
    other 7 -- the elevation terms HESE HESE5 HESE7 HECE7 HESE8 TF TX10, each all but a
    combination of the others (R^2 > 0.996) -- lie 0.31-0.38 sigma off: the 0.3-sigma target
    is not met on this run, because the published point is not a least-squares minimum (the
    next test; docs/terms.md, section 6)."""
    data, mod = _published("20200314_fauto")
    s = _auxtel(data)
    assert s.n == mod.n_obs
    assert _tpoint_sequential_rms(s, mod) == pytest.approx(mod.sky_rms_arcsec, rel=2e-4)
    est, fm, n = _fit(s, mod)
    assert fm.sky_rms_arcsec == pytest.approx(mod.sky_rms_arcsec, rel=0.01)
    z = _z(fm, mod)
    group = {"HESE", "HESE5", "HESE7", "HECE7", "HESE8", "TF", "TX10"}
    assert max(abs(v) for k, v in z.items() if k not in group) < 0.3, z
    assert all(0.3 < abs(z[k]) < 0.4 for k in group), z
    # each of them is all but a combination of the other terms: R^2 > 0.99 (variance inflation
    # > 100), where the sequential and the one-position evaluation differ most
    sd = np.sqrt(np.diag(est.cov))
    r2 = 1.0 - 1.0 / np.diag(np.linalg.inv(est.cov / np.outer(sd, sd)))
    for k in group:
        assert r2[est.model.index(terms.from_tpoint(k))] > 0.99


# TPOINT's own printout of the FIT that produced the published 2020-03-14 model (FAUTO on this
# run, TPOINT 21.8): its "change" column, each coefficient's change in that last FIT (arcsec).
# Quoted as a published result from the Rubin technote TSTN-014 ("Fitting Pointing Model",
# lsst-tstn/tstn-014, index.rst, commit 11b87fff42d4cb2c2114fffb8ebc38539b22b4ea).
TPOINT_2020_03_LAST_CHANGE = {
    "IA": +0.014, "HACA2": +0.020, "HASA7": -0.019, "HESACE": -0.044, "HESA2": +0.004,
    "HESA3": -0.002, "HESE": -0.050, "HESE5": +0.238, "HESE7": +0.159, "HECE7": +0.242,
    "HESE8": -0.136, "HECE8": +0.010, "NPAE": -0.031, "HSCA5CE8": -0.019, "HSSA6CE6": +0.009,
    "HSCE3": -0.039, "HSSE8": -0.012, "HSCE8": +0.004, "AN": +0.002, "AW": +0.033,
    "TF": -0.431, "TX10": +0.170,
}  # fmt: skip


def test_auxtel_2020_03_published_point_is_not_a_least_squares_minimum():
    """Why the 2020-03-14 run misses 0.3 sigma: TPOINT's published coefficients are not at the
    least-squares minimum of TPOINT's own model (applied as in _tpoint_sequential_residuals,
    which gives the published sky RMS at them), and the gap lies along one direction.

    (1) Fitting that model itself (Gauss-Newton from the published point, converged) lowers the
    sky RMS by 0.21 % (5.4461 against 5.4573 arcsec). (2) In whitened coordinates (the
    covariance's eigenvectors, in sigma) the minimum is 0.41 sigma from the published point
    along the weakest direction (mostly TF, HECE7, HESE5) and <= 0.10 along each of the 21
    others; our fit (every term at one position) is 0.34 sigma from it along the same
    direction, on the same side (the one-position evaluation moves each coefficient from the
    sequential model's minimum by <= 0.12 of its sigma, up to 1.5 sigma in whitened terms along
    well-determined combinations). (3) TPOINT's printed step of its last FIT (the 'change'
    column) is <= 0.017 sigma in every direction and 0.003 along the weakest, towards the
    minimum (0.7 % of the gap): TPOINT's FIT ended 0.41 sigma from the minimum that two
    Gauss-Newton steps of its own model reach, along the direction the data hardly constrain.
    A converged fit cannot reproduce that point (docs/terms.md, section 6)."""
    data, mod = _published("20200314_fauto")
    s = _auxtel(data)
    fitted = mod.fitted()
    pub = np.array([t.value_arcsec for t in fitted])
    sigma = np.array([t.sigma_arcsec for t in fitted])

    def residuals(c):
        return _tpoint_sequential_residuals(s, mod, c)

    def jacobian(c, h=1e-3):  # d residual / d coefficient by central differences
        eye = np.eye(len(c)) * h
        return np.column_stack([(residuals(c + d) - residuals(c - d)) / (2 * h) for d in eye])

    c = pub.copy()
    for _ in range(5):
        step = np.linalg.lstsq(jacobian(c), -residuals(c), rcond=None)[0]
        c = c + step
    assert np.max(np.abs(step) / sigma) < 1e-4  # converged
    rms_min, rms_pub = _tpoint_sequential_rms(s, mod, c), _tpoint_sequential_rms(s, mod)
    assert 0.0015 < 1.0 - rms_min / rms_pub < 0.003
    jac = jacobian(c)
    cov = np.linalg.inv(jac.T @ jac) * rms_min**2  # TPOINT's convention: sky RMS as sigma_0
    w, vec = np.linalg.eigh(np.linalg.inv(cov))  # ascending: vec[:, 0] the weakest direction

    def whitened(d):
        return (vec.T @ d) * np.sqrt(w)

    gap = whitened(c - pub)
    assert 0.35 < abs(gap[0]) < 0.5 and np.max(np.abs(gap[1:])) < 0.15, gap
    est, fm, n = _fit(s, mod)
    got = {t.tpoint: t.value_arcsec for t in fm.terms}
    ours = whitened(np.array([got[t.tpoint] for t in fitted]) - pub)
    assert 0.3 < abs(ours[0]) < 0.4 and ours[0] * gap[0] > 0, ours  # the same way as (2)
    last = whitened(np.array([TPOINT_2020_03_LAST_CHANGE[t.tpoint] for t in fitted]))
    assert np.max(np.abs(last)) < 0.03, last
    assert 0.0 < last[0] * np.sign(gap[0]) < 0.02 * abs(gap[0]), (last[0], gap[0])


def test_mmt_run_through_the_model_file_writer_gives_tpoint_signs(tmp_path):
    """The MMT run (south-based file read with --azimuth-zero south): --save-tpoint-model
    writes TPOINT's published eight-term fit (tests/data/README.md) in its own signs, within
    0.3 published sigma, with TPOINT's sigmas (its sky-RMS convention)."""
    out = tmp_path / "mmt.mod"
    rc = compare_main(
        [str(DATA / "k_and_e.dat"), "--azimuth-zero", "south", "--methods", "factor_graph",
         "--robust", "none", "--save-tpoint-model", str(out), "--quiet"]
    )  # fmt: skip
    assert rc == 0
    got = {t.tpoint: t for t in tpoint.read_model(out).terms}
    published = {"IA": (1209.2612, 1.29), "IE": (-2.9933, 0.30), "NPAE": (-3.4724, 1.55),
                 "CA": (-5.9455, 1.87), "AN": (2.4950, 0.12), "AW": (-10.3347, 0.12),
                 "TF": (21.4118, 0.89), "TX": (-2.7165, 0.28)}  # fmt: skip
    for name, (value, sigma) in published.items():
        assert abs(got[name].value_arcsec - value) < 0.3 * sigma
        assert got[name].sigma_arcsec == pytest.approx(sigma, abs=0.006)


def test_compare_model_option_end_to_end(tmp_path, capsys):
    """--model takes the terms and fixed values from a .mod file, --save-tpoint-model writes the
    fit back in TPOINT's form; the JSON's tpoint_terms carries the harmonic terms too."""
    data, mod = _published("20220406_fauto")
    path = AUXTEL / data
    if not path.is_file():
        pytest.skip("validation data absent")
    mfile, out, js = tmp_path / "in.mod", tmp_path / "out.mod", tmp_path / "r.json"
    tpoint.write_model(mfile, mod)
    rc = compare_main(
        [str(path), "--model", str(mfile), "--save-tpoint-model", str(out), "--json", str(js),
         "--methods", "factor_graph", "--quiet"]
    )  # fmt: skip
    assert rc == 0
    import json

    obj = json.loads(js.read_text())
    assert obj["model"]["params"][:2] == ["g", "HASA2"]
    assert obj["tpoint_terms"]["terms"]["HESE"]["value"] == pytest.approx(-208.3190, abs=0.5)
    back = tpoint.read_model(out)
    assert back.n_obs == 53 and [t.tpoint for t in back.terms] == [t.tpoint for t in mod.terms]
    # --params and --model together, an unknown term: one-line errors, exit 2
    assert compare_main([str(path), "--model", str(mfile), "--params", "g", "--quiet"]) == 2
    bad = tmp_path / "bad.mod"
    bad.write_text(tpoint.model_text(mod).replace("HASA2", "HXSA2"))
    assert compare_main([str(path), "--model", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error: ") for line in err)
    assert "HXSA2" in err[1] and ":5:" in err[1]


def test_model_option_on_a_ship_session_adds_the_ins_terms(tmp_path):
    """A TPOINT model names no INS terms; on a session with INS attitude --model fits the INS
    model's three parameters too (a static INDAT run gets only the file's terms, above)."""
    import json

    mfile, js = tmp_path / "ship.mod", tmp_path / "r.json"
    mfile.write_text(MOD_TEXT)
    rc = compare_main(
        ["--model", str(mfile), "--json", str(js), "--methods", "factor_graph", "--quiet"]
    )  # the bundled example session: a ship at sea
    assert rc == 0
    obj = json.loads(js.read_text())
    assert obj["model"]["params"] == ["droll", "dpitch", "dheading", "g", "HASA2", "HSCA5CE8",
                                      "c", "tilt_bow", "tilt_stbd", "tx"]  # fmt: skip


def test_a_term_held_at_a_non_zero_value_is_in_the_reported_residuals(tmp_path):
    """--model with a fixed (=) term held at a non-zero value: the fit holds it, and the JSON's
    RMS figures and the model checks must evaluate the model with it too (they once read the
    held values from an info key no estimator wrote and reported the fit with the term at
    zero: 26 arcsec here instead of the fit's 4.4)."""
    import json
    from importlib import resources

    from inscal_fg.session import read_session

    from inscal_fg import factors, report

    mfile, js = tmp_path / "held.mod", tmp_path / "r.json"
    mfile.write_text(MOD_TEXT.replace("=NPAE       +3.5000", "=NPAE      +60.0000"))
    rc = compare_main(
        ["--model", str(mfile), "--json", str(js), "--methods", "factor_graph,ekf", "--quiet"]
    )  # the bundled example session
    assert rc == 0
    obj = json.loads(js.read_text())
    session = read_session(str(resources.files("inscal_fg") / "data" / "example_session.csv"))
    names, fixed = tpoint.model_params(tpoint.read_model(mfile))
    assert fixed == {"b": 60.0}
    est = factors.solve(session, Model("euler", ("droll", "dpitch", "dheading", *names)),
                        fixed=fixed)  # fmt: skip
    assert est.info["fixed_arcsec"] == {"b": 60.0}
    assert report.fixed_of(est) == {"b": 60.0 * ARCSEC}
    fg = obj["estimators"]["factor_graph"]
    assert fg["rms_arcsec"] == pytest.approx(est.rms_arcsec, rel=1e-9)
    at_zero = report.sky_residuals(session, est.model, est.x, None)
    assert float(np.sqrt(np.mean(at_zero**2))) / ARCSEC > 3 * est.rms_arcsec  # it matters
    ekf = obj["estimators"]["ekf"]  # the EKF holds the same value and is reported with it
    assert ekf["rms_arcsec"] == pytest.approx(fg["rms_arcsec"], rel=0.01)
    outl = obj["checks"]["items"]["outliers"]
    assert outl["status"] == "passed"  # with the term at zero the residuals look like outliers


def _both_routes(tmp_path, args):
    """One compare run writing --save-tpoint-model and --save-calibration, then the
    calibration file's --tpoint-model: (live file text, file text from the calibration, cal)."""
    import json

    from inscal_fg import calibration

    live, cal, again = tmp_path / "live.mod", tmp_path / "cal.json", tmp_path / "again.mod"
    rc = compare_main(args + ["--methods", "factor_graph", "--save-tpoint-model", str(live),
                              "--save-calibration", str(cal), "--quiet"])  # fmt: skip
    assert rc == 0
    assert calibration.main([str(cal), "--tpoint-model", str(again)]) == 0
    return live.read_text(), again.read_text(), json.loads(cal.read_text())


def test_mmt_calibration_file_writes_the_same_tpoint_model_as_the_run(tmp_path):
    """The south-based MMT run: the calibration file records its azimuth origin and what the
    fit's model file is written from, so `python -m inscal_fg.calibration CAL.json
    --tpoint-model` writes byte for byte the file `compare --save-tpoint-model` wrote (before,
    it wrote north-based signs, IA -1209, with the calibration's own sigmas)."""
    live, again, cal = _both_routes(
        tmp_path, [str(DATA / "k_and_e.dat"), "--azimuth-zero", "south", "--robust", "none"]
    )
    assert again == live
    assert cal["azimuth_zero"] == "south"
    got = {t.tpoint: t.value_arcsec for t in tpoint.read_model(tmp_path / "again.mod").terms}
    assert abs(got["IA"] - 1209.2612) < 0.3 * 1.29 and abs(got["AN"] - 2.4950) < 0.3 * 0.12


def test_calibration_tpoint_model_of_a_model_file_run_keeps_its_layout(tmp_path):
    """With --model (order, TX10, & and = terms) the calibration file's --tpoint-model writes
    the run's file too (the template is recorded in tpoint_model.template)."""
    mfile = tmp_path / "ship.mod"
    mfile.write_text(MOD_TEXT)
    live, again, cal = _both_routes(tmp_path, ["--model", str(mfile)])
    assert again == live
    assert cal["azimuth_zero"] == "north" and cal["tpoint_model"]["template"] is not None
    assert "& HASA2" in again and " =NPAE" in again and "TX10" in again


def test_old_calibration_files_without_the_origin_mean_north(tmp_path, capsys):
    """A calibration file written before `azimuth_zero` and `tpoint_model` existed still loads
    and means north: north-based signs, the calibration's own sigmas (its former output). A
    value that is neither north nor south is one line, exit 2."""
    import json

    from inscal_fg import calibration

    _, _, cal = _both_routes(
        tmp_path, [str(DATA / "k_and_e.dat"), "--azimuth-zero", "south", "--robust", "none"]
    )
    old = {k: v for k, v in cal.items() if k not in ("azimuth_zero", "tpoint_model")}
    (tmp_path / "old.json").write_text(json.dumps(old))
    assert calibration.main([str(tmp_path / "old.json"), "--tpoint-model",
                             str(tmp_path / "old.mod")]) == 0  # fmt: skip
    got = {t.tpoint: t for t in tpoint.read_model(tmp_path / "old.mod").terms}  # IA = g north
    assert got["IA"].value_arcsec == pytest.approx(cal["params"]["g"]["value"], abs=1e-4)
    assert got["IA"].sigma_arcsec == pytest.approx(cal["params"]["g"]["sigma"], abs=1e-5)
    assert calibration.azimuth_origin(old) == "north"
    capsys.readouterr()
    (tmp_path / "bad.json").write_text(json.dumps({**cal, "azimuth_zero": "west"}))
    assert calibration.main([str(tmp_path / "bad.json"), "--tpoint-model",
                             str(tmp_path / "bad.mod")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "azimuth_zero" in err[0] and "'west'" in err[0]
    assert not (tmp_path / "bad.mod").exists()
