"""One result builder for every run (issue 22): a single session is the one-group case.

``inscal_fg.result_object.build_result`` writes what both kinds of run have (the per-label
``parameters`` records, ``sessions``, ``model``, ``identifiability``, ``checks``) once; a
single run (``build_json``) and a joint run (``build_joint_json``) only gather their numbers.
These tests hold the two kinds to one shape: the same session seen with and without a
one-instrument ``instrument`` column gives records, sessions entries, model and
identifiability blocks with the same keys; what only one kind writes is the named, documented
set; a joint run's latency record carries ``unit`` as a single run's does; the table's verdict
and failed-check lines are one function for both kinds.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from inscal_fg.result_object import LabelRow, parameter_record  # noqa: E402
from inscal_fg.table import failed_check_lines, format_table, verdict_lines  # noqa: E402
from test_golden import differences, mg  # noqa: E402
from test_one_instrument_same import _plain  # noqa: E402

from inscal_fg import compare, simulate  # noqa: E402

SINGLE_ONLY = {"session", "truth", "tpoint_terms"}
JOINT_ONLY = {"joint"}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The cruise session without and with an ``instrument`` column naming T1 (a joint run)."""
    tmp = tmp_path_factory.mktemp("pair")
    cache: dict = {}
    plain = mg.run_case(mg.CASE_BY_NAME["cruise"], tmp / "plain", cache)
    named = mg.run_case(mg.CASE_BY_NAME["one-instrument"], tmp / "named", cache)
    assert "session" in plain and "joint" in named
    return plain, named


def test_the_two_kinds_write_the_same_keys_but_their_own_blocks(pair):
    plain, named = pair
    assert set(plain) - set(named) <= SINGLE_ONLY
    assert set(named) - set(plain) == JOINT_ONLY
    assert set(named["model"]) - set(plain["model"]) == {"per_session_option", "shared_option"}
    assert set(plain["model"]) <= set(named["model"])
    assert set(plain["identifiability"]) == set(named["identifiability"])
    assert set(plain["sessions"][0]) == set(named["sessions"][0])
    labels = list(_plain(named["parameters"]))  # tilt_bow@T1 -> tilt_bow
    assert list(plain["parameters"]) == labels
    assert list(_plain(named["sessions"][0]["parameters"])) == labels


def test_one_record_per_label_in_both_kinds(pair):
    plain, named = pair
    records = _plain(named["parameters"])
    for label, rec in plain["parameters"].items():
        other = dict(records[label])
        # the joint one-instrument run has no truth file (its CSV is cruise_T1.csv)
        assert set(rec) - {"truth", "error"} == set(other), label
        assert rec["instrument"] is None and other.pop("instrument") in (None, "T1"), label
        kept = {k: rec[k] for k in other}
        assert differences(other, kept, label) == [], label
    for m in ("factor_graph", "kalman_paper", "ekf"):  # the same entry keys, bar the documented
        a, b = set(plain["estimators"][m]), set(named["estimators"][m])
        assert a - b == {"rejected_rows"} and b - a <= {"groups"}, m


def test_parameter_record_is_one_rule():
    und = parameter_record(
        LabelRow("c@T1", 3.0, 1.0, "undetermined", "c", "T1", None, process={"constant": 1}),
        truth=2.0,
    )
    assert und == {
        "value": None,
        "sigma": None,
        "sigma_model": None,
        "sigma_robust": None,
        "status": "undetermined",
        "name": "c",
        "instrument": "T1",
        "session": None,
        "process": {"constant": {"value": None, "sigma": None}},
        "truth": 2.0,
    }
    walk = [{"t_s": 0.0, "value": 1.0, "sigma": 0.5}]
    lat = parameter_record(
        LabelRow("latency#2", 4.0, 0.5, "determined", "latency", None, 2, walk=walk, value_is="x"),
        truth=3.5,
    )
    assert lat["unit"] == "ms" and lat["error"] == 0.5
    assert lat["random_walk"] == {"value_is": "x", "series": walk}
    assert list(lat) == [
        "value",
        "sigma",
        "sigma_model",
        "sigma_robust",
        "status",
        "name",
        "instrument",
        "session",
        "unit",
        "random_walk",
        "truth",
        "error",
    ]


def test_a_joint_latency_label_has_its_unit(tmp_path, monkeypatch):
    """Added with the one builder: a joint run's ``latency`` record says ``unit: ms``, as a
    single run's always did (the value was in ms already). A two-instrument session has one
    INS, so one ``latency`` label (issue 23: a delay per INS and session)."""
    monkeypatch.chdir(tmp_path)
    argv = ["--scenario", "two-instruments", "--n", "150", "--seed", "3", "--out", "ti.csv"]
    assert simulate.main(argv) == 0
    out = tmp_path / "out.json"
    rc = compare.main(
        ["ti-1.csv", "--params", "dpitch,dheading,tilt_bow,c,b,g,h,latency"]
        + ["--methods", "factor_graph", "--json", str(out), "--quiet"]
    )
    assert rc == 0
    params = json.loads(out.read_text())["parameters"]
    lat = {k: v for k, v in params.items() if v["name"] == "latency"}
    assert set(lat) == {"latency"}  # the INS's delay: one per session, not per instrument
    assert all(v["unit"] == "ms" for v in lat.values())
    assert all("unit" not in v for k, v in params.items() if k not in lat)


def _checks(groups: bool) -> dict:
    item = {"status": "failed", "message": "too noisy", "advice": "look"}
    if groups:
        g = {"session": 2, "instrument": "T1", "status": "failed", "message": "too noisy"}
        item = {**item, "groups": [g, {**g, "instrument": "T2", "status": "passed"}]}
    health = {"status": "failed", "message": "EKF diverged"}
    return {
        "summary": "checks: FAILED noise_level",
        "failed": ["noise_level", "filter_health"],
        "failed_delivered": ["noise_level"],
        "failed_references": ["filter_health"],
        "items": {"noise_level": item, "filter_health": health},
    }


def test_the_failed_checks_are_one_block_for_both_kinds():
    single = failed_check_lines({"checks": _checks(False)})
    joint = failed_check_lines({"checks": _checks(True)})
    assert (
        single[:2] == joint[:2] == ["", "model checks that failed (details in the JSON's checks):"]
    )
    assert single[2] == "  ! noise_level: too noisy" and single[3] == "    advice: look"
    assert joint[2] == "  ! noise_level (session 2 T1): too noisy"  # only the failed group
    assert not any("T2" in ln for ln in joint)
    for lines in (single, joint):
        ref = [ln for ln in lines if ln.startswith("  ! filter_health")]
        assert ref and "a reference beside the delivered estimate" in ref[0]
    assert verdict_lines({"checks": _checks(False)}) == ["checks: FAILED noise_level"]
    assert failed_check_lines({}) == verdict_lines({}) == []


def test_the_table_writer_serves_both_kinds(pair):
    plain, named = pair
    one, two = format_table(plain), format_table(named)
    assert one.splitlines()[0] == plain["checks"]["summary"]
    assert two.splitlines()[0] == named["checks"]["summary"]
    assert "run time: " in one and "run time: " not in two
    assert "Joint factor-graph solve" in two and "Joint factor-graph solve" not in one
