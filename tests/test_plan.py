"""Planning: the predicted (Cramer-Rao) sigmas against the estimator's own covariance on the
simulated session of the same plan, the geometry effects a calibration engineer relies on, and
the command line."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from inscal_fg.frames import Model
from inscal_fg.session import session_from_frame

from inscal_fg import factors, frames
from inscal_fg import plan as planmod
from inscal_fg import simulate as sim

SKY = dict(
    sky="fixed",
    ref_az_deg=(20.0, 80.0, 140.0, 200.0, 260.0, 320.0),
    ref_el_deg=(25.0, 60.0, 40.0, 70.0, 30.0, 50.0),
)
CRUISE = dict(n=1000, pass_duration_s=10.0, drift_arcsec_per_sqrt_s={}, **SKY)
FAST = ["--n", "400", "--pass-s", "10", "--directions", "20:25,140:40,260:60"]


def test_plan_equals_the_estimators_covariance_on_that_session():
    """Same scenario, same seed: the plan's CRLB (numpy Fisher information at the truth) and
    the factor graph's covariance (gtsam.Marginals at the estimate, session sigmas)."""
    seed = 4
    res = planmod.plan("cruise", seed=seed, **CRUISE)
    table, truth = sim.simulate(sim.preset("cruise", write_sigma=True, **CRUISE), seed)
    est = factors.solve(session_from_frame(table), Model("euler"), robust="none")
    got = est.params_arcsec()
    for name, sig in res.sigma_arcsec.items():
        if sig is None:
            assert got[name]["sigma"] is None
        else:
            assert got[name]["sigma"] == pytest.approx(sig, rel=2e-3), name
    (pc,) = res.identifiability["determined_combinations"]
    (ec,) = est.identifiability["determined_combinations"]
    assert pc["expression"] == ec["expression"] == "droll - tilt_stbd"
    assert ec["sigma_arcsec"] == pytest.approx(pc["sigma_arcsec"], rel=2e-3)
    json.dumps(res.to_json(), allow_nan=False)


def test_more_headings_separate_level_errors_from_tilt():
    model = Model("level", frames.DEFAULT_PARAMS["level"])
    one = planmod.plan("degenerate", model=model, n=1200, pass_duration_s=10.0, **SKY)
    assert set(one.identifiability["undetermined"]) == {
        "eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "g"
    }  # fmt: skip
    assert len(one.identifiability["determined_combinations"]) == 3
    assert one.sigma_arcsec["h"] is not None
    turn = planmod.plan(
        "degenerate", model=model, n=1200, pass_duration_s=10.0, heading_profile="steps",
        heading_deg=(45.0, 135.0, 225.0, 315.0), **SKY,
    )  # fmt: skip
    # headings alone separate the level errors from the tilt; eps_d vs g needs roll/pitch
    assert set(turn.identifiability["undetermined"]) == {"eps_d", "g"}
    assert turn.sigma_arcsec["eps_n"] is not None and turn.sigma_arcsec["tilt_bow"] is not None


def test_sigma_scales_with_noise_and_number_of_sightings():
    base = planmod.plan("cruise", **CRUISE)
    noisy = planmod.plan("cruise", **{**CRUISE, "sigma_arcsec": 6.0})
    for name, s in base.sigma_arcsec.items():
        if s is not None:
            assert noisy.sigma_arcsec[name] == pytest.approx(2.0 * s, rel=1e-6)


def test_duration_sets_the_number_of_sightings():
    # 10 s passes at 10 Hz every 110 s: 1000 s hold 9 full passes and 10 s of the tenth
    res = planmod.plan("cruise", duration_s=1000.0, **{**CRUISE, "n": 1})
    assert res.summary["n_sightings"] == 1000
    assert res.summary["duration_s"] == pytest.approx(999.9)
    longer = planmod.plan("cruise", duration_s=4000.0, **{**CRUISE, "n": 1})
    for name, s in res.sigma_arcsec.items():
        if s is not None:
            assert longer.sigma_arcsec[name] < s


def test_prior_resolves_roll_offset_and_tilt():
    res = planmod.plan("cruise", priors={"tilt_stbd": (0.0, 2.0)}, **CRUISE)
    assert res.identifiability["undetermined"] == []
    assert res.sigma_arcsec["tilt_stbd"] == pytest.approx(2.0, rel=0.01)
    assert res.sigma_arcsec["droll"] == pytest.approx(2.0, rel=0.02)


def test_cli_prints_sigmas_and_writes_json(tmp_path, capsys):
    out = tmp_path / "plan.json"
    rc = planmod.main(FAST + ["--prior", "tilt_stbd=0+-3", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "predicted sigma (arcsec)" in text and "droll" in text
    doc = json.loads(out.read_text())
    assert set(doc) == {
        "model",
        "sigma_arcsec",
        "identifiability",
        "session",
        "status",
        "weak_sigma_arcsec",
    }
    assert doc["sigma_arcsec"]["tilt_stbd"] == pytest.approx(3.0, rel=0.02)


def test_cli_reports_undetermined_combination(capsys):
    assert planmod.main(FAST) == 0
    text = capsys.readouterr().out
    assert "undetermined" in text and "droll - tilt_stbd" in text


def test_cli_plan_file_toml(tmp_path, capsys):
    f = tmp_path / "p.toml"
    f.write_text(
        'scenario = "degenerate"\nn = 400\nsky = "fixed"\nref_az_deg = [20, 140, 260]\n'
        'ref_el_deg = [25, 40, 60]\nheading_profile = "steps"\nheading_deg = [0, 90, 180]\n'
        'params = ["eps_n", "eps_e", "tilt_bow", "tilt_stbd", "h"]\n'
        '[priors]\nh = "0+-1"\n'
    )
    assert planmod.main(["--file", str(f)]) == 0
    text = capsys.readouterr().out
    assert "level INS, 5 parameters; priors on h" in text
    assert "undetermined" not in text.split("condition number")[0]


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--prior", "c=1"], "NAME=VALUE+-SIGMA"),
        (["--set", "warp=9"], "unknown setting 'warp'"),
        (["--params", "droll,eps_n"], "--params"),
        (["--directions", "10/20"], "AZ:EL"),
        (["--sigma-arcsec", "0"], "sigma_arcsec"),
    ],
)
def test_cli_bad_input_exit_2_one_line(argv, msg, capsys):
    assert planmod.main(FAST + argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and msg in err and "\n" not in err


def test_module_runs_as_a_command():
    r = subprocess.run(
        [sys.executable, "-m", "inscal_fg.plan", *FAST],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "Planned session" in r.stdout
    assert np.isfinite(float(r.stdout.split("dpitch")[1].split()[0]))


def test_consider_sigmas_are_compare_s_on_the_planned_session(tmp_path, capsys):
    """plan --consider NAME=Q: the sigmas of the constant fit with stated walks counted, the
    consider covariance on the planned geometry (no data). Independent path: compare
    --consider with the same stated walks on that session simulated with the planned noise
    (its fit, its checks' Jacobian, its s0): the same sigmas within 5 % and the same
    inflation over the model-based sigma within 2 % (s0 and the linearization point at the
    estimate are what differ; measured: 0.1-0.9 %), every one at least the plan's model-based
    sigma, and some above it by more than 5 %."""
    from inscal_fg import compare, simulate

    walks = "eps_n=0.008,eps_e=0.008"
    out = tmp_path / "plan.json"
    assert planmod.main(["--scenario", "cruise", "--ins-model", "level", "--n", "1500",
                         "--consider", walks, "--json", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "with the walks" in text and "eps_n 0.008, eps_e 0.008 arcsec/sqrt(s)" in text
    doc = json.loads(out.read_text())
    assert doc["consider"] == {"walks": {"eps_n": 0.008, "eps_e": 0.008}, "unit": "arcsec/sqrt(s)"}
    plain, cons = doc["sigma_arcsec"], doc["sigma_consider_arcsec"]
    for name, s in plain.items():
        assert cons[name] >= s * (1 - 1e-9), name
    assert max(cons[n] / plain[n] for n in plain) > 1.05  # the walks count
    sc = simulate.preset("cruise", ins_model="level", n=1500, drift_arcsec_per_sqrt_s={})
    table, truth = simulate.simulate(sc, 0)  # the plan's geometry (its seed), with noise
    session = tmp_path / "s.csv"
    simulate.write_session(table, truth, str(session))
    got = tmp_path / "c.json"
    assert compare.main([str(session), "--ins-model", "level", "--methods", "factor_graph",
                         "--quiet", "--robust", "none", "--consider", walks,
                         "--json", str(got)]) == 0  # fmt: skip
    params = json.loads(got.read_text())["parameters"]
    for name, s in cons.items():
        p = params[name]
        assert p["sigma"] == pytest.approx(s, rel=0.05), name
        assert p["sigma"] / p["sigma_model"] == pytest.approx(s / plain[name], rel=0.02), name


def test_consider_in_a_plan_takes_stated_walks_only(capsys):
    assert planmod.main(FAST + ["--consider", "auto"]) == 2
    assert "a plan has no data to find walks in" in capsys.readouterr().err
    assert planmod.main(FAST + ["--consider", "c=0.01"]) == 2  # not an INS term or tilt
    assert planmod.main(FAST + ["--consider", "eps_n=0.01"]) == 2  # not planned (euler)
    err = capsys.readouterr().err
    assert "eps_n" in err and len(err.strip().splitlines()) == 2
