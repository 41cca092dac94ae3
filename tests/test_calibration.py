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
from inscal_fg.errors import InputError
from inscal_fg.simulate import preset, simulate, write_session

from inscal_fg import apply, calibration, compare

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


# --------------------------------------------------------------------------------------------
# The one strict reader (issue 25): types, ranges, finite numbers, known names
# --------------------------------------------------------------------------------------------
def _small_calibration() -> dict:
    """A valid single-session calibration object, built without a solve."""
    from inscal_fg.frames import ARCSEC, Model
    from inscal_fg.results import Estimate

    model = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "c", "g"))
    cov = np.diag([4.0, 4.0, 9.0, 1.0, 2.0, 3.0]) * ARCSEC**2
    cov[4, 5] = cov[5, 4] = 0.5 * ARCSEC**2
    est = Estimate(
        method="factor_graph", model=model, x=np.arange(6.0) * ARCSEC, cov=cov,
        rms_arcsec=1.0, s0=1.1, info={"information_rad": np.linalg.inv(cov)},
    )  # fmt: skip
    cal = apply.calibration_dict(est, None, 10)
    json.dumps(cal, allow_nan=False)  # plain JSON
    return cal


MARK = "@@LITERAL@@"


def _write(tmp_path: Path, cal: dict, literal: str | None = None, name: str = "bad.json") -> Path:
    """The calibration as JSON; ``literal`` replaces the string MARK as raw JSON text (a NaN,
    1e400, a 5,000-digit integer)."""
    text = json.dumps(cal, indent=1)
    if literal is not None:
        assert text.count(f'"{MARK}"') == 1
        text = text.replace(f'"{MARK}"', literal)
    p = tmp_path / name
    p.write_text(text)
    return p


def _set(path: str, value):
    """An edit of the calibration object setting the key at ``path`` (``a.b[2].c``)."""
    import re

    parts = [int(p) if p.isdigit() else p for p in re.findall(r"[^.\[\]]+", path)]

    def edit(cal: dict) -> None:
        obj = cal
        for p in parts[:-1]:
            obj = obj[p]
        obj[parts[-1]] = value

    return edit


HOSTILE = [
    # (edit of the object, raw literal for MARK or None, key named, words of the message)
    (_set("fixed", {"HXXX": 1.0}), None, "fixed.HXXX", "HXXX"),
    (_set("fixed", {"nonsense": 1.0}), None, "fixed.nonsense", "unknown term"),
    (_set("fixed", {"g": 1.0}), None, "fixed.g", "both fixed and estimated"),
    (_set("fixed", {"h": "2"}), None, "fixed.h", "is not a number"),
    (_set("extra", MARK), "[" * 100_000, None, "nested deeper than"),
    (_set("extra", MARK), "[" * 40 + "]" * 40, "extra", "nested deeper than 16"),
    (_set("s0", MARK), "1" * 5000, "s0", "integer literal of 5000 digits"),
    (_set("source.rows", MARK), "9" * 5000, "source.rows", "integer literal"),
    (_set("covariance_arcsec2", MARK), "1e400", "covariance_arcsec2", "not finite"),
    (_set("params.g.value", MARK), "NaN", "params.g.value", "not finite"),
    (_set("params.c.sigma", MARK), "-Infinity", "params.c.sigma", "not finite"),
    (_set("params.g.value", "12"), None, "params.g.value", '"12" is not a number'),
    (_set("params.g.value", True), None, "params.g.value", "true is not a number"),
    (_set("params.g.determined", "yes"), None, "params.g.determined", "not true or false"),
    (_set("params.g.sigma", -1.0), None, "params.g.sigma", "not >= 0"),
    (_set("params.g.sigma", 1e7), None, "params.g.sigma", "beyond"),
    (_set("params.g.sigma", 0.0), None, "params.g.sigma", "0 for a determined term"),
    (_set("params.g.sigma", 1e-200), None, "params.g.sigma", "below 1e-30, for a determined"),
    (_set("version", True), None, "version", "true is not a schema version"),
    (_set("version", 2.0), None, "version", "2.0 is not a schema version"),
    (_set("version", "2"), None, "version", "is not a schema version"),
    (_set("s0", "x"), None, "s0", '"x" is not a number'),
    (_set("s0", -1), None, "s0", "-1 is not > 0"),
    (_set("s0", 0), None, "s0", "0 is not > 0"),
    (_set("rms_arcsec", False), None, "rms_arcsec", "not a number"),
    (_set("covariance_arcsec2[4][4]", 1e300), None, "covariance_arcsec2[4][4]", "beyond"),
    (_set("covariance_arcsec2[4][5]", 0.9), None, "covariance_arcsec2", "not symmetric"),
    (_set("covariance_arcsec2[2]", [1.0, 2.0]), None, "covariance_arcsec2[2]", "malformed"),
    (_set("covariance_arcsec2[1][1]", "4"), None, "covariance_arcsec2[1][1]", "not a number"),
    (_set("information_per_arcsec2[0][0]", 1e300), None, "information_per_arcsec2", "beyond"),
    (
        _set("params_order", ["eps_n", "eps_e", "eps_d", "tilt_bow", "c", "HXXX"]),
        None,
        "params_order",
        "HXXX",
    ),  # fmt: skip
    (_set("params.extra_term", {"value": 1.0}), None, "params.extra_term", "not in params_order"),
    (_set("units.params", "deg"), None, "units.params", "not one of arcsec"),
    (_set("source.sha256", "abc"), None, "source.sha256", "not a SHA-256"),
    (_set("sessions", {"a": 1}), None, "sessions", "not a list"),
    (_set("span.utc_start", 20260320), None, "span.utc_start", "not a UTC time"),
    (_set("notes", [1, 2]), None, "notes[0]", "not a text"),
    (_set("tpoint_model", {"n_used": 1.5}), None, "tpoint_model.n_used", "not a whole number"),
    (_set("ins_model", "quaternion"), None, "ins_model", "not one this version knows"),
]


@pytest.mark.parametrize("edit, literal, key, says", HOSTILE)
def test_the_strict_reader_refuses_each_hostile_file_in_one_line(
    tmp_path, edit, literal, key, says
):
    """Issue 25: deep nesting, a 5,000-digit integer and 1e400 gave exit 1 in every reader;
    a fixed unknown term gave exit 1 in apply and was accepted elsewhere; wrong types were
    coerced (``"12"``, true, a version of true or 2.0, an s0 of "x" or -1) and a covariance of
    1e300 accepted. Now: one line naming the file and the key, an InputError (exit 2)."""
    cal = _small_calibration()
    edit(cal)
    path = _write(tmp_path, cal, literal)
    with pytest.raises(InputError) as info:
        calibration.load(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(path)), msg
    assert says in msg, msg
    if key is not None:
        assert msg.startswith(f"{path}:{key}"), msg
    with pytest.raises(InputError):  # apply's reader is the same one
        apply.load_calibration(path)


def test_the_strict_reader_reads_what_the_writer_writes(tmp_path):
    cal = _small_calibration()
    cal["fixed"] = {"b": 2.5, "HASA2": -1.0, "droll": 3.0}  # a term, a harmonic, an INS term
    path = _write(tmp_path, cal, name="ok.json")
    assert calibration.load(path) == json.loads(path.read_text())
    model, x, cov, fixed, _ = apply.load_calibration(path)
    assert model.params == tuple(cal["params_order"]) and set(fixed) == {"b", "HASA2", "droll"}
    # an undetermined term may have a sigma of 0 or null: it is not used as a value
    cal["params"]["g"].update(determined=False, sigma=None)
    calibration.load(_write(tmp_path, cal, name="und.json"))


def test_every_reader_of_a_calibration_refuses_hostile_files_with_exit_2(
    sessions, tmp_path, capsys
):
    """apply, compare --previous, compare --prior-from and history: the same strict reader,
    the same one line and exit 2 (before: exit 1 for deep nesting, a 5,000-digit integer and
    1e400 in all four; an unknown fixed term exit 1 in apply and accepted by the others)."""
    from inscal_fg import history

    track = tmp_path / "track.csv"
    pd.read_csv(sessions["A"]).head(5).to_csv(track, index=False)
    good = str(sessions["calA"])
    base = json.loads(sessions["calA"].read_text())
    cases = {
        "fixed.HXXX": (_set("fixed", {"HXXX": 1.0}), None),
        "nested": (_set("extra", MARK), "[" * 100_000),
        "s0": (_set("s0", MARK), "7" * 5000),
        "covariance_arcsec2": (_set("covariance_arcsec2", MARK), "1e400"),
        "covariance_arcsec2[0][0]": (_set("covariance_arcsec2[0][0]", 1e300), None),
    }
    for key, (edit, literal) in cases.items():
        cal = json.loads(json.dumps(base))
        edit(cal)
        bad = str(_write(tmp_path, cal, literal))
        for command in (
            lambda b: apply.main([b, str(track), "--out", str(tmp_path / "o.csv")]),
            lambda b: run(sessions["A"], "--previous", b),
            lambda b: run(sessions["A"], "--prior-from", b),
            lambda b: history.main([good, b, "--quiet"]),
            lambda b: calibration.main([b]),
        ):
            capsys.readouterr()
            rc = command(bad)
            err = capsys.readouterr().err.strip().splitlines()
            assert rc == 2 and len(err) == 1, (key, rc, err)
            assert err[0].startswith(f"error: {bad}:") and (key == "nested" or key in err[0])
        assert not (tmp_path / "o.csv").exists()


def test_previous_table_keeps_its_columns_apart_for_any_value():
    """Issue 25: a large z ran into the sigma column (``0.1313509.3``). Every column is as
    wide as its widest cell and separated by a space; each row splits into its numbers."""
    new = {
        "g": {"value": 1800.0, "sigma": 0.09, "determined": True},
        "c": {"value": 1.0, "sigma": 0.5, "determined": True},
        "tilt_stbd@T1": {"value": -123456.78, "sigma": 0.1, "determined": True},
    }
    prev = {
        "ins_model": "level",
        "params_order": ["g", "c", "tilt_stbd@T1"],
        "params": {"g": {"value": 0.0, "sigma": 0.1}, "c": {"value": 1.2, "sigma": 0.4},
                   "tilt_stbd@T1": {"value": 12345.6, "sigma": 0.05}},
    }  # fmt: skip
    block = calibration.compare_terms(new, "level", prev, file="prev.json")
    z = block["terms"]["g"]["z"]
    assert z > 1e4
    text = calibration.format_previous(block)
    rows = {line.split()[0]: line.split() for line in text.splitlines()[2:-1]}
    for name, r in block["terms"].items():
        fields = rows[name]
        got = [float(v) for v in fields[1:6]]
        want = [r["new"], r["previous"], r["difference"], r["sigma_difference"], r["z"]]
        np.testing.assert_allclose(got, want, rtol=1e-3, atol=0.05)
        assert fields[6] == r["verdict"]
    # the ordinary table is as it was: the header's columns at their usual places
    one = {**prev, "params_order": ["c"], "params": {"c": prev["params"]["c"]}}
    small = calibration.compare_terms({"c": new["c"]}, "level", one)
    assert calibration.format_previous(small).splitlines()[1] == (
        "  parameter        new  previous  new-prev   sigma      z  verdict"
    )


def test_the_saved_hash_is_of_the_bytes_read_not_of_the_file_at_save_time(tmp_path, monkeypatch):
    """Issue 25: the SHA-256 was computed at save time; a session appended to during the run
    was recorded with the old row count and the new hash. Now it is the hash of the bytes the
    sightings were read from (the session carries it)."""
    import hashlib

    from inscal_fg import session as session_module

    path = _session(tmp_path, "grow", 21, 0)
    before = path.read_bytes()
    rows_before = len(pd.read_csv(path))
    real = session_module.read_session

    def read_then_append(*a, **k):
        s = real(*a, **k)
        with open(path, "ab") as f:  # the logger goes on writing while the solve runs
            f.write(before.splitlines(keepends=True)[-1])
        return s

    monkeypatch.setattr(session_module, "read_session", read_then_append)
    out = tmp_path / "grow.json"
    assert run(path, "--save-calibration", str(out)) == 0
    cal = json.loads(out.read_text())
    assert path.read_bytes() != before  # the file did change during the run
    want = hashlib.sha256(before).hexdigest()
    assert cal["source"]["sha256"] == want and cal["sessions"][0]["sha256"] == want
    assert cal["source"]["rows"] == rows_before == cal["sessions"][0]["rows"]


def test_the_documented_bounds_of_the_strict_reader_are_its_own():
    """docs/calibrations.md states the reader's bounds; they are the constants it uses."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "calibrations.md").read_text()
    doc = " ".join(doc.split())
    assert calibration.MAX_JSON_DEPTH == 16 and "at most 16 levels deep" in doc
    assert calibration.MAX_INT_DIGITS == 18 and "at most 18 digits" in doc
    assert calibration.MAX_SIGMA_ARCSEC == 648_000 and "at most 648,000 arcsec (180 deg)" in doc
    assert calibration.MAX_VARIANCE_ARCSEC2 == (3600 * 180) ** 2
    assert "`(3600 * 180)^2 = 4.2e11` arcsec^2" in doc
    assert calibration.MAX_INFORMATION_PER_ARCSEC2 == pytest.approx(1e60, rel=1e-12)
    assert "above 1e60 arcsec^-2" in doc
    assert calibration.MIN_SIGMA_ARCSEC == 1e-30 and "below 1e-30 arcsec" in doc
    from inscal_fg.limits import PARAM_ARCSEC

    assert PARAM_ARCSEC == 36_000 and "within +-36,000 arcsec" in doc


def test_the_saved_hash_of_a_tpoint_session_is_of_the_bytes_read(tmp_path, monkeypatch):
    """Issue 25, the TPOINT half: an INDAT session was still hashed when the calibration was
    saved; it is now hashed as it is read (tpoint._read_lines), like a session CSV."""
    import hashlib
    import shutil

    from inscal_fg import tpoint

    path = tmp_path / "k_and_e.dat"
    shutil.copy(Path(__file__).resolve().parent / "data" / "k_and_e.dat", path)
    before = path.read_bytes()
    real = tpoint._read_indat

    def read_then_append(*a, **k):
        out = real(*a, **k)
        with open(path, "ab") as f:  # the file changes while the run goes on
            f.write(b"! appended during the run\n")
        return out

    monkeypatch.setattr(tpoint, "_read_indat", read_then_append)
    out = tmp_path / "k.json"
    argv = [str(path), "--methods", "factor_graph", "--quiet", "--save-calibration", str(out)]
    assert compare.main(argv) == 0
    cal = json.loads(out.read_text())
    assert path.read_bytes() != before
    want = hashlib.sha256(before).hexdigest()
    assert cal["source"]["sha256"] == want and cal["sessions"][0]["sha256"] == want


@pytest.fixture(scope="module")
def drifting(tmp_path_factory):
    """A previous calibration from a session of the ``drift`` preset without its walks, and a
    drifting session of the same ship the next night."""
    d = tmp_path_factory.mktemp("calwalk")
    sc = preset("drift", drift_arcsec_per_sqrt_s={}, utc_start="2026-03-20T19:30:00")
    table, truth = simulate(sc, 1)
    write_session(table, truth, str(d / "A.csv"))
    base = ["--methods", "factor_graph", "--quiet"]
    assert compare.main([str(d / "A.csv"), *base, "--save-calibration", str(d / "calA.json")]) == 0
    table, truth = simulate(preset("drift", utc_start="2026-03-21T19:30:00"), 2)
    write_session(table, truth, str(d / "D.csv"))
    return d


def _walk_run(d: Path, name: str, *opts: str) -> dict:
    out = d / f"{name}.json"
    base = ["--methods", "factor_graph", "--quiet", "--json", str(out)]
    assert compare.main([str(d / "D.csv"), *base, *opts]) == 0
    return json.loads(out.read_text())


def test_prior_from_beside_a_random_walk_leaves_the_walk_free(drifting):
    """--prior-from with --random-walk (refused before): the walking parameter takes no prior
    (the previous value is a constant over another night; a joint run's rule), its information
    marginalized out; the other parameters keep theirs. Made very tight (--prior-inflate 1e-3)
    the prior pins the constants, and the walk's track is then the one with the constants
    pinned by --prior at the same values instead (an independent path: per-parameter priors,
    no joint prior): within 0.01 arcsec at every knot (its sigma: ~0.7)."""
    cal = str(drifting / "calA.json")
    walk = ("--random-walk", "dpitch=0.1")
    tight = _walk_run(drifting, "tight", *walk, "--prior-from", cal, "--prior-inflate", "0.001")
    block = tight["prior_from"]
    assert "dpitch" not in block["params"]
    assert any("no prior carried to dpitch, a random walk" in n for n in block["notes"])
    mean = dict(zip(block["params"], block["mean_arcsec"], strict=True))
    p = tight["parameters"]
    for name in ("dheading", "tilt_bow", "c", "b", "g", "h"):
        assert abs(p[name]["value"] - mean[name]) < 0.01, name
    pinned = [a for n, v in mean.items() for a in ("--prior", f"{n}={v!r}+-0.001")]
    ref = _walk_run(drifting, "pinned", *walk, *pinned)
    got = [k["value"] for k in p["dpitch"]["random_walk"]["series"]]
    want = [k["value"] for k in ref["parameters"]["dpitch"]["random_walk"]["series"]]
    assert len(got) == len(want) > 10
    assert np.max(np.abs(np.subtract(got, want))) < 0.01
    assert p["dpitch"]["sigma"] > 0.3


def test_prior_from_with_random_walk_auto_is_used_not_dropped(drifting):
    """--random-walk auto with --prior-from: the walks found are solved with the prior on the
    parameters that do not walk (before, the smoother dropped the whole prior while the JSON
    said it was used): the same answer as the found walks given explicitly with the prior, and
    not the answer without it."""
    cal = str(drifting / "calA.json")
    auto = _walk_run(drifting, "auto", "--random-walk", "auto", "--prior-from", cal)
    rw = auto["model"]["random_walk"]
    assert rw, "the drift preset's walks are found"
    explicit = [a for k, q in rw.items() for a in ("--random-walk", f"{k}={q!r}")]
    given = _walk_run(
        drifting, "given", *explicit, "--knot-s", repr(auto["model"]["knot_s"]), "--prior-from", cal
    )
    alone = _walk_run(drifting, "alone", *explicit, "--knot-s", repr(auto["model"]["knot_s"]))
    for name, q in auto["parameters"].items():
        if q["value"] is None:
            continue
        assert abs(q["value"] - given["parameters"][name]["value"]) < 1e-6, name
    moved = max(
        abs(q["value"] - alone["parameters"][n]["value"]) / q["sigma"]
        for n, q in auto["parameters"].items()
        if q["value"] is not None
    )
    assert moved > 1.0  # the prior moves some term by more than its sigma
