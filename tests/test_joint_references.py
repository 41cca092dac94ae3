"""The Kalman references in a joint run (issue 22; inscal_fg/commands/joint_cli.py, docs/joint.md
"The Kalman references"): the paper's filter and the EKF run on each (session, instrument) group
and give exactly what a single-session run gives on that group's rows alone; their keys are in
the JSON (and its schema); ``--methods factor_graph`` leaves them out; their health counts for
the exit status with ``--strict-references`` only; a group too small for a filter says so. The
sessions are small simulated ones (seeded)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from inscal_fg.joint_cli import format_table, reference_lines
from inscal_fg.report import validate_result

from inscal_fg import compare
from inscal_fg import simulate as sim

REFS = ("kalman_paper", "ekf")
TOL_ARCSEC = 1e-9


_RUNS = iter(range(10**6))


def _run(*argv: str) -> tuple[int, dict]:
    out = Path(argv[0]).with_suffix(f".run{next(_RUNS)}.json")
    code = compare.main([*argv, "--json", str(out), "--quiet", "--no-truth"])
    return code, json.loads(out.read_text()) if out.exists() else {}


def _rows_of(csv: Path, instrument: str, out: Path, keep: int | None = None) -> Path:
    """The rows of one instrument, byte for byte, without the ``instrument`` column (or, with
    ``keep``, the whole file with only the first ``keep`` rows of that instrument)."""
    head, *lines = csv.read_text().splitlines()
    cols = head.split(",")
    j = cols.index("instrument")
    text = []
    n = 0
    for line in lines:
        cells = line.split(",")
        if keep is not None:
            if cells[j] == instrument:
                n += 1
                if n > keep:
                    continue
            text.append(line)
        elif cells[j] == instrument:
            text.append(",".join(cells[:j] + cells[j + 1 :]))
    first = head if keep is not None else ",".join(cols[:j] + cols[j + 1 :])
    out.write_text("\n".join([first, *text]) + "\n")
    return out


@pytest.fixture(scope="module")
def two(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("two")
    rc = sim.main(["--scenario", "two-instruments", "--n", "120", "--seed", "7",
                   "--out", str(folder / "two.csv")])  # fmt: skip
    assert rc == 0
    return folder / "two-1.csv"


@pytest.fixture(scope="module")
def joint_run(two) -> dict:
    code, obj = _run(str(two))
    assert code == 0
    return obj


def test_each_group_gives_what_a_single_run_on_its_rows_gives(two, joint_run):
    """Per instrument: the group's kalman_paper and ekf params (value, sigma, status) equal a
    single-session compare run's on the same rows written without the instrument column."""
    est = joint_run["estimators"]
    for inst in ("T1", "T2"):
        alone = _rows_of(two, inst, two.with_name(f"alone-{inst}.csv"))
        code, single = _run(str(alone))
        assert code == 0 and "joint" not in single
        for m in REFS:
            (grp,) = [g for g in est[m]["groups"] if g["instrument"] == inst]
            want = single["estimators"][m]
            assert grp["status"] == want["status"] == "ok"
            assert grp["n_sightings"] == single["session"]["rows"]
            assert list(grp["params"]) == list(want["params"])
            for name, w in want["params"].items():
                for rec in (grp["params"][name], est[m]["params"][f"{name}@{inst}"]):
                    assert rec["status"] == w["status"], (m, inst, name)
                    assert abs(rec["value"] - w["value"]) <= TOL_ARCSEC, (m, inst, name)
                    if w["sigma"] is None:
                        assert rec["sigma"] is None
                    else:
                        assert abs(rec["sigma"] - w["sigma"]) <= TOL_ARCSEC, (m, inst, name)
            # the health statistics are the single run's too
            fh = joint_run["checks"]["items"]["filter_health"]
            (g,) = [g for g in fh["groups"] if g["instrument"] == inst]
            s_fh = single["checks"]["items"]["filter_health"]["statistic"][m]
            assert g["statistic"][m]["mean_nis_last_half"] == pytest.approx(
                s_fh["mean_nis_last_half"], rel=1e-12
            )


def test_the_json_has_the_single_runs_keys_and_the_groups(joint_run):
    """estimators.kalman_paper/ekf: a single run's keys (its rejected_rows per group, as the
    joint factor graph's are per session), keyed NAME@INSTRUMENT (the INS terms too, one copy
    per group), a groups list; the object validates against the schema."""
    validate_result(joint_run)
    est = joint_run["estimators"]
    assert list(est) == ["factor_graph", "kalman_paper", "ekf"]
    single_keys = {
        "status", "error", "method", "params", "derived", "rms_arcsec", "rms_all_arcsec",
        "rms_before_arcsec", "sky_rms_arcsec", "s0", "iterations", "time_s", "series", "details",
    }  # fmt: skip
    for m in REFS:
        e = est[m]
        assert single_keys <= set(e)
        assert e["status"] == "ok"
        assert [(g["session"], g["instrument"], g["qualifier"]) for g in e["groups"]] == [
            (1, "T1", "@T1"),
            (1, "T2", "@T2"),
        ]
        for g in e["groups"]:
            assert single_keys | {"rejected_rows"} <= set(g)
            assert set(g["params"]) <= set(g["keys"])
            assert all(g["keys"][n] == n + g["qualifier"] for n in g["params"])
    ekf = est["ekf"]
    assert {"droll@T1", "droll@T2", "tilt_bow@T1", "c@T2", "h@T1"} <= set(ekf["params"])
    assert {"I@T1", "A_c_deg@T2"} <= set(ekf["derived"])
    assert set(est["kalman_paper"]["params"]) == {
        f"{n}@{i}" for n in ("droll", "dpitch", "dheading") for i in ("T1", "T2")
    }
    g1 = ekf["groups"][0]
    assert g1["joint_labels"]["droll"] == "droll" and g1["joint_labels"]["c"] == "c@T1"
    fh = joint_run["checks"]["items"]["filter_health"]
    assert fh["judges"] == ["kalman_paper", "ekf"] and fh["scope"] == "references"
    assert [(g["session"], g["instrument"]) for g in fh["groups"]] == [(1, "T1"), (1, "T2")]
    table = format_table(joint_run)
    assert "Kalman references on each session and instrument alone" in table
    block = reference_lines(joint_run)
    assert "\n".join(block) in table and max(len(line) for line in block) <= 100
    assert any(line.startswith("  c@T2 ") for line in block)


def test_methods_factor_graph_leaves_them_out(two):
    code, obj = _run(str(two), "--methods", "factor_graph")
    assert code == 0
    assert list(obj["estimators"]) == ["factor_graph"]
    fh = obj["checks"]["items"]["filter_health"]
    assert fh["status"] == "not_applicable" and "--methods" in fh["message"]
    assert fh["judges"] == [] and fh["groups"] == []
    assert "Kalman references" not in format_table(obj)
    code, obj = _run(str(two), "--methods", "factor_graph,ekf")
    assert code == 0 and list(obj["estimators"]) == ["factor_graph", "ekf"]


def test_methods_without_the_factor_graph_is_refused(two, capsys):
    code = compare.main([str(two), "--methods", "ekf", "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "--methods" in err and "factor_graph" in err
    assert len(err.strip().splitlines()) == 1


def test_reference_health_counts_only_with_strict_references(tmp_path, capsys):
    """5 % misidentified stars (tests/test_strict.py's session) with an instrument column: the
    joint factor graph passes every check, the references fail theirs. --strict exits 0,
    --strict-references 4."""
    table, truth = sim.simulate(
        sim.preset("outliers", ins_model="level", n=1500, drift_arcsec_per_sqrt_s={}), 3
    )
    table.insert(1, "instrument", "T1")
    path = tmp_path / "outl.csv"
    sim.write_session(table, truth, str(path), force=True)
    code, obj = _run(str(path), "--ins-model", "level", "--strict")
    ch = obj["checks"]
    assert ch["failed_delivered"] == [], ch["summary"]
    assert ch["failed_references"] == ["filter_health"]
    assert ch["failed"] == ["filter_health"]
    assert ch["items"]["filter_health"]["scope"] == "references"
    assert ch["failed_references_at"][0]["instrument"] == "T1"
    assert ch["summary"].startswith("checks: all passed on the delivered estimate (factor graph)")
    assert "references: FAILED filter_health (" in ch["summary"]
    assert code == 0
    err = capsys.readouterr().err
    assert "reference checks failed: filter_health" in err
    assert "warning: model checks failed" not in err
    code, obj = _run(str(path), "--ins-model", "level", "--strict-references")
    assert code == compare.STRICT_EXIT
    assert "--strict-references counts it" in capsys.readouterr().err
    validate_result(obj)


def test_a_tiny_group_gets_a_clear_status(two):
    """One T2 sighting: both filters are not applicable on that group, with the reason; the T1
    group and the run go on."""
    tiny = _rows_of(two, "T2", two.with_name("tiny.csv"), keep=1)
    code, obj = _run(str(tiny))
    assert code == 0
    for m in REFS:
        e = obj["estimators"][m]
        by = {g["instrument"]: g for g in e["groups"]}
        assert by["T1"]["status"] == "ok"
        assert by["T2"]["status"] == "not_applicable"
        assert "1 sighting(s)" in by["T2"]["error"] and "cannot determine" in by["T2"]["error"]
        assert e["status"] == "ok" and e["error"].startswith("T2: not applicable: ")
        assert not any(k.endswith("@T2") for k in e["params"])


def test_two_nights_keys_and_a_prior_on_one_instruments_copy(tmp_path):
    """Two nights of T1/T2: every group's term keyed NAME@INSTRUMENT#SESSION, beside the factor
    graph's label (droll#2 per night, c@T1 shared by the nights); ``--prior c@T1=0+-0.001``
    reaches the EKF of both T1 groups and neither T2 group."""
    rc = sim.main(["--scenario", "two-nights", "--n", "80", "--seed", "5",
                   "--out", str(tmp_path / "tn.csv")])  # fmt: skip
    assert rc == 0
    paths = [str(tmp_path / "tn-1.csv"), str(tmp_path / "tn-2.csv")]
    code, obj = _run(*paths, "--prior", "c@T1=0+-0.001")
    assert code == 0
    validate_result(obj)
    ekf = obj["estimators"]["ekf"]
    where = [(g["session"], g["instrument"]) for g in ekf["groups"]]
    assert where == [(1, "T1"), (1, "T2"), (2, "T1"), (2, "T2")]
    for g in ekf["groups"]:
        m, inst = g["session"], g["instrument"]
        assert g["qualifier"] == f"@{inst}#{m}"
        assert g["keys"]["c"] == f"c@{inst}#{m}" and g["keys"]["droll"] == f"droll@{inst}#{m}"
        assert g["joint_labels"]["c"] == f"c@{inst}" and g["joint_labels"]["droll"] == f"droll#{m}"
        c = ekf["params"][f"c@{inst}#{m}"]
        assert c == g["params"]["c"]
        if inst == "T1":
            assert abs(c["value"]) < 0.01 and c["sigma"] < 0.002
        else:
            assert c["sigma"] > 0.1
    assert [(g["session"], g["instrument"]) for g in obj["checks"]["items"]["filter_health"][
        "groups"]] == where  # fmt: skip


def test_a_reference_reporting_terms_outside_params_keeps_them(two):
    """``--params dpitch,dheading,c,h``: the paper's pipeline reports its INS offsets (droll
    too, as in a single run); the joint run keys them by group (it failed with KeyError before)
    and gives the single run's numbers."""
    params = ["--params", "dpitch,dheading,c,h"]
    code, obj = _run(str(two), *params)
    assert code == 0
    alone = _rows_of(two, "T1", two.with_name("alone-params-T1.csv"))
    code, single = _run(str(alone), *params)
    assert code == 0
    for m in REFS:
        (grp,) = [g for g in obj["estimators"][m]["groups"] if g["instrument"] == "T1"]
        want = single["estimators"][m]["params"]
        assert list(grp["params"]) == list(want)
        for name, w in want.items():
            got = obj["estimators"][m]["params"][f"{name}@T1"]
            assert abs(got["value"] - w["value"]) <= TOL_ARCSEC, (m, name)
            assert grp["keys"][name] == f"{name}@T1"
    assert "droll" in obj["estimators"]["kalman_paper"]["groups"][0]["params"]
    assert "droll" not in obj["estimators"]["kalman_paper"]["groups"][0]["joint_labels"]
    assert "  droll@T1 " in "\n".join(reference_lines(obj))


def test_a_groups_understated_sigmas_are_named_in_its_filters_advice():
    """As in one session: filters out of their band (not diverged) where the noise-level check
    finds the sigma columns too small are told to fix those first, per group (the group's own
    noise record, else the joint one); a diverged filter's advice stays its own."""
    from inscal_fg import checks as ck
    from inscal_fg import joint_checks

    def health(diverged: bool) -> ck.Check:
        details = {"diverged": ["ekf"] if diverged else [], "failed_methods": ["ekf"]}
        return ck.Check("filter_health", "failed", {"ekf": {}}, {}, "out", "own advice", details)

    top = ck.Check("noise_level", "passed", {"s0": 1.0})
    noisy = ck.Check("noise_level", "failed", {"s0": 2.5})
    quiet = ck.Check("noise_level", "passed", {"s0": 1.0})
    refs = [(health(False), 0, "T1"), (health(False), 0, "T2"), (health(True), 0, "T1")]
    joint_checks.noise_advice(refs, top, [(noisy, 0, "T1"), (quiet, 0, "T2")])
    assert refs[0][0].advice.startswith("the filters use the session's sigma columns, which the ")
    assert "2.50 times too small: fix them first; own advice" in refs[0][0].advice
    assert refs[1][0].advice == "own advice" and refs[2][0].advice == "own advice"
    top_bad = ck.Check("noise_level", "failed", {"s0": 3.0})
    refs = [(health(False), 0, "T2")]
    joint_checks.noise_advice(refs, top_bad, [(quiet, 0, "T2")])
    assert "3.00 times too small" in refs[0][0].advice
