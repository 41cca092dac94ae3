"""Several instruments and several nights in one factor graph (inscal_fg.joint): the naming,
the parameter count, identifiability across instruments, equality with factors.solve on one
session, and the joint sigmas against the joint Cramer-Rao bound (CRLB)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from inscal_fg.compare import main
from inscal_fg.errors import InputError
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import read_session, session_from_frame

from inscal_fg import factors, joint
from inscal_fg import simulate as sim

LEVEL9 = ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")


@pytest.fixture(scope="module")
def nights():
    """Two nights, two instruments (the ``two-nights`` preset, 600 sightings per instrument
    and night), seed 3."""
    return sim.simulate_ship("two-nights", 3, n=600)


def _sessions(nights):
    return [
        session_from_frame(table, path=f"night{m + 1}.csv") for m, (table, _) in enumerate(nights)
    ]


def test_labels_split_and_round_trip():
    for label in ("c", "c@T1", "droll#2", "tilt_stbd@radar-2#1", "HZCZ4@T.1"):
        base, inst, sess = joint.split_label(label)
        assert joint.make_label(base, inst, sess) == label
    assert joint.split_label("c@T1#2") == ("c", "T1", 2)
    with pytest.raises(InputError):
        joint.split_label("c@")


def test_unprefixed_theodolite_names_mean_every_instrument(nights):
    s = _sessions(nights)[:1]
    model = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "h"))
    plan = joint.plan_params(s, model)
    assert plan.k == 3 + 2 * 3
    assert plan.names == [
        "eps_n", "eps_e", "eps_d", "tilt_bow@T1", "tilt_bow@T2", "tilt_stbd@T1", "tilt_stbd@T2",
        "h@T1", "h@T2",
    ]  # fmt: skip
    only = joint.plan_params(s, Model("level", LEVEL9[:6]), qualified_params=["c@T2"])
    assert "c@T2" in only.names and "c@T1" not in only.names
    # two nights: INS per session, instruments shared; --shared / --per-session swap that
    two = _sessions(nights)
    p2 = joint.plan_params(two, model)
    assert p2.k == 2 * 3 + 2 * 3 and "eps_n#2" in p2.names and "h@T1" in p2.names
    p3 = joint.plan_params(two, model, shared=["eps_n"], per_session=["h"])
    assert "eps_n" in p3.names and "h@T2#2" in p3.names and "h@T2" not in p3.names


def test_one_session_without_the_column_equals_factors_solve():
    table, _ = sim.simulate(sim.preset("cruise", n=800, drift_arcsec_per_sqrt_s={}), 5)
    s = session_from_frame(table)
    model = Model("euler", ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h"))
    ref = factors.solve(s, model)
    got = joint.solve_joint([s], model)
    assert got.names == list(model.params)
    np.testing.assert_allclose(got.x / ARCSEC, ref.x / ARCSEC, atol=1e-6)
    np.testing.assert_allclose(got.sigma_arcsec(), ref.sigma() / ARCSEC, rtol=1e-6)
    assert got.s0 == pytest.approx(ref.s0, rel=1e-9)


def test_euler_roll_and_each_instruments_starboard_tilt_only_differences(nights):
    """A roll offset and each theodolite's starboard tilt are the same rotation about the bow:
    the joint graph reports them undetermined with the differences determined, until a prior
    fixes one (then all are determined)."""
    model = Model("euler", ("droll", "dpitch", "dheading") + LEVEL9[3:])
    ins = {"droll": 40.0, "dpitch": -25.0, "dheading": 60.0}
    (night,) = sim.simulate_ship("two-instruments", 2, n=600, ins_model="euler", nights=[ins])
    s = session_from_frame(night[0])
    est = joint.solve_joint([s], model)
    ident = est.identifiability
    assert set(ident["undetermined"]) == {"droll", "tilt_stbd@T1", "tilt_stbd@T2"}
    truth = night[1]["params"]
    for c in ident["determined_combinations"]:
        true = sum(a * truth[n] for n, a in c["coefficients"].items())
        assert abs(c["value_arcsec"] - true) < 4 * c["sigma_arcsec"], c["expression"]
    fixed = joint.solve_joint([s], model, priors={"tilt_stbd@T1": (-15.0, 0.5)})
    assert fixed.identifiability["undetermined"] == []
    for label in ("droll", "tilt_stbd@T2"):
        v, sig = fixed.value(label)
        assert abs(v - truth[label]) < 4 * sig, label


def test_joint_sigmas_of_shared_terms_shrink_as_the_crlb_predicts(nights):
    """Each night alone and both together, with the same two instruments: the estimator's
    sigmas (divided by its s0, i.e. at unit noise) equal the CRLB of that plan (the Fisher
    information at the truth), and the shared terms' joint sigmas are below either night's by
    the ratio the CRLB predicts."""
    model = Model("level", LEVEL9)
    sess = _sessions(nights)

    def truth_of(plan, truths):
        out = {}
        for label, (base, inst, m) in zip(plan.names, plan.parts, strict=True):
            p = truths[(m or 1) - 1]["params"]
            out[label] = p[joint.make_label(base, inst, None)] * ARCSEC
        return out

    runs = {}
    truths = [t for _, t in nights]
    for key, ss, tt in (
        ("1", sess[:1], truths[:1]),
        ("2", sess[1:], truths[1:]),
        ("both", sess, truths),
    ):
        plan = joint.plan_params(ss, model)
        x_true = truth_of(plan, tt)
        _, F = joint.joint_information(ss, model, x_true, sigma_arcsec=1.0)
        crlb = dict(zip(plan.names, np.sqrt(np.diag(np.linalg.inv(F))) / ARCSEC, strict=True))
        est = joint.solve_joint(ss, model, robust="none")
        sig = dict(zip(est.names, est.sigma_arcsec() / est.s0, strict=True))
        for label in est.names:
            assert sig[label] == pytest.approx(crlb[label], rel=1e-2), (key, label)
            v, s = est.value(label)
            assert abs(v - x_true[label] / ARCSEC) < 4 * s, (key, label)
        runs[key] = (crlb, sig)
    shared = [n for n in runs["both"][1] if "#" not in n]
    assert len(shared) == 12
    for label in shared:
        c1, c2, cb = (runs[k][0][label] for k in ("1", "2", "both"))
        s1, s2, sb = (runs[k][1][label] for k in ("1", "2", "both"))
        assert sb < min(s1, s2), label
        assert sb / s1 == pytest.approx(cb / c1, rel=2e-2), label
        assert sb / s2 == pytest.approx(cb / c2, rel=2e-2), label


def test_rows_of_different_instruments_may_share_a_time(tmp_path, nights):
    table = nights[0][0].iloc[:40]
    p = tmp_path / "s.csv"
    table.to_csv(p, index=False)
    s = read_session(p)
    assert s.n == 40 and np.sum(np.diff(s.t_s) == 0) == 20
    bad = table.copy()
    bad.loc[1, "instrument"] = "T1"  # rows 2 and 3: the same instrument at the same time
    bad.to_csv(p, index=False)
    with pytest.raises(InputError, match=r"s\.csv:3:t_s: time not increasing"):
        read_session(p)


def test_bad_instrument_name_names_the_row(tmp_path, nights):
    table = nights[0][0].iloc[:10].copy()
    table.loc[4, "instrument"] = "T 1"
    p = tmp_path / "s.csv"
    table.to_csv(p, index=False)
    s = read_session(p)
    with pytest.raises(InputError, match=r"s\.csv:6:instrument: 'T 1' is not an instrument"):
        joint.instrument_labels(s)


def test_compare_two_nights_table_and_json(tmp_path, nights, capsys):
    paths = []
    for m, (table, truth) in enumerate(nights):
        p = str(tmp_path / f"n{m + 1}.csv")
        sim.write_session(table, truth, p)
        paths.append(p)
    out = tmp_path / "joint.json"
    rc = main(paths + ["--ins-model", "level", "--params", ",".join(LEVEL9), "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Shared by all sessions" in text and "Session 2 only" in text
    rows = [ln.split()[0] for ln in text.splitlines() if ln.startswith("  ") and ln.split()]
    assert rows.count("c@T1") == 1 and rows.count("eps_n#2") == 1  # shared terms shown once
    obj = json.loads(out.read_text())
    assert obj["joint"]["n_sessions"] == 2 and obj["joint"]["instruments"] == ["T1", "T2"]
    assert len(obj["sessions"]) == 2
    assert set(obj["sessions"][1]["parameters"]) >= {"eps_n#2", "c@T1"}
    assert "eps_n#1" not in obj["sessions"][1]["parameters"]
    for label, p in obj["parameters"].items():
        assert p["status"] == "determined", label
        assert abs(p["error"]) < 4 * p["sigma"], label
    # one session with the column: a joint run too; --params of 6 names gives 3 + 2 x 3
    rc = main([paths[0], "--ins-model", "level", "--params", "eps_n,eps_e,eps_d,tilt_bow,"
               "tilt_stbd,h", "--json", "-"])  # fmt: skip
    obj = json.loads(capsys.readouterr().out)
    assert len(obj["parameters"]) == 9
    assert main([paths[0], "--report", str(tmp_path / "r.html"), "--quiet"]) == 0  # joint report
    assert "Joint calibration report" in (tmp_path / "r.html").read_text()
    assert main([paths[0], "--random-walk", "eps_n=0.1"]) == 2  # euler here: no eps_n
    assert "--random-walk 'eps_n': no such estimated parameter" in capsys.readouterr().err


def test_plan_ship_predicts_the_joint_estimators_sigmas(nights):
    """plan --ship: the predicted sigmas of the 2-instrument 2-night plan are the joint
    estimator's on the simulated nights of the same preset and seed (its sigmas at unit s0
    times the planned noise), and every term's sigma falls as instruments or nights are added."""
    res = joint.plan_ship("two-nights", model=Model("level", LEVEL9), seed=3, n=600)
    full = [c for c in res.configs if c["instruments"] == 2 and c["nights"] == 2][0]
    est = joint.solve_joint(_sessions(nights), Model("level", LEVEL9), robust="none")
    for label, s in zip(est.names, est.sigma_arcsec() / est.s0 * res.noise_arcsec, strict=True):
        assert s == pytest.approx(full["sigma_arcsec"][label], rel=1e-2), label
    by = {(c["instruments"], c["nights"]): c for c in res.configs}
    for base in LEVEL9:
        one = res.first_copy(by[(1, 1)], base)
        for more in ((1, 2), (2, 1), (2, 2)):
            assert res.first_copy(by[more], base) < one, (base, more)
    assert "2 instr x 2 night" in joint.format_ship_plan(res)


def test_random_walk_runs_within_its_session():
    """--random-walk on a per-session INS term: a knot track within each night; its mean over
    the night's sightings is the reported value (truth: the simulated track's mean), the knots
    follow the simulated track within their sigmas; a shared label cannot be a walk."""
    ns = sim.simulate_ship(
        "two-nights", 4, n=600, drift_arcsec_per_sqrt_s={"eps_n": 0.2}, drift_knot_s=5.0
    )
    sess = _sessions(ns)
    model = Model("level", LEVEL9)
    est = joint.solve_joint(sess, model, random_walk={"eps_n": 0.2}, knot_s=60.0)
    z = []
    for m, (_, truth) in enumerate(ns):
        label = f"eps_n#{m + 1}"
        v, s = est.value(label)
        assert abs(v - truth["params"]["eps_n"]) < 4 * s, label
        track = est.series[label]
        assert len(track) >= 2
        t = np.array([k["t_s"] for k in track])
        true = sim.truth_values(truth, t, ["eps_n"])["eps_n"]
        z += [(k["value"] - tv) / k["sigma"] for k, tv in zip(track, true, strict=True)]
    assert np.sqrt(np.mean(np.square(z))) < 2.0
    for label in est.names:
        if label.startswith("eps_n"):
            continue
        v, s = est.value(label)
        b, inst, m = joint.split_label(label)
        p = ns[(m or 1) - 1][1]["params"][joint.make_label(b, inst, None)]
        assert abs(v - p) < 4 * s, label
    with pytest.raises(InputError, match="shared by the sessions"):
        joint.solve_joint(sess, model, random_walk={"c": 0.1})


def test_tpoint_file_twice_halves_the_information_exactly():
    """A TPOINT run given twice (no INS: every term shared): the same values as the single
    solve, and sigmas 1/sqrt(2) of its at the same s0 (the s0 of the doubled residual sum
    over 2n - k instead of n - k degrees of freedom)."""
    from pathlib import Path

    from inscal_fg.tpoint import read_indat

    path = Path(__file__).parent / "data" / "k_and_e.dat"
    s = read_indat(path, azimuth_zero="south")
    model = Model("euler", ("tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tf", "tx"))
    one = joint.solve_joint([s], model, robust="none")
    two = joint.solve_joint([s, s], model, robust="none")
    np.testing.assert_allclose(two.x / ARCSEC, one.x / ARCSEC, atol=1e-6)
    n2, k = 2 * s.n, model.k
    dof_ratio = (2 * n2 - k) / (2 * (n2 // 2) - k)
    expect = one.sigma_arcsec() / np.sqrt(2.0) * np.sqrt(2.0 / dof_ratio)
    np.testing.assert_allclose(two.sigma_arcsec(), expect, rtol=1e-6)
