"""Drifting biases (inscal_fg.drift): knots, random-walk factors, batch smoothing, incremental mode.

Independent references: filterpy's Kalman filter and RTS smoother on a linear-Gaussian random
walk (the graph machinery of drift.py without frames.py); numpy's interp for the knot
interpolation; the simulator's truth tracks for the sky solves.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from inscal_fg.errors import EstimationError, InputError
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.report import per_sighting_x
from inscal_fg.session import read_session, session_from_frame

from inscal_fg import drift, factors, kalman_ref, report, simulate

RW = {"droll": 0.1, "dpitch": 0.1, "dheading": 0.1}
MODEL = Model("euler", ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h"))
THEODOLITE = {"tilt_bow": 20.0, "c": 8.0, "b": -5.0, "g": 30.0, "h": -12.0}


# --------------------------------------------------------------------------------------------
# Knots and the layout
# --------------------------------------------------------------------------------------------
def test_knot_layout_interpolation_is_numpy_interp():
    rng = np.random.default_rng(11)
    t = np.sort(rng.uniform(100.0, 1000.0, 500))
    t[-1] = 1000.0
    knots = drift.KnotLayout.covering(t, 60.0)
    tk = knots.times_s()
    assert tk[0] == t[0] and tk[-1] >= t[-1] and tk[-2] < t[-1]
    assert np.allclose(np.diff(tk), 60.0)
    p = rng.normal(size=knots.n_knots)
    j, w = knots.locate(t)
    assert np.all((w >= 0) & (w <= 1))
    np.testing.assert_allclose((1 - w) * p[j] + w * p[j + 1], np.interp(t, tk, p), atol=1e-12)


def test_drift_layout_values_follow_knots_constants_and_schuler():
    """The factors.ParamLayout of drift.py gives, for key values, the per-sighting parameters
    (interpolated knot track + constant + Schuler sin/cos) computed here directly."""
    rng = np.random.default_rng(12)
    model = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "g"))
    dm = drift.drift_model(model, {"eps_n": 0.05, "eps_d": 0.05}, 300.0, schuler=True)
    assert dm.schuler == ("eps_n", "eps_e")
    t = np.sort(rng.uniform(0.0, 7200.0, 300))
    knots = drift.KnotLayout.covering(t, dm.knot_s)
    layout = drift.drift_layout(dm, knots, t)
    v = rng.normal(size=len(layout.keys))
    x = layout.chunk_map(0, t.size).params(v)
    val = dict(zip(layout.labels, v, strict=True))
    tk = knots.times_s()
    om = 2 * np.pi / drift.SCHULER_PERIOD_S
    for jp, name in enumerate(model.params):
        if name in dm.random_walk:
            want = np.interp(t, tk, [val[f"{name}[{j}]"] for j in range(knots.n_knots)])
        else:
            want = np.full(t.size, val[name])
        if name in dm.schuler:
            want = want + val[f"{name}.sin"] * np.sin(om * t) + val[f"{name}.cos"] * np.cos(om * t)
        np.testing.assert_allclose(x[:, jp], want, atol=1e-12, err_msg=name)


# --------------------------------------------------------------------------------------------
# Linear-Gaussian random walk: the graph machinery against filterpy
# --------------------------------------------------------------------------------------------
def _measurement(z: float, h: float, r: float, this, values, H):
    """z = x + h b + noise(r), a scalar; keys (x_j, b)."""
    x = values.atVector(this.keys()[0])[0]
    b = values.atVector(this.keys()[1])[0]
    if H is not None:
        H[0] = np.array([[1.0 / r]])
        H[1] = np.array([[h / r]])
    return np.array([(x + h * b - z) / r])


def _linear_case(seed: int, n: int = 40):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.5, 3.0, n))
    q, r = 0.4, 0.7
    h = np.sin(0.7 * t) + 0.3
    truth = np.cumsum(rng.normal(0.0, q * np.sqrt(np.diff(t, prepend=t[0]))))
    z = truth + 1.5 * h + rng.normal(0.0, r, n)
    m0, s0 = np.array([0.2, -0.1]), np.array([2.0, 3.0])
    return t, q, r, h, z, m0, s0


def _filterpy(t, q, r, h, z, m0, s0):
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = m0.copy()
    kf.P = np.diag(s0**2)
    dt = np.diff(t, prepend=t[0])  # the first predict is the identity: the prior is at t_0
    Fs = [np.eye(2)] * len(t)
    Qs = [np.diag([q * q * d, 0.0]) for d in dt]
    Hs = [np.array([[1.0, hh]]) for hh in h]
    Rs = [np.array([[r * r]])] * len(t)
    xf, Pf, _, _ = kf.batch_filter(z, Fs=Fs, Qs=Qs, Hs=Hs, Rs=Rs)
    xs, Ps, _, _ = kf.rts_smoother(xf, Pf, Fs=Fs, Qs=Qs)
    return xf, Pf, xs, Ps


X = gtsam.symbol_shorthand.X
B = gtsam.symbol("b", 0)


def _priors(m0, s0):
    return [
        gtsam.PriorFactorVector(X(0), m0[:1], gtsam.noiseModel.Isotropic.Sigma(1, s0[0])),
        gtsam.PriorFactorVector(B, m0[1:], gtsam.noiseModel.Isotropic.Sigma(1, s0[1])),
    ]


def test_linear_random_walk_batch_equals_rts_smoother():
    t, q, r, h, z, m0, s0 = _linear_case(21)
    _, _, xs, Ps = _filterpy(t, q, r, h, z, m0, s0)
    n = t.size
    graph = gtsam.NonlinearFactorGraph()
    for f in _priors(m0, s0) + drift.random_walk_factors([X(j) for j in range(n)], t, q):
        graph.add(f)
    for j in range(n):
        noise = gtsam.noiseModel.Unit.Create(1)
        graph.add(gtsam.CustomFactor(noise, [X(j), B], partial(_measurement, z[j], h[j], r)))
    init = gtsam.Values()
    for j in range(n):
        init.insert(X(j), np.zeros(1))
    init.insert(B, np.zeros(1))
    result = gtsam.GaussNewtonOptimizer(graph, init).optimize()
    marg = gtsam.Marginals(graph, result)
    est = np.array([result.atVector(X(j))[0] for j in range(n)])
    var = np.array([marg.marginalCovariance(X(j))[0, 0] for j in range(n)])
    scale = np.max(np.abs(xs[:, 0]))
    np.testing.assert_allclose(est, xs[:, 0], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(result.atVector(B)[0], xs[0, 1], rtol=1e-9)
    np.testing.assert_allclose(var, Ps[:, 0, 0], rtol=1e-9)
    np.testing.assert_allclose(marg.marginalCovariance(B)[0, 0], Ps[0, 1, 1], rtol=1e-9)


@pytest.mark.parametrize("lag_s", [None, 6.0])
def test_linear_random_walk_incremental_equals_kalman_filter(lag_s):
    """IncrementalRunner (IncrementalFixedLagSmoother, the constant key's timestamp refreshed):
    after each measurement the newest state and the constant equal the Kalman filter's, with
    the whole history kept or with a window of a few states (marginalization exact here)."""
    t, q, r, h, z, m0, s0 = _linear_case(22)
    xf, Pf, _, _ = _filterpy(t, q, r, h, z, m0, s0)
    left: list[int] = []
    runner = drift.IncrementalRunner(lag_s, constant_keys=[B], on_marginalize=left.append)
    for j in range(t.size):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if j == 0:
            for f in _priors(m0, s0):
                graph.add(f)
            values.insert(B, np.zeros(1))
        else:
            for f in drift.random_walk_factors([X(j - 1), X(j)], t[j - 1 : j + 1], q):
                graph.add(f)
        noise = gtsam.noiseModel.Unit.Create(1)
        graph.add(gtsam.CustomFactor(noise, [X(j), B], partial(_measurement, z[j], h[j], r)))
        values.insert(X(j), np.zeros(1))
        runner.update(graph, values, {X(j): float(t[j]), B: float(t[j])}, float(t[j]))
        est = runner.estimate()
        assert est.atVector(X(j))[0] == pytest.approx(xf[j, 0], rel=1e-9, abs=1e-12)
        assert est.atVector(B)[0] == pytest.approx(xf[j, 1], rel=1e-9, abs=1e-12)
        assert runner.marginal_covariance(X(j))[0, 0] == pytest.approx(Pf[j, 0, 0], rel=1e-9)
        assert runner.marginal_covariance(B)[0, 0] == pytest.approx(Pf[j, 1, 1], rel=1e-9)
    if lag_s is None:
        assert not left
    else:  # the window really moved, and the constant never left it
        assert len(left) > t.size // 2 and B not in left
        assert len(runner.smoother.timestamps()) < t.size // 2


# --------------------------------------------------------------------------------------------
# Sky sessions
# --------------------------------------------------------------------------------------------
def _drift_session(seed: int, **overrides):
    settings = dict(
        sky="fixed",
        ref_az_deg=(0.0, 90.0, 180.0, 270.0),
        ref_el_deg=(40.0, 30.0, 50.0, 35.0),
        n=2400,
        rate_hz=2.0,
        drift_knot_s=5.0,
        schuler_amp_arcsec=0.0,
        params_arcsec={"droll": 40.0, "dpitch": -25.0, "dheading": 60.0, **THEODOLITE},
    )
    settings.update(overrides)
    table, truth = simulate.simulate(simulate.preset("drift", **settings), seed=seed)
    return session_from_frame(table), truth


def _track_rms_arcsec(est, session, truth, names) -> dict[str, float]:
    x = np.atleast_2d(per_sighting_x(est, session.t_s))
    x = np.broadcast_to(x, (session.n, est.model.k))
    tv = simulate.truth_values(truth, session.t_s, names)
    return {
        n: float(np.sqrt(np.mean((x[:, est.model.index(n)] / ARCSEC - tv[n]) ** 2))) for n in names
    }


@pytest.fixture(scope="module")
def drifting():
    return _drift_session(5)


def test_incremental_final_estimate_matches_batch(drifting):
    session, _ = drifting
    kw = dict(robust="none", sigma_arcsec=3.0, schuler=True)
    batch = drift.solve_drift(session, MODEL, RW, 60.0, **kw)
    inc = drift.solve_drift(session, MODEL, RW, 60.0, incremental=True, **kw)
    sb, si = batch.sigma(), inc.sigma()
    assert inc.info["updates"] > 5 and inc.history["x"].shape == (len(inc.history["n"]), MODEL.k)
    np.testing.assert_allclose(inc.x, batch.x, rtol=0, atol=1e-4 * ARCSEC)
    np.testing.assert_allclose(si, sb, rtol=1e-8)
    for name in RW:
        vb = np.array([p["value"] for p in batch.series[name]])
        vi = np.array([p["value"] for p in inc.series[name]])
        np.testing.assert_allclose(vi, vb, rtol=0, atol=1e-4)
        sgb = np.array([p["sigma"] for p in batch.series[name]])
        sgi = np.array([p["sigma"] for p in inc.series[name]])
        np.testing.assert_allclose(sgi, sgb, rtol=1e-8)
    # fed live in three pieces (online use): the same answer
    dm = drift.drift_model(MODEL, RW, 60.0, schuler=True)
    online = drift.IncrementalDrift(dm, sigma_arcsec=3.0)
    for part in np.array_split(np.arange(session.n), 3):
        online.add(session.subset(part))
        x_now, sig_now = online.current()
        assert np.all(np.isfinite(x_now)) and np.all(sig_now > 0)
    pieces = online.finish()
    np.testing.assert_allclose(pieces.x, batch.x, rtol=0, atol=1e-4 * ARCSEC)
    with pytest.raises(InputError, match="time order"):
        online.add(session.subset(np.arange(10)))
    # the current estimate after the last chunk is the final one (up to ISAM2's last steps)
    np.testing.assert_allclose(inc.history["x"][-1], inc.x, rtol=0, atol=0.01 * ARCSEC)
    # a finite window: old knots are marginalized out at the linearization point they had
    # then (the constants not yet converged), which moves the final estimate a little; less
    # the longer the window (measured: 2.3 % of sigma at 10 min, 0.04 % at 20 min)
    moved = {}
    for lag_s in (600.0, 1200.0):
        lag = drift.solve_drift(session, MODEL, RW, 60.0, incremental=True, lag_s=lag_s, **kw)
        assert lag.info["marginalized_keys"] > 3 * 15
        moved[lag_s] = np.max(np.abs(lag.x - batch.x) / sb)
    assert moved[1200.0] < 0.01 and moved[1200.0] < moved[600.0]


def test_smoothed_track_beats_forward_ekf_and_paper(drifting):
    """On a drifting session the smoother's track error is below the forward EKF's (same
    random-walk model and noise) and the paper pipeline's (given the true theodolite), and its
    per-knot sigmas describe its actual errors."""
    session, truth = drifting
    smooth = drift.solve_drift(session, MODEL, RW, 60.0)
    ekf = kalman_ref.ekf(session, MODEL, random_walk=RW, sigma_arcsec=3.0)
    paper = kalman_ref.paper_pipeline(session, theodolite_arcsec=THEODOLITE)
    e_s = _track_rms_arcsec(smooth, session, truth, RW)
    e_k = _track_rms_arcsec(ekf, session, truth, RW)
    e_p = _track_rms_arcsec(paper, session, truth, RW)
    for name in RW:
        assert e_s[name] < e_k[name] and e_s[name] < e_p[name], (name, e_s, e_k, e_p)
    # honest sigmas: normalized knot errors have an RMS near 1
    z = []
    for name in RW:
        pts = smooth.series[name]
        tk = np.array([p["t_s"] for p in pts])
        tv = simulate.truth_values(truth, tk, [name])[name]
        z += [(p["value"] - v) / p["sigma"] for p, v in zip(pts, tv, strict=True)]
    assert 0.5 < float(np.sqrt(np.mean(np.square(z)))) < 1.6
    # the noise level was estimated (no sigma in the session) and is near the simulated 3"
    assert smooth.info["noise"].startswith("estimated")
    assert smooth.info["sigma_sky_arcsec"] == pytest.approx(3.0, rel=0.05)
    # also once the filter has settled (its start-up transient left out). Here the theodolite
    # is known to both, so the comparison is on tracking alone: in the joint fit a walk's
    # common offset trades with a weakly separable constant (dpitch with tilt_bow), a random
    # error of about its sigma for either method, which one seed cannot rank.
    ins = Model("euler", tuple(RW))
    late = session.subset(session.t_s > session.t_s[0] + 600.0)
    smooth = drift.solve_drift(session, ins, RW, 60.0, fixed=THEODOLITE)
    ekf = kalman_ref.ekf(session, ins, random_walk=RW, sigma_arcsec=3.0, fixed_arcsec=THEODOLITE)
    # both record the held values, which the report and the checks evaluate the model with
    held = {k: v * ARCSEC for k, v in THEODOLITE.items()}
    assert report.fixed_of(smooth) == report.fixed_of(ekf) == held
    e_s = _track_rms_arcsec(smooth, late, truth, RW)
    e_k = _track_rms_arcsec(ekf, late, truth, RW)
    for name in RW:
        assert e_s[name] < e_k[name], (name, e_s, e_k)


def test_level_model_drift_track_is_honest():
    """The level INS model (platform errors eps_n eps_e eps_d drifting): the smoothed track's
    knot errors are consistent with its sigmas and far below the drift itself."""
    session, truth = _drift_session(
        9,
        ins_model="level",
        drift_arcsec_per_sqrt_s={"eps_n": 0.1, "eps_e": 0.1, "eps_d": 0.1},
        params_arcsec={"eps_n": 30.0, "eps_e": -20.0, "eps_d": 40.0, **THEODOLITE},
    )
    model = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"))
    rw = {"eps_n": 0.1, "eps_e": 0.1, "eps_d": 0.1}
    est = drift.solve_drift(session, model, rw, 60.0)
    z, spread = [], []
    for name in rw:
        pts = est.series[name]
        tk = np.array([p["t_s"] for p in pts])
        tv = simulate.truth_values(truth, tk, [name])[name]
        z += [(p["value"] - v) / p["sigma"] for p, v in zip(pts, tv, strict=True)]
        spread.append(np.std(tv))
    assert 0.5 < float(np.sqrt(np.mean(np.square(z)))) < 1.6
    e = _track_rms_arcsec(est, session, truth, rw)
    for name, s in zip(rw, spread, strict=True):
        assert e[name] < 0.5 * s


def test_schuler_amplitudes_recovered():
    """Constant INS level errors plus an 84.4-min oscillation (no random walk): the fitted sin/cos
    pair agrees with a least-squares fit of the simulator's truth track, within 3 sigma."""
    session, truth = _drift_session(
        7, n=2400, rate_hz=1.0, drift_arcsec_per_sqrt_s={}, schuler_amp_arcsec=20.0
    )
    est = drift.solve_drift(session, MODEL, {}, 60.0, schuler=True, sigma_arcsec=3.0)
    om = 2 * np.pi / drift.SCHULER_PERIOD_S
    for name in ("droll", "dpitch"):
        tk = np.asarray(truth["series"][name]["t_s"])
        vk = np.asarray(truth["series"][name]["value"])
        A = np.stack([np.ones_like(tk), np.sin(om * tk), np.cos(om * tk)], 1)
        _, a_sin, a_cos = np.linalg.lstsq(A, vk, rcond=None)[0]
        got = est.info["schuler"][name]
        assert abs(got["sin_arcsec"] - a_sin) < 3 * got["sin_sigma_arcsec"]
        assert abs(got["cos_arcsec"] - a_cos) < 3 * got["cos_sigma_arcsec"]
        assert got["sin_sigma_arcsec"] < 0.2 * np.hypot(a_sin, a_cos)


def test_robust_drift_solve_rejects_outliers():
    """5 % misidentified stars: the robust smoother rejects them and then equals the oracle (a
    least-squares smoother given only the clean sightings); least squares on all breaks."""
    session, truth = _drift_session(5, outlier_fraction=0.05)
    robust = drift.solve_drift(session, MODEL, RW, 60.0)
    plain = drift.solve_drift(session, MODEL, RW, 60.0, robust="none")
    outliers = set(truth["outlier_rows"])
    assert len(outliers) > 50
    assert set(robust.rejected_rows) == outliers
    big = [np.hypot(r["daz_arcsec"], r["del_arcsec"]) for r in robust.info["rejected"]]
    assert len(big) == len(outliers) and min(big) > 0.1 * 3600 * 0.9  # 0.1-1 deg off
    clean = np.isin(session.row, list(outliers), invert=True)
    oracle = drift.solve_drift(session.subset(clean), MODEL, RW, 60.0, robust="none")
    np.testing.assert_allclose(robust.x, oracle.x, rtol=0, atol=1e-3 * ARCSEC)
    tukey = drift.solve_drift(session, MODEL, RW, 60.0, robust="tukey")
    assert set(tukey.rejected_rows) == outliers
    np.testing.assert_allclose(tukey.x, oracle.x, rtol=0, atol=1e-3 * ARCSEC)
    e_o = _track_rms_arcsec(oracle, session, truth, RW)
    e_n = _track_rms_arcsec(plain, session, truth, RW)
    for name in RW:
        assert e_n[name] > 3.0 * e_o[name]


# --------------------------------------------------------------------------------------------
# People-facing errors
# --------------------------------------------------------------------------------------------
def test_bad_declarations_are_input_errors(drifting):
    session, _ = drifting
    with pytest.raises(InputError, match="tilt_stbd"):
        drift.solve_drift(session, MODEL, {"tilt_stbd": 0.1}, 60.0)
    with pytest.raises(InputError, match="positive"):
        drift.solve_drift(session, MODEL, {"droll": -1.0}, 60.0)
    with pytest.raises(InputError, match="knot"):
        drift.solve_drift(session, MODEL, RW, 0.0)
    with pytest.raises(InputError, match="NAME=Q"):
        drift.parse_random_walk(["droll:0.1"])
    assert drift.parse_random_walk(["droll=0.1", " dpitch = 2"]) == {"droll": 0.1, "dpitch": 2.0}
    with pytest.raises(InputError, match="Schuler"):
        drift.solve_drift(session, MODEL, RW, 60.0, schuler=["dheading"])
    with pytest.raises(InputError, match="lag"):
        drift.IncrementalDrift(drift.drift_model(MODEL, RW, 60.0), lag_s=60.0)
    with pytest.raises(InputError, match="noise level"):
        drift.IncrementalDrift(drift.drift_model(MODEL, RW, 60.0)).add(session)


def test_unobservable_combination_is_gauged_as_in_every_run(drifting):
    """droll and tilt_stbd enter the euler model as one combination. The drift solve used to
    refuse it; it is now the one solver's case (factors.solve_problem), which holds a null
    direction with a gauge prior and reports it as every run does: both undetermined (no
    sigma), their determined combination listed, the other parameters determined."""
    session, _ = drifting
    model = Model("euler", ("droll", "dpitch", "dheading", "tilt_stbd"))
    est = drift.solve_drift(session, model, RW, 60.0)
    assert est.status() == ["undetermined", "determined", "determined", "undetermined"]
    pa = est.params_arcsec()
    assert pa["droll"]["sigma"] is None and pa["dheading"]["sigma"] < 2.0
    combos = [c["expression"] for c in est.identifiability["determined_combinations"]]
    assert combos == ["droll - tilt_stbd"]
    # the degenerate scenario: constant heading, level INS model: the constant solve's
    # combinations, and its advice, with eps_n a random walk
    table, _ = simulate.simulate(simulate.preset("degenerate", n=600), seed=1)
    level = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "g", "h"))
    est = drift.solve_drift(session_from_frame(table), level, {"eps_n": 0.1}, 60.0)
    const = factors.solve(session_from_frame(table), level)
    assert est.identifiability["undetermined"] == const.identifiability["undetermined"]
    combos = [c["expression"] for c in est.identifiability["determined_combinations"]]
    assert combos == [c["expression"] for c in const.identifiability["determined_combinations"]]
    assert "eps_n - 0.707 tilt_bow - 0.707 tilt_stbd" in combos
    assert any("other headings" in n for n in est.identifiability["notes"])


def test_constant_solve_is_the_limit_of_a_stiff_random_walk(drifting):
    """As the intensity goes to zero the random walks become constants: the smoother's answer
    tends to the constant factor-graph solve's (factors.solve, least squares), the difference
    shrinking like q^2 (the variance the walk is allowed)."""
    session, _ = drifting
    const = factors.solve(session, MODEL, robust="none")
    sig = const.sigma()
    moved = {}
    for q in (1e-3, 1e-4):
        stiff = drift.solve_drift(session, MODEL, {n: q for n in RW}, 600.0, robust="none")
        moved[q] = np.max(np.abs(stiff.x - const.x) / sig)
    assert moved[1e-4] < 0.01
    assert moved[1e-4] / moved[1e-3] == pytest.approx(1e-2, rel=0.2)
    np.testing.assert_allclose(stiff.sigma(), sig, rtol=0.01)


def test_coarse_knots_are_flagged(drifting):
    """Knots so coarse that the walk's excursion from the straight line between them (RMS
    q sqrt(knot_s / 6)) rivals the knot sigma make the sigmas optimistic: said in plain words."""
    session, _ = drifting
    coarse = drift.solve_drift(session, MODEL, RW, 900.0, robust="none", sigma_arcsec=3.0)
    knot_warnings = [w for w in coarse.info["warnings"] if "--knot-s" in w]
    assert len(knot_warnings) == 3
    # the bridge misfit also shows as extra noise: s0 above 1, named, and applied
    assert coarse.info["noise_level"]["s0"] > 1.0
    others = [w for w in coarse.info["warnings"] if w not in knot_warnings]
    assert all("s0 =" in w for w in others)
    assert coarse.info["interpolation_rms_arcsec"]["droll"] == pytest.approx(0.1 * np.sqrt(150))
    fine = drift.solve_drift(session, MODEL, RW, 20.0, robust="none", sigma_arcsec=3.0)
    assert fine.info["warnings"] == []
    # the knots are not free unknowns: the between-factors determine part of them, and the
    # sightings' degrees of freedom count only the rest (Foerstner's redundancy); counting every
    # knot made s0 1.08 here, a false "sigmas too small"
    nl = fine.info["noise_level"]
    n_unknowns = drift._n_unknowns(
        drift.drift_model(MODEL, RW, 20.0), drift.KnotLayout.covering(session.t_s, 20.0)
    )
    assert 2 * session.n - n_unknowns < nl["dof"] < 2 * session.n
    assert abs(nl["s0"] - 1.0) < 0.03 and not nl["above"] and not nl["applied"]


def test_priors_combine_with_the_data_and_results_are_json_ready(drifting):
    """A prior on a random walk acts on its first knot (a filter's initial state); on a
    constant as usual. Either way the marginal posterior is the Gaussian combination of the
    data's marginal with the prior (exact for a prior on one quantity). Info is plain JSON."""
    import json

    session, _ = drifting
    kw = dict(robust="none", sigma_arcsec=3.0)
    free = drift.solve_drift(session, MODEL, RW, 60.0, **kw)
    cases = {
        "h": (lambda e: e.params_arcsec()["h"], -11.0, 0.1),
        "droll": (lambda e: e.series["droll"][0], 45.0, 0.3),
    }
    for name, (read, value, sigma) in cases.items():
        est = drift.solve_drift(session, MODEL, RW, 60.0, priors={name: (value, sigma)}, **kw)
        d = read(free)
        w_d, w_p = 1.0 / d["sigma"] ** 2, 1.0 / sigma**2
        got = read(est)
        assert got["value"] == pytest.approx(
            (w_d * d["value"] + w_p * value) / (w_d + w_p), abs=1e-4
        )
        assert got["sigma"] == pytest.approx((w_d + w_p) ** -0.5, rel=1e-5)
    json.dumps({"info": est.info, "series": est.series, "ident": est.identifiability})
    with pytest.raises(InputError, match="tilt_stbd"):
        drift.solve_drift(session, MODEL, RW, 60.0, priors={"tilt_stbd": (0.0, 1.0)})


def test_command_line_batch_and_incremental(tmp_path, capsys):
    """python -m inscal_fg.drift: the batch smoother and the incremental replay, their JSON and
    knot CSV; bad options are one-line errors with exit code 2."""
    import json

    import pandas as pd

    table, truth = simulate.simulate(
        simulate.preset("drift", sky="fixed", n=1200, rate_hz=2.0, params_arcsec={"droll": 30.0}),
        seed=3,
    )
    path = str(tmp_path / "s.csv")
    simulate.write_session(table, truth, path)
    common = [path, "--params", "droll,dpitch,dheading,tilt_bow,g,h"]
    common += ["--random-walk", "droll=0.1", "--random-walk", "dpitch=0.1"]
    out_json, out_csv = tmp_path / "e.json", tmp_path / "k.csv"
    assert drift.main(common + ["--json", str(out_json), "--series", str(out_csv)]) == 0
    text = capsys.readouterr().out
    assert "factor_graph_smoother" in text and "random walk" in text
    est = json.loads(out_json.read_text())
    knots = pd.read_csv(out_csv)
    assert list(knots.columns)[:3] == ["t_s", "droll_arcsec", "droll_sigma_arcsec"]
    assert len(knots) == len(est["series"]["droll"]) == est["info"]["n_knots"]
    assert drift.main(common + ["--incremental", "--every-s", "600"]) == 0
    text = capsys.readouterr().out
    assert text.count("  t = ") >= 2 and "factor_graph_incremental" in text
    assert "noise level estimated by a batch solve" in text
    assert drift.main(common + ["--random-walk", "droll"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --random-walk") and len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------------------------
# The whole sky pipeline on a linear case: theodolite zero offsets g, h enter exactly linearly
# --------------------------------------------------------------------------------------------
def _linear_sky_case(seed: int, n_knots: int = 25, per_knot: int = 3, knot_s: float = 30.0):
    """Sightings at knot times only (w = 0), model (g, h): the sky residual is exactly linear,
    ``(daz cos el, del) = -(g cos el, h) + noise``, so the drift graph is a linear-Gaussian
    random walk (h) plus a constant (g), which filterpy can filter and smooth."""
    from inscal_fg.frames import predict_reading
    from inscal_fg.session import Session

    rng = np.random.default_rng(seed)
    n = n_knots * per_knot
    t = np.repeat(100.0 + knot_s * np.arange(n_knots), per_knot)
    q, sigma, g_true = 0.2, 2.0, 25.0  # arcsec/sqrt(s), arcsec, arcsec
    h_knots = -10.0 + np.cumsum(np.r_[0.0, rng.normal(0, q * np.sqrt(knot_s), n_knots - 1)])
    ref_az = rng.uniform(0, 2 * np.pi, n)
    ref_el = np.deg2rad(rng.uniform(20, 70, n))
    heading = rng.uniform(0, 2 * np.pi, n)
    model = Model("euler", ("g", "h"))
    x = np.stack([np.full(n, g_true), np.repeat(h_knots, per_knot)], 1) * ARCSEC
    zero = np.zeros(n)
    az, el, _ = predict_reading(ref_az, ref_el, zero, zero, heading, x, model)
    az_t, el_t, _ = predict_reading(ref_az, ref_el, zero, zero, heading, np.zeros(2), model)
    el = el + rng.normal(0, sigma, n) * ARCSEC
    az = az + rng.normal(0, sigma, n) * ARCSEC / np.cos(el)
    session = Session(
        path=None, row=np.arange(2, n + 2), t_s=t, theo_az=az, theo_el=el, roll=zero,
        pitch=zero, heading=heading, ref_az=ref_az, ref_el=ref_el,
    )  # fmt: skip
    # the Kalman filter's view, arcsec: state [h, g], z = H x + v
    daz = (np.angle(np.exp(1j * (az - az_t)))) * np.cos(el) / ARCSEC
    z = np.stack([daz, (el - el_t) / ARCSEC], 1)
    Hs = [np.array([[0.0, np.cos(e)], [1.0, 0.0]]) for e in el]
    return session, model, t, z, Hs, q, sigma, knot_s


def _filterpy_sky(t, z, Hs, q, sigma, prior):
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.x = np.array([prior["h"][0], prior["g"][0]])
    kf.P = np.diag([prior["h"][1] ** 2, prior["g"][1] ** 2])
    dt = np.diff(t, prepend=t[0])
    Fs = [np.eye(2)] * len(t)
    Qs = [np.diag([q * q * d, 0.0]) for d in dt]
    Rs = [np.eye(2) * sigma**2] * len(t)
    xf, Pf, _, _ = kf.batch_filter(z, Fs=Fs, Qs=Qs, Hs=Hs, Rs=Rs)
    xs, Ps, _, _ = kf.rts_smoother(xf, Pf, Fs=Fs, Qs=Qs)
    return xf, Pf, xs, Ps


def test_sky_pipeline_equals_rts_smoother_and_kalman_filter():
    """drift.solve_drift (layout, chunk factors of factors.py over frames.py, between-factors,
    priors, Marginals) = filterpy's RTS smoother; IncrementalDrift's current estimate after each
    knot = filterpy's Kalman filter, and its newest-knot sigma = the filter's prediction; with
    and without a window (1e-9 relative)."""
    session, model, t, z, Hs, q, sigma, knot_s = _linear_sky_case(31)
    prior = {"h": (0.0, 30.0), "g": (0.0, 60.0)}
    xf, Pf, xs, Ps = _filterpy_sky(t, z, Hs, q, sigma, prior)
    last = np.flatnonzero(np.r_[t[1:] != t[:-1], True])  # the last sighting at each knot time
    est = drift.solve_drift(
        session, model, {"h": q}, knot_s, priors=prior, robust="none", sigma_arcsec=sigma
    )
    h = np.array([p["value"] for p in est.series["h"]])
    h_sig = np.array([p["sigma"] for p in est.series["h"]])
    np.testing.assert_allclose(h, xs[last, 0], rtol=1e-9, atol=1e-9 * np.abs(xs[:, 0]).max())
    np.testing.assert_allclose(h_sig, np.sqrt(Ps[last, 0, 0]), rtol=1e-9)
    g_est = est.params_arcsec()["g"]
    assert g_est["value"] == pytest.approx(xs[0, 1], rel=1e-9)
    assert g_est["sigma"] == pytest.approx(np.sqrt(Ps[0, 1, 1]), rel=1e-9)
    per_knot = last[0] + 1
    dm = drift.drift_model(model, {"h": q}, knot_s)
    for lag_s in (None, 3 * knot_s):
        inc = drift.IncrementalDrift(
            dm, priors=prior, sigma_arcsec=sigma, chunk_size=per_knot, lag_s=lag_s
        )
        inc.add(session)
        hist_x = np.array(inc.history["x"]) / ARCSEC
        hist_s = np.array(inc.history["sigma"]) / ARCSEC
        assert hist_x.shape[0] == last.size
        np.testing.assert_allclose(hist_x[:, 1], xf[last, 0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(hist_x[:, 0], xf[last, 1], rtol=1e-9)
        np.testing.assert_allclose(hist_s[:, 0], np.sqrt(Pf[last, 1, 1]), rtol=1e-9)
        # the newest knot lies one interval ahead: the filter's prediction (last knot: itself)
        pred = Pf[last, 0, 0] + np.r_[np.full(last.size - 1, q * q * knot_s), 0.0]
        np.testing.assert_allclose(hist_s[:, 1], np.sqrt(pred), rtol=1e-9)
        final = inc.finish()
        assert final.params_arcsec()["g"]["value"] == pytest.approx(xs[0, 1], rel=1e-9)


def test_identifiability_extents_carry_the_final_noise_level(drifting):
    """Issue 12: with random walks the identifiability report is made at the answer with the
    estimated noise level, so its extents scale with s0 (they used to be those of a nominal
    1-arcsec noise: 0.42 printed beside c +- 2.44). Two sessions differing only by a noise
    level 3 times larger: the extents scale by about 3 (the estimated s0 ratio)."""
    base, _ = drifting
    loud, _ = _drift_session(5, sigma_arcsec=9.0)
    ests = [drift.solve_drift(s, MODEL, RW, 60.0, robust="none") for s in (base, loud)]
    ratio = ests[1].s0 / ests[0].s0
    assert 2.5 < ratio < 3.5
    ext = [
        np.array([w["sigma_arcsec"] for w in e.identifiability["weak_directions"]]) for e in ests
    ]
    assert ext[0].size and ext[0].size == ext[1].size
    np.testing.assert_allclose(ext[1] / ext[0], ratio, rtol=0.1)
    # and they are the size of the reported sigmas, not a nominal noise's
    (w,) = [w for w in ests[0].identifiability["weak_directions"] if "c" in w["loadings"]][:1]
    assert w["sigma_arcsec"] > 0.5 * ests[0].params_arcsec()["c"]["sigma"]


def test_bridge_variance_matches_a_simulated_random_walk():
    """Monte Carlo (seeded): a random walk of intensity q sampled finely over one knot interval
    strays from the straight line between its end values with variance q^2 T w (1 - w)."""
    from inscal_fg.frames import bridge_variance

    rng = np.random.default_rng(20031104)
    q, T, n_steps, n_walks = 0.1, 60.0, 240, 20000
    dt = T / n_steps
    walk = np.concatenate(
        [np.zeros((n_walks, 1)), np.cumsum(rng.normal(0, q * np.sqrt(dt), (n_walks, n_steps)), 1)],
        axis=1,
    )
    w = np.arange(n_steps + 1) / n_steps
    dev = walk - (1 - w) * walk[:, :1] - w * walk[:, -1:]
    for i in (24, 60, 120, 200):  # w = 0.1, 0.25, 0.5, 0.83
        # sampling sigma of a variance from 20000 draws: sqrt(2 / 20000) = 1 %
        assert dev[:, i].var() == pytest.approx(bridge_variance(q, T, w[i]), rel=0.05)
    assert bridge_variance(q, T, np.array([0.0, 1.0])).tolist() == [0.0, 0.0]


# --------------------------------------------------------------------------------------------
# Issue 25: more unknowns than residuals is decided before anything is built
# --------------------------------------------------------------------------------------------
def _never_built(monkeypatch):
    """Make every builder of a random-walk problem raise if it is called at all: the one
    solver's labelled problem (joint._labelled_problem, which a single session's drift solve
    and the joint solve both build, and its random_walk_factors, after its own bound) and
    the incremental mode's parts."""
    from inscal_fg import joint

    def boom(*_a, **_k):
        raise AssertionError("the random-walk problem was built")

    for name in ("drift_layout", "_sighting_factors", "_knot_factors", "random_walk_factors"):
        monkeypatch.setattr(drift, name, boom)
    monkeypatch.setattr(joint, "random_walk_factors", boom)
    monkeypatch.setattr(drift, "_labelled_problem", boom)


@pytest.fixture(scope="module")
def sightings_200(tmp_path_factory):
    """About 200 sightings over 20 s (the size of the issue's run: 198 sightings)."""
    d = tmp_path_factory.mktemp("hopeless")
    table, truth = simulate.simulate(simulate.preset("paper", n=200), seed=2)
    path = d / "s.csv"
    simulate.write_session(table, truth, str(path), force=True)
    two = d / "two.csv"  # the same sightings, read by two instruments in turn: the joint solve
    table["instrument"] = np.where(np.arange(len(table)) % 2 == 0, "A", "B")
    table.to_csv(two, index=False)
    return path, two


HOPELESS = ["--random-walk", "dheading=0.05", "--prior", "tilt_stbd=0+-5", "--knot-s", "1e-3"]


@pytest.mark.parametrize("which", ["single", "instruments"])
def test_more_unknowns_than_residuals_stop_before_the_graph(
    sightings_200, monkeypatch, capsys, which
):
    """198 sightings for 19,709 unknowns ran 555 s at 8.5 GB before the staged estimator said
    so; the counts are known before anything is built: exit 3, one line with the counts and a
    knot spacing that fits, and no builder called (a single session: drift's own count before
    the labelled problem; an instrument column: the joint solve's _random_walks)."""
    from inscal_fg import compare

    path = sightings_200[0] if which == "single" else sightings_200[1]
    _never_built(monkeypatch)
    argv = [str(path), "--quiet", "--methods", "factor_graph", *HOPELESS]
    if which == "instruments":  # 1,991 knots: within the joint solve's knot bound (3,000)
        argv[argv.index("1e-3")] = "0.01"
    assert compare.main(argv) == 3
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), err
    msg = err[0]
    assert "sightings give" in msg and "residuals for" in msg and "unknowns" in msg
    assert "random-walk solve cannot be formed" in msg and "--knot-s" in msg


def test_the_advised_knot_spacing_passes_the_bound():
    from inscal_fg.limits import check_walk_unknowns

    with pytest.raises(EstimationError) as ei:
        check_walk_unknowns(198, 8, [19_701], 1e-3, 19.7)
    msg = str(ei.value)
    assert "198 sightings give 396 residuals for 19,709 unknowns" in msg
    knot = float(msg.split("give --knot-s ")[1].split()[0])
    n_knots = max(1, int(np.ceil(19.7 / knot - 1e-9))) + 1
    check_walk_unknowns(198, 8, [n_knots], knot, 19.7)  # no error
    assert 8 + n_knots < 396
    # nothing to advise about knots when even two knots per walk are too many
    with pytest.raises(EstimationError, match="make fewer parameters random walks"):
        check_walk_unknowns(5, 8, [2], 60.0, 10.0)


def test_the_joint_walks_are_bounded_by_the_knot_limit_too(
    sightings_200, tmp_path, monkeypatch, capsys
):
    """The joint solve had no knot bound at all: two sessions' 40,000 knots were made (and its
    dense null test, identifiability and covariance over every key take keys^2 memory and keys^3
    time: its own bound, 3,000 knots, below the single session's 20,000)."""
    import shutil

    from inscal_fg import compare

    other = tmp_path / "night2.csv"
    shutil.copy(sightings_200[0], other)
    _never_built(monkeypatch)
    argv = [str(sightings_200[0]), str(other), "--quiet", "--per-session", "dheading", *HOPELESS]
    assert compare.main(argv) == 2
    err = capsys.readouterr().err
    assert "exceed the bound of 3000 knot variables of a joint solve" in err
    assert "INSCAL_FG_MAX_JOINT_KNOTS" in err
    # 3,982 knots: within the single-session bound, beyond the joint one
    argv[argv.index("1e-3")] = "0.01"
    assert compare.main(argv) == 2
    assert "3.98e+03 random-walk knots" in capsys.readouterr().err
    monkeypatch.setenv("INSCAL_FG_MAX_JOINT_KNOTS", "5000")  # raised: the counts stop it (exit 3)
    assert compare.main(argv) == 3
    assert "residuals for" in capsys.readouterr().err


def test_random_walk_auto_candidate_fit_stops_before_the_graph(tmp_path, monkeypatch, capsys):
    """--random-walk auto finds two walks on a drifting session; at --knot-s 0.2 its candidate
    fit would have 8,300 knots for 2,000 residuals: stopped by the counts, nothing built."""
    from inscal_fg import compare

    table, truth = simulate.simulate(simulate.preset("drift", n=1000), seed=2)
    path = tmp_path / "d.csv"
    simulate.write_session(table, truth, str(path), force=True)
    _never_built(monkeypatch)
    argv = [str(path), "--quiet", "--methods", "factor_graph", "--random-walk", "auto"]
    assert compare.main(argv + ["--knot-s", "0.2"]) == 3
    msg = capsys.readouterr().err
    assert "1,000 sightings give 2,000 residuals for" in msg and "random walk(s)" in msg


def test_the_qr_fallback_eliminates_a_knot_chain_without_fill(sightings_200):
    """The QR fallback of factors.optimize eliminated in the layout's order, constants first:
    that joins every knot into one dense conditional (20,000 knots: more than 100 s in one C++
    call that holds the GIL, Ctrl-C unheard, gigabytes). In COLAMD's order every conditional
    stays small; the step is the same."""
    session = read_session(str(sightings_200[0]))
    dm = drift.drift_model(Model("euler"), {"dheading": 0.05}, 0.1, ())
    data, _ = drift._sighting_data(session, None)
    knots = drift.KnotLayout.covering(data.t_s, dm.knot_s)
    layout = drift.drift_layout(dm, knots, data.t_s)
    graph = gtsam.NonlinearFactorGraph()
    rstate = factors.RobustState()
    for f in drift._sighting_factors(data, dm, layout, knots, rstate, None, 1000):
        graph.add(f)
    for f in drift._knot_factors(dm, knots, 0, knots.n_knots - 1):
        graph.add(f)
    arcsec = gtsam.noiseModel.Isotropic.Sigma(1, ARCSEC)
    for k in layout.keys:  # a 1-arcsec prior on every key: a determined system (as LM damps)
        graph.add(gtsam.PriorFactorVector(k, np.zeros(1), arcsec))
    lin = graph.linearize(factors._values(layout.keys, np.zeros(len(layout.keys))))
    assert len(layout.keys) == 208

    def widest(ordering) -> int:
        bn = lin.eliminateSequential(ordering, gtsam.EliminateQR)
        return max(len(bn.at(i).keys()) for i in range(bn.size()))

    layout_order = gtsam.Ordering()
    for k in layout.keys:
        layout_order.push_back(k)
    assert widest(layout_order) > 150  # the old order: one conditional over (nearly) every key
    assert widest(factors.qr_ordering(lin, layout.keys)) <= 20  # the constants and a few knots
    d_qr = factors._optimize_qr(lin, layout.keys)
    d_chol = lin.optimize()
    for k in layout.keys:
        assert d_qr.at(k)[0] == pytest.approx(d_chol.at(k)[0], abs=1e-12)


# --------------------------------------------------------------------------------------------
# Issue 22: a single session's random walks are the one solver's one-session case
# --------------------------------------------------------------------------------------------
def test_single_and_joint_random_walks_are_one_track_with_two_conventions(drifting):
    """The batch smoother and a joint solve of the same one session (joint.solve_joint: the
    labelled problem's several-session form) estimate the same knots with the same sigmas; the
    single run's value is that track at the last sighting (its sigma with the walk's bridge
    variance there), the joint run's the track's mean over the sightings, both read off the
    same knots here by interpolation; the constants agree."""
    from inscal_fg import joint

    session, _ = drifting
    kw = dict(robust="huber", priors={"h": (-12.0, 5.0)})
    single = drift.solve_drift(session, MODEL, RW, 60.0, **kw)
    both = joint.solve_joint([session], MODEL, random_walk=RW, knot_s=60.0, **kw)
    t = np.asarray(session.t_s, dtype=float)
    for name in MODEL.params:
        j = MODEL.index(name)
        if name not in RW:
            assert single.x[j] / ARCSEC == pytest.approx(both.value(name)[0], abs=1e-7)
            assert np.sqrt(single.cov[j, j]) / ARCSEC == pytest.approx(
                both.value(name)[1], abs=1e-7
            )
            continue
        a, b = single.series[name], both.series[name]
        assert [p["t_s"] for p in a] == [p["t_s"] for p in b]
        for key in ("value", "sigma"):
            assert np.allclose([p[key] for p in a], [p[key] for p in b], rtol=0, atol=1e-7)
        tk = np.array([p["t_s"] for p in a])
        v = np.array([p["value"] for p in a])
        assert single.x[j] / ARCSEC == pytest.approx(np.interp(t.max(), tk, v), abs=1e-7)
        assert both.value(name)[0] == pytest.approx(np.mean(np.interp(t, tk, v)), abs=1e-7)
    assert single.info["x_at_t_s"] == pytest.approx(float(t.max()))
    assert single.s0 == pytest.approx(both.s0, rel=1e-9)
