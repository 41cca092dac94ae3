"""Gauss-Markov processes of time-varying terms (issue 23, dynamic flexure; docs/drift.md).

The exact discretization (gm1 in closed form, gm2 by Van Loan against the closed form of the
stationary process and against a fine-step simulation), the chain prior against the process's
own covariance at the knots, the linear GTSAM factors against their matrices (analytic and
numerical), the option's parsing and refusals, the simulator's preset and a small recovery
through the one solver and through ``compare``."""

from __future__ import annotations

import json
import math

import gtsam
import numpy as np
import pytest
from inscal_fg.errors import InputError
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import session_from_frame

from inscal_fg import compare, joint
from inscal_fg import process as pr
from inscal_fg import simulate as sim

GM2 = "tilt_bow=gm2:zeta=0.3,period_s=8,sigma_arcsec=4"
GM1 = "ins_roll=gm1:tau_s=600,sigma_arcsec=3"


def _spec(text: str) -> pr.ProcessSpec:
    return next(iter(pr.parse_process([text]).values()))


# --------------------------------------------------------------------------------------------
# the exact discretization
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dt", [0.01, 0.5, 7.0, 600.0])
def test_gm1_is_exact_and_stationary(dt):
    F, Q = pr.gm1_discrete(120.0, 3.0, dt)
    assert F[0, 0] == pytest.approx(math.exp(-dt / 120.0), rel=1e-15)
    assert Q[0, 0] == pytest.approx(9.0 * (1.0 - math.exp(-2.0 * dt / 120.0)), rel=1e-12)
    assert F[0, 0] ** 2 * 9.0 + Q[0, 0] == pytest.approx(9.0, rel=1e-12)  # steady state kept


@pytest.mark.parametrize("zeta,period,dt", [(0.1, 8.0, 0.5), (0.3, 8.0, 0.05), (0.7, 3.0, 2.0)])
def test_gm2_van_loan_matches_the_stationary_closed_form(zeta, period, dt):
    wn = 2.0 * math.pi / period
    F, Q = pr.gm2_discrete(zeta, wn, 4.0, dt)
    from scipy.linalg import expm, solve_continuous_lyapunov

    A = pr.gm2_system(zeta, wn)
    assert np.allclose(F, expm(A * dt), rtol=1e-12, atol=1e-14)
    # the steady state solves A P + P A^T + G q G^T = 0, and is diag(s^2, wn^2 s^2)
    Gq = np.diag([0.0, pr.gm2_intensity(zeta, wn, 4.0)])
    P = solve_continuous_lyapunov(A, -Gq)
    assert np.allclose(P, pr.gm2_steady(wn, 4.0), rtol=1e-10, atol=1e-12)
    # a stationary process: Qd = P - F P F^T exactly
    assert np.allclose(Q, P - F @ P @ F.T, rtol=1e-9, atol=1e-12 * P.max())
    # and two steps are one: F(a+b) = F(b) F(a), Q(a+b) = F(b) Q(a) F(b)^T + Q(b)
    F1, Q1 = pr.gm2_discrete(zeta, wn, 4.0, 0.3 * dt)
    F2, Q2 = pr.gm2_discrete(zeta, wn, 4.0, 0.7 * dt)
    assert np.allclose(F2 @ F1, F, rtol=1e-11, atol=1e-13)
    assert np.allclose(F2 @ Q1 @ F2.T + Q2, Q, rtol=1e-9, atol=1e-12 * P.max())


def test_gm2_q_matches_a_fine_step_simulation():
    """Monte Carlo: 20,000 paths of the continuous equation integrated with 400 small
    Euler-Maruyama steps over dt from x = 0: their covariance is Qd (within 5 standard errors
    and the small-step bias)."""
    zeta, wn, sigma, dt = 0.3, 2.0 * math.pi / 8.0, 4.0, 0.5
    _, Q = pr.gm2_discrete(zeta, wn, sigma, dt)
    rng = np.random.default_rng(23)
    n_paths, steps = 20_000, 400
    h = dt / steps
    q = pr.gm2_intensity(zeta, wn, sigma)
    x = np.zeros(n_paths)
    v = np.zeros(n_paths)
    for _ in range(steps):
        dw = rng.normal(0.0, math.sqrt(q * h), n_paths)
        x, v = x + v * h, v + (-(wn**2) * x - 2.0 * zeta * wn * v) * h + dw
    S = np.cov(np.vstack([x, v]))
    se = np.sqrt((Q**2 + np.outer(np.diag(Q), np.diag(Q))) / n_paths)  # of a Wishart entry
    assert np.all(np.abs(S - Q) < 5.0 * se + 0.02 * np.abs(Q)), (S, Q)


def test_sample_draws_the_stationary_process():
    spec = _spec(GM2)
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 4000.0, 0.5)
    x = pr.sample(spec, t, rng)
    # variance s^2 = 16 and the lag-one autocovariance of the exact process, F P F^T's [0, 0]
    F, _ = spec.transition(0.5)
    lag1 = (F @ spec.steady())[0, 0]
    n_eff = t.size / 20.0  # the correlation time is a few seconds: ~20 samples
    assert np.var(x) == pytest.approx(16.0, abs=5 * 16.0 * math.sqrt(2.0 / n_eff))
    assert np.mean(x[1:] * x[:-1]) == pytest.approx(lag1, abs=5 * 16.0 * math.sqrt(2.0 / n_eff))


GM2_KNOTS = "c=gm2:zeta=0.2,omega_n=1.5,sigma_arcsec=2,knot_s=0.25"


@pytest.mark.parametrize("text", [GM1, GM2, GM2_KNOTS])
def test_the_chain_prior_is_the_process_at_the_knots(text):
    """The information of the whitened blocks (steady-state prior on knot 0, between-factors)
    is exactly the inverse of the stationary process's covariance at the knots (uneven
    spacing included): Cov(s_i, s_j) = F(t_j - t_i) P for j >= i."""
    spec = _spec(text)
    tk = np.cumsum([0.0, 0.3, 0.5, 1.1, 0.2, 0.9]) * spec.spacing()
    m = spec.states
    blocks = pr.chain_blocks(spec, tk, 2.0)
    H = np.zeros((m * tk.size, m * tk.size))
    for r, A in enumerate(blocks):
        cols = np.arange(m) if r == 0 else np.arange(m * (r - 1), m * (r + 1))
        H[np.ix_(cols, cols)] += A.T @ A
    P = spec.steady(2.0)
    C = np.zeros_like(H)
    for i in range(tk.size):
        for j in range(i, tk.size):
            Fij = spec.transition(tk[j] - tk[i], 2.0)[0] if j > i else np.eye(m)
            C[m * j : m * j + m, m * i : m * i + m] = Fij @ P
            C[m * i : m * i + m, m * j : m * j + m] = (Fij @ P).T
    assert np.allclose(H @ C, np.eye(H.shape[0]), atol=1e-8)


# --------------------------------------------------------------------------------------------
# the factors
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n_keys", [1, 2, 3, 4])
def test_linear_factor_jacobian_analytic_and_numerical(n_keys):
    rng = np.random.default_rng(n_keys)
    A = rng.normal(size=(2, n_keys))
    keys = [gtsam.symbol("f", 10 + c) for c in range(n_keys)]
    f = pr.linear_factor(keys, A)
    x = rng.normal(size=n_keys)
    vals = gtsam.Values()
    for k, xi in zip(keys, x, strict=True):
        vals.insert(k, np.array([xi]))
    assert f.error(vals) == pytest.approx(0.5 * float(np.sum((A @ x) ** 2)), rel=1e-12)
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    order = gtsam.Ordering()
    for k in keys:
        order.push_back(k)
    J, b = g.linearize(vals).jacobian(order)
    assert np.allclose(J.T @ J, A.T @ A, atol=1e-12)  # analytic: the factor's information
    assert np.allclose(J.T @ b, -A.T @ A @ x, atol=1e-12)  # at x: the gradient's direction
    h = 1e-6  # numerical: the error's gradient is A^T A x
    grad = np.zeros(n_keys)
    for c in range(n_keys):
        for sgn in (1.0, -1.0):
            v2 = gtsam.Values()
            for i, (k, xi) in enumerate(zip(keys, x, strict=True)):
                v2.insert(k, np.array([xi + (sgn * h if i == c else 0.0)]))
            grad[c] += sgn * f.error(v2) / (2 * h)
    assert np.allclose(grad, A.T @ A @ x, rtol=1e-6, atol=1e-8)


# --------------------------------------------------------------------------------------------
# the option
# --------------------------------------------------------------------------------------------
def test_parse_process_reads_both_kinds():
    got = pr.parse_process([GM2, GM1, "c=gm2:zeta=0.1,omega_n=2,sigma_arcsec=1,knot_s=0.2"])
    assert got["tilt_bow"].kind == "gm2" and got["tilt_bow"].omega_n == pytest.approx(math.pi / 4)
    assert got["tilt_bow"].spacing() == pytest.approx(8.0 / pr.KNOTS_PER_PERIOD)
    assert got["ins_roll"].tau_s == 600.0 and got["ins_roll"].spacing() == 60.0
    assert got["c"].spacing() == 0.2 and got["c"].period_s == pytest.approx(math.pi)


@pytest.mark.parametrize(
    "text,words",
    [
        ("tilt_bow=gm3:zeta=1", "not NAME=gm1"),
        ("tilt_bow", "not NAME=gm1"),
        ("tilt_bow=gm2:zeta=0.1,sigma_arcsec=5", "period_s=S or omega_n"),
        ("tilt_bow=gm2:zeta=0.1,period_s=8,omega_n=1,sigma_arcsec=5", "period_s=S or omega_n"),
        ("tilt_bow=gm2:period_s=8,sigma_arcsec=5", "zeta missing"),
        ("tilt_bow=gm1:tau_s=-3,sigma_arcsec=5", "positive number"),
        ("tilt_bow=gm1:tau_s=3,sigma_arcsec=5,zeta=1", "not a gm1 setting"),
        ("tilt_bow=gm2:auto", "'auto' hyperparameters"),
        ("tilt_bow=gm2:zeta=auto,period_s=8,sigma_arcsec=5", "'auto' hyperparameters"),
    ],
)
def test_parse_process_refuses_in_one_line(text, words):
    with pytest.raises(InputError) as err:
        pr.parse_process([text])
    assert words in str(err.value) and "\n" not in str(err.value)


def test_one_process_per_term():
    with pytest.raises(InputError, match="given twice"):
        pr.parse_process([GM2, GM2.replace("0.3", "0.2")])


# --------------------------------------------------------------------------------------------
# the simulator and a recovery through the one solver
# --------------------------------------------------------------------------------------------
def test_flexure_preset_truth():
    sc = sim.preset("flexure", n=300)
    table, truth = sim.simulate(sc, 4)
    for name in ("tilt_bow", "tilt_stbd"):
        assert truth["params"][name] == sc.params_arcsec[name]  # the constant: the mounting
        assert truth["process"][name]["kind"] == "gm2"
        track = np.asarray(truth["series"][name]["value"]) - sc.params_arcsec[name]
        assert 0.5 < np.std(track) < 12.0 and np.all(np.diff(truth["series"][name]["t_s"]) > 0)
    with pytest.raises(InputError, match="process of 'latency'"):
        sim.preset("flexure", process=("latency=gm1:tau_s=3,sigma_arcsec=1",))


@pytest.fixture(scope="module")
def small_flexure():
    sc = sim.preset("flexure", n=600)
    table, truth = sim.simulate(sc, 11)
    s = session_from_frame(table, path="flex.csv")
    model = Model("euler", ("dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"))
    est = joint.solve_process(s, model, pr.parse_process(list(sc.process)))
    return sc, truth, s, model, est


def test_recovery_of_constants_and_tracks(small_flexure):
    sc, truth, s, model, est = small_flexure
    pa = est.params_arcsec()
    for name in model.params:
        z = (pa[name]["value"] - truth["params_constant"][name]) / pa[name]["sigma"]
        assert abs(z) < 4.0, (name, z)
    assert est.s0 * 1.0 == pytest.approx(sc.sigma_arcsec, rel=0.15)  # noise, process modelled
    for name in ("tilt_bow", "tilt_stbd"):
        rec = est.info["process"][name]
        t = np.array([p["t_s"] for p in rec["series"]])
        v = np.array([p["value"] for p in rec["series"]])
        sd = np.array([p["sigma"] for p in rec["series"]])
        true = np.interp(t, truth["series"][name]["t_s"], truth["series"][name]["value"])
        # one session: the knots' errors share the constant's, so their z RMS is one draw of
        # it; the Monte Carlo calibration is benchmarks/flexure.py's. Here: the track follows
        # the process (its error, the shared offset removed, well below the process's own
        # spread) and its sigmas are not too small
        err = v - true
        assert float(np.sqrt(np.mean((err - err.mean()) ** 2))) < 0.6 * np.std(true), name
        assert float(np.sqrt(np.mean((err / sd) ** 2))) < 2.0, name
        assert rec["constant"]["value"] == pytest.approx(pa[name]["value"])


def test_process_sigma_counts_the_process(small_flexure):
    sc, truth, s, model, est = small_flexure
    from inscal_fg import factors

    const = factors.solve(s, model)
    for name in ("tilt_bow", "tilt_stbd"):
        j = model.index(name)
        assert est.sigma()[j] > 2.0 * const.sigma()[j]


def test_compare_with_process_and_its_refusals(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("INSCAL_FG_CHECK_SCHEMA", "1")
    sc = sim.preset("flexure", n=300)
    table, truth = sim.simulate(sc, 2)
    path = tmp_path / "f.csv"
    sim.write_session(table, truth, str(path))
    out = tmp_path / "f.json"
    base = [str(path), "--params", "dheading,tilt_bow,tilt_stbd,c,g,h", "--methods",
            "factor_graph,ekf"]  # fmt: skip
    rc = compare.main(base + ["--process", GM2, "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "process: tilt_bow gm2" in text and "tilt_bow~" in text
    obj = json.loads(out.read_text())
    rec = obj["parameters"]["tilt_bow"]["process"]
    assert rec["process"]["zeta"] == 0.3 and len(rec["series"]) > 10
    assert obj["model"]["process"]["tilt_bow"]["period_s"] == pytest.approx(8.0)
    fg = obj["estimators"]["factor_graph"]
    assert len(fg["series"]["tilt_bow"]) == len(rec["series"])
    assert "process_note" in obj["estimators"]["ekf"]["details"]
    for extra, words in (
        (["--process", GM2, "--random-walk", "dheading=0.05"], "--process"),
        (["--process", "tilt_bow=gm2:auto"], "give period_s=S"),  # 30 s: no periodogram
        (["--process", "droll=gm1:tau_s=5,sigma_arcsec=1"], "--process"),
        (["--process", GM2, "--ins-model", "auto"], "--process"),
    ):
        rc = compare.main(base + extra + ["--json", str(tmp_path / "x.json")])
        err = capsys.readouterr().err
        errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
        assert rc == 2 and len(errors) == 1 and words in errors[0], err
        assert not (tmp_path / "x.json").exists()


def test_joint_process_per_instrument():
    ((t, tr),) = sim.simulate_ship("two-instruments", 5, n=200)
    s = session_from_frame(t, path="inst.csv")
    model = Model("euler", ("dpitch", "dheading", "tilt_bow", "c", "g", "h"))
    est = joint.solve_joint([s], model, process=pr.parse_process(["tilt_bow@T1=" + GM1[9:]]))
    assert set(est.info["process"]) == {"tilt_bow@T1"}  # that instrument's copy only
    series = est.info["process"]["tilt_bow@T1"]["series"]
    assert len(series) >= 2 and all(p["session"] == 1 for p in series)
    q = est.names.index("tilt_bow@T1")
    assert est.info["process"]["tilt_bow@T1"]["constant"]["value"] == pytest.approx(
        est.x[q] / ARCSEC
    )


def test_knot_states_are_bounded_before_anything_is_built(monkeypatch):
    from inscal_fg.errors import EstimationError

    sc = sim.preset("flexure", n=300)
    table, _ = sim.simulate(sc, 1)
    s = session_from_frame(table, path="f.csv")
    model = Model("euler", ("dheading", "tilt_bow", "tilt_stbd", "c", "g", "h"))
    monkeypatch.setenv("INSCAL_FG_MAX_JOINT_KNOTS", "50")
    with pytest.raises(InputError, match=r"knot states .* exceed the bound of 50.*knot_s="):
        joint.solve_process(s, model, pr.parse_process([GM2]))
    monkeypatch.delenv("INSCAL_FG_MAX_JOINT_KNOTS")
    dense = GM2 + ",knot_s=0.05"  # 2 states every 0.05 s: more unknowns than residuals
    with pytest.raises(EstimationError, match="residuals for .* unknowns"):
        joint.solve_process(s, model, pr.parse_process([dense]))


# --------------------------------------------------------------------------------------------
# the resonance hint (inscal_fg/diagnostics/resonance.py)
# --------------------------------------------------------------------------------------------
def _passes_t(n_pass: int = 8) -> np.ndarray:
    return np.concatenate([30.0 * k + np.arange(0.0, 20.0, 0.1) for k in range(n_pass)])


def test_resonance_hint_false_alarms_on_white_residuals():
    from inscal_fg.resonance import resonance_hint

    t = _passes_t()
    fired = 0
    for seed in range(20):
        r = np.random.default_rng(seed).normal(0.0, 2.0 * ARCSEC, (t.size, 2))
        got = resonance_hint(t, r)
        assert got["status"] in ("passed", "failed") and got["false_alarm"] <= 1.0
        fired += got["status"] == "failed"
    assert fired <= 1  # the level is 0.1 %: one in 20 white sessions is already a lot


def test_resonance_hint_finds_an_oscillation_and_names_the_period():
    from inscal_fg.resonance import resonance_hint

    t = _passes_t()
    rng = np.random.default_rng(3)
    r = rng.normal(0.0, 2.0 * ARCSEC, (t.size, 2))
    r[:, 1] += 1.5 * ARCSEC * np.sin(2.0 * np.pi * t / 8.0 + 0.4)
    got = resonance_hint(t, r)
    assert got["status"] == "failed" and got["period_s"] == pytest.approx(8.0, rel=0.03)
    assert got["amplitude_arcsec"] == pytest.approx(1.5, rel=0.3)
    assert "--process tilt_bow=gm2" in got["advice"]
    assert f"period_s={got['period_s']:.3g}," in got["advice"] and 0 < got["false_alarm"] < 1e-6
    assert resonance_hint(t[:30], r[:30])["status"] == "not_applicable"


def test_resonance_hint_on_flexure_fits(small_flexure):
    """The constant fit of a flexure session leaves the resonance; the process fit does not."""
    from inscal_fg.resonance import resonance_hint
    from inscal_fg.results import per_sighting_x, sky_residuals

    from inscal_fg import factors

    sc, truth, s, model, est = small_flexure
    const = factors.solve(s, model)
    r_const = sky_residuals(s, model, per_sighting_x(const, s.t_s))
    r_proc = sky_residuals(s, model, per_sighting_x(est, s.t_s))
    assert resonance_hint(s.t_s, r_const)["status"] == "failed"
    assert resonance_hint(s.t_s, r_proc)["status"] == "passed"


def test_simulator_process_option(tmp_path, capsys):
    out = tmp_path / "s.csv"
    rc = sim.main(["--scenario", "flexure", "--n", "200", "--out", str(out),
                   "--process", "tilt_bow=gm1:tau_s=20,sigma_arcsec=2"])  # fmt: skip
    assert rc == 0
    truth = json.loads(out.with_suffix(".truth.json").read_text())
    assert truth["process"]["tilt_bow"]["kind"] == "gm1"  # replaced the preset's gm2
    assert truth["process"]["tilt_stbd"]["kind"] == "gm2"  # kept
    rc = sim.main(["--scenario", "cruise", "--out", str(tmp_path / "x.csv"),
                   "--process", "tilt_bow=gm2:auto"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "auto" in err and not (tmp_path / "x.csv").exists()
