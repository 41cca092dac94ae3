"""The consider covariance of a constant fit under slow random walks (issue 26): the prefix-sum
form against the dense matrix product, against the spread of simulated fits, and on a session."""

from __future__ import annotations

import numpy as np
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import session_from_frame

from inscal_fg import checks, consider, factors, simulate


def _linear_problem(rng, n, k):
    """Whitened Jacobian rows (n, 2, k) in radians at sorted, irregular times."""
    A = rng.standard_normal((n, 2, k)) / ARCSEC
    A[:, :, 0] *= 1.0 + np.linspace(-0.8, 0.8, n)[:, None]  # a column whose weight moves in time
    t = np.cumsum(rng.uniform(0.0, 30.0, n))
    return A, t


def _dense(A, t, C, walks):
    """C G^T K G C with K the covariance of the centred walk at the sighting times (the
    definition the prefix sums replace: O(n^2) memory)."""
    n = t.size
    K = np.minimum.outer(t - t[0], t - t[0])
    H = np.eye(n) - np.ones((n, n)) / n
    out = np.zeros_like(C)
    for j, q in walks.items():
        G = np.einsum("nai,na->ni", A, A[:, :, j])
        out += q**2 * (C @ G.T @ (H @ K @ H) @ G @ C)
    return out


def test_prefix_sums_equal_the_dense_product():
    rng = np.random.default_rng(5)
    for _case in range(6):
        n, k = int(rng.integers(5, 300)), int(rng.integers(2, 7))
        A, t = _linear_problem(rng, n, k)
        C = np.linalg.inv(np.einsum("nai,naj->ij", A, A))
        walks = {int(j): float(rng.uniform(0.001, 0.05)) * ARCSEC for j in rng.choice(k, 2)}
        got = consider.walk_covariance(A, t, C, walks)
        want = _dense(A, t, C, walks)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.max(np.abs(want)))


def test_prefix_sums_carried_across_chunks(monkeypatch):
    # the rows are taken in chunks (consider.WALK_CHUNK): the prefix sums carry across them
    rng = np.random.default_rng(7)
    A, t = _linear_problem(rng, 250, 4)
    C = np.linalg.inv(np.einsum("nai,naj->ij", A, A))
    walks = {0: 0.01 * ARCSEC, 2: 0.03 * ARCSEC}
    want = _dense(A, t, C, walks)
    for chunk in (1, 7, 64, 249, 250, 10**6):
        monkeypatch.setattr(consider, "WALK_CHUNK", chunk)
        got = consider.walk_covariance(A, t, C, walks)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.max(np.abs(want)))


def test_the_consider_covariance_is_the_spread_of_the_constant_fit():
    # z = A (x + delta(t)) + e, delta a random walk of column 0: the constant fit's error
    # against the walk's mean over the sightings has the covariance C + walk_covariance
    rng = np.random.default_rng(11)
    n, k = 400, 3
    A, t = _linear_problem(rng, n, k)
    C = np.linalg.inv(np.einsum("nai,naj->ij", A, A))
    q = 0.02 * ARCSEC
    delivered = C + consider.walk_covariance(A, t, C, {0: q})
    errs = []
    dt = np.diff(t, prepend=t[0])
    for _ in range(3000):
        walk = np.cumsum(rng.standard_normal(n) * q * np.sqrt(dt))
        z = A[:, :, 0] * (walk - walk.mean())[:, None] + rng.standard_normal((n, 2))
        errs.append(C @ np.einsum("nai,na->i", A, z))
    emp = np.cov(np.array(errs).T)
    ratio = np.diag(emp) / np.diag(delivered)
    assert np.all(np.abs(ratio - 1.0) < 0.08), ratio  # 3000 draws: 2.6 % sampling sigma
    # and the walk matters here: the model-based covariance alone is far off
    assert np.diag(emp)[0] > 1.5 * C[0, 0]


def _session_fit(drift, seed):
    model = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g"))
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
    table, _ = simulate.simulate(sc, seed)
    session = session_from_frame(table)
    est = factors.solve(session, model)
    return est, checks.fit_residuals(session, est)


def test_a_visible_drift_is_considered_and_widens_the_sigmas():
    est, fr = _session_fit({"eps_n": 0.05}, seed=3)
    res = consider.consider(fr)
    assert res["walks"], res["lr"]
    assert set(res["walks"]) <= set(consider.CANDIDATES)
    sig_model = np.sqrt(np.diag(est.cov))
    sig = np.sqrt(np.diag(res["cov"]))
    assert np.all(sig >= sig_model * (1 - 1e-12))
    assert np.max(sig / sig_model) > 1.3


def test_without_a_walk_above_the_threshold_the_model_covariance_is_kept():
    est, fr = _session_fit({}, seed=4)
    res = consider.consider(fr, lr_min=np.inf)
    assert res["walks"] == {}
    np.testing.assert_array_equal(res["cov"], est.cov)
    assert all(v >= 0.0 for v in res["lr"].values())


def test_the_envelope_counts_each_walk_as_its_most_harmful_level_rotation():
    rng = np.random.default_rng(8)
    params = ("eps_n", "eps_e", "eps_d", "tilt_bow", "c")
    A, t = _linear_problem(rng, 200, len(params))
    C = np.linalg.inv(np.einsum("nai,naj->ij", A, A))
    assert consider.level_group(params, 3) == [0, 1, 3]
    assert consider.level_group(params, 2) == [2]  # eps_d is no level rotation
    unit = consider.unit_walk_variances(A, t, C, [0, 1, 2, 3])
    q = 0.01 * ARCSEC
    got = consider.envelope_variances(params, C, {3: q, 2: q}, unit)
    want = np.diag(C) + q**2 * (np.maximum(np.maximum(unit[0], unit[1]), unit[3]) + unit[2])
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # a group of one is the consider covariance itself
    own = np.diag(C + consider.walk_covariance(A, t, C, {2: q}))
    np.testing.assert_allclose(consider.envelope_variances(params, C, {2: q}, unit), own)


def test_the_envelope_is_never_below_the_consider_sigma_on_a_session():
    est, fr = _session_fit({"eps_n": 0.05}, seed=3)
    env = consider.consider_envelope(fr)
    res = consider.consider(fr)
    assert env["walks"] == res["walks"]
    assert np.all(env["var"] >= np.diag(res["cov"]) * (1 - 1e-9))
