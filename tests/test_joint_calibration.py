"""Calibration files of joint runs (several nights, two theodolites): save, apply, prior-from,
previous, history and TPOINT model files (inscal_fg.joint_calibration, docs/calibrations.md).

Independent references: the fit's own residuals (factors.sighting_residuals on the joint
graph) for apply's corrected directions; the covariance over all labels propagated through
predict_reading's analytic Jacobian (numpy, no view, no inversion of the model) for apply's
sigmas; the joint solve of all sessions for --prior-from.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pandas as pd
import pytest
from inscal_fg.compare import main
from inscal_fg.frames import ARCSEC, Model, predict_reading, wrap_pi
from inscal_fg.session import read_session
from inscal_fg.tpoint import read_model

from inscal_fg import apply, calibration, factors, history, joint, joint_calibration
from inscal_fg import simulate as sim

LEVEL9 = "eps_n,eps_e,eps_d,tilt_bow,tilt_stbd,c,b,g,h"
BASE = ["--ins-model", "level", "--params", LEVEL9, "--quiet"]


def _write(nights, d, stem):
    paths = []
    for m, (table, truth) in enumerate(nights):
        p = str(d / f"{stem}{m + 1}.csv")
        sim.write_session(table, truth, p)
        paths.append(p)
    return paths


@pytest.fixture(scope="module")
def ship(tmp_path_factory):
    """Two nights of two theodolites (``two-nights``, 300 sightings per instrument and night)
    twice (seeds 3 and 4: the same instruments, other nights), run A calibrated jointly."""
    d = tmp_path_factory.mktemp("jointcal")
    a = _write(sim.simulate_ship("two-nights", 3, n=300), d, "a")
    b = _write(sim.simulate_ship("two-nights", 4, n=300), d, "b")
    cal, js = d / "calA.json", d / "a.json"
    assert main(a + BASE + ["--save-calibration", str(cal), "--json", str(js)]) == 0
    return {"dir": d, "A": a, "B": b, "cal": cal, "json": json.loads(js.read_text())}


def _sep_arcsec(az1, el1, az2, el2):
    s = np.sin((el2 - el1) / 2) ** 2 + np.cos(el1) * np.cos(el2) * np.sin((az2 - az1) / 2) ** 2
    return 2 * np.arcsin(np.sqrt(s)) / ARCSEC


def _col(df, name):
    return np.radians(df[name].astype(float).to_numpy())


def test_joint_calibration_file_holds_labels_covariance_and_sessions(ship):
    cal = json.loads(ship["cal"].read_text())
    obj = ship["json"]
    assert cal["version"] == 2 and cal["format"] == "inscal_fg.calibration"
    assert cal["params_order"] == obj["model"]["labels"] == cal["model"]["params"]
    k = len(cal["params_order"])
    assert np.array(cal["covariance_arcsec2"]).shape == (k, k)
    assert np.array(cal["information_per_arcsec2"]).shape == (k, k)
    for lab, p in cal["params"].items():
        q = obj["parameters"][lab]
        assert p["value"] == pytest.approx(q["value"]) and p["sigma"] == pytest.approx(q["sigma"])
        assert p["status"] == q["status"] and p["name"] == q["name"]
    sig = np.sqrt(np.diag(cal["covariance_arcsec2"]))
    assert sig == pytest.approx([cal["params"][n]["sigma"] for n in cal["params_order"]])
    jb = cal["joint"]
    assert jb["instruments"] == ["T1", "T2"] and jb["n_sessions"] == 2
    assert jb["labels"]["c@T2"] == {"name": "c", "instrument": "T2", "session": None}
    assert jb["labels"]["eps_n#2"] == {"name": "eps_n", "instrument": None, "session": 2}
    s1, s2 = cal["sessions"]
    assert s1["file"] == os.path.abspath(ship["A"][0]) and s1["ins_model"] == "level"
    assert s1["t_start_s"] < s1["t_end_s"] and s1["utc_start"] < s2["utc_start"]
    assert "eps_n#1" in s1["labels"] and "eps_n#2" not in s1["labels"]
    assert set(s1["by_instrument"]) == {"T1", "T2"}
    # read back through the schema checks; a single-session reader refuses it in one line
    assert calibration.read(ship["cal"])["joint"] == jb
    with pytest.raises(Exception, match="joint calibration"):
        apply.load_calibration(ship["cal"])


def _fit_residuals(paths, model):
    """The joint fit's own sky residuals (N, 2) rad: the joint graph at the solve's answer."""
    sessions = [read_session(p) for p in paths]
    est = joint.solve_joint(sessions, model)
    plan = est.plan
    problem = factors.build_graph(
        joint.combined_data(sessions), model, plan.layout(), chunk_size=1000
    )
    return sessions, est, factors.sighting_residuals(problem, est.x)


def _row_labels(model, inst, night):
    """The labels a row of instrument ``inst`` on night ``night`` sees (run A's plan)."""
    ins = ("eps_n", "eps_e", "eps_d")
    return [n + (f"#{night}" if n in ins else f"@{inst}") for n in model.params]


def test_apply_on_the_calibration_sessions_gives_the_fitted_residuals(ship, tmp_path):
    """Round trip: joint run -> calibration -> apply on each night (--session N). The reading
    that apply's corrected direction predicts (predict_reading with the row's labels) is off
    the reading the reference predicts by exactly the fit's own residual (1e-6 arcsec); the
    corrected direction's separation from the reference is that residual to second order
    (relative 1e-3: the terms are ~1e-4 rad) and its RMS the fit's sky RMS."""
    from inscal_fg.frames import sky_residual

    model = Model("level", tuple(LEVEL9.split(",")))
    sessions, est, r = _fit_residuals(ship["A"], model)
    cal = json.loads(ship["cal"].read_text())
    assert [cal["params"][n]["value"] for n in est.names] == pytest.approx(
        list(est.x / ARCSEC), abs=1e-6
    )
    for m, path in enumerate(ship["A"]):
        out, warnings = apply.apply_calibration(ship["cal"], path, session=m + 1)
        assert warnings == []
        a, b = est.plan.offsets[m], est.plan.offsets[m + 1]
        laz, lel = _col(out, "level_az_deg"), _col(out, "level_el_deg")
        raz, rel_ = _col(out, "ref_az_deg"), _col(out, "ref_el_deg")
        att = [_col(out, c) for c in ("ins_roll_deg", "ins_pitch_deg", "ins_heading_deg")]
        again = np.zeros((b - a, 2))
        for inst in ("T1", "T2"):
            sel = (out["instrument"] == inst).to_numpy()
            x = np.array([cal["params"][n]["value"] for n in _row_labels(model, inst, m + 1)])
            x = x * ARCSEC
            paz, pel, _ = predict_reading(laz[sel], lel[sel], *[v[sel] for v in att], x, model)
            qaz, qel, _ = predict_reading(raz[sel], rel_[sel], *[v[sel] for v in att], x, model)
            again[sel] = sky_residual(paz, pel, qaz, qel)
        assert np.max(np.abs(again - r[a:b])) / ARCSEC < 1e-6
        sep = _sep_arcsec(laz, lel, raz, rel_)
        fit = np.hypot(r[a:b, 0], r[a:b, 1]) / ARCSEC
        assert np.max(np.abs(sep - fit) / fit) < 1e-3
        assert np.sqrt(np.mean(sep**2)) == pytest.approx(est.sessions[m]["sky_rms_arcsec"], 1e-4)


def test_apply_sigmas_are_the_label_covariance_propagated(ship):
    """apply's sigma columns against an independent numpy propagation: the covariance over
    *all* labels (from the file) through d(level direction)/d(labels) = -D^-1 J, with J
    predict_reading's analytic Jacobian mapped onto the labels of each row's instrument and
    night and D its derivative with respect to the direction (central differences)."""
    cal = json.loads(ship["cal"].read_text())
    labels = cal["params_order"]
    C = np.array(cal["covariance_arcsec2"]) * ARCSEC**2
    path = ship["A"][1]
    out, _ = apply.apply_calibration(ship["cal"], path, session=2)
    df = pd.read_csv(path)
    rows = np.arange(0, len(df), 37)
    model = Model("level", tuple(LEVEL9.split(",")))
    for i in rows:
        inst = df["instrument"][i]
        lab = [
            n + (f"@{inst}" if n not in ("eps_n", "eps_e", "eps_d") else "#2") for n in model.params
        ]
        x = np.array([cal["params"][n]["value"] for n in lab]) * ARCSEC
        laz, lel = np.radians(out["level_az_deg"][i]), np.radians(out["level_el_deg"][i])
        att = [np.radians([df[c][i]]) for c in ("ins_roll_deg", "ins_pitch_deg",
                                                 "ins_heading_deg")]  # fmt: skip
        _, _, J = predict_reading(np.array([laz]), np.array([lel]), *att, x, model, None, True)
        h = 1e-6
        D = np.zeros((2, 2))
        for j, (da, de) in enumerate(((h, 0.0), (0.0, h))):
            ap, ep, _ = predict_reading(np.array([laz + da]), np.array([lel + de]), *att, x, model)
            am, em, _ = predict_reading(np.array([laz - da]), np.array([lel - de]), *att, x, model)
            D[:, j] = [wrap_pi(ap - am)[0] / (2 * h), (ep - em)[0] / (2 * h)]
        G = np.zeros((2, len(labels)))
        G[:, [labels.index(n) for n in lab]] = -np.linalg.solve(D, J[0])
        S = G @ C @ G.T
        assert out["level_sigma_az_arcsec"][i] == pytest.approx(np.sqrt(S[0, 0]) / ARCSEC, 1e-4)
        assert out["level_sigma_el_arcsec"][i] == pytest.approx(np.sqrt(S[1, 1]) / ARCSEC, 1e-4)
        rho = S[0, 1] / np.sqrt(S[0, 0] * S[1, 1])
        assert out["level_corr_azel"][i] == pytest.approx(rho, abs=1e-4)


def test_prior_from_a_joint_calibration_equals_the_joint_solve_of_all_nights(ship):
    """Run B (two other nights) with --prior-from run A's calibration: every label's sigma
    equals the joint solve of all four nights (5 %), values within a fifth of a sigma; the
    instrument terms (shared) clearly gain; A's per-session INS terms carry nothing."""
    d = ship["dir"]
    with_prior = d / "b_prior.json"
    both = d / "ab.json"
    alone = d / "b_alone.json"
    assert main(ship["B"] + BASE + ["--prior-from", str(ship["cal"]), "--json",
                                    str(with_prior)]) == 0  # fmt: skip
    assert main(ship["A"] + ship["B"] + BASE + ["--json", str(both)]) == 0
    assert main(ship["B"] + BASE + ["--json", str(alone)]) == 0
    p = json.loads(with_prior.read_text())
    q = json.loads(both.read_text())["parameters"]
    r = json.loads(alone.read_text())["parameters"]
    for lab, e in p["parameters"].items():
        b, inst, s = joint.split_label(lab)
        ref = q[joint.make_label(b, inst, None if s is None else s + 2)]
        assert e["sigma"] == pytest.approx(ref["sigma"], rel=0.05), lab
        assert abs(e["value"] - ref["value"]) < 0.2 * ref["sigma"], lab
        if s is None:
            assert r[lab]["sigma"] > 1.25 * ref["sigma"], lab
    block = p["prior_from"]
    assert block["params"] == [lab for lab in p["parameters"] if "#" not in lab]
    assert any("nothing carried from eps_n#1" in n for n in block["notes"])


def test_joint_calibration_as_the_prior_of_one_theodolite_on_one_night(ship, tmp_path):
    """A single-session run (night B1, theodolite T1 only, no instrument column) with the
    joint calibration as its prior: --prior-instrument T1 takes T1's terms, --prior-session
    none no INS terms (B1 is another night); the sigmas equal the joint solve of A1, A2 and
    B1 (5 %). Without the options the choice is ambiguous: one line, exit 2."""
    table = pd.read_csv(ship["B"][0])
    one = tmp_path / "b1_T1.csv"
    table[table["instrument"] == "T1"].drop(columns="instrument").to_csv(one, index=False)
    named = tmp_path / "b1_T1_named.csv"
    table[table["instrument"] == "T1"].to_csv(named, index=False)
    js, jj = tmp_path / "one.json", tmp_path / "jj.json"
    argv = [str(one), "--ins-model", "level", "--params", LEVEL9, "--methods", "factor_graph",
            "--quiet", "--prior-from", str(ship["cal"])]  # fmt: skip
    assert main(argv + ["--prior-instrument", "T1", "--prior-session", "none",
                        "--json", str(js)]) == 0  # fmt: skip
    assert main(ship["A"] + [str(named)] + BASE + ["--json", str(jj)]) == 0
    p = json.loads(js.read_text())["estimators"]["factor_graph"]["params"]
    q = json.loads(jj.read_text())["parameters"]
    for name, e in p.items():
        ref = q[name + "#3"] if name.startswith("eps_") else q[f"{name}@T1"]
        assert e["sigma"] == pytest.approx(ref["sigma"], rel=0.05), name
        assert abs(e["value"] - ref["value"]) < 0.2 * ref["sigma"], name


@pytest.mark.parametrize(
    "extra, message",
    [
        ([], "instruments T1 T2: which one's terms is ambiguous; give --prior-instrument NAME"),
        (["--prior-instrument", "T1"], "which session's is ambiguous; give --prior-session N"),
        (["--prior-instrument", "T7"], "no instrument 'T7' in the calibration"),
        (["--prior-instrument", "T1", "--prior-session", "5"], "no session 5"),
        (["--prior-instrument", "T1", "--prior-session", "x"], "not a session number"),
    ],
)
def test_ambiguous_or_unknown_choice_is_one_line_exit_2(ship, tmp_path, capsys, extra, message):
    table = pd.read_csv(ship["B"][0])
    one = tmp_path / "b1.csv"
    table[table["instrument"] == "T1"].drop(columns="instrument").to_csv(one, index=False)
    capsys.readouterr()
    rc = main([str(one), "--ins-model", "level", "--params", LEVEL9, "--methods",
               "factor_graph", "--quiet", "--prior-from", str(ship["cal"])] + extra)  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_apply_errors_are_one_line_exit_2(ship, tmp_path, capsys):
    out = tmp_path / "o.csv"
    track = pd.read_csv(ship["A"][0])
    bad = tmp_path / "bad.csv"
    t2 = track.copy()
    t2.loc[5, "instrument"] = "T9"
    t2.to_csv(bad, index=False)
    nocol = tmp_path / "nocol.csv"
    track.drop(columns="instrument").to_csv(nocol, index=False)
    v3 = tmp_path / "v3.json"
    cal = json.loads(ship["cal"].read_text())
    v3.write_text(json.dumps({**cal, "version": 3}))
    cases = [
        ([str(ship["cal"]), ship["A"][0]], "ambiguous; give --session N"),
        ([str(ship["cal"]), str(bad), "--session", "1"], "bad.csv:7:instrument: instrument 'T9'"),
        ([str(ship["cal"]), str(nocol), "--session", "1"], "add an instrument column or give"),
        ([str(ship["cal"]), ship["A"][0], "--session", "3"], "no session 3"),
        ([str(ship["cal"]), ship["A"][0], "--session", "0"], "0 is not a session number"),
        ([str(v3), ship["A"][0], "--session", "1"], "calibration schema version 3"),
    ]
    for argv, message in cases:
        capsys.readouterr()
        assert apply.main(argv + ["--out", str(out)]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()
    # a log without the column names its instrument
    assert apply.main([str(ship["cal"]), str(nocol), "--session", "1", "--instrument", "T2",
                       "--out", str(out), "--quiet"]) == 0  # fmt: skip


def test_previous_and_history_per_label(ship, tmp_path, capsys):
    """--previous in a joint run compares the shared labels (the same instruments: nothing
    changed) and leaves the per-session ones (other nights) uncompared; history goes label by
    label; a moved T2 elevation index is flagged exactly."""
    d = ship["dir"]
    calB = tmp_path / "calB.json"
    js = tmp_path / "b.json"
    assert main(ship["B"] + BASE + ["--previous", str(ship["cal"]), "--json", str(js),
                                    "--save-calibration", str(calB)]) == 0  # fmt: skip
    prev = json.loads(js.read_text())["previous"]
    assert prev["changed"] == []
    for lab, row in prev["terms"].items():
        if "#" in lab:
            assert row["verdict"] == "not compared" and "another night" in row["reason"], lab
        else:
            assert row["verdict"] == "unchanged", lab
    # the T2 elevation index moved by 20 arcsec (7 sigma of the difference) on two later nights
    inst = {k: dict(v) for k, v in sim.SHIP_INSTRUMENTS.items()}
    inst["T2"]["h"] += 20.0
    c = _write(sim.simulate_ship("two-nights", 5, n=300, instruments=inst), d, "c")
    calC = tmp_path / "calC.json"
    assert main(c + BASE + ["--save-calibration", str(calC)]) == 0
    h = history.build(history.load_all([str(ship["cal"]), str(calB), str(calC)]))
    flagged = [n for n, t in h["terms"].items() if t["changed"]]
    assert flagged == ["h@T2"] and h["terms"]["h@T2"]["changed_at"] == [2]
    assert "eps_n#1" in h["terms"] and "c@T1" in h["terms"]


def test_tpoint_model_files_one_per_instrument_and_session(ship, tmp_path, capsys):
    """--tpoint-model in a joint run: OUT-T1.mod and OUT-T2.mod hold each instrument's terms
    (TPOINT names and signs, the calibration's values and sigmas); with per-session
    collimation, OUT-T1-s1.mod ... one per instrument and night; a drifting theodolite term
    is refused (a TPOINT model holds constants), and then nothing at all is written."""
    out = tmp_path / "ship.mod"
    cal = tmp_path / "cal.json"
    assert main(ship["A"] + BASE + ["--tpoint-model", str(out), "--save-calibration",
                                    str(cal)]) == 0  # fmt: skip
    assert "left out eps_n#1" in capsys.readouterr().err
    c = json.loads(cal.read_text())
    for inst in ("T1", "T2"):
        mod = read_model(str(tmp_path / f"ship-{inst}.mod"))
        got = {t.tpoint: t for t in mod.terms}
        assert got["CA"].value_arcsec == pytest.approx(c["params"][f"c@{inst}"]["value"], abs=1e-3)
        assert got["IE"].value_arcsec == pytest.approx(-c["params"][f"h@{inst}"]["value"],
                                                       abs=1e-3)  # fmt: skip
        assert got["AW"].sigma_arcsec == pytest.approx(
            c["params"][f"tilt_stbd@{inst}"]["sigma"], abs=1e-4)  # fmt: skip
    assert not out.exists()
    # per-session collimation: one file per instrument and night; from the calibration CLI too
    out2 = tmp_path / "per.mod"
    cal2 = tmp_path / "cal2.json"
    assert main(ship["A"] + BASE + ["--per-session", "c", "--tpoint-model", str(out2),
                                    "--save-calibration", str(cal2)]) == 0  # fmt: skip
    names = sorted(p.name for p in tmp_path.glob("per-*.mod"))
    assert names == ["per-T1-s1.mod", "per-T1-s2.mod", "per-T2-s1.mod", "per-T2-s2.mod"]
    c2 = json.loads(cal2.read_text())
    m = read_model(str(tmp_path / "per-T2-s2.mod"))
    assert {t.tpoint: t for t in m.terms}["CA"].value_arcsec == pytest.approx(
        c2["params"]["c@T2#2"]["value"], abs=1e-3)  # fmt: skip
    assert calibration.main([str(cal2), "--tpoint-model", str(tmp_path / "again.mod")]) == 0
    assert (tmp_path / "again-T1-s2.mod").read_text() == (tmp_path / "per-T1-s2.mod").read_text()
    # refused: a random-walk collimation; all or none: neither the JSON nor the calibration
    js, cal3 = tmp_path / "rw.json", tmp_path / "cal3.json"
    capsys.readouterr()
    rc = main(ship["A"] + BASE + ["--per-session", "c", "--random-walk", "c=0.01",
                                  "--tpoint-model", str(tmp_path / "rw.mod"), "--json", str(js),
                                  "--save-calibration", str(cal3)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "a TPOINT model holds constant terms" in err
    assert not js.exists() and not cal3.exists() and not list(tmp_path.glob("rw*"))


def test_outputs_never_overwrite_what_the_user_gave(ship, capsys):
    before = open(ship["A"][1], "rb").read()
    rc = main(ship["A"] + BASE + ["--save-calibration", ship["A"][1]])
    assert rc == 2 and "would overwrite the input" in capsys.readouterr().err
    rc = main(ship["A"] + BASE + ["--prior-from", str(ship["cal"]), "--save-calibration",
                                  str(ship["cal"])])  # fmt: skip
    assert rc == 2 and "would overwrite the input" in capsys.readouterr().err
    assert open(ship["A"][1], "rb").read() == before


def test_random_walk_tracks_of_each_night_interpolate_as_one_session(tmp_path):
    """A per-session INS random walk: the calibration's session_tracks give back, at every
    knot, the joint solve's track value and sigma (the bridge variance vanishes there); apply
    on the night reproduces its references within 1.2 times the fitted RMS; rows beyond the
    night need --extrapolate."""
    ns = sim.simulate_ship(
        "two-nights", 4, n=300, drift_arcsec_per_sqrt_s={"eps_n": 0.2}, drift_knot_s=5.0
    )
    paths = _write(ns, tmp_path, "w")
    cal, js = tmp_path / "cal.json", tmp_path / "w.json"
    assert main(paths + BASE + ["--random-walk", "eps_n=0.2", "--knot-s", "8", "--json",
                                str(js), "--save-calibration", str(cal)]) == 0  # fmt: skip
    obj = json.loads(js.read_text())
    c = json.loads(cal.read_text())
    assert [t["session"] for t in c["session_tracks"]] == [1, 2]
    assert c["session_tracks"][0]["n_knots"] >= 4
    assert c["information_per_arcsec2"] is None  # a walk's information is not a constant's
    for m in (1, 2):
        v = joint_calibration.view(c, "T1", m)
        model = Model("level", tuple(v["params_order"]))
        series = obj["parameters"][f"eps_n#{m}"]["random_walk"]["series"]
        t = np.array([k["t_s"] for k in series])
        inside = t <= v["tracks"]["t_end_s"]
        x, cov, _ = apply.track_state(v["tracks"], model, t[inside])
        j = model.index("eps_n")
        assert x[:, j] / ARCSEC == pytest.approx([k["value"] for k, i in zip(series, inside,
                                                  strict=True) if i], abs=1e-9)  # fmt: skip
        assert np.sqrt(cov[:, j, j]) / ARCSEC == pytest.approx(
            [k["sigma"] for k, i in zip(series, inside, strict=True) if i], rel=1e-9)  # fmt: skip
        out, _ = apply.apply_calibration(cal, paths[m - 1], session=m)
        sep = _sep_arcsec(_col(out, "level_az_deg"), _col(out, "level_el_deg"),
                          _col(out, "ref_az_deg"), _col(out, "ref_el_deg"))  # fmt: skip
        assert np.sqrt(np.mean(sep**2) / 2) <= 1.2 * obj["joint"]["rms_arcsec"]
    late = tmp_path / "late.csv"
    df = pd.read_csv(paths[0])
    df.loc[:, "t_s"] = df["t_s"] + 1e4
    df.drop(columns="utc").to_csv(late, index=False)
    with pytest.raises(Exception, match="outside the calibrated span"):
        apply.apply_calibration(cal, late, session=1)
    out, warnings = apply.apply_calibration(cal, late, True, session=1)
    assert any("extrapolated" in w for w in warnings)


def test_random_walk_sigma_between_knots_adds_the_bridge_from_the_joint_covariance(tmp_path):
    """Between two knots apply's variance of a per-session walk is the interpolation of the
    joint solve's knot covariance plus the Brownian bridge q^2 knot_s w (1 - w): computed here
    from the solve's covariance of every key (JointEstimate.key_cov), not from the file."""
    ns = sim.simulate_ship(
        "two-nights", 6, n=200, drift_arcsec_per_sqrt_s={"eps_n": 0.2}, drift_knot_s=5.0
    )
    sessions = [sim_session(t, f"n{m}.csv") for m, (t, _) in enumerate(ns)]
    model = Model("level", tuple(LEVEL9.split(",")))
    est = joint.solve_joint(sessions, model, random_walk={"eps_n": 0.2}, knot_s=5.0)
    cal = calibration.calibration_dict(est, sessions=sessions, paths=["n0.csv", "n1.csv"],
                                       model=model)  # fmt: skip
    q = est.names.index("eps_n#2")
    pos, tk = est.knots[q]
    v = joint_calibration.view(cal, "T2", 2)
    m2 = Model("level", tuple(v["params_order"]))
    w = np.array([0.25, 0.5, 0.8])
    t = tk[1] + w * (tk[2] - tk[1])
    _, cov, _ = apply.track_state(v["tracks"], m2, t)
    C = est.key_cov[np.ix_(pos[1:3], pos[1:3])]
    qr = 0.2 * ARCSEC
    want = [(1 - a) ** 2 * C[0, 0] + 2 * a * (1 - a) * C[0, 1] + a**2 * C[1, 1]
            + qr**2 * 5.0 * a * (1 - a) for a in w]  # fmt: skip
    j = m2.index("eps_n")
    assert cov[:, j, j] == pytest.approx(want, rel=1e-9)
    # and the covariance of the walk with a constant of the row (c@T2) is the solve's too
    jc, qc = m2.index("c"), est.names.index("c@T2")
    cross = [(1 - a) * est.key_cov[pos[1], qc] + a * est.key_cov[pos[2], qc] for a in w]
    assert cov[:, j, jc] == pytest.approx(cross, rel=1e-9)


def sim_session(table, path):
    from inscal_fg.session import session_from_frame

    return session_from_frame(table, path=path)


def test_a_one_instrument_calibration_qualified_by_prior_instrument():
    """relabel: a single-session calibration's plain theodolite terms become T1's with
    --prior-instrument T1; its INS terms carry by name only to unqualified INS labels of the
    same INS model; per-session labels of a joint file carry nothing."""
    one = {"ins_model": "level", "params_order": ["eps_n", "c", "h"]}
    m, notes = joint_calibration.relabel(one, ["eps_n", "c@T1", "c@T2", "h@T1"], "level",
                                         instrument="T1")  # fmt: skip
    assert m == {"eps_n": "eps_n", "c": "c@T1", "h": "h@T1"} and notes == []
    m, notes = joint_calibration.relabel(one, ["eps_n#1", "eps_n#2", "c@T1"], "level",
                                         instrument="T1")  # fmt: skip
    assert m == {"c": "c@T1"} and "nothing carried from eps_n" in notes[0]
    m, _ = joint_calibration.relabel(one, ["eps_n", "c@T1"], "euler", instrument="T1")
    assert m == {"c": "c@T1"}  # another INS model: its INS terms do not carry
    two = {"ins_model": "level", "params_order": ["eps_n#1", "eps_n#2", "c@T1"]}
    m, notes = joint_calibration.relabel(two, ["eps_n#1", "eps_n#2", "c@T1"], "level")
    assert m == {"c@T1": "c@T1"} and "another run carry nothing" in notes[0]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda c: c["joint"]["labels"].pop("c@T1"), "joint.labels and params_order"),
        (lambda c: c["joint"]["labels"]["c@T1"].update(instrument="T2"), "does not match"),
        (lambda c: c["covariance_arcsec2"].pop(), "malformed"),
        (lambda c: c.update(version=3), "calibration schema version 3"),
    ],
)
def test_a_hand_edited_joint_file_is_refused_in_one_line(ship, tmp_path, capsys, edit, message):
    cal = json.loads(ship["cal"].read_text())
    edit(cal)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(cal))
    out = tmp_path / "o.csv"
    capsys.readouterr()
    rc = apply.main([str(bad), ship["A"][0], "--session", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()
    assert main(ship["B"] + BASE + ["--prior-from", str(bad)]) == 2


def _same_as_joint_nights_3_4(p_js, q_js) -> dict:
    """Run B's parameters (JSON ``p_js``, its nights 1 and 2) against the four-night joint
    solve's (``q_js``, the same nights as 3 and 4): sigmas to 5 %, values to a fifth of a
    sigma. Returns run B's parameters."""
    p = json.loads(p_js.read_text())["parameters"]
    q = json.loads(q_js.read_text())["parameters"]
    for lab, e in p.items():
        b, inst, sess = joint.split_label(lab)
        ref = q[joint.make_label(b, inst, None if sess is None else sess + 2)]
        assert e["sigma"] == pytest.approx(ref["sigma"], rel=0.05), lab
        assert abs(e["value"] - ref["value"]) < 0.2 * ref["sigma"], lab
    return p


def test_prior_from_beside_per_session_walks_equals_the_joint_solve(ship, tmp_path, capsys):
    """A drifting INS on the new nights (per-session random walks) and the previous
    calibration on the instruments: the same as the joint solve of all four nights with the
    walks on the new nights only (sigmas 5 %, values a fifth of a sigma). A label that would
    take the previous value and is a walk here takes no prior (a note names it), the others
    keep theirs: the same as the joint solve of both nights with that label a constant on the
    first and a walk on the second."""
    walk = ["--random-walk", "eps_n=0.2", "--knot-s", "10"]
    p_js, q_js = tmp_path / "p.json", tmp_path / "q.json"
    assert main(ship["B"] + BASE + walk + ["--prior-from", str(ship["cal"]), "--json",
                                           str(p_js)]) == 0  # fmt: skip
    assert main(ship["A"] + ship["B"] + BASE + ["--random-walk", "eps_n#3=0.2", "--random-walk",
                "eps_n#4=0.2", "--knot-s", "10", "--json", str(q_js)]) == 0  # fmt: skip
    p = _same_as_joint_nights_3_4(p_js, q_js)
    assert "random_walk" in p["eps_n#1"]
    # one night with both theodolites, calibrated; the next night's eps_n would be a walk
    cal1 = tmp_path / "one_night.json"
    assert main([ship["A"][0]] + BASE + ["--save-calibration", str(cal1)]) == 0
    r_js, s_js = tmp_path / "r.json", tmp_path / "s.json"
    assert main([ship["B"][0]] + BASE + walk + ["--prior-from", str(cal1), "--json",
                                                str(r_js)]) == 0  # fmt: skip
    r = json.loads(r_js.read_text())
    assert "eps_n" not in r["prior_from"]["params"]
    assert any("no prior carried to eps_n" in n for n in r["prior_from"]["notes"])
    # the reference: both nights at once, the INS terms the one-night file carries (eps_e,
    # eps_d) shared by the nights, eps_n a constant on the first and a walk on the second
    both = [ship["A"][0], ship["B"][0]]
    assert main(both + BASE + ["--shared", "eps_e,eps_d", "--random-walk", "eps_n#2=0.2",
                               "--knot-s", "10", "--json", str(s_js)]) == 0  # fmt: skip
    ref = json.loads(s_js.read_text())["parameters"]
    for lab, e in r["parameters"].items():
        if e["value"] is None:
            continue
        b, inst, _ = joint.split_label(lab)  # a one-night run's eps_n is night 2's here
        key = joint.make_label(b, inst, 2)
        want = ref[key if key in ref else joint.make_label(b, inst, None)]
        assert e["sigma"] == pytest.approx(want["sigma"], rel=0.05), lab
        assert abs(e["value"] - want["value"]) < 0.2 * want["sigma"], lab


def test_prior_from_a_random_walk_calibration_equals_the_joint_solve(ship, tmp_path):
    """Run A solved with per-session INS walks (eps_n drifting on both nights) writes
    `information_per_arcsec2` null: `--prior-from` then takes the inverse covariance of the
    determined labels, and marginalizing A's per-session labels out of it gives the inverse of
    the shared labels' marginal covariance (Schur complement), which is exactly their
    information with the walks marginalized. So run B with that prior equals the joint solve of
    all four nights with the walks on A's nights (sigmas 5 %, values a fifth of a sigma)."""
    walk = ["--random-walk", "eps_n=0.2", "--knot-s", "10"]
    cal = tmp_path / "a_rw.json"
    assert main(ship["A"] + BASE + walk + ["--save-calibration", str(cal)]) == 0
    c = json.loads(cal.read_text())
    assert c["information_per_arcsec2"] is None and "random_walk" in c["params"]["eps_n#1"]
    W, how = calibration.information(c)
    assert how == "the inverse covariance"
    prior, _ = joint_calibration.prior_from_labels(c, list(c["params_order"]), "level")
    order = list(c["params_order"])
    s = [order.index(n) for n in prior.names]
    C = np.array(c["covariance_arcsec2"], dtype=float)
    np.testing.assert_allclose(prior.information_arcsec2, np.linalg.inv(C[np.ix_(s, s)]), rtol=1e-6)
    p_js, q_js = tmp_path / "p.json", tmp_path / "q.json"
    assert main(ship["B"] + BASE + ["--prior-from", str(cal), "--json", str(p_js)]) == 0
    assert main(ship["A"] + ship["B"] + BASE + ["--random-walk", "eps_n#1=0.2", "--random-walk",
                "eps_n#2=0.2", "--knot-s", "10", "--json", str(q_js)]) == 0  # fmt: skip
    _same_as_joint_nights_3_4(p_js, q_js)


def test_shared_ins_terms_need_no_session_and_one_unnamed_instrument_one_model_file(
    ship, tmp_path, capsys
):
    """--shared INS terms (an INS not power-cycled): apply needs no --session and gives the
    same rows whichever session is named; nights without the instrument column (one unnamed
    theodolite): --tpoint-model writes OUT.mod itself and apply needs no --instrument."""
    cal = tmp_path / "shared.json"
    assert main(ship["A"] + BASE + ["--shared", "eps_n,eps_e,eps_d", "--save-calibration",
                                    str(cal)]) == 0  # fmt: skip
    c = json.loads(cal.read_text())
    assert "eps_n" in c["params_order"] and c["joint"]["per_session"] == []
    out, _ = apply.apply_calibration(cal, ship["A"][1])
    out1, _ = apply.apply_calibration(cal, ship["A"][1], session=1)
    assert np.array_equal(out["level_az_deg"], out1["level_az_deg"])
    # T1's rows of both nights, no instrument column
    plain = []
    for m, path in enumerate(ship["A"]):
        t = pd.read_csv(path)
        p = tmp_path / f"plain{m + 1}.csv"
        t[t["instrument"] == "T1"].drop(columns="instrument").to_csv(p, index=False)
        plain.append(str(p))
    cal2, mod = tmp_path / "plain.json", tmp_path / "plain.mod"
    assert main(plain + BASE + ["--save-calibration", str(cal2), "--tpoint-model",
                                str(mod)]) == 0  # fmt: skip
    assert mod.exists() and not list(tmp_path.glob("plain-*.mod"))
    c2 = json.loads(cal2.read_text())
    got = {t.tpoint: t for t in read_model(str(mod)).terms}
    assert got["CA"].value_arcsec == pytest.approx(c2["params"]["c"]["value"], abs=1e-3)
    assert c2["joint"]["instruments"] == [] and "c" in c2["params_order"]
    capsys.readouterr()
    assert apply.main([str(cal2), plain[0], "--out", str(tmp_path / "o.csv")]) == 2
    assert "give --session N" in capsys.readouterr().err
    done, _ = apply.apply_calibration(cal2, plain[0], session=1)
    assert np.isfinite(done["level_sigma_az_arcsec"]).all()


def test_previous_with_nothing_in_common_names_the_option(ship, tmp_path, capsys):
    """A one-theodolite calibration held against a two-theodolite run: no label in common
    unless --prior-instrument says whose it is (then compared label by label)."""
    table = pd.read_csv(ship["B"][0])
    one = tmp_path / "one.csv"
    table[table["instrument"] == "T1"].drop(columns="instrument").to_csv(one, index=False)
    cal = tmp_path / "one.json"
    assert main([str(one), "--ins-model", "level", "--params", LEVEL9, "--methods",
                 "factor_graph", "--quiet", "--save-calibration", str(cal)]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(ship["A"] + BASE + ["--previous", str(cal)]) == 2
    err = capsys.readouterr().err
    assert "no label in common" in err and "--prior-instrument" in err
    js = tmp_path / "p.json"
    assert main(ship["A"] + BASE + ["--previous", str(cal), "--prior-instrument", "T1",
                                    "--json", str(js)]) == 0  # fmt: skip
    terms = json.loads(js.read_text())["previous"]["terms"]
    assert terms["c@T1"]["verdict"] in ("unchanged", "changed")
    assert terms["c@T2"]["verdict"] == "not compared"


def test_tpoint_files_of_south_based_indat_runs_keep_their_azimuth_origin(tmp_path):
    """Two TPOINT runs (the same south-based INDAT file twice, --azimuth-zero south) solved
    jointly: the model file has the single run's TPOINT coefficients (the joint values equal
    the single solve's), in the south-based file's own signs."""
    import shutil
    from pathlib import Path

    src = Path(__file__).parent / "data" / "k_and_e.dat"
    a, b = tmp_path / "a.dat", tmp_path / "b.dat"
    shutil.copy(src, a)
    shutil.copy(src, b)
    opts = ["--azimuth-zero", "south", "--params", "tilt_bow,tilt_stbd,c,b,g,h", "--robust",
            "none", "--quiet", "--methods", "factor_graph"]  # fmt: skip
    assert main([str(a)] + opts + ["--tpoint-model", str(tmp_path / "one.mod")]) == 0
    assert main([str(a), str(b)] + opts + ["--tpoint-model", str(tmp_path / "two.mod")]) == 0
    one = {t.tpoint: t.value_arcsec for t in read_model(str(tmp_path / "one.mod")).terms}
    two = {t.tpoint: t.value_arcsec for t in read_model(str(tmp_path / "two.mod")).terms}
    assert set(two) == set(one) and len(one) >= 5
    for name, value in one.items():
        assert two[name] == pytest.approx(value, abs=1e-3), name


def test_joint_calibration_of_south_based_runs_records_the_origin(tmp_path, capsys):
    """A joint run on two south-based INDAT files: the calibration file records the azimuth
    origin (top-level `azimuth_zero`, and per session), and its --tpoint-model writes the run's
    own model file byte for byte; a file without the top-level key (written before it) takes
    the sessions' origin; sessions of both origins are refused in one line."""
    import shutil
    from pathlib import Path

    src = Path(__file__).parent / "data" / "k_and_e.dat"
    a, b = tmp_path / "a.dat", tmp_path / "b.dat"
    shutil.copy(src, a)
    shutil.copy(src, b)
    cal = tmp_path / "cal.json"
    assert main([str(a), str(b), "--azimuth-zero", "south", "--params",
                 "tilt_bow,tilt_stbd,c,b,g,h", "--robust", "none", "--quiet", "--methods",
                 "factor_graph", "--tpoint-model", str(tmp_path / "run.mod"),
                 "--save-calibration", str(cal)]) == 0  # fmt: skip
    obj = json.loads(cal.read_text())
    assert obj["azimuth_zero"] == "south"
    assert [e["azimuth_zero"] for e in obj["sessions"]] == ["south", "south"]
    live = (tmp_path / "run.mod").read_text()
    assert "IA      +1209." in live  # TPOINT's sign of the south-based file
    assert calibration.main([str(cal), "--tpoint-model", str(tmp_path / "again.mod")]) == 0
    assert (tmp_path / "again.mod").read_text() == live
    old = {k: v for k, v in obj.items() if k != "azimuth_zero"}
    (tmp_path / "old.json").write_text(json.dumps(old))
    assert calibration.main([str(tmp_path / "old.json"), "--tpoint-model",
                             str(tmp_path / "old.mod")]) == 0  # fmt: skip
    assert (tmp_path / "old.mod").read_text() == live
    old["sessions"][1]["azimuth_zero"] = "north"
    (tmp_path / "mixed.json").write_text(json.dumps(old))
    capsys.readouterr()
    assert calibration.main([str(tmp_path / "mixed.json"), "--tpoint-model",
                             str(tmp_path / "mixed.mod")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "both azimuth origins" in err[0]
    assert not (tmp_path / "mixed.mod").exists()


def _mutations(obj, rng, n):
    """n seeded mutations of a JSON object: a key deleted or a value made null, text, -1, [],
    or 1e300 (the fuzz cases that found seven crashes on hand-edited joint files)."""
    import copy

    def paths(o, pre=()):
        if isinstance(o, dict):
            for k, v in o.items():
                yield pre + (k,)
                yield from paths(v, pre + (k,))
        elif isinstance(o, list) and o:
            yield pre + (0,)
            yield from paths(o[0], pre + (0,))

    every = list(paths(obj))
    for _ in range(n):
        c = copy.deepcopy(obj)
        p = every[rng.integers(len(every))]
        parent = c
        for k in p[:-1]:
            parent = parent[k]
        op = ["del", None, "x", -1, [], 1e300][rng.integers(6)]
        if op == "del":
            del parent[p[-1]]
        else:
            parent[p[-1]] = op
        yield p, c


def test_hand_edited_joint_files_never_crash_apply_history_or_the_tpoint_writer(
    ship, tmp_path, capsys
):
    rng = np.random.default_rng(14)
    base = json.loads(ship["cal"].read_text())
    bad = tmp_path / "m.json"
    for n, (p, c) in enumerate(_mutations(base, rng, 90)):
        bad.write_text(json.dumps(c))
        capsys.readouterr()
        if n % 3 == 0:
            rc = apply.main([str(bad), ship["A"][1], "--session", "2", "--quiet",
                             "--out", str(tmp_path / "o.csv")])  # fmt: skip
        elif n % 3 == 1:
            rc = history.main([str(ship["cal"]), str(bad)])
        else:
            rc = calibration.main([str(bad), "--tpoint-model", str(tmp_path / "x.mod")])
        err = capsys.readouterr().err.strip()
        assert rc in (0, 2), (p, err)
        assert rc == 0 or len(err.splitlines()) == 1, (p, err)


def test_every_key_of_a_joint_calibration_and_its_json_blocks_is_documented(ship, tmp_path):
    """The joint calibration file's keys (top level, joint block, sessions, params records,
    session_tracks) and the joint JSON's prior_from / previous blocks are named in the docs."""
    from pathlib import Path

    docs = Path(__file__).resolve().parent.parent / "docs"
    text = "".join((docs / f).read_text() for f in ("calibrations.md", "compare.md", "joint.md"))
    walk = ["--random-walk", "eps_n=0.2", "--knot-s", "10"]
    cal = tmp_path / "rw.json"
    assert main(ship["A"] + BASE + walk + ["--save-calibration", str(cal)]) == 0
    c = json.loads(cal.read_text())
    keys = set(c) | set(c["joint"]) | set(c["sessions"][0]) | set(c["session_tracks"][0])
    keys |= set(c["params"]["eps_n#1"]) | set(c["sessions"][0]["by_instrument"]["T1"])
    js = tmp_path / "b.json"
    assert main(ship["B"] + BASE + ["--prior-from", str(ship["cal"]), "--previous",
                                    str(ship["cal"]), "--json", str(js)]) == 0  # fmt: skip
    obj = json.loads(js.read_text())
    keys |= set(obj["prior_from"]) | set(obj["previous"])
    keys |= set(next(iter(obj["previous"]["terms"].values())))
    missing = sorted(k for k in keys if f"`{k}`" not in text)
    assert missing == []


def test_joint_calibration_records_the_hash_of_the_bytes_read(ship, tmp_path, monkeypatch):
    """Issue 25: each session's SHA-256 was computed at save time; one appended to during
    the run was recorded with the old row count and the new hash. Now: the bytes read."""
    import hashlib
    import io
    import shutil

    from inscal_fg import session as session_module

    paths = [str(shutil.copy(p, tmp_path / os.path.basename(p))) for p in ship["A"]]
    before = {p: open(p, "rb").read() for p in paths}
    real = session_module.read_session

    def read_then_append(path, *a, **k):
        s = real(path, *a, **k)
        with open(path, "ab") as f:
            f.write(before[str(path)].splitlines(keepends=True)[-1])
        return s

    monkeypatch.setattr(session_module, "read_session", read_then_append)
    cal_path = tmp_path / "grown.json"
    assert main([str(p) for p in paths] + BASE + ["--save-calibration", str(cal_path)]) == 0
    cal = json.loads(cal_path.read_text())
    for p, e in zip(paths, cal["sessions"], strict=True):
        assert open(p, "rb").read() != before[p]
        assert e["sha256"] == hashlib.sha256(before[p]).hexdigest()
        assert e["rows"] == len(pd.read_csv(io.StringIO(before[p].decode())))
    assert calibration.load(cal_path)["sessions"] == cal["sessions"]
