"""The model checks of a joint run (inscal_fg/diagnostics/joint_checks.py, docs/joint.md "Model
checks in a joint run"): sessions built to fail one check in one night or one instrument get the
named warning on that session / instrument (and exit 4 with --strict); clean ones pass; the
residual CSV round-trips; the auto modes pick the true model; --truth per session."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from inscal_fg.compare import main
from inscal_fg.frames import Model
from inscal_fg.session import session_from_frame

from inscal_fg import joint, joint_checks
from inscal_fg import simulate as sim

LEVEL9 = ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")
ARGS = ["--ins-model", "level", "--params", ",".join(LEVEL9)]


def _sessions(nights):
    return [session_from_frame(t, path=f"night{m + 1}.csv") for m, (t, _) in enumerate(nights)]


def _checks(nights, robust="huber", **kw):
    sess = _sessions(nights)
    est = joint.solve_joint(sess, Model("level", LEVEL9), robust=robust, **kw)
    return est, joint_checks.run_joint_checks(est, sess, {}, robust)


def _failed(res):
    return {(w["check"], w["session"], w["instrument"]) for w in res["failed_at"]}


def _write(tmp_path, nights, stem="n"):
    paths = []
    for m, (table, truth) in enumerate(nights):
        p = str(tmp_path / f"{stem}{m + 1}.csv")
        sim.write_session(table, truth, p)
        paths.append(p)
    return paths


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_clean_two_nights_pass_every_check(seed):
    """The well-specified preset passes every check (three seeds; the rate is measured in
    benchmarks/checks_false_alarm.py --joint-preset)."""
    _, res = _checks(sim.simulate_ship("two-nights", seed, n=600))
    assert res["all_passed"], res["summary"]
    assert res["summary"] == "checks: all passed"
    items = res["items"]
    assert list(items) == list(joint_checks.ck.CHECK_ORDER) + ["resonance"]  # a ship's run
    assert items["filter_health"]["status"] == "not_applicable"
    assert "Kalman references" in items["filter_health"]["message"]
    # per session and instrument where the check is about them
    assert {(g["session"], g["instrument"]) for g in items["outliers"]["groups"]} == {
        (1, "T1"), (1, "T2"), (2, "T1"), (2, "T2")
    }  # fmt: skip
    assert {(g["session"], g["instrument"]) for g in items["whiteness"]["groups"]} == {
        (1, None), (2, None)
    }  # fmt: skip


def test_unmodelled_term_in_one_instrument_is_named_on_that_instrument():
    """T2 has a tube flexure (tf = 40 arcsec) the fit does not estimate: the whiteness check
    names T2's terms, the noise level and the passes fail on T2's rows only; T1 passes."""
    inst = {"T1": sim.SHIP_INSTRUMENTS["T1"], "T2": {**sim.SHIP_INSTRUMENTS["T2"], "tf": 40.0}}
    _, res = _checks(sim.simulate_ship("two-nights", 3, n=600, instruments=inst))
    fails = _failed(res)
    assert ("noise_level", 1, "T2") in fails  # T2's rows scatter more than T1's
    assert not [f for f in fails if f[2] == "T1"], fails
    wh = res["items"]["whiteness"]
    assert wh["status"] == "failed"
    for g in wh["groups"]:
        assert g["status"] == "failed"
        assert g["drifting"] and all(d.endswith("@T2") for d in g["drifting"]), g["drifting"]
    assert res["items"]["ins_model"]["status"] == "passed"


def test_drifting_ins_in_one_night_is_named_on_that_night(tmp_path, capsys):
    """Night 2's INS bias eps_n drifts (0.5 arcsec/sqrt(s)); night 1 is clean. The whiteness
    check fails on session 2 only and names eps_n#2 with a suggested Q; --strict exits 4;
    --random-walk auto fits eps_n#2 as a walk (Q within a factor 3 of the truth) and then the
    checks pass."""
    clean = sim.simulate_ship("two-nights", 3)
    drift = sim.simulate_ship(
        "two-nights", 3, drift_arcsec_per_sqrt_s={"eps_n": 0.5}, drift_knot_s=5.0
    )
    nights = [clean[0], drift[1]]
    paths = _write(tmp_path, nights)
    out = tmp_path / "j.json"
    assert main(paths + ARGS + ["--json", str(out), "--strict"]) == 4
    captured = capsys.readouterr()
    assert captured.out.splitlines()[0].startswith("checks: FAILED whiteness (session 2)")
    assert "model checks failed" in captured.err
    res = json.loads(out.read_text())["checks"]
    assert res["failed"][0] == "whiteness"
    wh = {g["session"]: g for g in res["items"]["whiteness"]["groups"]}
    assert wh[1]["status"] == "passed"
    assert wh[2]["status"] == "failed" and wh[2]["drifting"] == ["eps_n#2"]
    assert "--random-walk eps_n#2=" in wh[2]["advice"]
    # night 1 is clean: what fails there is only the drift carried over by the shared terms,
    # and the advice says so
    for g in res["items"]["passes"]["groups"]:
        if g["session"] == 1 and g["status"] == "failed":
            assert "drift in session(s) [2]" in g["advice"]
    assert not [f for f in _failed(res) if f[1] == 1 and f[0] != "passes"], res["failed_at"]
    assert main(paths + ARGS + ["--random-walk", "auto", "--json", str(out), "--strict"]) == 0
    obj = json.loads(out.read_text())
    found = obj["model"]["auto"]["random_walk"]["found"]
    assert list(found) == ["eps_n#2"]
    assert 0.5 / 3 < found["eps_n#2"] < 0.5 * 3
    assert obj["model"]["random_walk"] == found
    assert "random_walk" in obj["parameters"]["eps_n#2"]
    assert obj["checks"]["all_passed"], obj["checks"]["summary"]


def test_outliers_and_a_bad_pass_are_named_on_their_session_and_instrument(tmp_path):
    """Outliers in T2's rows of night 1 (run without a robust kernel) and a 20-arcsec offset on
    one pass of T1 in night 2: outliers on (1, T2) listing exactly those rows, passes on
    (2, T1) naming that pass; the residual CSV's rejected and used columns match the JSON."""
    nights = sim.simulate_ship("two-nights", 5, n=600)
    t1 = nights[0][0].copy()
    rows_t2 = np.flatnonzero(t1["instrument"].to_numpy() == "T2")
    bad = rows_t2[[40, 200, 455]]
    t1.loc[bad, "theo_el_deg"] += 60.0 / 3600.0
    t2 = nights[1][0].copy()
    sel = (t2["instrument"] == "T1").to_numpy() & (t2["pass_id"] == 2).to_numpy()
    t2.loc[sel, "theo_el_deg"] += 20.0 / 3600.0
    built = [(t1, nights[0][1]), (t2, nights[1][1])]
    _, res = _checks(built, robust="none")
    fails = _failed(res)
    assert ("outliers", 1, "T2") in fails
    assert [f for f in fails if f[0] == "outliers"] == [("outliers", 1, "T2")]
    out = {(g["session"], g["instrument"]): g for g in res["items"]["outliers"]["groups"]}
    assert sorted(out[(1, "T2")]["rows"]) == sorted(int(r) + 2 for r in bad)  # header = row 1
    pas = [f for f in fails if f[0] == "passes"]
    assert ("passes", 2, "T1") in pas
    grp = {(g["session"], g["instrument"]): g for g in res["items"]["passes"]["groups"]}
    assert grp[(2, "T1")]["pass_ids"][0] == "2"
    # the residual CSV with the default robust kernel: the rejected rows are the JSON's
    paths = _write(tmp_path, built)
    csv, js = tmp_path / "r.csv", tmp_path / "r.json"
    assert main(paths + ARGS + ["--residuals", str(csv), "--json", str(js)]) == 0
    df = pd.read_csv(csv)
    obj = json.loads(js.read_text())
    assert len(df) == sum(len(t) for t, _ in built)
    for m, (t, _) in enumerate(built):
        d = df[df["session"] == m + 1]
        assert list(d["row"]) == list(range(2, len(t) + 2))
        assert list(d["instrument"]) == list(t["instrument"])
        assert sorted(d.loc[d["rejected"] == 1, "row"]) == obj["sessions"][m]["rejected_rows"]
        assert (d["used"] == 1 - d["rejected"]).all()
    rej = df[(df["session"] == 1) & (df["rejected"] == 1)]
    assert set(int(r) + 2 for r in bad) <= set(rej["row"])
    used = df[df["used"] == 1]
    rms = np.sqrt(np.mean(used[["res_az_after_arcsec", "res_el_after_arcsec"]].to_numpy() ** 2))
    assert rms == pytest.approx(obj["joint"]["rms_arcsec"], rel=1e-6)
    png = tmp_path / "fig.png"
    assert main(paths + ARGS + ["--plot", str(png), "--quiet"]) == 0
    assert png.stat().st_size > 10_000


def test_ins_model_auto_picks_the_true_model(tmp_path):
    """--ins-model auto on ship sessions simulated with the level model (starting from the
    default euler) picks level; on sessions simulated with the euler model keeps euler; the
    evidence is reported per session. The wrong model fails the ins_model check."""
    level = sim.simulate_ship("two-nights", 7, n=600)
    euler = sim.simulate_ship(
        "two-nights",
        7,
        n=600,
        ins_model="euler",
        nights=[{"droll": 40.0, "dpitch": -25.0, "dheading": 60.0},
                {"droll": -20.0, "dpitch": 15.0, "dheading": -30.0}],
    )  # fmt: skip
    out = tmp_path / "a.json"
    for nights, true, stem in ((level, "level", "l"), (euler, "euler", "e")):
        paths = _write(tmp_path, nights, stem)
        assert main(paths + ["--ins-model", "auto", "--json", str(out), "--quiet"]) == 0
        obj = json.loads(out.read_text())
        rec = obj["model"]["auto"]["ins_model"]
        assert rec["chosen"] == true and obj["model"]["ins_model"] == true
        assert [s["session"] for s in rec["sessions"]] == [1, 2]
        wrong = "euler" if true == "level" else "level"
        rc = main(paths + ["--ins-model", wrong, "--json", str(out), "--quiet", "--strict"])
        assert rc == 4
        obj = json.loads(out.read_text())
        assert obj["checks"]["items"]["ins_model"]["status"] == "failed"


def test_truth_given_per_session(tmp_path, capsys):
    """--truth once per session, in session order (files anywhere): error/sigma per label; a
    count that does not match the sessions is a one-line error (exit 2)."""
    nights = sim.simulate_ship("two-nights", 3, n=600)
    paths = []
    truths = []
    for m, (table, truth) in enumerate(nights):
        p = tmp_path / f"s{m + 1}.csv"
        table.to_csv(p, index=False)
        t = tmp_path / f"truth_of_{m + 1}.json"
        t.write_text(json.dumps(truth))
        paths.append(str(p))
        truths.append(str(t))
    out = tmp_path / "t.json"
    args = paths + ARGS + ["--json", str(out)]
    assert main(args + ["--truth", truths[0], "--truth", truths[1]]) == 0
    obj = json.loads(out.read_text())
    assert [s["truth_file"] for s in obj["sessions"]] == truths
    assert obj["parameters"]["eps_n#2"]["truth"] == pytest.approx(-12.0)
    assert obj["parameters"]["c@T2"]["truth"] == pytest.approx(-6.0)
    capsys.readouterr()
    assert main(args + ["--truth", truths[0]]) == 2
    assert "--truth" in capsys.readouterr().err


def test_joint_checks_with_everything_per_session_are_the_single_sessions(tmp_path):
    """Two single-instrument nights with every term per session are two independent fits in one
    graph: each session's joint checks reproduce the single-session checks' statistics (lag-1,
    the random-walk tests, the INS-model and pass statistics and the largest outlier, scaled
    from the joint s0 to each session's own), an independent check of the joint bookkeeping."""
    paths = []
    for m, seed in enumerate((21, 22)):
        sc = sim.preset("cruise", drift_arcsec_per_sqrt_s={}, schuler_amp_arcsec=0.0, n=1200)
        table, _ = sim.simulate(sc, seed)
        p = tmp_path / f"eq{m + 1}.csv"
        table.to_csv(p, index=False)
        paths.append(str(p))
    singles = []
    for p in paths:
        args = [p, "--methods", "factor_graph", "--robust", "none", "--json", p + ".json"]
        assert main(args + ["--quiet"]) == 0
        singles.append(json.loads(open(p + ".json").read()))
    out = tmp_path / "j.json"
    per = "tilt_bow,tilt_stbd,c,b,g,h"
    assert main(paths + ["--robust", "none", "--per-session", per, "--json", str(out)]) == 0
    obj = json.loads(out.read_text())
    s0j = obj["joint"]["s0"]
    items = obj["checks"]["items"]
    for m, single in enumerate(singles):
        sc = single["checks"]["items"]
        s0 = single["estimators"]["factor_graph"]["s0"]
        grp = {k: [g for g in items[k]["groups"] if g["session"] == m + 1][0] for k in items
               if items[k]["groups"]}  # fmt: skip
        w1, w2 = sc["whiteness"]["statistic"], grp["whiteness"]["statistic"]
        assert w2["lag1_autocorrelation"] == pytest.approx(w1["lag1_autocorrelation"], rel=1e-6)
        t1 = w1["random_walk_tests"]
        t2 = {joint.split_label(k)[0]: v for k, v in w2["random_walk_tests"].items()}
        assert set(t1) == set(t2)
        for name in t1:
            assert t2[name] == pytest.approx(t1[name], abs=1e-3), name
        ins1 = sc["ins_model"]["statistic"]["delta_chi2"] * s0**2
        ins2 = grp["ins_model"]["statistic"]["delta_chi2"] * s0j**2
        assert ins2 == pytest.approx(ins1, rel=1e-6)
        p1 = sc["passes"]["statistic"]["max_statistic"] * s0**2
        p2 = grp["passes"]["statistic"]["max_statistic"] * s0j**2
        assert p2 == pytest.approx(p1, rel=1e-5)
        o1 = sc["outliers"]["statistic"]["max_z"] * s0
        assert grp["outliers"]["statistic"]["max_z"] * s0j == pytest.approx(o1, rel=1e-6)


def test_joint_json_keys_are_documented(tmp_path):
    """Every key of a joint run's JSON (top level, joint, model with both auto records, checks,
    each check's record and group record) is named in docs/joint.md or, for the single
    session's check records, docs/compare.md."""
    from pathlib import Path

    docs = Path(__file__).resolve().parents[1] / "docs"
    text = (docs / "joint.md").read_text() + (docs / "compare.md").read_text()
    paths = _write(tmp_path, sim.simulate_ship("two-nights", 3, n=600))
    out = tmp_path / "k.json"
    argv = paths + ["--ins-model", "auto", "--random-walk", "auto", "--json", str(out)]
    assert main(argv + ["--quiet"]) == 0
    obj = json.loads(out.read_text())
    keys = set(obj) | set(obj["joint"]) | set(obj["model"]) | set(obj["checks"])
    keys |= set(obj["model"]["auto"]["ins_model"]) | set(obj["model"]["auto"]["random_walk"])
    for rec in obj["model"]["auto"]["random_walk"]["sessions"]:
        keys |= set(rec)
    keys |= set(obj["checks"]["failed_at"][0]) if obj["checks"]["failed_at"] else set()
    for item in obj["checks"]["items"].values():
        keys |= set(item)
        for g in item["groups"]:
            keys |= set(g)
    missing = sorted(k for k in keys if f"`{k}`" not in text)
    assert not missing, missing


def test_sigma_columns_too_small_for_one_instrument_fail_on_that_instrument():
    """Sigma columns right for T1 (3 arcsec) and 2.5x too small for T2: the noise level fails
    on T2's rows in both nights (factor near 2.5) and passes on T1's."""
    nights = sim.simulate_ship("two-nights", 4, n=600)
    built = []
    for table, truth in nights:
        t = table.copy()
        sky = np.where(t["instrument"] == "T1", 3.0, 1.2)
        t["sigma_az_arcsec"] = sky / np.cos(np.radians(t["theo_el_deg"]))
        t["sigma_el_arcsec"] = sky
        built.append((t, truth))
    _, res = _checks(built)
    grp = {(g["session"], g["instrument"]): g for g in res["items"]["noise_level"]["groups"]}
    for m in (1, 2):
        assert grp[(m, "T2")]["status"] == "failed"
        assert grp[(m, "T2")]["statistic"]["s0"] == pytest.approx(2.5, rel=0.1)
        assert grp[(m, "T1")]["status"] == "passed"
        assert grp[(m, "T1")]["statistic"]["s0"] == pytest.approx(1.0, rel=0.1)
    assert "sigma columns" in grp[(1, "T2")]["advice"]


def test_common_noise_of_two_instruments_shows_in_their_correlation():
    """A 2-arcsec error common to both instruments at each instant (beside their own 3 arcsec)
    is invisible to the tested checks (the residuals are white and the pass means consistent)
    but shows in the whiteness record's cross-instrument correlation, 4 / (4 + 9) = 0.31; the
    clean preset's is near 0."""
    nights = sim.simulate_ship("two-nights", 3, n=600)
    _, res = _checks(nights)
    for g in res["items"]["whiteness"]["groups"]:
        assert abs(g["cross_instrument"]["z"]) < 3.0
    built = []
    rng = np.random.default_rng(5)
    for table, truth in nights:
        t = table.copy()
        times, k = np.unique(t["t_s"].to_numpy(), return_inverse=True)
        common = rng.standard_normal((times.size, 2)) * 2.0
        t["theo_el_deg"] += common[k, 1] / 3600.0
        t["theo_az_deg"] += common[k, 0] / 3600.0 / np.cos(np.radians(t["theo_el_deg"]))
        built.append((t, truth))
    _, res = _checks(built)
    for g in res["items"]["whiteness"]["groups"]:
        assert g["cross_instrument"]["correlation"] == pytest.approx(4 / 13, abs=0.06)
        assert g["cross_instrument"]["tested"] is False


def test_a_session_with_fewer_residuals_than_its_labels_is_no_internal_error(tmp_path, capsys):
    """Fuzz case 98 of seed 3 (joint family): a TPOINT run of 4 sightings (8 residuals) beside
    a two-instrument session: its view has 9 labels, so the whiteness check's drift search has
    no degree of freedom for the noise level (sigma^2 = RSS / (n - k) < 0 was a math domain
    error, exit 1). The search now cannot run there; the run ends normally."""
    from pathlib import Path

    lines = (Path(__file__).parent / "data" / "k_and_e.dat").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(": ALTAZ"))
    obs = [ln for ln in lines[start + 2 :] if ln.strip() and ln[0] not in "!:;"][:4]
    run = tmp_path / "run.dat"
    run.write_text("\n".join(lines[: start + 2] + obs) + "\n")
    df, _ = sim.simulate_ship("two-instruments", 903062, n=10)[0]
    csv = tmp_path / "night.csv"
    df.to_csv(csv, index=False)
    code = main([str(run), str(csv), "--methods", "factor_graph", "--quiet"])
    err = capsys.readouterr().err
    assert code in (0, 3, 4), err
    assert "internal error" not in err


@pytest.mark.parametrize("text", ["", "{half", "[1, 2]", '"x"'])
def test_a_truth_file_that_is_not_json_is_bad_input_in_a_joint_run(tmp_path, capsys, text):
    """Fuzz joint case 654 of seed 21: --truth naming an empty (or not-JSON, or not-object)
    file in a joint run escaped as JSONDecodeError (an internal error, exit 1). Now: exit 2,
    one line naming the file; nothing written."""
    paths = []
    for m, (table, _) in enumerate(sim.simulate_ship("two-nights", 3, n=8)):
        p = tmp_path / f"s{m + 1}.csv"
        table.to_csv(p, index=False)
        paths.append(str(p))
    bad = tmp_path / "truth.json"
    bad.write_text(text)
    out = tmp_path / "t.json"
    argv = paths + ["--methods", "factor_graph", "--json", str(out), "--quiet"]
    assert main(argv + ["--truth", str(bad), "--truth", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(bad) in err[0]
    assert not out.exists()


def test_the_other_ins_model_starts_at_this_fits_values(monkeypatch):
    """The model checks' other INS model (euler for a level fit) is solved from this fit's
    values under the other model's names (``tilt_bow@T1`` stays, level <-> euler INS terms
    swap), without the warm start, as a single run's other fit starts (checks.fit_other_model):
    the same answer as from zeros, a fraction of the cost on large sessions."""
    nights = sim.simulate_ship("two-nights", 7, n=600)
    sess = _sessions(nights)
    est = joint.solve_joint(sess, Model("level", LEVEL9), robust="none")
    seen = {}
    solve = joint.solve_joint

    def spy(*a, **k):
        seen.update(k)
        return solve(*a, **k)

    monkeypatch.setattr(joint, "solve_joint", spy)
    e2, other, _ = joint_checks.other_model_fit(est, sess, {})
    assert other.ins_model == "euler"
    assert seen["warm_start"] is False
    start = seen["x0"]
    for label, x in zip(est.names, est.x, strict=True):
        name, inst, night = joint.split_label(label)
        name = joint_checks.ck._INS_EQUIVALENT.get(name, name)
        assert start[joint_checks.make_label(name, inst, night)] == x / joint_checks.ARCSEC
    assert set(start) >= set(e2.names)
    cold = solve(
        [s.subset(np.flatnonzero(est.kept[a:b])) for s, a, b in
         zip(sess, est.plan.offsets[:-1], est.plan.offsets[1:], strict=True)],
        other, robust="none", trust_sigmas=True,
    )  # fmt: skip
    assert cold.names == e2.names  # the same fit (a null direction stays at its start: the
    # gauge; the residuals are the same)
    np.testing.assert_allclose(
        e2.residuals_rad / joint_checks.ARCSEC, cold.residuals_rad / joint_checks.ARCSEC,
        rtol=0, atol=1e-3,
    )  # fmt: skip
    chi2 = [float(np.sum((e.residuals_rad / joint_checks.ARCSEC) ** 2)) for e in (e2, cold)]
    assert chi2[0] == pytest.approx(chi2[1], rel=1e-7)
