"""One result, one JSON schema (issue 22): the JSON of a one-session run, a two-instrument run and
a two-night run, each written by the command line, follows inscal_fg/data/result.schema.json;
the keys added to each kind (a joint run's ``estimators.factor_graph``, a single run's
``parameters`` and ``sessions``) carry the numbers the existing keys carry; and a JSON that does
not follow the schema fails the run and the test that produced it."""

from __future__ import annotations

import copy
import importlib.resources
import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pytest
from inscal_fg.report import SchemaViolation, result_schema, validate_result

from inscal_fg import report

ROOT = Path(__file__).resolve().parents[1]
SCHEMA_FILE = ROOT / "inscal_fg" / "data" / "result.schema.json"
COMMON = (
    "inscal_fg_version",
    "command",
    "model",
    "estimators",
    "parameters",
    "sessions",
    "identifiability",
    "checks",
)
"""Top-level keys of every run (the schema's ``required``)."""
LEVEL = ("--ins-model", "level")  # the ship presets' INS model


def _run(*args: str, module: str = "inscal_fg.compare", cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=cwd
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict]:
    """The JSON of a one-session run (a simulated cruise with truth), a two-instrument run (one
    session with an ``instrument`` column) and a two-night run (two sessions of two
    instruments), each from the command line; 200-400 sightings per session."""
    d = tmp_path_factory.mktemp("schema_runs")
    for args in (
        ("--scenario", "cruise", "--n", "400", "--out", "one.csv", "--seed", "5"),
        ("--scenario", "two-instruments", "--n", "200", "--out", "ti.csv", "--seed", "1"),
        ("--scenario", "two-nights", "--n", "200", "--out", "tn.csv", "--seed", "1"),
    ):
        r = _run(*args, module="inscal_fg.simulate", cwd=d)
        assert r.returncode == 0, r.stderr
    out: dict[str, dict] = {}
    for kind, args in {
        "one": ("one.csv",),
        "two_instruments": ("ti-1.csv", *LEVEL),
        "two_nights": ("tn-1.csv", "tn-2.csv", *LEVEL),
    }.items():
        r = _run(*args, "--json", f"{kind}.json", "--quiet", cwd=d)
        assert r.returncode == 0, (kind, r.stderr)
        out[kind] = json.loads((d / f"{kind}.json").read_text())
    out["_dir"] = d  # type: ignore[assignment]
    return out


KINDS = ("one", "two_instruments", "two_nights")


# --------------------------------------------------------------------------------------------
# The schema file
# --------------------------------------------------------------------------------------------
def test_schema_is_draft_2020_12_and_shipped_as_package_data():
    schema = json.loads(SCHEMA_FILE.read_text())
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)
    shipped = importlib.resources.files("inscal_fg") / "data" / "result.schema.json"
    assert json.loads(shipped.read_text()) == schema == result_schema()
    assert tuple(schema["required"]) == COMMON


# --------------------------------------------------------------------------------------------
# The three runs of the issue validate, and share the common keys
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_schema_validates_the_run(runs, kind):
    obj = runs[kind]
    validate_result(obj)  # raises on any violation
    jsonschema.validate(obj, result_schema(), cls=jsonschema.Draft202012Validator)
    assert all(k in obj for k in COMMON)
    if kind == "one":
        assert set(obj["estimators"]) == {"factor_graph", "kalman_paper", "ekf"}
    joint = kind != "one"
    assert ("joint" in obj) is joint and ("session" in obj) is not joint
    n_sessions = 2 if kind == "two_nights" else 1
    assert len(obj["sessions"]) == n_sessions
    assert [s["session"] for s in obj["sessions"]] == list(range(1, n_sessions + 1))
    assert list(obj["parameters"]) == obj["model"]["labels"]
    assert list(obj["estimators"]["factor_graph"]["params"]) == obj["model"]["labels"]


def test_the_kinds_share_the_session_and_estimator_fields(runs):
    """A single run's ``sessions`` entry has the joint entry's fields, and the joint run's
    ``estimators.factor_graph`` the single entry's, but ``rejected_rows`` (a joint run's row
    numbers are per session: ``sessions[].rejected_rows``); its Kalman references the single
    entry's too, and their ``groups``."""
    one, ti, tn = (runs[k] for k in KINDS)
    keys = set(one["sessions"][0])
    assert keys == set(ti["sessions"][0]) == set(tn["sessions"][0]) == set(tn["sessions"][1])
    fg_one = one["estimators"]["factor_graph"]
    for obj in (ti, tn):
        fg = obj["estimators"]["factor_graph"]
        assert set(fg) == set(fg_one) - {"rejected_rows"}
        assert list(obj["estimators"]) == ["factor_graph", "kalman_paper", "ekf"]
        for m in ("kalman_paper", "ekf"):  # per (session, instrument) group: docs/joint.md
            ref = set(obj["estimators"][m])
            assert ref == (set(one["estimators"][m]) - {"rejected_rows"}) | {"groups"}
        for lab in fg["params"]:
            assert set(fg["params"][lab]) == set(next(iter(fg_one["params"].values())))
    rec_keys = {"value", "sigma", "status", "name", "instrument", "session", "truth", "error"}
    rec_keys |= {"sigma_model", "sigma_robust"}  # the model-based and the consider sigma
    for obj in runs["one"], ti, tn:
        for rec in obj["parameters"].values():
            assert {"value", "sigma", "status", "name", "instrument", "session"} <= set(rec)
            assert set(rec) <= rec_keys | {"random_walk"}
    assert set(one["model"]) <= set(tn["model"])


# --------------------------------------------------------------------------------------------
# The added keys carry the existing keys' numbers
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ("two_instruments", "two_nights"))
def test_joint_estimator_entry_is_the_joint_answer(runs, kind):
    obj = runs[kind]
    fg = obj["estimators"]["factor_graph"]
    jn = obj["joint"]
    assert fg["status"] == "ok" and fg["error"] is None and fg["method"] == "factor_graph_joint"
    for lab, rec in obj["parameters"].items():
        p = fg["params"][lab]
        assert (p["value"], p["sigma"], p["status"]) == (rec["value"], rec["sigma"], rec["status"])
        assert p["determined"] is (rec["status"] != "undetermined")
        assert p["sigma"] == obj["identifiability"]["sigma_arcsec"][lab]
    for key in ("s0", "sky_rms_arcsec", "rms_arcsec", "rms_before_arcsec"):
        assert fg[key] == jn[key], key
    assert fg["details"]["dof"] == jn["dof"] and fg["details"]["n_used"] == jn["n_used"]
    assert fg["details"]["noise_level"] == jn["noise_level"]
    assert fg["details"]["warnings"] == jn["warnings"]
    assert jn["n_used"] == jn["n_sightings"]  # nothing rejected here: RMS all = RMS kept
    assert fg["rms_all_arcsec"] == pytest.approx(fg["rms_arcsec"], rel=1e-12)
    assert isinstance(fg["iterations"], int) and fg["iterations"] >= 1
    assert 0 < fg["time_s"] < 600
    assert fg["series"] == {}


@pytest.mark.parametrize("kind", ("two_instruments", "two_nights"))
def test_joint_derived_tilt_of_each_instrument(runs, kind):
    """``derived`` has each instrument's tilt magnitude and azimuth: I = hypot(tilt_bow,
    tilt_stbd), A_c = atan2(tilt_stbd, tilt_bow), the sigma of I by first-order propagation of
    the labels' covariance (rebuilt here from the JSON's correlation and sigmas)."""
    obj = runs[kind]
    fg = obj["estimators"]["factor_graph"]
    ident = obj["identifiability"]
    names = ident["params"]
    sig = np.array([ident["sigma_arcsec"][n] for n in names], dtype=float)
    cov = np.asarray(ident["correlation"], dtype=float) * np.outer(sig, sig)
    assert set(fg["derived"]) == {f"{k}@{i}" for k in ("I", "A_c_deg") for i in ("T1", "T2")}
    for inst in ("T1", "T2"):
        tb = obj["parameters"][f"tilt_bow@{inst}"]
        ts = obj["parameters"][f"tilt_stbd@{inst}"]
        assert tb["status"] != "undetermined" and ts["status"] != "undetermined"
        mag = fg["derived"][f"I@{inst}"]
        az = fg["derived"][f"A_c_deg@{inst}"]
        assert mag["value"] == pytest.approx(np.hypot(tb["value"], ts["value"]), rel=1e-12)
        a_c = np.degrees(np.arctan2(ts["value"], tb["value"])) % 360.0
        assert az["value"] == pytest.approx(a_c, abs=1e-9)
        i, j = names.index(f"tilt_bow@{inst}"), names.index(f"tilt_stbd@{inst}")
        g = np.array([tb["value"], ts["value"]]) / mag["value"]
        s_mag = float(np.sqrt(g @ cov[np.ix_([i, j], [i, j])] @ g))
        assert mag["sigma"] == pytest.approx(s_mag, rel=1e-6)
        assert mag["status"] == az["status"] and mag["determined"] is True


def test_single_sessions_entry_is_the_session_block(runs):
    obj = runs["one"]
    s, block = obj["sessions"][0], obj["session"]
    fg = obj["estimators"]["factor_graph"]
    assert s["session"] == 1 and s["instruments"] == []
    assert s["file"] == block["file"] and s["format"] == block["format"] == "csv"
    assert s["n_sightings"] == block["rows"]
    for key in ("t_start_s", "t_end_s", "span_s", "utc_start", "utc_end", "warnings"):
        assert s[key] == block[key], key
    assert s["truth_file"] == obj["truth"]["file"]
    assert s["rejected_rows"] == fg["rejected_rows"]
    assert s["sky_rms_arcsec"] == fg["sky_rms_arcsec"]
    assert s["n_used"] == fg["details"]["n_used"]
    assert s["parameters"] == obj["parameters"]
    assert obj["model"]["labels"] == obj["model"]["params"]


def test_single_parameters_are_the_factor_graph_params(runs):
    """A single run's ``parameters``: the factor graph's ``params`` in the joint record shape
    (value and sigma null when undetermined, as a joint run writes them), with the truth and the
    error of the ``truth`` block."""
    obj = runs["one"]
    fg = obj["estimators"]["factor_graph"]["params"]
    assert list(obj["parameters"]) == list(fg)
    statuses = set()
    for name, rec in obj["parameters"].items():
        p = fg[name]
        statuses.add(p["status"])
        assert rec["status"] == p["status"] and rec["name"] == name
        assert rec["instrument"] is None and rec["session"] is None
        if p["status"] == "undetermined":
            assert rec["value"] is None and rec["sigma"] is None and "error" not in rec
        else:
            assert (rec["value"], rec["sigma"]) == (p["value"], p["sigma"])
            assert rec["error"] == pytest.approx(obj["truth"]["errors"]["factor_graph"][name])
        assert rec["truth"] == obj["truth"]["reference"][name]
    assert "undetermined" in statuses and "determined" in statuses  # both branches seen


@pytest.mark.parametrize("kind", ("two_instruments", "two_nights"))
def test_joint_sessions_carry_their_span(runs, kind):
    """The span added to a joint run's session entries is each file's own ``t_s`` range."""
    obj = runs[kind]
    for s in obj["sessions"]:
        t = pd.read_csv(runs["_dir"] / s["file"])["t_s"]
        assert s["t_start_s"] == pytest.approx(t.iloc[0], abs=1e-9)
        assert s["t_end_s"] == pytest.approx(t.iloc[-1], abs=1e-9)
        assert s["span_s"] == pytest.approx(t.iloc[-1] - t.iloc[0], abs=1e-9)
        assert s["format"] == "csv" and s["warnings"] == []
        assert s["instruments"] == ["T1", "T2"]


def test_random_walk_of_one_session_in_parameters(runs, tmp_path):
    """A random walk of a single run: its ``parameters`` record carries the factor graph's
    series and says what the value is (the value at the last sighting)."""
    d = runs["_dir"]
    out = tmp_path / "rw.json"
    r = _run(
        "one.csv", "--methods", "factor_graph", "--random-walk", "dheading=0.05",
        "--params", "dpitch,dheading,tilt_bow,tilt_stbd,c,b,g,h",
        "--json", str(out), "--quiet", cwd=d,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    obj = json.loads(out.read_text())
    validate_result(obj)
    rec = obj["parameters"]["dheading"]
    series = obj["estimators"]["factor_graph"]["series"]["dheading"]
    assert rec["random_walk"]["series"] == series and len(series) >= 2
    assert rec["random_walk"]["value_is"] == "the value at the last sighting"
    assert rec["value"] == obj["estimators"]["factor_graph"]["params"]["dheading"]["value"]


# --------------------------------------------------------------------------------------------
# A JSON that does not follow the schema is refused, and fails the test that wrote it
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "break_it, where",
    [
        (lambda o: o.pop("sessions"), "$: 'sessions' is a required property"),
        (lambda o: o.pop("estimators"), "$: 'estimators' is a required property"),
        (lambda o: o["parameters"]["h@T1"].update(value="12"), "$.parameters.h@T1.value"),
        (
            lambda o: o["estimators"]["factor_graph"]["params"]["h@T1"].update(status="maybe"),
            "$.estimators.factor_graph.params.h@T1.status",
        ),  # fmt: skip
        (lambda o: o["sessions"][0].update(n_sightings=-1), "$.sessions[0].n_sightings"),
        (
            lambda o: o["checks"]["items"]["outliers"].pop("message"),
            "$.checks.items.outliers",
        ),  # fmt: skip
        (lambda o: o.update(session={"file": "x"}), "$"),  # joint and session: two kinds at once
    ],
)
def test_a_broken_result_is_refused(runs, break_it, where):
    obj = copy.deepcopy(runs["two_instruments"])
    validate_result(obj)
    break_it(obj)
    with pytest.raises(SchemaViolation, match="result.schema.json") as err:
        validate_result(obj)
    assert where in str(err.value)


def test_the_old_joint_json_is_refused(runs):
    """The joint JSON as it was before this schema (no ``estimators``, sessions without their
    span) does not validate: the added keys are required, not decoration."""
    obj = copy.deepcopy(runs["two_nights"])
    del obj["estimators"]
    for s in obj["sessions"]:
        for key in ("format", "t_start_s", "t_end_s", "span_s", "utc_start", "utc_end"):
            del s[key]
    with pytest.raises(SchemaViolation, match="and .* more"):
        validate_result(obj)


def test_check_result_follows_the_environment(runs, tmp_path, monkeypatch, result_schema_guard):
    broken = {"command": ["x"]}
    monkeypatch.setenv(report.CHECK_SCHEMA_ENV, "0")
    report.check_result(broken)  # off: nothing checked
    monkeypatch.setenv(report.CHECK_SCHEMA_ENV, "1")
    with pytest.raises(SchemaViolation):
        report.check_result(broken)
    log = tmp_path / "violations.log"
    monkeypatch.setenv(report.CHECK_SCHEMA_ENV, str(log))
    with pytest.raises(SchemaViolation):
        report.check_result(broken)
    report.check_result(runs["one"])  # a good one leaves no line
    lines = log.read_text().splitlines()
    assert len(lines) == 1 and "result.schema.json at $" in lines[0]
    assert result_schema_guard.new() == []


def test_a_cli_run_whose_json_breaks_the_schema_exits_1(runs, tmp_path, result_schema_guard):
    """The writer validates under the tests' environment: a run whose result lost ``sessions``
    exits 1 (a defect) with one line naming the schema, writes nothing, and the violation is
    in the tests' log (so the test that caused it fails, see below)."""
    out = tmp_path / "out.json"
    code = textwrap.dedent(
        f"""
        import sys
        from inscal_fg import report
        build = report.build_json
        def broken(comp):
            obj = build(comp)
            del obj["sessions"]
            return obj
        report.build_json = broken
        import inscal_fg.compare as c
        c.build_json = broken
        sys.exit(c.main([{str(runs["_dir"] / "one.csv")!r}, "--methods", "factor_graph",
                         "--json", {str(out)!r}, "--quiet"]))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "result.schema.json at $: 'sessions' is a required property" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists() and not list(tmp_path.iterdir())
    got = result_schema_guard.accept()
    assert len(got) == 1 and "'sessions' is a required property" in got[0]


def test_the_guard_fails_a_test_that_wrote_a_broken_result(tmp_path):
    """tests/conftest.py fails a test during which a result JSON broke the schema, even when
    the test swallowed the error (an error at its teardown; the other test is untouched): run
    pytest on such a test with this conftest."""
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_swallow.py").write_text(
        textwrap.dedent(
            """
            from inscal_fg import report

            def test_swallowed(tmp_path):
                try:
                    report.write_result(tmp_path / "r.json", {"command": ["x"]})
                except Exception:
                    pass

            def test_clean(tmp_path):
                pass
            """
        )
    )
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode == 1, r.stdout + r.stderr  # pytest's "tests failed"
    assert "1 error" in r.stdout, r.stdout  # at the teardown of the test that wrote it
    assert "ERROR test_swallow.py::test_swallowed" in r.stdout
    assert "test_swallow.py::test_clean" not in r.stdout
    assert "does not follow the schema" in r.stdout and "'inscal_fg_version'" in r.stdout
