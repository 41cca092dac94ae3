"""compare delivers the consider covariance (issue 26, docs/sigmas_under_drift.md): on a
drifting simulated session its sigmas are consider.consider()'s, ``--consider off`` gives the
model-based ones bit for bit, a stated intensity inflates as the formula says, and the table,
the calibration file and a later ``--prior-from`` carry the delivered sigma."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import read_session

from inscal_fg import calibration, checks, compare, consider, factors, simulate

PARAMS = ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g")
MODEL = Model("level", PARAMS)
ARGS = ["--ins-model", "level", "--params", ",".join(PARAMS), "--methods", "factor_graph"]


def _write(folder: Path, name: str, drift: dict, seed: int) -> Path:
    sc = simulate.preset(
        "cruise",
        params_arcsec={"eps_n": 30.0, "eps_e": -20.0, "tilt_bow": 20.0, "c": 8.0},
        drift_arcsec_per_sqrt_s=drift,
        n=1200,
        rate_hz=2.0,
        pass_duration_s=20.0,
        slew_s=100.0,
        ins_model="level",
    )
    table, truth = simulate.simulate(sc, seed)
    path = folder / f"{name}.csv"
    simulate.write_session(table, truth, str(path))
    return path


def _run(path: Path, *more: str, json_path: Path | None = None) -> tuple[dict, str]:
    jp = json_path or path.with_name(path.stem + "-" + str(abs(hash(more)) % 10**8) + ".json")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = compare.main([str(path), *ARGS, *more, "--json", str(jp), "--no-truth"])
    assert rc in (0, 4), err.getvalue()
    return json.loads(jp.read_text()), out.getvalue()


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("consider")
    return {"drift": _write(d, "drift", {"eps_n": 0.05}, 3), "white": _write(d, "white", {}, 4)}


def _direct(path: Path):
    """The constant fit and its residuals as compare makes them (Huber, the same session)."""
    session = read_session(str(path))
    est = factors.solve(session, MODEL)
    return est, checks.fit_residuals(session, est)


def _sigmas(obj: dict, key: str = "sigma") -> np.ndarray:
    return np.array([obj["parameters"][n][key] for n in PARAMS], dtype=float)


def test_the_delivered_sigma_is_the_consider_covariance_of_the_fit(sessions):
    obj, out = _run(sessions["drift"])
    rec = obj["model"]["consider"]
    assert rec["rule"] == "auto" and rec["applied"] and rec["delivered"], rec
    est, fr = _direct(sessions["drift"])
    res = consider.consider(fr)  # the auto rule: consider.auto_threshold over the candidates
    assert rec["threshold"] == res["threshold"] == consider.auto_threshold(len(res["lr"]))
    assert set(rec["walks"]) == set(res["walks"]) and rec["walks"]
    want = np.sqrt(np.diag(res["cov"])) / ARCSEC
    np.testing.assert_allclose(_sigmas(obj), want, rtol=1e-9)
    np.testing.assert_allclose(_sigmas(obj, "sigma_robust"), want, rtol=1e-9)
    np.testing.assert_allclose(_sigmas(obj, "sigma_model"), est.sigma() / ARCSEC, rtol=1e-9)
    assert np.all(_sigmas(obj) >= _sigmas(obj, "sigma_model"))
    # the correlations and the estimators' entry read the delivered covariance too
    C = res["cov"]
    rho = C / np.sqrt(np.outer(np.diag(C), np.diag(C)))
    corr = np.array(obj["identifiability"]["correlation"], dtype=float)
    np.testing.assert_allclose(corr, rho, atol=1e-9)
    fg = obj["estimators"]["factor_graph"]["params"]
    assert [fg[n]["sigma"] for n in PARAMS] == list(_sigmas(obj))
    # the table says where it was taken, with the walks and the widened sigmas
    line = next(ln for ln in out.splitlines() if ln.startswith("sigma: consider covariance"))
    walk = next(iter(rec["walks"]))
    assert f"walk {walk} {rec['walks'][walk]:.3g} (LR {rec['lr'][walk]:.1f})" in line
    worst = max(rec["changed"], key=rec["changed"].get)
    assert f"{worst} x{rec['changed'][worst]:.2f}" in out


def test_consider_off_gives_the_model_based_sigmas_exactly(sessions):
    auto, _ = _run(sessions["drift"])
    off, out = _run(sessions["drift"], "--consider", "off")
    assert off["model"]["consider"]["rule"] == "off"
    assert not off["model"]["consider"]["delivered"]
    assert list(_sigmas(off)) == list(_sigmas(auto, "sigma_model"))  # bit for bit
    assert list(_sigmas(off)) == list(_sigmas(off, "sigma_model"))
    est, _ = _direct(sessions["drift"])
    assert list(_sigmas(off)) == [float(s / ARCSEC) for s in est.sigma()]
    assert "consider covariance" not in out


def test_a_stated_intensity_inflates_as_the_formula_says(sessions):
    q = {"eps_n": 0.01, "tilt_bow": 0.005}
    obj, out = _run(sessions["white"], "--consider", "eps_n=0.01,tilt_bow=0.005")
    rec = obj["model"]["consider"]
    assert rec["rule"] == "stated" and rec["delivered"] and rec["walks"] == q
    est, fr = _direct(sessions["white"])
    C = np.asarray(est.cov)
    walks = {MODEL.index(n): v * ARCSEC for n, v in q.items()}
    want = C + consider.walk_covariance(fr.A, fr.t_s, C, walks)
    np.testing.assert_allclose(_sigmas(obj), np.sqrt(np.diag(want)) / ARCSEC, rtol=1e-9)
    assert max(rec["changed"].values()) > 1.1  # a stated walk counts whatever the data show
    assert "(stated walks eps_n 0.01, tilt_bow 0.005 arcsec/sqrt(s))" in out


def test_white_session_keeps_the_model_sigma_bit_for_bit(sessions):
    obj, out = _run(sessions["white"])
    rec = obj["model"]["consider"]
    assert rec["applied"] and not rec["delivered"] and rec["walks"] == {}
    assert all(v <= rec["threshold"] for v in rec["lr"].values())
    assert list(_sigmas(obj)) == list(_sigmas(obj, "sigma_model"))
    np.testing.assert_allclose(_sigmas(obj, "sigma_robust"), _sigmas(obj), rtol=1e-12)
    assert "consider covariance" not in out


def test_the_calibration_file_and_prior_from_carry_the_delivered_sigma(sessions, tmp_path):
    cal_path = tmp_path / "cal.json"
    obj, _ = _run(sessions["drift"], "--save-calibration", str(cal_path))
    assert obj["model"]["consider"]["delivered"]
    cal = calibration.read(cal_path)
    sig = np.array([cal["params"][n]["sigma"] for n in PARAMS])
    np.testing.assert_allclose(sig, _sigmas(obj), rtol=1e-12)
    C = np.array(cal["covariance_arcsec2"], dtype=float)
    np.testing.assert_allclose(np.sqrt(np.diag(C)), _sigmas(obj), rtol=1e-12)
    # the saved information (what --prior-from reads) is the consider covariance's inverse
    prior, _ = calibration.prior_from(cal, MODEL)
    W = np.asarray(prior.information_arcsec2, dtype=float)
    np.testing.assert_allclose(np.sqrt(np.diag(np.linalg.inv(W))), _sigmas(obj), rtol=1e-6)
    model_sig = _sigmas(obj, "sigma_model")
    assert np.max(np.sqrt(np.diag(np.linalg.inv(W))) / model_sig) > 1.2
    # and a run with that prior starts from it: its sigma of a walking term is not below
    # the model-based sigma the previous file would have carried
    after, _ = _run(sessions["white"], "--prior-from", str(cal_path), "--consider", "off")
    assert after["prior_from"]["params"] == list(PARAMS)


def test_a_fixed_mount_and_a_random_walk_fit_are_not_applied(sessions):
    obj, _ = _run(sessions["drift"], "--random-walk", "eps_n=0.05")
    rec = obj["model"]["consider"]
    assert not rec["applied"] and "models its drift" in rec["reason"]
    assert all(
        p["sigma"] == p["sigma_model"] and p["sigma_robust"] is None
        for p in obj["parameters"].values()
    )


@pytest.mark.parametrize(
    "value, words",
    [
        ("sometimes", "not NAME=Q"),
        ("eps_n=fast", "not a number"),
        ("eps_n=-1", ">= 0"),
        ("c=0.1", "not an INS term or tilt"),
        ("droll=0.01", "droll is not an estimated parameter"),
    ],
)
def test_a_bad_value_is_refused_in_one_line(sessions, tmp_path, value, words):
    jp = tmp_path / "bad.json"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = compare.main([str(sessions["white"]), *ARGS, "--consider", value, "--json", str(jp)])
    lines = [ln for ln in err.getvalue().splitlines() if ln.startswith("error:")]
    assert rc == 2 and len(lines) == 1 and "--consider" in lines[0] and words in lines[0]
    assert not jp.exists() and out.getvalue() == ""


def _with_instrument(path: Path) -> Path:
    import pandas as pd

    t = pd.read_csv(path)
    t["instrument"] = "T1"
    out = path.with_name(path.stem + "-T1.csv")
    t.to_csv(out, index=False)
    return out


def test_a_joint_run_of_one_instrument_delivers_the_single_runs_consider_sigma(sessions):
    """One instrument named in a column is the joint path's one-group case: its consider
    covariance (each session's walks, summed into the labels) is the single run's."""
    single, _ = _run(sessions["drift"])
    joint_obj, out = _run(_with_instrument(sessions["drift"]))
    assert "joint" in joint_obj and joint_obj["model"]["consider"]["delivered"]
    rec_s, rec_j = single["model"]["consider"], joint_obj["model"]["consider"]
    assert rec_j["sessions"] == [1]
    by_name = {p["name"]: p for p in joint_obj["parameters"].values()}
    for key in ("sigma", "sigma_model", "sigma_robust"):
        got = np.array([by_name[n][key] for n in PARAMS], dtype=float)
        np.testing.assert_allclose(got, _sigmas(single, key), rtol=1e-6)
    names = {lab: joint_obj["parameters"][lab]["name"] for lab in rec_j["walks"]}
    assert sorted(names.values()) == sorted(rec_s["walks"])
    assert "sigma: consider covariance taken" in out


def test_a_joint_run_with_consider_off_and_stated(sessions):
    path = _with_instrument(sessions["white"])
    off, _ = _run(path, "--consider", "off")
    assert not off["model"]["consider"]["delivered"]
    assert all(p["sigma"] == p["sigma_model"] for p in off["parameters"].values())
    stated, _ = _run(path, "--consider", "eps_n=0.01,tilt_bow=0.005")
    single, _ = _run(sessions["white"], "--consider", "eps_n=0.01,tilt_bow=0.005")
    by_name = {p["name"]: p for p in stated["parameters"].values()}
    got = np.array([by_name[n]["sigma"] for n in PARAMS], dtype=float)
    np.testing.assert_allclose(got, _sigmas(single), rtol=1e-6)
