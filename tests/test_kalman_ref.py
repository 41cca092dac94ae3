"""Tests of the paper's Kalman pipeline and the error-state EKF (inscal_fg.kalman_ref).

Independent references: filterpy's KalmanFilter / Q_discrete_white_noise (the paper's scalar
recursion), a dense least-squares solve over the whole trajectory (the RTS smoother), closed-form
batch least squares and one Gauss-Newton step (the EKF on linear problems), frames' exact model
and a Bessel-function prediction (the paper's first-order relation), and the simulator's truth.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import session_from_frame
from scipy.special import j0

from inscal_fg import frames, simulate
from inscal_fg import kalman_ref as kr

DEG = np.pi / 180.0


def _session(name: str, seed: int = 1, **overrides):
    table, truth = simulate.simulate(simulate.preset(name, **overrides), seed=seed)
    return session_from_frame(table), truth


def _fixed_sky(**overrides):
    """Cruise-like session on five fixed directions (no catalogue needed)."""
    settings = dict(
        drift_arcsec_per_sqrt_s={},
        sky="fixed",
        ref_az_deg=(0.0, 100.0, 200.0, 300.0, 45.0),
        ref_el_deg=(30.0, 50.0, 70.0, 40.0, 60.0),
    )
    settings.update(overrides)
    return _session("cruise", **settings)


def _close(a: np.ndarray, b: np.ndarray, rtol: float) -> None:
    """Matrices equal to ``rtol`` relative to the largest entry of ``b`` (elementwise relative
    tolerance is meaningless for the near-zero off-diagonal terms of a covariance)."""
    assert np.max(np.abs(a - b)) <= rtol * np.max(np.abs(b)), np.max(np.abs(a - b))


def _deviation_series(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A drifting elevation deviation (deg) sampled at ~10 Hz with jitter, plus noise."""
    dt = 0.1 + 0.02 * rng.random(n)
    t = np.cumsum(dt)
    z = 0.028 + 0.002 * np.sin(2 * np.pi * t / 60.0) + 0.027 * rng.standard_normal(n)
    return z, dt


# --------------------------------------------------------------------------------------------
# The 2-state filter
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dt_s", [0.02, 0.1, 1.0, 3.7])
@pytest.mark.parametrize("sw", [0.082, 0.0015, 2.0])
def test_process_noise_is_random_acceleration_q(dt_s, sw):
    Q = kr.paper_process_noise(dt_s, sw)
    gamma = np.array([dt_s**2 / 2.0, dt_s])  # Gamma = [T^2/2, T]^T
    np.testing.assert_allclose(Q, np.outer(gamma, gamma) * sw**2, rtol=1e-14, atol=0)
    np.testing.assert_allclose(
        Q, Q_discrete_white_noise(dim=2, dt=dt_s, var=sw**2), rtol=1e-14, atol=0
    )
    assert Q[0, 0] == pytest.approx(sw**2 * dt_s**4 / 4, rel=1e-15)
    assert Q[0, 1] == pytest.approx(sw**2 * dt_s**3 / 2, rel=1e-15)
    assert Q[1, 1] == pytest.approx(sw**2 * dt_s**2, rel=1e-15)


@pytest.mark.parametrize("p0_unit", ["deg", "rad", "arcsec"])
@pytest.mark.parametrize(
    "sw, sr",
    [
        (kr.PAPER_LEVEL_SW_DEG, kr.PAPER_LEVEL_SR_DEG),
        (kr.PAPER_HEADING_SW_DEG, kr.PAPER_HEADING_SR_DEG),
    ],
)
def test_scalar_recursion_equals_filterpy_over_2500_steps(p0_unit, sw, sr):
    rng = np.random.default_rng(5)
    z, dt = _deviation_series(rng, 2500)
    xs_a, Ps_a = kr.paper_filter_scalar(z, dt, sw, sr, p0_unit)
    xs_b, Ps_b = kr.paper_filter_filterpy(z, dt, sw, sr, p0_unit)
    assert xs_a.shape == (2500, 2) and Ps_a.shape == (2500, 2, 2)
    # Both are exact algebra of the same filter (filterpy updates P in Joseph form, the paper
    # as (I - KH) P); they differ by rounding, which the first update amplifies by the prior's
    # scale: 1e-12 in units of max(1 deg, the P0 sigma) -- 1 deg for P0 = I deg^2 or arcsec^2,
    # 57.3 deg for P0 = I rad^2.
    scale = max(1.0, np.sqrt(kr._p0_matrix(p0_unit)[0, 0]))
    np.testing.assert_allclose(xs_a, xs_b, rtol=0, atol=1e-12 * scale)
    _close(Ps_a, Ps_b, 1e-12)
    # and the filter does track the deviation (0.028 deg plus a 0.002 deg wave, 0.027 noise)
    assert abs(np.mean(xs_a[500:, 0]) - 0.028) < 0.003
    assert np.std(xs_a[500:, 0]) < 0.5 * np.std(z)


def test_p0_unit_changes_the_start_not_the_end():
    rng = np.random.default_rng(8)
    z, dt = _deviation_series(rng, 3000)
    ends = []
    for unit in ("deg", "rad"):
        xs, Ps = kr.paper_filter_scalar(z, dt, 0.082, 0.027, unit)
        ends.append(xs[-1, 0])
        scale = kr._UNIT_IN_DEG[unit] ** 2
        # the first update starts from P0 = I unit^2 (plus one step of Q): K1 = P11/(P11 + R)
        p11 = scale * (1 + dt[0] ** 2) + 0.25 * 0.082**2 * dt[0] ** 4
        assert xs[0, 0] == pytest.approx(z[0] * p11 / (p11 + 0.027**2), rel=1e-12)
    assert ends[0] == pytest.approx(ends[1], abs=1e-6)  # forgotten after 3000 steps


def test_rts_smoother_equals_batch_map_of_the_whole_track():
    """On a linear-Gaussian model the RTS smoother is the joint MAP of all states. The
    random-acceleration Q is rank one (Gamma Gamma^T Sw^2), so write the track through its
    driving noise: x_{k+1} = F_k x_k + Gamma_k w_k, unknowns x_0 (prior X0 = 0, P0 = I) and
    w_0..w_{n-1} (each N(0, Sw^2)); solve the dense least-squares problem and map it back."""
    rng = np.random.default_rng(11)
    n = 150
    z, dt = _deviation_series(rng, n)
    sw, sr = 0.082, 0.027
    xs, Ps = kr.paper_smoother_rts(z, dt, sw, sr, "deg")
    m = 2 + n  # unknowns: x_0 (2) and w_0..w_{n-1}
    T = np.zeros((n, 2, m))  # x_{k+1} = T[k] @ theta
    cur = np.zeros((2, m))
    cur[:, :2] = np.eye(2)
    for k in range(n):
        cur = kr.paper_transition(dt[k]) @ cur
        cur[:, 2 + k] = [dt[k] ** 2 / 2.0, dt[k]]  # Gamma_k
        T[k] = cur
    # whitened rows: prior on x_0 (P0 = I), on each w (1/Sw), measurements (1/Sr)
    A = np.vstack([np.eye(m)[:2], np.eye(m)[2:] / sw, T[:, 0, :] / sr])
    b = np.concatenate([np.zeros(2), np.zeros(n), z / sr])
    info = A.T @ A
    theta = np.linalg.solve(info, A.T @ b)
    cov = np.linalg.inv(info)
    mean = T @ theta
    np.testing.assert_allclose(xs, mean, rtol=1e-9, atol=1e-12)
    for k in (0, n // 2, n - 1):
        _close(Ps[k], T[k] @ cov @ T[k].T, 1e-9)
    # and the last smoothed state is the last filtered one
    xf, _ = kr.paper_filter_scalar(z, dt, sw, sr, "deg")
    np.testing.assert_allclose(xs[-1], xf[-1], rtol=1e-12, atol=1e-15)


# --------------------------------------------------------------------------------------------
# Section 2.3's relation, from frames
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_level_relation_matrix(ins_model):
    M = kr.level_relation_matrix(ins_model)
    # dSa = dpitch, dPs = -droll (euler); dSa = eps_e, dPs = -eps_n (level)
    np.testing.assert_allclose(M, [[0.0, 1.0], [-1.0, 0.0]], atol=1e-12)
    assert kr.heading_relation(ins_model) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_level_relation_against_the_exact_model(ins_model):
    """dE = dSa cos A + dPs sin A, with (dSa, dPs) = M x, against frames' exact forward model
    carried back with reading_to_level, for a level ship on random headings."""
    rng = np.random.default_rng(3)
    n = 200
    heading = rng.uniform(0, 2 * np.pi, n)
    ref_az = rng.uniform(0, 2 * np.pi, n)
    ref_el = rng.uniform(10, 80, n) * DEG
    x = np.array([50.0, 100.0]) * ARCSEC
    model = Model(ins_model, frames.INS_PARAMS[ins_model][:2])
    zero = np.zeros(n)
    az_r, el_r, _ = frames.predict_reading(ref_az, ref_el, zero, zero, heading, x, model)
    _, el1 = frames.reading_to_level(az_r, el_r, zero, zero, heading)
    A = ref_az - heading if ins_model == "euler" else ref_az
    d_sa, d_ps = kr.level_relation_matrix(ins_model) @ x
    predicted = d_sa * np.cos(A) + d_ps * np.sin(A)
    # first order: what is left is the second-order term of a small rotation, at most
    # |x|^2 tan(E) / 2 (0.16 arcsec at E = 80 deg here), and it grows as |x|^2
    err = np.abs(el1 - ref_el - predicted)
    assert np.all(err <= 0.51 * np.sum(x**2) * np.tan(ref_el))
    az2, el2, _ = frames.predict_reading(ref_az, ref_el, zero, zero, heading, 2 * x, model)
    _, el2 = frames.reading_to_level(az2, el2, zero, zero, heading)
    err2 = np.abs(el2 - ref_el - 2 * predicted)
    assert np.max(err2) / np.max(err) == pytest.approx(4.0, rel=0.02)


# --------------------------------------------------------------------------------------------
# The paper's pipeline
# --------------------------------------------------------------------------------------------
_OFFSETS = {"droll": 50.0, "dpitch": 100.0, "dheading": 20.0}


def test_pipeline_noiseless_level_ship_is_exact_to_second_order():
    s, truth = _session(
        "paper", sigma_arcsec=0.0, roll_amp_deg=(0.0,), pitch_amp_deg=(0.0,), params_arcsec=_OFFSETS
    )
    est = kr.paper_pipeline(s)
    got = {k: v["value"] for k, v in est.params_arcsec().items()}
    bound = (100.0 * ARCSEC) ** 2 / ARCSEC  # second order in the offsets: 0.05 arcsec
    for name, value in _OFFSETS.items():
        assert abs(got[name] - value) < bound, (name, got[name])
    assert est.method == "kalman_paper" and est.cov is None
    assert len(est.info["passes"]) == 4
    assert est.info["level_condition"] < 10


def test_pipeline_under_pitch_sway_shows_the_first_order_bias():
    """With the ship pitching theta0 sin(w t), a roll offset seen abeam shrinks by cos(theta):
    the pass mean is droll J0(theta0) (Bessel). Pitch offsets ahead/astern are unaffected."""
    s, truth = _session("paper", sigma_arcsec=0.0, params_arcsec=_OFFSETS)
    theta0 = truth["settings"]["pitch_amp_deg"][0] * DEG
    est = kr.paper_pipeline(s)
    got = {k: v["value"] for k, v in est.params_arcsec().items()}
    assert got["droll"] == pytest.approx(50.0 * j0(theta0), abs=0.05)
    assert got["dpitch"] == pytest.approx(100.0, abs=0.05)
    assert got["dheading"] == pytest.approx(20.0, abs=0.05)
    assert abs(got["droll"] - 50.0) > 1.0  # the bias is real, not within the tolerance


def test_pipeline_implementations_agree_and_rts_is_close():
    s, _ = _session("paper", seed=4)
    a = kr.paper_pipeline(s, implementation="scalar")
    b = kr.paper_pipeline(s, implementation="filterpy")
    c = kr.paper_pipeline(s, implementation="rts")
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9 * ARCSEC)
    assert c.method == "kalman_paper_rts"
    assert np.max(np.abs(c.x - a.x)) / ARCSEC < 2.0
    assert not np.allclose(c.x, a.x, rtol=0, atol=1e-6 * ARCSEC)


def test_pipeline_noisy_run_near_truth_and_history():
    s, truth = _session("paper", seed=2)
    est = kr.paper_pipeline(s)
    x = est.params_arcsec()
    # 10 arcsec noise, 750 sightings a pass; the pitch-sway bias on droll is ~1.5 arcsec
    assert x["dpitch"]["value"] == pytest.approx(100.0, abs=1.5)
    assert x["droll"]["value"] == pytest.approx(50.0 * j0(20 * DEG), abs=1.5)
    h = est.history
    assert h["x"].shape == (h["n"].size, 3) and h["n"][-1] == s.n
    np.testing.assert_allclose(h["x"][-1], est.x, rtol=0, atol=1e-15)
    first_pass = h["n"] <= 750
    assert np.all(np.isnan(h["x"][first_pass, 0]))  # one azimuth: level not yet determined
    assert np.all(np.isfinite(h["x"][h["n"] > 1500, :2]))


def test_pipeline_single_azimuth_and_given_level():
    s, _ = _session(
        "paper-heading",
        sigma_arcsec=0.0,
        params_arcsec={"droll": 50.0, "dpitch": 100.0, "dheading": 2.0},
    )
    est = kr.paper_pipeline(s)
    assert list(est.determined) == [False, False, True]
    assert est.info["warnings"] and "two or more azimuths" in est.info["warnings"][0]
    given = kr.paper_pipeline(s, level_arcsec={"droll": 50.0, "dpitch": 100.0})
    assert given.params_arcsec()["dheading"]["value"] == pytest.approx(2.0, abs=0.02)
    # without the level correction the heading channel carries the level error (tan E terms)
    assert abs(est.params_arcsec()["dheading"]["value"] - 2.0) > 10 * 0.02


def test_pipeline_removes_known_theodolite_terms():
    theo = {"g": 40.0, "h": -30.0, "c": 10.0, "tilt_bow": 15.0}
    s, _ = _session(
        "paper", sigma_arcsec=0.0, roll_amp_deg=(0.0,), pitch_amp_deg=(0.0,),
        params_arcsec={**_OFFSETS, **theo},
    )  # fmt: skip
    raw = kr.paper_pipeline(s)
    known = kr.paper_pipeline(s, theodolite_arcsec=theo)
    err_raw = np.abs(raw.x / ARCSEC - np.array(list(_OFFSETS.values())))
    err_known = np.abs(known.x / ARCSEC - np.array(list(_OFFSETS.values())))
    assert np.max(err_known) < 0.05
    assert np.max(err_raw) > 5.0


def test_split_passes():
    s, _ = _session("paper", n=400, pass_duration_s=10.0, slew_s=5.0)
    labels = kr.split_passes(s)
    pid = np.asarray(s.pass_id).astype(int)
    assert labels[0] == 0 and labels.max() == len(np.unique(pid)) - 1
    np.testing.assert_array_equal(np.diff(labels) != 0, np.diff(pid) != 0)
    s.pass_id = None  # no pass_id: split at the 5 s gaps (the headings change there too)
    np.testing.assert_array_equal(kr.split_passes(s), labels)
    s2, _ = _session("paper", n=400, pass_duration_s=10.0, slew_s=0.0)
    s2.pass_id = None  # no gap: the step of heading between runs still splits
    assert kr.split_passes(s2).max() == 3


# --------------------------------------------------------------------------------------------
# The EKF engines on linear problems
# --------------------------------------------------------------------------------------------
def _linear_problem(seed: int, n: int = 400, k: int = 5):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, 2, k))
    x_true = rng.standard_normal(k)
    R = np.stack([np.full(n, 0.3**2), (0.1 + rng.random(n)) ** 2], -1)
    z = np.einsum("nai,i->na", A, x_true) + np.sqrt(R) * rng.standard_normal((n, 2))
    x0 = rng.standard_normal(k) * 0.5
    P0 = np.diag(rng.uniform(1.0, 4.0, k))

    def measure(idx, x):
        return z[idx] - A[idx] @ x, -A[idx]  # r = z - h(x), J = dr/dx

    return A, z, R, x0, P0, measure


@pytest.mark.parametrize("engine", ["sequential", "information"])
def test_ekf_on_linear_gaussian_equals_batch_least_squares(engine):
    A, z, R, x0, P0, measure = _linear_problem(1)
    n = z.shape[0]
    if engine == "sequential":
        out = kr.kalman_sequential(measure, n, x0, P0, R, relinearize=1e-3)
    else:
        out = kr.kalman_information_blocks(measure, n, x0, P0, R, relinearize=1e-3)
    Ri = 1.0 / R
    info = np.linalg.inv(P0) + np.einsum("nai,na,naj->ij", A, Ri, A)
    rhs = np.linalg.solve(P0, x0) + np.einsum("nai,na,na->i", A, Ri, z)
    cov = np.linalg.inv(info)
    x_ls = cov @ rhs
    np.testing.assert_allclose(out["x"], x_ls, rtol=1e-9, atol=0)
    _close(out["P"], cov, 1e-9)
    # and after the first 10 measurements too (history)
    info10 = np.linalg.inv(P0) + np.einsum("nai,na,naj->ij", A[:10], Ri[:10], A[:10])
    rhs10 = np.linalg.solve(P0, x0) + np.einsum("nai,na,na->i", A[:10], Ri[:10], z[:10])
    np.testing.assert_allclose(out["x_hist"][9], np.linalg.solve(info10, rhs10), rtol=1e-9)
    np.testing.assert_allclose(out["var_hist"][9], np.diag(np.linalg.inv(info10)), rtol=1e-9)


def test_ekf_random_walk_equals_filterpy_kalman_filter():
    A, z, R, x0, P0, measure = _linear_problem(2, n=300, k=4)
    n, k = z.shape[0], x0.size
    rng = np.random.default_rng(9)
    dt = np.concatenate([[0.0], rng.uniform(0.05, 0.5, n - 1)])
    q_rate = np.array([0.0, 0.2, 0.0, 0.05])
    out = kr.kalman_sequential(measure, n, x0, P0, R, q_rate=q_rate, dt_s=dt)
    kf = KalmanFilter(dim_x=k, dim_z=2)
    kf.x, kf.P, kf.F = x0.copy(), P0.copy(), np.eye(k)
    for i in range(n):
        kf.predict(Q=np.diag(q_rate * dt[i]))
        kf.update(z[i], R=np.diag(R[i]), H=A[i])
        np.testing.assert_allclose(out["x_hist"][i], kf.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out["P"], kf.P, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("engine", ["sequential", "information"])
def test_ekf_on_frames_linearized_equals_gauss_newton_step(engine):
    """frames' own residual and Jacobian, linearized once at x = 0: the filter must equal the
    Gauss-Newton step from 0 with the prior, (J^T R^-1 J + P0^-1) dx = -J^T R^-1 r0."""
    s, _ = _session("paper", n=600, pass_duration_s=15.0, sigma_arcsec=5.0)
    model = Model("euler", ("droll", "dpitch", "dheading", "h"))
    r0, J0 = frames.residual_and_jacobian(
        s.theo_az, s.theo_el, s.ref_az, s.ref_el, s.roll, s.pitch, s.heading,
        np.zeros(model.k), model,
    )  # fmt: skip

    def measure(idx, x):
        return r0[idx] + J0[idx] @ x, J0[idx]

    R = np.full((s.n, 2), (5.0 * ARCSEC) ** 2)
    P0 = np.eye(model.k) * (600.0 * ARCSEC) ** 2
    run = kr.kalman_sequential if engine == "sequential" else kr.kalman_information_blocks
    out = run(measure, s.n, np.zeros(model.k), P0, R, relinearize=0.01 * ARCSEC)
    info = np.linalg.inv(P0) + np.einsum("nai,naj->ij", J0, J0) / (5.0 * ARCSEC) ** 2
    dx = np.linalg.solve(info, -np.einsum("nai,na->i", J0, r0) / (5.0 * ARCSEC) ** 2)
    np.testing.assert_allclose(out["x"], dx, rtol=1e-9)
    _close(out["P"], np.linalg.inv(info), 1e-9)


# --------------------------------------------------------------------------------------------
# The EKF on simulated sessions
# --------------------------------------------------------------------------------------------
def test_ekf_engines_and_relinearization_agree():
    s, _ = _session("paper", n=1200, pass_duration_s=30.0, sigma_arcsec=5.0)
    model = Model("euler", ("droll", "dpitch", "dheading"))
    seq = kr.ekf(s, model, sigma_arcsec=5.0, engine="sequential")
    inf = kr.ekf(s, model, sigma_arcsec=5.0, engine="information")
    textbook = kr.ekf(s, model, sigma_arcsec=5.0, relinearize_arcsec=0.0)
    assert textbook.info["engine"] == "sequential"
    assert textbook.info["evaluations"] == s.n  # linearized at every sighting
    np.testing.assert_allclose(seq.x, inf.x, rtol=1e-9)
    _close(seq.cov, inf.cov, 1e-9)
    sig = textbook.sigma()
    assert np.max(np.abs(seq.x - textbook.x) / sig) < 1e-3
    np.testing.assert_allclose(seq.sigma(), sig, rtol=1e-4)


def test_ekf_recovers_truth_within_sigma_over_seeds():
    z = []
    model = Model("euler", ("droll", "dpitch", "dheading"))
    for seed in range(12):
        s, truth = _session("paper", seed=seed, n=800, pass_duration_s=20.0, sigma_arcsec=10.0,
                            params_arcsec=_OFFSETS)  # fmt: skip
        est = kr.ekf(s, model, sigma_arcsec=10.0)
        true = frames.params_vector(model, truth["params"])
        z.extend((est.x - true) / est.sigma())
        assert est.history["x"].shape == (s.n, 3) and est.history["sigma"].shape == (s.n, 3)
    z = np.asarray(z)
    assert np.max(np.abs(z)) < 4.0
    assert 0.4 < np.mean(z**2) < 2.0  # NEES per parameter ~ 1 for a consistent filter


def test_iterated_ekf_matches_batch_where_the_plain_ekf_is_biased():
    """Eight parameters from a broad 1-degree prior: the first sightings are linearized far
    from the truth and the plain EKF keeps that error; the IEKF re-linearizes each update and
    lands on the batch Gauss-Newton solution."""
    s, truth = _fixed_sky(n=1000, sigma_arcsec=3.0)
    model = Model("euler", ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h"))
    known = {"tilt_stbd": truth["params"]["tilt_stbd"]}  # droll's unobservable partner
    x = np.zeros(model.k)
    for _ in range(8):  # batch Gauss-Newton, the reference
        r, J = frames.residual_and_jacobian(
            s.theo_az, s.theo_el, s.ref_az, s.ref_el, s.roll, s.pitch, s.heading, x, model,
            fixed={k: v * ARCSEC for k, v in known.items()},
        )  # fmt: skip
        x = x + np.linalg.lstsq(J.reshape(-1, model.k), -r.ravel(), rcond=None)[0]
    iekf = kr.ekf(s, model, sigma_arcsec=3.0, iterated=True, fixed_arcsec=known)
    plain = kr.ekf(s, model, sigma_arcsec=3.0, fixed_arcsec=known)
    sig = iekf.sigma()
    dev_iekf = np.max(np.abs(iekf.x - x) / sig)
    dev_plain = np.max(np.abs(plain.x - x) / sig)
    assert dev_iekf < 0.5
    assert dev_plain > 3 * dev_iekf and dev_plain > 1.5  # measured: ~6 sigma at n = 2000
    true = frames.params_vector(model, truth["params"])
    assert np.max(np.abs(iekf.x - true) / sig) < 4.0


def test_ekf_estimates_the_noise_when_none_is_given():
    s, _ = _session("paper", n=1000, pass_duration_s=25.0, sigma_arcsec=7.0)
    est = kr.ekf(s, Model("euler", ("droll", "dpitch", "dheading")))
    assert est.info["sigma_source"].startswith("estimated")
    s0 = est.info["noise_sigma_arcsec"]
    assert s0 == pytest.approx(7.0, rel=0.06)
    assert 1.8 < est.info["mean_nis_last_half"] < 2.2
    # the pilot run's covariance scaled by s0^2 is the filter run at sigma = s0
    given = kr.ekf(s, Model("euler", ("droll", "dpitch", "dheading")), sigma_arcsec=s0)
    assert np.max(np.abs(est.x - given.x) / given.sigma()) < 1e-3
    np.testing.assert_allclose(est.sigma(), given.sigma(), rtol=1e-4)


def test_ekf_flags_the_unobservable_roll_tilt_combination():
    s, _ = _fixed_sky(n=600, sigma_arcsec=3.0)
    model = Model("euler", ("droll", "dpitch", "dheading", "tilt_stbd", "g", "h"))
    est = kr.ekf(s, model, sigma_arcsec=3.0)
    det = dict(zip(model.params, est.determined, strict=True))
    assert not det["droll"] and not det["tilt_stbd"]
    assert det["dpitch"] and det["dheading"] and det["h"]
    weak = est.info["weak_directions"]
    assert len(weak) == 1
    lo = weak[0]["loadings"]
    assert abs(abs(lo["droll"]) - np.sqrt(0.5)) < 0.01 and lo["droll"] * lo["tilt_stbd"] > 0
    assert est.params_arcsec()["droll"]["sigma"] is None
    # a prior on the tilt (a dockside calibration) resolves it
    fixed = kr.ekf(s, model, sigma_arcsec=3.0, priors={"tilt_stbd": (-15.0, 1.0)})
    assert all(fixed.determined)
    assert fixed.params_arcsec()["droll"]["value"] == pytest.approx(40.0, abs=3.0)


def test_ekf_random_walk_tracks_a_drifting_bias():
    s, truth = _fixed_sky(
        n=1500, rate_hz=5.0, pass_duration_s=20.0, slew_s=10.0, sigma_arcsec=2.0,
        drift_arcsec_per_sqrt_s={"dheading": 0.5}, params_arcsec={"dheading": 30.0},
    )  # fmt: skip
    model = Model("euler", ("droll", "dpitch", "dheading"))
    rw = kr.ekf(s, model, sigma_arcsec=2.0, random_walk={"dheading": 0.5})
    const = kr.ekf(s, model, sigma_arcsec=2.0)
    assert rw.info["engine"] == "sequential" and const.info["engine"] == "information"
    track = rw.series["dheading"]
    assert len(track) == s.n and set(track[0]) == {"t_s", "value", "sigma"}
    t = np.array([e["t_s"] for e in track])
    v = np.array([e["value"] for e in track])
    sig = np.array([e["sigma"] for e in track])
    true = simulate.truth_values(truth, t, ["dheading"])["dheading"]
    late = t > t[0] + 60.0
    nz = (v - true)[late] / sig[late]
    assert np.sqrt(np.mean(nz**2)) < 2.0
    # the constant model cannot follow the drift
    err_const = np.sqrt(np.mean((const.x[2] / ARCSEC - true[late]) ** 2))
    assert np.sqrt(np.mean((v - true)[late] ** 2)) < err_const
    thinned = kr.ekf(s, model, sigma_arcsec=2.0, random_walk={"dheading": 0.5}, knot_s=60.0)
    n_knots = len(np.unique(np.floor((s.t_s - s.t_s[0]) / 60.0)))
    assert len(thinned.series["dheading"]) == n_knots
    assert thinned.series["dheading"][-1]["value"] == pytest.approx(v[-1], rel=1e-12)


def test_ekf_bad_options():
    s, _ = _session("paper", n=100)
    model = Model("euler", ("droll", "dpitch"))
    with pytest.raises(kr.InputError, match="not estimated"):
        kr.ekf(s, model, priors={"g": (0.0, 1.0)})
    with pytest.raises(kr.InputError, match="not estimated"):
        kr.ekf(s, model, random_walk={"dheading": 0.1})
    with pytest.raises(ValueError, match="information engine"):
        kr.ekf(s, model, random_walk={"droll": 0.1}, engine="information")


def test_pipeline_level_model_on_four_stars():
    """The level model: a rotation of the INS level frame, seen by stars at four geographic
    azimuths (its section 2.3 azimuth is geographic); the ship's sway does not enter."""
    eps = {"eps_n": 50.0, "eps_e": -80.0, "eps_d": 20.0}
    for amp in (0.0, 8.0):
        s, _ = _session(
            "paper", ins_model="level", sigma_arcsec=0.0, ref_az_deg=(0.0, 90.0, 180.0, 270.0),
            ref_el_deg=(40.0,) * 4, heading_profile="constant", heading_deg=(30.0,),
            roll_amp_deg=(amp,), pitch_amp_deg=(amp / 4,), params_arcsec=eps,
        )  # fmt: skip
        est = kr.paper_pipeline(s, ins_model="level")
        assert est.model.params == ("eps_n", "eps_e", "eps_d")
        got = est.params_arcsec()
        for name, value in eps.items():
            assert abs(got[name]["value"] - value) < 0.05, (amp, name, got[name])
        kinds = {p["azimuth_kind"] for p in est.info["passes"]}
        assert kinds == {"geographic"}


def test_results_are_json_ready_and_time_order_is_checked():
    import json

    s, _ = _session("paper", n=400, pass_duration_s=10.0, slew_s=5.0)
    model = Model("euler", ("droll", "dpitch", "dheading"))
    for est in (kr.paper_pipeline(s), kr.ekf(s, model, random_walk={"dheading": 0.1})):
        json.dumps(est.info)
        json.dumps(est.series)
        json.dumps(est.params_arcsec())
    swapped = s.subset(np.r_[1, 0, 2 : s.n])
    with pytest.raises(kr.InputError, match="time goes backwards"):
        kr.paper_pipeline(swapped)
    with pytest.raises(kr.InputError, match="time goes backwards"):
        kr.ekf(swapped, model, random_walk={"dheading": 0.1})
    # constant parameters do not care about the order
    a = kr.ekf(s, model, sigma_arcsec=10.0)
    b = kr.ekf(swapped, model, sigma_arcsec=10.0)
    assert np.max(np.abs(a.x - b.x) / a.sigma()) < 1e-3
