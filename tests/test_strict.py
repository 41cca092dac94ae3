"""``--strict`` follows the delivered estimate (issue 25): the references' health is reported
beside the delivered estimate's checks and counts only with ``--strict-references``; the
``ins_model`` check fails when the two INS models fit equally well but give different answers;
``--random-walk auto`` tests the INS model on the constant fit before it searches for drift;
``--ins-model auto`` takes either model's names; the auto choice reads right for either sign.

The sessions are small simulated ones (seeded), each built for one case.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from inscal_fg.frames import DEFAULT_PARAMS, Model
from inscal_fg.report import MethodRun
from inscal_fg.results import Estimate
from inscal_fg.session import session_from_frame
from inscal_fg.simulate import preset, simulate, write_session

from inscal_fg import checks, compare, factors, joint, joint_checks

NO_DRIFT = dict(drift_arcsec_per_sqrt_s={})


def _write(tmp_path, name, scenario, seed):
    table, truth = simulate(scenario, seed)
    path = tmp_path / f"{name}.csv"
    write_session(table, truth, str(path), force=True)
    return str(path)


def _run(tmp_path, *args):
    out = tmp_path / "out.json"
    if out.exists():
        out.unlink()
    code = compare.main([*args, "--json", str(out), "--quiet"])
    return code, json.loads(out.read_text())


# --------------------------------------------------------------------------------------------
# --strict: the delivered estimate decides; --strict-references makes the references count
# --------------------------------------------------------------------------------------------
def test_reference_health_does_not_decide_strict(tmp_path, capsys):
    """5 % misidentified stars: the factor graph (robust kernel) passes every check, the
    paper's filter and the EKF were never meant to survive outliers and fail theirs. --strict
    exits 0 (it exited 4 on the references' health before); --strict-references exits 4."""
    path = _write(
        tmp_path, "outl", preset("outliers", ins_model="level", n=1500, **NO_DRIFT), seed=3
    )
    code, obj = _run(tmp_path, path, "--ins-model", "level", "--strict")
    ch = obj["checks"]
    assert ch["delivered"] == "factor_graph"
    assert ch["failed_delivered"] == [], ch["summary"]
    assert ch["failed_references"] == ["filter_health"]
    assert ch["failed"] == ["filter_health"]  # every estimate's failures, as before
    assert ch["items"]["filter_health"]["scope"] == "references"
    assert ch["items"]["filter_health"]["judges"] == ["kalman_paper", "ekf"]
    assert ch["items"]["noise_level"]["scope"] == "delivered"
    assert "kalman_paper" in ch["items"]["filter_health"]["failed_methods"]
    assert ch["summary"].startswith("checks: all passed on the delivered estimate (factor graph)")
    assert "references: FAILED filter_health (paper KF" in ch["summary"]
    assert code == 0
    err = capsys.readouterr().err
    assert "reference checks failed: filter_health" in err
    assert "warning: model checks failed" not in err
    out = tmp_path / "refs.json"
    code = compare.main([path, "--ins-model", "level", "--strict-references", "--json", str(out)])
    assert code == compare.STRICT_EXIT
    assert json.loads(out.read_text())["checks"]["failed_references"] == ["filter_health"]
    table = capsys.readouterr().out  # the table tags the reference's failure
    assert "! filter_health (a reference beside the delivered estimate" in table


def _filter_run(name, cov, mean, dof):
    est = Estimate(
        method=name,
        model=Model("euler", ("droll",)),
        x=np.zeros(1),
        cov=cov,
        info={"nis_last_half": {"mean": mean, "n": 500, "dof": dof, "fixed_noise": cov is None}},
    )
    return MethodRun(name, estimate=est)


def test_paper_filter_is_not_told_its_sigmas_are_wrong():
    """The paper's pipeline reports no sigmas: its advice says so (not "the filter's sigmas are
    not to be trusted", which is the EKF's)."""
    paper = {"kalman_paper": _filter_run("kalman_paper", None, 16.0, 1)}
    c = checks.check_filters(paper)
    assert c.failed and c.details["failed_methods"] == ["kalman_paper"]
    assert "sigmas are not to be trusted" not in c.advice
    assert "paper KF reports no sigmas" in c.advice
    both = {**paper, "ekf": _filter_run("ekf", np.eye(1), 2.6, 2)}
    c = checks.check_filters(both)
    assert c.details["failed_methods"] == ["kalman_paper", "ekf"]
    assert "the EKF's sigmas are not to be trusted" in c.advice
    assert "paper KF's sigmas" not in c.advice
    # the delivered estimate decides: a filter is delivered when the factor graph did not run
    js = checks.checks_json([c], delivered="ekf")
    assert js["failed_delivered"] == ["filter_health"]
    assert js["failed_references"] == ["filter_health"]  # the paper KF beside it
    assert js["items"]["filter_health"]["scope"] == "delivered and references"
    js = checks.checks_json([c], delivered="factor_graph")
    assert js["failed_delivered"] == [] and js["failed_references"] == ["filter_health"]


def test_strict_exit_rule():
    """strict_exit: --strict counts the delivered estimate's failures only, --strict-references
    both; a run without either exits 0."""
    from types import SimpleNamespace as NS

    fh = ["filter_health"]
    refs = {"failed": fh, "failed_delivered": [], "failed_references": fh}
    mine = {"failed": ["whiteness"], "failed_delivered": ["whiteness"], "failed_references": []}
    assert compare.strict_exit(refs, NS(strict=True, strict_references=False)) == 0
    assert compare.strict_exit(refs, NS(strict=False, strict_references=True)) == 4
    assert compare.strict_exit(mine, NS(strict=True, strict_references=False)) == 4
    assert compare.strict_exit(mine, NS(strict=False, strict_references=True)) == 4
    assert compare.strict_exit(mine, NS(strict=False, strict_references=False)) == 0


# --------------------------------------------------------------------------------------------
# ins_model: equally good models with different answers
# --------------------------------------------------------------------------------------------
def _solve(scenario, seed, ins_model, params=None):
    table, _ = simulate(scenario, seed)
    s = session_from_frame(table, path="x.csv")
    return s, factors.solve(s, Model(ins_model, tuple(params or DEFAULT_PARAMS[ins_model])))


def _calm(ins_model, **kw):
    """The degenerate preset (one heading, calm sea) with a 2-degree yaw: the level model
    separates its INS terms from the tilt only through the yaw, the euler model never separates
    droll from tilt_stbd."""
    return preset("degenerate", ins_model=ins_model, n=1200, yaw_amp_deg=2.0, **kw)


@pytest.mark.parametrize("seed", [0, 1])
def test_wrong_model_that_fits_as_well_fails_with_the_prior_named(seed):
    """INS errors entered as droll/dpitch (euler), fitted with level: the level fit reports
    tilt_stbd 'determined' some 30 arcsec from the truth and the euler model fits as well; the
    check used to pass. Now it fails, names tilt_stbd and the prior that separates them."""
    s, est = _solve(_calm("euler"), seed, "level")
    c = checks.check_ins_model(s, est)
    assert abs(c.statistic["delta_chi2"]) < checks.INS_MODEL_TIE
    assert c.failed, c.message
    dep = {d["name"]: d for d in c.statistic["model_dependent"]}
    assert "tilt_stbd" in dep and dep["tilt_stbd"]["value_other"] is None
    assert abs(dep["tilt_stbd"]["value"] - (-15.0)) > 20.0  # the answer it would have given
    assert "--prior tilt_" in c.advice and "equally well" in c.message
    assert "rerun with --ins-model" not in c.advice


def test_right_model_on_the_same_geometry_passes():
    """The same geometry with level INS errors: the two models are told apart (euler fits much
    worse) and the level fit passes."""
    s, est = _solve(_calm("level"), 0, "level")
    c = checks.check_ins_model(s, est)
    assert c.status == "passed", c.message
    assert c.statistic["delta_chi2"] < -checks.INS_MODEL_DELTA


@pytest.mark.parametrize(
    "name,kw,ins_model",
    [
        ("cruise", {}, "euler"),
        ("cruise", {"ins_model": "level"}, "level"),
        ("outliers", {}, "euler"),
        ("cruise", {"params_arcsec": {"tilt_bow": 20.0, "c": 8.0, "h": -12.0}}, "euler"),
        ("cruise", {"ins_model": "level", "params_arcsec": {"tilt_stbd": -15.0}}, "level"),
    ],
)
def test_distinguishable_or_equivalent_sessions_do_not_fire(name, kw, ins_model):
    """The normal presets (the models told apart), and sessions without INS errors (the
    models coincide): no model dependence is reported (3 seeds each)."""
    for seed in (21, 22, 23):
        s, est = _solve(preset(name, n=900, **NO_DRIFT, **kw), seed, ins_model)
        c = checks.check_ins_model(s, est)
        assert "model_dependent" not in c.statistic, (seed, c.message)
        assert c.status == "passed", (seed, c.message)


def test_model_dependence_fails_the_compare_run(tmp_path):
    path = _write(tmp_path, "calm", _calm("euler"), seed=0)
    code, obj = _run(tmp_path, path, "--ins-model", "level", "--methods", "factor_graph",
                     "--strict")  # fmt: skip
    assert code == compare.STRICT_EXIT
    assert obj["checks"]["failed_delivered"] == ["ins_model"]
    assert obj["checks"]["summary"] == "checks: FAILED ins_model"


def test_joint_model_dependence_and_keys():
    """Two calm nights with droll/dpitch errors, fitted jointly with level: each session's
    ins_model group fails on the shared tilt; the joint checks carry the delivered keys."""
    sess = []
    for m, seed in enumerate((1, 3)):
        table, _ = simulate(preset("degenerate", ins_model="euler", n=600, yaw_amp_deg=2.0), seed)
        sess.append(session_from_frame(table, path=f"night{m + 1}.csv"))
    est = joint.solve_joint(sess, Model("level", DEFAULT_PARAMS["level"]))
    res = joint_checks.run_joint_checks(est, sess, {}, "huber")
    assert res["delivered"] == "factor_graph" and res["failed_references"] == []
    assert res["failed_delivered"] == res["failed"]
    assert "ins_model" in res["failed"], res["summary"]
    for g in res["items"]["ins_model"]["groups"]:
        assert g["status"] == "failed"
        assert "tilt_stbd" in {d["name"] for d in g["statistic"]["model_dependent"]}
    assert res["items"]["filter_health"]["scope"] is None
    assert res["items"]["ins_model"]["scope"] == "delivered"


# --------------------------------------------------------------------------------------------
# --random-walk auto tests the INS model first
# --------------------------------------------------------------------------------------------
def test_random_walk_auto_with_the_wrong_model_does_not_search(tmp_path):
    """euler INS errors fitted with level: the drift search used to fit walks on eps_n and g
    with 2-s knots and pass every check. Now the constant fit's INS-model check stops it: no
    walk, the advice in the auto text, the ins_model check failed."""
    path = _write(tmp_path, "eu", preset("cruise", n=1200), seed=4)
    code, obj = _run(tmp_path, path, "--ins-model", "level", "--random-walk", "auto",
                     "--methods", "factor_graph", "--strict")  # fmt: skip
    rw = obj["model"]["auto"]["random_walk"]
    assert rw["skipped"] == "ins_model" and rw["found"] == {}
    assert obj["model"]["random_walk"] == {}
    assert "rerun with --ins-model euler" in rw["text"]
    assert obj["checks"]["items"]["ins_model"]["status"] == "failed"
    assert code == compare.STRICT_EXIT


# --------------------------------------------------------------------------------------------
# --ins-model auto with either model's names; the choice's wording
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("truth,names", [("level", "droll,dpitch,dheading"),
                                         ("euler", "eps_n,eps_e,eps_d")])  # fmt: skip
def test_ins_model_auto_accepts_either_models_names(tmp_path, truth, names):
    path = _write(tmp_path, truth, preset("cruise", ins_model=truth, n=800, **NO_DRIFT), seed=5)
    code, obj = _run(tmp_path, path, "--ins-model", "auto", "--params",
                     names + ",tilt_bow,c,b,g,h", "--methods", "factor_graph")  # fmt: skip
    assert code == 0
    assert obj["model"]["ins_model"] == truth
    assert obj["model"]["params"][:3] == list(DEFAULT_PARAMS[truth][:3])


def test_auto_choice_reads_right_for_either_sign():
    kept = checks.ins_choice_text("euler", "euler", "level", -34.1)
    assert kept == "euler (the level model raises chi-square by 34.1; only a drop of more than " \
        "10 would switch)"  # fmt: skip
    assert "-34.1" not in kept
    switched = checks.ins_choice_text("level", "euler", "level", 512.0)
    assert switched == "level (the level model lowers chi-square by 512.0; a drop of more than " \
        "10 switches)"  # fmt: skip
    small = checks.ins_choice_text("euler", "euler", "level", 3.2)
    assert "lowers chi-square by 3.2; only a drop of more than 10 would switch" in small


def test_joint_ins_model_auto_accepts_either_models_names(tmp_path):
    """A joint run: --params and --per-session in level's names (exit 2 before: auto starts
    from euler)."""
    from inscal_fg import simulate as sim

    paths = []
    for m, (table, truth) in enumerate(sim.simulate_ship("two-nights", 7, n=400)):
        paths.append(str(tmp_path / f"n{m + 1}.csv"))
        sim.write_session(table, truth, paths[-1])
    out = tmp_path / "j.json"
    names = ["--params", "eps_n,eps_e,eps_d,tilt_bow,tilt_stbd,c,b,g,h"]
    names += ["--per-session", "eps_n,eps_e,eps_d"]
    code = compare.main(paths + ["--ins-model", "auto", *names, "--json", str(out), "--quiet"])
    obj = json.loads(out.read_text())
    assert code == 0
    assert obj["model"]["ins_model"] == "level"
    assert obj["model"]["params"][:3] == ["eps_n", "eps_e", "eps_d"]
    assert "eps_n#2" in obj["parameters"]
    assert "raises" not in obj["model"]["auto"]["ins_model"]["text"]
    assert "lowers chi-square by" in obj["model"]["auto"]["ins_model"]["text"]
