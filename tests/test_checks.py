"""Model checks (inscal_fg.checks) and their place in the compare command.

Independent references: scipy.stats for the chi-square and normal quantiles, filterpy's Kalman
filter for the paper filter's innovations, and the marginal-covariance form of the restricted
likelihood (y ~ N(X b, s^2 V)) for the per-segment random-walk REML. The sessions built to fail
each check are small simulated ones (the false-alarm rates over many seeds are a benchmark:
benchmarks/checks_false_alarm.py).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from inscal_fg.frames import ARCSEC
from inscal_fg.simulate import preset, simulate, write_session

from inscal_fg import checks, compare


# --------------------------------------------------------------------------------------------
# Building blocks against independent references
# --------------------------------------------------------------------------------------------
def test_quantiles_match_scipy():
    stats = pytest.importorskip("scipy.stats")
    for p in (0.5, 0.01, 1e-4, 1e-7):
        assert checks.norm_isf(p) == pytest.approx(stats.norm.isf(p), rel=1e-9)
        for dof in (1, 2):
            assert checks.chi2_isf(p, dof) == pytest.approx(stats.chi2.isf(p, dof), rel=1e-8)
        for dof in (200, 6000, 600000):
            if p >= 1e-4:
                assert checks.chi2_isf(p, dof) == pytest.approx(stats.chi2.isf(p, dof), rel=1e-3)
                assert checks.chi2_ppf(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-3)
    for p in (0.01, 0.99):
        assert checks.chi2_isf(p, 30) == pytest.approx(stats.chi2.isf(p, 30), rel=2e-3)


def test_paper_nis_matches_filterpy():
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter
    from inscal_fg.kalman_ref import paper_filter_scalar, paper_nis, paper_transition

    rng = np.random.default_rng(3)
    z = 0.01 + 0.003 * rng.standard_normal(60)
    dt = np.full(60, 0.1)
    sw, sr = 0.082, 0.027
    xs, Ps = paper_filter_scalar(z, dt, sw, sr)
    nis = paper_nis(z, dt, sw, sr, xs, Ps)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x, kf.P, kf.H, kf.R = np.zeros(2), np.eye(2), np.array([[1.0, 0.0]]), np.array([[sr**2]])
    ref = []
    for zk, T in zip(z, dt, strict=True):
        kf.predict(F=paper_transition(T), Q=Q_discrete_white_noise(2, dt=T, var=sw**2))
        kf.update(zk)
        ref.append(float(kf.y[0] ** 2 / kf.S[0, 0]))
    np.testing.assert_allclose(nis, ref, rtol=1e-9)


def _reml_direct(X, Zr, y, K, tau):
    """REML of y = X b + Zr u + e, u ~ N(0, s^2 tau^2 K), e ~ N(0, s^2 I), s^2 profiled:
    -1/2 [(n-p) log(r^T V^-1 r) + log|V| + log|X^T V^-1 X|] (Harville 1977)."""
    n, p = X.shape
    V = np.eye(n) + tau**2 * Zr @ K @ Zr.T
    Vi = np.linalg.inv(V)
    XtViX = X.T @ Vi @ X
    b = np.linalg.solve(XtViX, X.T @ Vi @ y)
    r = y - X @ b
    return -0.5 * (
        (n - p) * math.log(r @ Vi @ r) + np.linalg.slogdet(V)[1] + np.linalg.slogdet(XtViX)[1]
    )


def test_reml_matches_marginal_covariance_form():
    rng = np.random.default_rng(7)
    P, per, k = 6, 8, 3
    labels = np.repeat(np.arange(P), per)
    n = labels.size
    t_seg = np.cumsum(rng.uniform(50, 150, P))
    A = rng.standard_normal((n, 1, k))  # one residual component per "sighting"
    y = rng.standard_normal((n, 1))
    st = checks.SegmentStats(
        M=np.stack([A[labels == p, 0].T @ A[labels == p, 0] for p in range(P)]),
        v=np.stack([A[labels == p, 0].T @ y[labels == p, 0] for p in range(P)]),
        zz=float(np.sum(y**2)),
        t=t_seg,
        n_res=n,
        prior=np.zeros((k, k)),
        params=("a", "b", "c"),
    )
    j = 1  # parameter b drifts: b_p = b_0 + random walk; b_0 a fixed effect
    X = A[:, 0, :]
    S = np.zeros((n, P))  # segment indicator times the column of b
    S[np.arange(n), labels] = A[:, 0, j]
    # walk values relative to the first segment: u_p = sum of increments up to p
    dt = np.diff(t_seg)
    Lw = np.tril(np.ones((P - 1, P - 1)))  # u_{1..P-1} = Lw @ increments
    K = Lw @ np.diag(dt) @ Lw.T
    Zr = S[:, 1:]
    ours, direct = [], []
    for tau in (1e-3, 1e-2, 5e-2):
        ours.append(checks.reml(st, [j], np.array([tau]))[0])
        direct.append(_reml_direct(X, Zr, y[:, 0], K, tau))
    # equal up to a constant that does not depend on tau
    np.testing.assert_allclose(np.diff(ours), np.diff(direct), rtol=1e-6, atol=1e-8)
    # and the constant fit is the limit tau -> 0
    assert checks.reml(st, [j], np.array([1e-7]))[0] == pytest.approx(
        checks.reml_constant(st)[0], abs=1e-4
    )


def test_golden_section_finds_the_maximum():
    x, fx = checks._golden_max(lambda v: -((v - 0.3) ** 2), -2.0, 2.0, tol=1e-6)
    assert x == pytest.approx(0.3, abs=1e-5) and fx == pytest.approx(0.0, abs=1e-9)


# --------------------------------------------------------------------------------------------
# Sessions built to fail each check, and a well-specified one that passes them all
# --------------------------------------------------------------------------------------------
def _session(tmp_path, name, scenario, seed=1, sigma_div=None):
    table, truth = simulate(scenario, seed)
    if sigma_div:
        for c in ("sigma_az_arcsec", "sigma_el_arcsec"):
            table[c] = table[c] / sigma_div
    path = tmp_path / f"{name}.csv"
    write_session(table, truth, str(path), force=True)
    return path


def _run(path, tmp_path, *args):
    out = tmp_path / "out.json"
    code = compare.main([str(path), "--json", str(out), "--quiet", "--strict", *args])
    return code, json.loads(out.read_text())


SMALL = dict(n=1500, drift_arcsec_per_sqrt_s={})


def test_well_specified_session_passes_every_check(tmp_path):
    path = _session(tmp_path, "ok", preset("cruise", **SMALL), seed=11)
    code, obj = _run(path, tmp_path)
    ch = obj["checks"]
    assert ch["failed"] == [] and ch["all_passed"] is True, ch["items"]
    assert ch["summary"] == "checks: all passed"
    assert code == 0
    assert set(ch["items"]) == set(checks.CHECK_ORDER) | {"resonance"}  # a ship's run
    assert ch["items"]["noise_level"]["statistic"]["s0"] > 0


def test_wrong_ins_model_is_named_and_auto_picks_the_other(tmp_path, capsys):
    path = _session(tmp_path, "level", preset("cruise", ins_model="level", **SMALL))
    code, obj = _run(path, tmp_path)
    item = obj["checks"]["items"]["ins_model"]
    assert code == compare.STRICT_EXIT == 4
    assert item["status"] == "failed"
    assert "level INS model fits significantly better" in item["message"]
    assert "--ins-model level" in item["advice"]
    assert "warning: model checks failed" in capsys.readouterr().err
    code, obj = _run(path, tmp_path, "--ins-model", "auto", "--methods", "factor_graph")
    assert obj["model"]["ins_model"] == "level"
    assert obj["model"]["auto"]["ins_model"]["chosen"] == "level"
    assert obj["checks"]["items"]["ins_model"]["status"] == "passed"
    assert obj["checks"]["all_passed"], obj["checks"]["failed"]
    assert code == 0


def test_euler_session_keeps_euler_under_auto(tmp_path):
    path = _session(tmp_path, "euler", preset("cruise", **SMALL), seed=2)
    _, obj = _run(path, tmp_path, "--ins-model", "auto", "--methods", "factor_graph")
    assert obj["model"]["ins_model"] == "euler"
    assert obj["model"]["auto"]["ins_model"]["delta_chi2"] < checks.INS_MODEL_DELTA


def test_drift_fit_as_constants_is_named_with_a_random_walk_suggestion(tmp_path):
    sc = preset("drift", n=2400, schuler_amp_arcsec=0.0)
    path = _session(tmp_path, "drift", sc, seed=4)
    code, obj = _run(path, tmp_path)
    item = obj["checks"]["items"]["whiteness"]
    assert code == 4
    assert item["status"] == "failed" and "drift over the session" in item["message"]
    drifting = set(item["drifting"])
    assert {"dpitch", "dheading"} <= drifting
    assert drifting <= {"droll", "dpitch", "dheading", "tilt_stbd", "tilt_bow"}
    assert "--random-walk dpitch=" in item["advice"] and "--knot-s" in item["advice"]
    assert "--random-walk auto" in item["advice"]
    for p, q in item["suggested"]["random_walk"].items():
        assert 0.1 / 3 < q < 0.1 * 3, (p, q)  # the truth is 0.1 arcsec/sqrt(s)
    # a drifting bias is not reported as a wrong INS model
    assert obj["checks"]["items"]["ins_model"]["status"] == "passed"


def test_random_walk_auto_fits_the_drift(tmp_path):
    sc = preset("drift", n=2400, schuler_amp_arcsec=0.0)
    path = _session(tmp_path, "drift", sc, seed=4)
    _, obj = _run(
        path, tmp_path, "--random-walk", "auto", "--prior", "tilt_stbd=0+-5",
        "--methods", "factor_graph",
    )  # fmt: skip
    auto = obj["model"]["auto"]["random_walk"]
    assert set(auto["found"]) >= {"dpitch", "dheading"}
    assert obj["model"]["random_walk"] == auto["found"]
    assert obj["model"]["knot_s"] == auto["knot_s"]
    assert set(obj["estimators"]["factor_graph"]["series"]) == set(auto["found"])


def test_sigma_columns_too_small_fail_the_noise_check(tmp_path):
    sc = preset("cruise", write_sigma=True, **SMALL)
    path = _session(tmp_path, "sigma", sc, seed=5, sigma_div=2.5)
    code, obj = _run(path, tmp_path)
    item = obj["checks"]["items"]["noise_level"]
    assert code == 4
    assert item["status"] == "failed"
    assert item["statistic"]["s0"] == pytest.approx(2.5, rel=0.05)
    assert "understate the noise by a factor 2.5" in item["message"]
    assert "multiply sigma_az_arcsec and sigma_el_arcsec by 2.5" in item["advice"]
    assert "covariance is scaled by s0^2" in item["message"]
    # the EKF uses those sigmas too: its check points at the noise level
    assert "noise-level check" in obj["checks"]["items"]["filter_health"]["advice"]
    _, obj = _run(path, tmp_path, "--trust-sigmas", "--methods", "factor_graph")
    item = obj["checks"]["items"]["noise_level"]
    assert item["status"] == "failed" and "--trust-sigmas" in item["message"]


def test_ekf_driven_to_divergence_is_marked_diverged(tmp_path):
    sc = preset("outliers", ins_model="level", n=1500)
    path = _session(tmp_path, "div", sc, seed=1)
    code, obj = _run(path, tmp_path, "--ins-model", "level")
    # a reference's divergence is reported beside the factor graph's checks and does not
    # decide --strict (issue 25; --strict-references makes it count: tests/test_strict.py)
    assert code == 0
    assert obj["checks"]["failed_references"] == ["filter_health"]
    assert obj["checks"]["failed_delivered"] == []
    assert obj["estimators"]["ekf"]["status"] == "diverged"
    assert obj["estimators"]["ekf"]["params"]  # its numbers stay in the JSON
    item = obj["checks"]["items"]["filter_health"]
    assert item["status"] == "failed" and "ekf" in item["diverged"]
    assert "EKF diverged" in item["message"]
    assert "factor graph" in item["advice"]
    assert obj["checks"]["items"]["outliers"]["status"] == "passed"  # Huber rejected them


def test_outliers_kept_without_a_robust_kernel(tmp_path):
    sc = preset("outliers", n=1500)
    path = _session(tmp_path, "noisy", sc, seed=2)
    code, obj = _run(path, tmp_path, "--robust", "none", "--methods", "factor_graph")
    item = obj["checks"]["items"]["outliers"]
    assert code == 4
    assert item["status"] == "failed" and item["rows"]
    truth_rows = set(json.loads((tmp_path / "noisy.truth.json").read_text())["outlier_rows"])
    assert set(item["rows"]) <= truth_rows  # every row it names is a true outlier
    assert "--robust huber" in item["advice"]


def test_inconsistent_pass_is_listed_by_pass_id(tmp_path):
    table, truth = simulate(preset("cruise", **SMALL), 6)
    bad = table["pass_id"] == table["pass_id"].iloc[400]
    table.loc[bad, "theo_el_deg"] += 20.0 / 3600.0  # one pass 20 arcsec off in elevation
    path = tmp_path / "pass.csv"
    write_session(table, truth, str(path), force=True)
    code, obj = _run(path, tmp_path, "--methods", "factor_graph")
    item = obj["checks"]["items"]["passes"]
    assert item["status"] == "failed"
    assert item["pass_ids"] == [str(table["pass_id"].iloc[400])]


def test_table_starts_with_the_checks_summary(tmp_path, capsys):
    path = _session(tmp_path, "level", preset("cruise", ins_model="level", **SMALL))
    assert compare.main([str(path), "--methods", "factor_graph"]) == 0  # not --strict
    out = capsys.readouterr().out
    first = out.splitlines()[0]
    assert first.startswith("checks: FAILED") and "ins_model" in first
    assert "advice: rerun with --ins-model level" in out


def test_s0_interval_covers_one_at_its_level():
    rng = np.random.default_rng(0)
    dof = 400
    lo, hi = checks.s0_interval(1.0, dof)
    s0 = np.sqrt(rng.chisquare(dof, 20000) / dof)
    inside = np.mean((s0 >= lo) & (s0 <= hi))
    assert inside == pytest.approx(0.99, abs=0.004)
    assert 0 < lo < 1 < hi and ARCSEC > 0


def test_random_walk_auto_shortens_knots_to_the_bridge_error_budget():
    """--random-walk auto keeps the suggested spacing when the bridge RMS q sqrt(knot_s / 6) is
    within half the median knot sigma, else takes the longest round spacing that is."""
    from types import SimpleNamespace

    from inscal_fg.checks import knot_s_within_budget

    def est(sigma):
        return SimpleNamespace(series={"dpitch": [{"t_s": 0.0, "value": 0.0, "sigma": sigma}]})

    # q = 0.1, 60-s knots: bridge 0.316 arcsec; fine beside a knot sigma of 1 arcsec
    assert knot_s_within_budget(est(1.0), {"dpitch": 0.1}, 60.0) == 60.0
    # beside 0.4 arcsec it is not: 6 (0.5 * 0.4 / 0.1)^2 = 24 s, rounded down to 20 s
    assert knot_s_within_budget(est(0.4), {"dpitch": 0.1}, 60.0) == 20.0
    # and the budget holds at the spacing chosen
    assert 0.1 * np.sqrt(20.0 / 6.0) <= 0.5 * 0.4


# --------------------------------------------------------------------------------------------
# An exact fit (issue 25): every sighting the same reading, at distinct times
# --------------------------------------------------------------------------------------------
_ROUND = {  # a hand-made sighting of round numbers: the residuals of its fit are exactly 0
    "pass_id": 1, "theo_az_deg": 30.0, "theo_el_deg": 40.0, "ins_roll_deg": 1.0,
    "ins_pitch_deg": 2.0, "ins_heading_deg": 100.0, "ref_az_deg": 130.1, "ref_el_deg": 40.05,
}  # fmt: skip


def _repeated(tmp_path, name, kind="round", n=40, sigma=False, instruments=()):
    """``n`` copies of one sighting at distinct times (``t_s`` 0, 0.1, ...): the fit of any
    model is exact. ``kind`` "round": :data:`_ROUND` (every residual exactly 0); "sim": row
    100 of a simulated session with its reference written (residuals about 1e-11 arcsec; the
    other INS model's residual sum came out -2e-14)."""
    table, _ = simulate(preset("paper", n=300, write_ref=True), 1)
    out = table.iloc[:n][["t_s"]].copy()
    for c, val in _ROUND.items():
        out[c] = val if kind == "round" else table[c].iloc[100]
    if sigma:
        out["sigma_az_arcsec"] = out["sigma_el_arcsec"] = 3.0
    if instruments:
        out["instrument"] = [instruments[i * len(instruments) // n] for i in range(n)]
    path = tmp_path / f"{name}.csv"
    out.to_csv(path, index=False)
    return path


@pytest.mark.parametrize("sigma", [False, True])
@pytest.mark.parametrize(
    "kind,how",
    [("round", "single"), ("sim", "single"), ("round", "instruments"), ("round", "two_sessions")],
)
def test_an_exact_fit_stops_with_exit_3_and_one_line(tmp_path, capsys, sigma, kind, how):
    """With sigma columns the noise check divided by s0 = 0 (exit 1); on the simulated row the
    INS-model check took the square root of -2e-14 (exit 1, with or without sigma columns):
    the robust scale had hidden the s0 of 1e-11 from the old guard. Now: exit 3, one line."""
    inst = ("A", "B") if how == "instruments" else ()
    paths = [_repeated(tmp_path, "a", kind, sigma=sigma, instruments=inst)]
    if how == "two_sessions":
        paths.append(_repeated(tmp_path, "b", kind, sigma=sigma))
    assert compare.main([*map(str, paths), "--quiet"]) == 3
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "the fit is exact: the residuals are all zero" in err[0]
    assert "no noise level can be estimated" in err[0]
    assert ("sigma columns cannot be tested" in err[0]) == sigma
    assert "Traceback" not in err[0] and "internal error" not in err[0]


@pytest.mark.parametrize("sigma", [False, True])
@pytest.mark.parametrize("how", ["single", "instruments"])
def test_the_checks_themselves_survive_an_exact_fit(tmp_path, monkeypatch, sigma, how):
    """The checks' own guards, with the estimators' stop switched off: s0 = 0 reaches the noise
    check (it divided by it) and the INS-model check (its residual sum rounded below 0)."""
    from inscal_fg import staging

    monkeypatch.setattr(staging, "EXACT_FIT_ARCSEC", 0.0)
    inst = ("A", "B") if how == "instruments" else ()
    path = _repeated(tmp_path, "a", "sim" if how == "single" else "round", sigma=sigma,
                     instruments=inst)  # fmt: skip
    out = tmp_path / "o.json"
    code = compare.main([str(path), "--quiet", "--json", str(out)])
    if not sigma and how == "instruments":  # the estimated noise's own guard (s0_rel = 0)
        assert code == 3
        return
    assert code == 0
    items = json.loads(out.read_text())["checks"]["items"]
    if how == "single":
        ins = items["ins_model"]["statistic"]
        assert ins["chi2_other"] >= 0.0 and ins["chi2"] >= 0.0


def test_noise_check_of_an_exact_fit_is_not_applicable(tmp_path):
    from types import SimpleNamespace

    from inscal_fg.session import read_session

    s = read_session(str(_repeated(tmp_path, "a", sigma=True)))
    est = SimpleNamespace(s0=0.0, info={"dof": 78.0}, rejected_rows=[])
    c = checks.check_noise(s, est)
    assert c.status == "not_applicable" and "the fit is exact" in c.message
