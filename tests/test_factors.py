"""The factor-graph estimator against independent references: scipy least squares, GTSAM's own
numerical derivative and Robust noise model, a seeded Monte Carlo on the simulator's cruise
geometry, outliers, and a degenerate session."""

from __future__ import annotations

import json
import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11
from inscal_fg.errors import EstimationError, InputError
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import Session, session_from_frame
from scipy.optimize import least_squares

from inscal_fg import factors, frames
from inscal_fg import simulate as sim

TRUTH = {
    "droll": 35.0,
    "dpitch": -40.0,
    "dheading": 90.0,
    "tilt_bow": 30.0,
    "tilt_stbd": -20.0,
    "c": 15.0,
    "b": -10.0,
    "g": 50.0,
    "h": -25.0,
}
FULL_RANK = Model("euler", ("dpitch", "dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"))


def small_session(
    seed: int,
    n: int = 400,
    model: Model = FULL_RANK,
    noise_arcsec: float = 5.0,
    with_sigmas: bool = False,
    headings_deg=(0.0, 90.0, 200.0, 300.0),
    roll_amp_deg: float = 3.0,
    pitch_amp_deg: float = 1.5,
    truth: dict[str, float] = TRUTH,
) -> Session:
    """A small self-made session (no simulator): 6 fixed stars, 4 headings, roll and pitch."""
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=float)
    leg = np.minimum((t * len(headings_deg) / n).astype(int), len(headings_deg) - 1)
    heading = np.radians(np.asarray(headings_deg)[leg] + 2.0 * np.sin(2 * np.pi * t / 60.0))
    roll = np.radians(roll_amp_deg) * np.sin(2 * np.pi * t / 9.0 + 0.3)
    pitch = np.radians(pitch_amp_deg) * np.sin(2 * np.pi * t / 6.0 + 1.0)
    star_az = rng.uniform(0, 2 * np.pi, 6)
    star_el = rng.uniform(np.radians(15), np.radians(70), 6)
    s = np.arange(n) % 6
    ref_az, ref_el = star_az[s], star_el[s]
    x = frames.params_vector(model, truth)
    az, el, _ = frames.predict_reading(ref_az, ref_el, roll, pitch, heading, x, model)
    el = el + rng.normal(0, noise_arcsec * ARCSEC, n)
    az = az + rng.normal(0, noise_arcsec * ARCSEC, n) / np.cos(el)
    sig_az = np.full(n, noise_arcsec * ARCSEC) / np.cos(el) if with_sigmas else None
    sig_el = np.full(n, noise_arcsec * ARCSEC) if with_sigmas else None
    return Session(
        path=None,
        row=np.arange(n) + 2,
        t_s=t,
        theo_az=az % (2 * np.pi),
        theo_el=el,
        roll=roll,
        pitch=pitch,
        heading=heading,
        ref_az=ref_az,
        ref_el=ref_el,
        sigma_az=sig_az,
        sigma_el=sig_el,
    )


def scipy_fit(session: Session, model: Model, sky_sigma: np.ndarray, priors=None):
    """Least squares by scipy (trf, analytic Jacobian from frames) on the whitened residual."""
    priors = priors or {}

    def fun(x):
        r, _ = frames.residual_and_jacobian(
            session.theo_az, session.theo_el, session.ref_az, session.ref_el,
            session.roll, session.pitch, session.heading, x, model, jacobian=False,
        )  # fmt: skip
        pr = [(x[model.index(n)] - v * ARCSEC) / (s * ARCSEC) for n, (v, s) in priors.items()]
        return np.concatenate([(r / sky_sigma).ravel(), pr])

    def jac(x):
        _, J = frames.residual_and_jacobian(
            session.theo_az, session.theo_el, session.ref_az, session.ref_el,
            session.roll, session.pitch, session.heading, x, model,
        )  # fmt: skip
        Jw = (J / sky_sigma[:, :, None]).reshape(-1, model.k)
        rows = []
        for n, (_, s) in priors.items():
            row = np.zeros(model.k)
            row[model.index(n)] = 1.0 / (s * ARCSEC)
            rows.append(row)
        return np.vstack([Jw] + ([np.array(rows)] if rows else []))

    res = least_squares(
        fun, np.zeros(model.k), jac=jac, method="trf", ftol=1e-15, xtol=1e-15, gtol=1e-15
    )
    # trf's step acceptance compares costs, which near the minimum are known only to ~1e-12
    # relative (rounding of the residuals): it can stop up to ~2e-6 arcsec short. Two
    # Gauss-Newton steps on its own residual and Jacobian (numpy lstsq) finish the job.
    x = res.x
    for _ in range(2):
        x = x + np.linalg.lstsq(jac(x), -fun(x), rcond=None)[0]
    J = jac(x)
    return x, np.linalg.inv(J.T @ J), fun(x)


def assert_cov_close(C, C_ref, rtol):
    """Covariances equal to ``rtol`` relative to the scale of each entry,
    ``|C - C_ref|_ij <= rtol sqrt(C_ref_ii C_ref_jj)`` (near-zero entries are not compared to
    themselves)."""
    d = np.sqrt(np.diag(C_ref))
    np.testing.assert_array_less(np.abs(C - C_ref), rtol * np.outer(d, d))


# --------------------------------------------------------------------------------------------
# Building blocks against GTSAM's own tools
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["huber", "cauchy", "tukey"])
def test_kernels_equal_gtsam_mestimators(kind):
    k = 1.7
    est = getattr(gtsam.noiseModel.mEstimator, kind.capitalize()).Create(k)
    u = np.linspace(0.0, 8.0, 41)
    w, rho = factors.kernel_weight_loss(kind, u, k)
    np.testing.assert_allclose(w, [est.weight(v) for v in u], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(rho, [est.loss(v) for v in u], rtol=1e-13, atol=1e-15)


def _keyed_values(layout, v):
    vals = gtsam.Values()
    for key, val in zip(layout.keys, v, strict=True):
        vals.insert(key, np.array([val]))
    return vals


def _check_factor_jacobian(factor, layout, v, keys_pos):
    """Analytic H of a chunk factor vs gtsam's numericalDerivative11 of its error, per key."""
    values = _keyed_values(layout, v)
    H = [None] * len(keys_pos)
    for q, g in enumerate(keys_pos):

        def err(val, g=g):
            vv = v.copy()
            vv[g] = val[0]
            return factor.unwhitenedError(_keyed_values(layout, vv))

        num = numericalDerivative11(err, np.array([v[g]]), delta=1e-7)
        H[q] = num
    lin = factor.linearize(values)
    A, b = lin.jacobian()
    np.testing.assert_allclose(-b, factor.unwhitenedError(values), rtol=1e-12, atol=1e-12)
    for q, num in enumerate(H):
        col = A[:, q : q + 1]
        np.testing.assert_allclose(col, num, rtol=1e-6, atol=1e-6 * np.abs(num).max())


def test_chunk_factor_jacobian_matches_gtsam_numerical_derivative():
    s = small_session(1, n=40)
    model = Model("euler", frames.DEFAULT_PARAMS["euler"] + ("tf", "tx"))
    data = factors.SightingData.from_session(s, 5 * ARCSEC)
    layout = factors.ParamLayout.constant(model)
    f = factors.make_chunk_factor(data, model, layout, 3, 37, factors.RobustState())
    v = frames.params_vector(model, {**TRUTH, "tf": 4.0, "tx": -3.0}) * 7.0  # off the truth
    _check_factor_jacobian(f, layout, v, list(range(model.k)))


def test_general_layout_interpolated_knots_jacobian_and_values():
    """The issue-7 building block: g as two knot keys with interpolation weights."""
    s = small_session(2, n=30)
    model = FULL_RANK
    data = factors.SightingData.from_session(s, 5 * ARCSEC)
    base = factors.ParamLayout.constant(model)
    jg = model.index("g")
    knot_keys = [gtsam.symbol("k", 0), gtsam.symbol("k", 1)]
    t = s.t_s / s.t_s[-1]
    keys = base.keys + knot_keys
    index = list(base.index)
    weight = list(base.weight)
    n_p = model.k
    index[jg] = np.stack([np.full(s.n, n_p), np.full(s.n, n_p + 1)], -1)
    weight[jg] = np.stack([1.0 - t, t], -1)
    layout = factors.ParamLayout(
        model, keys, base.labels + ["g@0", "g@1"], index, weight, [[j] for j in range(n_p)]
    )
    v = np.concatenate([frames.params_vector(model, TRUTH), [40 * ARCSEC, 70 * ARCSEC]])
    f = factors.make_chunk_factor(data, model, layout, 5, 25, factors.RobustState())
    cm = layout.chunk_map(5, 25)
    # per-sighting parameter values are the interpolated knots
    x = cm.params(v[cm.positions])
    np.testing.assert_allclose(x[:, jg], (1 - t[5:25]) * v[n_p] + t[5:25] * v[n_p + 1], rtol=1e-14)
    _check_factor_jacobian(f, layout, v, cm.positions)


@pytest.mark.parametrize("kind", ["huber", "cauchy", "tukey"])
def test_robust_sighting_factor_equals_gtsam_robust_noise_model(kind):
    """One sighting with our in-callback kernel (k, scale) == a plain factor under
    noiseModel.Robust(mEstimator(k scale), Unit(2)): same cost, same linearization."""
    s = small_session(3, n=12, noise_arcsec=5.0)
    model = FULL_RANK
    data = factors.SightingData.from_session(s, 5 * ARCSEC)
    s.theo_el[4] += 30 * ARCSEC  # an outlying sighting
    data = factors.SightingData.from_session(s, 5 * ARCSEC)
    layout = factors.ParamLayout.constant(model)
    k, scale = 1.5, 1.3
    rs = factors.RobustState(kind, k, scale)
    est = getattr(gtsam.noiseModel.mEstimator, kind.capitalize()).Create(k * scale)
    robust_noise = gtsam.noiseModel.Robust.Create(est, gtsam.noiseModel.Unit.Create(2))
    v = frames.params_vector(model, TRUTH)
    values = _keyed_values(layout, v)
    for i in (0, 4, 7):
        ours = factors.make_chunk_factor(data, model, layout, i, i + 1, rs)
        plain_cb = ours_plain = factors.make_chunk_factor(
            data, model, layout, i, i + 1, factors.RobustState()
        )
        del plain_cb

        def cb(this, vals, H, f=ours_plain):
            e = f.unwhitenedError(vals)
            if H is not None:
                A, _ = f.linearize(vals).jacobian()
                for q in range(model.k):
                    H[q] = np.ascontiguousarray(A[:, q : q + 1])
            return e

        ref = gtsam.CustomFactor(robust_noise, layout.keys, cb)
        assert ours.error(values) == pytest.approx(ref.error(values), rel=1e-12)
        A1, b1 = ours.linearize(values).jacobian()
        A2, b2 = ref.linearize(values).jacobian()
        np.testing.assert_allclose(A1, A2, rtol=1e-10, atol=1e-12 * np.abs(A2).max())
        np.testing.assert_allclose(b1, b2, rtol=1e-10, atol=1e-14)


# --------------------------------------------------------------------------------------------
# Against scipy least squares
# --------------------------------------------------------------------------------------------
LEVEL = Model(
    "level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tx")
)


@pytest.mark.parametrize("model", [FULL_RANK, LEVEL], ids=["euler", "level"])
def test_agrees_with_scipy_least_squares_noise_estimated(model):
    truth = {**TRUTH, "eps_n": 25.0, "eps_e": -30.0, "eps_d": 45.0, "tx": 6.0}
    s = small_session(4, n=500, model=model, truth=truth)
    est = factors.solve(s, model, robust="none")
    sky = np.full((s.n, 2), 1.0 * ARCSEC)
    x_sp, cov_unit, r = scipy_fit(s, model, sky)
    s0_sq = float(r @ r) / (2 * s.n - model.k)
    assert est.iterations > 0
    np.testing.assert_allclose(est.x / ARCSEC, x_sp / ARCSEC, rtol=0, atol=1e-6)
    assert_cov_close(est.cov, cov_unit * s0_sq, 1e-6)
    assert est.s0 == pytest.approx(math.sqrt(s0_sq), rel=1e-9)  # relative to the 1" nominal
    assert est.sky_rms_arcsec == pytest.approx(math.sqrt(float(r @ r) / s.n), rel=1e-9)
    assert est.determined.all()
    _, e, sg = _determined_errors(est, {"params": truth})
    assert np.all(np.abs(e / sg) < 4.0)


def test_agrees_with_scipy_least_squares_session_sigmas_and_priors():
    model = Model("euler")  # droll and tilt_stbd: the prior separates them
    s = small_session(5, n=400, model=model, with_sigmas=True)
    priors = {"tilt_stbd": (-18.0, 2.0), "c": (14.0, 3.0)}
    est = factors.solve(s, model, priors=priors, robust="none")
    sky = np.stack([s.sigma_az * np.cos(s.theo_el), s.sigma_el], -1)
    x_sp, cov, _ = scipy_fit(s, model, sky, priors)
    np.testing.assert_allclose(est.x / ARCSEC, x_sp / ARCSEC, rtol=0, atol=1e-6)
    assert_cov_close(est.cov, cov, 1e-6)
    assert est.determined.all()
    assert est.s0 == pytest.approx(1.0, abs=0.1)  # the stated sigmas are right


def test_large_errors_converge_to_the_same_minimum_as_scipy():
    """Half a degree of heading offset and arcminutes of tilt and azimuth zero: the exact
    model needs no small-angle assumption."""
    big = {**TRUTH, "dheading": 1800.0, "tilt_bow": 700.0, "g": -900.0, "dpitch": 400.0}
    s = small_session(20, n=400, truth=big)
    est = factors.solve(s, FULL_RANK)
    x_sp, _, _ = scipy_fit(s, FULL_RANK, np.full((s.n, 2), 1.0 * ARCSEC))
    np.testing.assert_allclose(est.x / ARCSEC, x_sp / ARCSEC, rtol=0, atol=1e-6)
    assert est.rejected_rows == []


def test_chunked_equals_one_factor_per_sighting():
    s = small_session(6, n=300)
    ref = factors.solve(s, FULL_RANK, robust="none", per_sighting=True)
    for chunk in (1000, 7):
        est = factors.solve(s, FULL_RANK, robust="none", chunk_size=chunk)
        np.testing.assert_allclose(est.x / ARCSEC, ref.x / ARCSEC, rtol=0, atol=1e-9)
        assert_cov_close(est.cov, ref.cov, 1e-9)
    s = s.subset(np.arange(150))
    s.theo_el[[5, 50]] += 0.2 * np.pi / 180  # two outliers
    rob1 = factors.solve(s, FULL_RANK, robust="huber", per_sighting=True, refit=False)
    rob2 = factors.solve(s, FULL_RANK, robust="huber", chunk_size=16, refit=False)
    assert rob1.weights[[5, 50]].max() < 0.1
    np.testing.assert_allclose(rob2.x / ARCSEC, rob1.x / ARCSEC, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rob2.weights, rob1.weights, rtol=1e-9)


# --------------------------------------------------------------------------------------------
# Monte Carlo on the simulator's cruise geometry
# --------------------------------------------------------------------------------------------
CRUISE_SKY = dict(
    sky="fixed",
    ref_az_deg=(20.0, 80.0, 140.0, 200.0, 260.0, 320.0),
    ref_el_deg=(25.0, 60.0, 40.0, 70.0, 30.0, 50.0),
)


def _cruise(seed: int, **over):
    """The cruise preset (ship motion, four headings, its errors and 3" noise) with constant
    biases, 10 passes of 100 sightings, on six fixed sky directions instead of catalogue stars
    (ERFA costs 0.3 s a session; the star reference is tested in the astrometry tests)."""
    sc = sim.preset(
        "cruise", n=1000, pass_duration_s=10.0, drift_arcsec_per_sqrt_s={}, **CRUISE_SKY, **over
    )
    table, truth = sim.simulate(sc, seed)
    return session_from_frame(table), truth


def _determined_errors(est, truth, like=None):
    """Errors and sigmas (arcsec) of the determined parameters and combinations of ``like``
    (default: of ``est`` itself), evaluated on est.x."""
    ref = like or est
    errs, sigs, names = [], [], []
    for j, name in enumerate(est.model.params):
        if ref.determined[j]:
            errs.append(est.x[j] / ARCSEC - truth["params"][name])
            sigs.append(ref.sigma()[j] / ARCSEC)
            names.append(name)
    for c in ref.identifiability["determined_combinations"]:
        coef = c["coefficients"]
        true = sum(v * truth["params"][n] for n, v in coef.items())
        value = sum(v * est.x[est.model.index(n)] / ARCSEC for n, v in coef.items())
        errs.append(value - true)
        sigs.append(c["sigma_arcsec"])
        names.append(c["expression"])
    return names, np.array(errs), np.array(sigs)


def test_monte_carlo_cruise_unbiased_and_sigma_honest():
    model = Model("euler")
    trials = 40
    errs, sigs = [], []
    for seed in range(trials):
        s, truth = _cruise(seed)
        est = factors.solve(s, model, robust="none")  # noise estimated
        assert set(est.identifiability["undetermined"]) == {"droll", "tilt_stbd"}
        names, e, sg = _determined_errors(est, truth)
        assert "droll - tilt_stbd" in names
        errs.append(e)
        sigs.append(sg)
    errs, sigs = np.array(errs), np.array(sigs)
    # mean error within 3 standard errors of zero, every quantity
    mean, se = errs.mean(0), errs.std(0, ddof=1) / math.sqrt(trials)
    assert np.all(np.abs(mean) < 3 * se), (names, mean, se)
    # empirical spread vs reported sigma, pooled over the quantities (40 trials give a per-
    # quantity spread only to +-11 %, pooling brings that to a few %)
    z = errs / sigs
    ratio = math.sqrt(float(np.mean(z**2)))
    print(f"Monte Carlo: {trials} trials, pooled spread / reported sigma = {ratio:.3f}")
    assert abs(ratio - 1.0) < 0.15, ratio


# --------------------------------------------------------------------------------------------
# Outliers
# --------------------------------------------------------------------------------------------
def test_robust_survives_five_percent_outliers_and_least_squares_breaks():
    model = Model("euler")
    z_clean, z_rob, z_ls = [], [], []
    for seed in range(6):
        clean, truth_c = _cruise(100 + seed)
        dirty, truth = _cruise(100 + seed, outlier_fraction=0.05)
        assert len(truth["outlier_rows"]) >= 40
        e_c = factors.solve(clean, model, robust="none")
        e_r = factors.solve(dirty, model, robust="huber")
        e_l = factors.solve(dirty, model, robust="none")
        assert set(e_r.rejected_rows) == set(truth["outlier_rows"])
        rej = {d["row"] for d in e_r.info["rejected"]}
        assert rej == set(truth["outlier_rows"])
        _, ec, sc = _determined_errors(e_c, truth_c)
        _, er, _ = _determined_errors(e_r, truth, like=e_c)
        _, el, _ = _determined_errors(e_l, truth, like=e_c)
        z_clean.append(ec / sc)
        z_rob.append(er / sc)
        z_ls.append(el / sc)
    rms = {k: math.sqrt(float(np.mean(np.square(v)))) for k, v in
           (("clean", z_clean), ("robust", z_rob), ("ls", z_ls))}  # fmt: skip
    print("normalized RMS error:", rms)
    assert rms["robust"] <= 1.2 * rms["clean"], rms
    assert rms["ls"] > 5.0 * rms["clean"], rms


@pytest.mark.parametrize("kind", ["cauchy", "tukey"])
def test_redescending_kernels_after_huber(kind):
    dirty, truth = _cruise(7, outlier_fraction=0.05)
    est = factors.solve(dirty, Model("euler"), robust=kind)
    assert set(est.rejected_rows) == set(truth["outlier_rows"])
    assert [st["stage"] for st in est.info["stages"]][-2:] == [kind, "least-squares refit"]
    assert est.info["stages"][0]["stage"].startswith("huber")
    _, e, sg = _determined_errors(est, truth)
    assert np.all(np.abs(e / sg) < 4.5)
    assert np.all(est.weights[np.isin(dirty.row, truth["outlier_rows"])] < 0.05)


# --------------------------------------------------------------------------------------------
# Identifiability in the estimate
# --------------------------------------------------------------------------------------------
def test_degenerate_session_reports_combinations_not_numbers():
    """Constant heading in a calm sea (no roll/pitch): INS level errors, tilt and g rotate the
    deck the same way, so only three combinations of the six are observable."""
    sc = sim.preset("degenerate", n=600, **CRUISE_SKY)
    table, truth = sim.simulate(sc, 11)
    s = session_from_frame(table)
    model = Model("level", frames.DEFAULT_PARAMS["level"])
    est = factors.solve(s, model)
    ident = est.identifiability
    undetermined = {"eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "g"}
    assert set(ident["undetermined"]) == undetermined
    p = est.params_arcsec()
    for name in undetermined:
        assert p[name]["sigma"] is None
    assert p["h"]["sigma"] is not None
    combos = ident["determined_combinations"]
    assert len(combos) == 3
    for c in combos:
        true = sum(coef * truth["params"][n] for n, coef in c["coefficients"].items())
        assert abs(c["value_arcsec"] - true) < 4 * c["sigma_arcsec"]
        # each is orthogonal to the null space: the data would move if it moved
    assert sum(1 for w in ident["weak_directions"] if w["null"]) == 3
    assert any("cannot be separated" in n and "other headings" in n for n in ident["notes"])
    json.dumps(ident, allow_nan=False)  # JSON-ready for the compare CLI


def test_roll_offset_and_starboard_tilt_give_their_difference():
    s = small_session(8, n=400, model=Model("euler"))
    est = factors.solve(s, Model("euler"))
    ident = est.identifiability
    assert ident["undetermined"] == ["droll", "tilt_stbd"]
    (combo,) = ident["determined_combinations"]
    assert combo["expression"] == "droll - tilt_stbd"
    true = TRUTH["droll"] - TRUTH["tilt_stbd"]
    assert abs(combo["value_arcsec"] - true) < 4 * combo["sigma_arcsec"]
    note = next(n for n in ident["notes"] if "cannot be separated" in n)
    assert note.startswith("droll and tilt_stbd cannot be separated by this session; only ")
    assert f"droll - tilt_stbd = {combo['value_arcsec']:.1f} +- " in note
    assert est.info["I_arcsec"] is None and est.info["A_c_sigma_deg"] is None
    # a prior on the tilt resolves it: droll = (droll - tilt_stbd) + tilt_stbd
    est2 = factors.solve(s, Model("euler"), priors={"tilt_stbd": (TRUTH["tilt_stbd"], 1.0)})
    p = est2.params_arcsec()
    assert est2.determined.all()
    assert abs(p["droll"]["value"] - TRUTH["droll"]) < 4 * p["droll"]["sigma"]
    assert p["droll"]["sigma"] == pytest.approx(math.hypot(1.0, combo["sigma_arcsec"]), rel=0.05)


def test_derived_tilt_magnitude_and_direction():
    s = small_session(9, n=400)
    est = factors.solve(s, FULL_RANK, robust="none")
    jb, js = FULL_RANK.index("tilt_bow"), FULL_RANK.index("tilt_stbd")
    tb, ts = est.x[jb], est.x[js]
    assert est.info["I_arcsec"] == pytest.approx(math.hypot(tb, ts) / ARCSEC, rel=1e-12)
    assert est.info["A_c_deg"] == pytest.approx(math.degrees(math.atan2(ts, tb)) % 360, rel=1e-12)
    # first-order propagated sigmas vs sampling a Gaussian 100x narrower than the estimate's
    # (where first order is exact to ~1 %), scaled back
    rng = np.random.default_rng(0)
    C = est.cov[np.ix_([jb, js], [jb, js])]
    smp = rng.multivariate_normal([tb, ts], C * 1e-4, size=40000)
    i_s = np.hypot(smp[:, 0], smp[:, 1]) / ARCSEC * 100.0
    a_s = np.degrees(np.arctan2(smp[:, 1], smp[:, 0])) * 100.0
    assert est.info["I_sigma_arcsec"] == pytest.approx(i_s.std(), rel=0.02)
    assert est.info["A_c_sigma_deg"] == pytest.approx(a_s.std(), rel=0.02)


# --------------------------------------------------------------------------------------------
# Convergence checks, errors, history
# --------------------------------------------------------------------------------------------
def test_start_at_the_optimum_is_accepted_with_zero_iterations():
    s = small_session(10, n=200)
    est = factors.solve(s, FULL_RANK, robust="none")
    again = factors.solve(s, FULL_RANK, robust="none", x0=est.x)
    assert again.iterations == 0
    np.testing.assert_allclose(again.x / ARCSEC, est.x / ARCSEC, atol=1e-7)


def test_non_finite_input_is_an_estimation_error():
    s = small_session(11, n=50)
    s.theo_az[7] = np.nan
    with pytest.raises(EstimationError, match="rows 9"):
        factors.solve(s, FULL_RANK)


def test_nan_cost_during_lm_is_caught_not_silently_returned():
    s = small_session(11, n=50)
    data = factors.SightingData.from_session(s)
    problem = factors.build_graph(data, FULL_RANK)
    data.sky_sigma[3] = np.nan
    with pytest.raises(EstimationError, match="not finite"):
        factors.optimize(problem, np.zeros(FULL_RANK.k))


def test_iteration_limit_raises():
    """One LM iteration from a start a degree off cannot converge (its Gauss-Newton step from
    there is still far above the polish threshold): the limit is said, not a wrong answer."""
    s = small_session(12, n=100)
    far = {name: 3600.0 for name in FULL_RANK.params}
    with pytest.raises(EstimationError, match="did not converge in 1 iterations"):
        factors.solve(s, FULL_RANK, robust="none", max_iterations=1, x0=far)


def test_bad_arguments_are_input_errors():
    s = small_session(13, n=50)
    with pytest.raises(InputError, match="robust kernel"):
        factors.solve(s, FULL_RANK, robust="l1")
    with pytest.raises(InputError, match="not estimated"):
        factors.solve(s, FULL_RANK, priors={"droll": (0.0, 1.0)})
    with pytest.raises(InputError, match="is estimated"):
        factors.solve(s, FULL_RANK, fixed={"g": 3.0})
    with pytest.raises(InputError, match="not a parameter"):
        factors.solve(s, FULL_RANK, fixed={"eps_n": 3.0})


def test_fixed_values_enter_the_model():
    """A fixed, non-estimated parameter at its true value gives the same fit as estimating it
    on data made with it; fixing it at zero instead shifts the estimates."""
    model = Model("euler", ("dpitch", "dheading", "tilt_bow", "c", "b", "g", "h"))
    s = small_session(15, n=300, model=Model("euler", model.params + ("tilt_stbd",)))
    good = factors.solve(s, model, fixed={"tilt_stbd": TRUTH["tilt_stbd"]}, robust="none")
    bad = factors.solve(s, model, robust="none")
    assert good.rms_arcsec < 6.0 < bad.rms_arcsec


@pytest.mark.parametrize(
    "text, expected",
    [("tilt_bow=12.5+-2", ("tilt_bow", 12.5, 2.0)), (" c = -3 ± 0.5", ("c", -3.0, 0.5))],
)
def test_parse_prior(text, expected):
    assert factors.parse_prior(text) == expected


@pytest.mark.parametrize(
    "text, msg",
    [
        ("tilt_bow=12.5", "NAME=VALUE\\+-SIGMA"),
        ("tilt=1+-2", "unknown parameter 'tilt'"),
        ("c=x+-2", "must be numbers"),
        ("c=1+-0", "positive"),
        ("c=1+-nan", "positive"),
    ],
)
def test_parse_prior_errors(text, msg):
    with pytest.raises(InputError, match=msg):
        factors.parse_prior(text)


def test_history_on_growing_prefixes():
    s = small_session(14, n=400)
    est = factors.solve(s, FULL_RANK, robust="none", history_points=12)
    h = est.history
    assert h["x"].shape == (len(h["n"]), FULL_RANK.k) == h["sigma"].shape
    assert np.all(np.diff(h["n"]) > 0) and h["n"][-1] == s.n
    np.testing.assert_allclose(h["x"][-1] / ARCSEC, est.x / ARCSEC, atol=1e-6)
    np.testing.assert_allclose(h["sigma"][-1], est.sigma(), rtol=1e-3)
    fin = np.isfinite(h["sigma"][:, 0])
    assert fin[-1] and h["sigma"][fin, 0][0] > h["sigma"][-1, 0]  # sigma shrinks with n


def test_history_survives_short_prefixes_with_unobservable_directions():
    """The bundled example in the euler model (droll and tilt_stbd one combination) with its
    first prefixes of a handful of sightings: GTSAM's 'indeterminant system' on a prefix is an
    EstimationError inside optimize, so the history keeps going instead of crashing."""
    import importlib.resources

    from inscal_fg.session import read_session

    s = read_session(str(importlib.resources.files("inscal_fg") / "data" / "example_session.csv"))
    model = Model("euler")
    est = factors.solve(s, model, robust="none", history_points=20)
    h = est.history
    assert h["n"][0] < 20 and h["n"][-1] == s.n
    det = est.determined  # droll, tilt_stbd: only their difference is fixed (the gauge wanders)
    assert not det[model.index("droll")] and not det[model.index("tilt_stbd")]
    np.testing.assert_allclose(h["x"][-1][det] / ARCSEC, est.x[det] / ARCSEC, atol=1e-6)
    diff = h["x"][:, model.index("droll")] - h["x"][:, model.index("tilt_stbd")]
    assert diff[-1] == pytest.approx(est.x[0] - est.x[model.index("tilt_stbd")], abs=1e-9)


# --------------------------------------------------------------------------------------------
# Real data: the MMT pointing run of the star-places issue, through this estimator
# --------------------------------------------------------------------------------------------
def test_mmt_k_and_e_reproduces_tpoint_through_the_factor_graph():
    """TPOINT's published eight-term fit of k_and_e.dat (pytelpoint, tests/data/README.md), in
    our north-based frame and names (issue 3): values to 0.05 arcsec; our sigmas (s0-scaled)
    times sqrt((2N - k) / N) give TPOINT's sky-RMS-scaled sigmas."""
    from pathlib import Path

    from inscal_fg.tpoint import read_indat

    s = read_indat(Path(__file__).parent / "data" / "k_and_e.dat", azimuth_zero="south")
    terms = ("g", "h", "c", "b", "tilt_bow", "tilt_stbd", "tf", "tx")
    expected = dict(g=-1209.2612, h=2.9933, c=5.9455, b=3.4724, tilt_bow=-2.4950,
                    tilt_stbd=10.3347, tf=21.4118, tx=-2.7165)  # fmt: skip
    tpoint_sigma = dict(g=1.29, h=0.30, c=1.87, b=1.55, tilt_bow=0.12, tilt_stbd=0.12,
                        tf=0.89, tx=0.28)  # fmt: skip
    est = factors.solve(s, Model("euler", terms))  # the default: Huber, refit
    assert est.rejected_rows == [] and est.iterations > 0 and est.determined.all()
    p = est.params_arcsec()
    n, k = s.n, len(terms)
    for name in terms:
        assert p[name]["value"] == pytest.approx(expected[name], abs=0.05), name
        tpoint_style = p[name]["sigma"] * math.sqrt((2 * n - k) / n)
        assert tpoint_style == pytest.approx(tpoint_sigma[name], abs=0.006), name
    assert est.sky_rms_arcsec == pytest.approx(0.93, abs=0.01)
    assert est.s0 == pytest.approx(est.sky_rms_arcsec * math.sqrt(n / (2 * n - k)), rel=1e-9)
    # g, c and b: the strong correlations of real pointing runs (docs/conventions.md section 7)
    notes = " ".join(est.identifiability["notes"])
    assert "c and b are strongly correlated" in notes


def test_progress_callback_and_json_ready_report():
    s = small_session(16, n=200)
    s.theo_az[[3, 99]] += 0.5 * np.pi / 180  # two outliers
    calls = []
    est = factors.solve(s, FULL_RANK, progress=lambda stage, done, total: calls.append(stage))
    assert calls and calls[0].startswith("huber") and "least-squares refit" in calls
    assert est.rejected_rows == [5, 101]
    assert [d["row"] for d in est.info["rejected"]] == [5, 101]
    # the reported residual is on the sky: 0.5 deg of azimuth times cos(el), plus noise
    expected = 1800.0 * np.cos(s.theo_el[3])
    assert est.info["rejected"][0]["daz_arcsec"] == pytest.approx(expected, abs=25.0)
    json.dumps(est.info, allow_nan=False)
    json.dumps(est.identifiability, allow_nan=False)
    json.dumps(est.params_arcsec(), allow_nan=False)


# --------------------------------------------------------------------------------------------
# The noise level: s0 of session sigmas, its chi-square test and the scaling
# --------------------------------------------------------------------------------------------
def _with_sigma_columns(session: Session, factor: float) -> Session:
    """The session with sigma columns ``factor`` times the true noise of the cruise (3")."""
    import dataclasses

    n = session.n
    return dataclasses.replace(
        session,
        sigma_az=np.full(n, 3.0 * factor * ARCSEC) / np.cos(session.theo_el),
        sigma_el=np.full(n, 3.0 * factor * ARCSEC),
    )


def test_sigma_columns_too_small_scale_the_covariance_by_s0_squared():
    """Sigma columns 2.5 times too small: s0 = 2.5 (chi-square test significant), the
    covariance is that of the right sigmas (s0^2 applied), a warning names the factor;
    --trust-sigmas keeps the given (optimistic) sigmas and says so."""
    s, _ = _cruise(21)
    model = Model("euler")
    right = factors.solve(_with_sigma_columns(s, 1.0), model, robust="none")
    small = _with_sigma_columns(s, 1.0 / 2.5)
    scaled = factors.solve(small, model, robust="none")
    kept = factors.solve(small, model, robust="none", trust_sigmas=True)
    nl = scaled.info["noise_level"]
    assert nl["s0"] == pytest.approx(2.5 * right.s0, rel=1e-6)
    assert nl["s0"] == pytest.approx(2.5, rel=0.08)
    assert nl["above"] and nl["applied"] and not nl["trusted"] and nl["source"] == "session"
    assert nl["interval_95"][0] < nl["s0"] < nl["interval_95"][1]
    assert not right.info["noise_level"]["above"] and not right.info["noise_level"]["applied"]
    det = right.determined
    sig_right = np.sqrt(np.diag(right.cov))[det]  # at the right sigmas, not rescaled
    # scaled: (cov at sigma / 2.5) * (2.5 s0_right)^2 = cov_right * s0_right^2 (to the
    # solver's convergence: the gauge-pinned direction's neighbours differ by ~1e-5)
    np.testing.assert_allclose(scaled.sigma()[det], sig_right * right.s0, rtol=1e-4)
    np.testing.assert_allclose(kept.sigma()[det], sig_right / 2.5, rtol=1e-4)
    (w,) = scaled.info["warnings"]
    assert f"s0 = {nl['s0']:.3g}" in w and "--trust-sigmas" in w and "scaled by s0^2" in w
    assert kept.info["noise_level"]["trusted"] and not kept.info["noise_level"]["applied"]
    (w,) = kept.info["warnings"]
    assert "kept as given" in w and "too small" in w
    # the estimate itself does not change (no priors: the noise level only scales the covariance)
    np.testing.assert_allclose(scaled.x, kept.x, atol=1e-12)


def test_right_sigma_columns_pass_the_noise_test_over_seeds():
    """Sigmas as simulated: s0 near 1 and "above" (a 1 % test) on at most one of 20 seeds."""
    model = Model("euler")
    above = 0
    for seed in range(20):
        s, _ = _cruise(300 + seed)
        est = factors.solve(_with_sigma_columns(s, 1.0), model, robust="none")
        nl = est.info["noise_level"]
        assert abs(nl["s0"] - 1.0) < 0.1
        assert nl["dof"] == 2 * s.n - (model.k - 1)  # droll/tilt_stbd: one null direction
        above += nl["above"]
    assert above <= 1


def test_robust_none_on_a_noisy_well_posed_session_is_a_noise_problem_not_geometry():
    """Issue 12: --robust none on a session with 5 % outliers. The same geometry gives c +- 3
    with Huber, so c, b, g (and the INS terms) are *weak* with cause outliers and the advice
    --robust huber -- never "cannot be separated" (undetermined) or "wider elevation range"."""
    s, _ = _cruise(7, outlier_fraction=0.05)
    model = Model("euler")
    ls = factors.solve(s, model, robust="none")
    hub = factors.solve(s, model, robust="huber")
    st_ls = dict(zip(model.params, ls.status(), strict=True))
    st_hub = dict(zip(model.params, hub.status(), strict=True))
    # undetermined is geometry only: the same two parameters either way
    assert ls.identifiability["undetermined"] == hub.identifiability["undetermined"]
    assert {n for n, v in st_ls.items() if v == "undetermined"} == {"droll", "tilt_stbd"}
    assert st_ls["c"] == st_ls["b"] == st_ls["g"] == "weak"
    assert st_hub["c"] == st_hub["b"] == st_hub["g"] == "determined"
    assert hub.params_arcsec()["c"]["sigma"] < 5.0
    (weak_note,) = [n for n in ls.identifiability["notes"] if n.startswith("weak (")]
    assert "not geometry" in weak_note and "--robust huber" in weak_note
    assert "elevation range" not in weak_note
    causes = {w["cause"] for w in ls.identifiability["weak_directions"] if w["weak"]}
    assert causes == {"outliers"}
    # weak parameters keep their value and sigma in the report form
    assert ls.params_arcsec()["c"]["sigma"] > 60.0
