"""Term selection by evidence and the cross-validated sky RMS (issue 24,
inscal_fg/estimation/selection.py, docs/term_selection.md): the folds by star, the least squares
of the search against the one solver, the CV RMS against a direct computation through it, the
stepwise search on constructed cases whose answer is known, and the command line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pytest
from inscal_fg.compare import main as compare_main
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.terms import lookup

from inscal_fg import factors, selection, tpoint

HERE = Path(__file__).parent
INDAT = HERE / "data" / "k_and_e.dat"
SCHEMA = json.loads((HERE.parent / "inscal_fg" / "data" / "result.schema.json").read_text())
TRUE = {"g": -200.0, "h": 150.0, "c": 30.0, "tilt_bow": 40.0, "tilt_stbd": -25.0, "HESA2": 6.0}


def _session(seed: int = 1, n: int = 120, true=None, noise: float = 1.0, el=(15.0, 85.0)):
    rng = np.random.default_rng(seed)
    return selection.fixed_mount_session(rng, n, dict(true or TRUE), noise, el)


# --------------------------------------------------------------------------------------------
# folds
# --------------------------------------------------------------------------------------------
def test_folds_keep_every_sighting_of_a_star_together_and_are_seeded():
    s = _session(n=40)
    names = np.array([f"star{i % 13}" for i in range(s.n)], dtype=object)  # 13 stars, repeated
    s.star = names
    group = selection.star_groups([s])
    assert np.unique(group).size == 13
    folds = selection.assign_folds(group, 5, seed=7)
    for name in set(names):
        assert np.unique(folds[names == name]).size == 1  # one star, one fold
    per_fold = np.bincount(folds[np.unique(group, return_index=True)[1]], minlength=5)
    assert sorted(per_fold) == [2, 2, 3, 3, 3]  # 13 stars dealt to 5 folds
    assert np.array_equal(folds, selection.assign_folds(group, 5, seed=7))  # deterministic
    assert not np.array_equal(folds, selection.assign_folds(group, 5, seed=8))  # seeded
    # across two sessions a star name is one group; sightings without a name are their own
    t = _session(seed=2, n=5)
    t.star = np.array(["star1", "", float("nan"), "star99", "star1"], dtype=object)
    g2 = selection.star_groups([s, t])
    assert g2[s.n] == g2[s.n + 4] == g2[1]  # star1 of both sessions
    assert len({g2[s.n + 1], g2[s.n + 2], g2[s.n + 3]}) == 3
    assert g2[s.n + 1] not in g2[: s.n] and g2[s.n + 2] not in g2[: s.n]
    # INDAT records have no names: one record, one star
    k = tpoint.read_indat(INDAT)
    assert np.array_equal(selection.star_groups([k]), np.arange(k.n))
    # fewer stars than folds: leave one star out
    assert sorted(selection.assign_folds(np.arange(3), 5)) == [0, 1, 2]


# --------------------------------------------------------------------------------------------
# the least squares of the search and the CV RMS against the one solver
# --------------------------------------------------------------------------------------------
def test_search_least_squares_is_the_solvers_answer():
    """selection.fit (Gauss-Newton on frames.residual_and_jacobian) gives factors.solve's
    values (robust none) to 1e-6 arcsec, on simulated data and on the MMT run."""
    for s, names in (
        (_session(), tuple(TRUE)),
        (tpoint.read_indat(INDAT, azimuth_zero="south"),
         ("tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tf", "tx")),
    ):  # fmt: skip
        est = factors.solve(s, Model("euler", names), robust="none", weak_sigma_arcsec=1e5)
        got = selection.fit(selection.Data([s]), names)
        for j, n in enumerate(names):
            assert got.x[n] / ARCSEC == pytest.approx(est.x[j] / ARCSEC, abs=1e-6), n
        assert got.sky_rms_arcsec == pytest.approx(est.sky_rms_arcsec, rel=1e-6)
        r, _ = s.residual_and_jacobian(est.x, est.model, None, jacobian=False)
        assert got.sky_rms_arcsec == pytest.approx(
            math.sqrt(float(np.sum(r**2)) / s.n) / ARCSEC, rel=1e-9
        )


def test_cross_validated_rms_is_the_direct_computation():
    """Each fold fitted by the one solver on the other folds (factors.solve, robust none), its
    sky residuals taken at that fit, sqrt(sum r^2 / N) over every held-out sighting."""
    s = _session(seed=3, n=60)
    names = tuple(TRUE)
    group = selection.star_groups([s])
    folds = selection.assign_folds(group, 5, seed=11)
    total = 0.0
    for f in range(5):
        train = s.subset(folds != f)
        test = s.subset(folds == f)
        est = factors.solve(train, Model("euler", names), robust="none", weak_sigma_arcsec=1e5)
        r, _ = test.residual_and_jacobian(est.x, est.model, None, jacobian=False)
        total += float(np.sum(r**2))
    direct = math.sqrt(total / s.n) / ARCSEC
    got = selection.cross_validated_rms(selection.Data([s]), names, folds)
    assert got == pytest.approx(direct, rel=1e-7)
    assert got > selection.fit(selection.Data([s]), names).sky_rms_arcsec  # out of sample
    # the block of --cross-validate says the same on the same folds
    block = selection.cross_validation_block(selection.Data([s]), names, None, k=5, seed=11)
    assert block["cross_validated_rms_arcsec"] == pytest.approx(direct, rel=1e-7)


# --------------------------------------------------------------------------------------------
# the stepwise search
# --------------------------------------------------------------------------------------------
def test_stepwise_search_finds_the_true_terms():
    """From the eight basic terms, over the default candidates (basic, low harmonics): the
    search drops the three the data do not need (b tf tx: zero in truth), adds the harmonic
    the truth has (HESA2, 6 arcsec against 1 arcsec noise) and nothing else."""
    s = _session()
    start = ("tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tf", "tx")
    names, block = selection.search_run(
        selection.Data([s]), start, selection.parse_candidates(None)
    )
    assert sorted(names) == sorted(TRUE)
    acts = [(st["action"], st["term"]) for st in block["steps"] if st["outcome"] == "kept"]
    assert ("add", "HESA2") in acts and {("drop", t) for t in ("b", "tf", "tx")} <= set(acts)
    assert block["cross_validated_rms_arcsec"] < block["steps"][0]["cross_validated_rms_arcsec"]
    # Bonferroni over the tests of a step: 20 candidates and 6 sine/cosine pairs of them
    assert block["n_tests"] == 26
    for st in block["steps"][1:]:
        if st["outcome"] == "kept" and st["action"] == "add":
            assert st["p_value"] < block["level"] == pytest.approx(0.05 / 26)
    # forced terms (not candidates) are never dropped
    names2, _ = selection.search_run(selection.Data([s]), ("b",) + tuple(TRUE), ["HESA2", "tf"])
    assert names2[0] == "b" and "HESA2" in names2


def test_stepwise_search_refuses_a_pair_the_geometry_cannot_separate():
    """Stars in a 6-degree band of elevation: h (constant) and tf (cos E) are nearly the same
    function there (normalized eigenvalue below the identifiability rule's WEAK_RCOND). Both are
    large in truth and the noise is small, so the second is highly significant, and still
    refused: one of the pair is chosen, never both."""
    s = _session(seed=4, n=80, true={"g": 50.0, "h": 100.0, "tf": 100.0}, noise=0.01,
                 el=(42.0, 48.0))  # fmt: skip
    data = selection.Data([s])
    names, block = selection.search_run(data, (), ["g", "h", "tf"])
    assert "g" in names and len({"h", "tf"} & set(names)) == 1
    refused = [st for st in block["steps"] if st["outcome"].startswith("refused: the geometry")]
    assert refused and refused[0]["term"] in ("h", "tf") and refused[0]["p_value"] < 1e-6


def test_a_term_that_does_not_lower_the_cv_rms_is_refused():
    """With alpha = M (level 1: every term significant) only the cross-validation decides; on
    pure noise
    beyond the true terms a term whose fold fits predict worse is refused, not added."""
    s = _session(seed=5, n=40, true={"g": 10.0, "h": -10.0})
    sel = selection.select_terms(
        selection.Data([s]), selection.parse_candidates("low_harmonics"), ["g", "h"], alpha=12.0
    )
    outcomes = [st["outcome"] for st in sel.steps]
    assert any("cross-validated RMS does not drop" in o for o in outcomes)
    assert all(
        b["cross_validated_rms_arcsec"] < a["cross_validated_rms_arcsec"]
        for a, b in zip(sel.steps, sel.steps[1:], strict=False)
        if b["outcome"] == "kept" and b["action"] == "add" and a["outcome"] == "kept"
    )


def test_candidates_parse_names_and_families():
    assert selection.parse_candidates("basic")[:2] == ["tilt_bow", "tilt_stbd"]
    low = selection.parse_candidates("low_harmonics")
    assert len(low) == 12 and low[:4] == ["HSSA", "HSCA", "HESA", "HECA"] and "HECA3" in low
    assert selection.parse_candidates("g,HASA2,g,tilt") == ["g", "HASA2", "tilt_bow", "tilt_stbd"]
    assert len(selection.parse_candidates(None)) == 20
    assert "HSCE8" in selection.parse_candidates("elevation_harmonics8")
    # TPOINT's two-factor harmonics: 2 results x 4 sine/cosine products x N^2 orders, each a
    # name of the term table (the 2020-03-14 FAUTO model's HESACE HSCA5CE8 HSSA6CE6 at N = 8)
    mixed = selection.parse_candidates("mixed_harmonics2")
    assert len(mixed) == len(set(mixed)) == 2 * 4 * 2**2
    assert mixed[:8] == ["HSSASE", "HSSACE", "HSCASE", "HSCACE", "HESASE", "HESACE", "HECASE",
                         "HECACE"]  # fmt: skip
    assert {"HSCA2CE2", "HESASE2", "HECA2CE"} <= set(mixed)
    assert {"HESACE", "HSCA5CE8", "HSSA6CE6"} <= set(selection.parse_candidates("mixed_harmonics8"))
    for m in mixed:
        assert lookup(m).name == m and lookup(m).harmonic
    for bad in ("IA", "HXSA", "nonsense", ","):
        with pytest.raises(ValueError):
            selection.parse_candidates(bad)


# --------------------------------------------------------------------------------------------
# the command line
# --------------------------------------------------------------------------------------------
def _one_error(capsys) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(err) == 1
    return err[0]


def test_select_terms_on_a_tpoint_run_writes_the_chosen_model(tmp_path, capsys):
    js, mod = tmp_path / "r.json", tmp_path / "chosen.mod"
    rc = compare_main([str(INDAT), "--azimuth-zero", "south", "--select-terms", "--json", str(js),
                       "--save-tpoint-model", str(mod), "--methods", "factor_graph"])  # fmt: skip
    assert rc in (0,)
    out = capsys.readouterr().out
    assert "term selection (20 candidates" in out and "cross-validated" in out
    obj = json.loads(js.read_text())
    jsonschema.validate(obj, SCHEMA)
    ts = obj["term_selection"]
    assert obj["model"]["params"] == ts["chosen"]  # the chosen model is the run's
    assert ts["cross_validated_rms_arcsec"] > 0 and ts["k_folds"] == 5 and ts["n_stars"] == 80
    written = [t.name for t in tpoint.read_model(mod).terms]
    assert sorted(written) == sorted(ts["chosen"])
    # --cross-validate of the written model gives the selection's CV RMS (the same folds)
    js2 = tmp_path / "cv.json"
    rc = compare_main([str(INDAT), "--azimuth-zero", "south", "--model", str(mod),
                       "--cross-validate", "--json", str(js2), "--quiet"])  # fmt: skip
    assert rc == 0
    cv = json.loads(js2.read_text())["cross_validation"]
    jsonschema.validate(json.loads(js2.read_text()), SCHEMA)
    assert cv["cross_validated_rms_arcsec"] == pytest.approx(
        ts["cross_validated_rms_arcsec"], rel=1e-3
    )
    assert cv["sky_rms_arcsec"] == pytest.approx(ts["sky_rms_arcsec"], rel=1e-3)


def test_cross_validate_compares_two_models_on_the_same_folds(tmp_path, capsys):
    objs = []
    for params in ("tilt_bow,tilt_stbd,c,g,h", "tilt_bow,tilt_stbd,c,b,g,h,tf,tx"):
        js = tmp_path / f"{len(params)}.json"
        rc = compare_main([str(INDAT), "--params", params, "--cross-validate", "--cv-folds", "4",
                           "--json", str(js), "--methods", "factor_graph"])  # fmt: skip
        assert rc == 0
        assert "cross-validation (4 folds by star" in capsys.readouterr().out
        objs.append(json.loads(js.read_text())["cross_validation"])
    small, big = objs
    assert small["k_folds"] == big["k_folds"] == 4 and small["n_stars"] == big["n_stars"]
    assert big["sky_rms_arcsec"] < small["sky_rms_arcsec"]  # in sample, more terms fit better
    assert big["cross_validated_rms_arcsec"] > big["sky_rms_arcsec"]


@pytest.mark.parametrize(
    "extra, names",
    [
        (["--select-terms", "--random-walk", "h=0.1"], "--select-terms"),
        (["--cross-validate", "--prior", "c=0+-5"], "--cross-validate"),
        (["--select-terms", "IA"], "--select-terms"),
        (["--cv-folds", "3"], "--cv-folds"),
        (["--select-terms", "--cv-folds", "1"], "--cv-folds"),
        (["--cross-validate", "--methods", "ekf"], "--cross-validate"),
    ],
)
def test_selection_options_are_refused_in_one_line(tmp_path, capsys, extra, names):
    js = tmp_path / "r.json"
    assert compare_main([str(INDAT), *extra, "--json", str(js)]) == 2
    assert names in _one_error(capsys) and not js.exists()


def test_two_instruments_are_refused_and_several_nights_select_one_set(tmp_path, capsys):
    """An instrument column: one line, exit 2. Two nights of one telescope: one term set for
    both (the JSON's parameters are one label per term: every theodolite term shared)."""
    s = tpoint.read_indat(INDAT)
    rows = pd.DataFrame({
        "t_s": np.arange(s.n, dtype=float), "theo_az_deg": np.degrees(s.theo_az),
        "theo_el_deg": np.degrees(s.theo_el), "ins_roll_deg": 0.0, "ins_pitch_deg": 0.0,
        "ins_heading_deg": 0.0, "ref_az_deg": np.degrees(s.ref_az),
        "ref_el_deg": np.degrees(s.ref_el), "instrument": ["T1", "T2"] * (s.n // 2),
    })  # fmt: skip
    inst = tmp_path / "inst.csv"
    rows.to_csv(inst, index=False)
    for opt in ("--select-terms", "--cross-validate"):
        assert compare_main([str(inst), opt, "--json", str(tmp_path / "x.json")]) == 2
        assert opt in _one_error(capsys) and not (tmp_path / "x.json").exists()
    other = tmp_path / "night2.dat"
    other.write_bytes(INDAT.read_bytes())
    js = tmp_path / "joint.json"
    rc = compare_main([str(INDAT), str(other), "--azimuth-zero", "south", "--select-terms",
                       "--cross-validate", "--json", str(js), "--quiet"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    obj = json.loads(js.read_text())
    jsonschema.validate(obj, SCHEMA)
    ts = obj["term_selection"]
    assert ts["n_sightings"] == 2 * s.n and sorted(obj["parameters"]) == sorted(ts["chosen"])
    assert obj["cross_validation"]["params"] == ts["chosen"]


def test_a_joint_runs_rejected_rows_name_their_session(tmp_path, capsys):
    """Two nights of one telescope, the second with one gross outlier (its 5th record's raw
    elevation 0.05 deg off): ``term_selection.rejected_rows`` are each session's own file
    rows, so ``rejected_sessions`` says whose: the outlier is its file row in session 2, and
    the two lists are parallel."""
    lines = INDAT.read_text().splitlines()
    data_at = [i for i, ln in enumerate(lines) if ln[:1].isdigit() and len(ln.split()) == 4]
    i = data_at[4]
    f = lines[i].split()
    f[3] = f"{float(f[3]) + 0.05:.10f}"
    lines[i] = " ".join(f)
    other = tmp_path / "night2.dat"
    other.write_text("\n".join(lines) + "\n")
    js = tmp_path / "joint.json"
    rc = compare_main([str(INDAT), str(other), "--azimuth-zero", "south", "--select-terms",
                       "--json", str(js), "--quiet"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    obj = json.loads(js.read_text())
    jsonschema.validate(obj, SCHEMA)
    ts = obj["term_selection"]
    assert len(ts["rejected_sessions"]) == len(ts["rejected_rows"]) >= 1
    pairs = set(zip(ts["rejected_sessions"], ts["rejected_rows"], strict=True))
    assert (2, i + 1) in pairs and (1, i + 1) not in pairs
    assert pairs == {(s["session"], r) for s in obj["sessions"] for r in s["rejected_rows"]}


def test_a_term_the_model_file_holds_is_no_candidate(tmp_path):
    """--model with '=NPAE +5': b stays held at 5 (it is not a candidate, the search never
    adds it), and the written model keeps it held."""
    mfile, js, out = tmp_path / "held.mod", tmp_path / "r.json", tmp_path / "out.mod"
    mfile.write_text(
        "held\nT   80   3.0    0.000   0.0000\n  IA  +0.0  0.0\n  IE  +0.0  0.0\n"
        " =NPAE      +5.0000\n  AN  +0.0  0.0\n  AW  +0.0  0.0\nEND\n"
    )
    rc = compare_main([str(INDAT), "--azimuth-zero", "south", "--model", str(mfile),
                       "--select-terms", "--json", str(js), "--save-tpoint-model", str(out),
                       "--methods", "factor_graph", "--quiet"])  # fmt: skip
    assert rc == 0
    ts = json.loads(js.read_text())["term_selection"]
    assert "b" not in ts["candidates"] and "b" not in ts["chosen"]
    assert " =NPAE       +5.0000" in out.read_text()


def test_an_exchange_puts_the_true_term_in_place_of_its_near_alias():
    """c (sec E) and b (tan E) are nearly alike beside tf: on this run (81 stars, 2.5 arcsec
    noise, b true, c not) the backward steps keep c and drop b, nothing enters, and the
    exchange replaces c by b: the model with b fits better, b is significant in it, its CV RMS
    is lower. The chosen set is the true one."""
    true = {"g": 100.0, "h": -80.0, "b": 6.0, "tf": 5.0, "HECA": 20.0, "HSSA": 5.0}
    s = selection.fixed_mount_session(np.random.default_rng(6), 81, true, 2.5)
    start = ("tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tf", "tx")
    names, block = selection.search_run(
        selection.Data([s]), start, selection.parse_candidates(None)
    )
    steps = [st for st in block["steps"] if st["search"] == 1]  # the search from the start
    swaps = [st for st in steps if st["action"] == "swap"]
    assert [(st["term"], st["outcome"]) for st in swaps] == [("b", "kept, in place of c")]
    i = steps.index(swaps[0])
    before = next(st for st in steps[i - 1 :: -1] if st["outcome"] == "kept")
    assert swaps[0]["sky_rms_arcsec"] < before["sky_rms_arcsec"]
    assert swaps[0]["cross_validated_rms_arcsec"] < before["cross_validated_rms_arcsec"]
    assert swaps[0]["p_value"] < block["level"]
    assert sorted(names) == sorted(true)


def test_the_alias_block_is_judged_together_and_keeps_the_true_one():
    """The term-selection benchmark's simulated run 40 (seed 278259765: 114 stars, 1.04 arcsec
    noise; c = 2.3 arcsec true, b not): one term at a time the search drops c and then adds b
    (its near alias, sec E against tan E), the wrong one of the pair. The joint step on c b tf
    tx fits every subset of the block with the rest of the model and takes the one with the
    lowest CV RMS whose terms are significant: c in place of b, the true set."""
    from benchmarks import term_selection as bench

    rng = np.random.default_rng(278259765)
    n, noise = int(rng.integers(40, 201)), float(rng.uniform(1.0, 3.0))
    true = bench.draw_truth(rng)
    data = selection.Data([selection.fixed_mount_session(rng, n, true, noise)])
    assert "c" in true and "b" not in true
    cands = selection.parse_candidates(None)
    old, _ = selection.search_run(
        data, bench.START, cands, settle=False, two_starts=False, branches=0
    )
    assert "b" in old and "c" not in old
    # a search from the runner-up of a forward step finds it too, without the joint step
    alt, _ = selection.search_run(data, bench.START, cands, settle=False, two_starts=False)
    assert sorted(alt) == sorted(true)
    names, block = selection.search_run(data, bench.START, cands)
    assert sorted(names) == sorted(true)
    steps = [st for st in block["steps"] if st["search"] == 1]  # the search from the start
    swap = steps[-1]
    assert (swap["action"], swap["term"], swap["outcome"]) == ("swap", "c", "kept, in place of b")
    before = next(st for st in steps[-2::-1] if st["outcome"] == "kept")
    assert swap["cross_validated_rms_arcsec"] < before["cross_validated_rms_arcsec"]
    assert swap["p_value"] < block["level"]
    assert block["alias_block"] == ["c", "b", "tf", "tx"]


def test_a_term_dropped_from_the_collinear_start_may_come_back():
    """The term-selection benchmark's simulated run 69 (seed 1661651833: 149 stars, 1.02 arcsec
    noise; c = -8.3 and b = -15.9 arcsec true, both of sky effect above 3 sigma). c, b and g
    (1, sin E, cos E in azimuth on a 15-85 deg sky) load a direction of normalized eigenvalue
    below WEAK_RCOND, as in the start (the eight basic terms, TPOINT's basic model). The
    backward steps drop c (b stands in for it); when c is significant again it is no new
    inseparable direction, the start had it: c re-enters and the chosen set keeps both."""
    from benchmarks import term_selection as bench

    rng = np.random.default_rng(1661651833)
    n, noise = int(rng.integers(40, 201)), float(rng.uniform(1.0, 3.0))
    true = bench.draw_truth(rng)
    data = selection.Data([selection.fixed_mount_session(rng, n, true, noise)])
    assert {"c", "b"} <= set(true)
    names, block = selection.search_run(
        data, bench.START, selection.parse_candidates(None), two_starts=False
    )
    steps = block["steps"]
    assert ("drop", "c") in [(st["action"], st["term"]) for st in steps]
    readd = [st for st in steps if (st["action"], st["term"]) == ("add", "c")]
    assert readd and readd[-1]["outcome"] == "kept" and readd[-1]["p_value"] < block["level"]
    assert {"c", "b"} <= set(names)
    f = selection.fit(data, names)
    _, directions = selection._problems(f.J, data.labels(names), f.rss, f.dof, 60.0)
    assert {"c", "b", "g"} <= directions  # ill-conditioned, as in the start, and kept


def test_cv_difference_is_the_paired_mean_and_its_standard_error():
    """The change of the CV mean squared residual and its standard error, the pairs summed by
    star (a star's sightings are held out together), against the formula written out."""
    new = np.array([1.0, 2.0, 0.5, 4.0, 1.5])
    old = np.array([2.0, 2.5, 0.5, 3.0, 3.0])
    group = np.array([7, 7, 3, 9, 3])  # three stars, not numbered 0..2
    delta, se = selection.cv_difference(new, old, group)
    d_star = np.array([(1 - 2) + (2 - 2.5), (0.5 - 0.5) + (1.5 - 3.0), 4.0 - 3.0])
    assert delta == pytest.approx(d_star.sum() / 5)
    assert se == pytest.approx(math.sqrt(3) * np.std(d_star, ddof=1) / 5)
    assert selection.cv_difference(new, old, np.zeros(5, dtype=int))[1] == math.inf


def test_two_searches_and_the_one_standard_error_choice():
    """The search runs from the run's model and from the forced terms alone, then from the
    runner-up of each of their forward steps; the model taken is the simplest end within one
    standard error of the lowest CV mean squared residual, recomputed here from the held-out
    errors of each end (the same folds)."""
    true = {"g": 100.0, "h": -80.0, "b": 6.0, "tf": 5.0, "HECA": 20.0, "HSSA": 5.0}
    data = selection.Data([selection.fixed_mount_session(np.random.default_rng(6), 81, true, 2.5)])
    start = ("tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tf", "tx")
    names, block = selection.search_run(data, start, selection.parse_candidates(None))
    ends = block["searches"]
    assert [e["start"] for e in ends[:2]] == [list(start), []]
    assert len(ends) > 2 and all("branch_of" in e for e in ends[2:])
    assert not any("branch_of" in e for e in ends[:2])
    assert len(ends) - 2 <= block["branches"] == selection.DEFAULT_BRANCHES
    assert {st["search"] for st in block["steps"]} == set(range(1, len(ends) + 1))
    assert ends[block["chosen_search"] - 1]["chosen"] == names
    _, block0 = selection.search_run(data, start, selection.parse_candidates(None), branches=0)
    assert len(block0["searches"]) == 2  # branches=0: the two searches alone
    folds = selection.assign_folds(data.group)
    err = [selection.cross_validated_errors(data, e["chosen"], folds) for e in ends]
    mse = [float(np.mean(e)) for e in err]
    for e, m in zip(ends, mse, strict=True):
        assert math.sqrt(m) / ARCSEC == pytest.approx(e["cross_validated_rms_arcsec"], rel=1e-6)
    best = int(np.argmin(mse))
    within = [
        i
        for i in range(len(ends))
        if i == best
        or selection.cv_difference(err[best], err[i], data.group)[0]
        >= -selection.cv_difference(err[best], err[i], data.group)[1]
    ]
    pick = min(within, key=lambda i: (len(ends[i]["chosen"]), mse[i], i))
    assert block["chosen_search"] == pick + 1


def test_a_search_from_the_runner_up_of_a_forward_step():
    """Each further search starts where another search's forward step took one unit: the
    model before that step with the step's runner-up instead, which passes the step's own
    tests (exact F test at the level, a lower CV RMS than the model before it) and shares no
    term with the unit taken (HESA3 HECA3 is no other choice than HESA3); the steps are the
    other search's, so the runner-up is the next admissible unit of that step's ranking.
    On the benchmark's simulated run 40 (c true, b not; the case of the alias block's test),
    the greedy path without the joint step ends at b; a search from a runner-up ends at the
    true set and is the one taken."""
    from benchmarks import term_selection as bench

    rng = np.random.default_rng(278259765)
    n, noise = int(rng.integers(40, 201)), float(rng.uniform(1.0, 3.0))
    true = bench.draw_truth(rng)
    data = selection.Data([selection.fixed_mount_session(rng, n, true, noise)])
    cands = selection.parse_candidates(None)
    greedy, _ = selection.search_run(
        data, bench.START, cands, settle=False, two_starts=False, branches=0
    )
    assert "b" in greedy and sorted(greedy) != sorted(true)
    names, block = selection.search_run(data, bench.START, cands, settle=False, two_starts=False)
    assert sorted(names) == sorted(true)
    ends, steps = block["searches"], block["steps"]
    assert "branch_of" in ends[block["chosen_search"] - 1]
    folds = selection.assign_folds(data.group)
    for i, e in enumerate(ends[1:], start=2):
        b = e["branch_of"]
        step = steps[b["step"]]
        assert step["search"] == b["search"] < i
        assert (step["action"], step["term"], step["outcome"]) == ("add", b["in_place_of"], "kept")
        before = next(
            st for st in steps[b["step"] - 1 :: -1]
            if st["search"] == b["search"] and st["outcome"].startswith("kept")
        )["params"]  # fmt: skip
        assert e["start"] == before + b["term"].split() != step["params"]
        assert not set(b["term"].split()) & set(b["in_place_of"].split())  # another choice
        assert [st for st in steps if st["search"] == i][0]["params"] == e["start"]
        small, big = selection.fit(data, before), selection.fit(data, e["start"])
        dfn = big.J.shape[1] - small.J.shape[1]
        F = (small.rss - big.rss) / dfn / (big.rss / big.dof)
        from scipy import stats

        assert stats.f.sf(F, dfn, big.dof) < block["level"]
        cv = [selection.cross_validated_rms(data, m, folds) for m in (before, e["start"])]
        assert cv[1] < cv[0]


def test_harmonic_partner_and_a_pair_enters_as_one_candidate():
    """HESA2 <-> HECA2 (sine/cosine of one result, coordinate and order); two-factor and
    non-harmonic terms have none. On a run whose truth has both halves the pair enters in one
    step, tested with 2 degrees of freedom at the search's level."""
    assert selection.harmonic_partner("HESA2") == "HECA2"
    assert selection.harmonic_partner("HSCA") == "HSSA"
    assert selection.harmonic_partner("HSCA5CE8") is None
    assert selection.harmonic_partner("c") is None
    true = {"g": 100.0, "h": -80.0, "HESA2": 1.0, "HECA2": -1.0}
    s = selection.fixed_mount_session(np.random.default_rng(1), 60, true, 2.0)
    start = ("tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tf", "tx")
    names, block = selection.search_run(
        selection.Data([s]), start, selection.parse_candidates(None)
    )
    assert sorted(names) == sorted(true)
    adds = [st for st in block["steps"] if st["action"] == "add" and st["outcome"] == "kept"]
    assert [st["term"] for st in adds if st["search"] == 1] == ["HECA2 HESA2"]
    assert adds[0]["p_value"] < block["level"]
    single, _ = selection.search_run(
        selection.Data([s]), start, selection.parse_candidates(None), pairs=False
    )
    assert sorted(single) == sorted(true)


def test_a_candidate_that_is_another_term_under_another_name_is_left_out():
    """HSCE (cos E in azimuth on the sky) is g, HSSE (sin E) is b, HECE (cos E in elevation)
    is tf: on any sky the same functions. Among the candidates they are left out as
    duplicates of the earlier name (no separate test, not in M), so the search cannot write
    IA NPAE as HSCE HSSE; HESE (sin E in elevation) is no duplicate."""
    s = _session(seed=3, n=60)
    data = selection.Data([s])
    cands = selection.parse_candidates("basic,elevation_harmonics1")
    kept, dup = selection.distinct_candidates(data, [], cands)
    assert dup == {"HSSE": "b", "HSCE": "g", "HECE": "tf"}
    assert kept == [c for c in cands if c not in dup] and "HESE" in kept
    names, block = selection.search_run(data, (), cands)
    assert block["duplicates"] == dup and not set(dup) & set(names)
    # HESE's partner HECE is a duplicate: no pair is left, M is the distinct candidates
    assert block["n_candidates"] == len(kept) == 9 and block["n_tests"] == 9
