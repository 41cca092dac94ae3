"""Calibrations over time: ``--prior-from`` against the joint solve of both sessions,
``--previous`` flagging a known change, the calibration file's schema, the TPOINT model file.

Independent references: the joint factor-graph solve of the two sessions concatenated (what a
previous calibration used as the prior must reproduce), the simulator's truth (which term was
changed), and a parser of TPOINT's model file layout written here from its description.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from inscal_fg import apply, calibration, compare
from inscal_fg.errors import InputError
from inscal_fg.simulate import preset, simulate, write_session

N = 1500


def _session(d: Path, name: str, seed: int, day: int, **params: float) -> Path:
    base = dict(preset("cruise", ins_model="level").params_arcsec)
    base.update(params)
    sc = preset(
        "cruise",
        ins_model="level",
        n=N,
        utc_start=f"2026-03-{20 + day:02d}T19:30:00",
        params_arcsec=base,
        drift_arcsec_per_sqrt_s={},  # constant terms: the preset's INS drift would change them
    )
    table, truth = simulate(sc, seed)
    path = d / f"{name}.csv"
    write_session(table, truth, str(path))
    return path


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    a = _session(d, "A", 11, 0)
    b = _session(d, "B", 12, 1)
    c = _session(d, "C", 13, 2, tilt_bow=preset("cruise").params_arcsec["tilt_bow"] + 1.2)
    ab = d / "AB.csv"
    ta, tb = pd.read_csv(a), pd.read_csv(b)
    tb["t_s"] = tb["t_s"] + ta["t_s"].max() + 86400.0  # the second night, a day later
    pd.concat([ta, tb]).to_csv(ab, index=False)
    cal_a = d / "calA.json"
    assert run(a, "--save-calibration", str(cal_a)) == 0
    return {"dir": d, "A": a, "B": b, "C": c, "AB": ab, "calA": cal_a}


def run(session: Path, *opts: str) -> int:
    return compare.main(
        [str(session), "--ins-model", "level", "--methods", "factor_graph", "--quiet", *opts]
    )


def fg(session: Path, out: Path, *opts: str) -> dict:
    assert run(session, "--json", str(out), *opts) == 0
    return json.loads(out.read_text())


def test_prior_from_equals_the_joint_solve_of_both_sessions(sessions):
    d = sessions["dir"]
    with_prior = fg(sessions["B"], d / "b.json", "--prior-from", str(sessions["calA"]))
    joint = fg(sessions["AB"], d / "ab.json")
    alone = fg(sessions["B"], d / "b_alone.json")
    p = with_prior["estimators"]["factor_graph"]["params"]
    q = joint["estimators"]["factor_graph"]["params"]
    r = alone["estimators"]["factor_graph"]["params"]
    for name in q:
        assert p[name]["sigma"] == pytest.approx(q[name]["sigma"], rel=0.05), name
        # the prior really acted: B alone is clearly less certain
        assert r[name]["sigma"] > 1.25 * q[name]["sigma"], name
        assert abs(p[name]["value"] - q[name]["value"]) < 0.2 * q[name]["sigma"], name
    block = with_prior["prior_from"]
    assert block["inflate"] == 1.0 and block["params"] == list(q)


def test_prior_inflate_weakens_the_prior(sessions):
    d = sessions["dir"]
    cal = str(sessions["calA"])
    s1 = fg(sessions["B"], d / "k1.json", "--prior-from", cal)["estimators"]["factor_graph"]
    s3 = fg(sessions["B"], d / "k3.json", "--prior-from", cal, "--prior-inflate", "3")
    s0 = fg(sessions["B"], d / "k0.json")["estimators"]["factor_graph"]
    for name, e in s3["estimators"]["factor_graph"]["params"].items():
        lo, hi = s1["params"][name]["sigma"], s0["params"][name]["sigma"]
        assert lo < e["sigma"] < hi, name


def test_previous_flags_exactly_the_changed_term(sessions, capsys):
    d = sessions["dir"]
    obj = fg(sessions["C"], d / "c.json", "--previous", str(sessions["calA"]))
    prev = obj["previous"]
    assert prev["changed"] == ["tilt_bow"]
    row = prev["terms"]["tilt_bow"]
    assert row["difference"] == pytest.approx(row["new"] - row["previous"])
    assert row["z"] == pytest.approx(row["difference"] / row["sigma_difference"])
    assert row["z"] > 3
    # the unchanged session B: nothing flagged
    obj_b = fg(sessions["B"], d / "b2.json", "--previous", str(sessions["calA"]))
    assert obj_b["previous"]["changed"] == []
    verdicts = {r["verdict"] for r in obj_b["previous"]["terms"].values()}
    assert verdicts == {"unchanged"}
    # the table shows it too
    capsys.readouterr()
    assert compare.main([str(sessions["C"]), "--ins-model", "level", "--methods",
                         "factor_graph", "--previous", str(sessions["calA"])]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "against the previous calibration" in out and "changed: tilt_bow" in out


def test_previous_difference_sigma_when_the_same_file_is_the_prior():
    prev = {
        "ins_model": "euler",
        "params_order": ["g", "h"],
        "params": {
            "g": {"value": 10.0, "sigma": 2.0, "determined": True},
            "h": {"value": 5.0, "sigma": 1.0, "determined": False},
        },
    }
    new = {
        "g": {"value": 11.0, "sigma": 1.0, "determined": True},
        "h": {"value": 5.0, "sigma": 0.5, "determined": True},
        "c": {"value": 0.0, "sigma": 0.5, "determined": True},
    }
    ind = calibration.compare_terms(new, "euler", prev)["terms"]
    assert ind["g"]["sigma_difference"] == pytest.approx(np.sqrt(5.0))
    upd = calibration.compare_terms(new, "euler", prev, prior_inflate=1.0)["terms"]
    assert upd["g"]["sigma_difference"] == pytest.approx(np.sqrt(3.0))
    assert ind["h"]["verdict"] == "not compared" and "undetermined" in ind["h"]["reason"]
    assert ind["c"]["reason"] == "not in the previous"


def test_calibration_file_schema_and_refusals(sessions, tmp_path):
    cal = json.loads(sessions["calA"].read_text())
    assert cal["version"] == apply.CALIBRATION_VERSION == 2
    assert cal["model"] == {"ins_model": "level", "params": cal["params_order"]}
    assert cal["sessions"][0]["sha256"] == cal["source"]["sha256"]
    assert cal["sessions"][0]["rows"] == cal["source"]["rows"]
    assert cal["span"]["utc_start"].startswith("2026-03-20T19:30")
    W = np.array(cal["information_per_arcsec2"])
    C = np.array(cal["covariance_arcsec2"])
    np.testing.assert_allclose(W @ C, np.eye(len(C)), atol=1e-6)  # all determined here

    def variant(name: str, **changes) -> Path:
        obj = json.loads(json.dumps(cal))
        for k, v in changes.items():
            if v is None:
                obj.pop(k)
            else:
                obj[k] = v
        p = tmp_path / name
        p.write_text(json.dumps(obj))
        return p

    with pytest.raises(InputError, match="schema version 3"):
        apply.load_calibration(variant("v3.json", version=3))
    with pytest.raises(InputError, match="not an inscal_fg calibration"):
        apply.load_calibration(variant("other.json", format="tpoint"))
    with pytest.raises(InputError, match="disagrees"):
        apply.load_calibration(
            variant("mix.json", model={"ins_model": "euler", "params": cal["params_order"]})
        )
    with pytest.raises(InputError, match="not one this version knows"):
        apply.load_calibration(variant("bad.json", ins_model="quaternion", model=None))
    # a version-1 file (no model/sessions/span/information) is still read
    v1 = variant(
        "v1.json", version=1, model=None, sessions=None, span=None, information_per_arcsec2=None
    )
    model, x, cov, _, raw = apply.load_calibration(v1)
    assert model.ins_model == "level" and raw["version"] == 1
    W1, how = calibration.information(raw)
    np.testing.assert_allclose(W1, W, rtol=1e-6, atol=1e-9 * np.abs(W).max())
    assert "inverse covariance" in how
    # apply's command line: one line, exit 2
    track = tmp_path / "track.csv"
    pd.read_csv(sessions["A"]).head(5).to_csv(track, index=False)
    assert apply.main([str(variant("v3b.json", version=3)), str(track), "--out",
                       str(tmp_path / "o.csv")]) == 2  # fmt: skip


def _parse_tpoint_model(text: str) -> dict[str, tuple[float, float]]:
    """TPOINT's model file: caption, a method/observations/sky-RMS line, term lines
    (2 flag characters, the name, value, sigma), END."""
    lines = text.splitlines()
    assert len(lines[0]) <= 80
    method, nobs, sky, refr_a, refr_b = lines[1][0], *lines[1][1:].split()
    assert method.isalpha() and int(nobs) > 0 and float(sky) > 0
    assert float(refr_a) == float(refr_b) == 0.0
    out = {}
    for line in lines[2:]:
        if line.startswith("END"):
            return out
        name, value, sigma = line[2:].split()
        out[name] = (float(value), float(sigma))
    raise AssertionError("no END line")


def test_tpoint_model_file_signs_and_left_out_terms(tmp_path):
    cal = {
        "ins_model": "euler",
        "params_order": ["droll", "tilt_stbd", "tilt_bow", "g", "h", "c"],
        "params": {
            "droll": {"value": 3.0, "sigma": 1.0, "determined": True},
            "tilt_stbd": {"value": -15.0, "sigma": 0.5, "determined": True},
            "tilt_bow": {"value": 20.0, "sigma": 0.5, "determined": True},
            "g": {"value": 30.0, "sigma": 2.0, "determined": True},
            "h": {"value": -12.0, "sigma": 0.1, "determined": True},
            "c": {"value": 8.0, "sigma": None, "determined": False},
        },
        "source": {"rows": 100},
        "rms_arcsec": 1.0,
    }
    text, left_out = calibration.tpoint_model_text(cal)
    terms = _parse_tpoint_model(text)
    assert terms == {
        "IA": (30.0, 2.0),
        "IE": (12.0, 0.1),  # IE = -h
        "AN": (20.0, 0.5),
        "AW": (15.0, 0.5),  # AW = -tilt_stbd
    }
    assert sorted(left_out) == ["c", "droll"]  # an INS term and an undetermined one


def test_compare_writes_the_tpoint_model(sessions, tmp_path, capsys):
    out = tmp_path / "m.mod"
    assert run(sessions["A"], "--tpoint-model", str(out)) == 0
    terms = _parse_tpoint_model(out.read_text())
    assert set(terms) == {"IA", "IE", "CA", "NPAE", "AN", "AW"}
    assert "left out eps_n eps_e eps_d" in capsys.readouterr().err


def test_bad_over_time_options(sessions, tmp_path, capsys):
    a = sessions["A"]
    assert run(a, "--prior-inflate", "2") == 2
    assert run(a, "--change-threshold", "2") == 2
    assert run(a, "--prior-from", str(sessions["calA"]), "--prior-inflate", "0") == 2
    assert run(a, "--prior-from", str(tmp_path / "missing.json")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("error: ") for line in err)


def test_documentation_names_every_key_of_the_new_blocks(sessions):
    d = sessions["dir"]
    cal = str(sessions["calA"])
    obj = fg(sessions["B"], d / "doc.json", "--prior-from", cal, "--previous", cal)
    assert obj["previous"]["difference_sigma"] == "prior_update"
    keys = set(obj["prior_from"]) | set(obj["previous"])
    keys |= set(next(iter(obj["previous"]["terms"].values())))
    text = (Path(__file__).resolve().parents[1] / "docs" / "compare.md").read_text()
    assert [k for k in sorted(keys | {"prior_from", "previous"}) if f"`{k}`" not in text] == []
    saved = json.loads(sessions["calA"].read_text())
    assert [k for k in sorted(saved) if f"`{k}`" not in text] == []
    cal_doc = (Path(__file__).resolve().parents[1] / "docs" / "calibrations.md").read_text()
    block = saved["tpoint_model"]  # the calibration file's block for its TPOINT model file
    assert [k for k in sorted(block) if f"`{k}`" not in cal_doc] == []
