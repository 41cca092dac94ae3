"""The INS time delay ``latency`` (issue 23): its model, rates, identifiability and check."""

from __future__ import annotations

import numpy as np
import pytest
from inscal_fg.frames import ARCSEC

from inscal_fg import frames


def _numerical_jacobian(args, x, model, rates, step=1e-3 * ARCSEC):
    J = np.empty((args[0].size, 2, model.k))
    for j in range(model.k):
        d = np.zeros(model.k)
        d[j] = step
        rp, _ = frames.residual_and_jacobian(*args, x + d, model, rates=rates, jacobian=False)
        rm, _ = frames.residual_and_jacobian(*args, x - d, model, rates=rates, jacobian=False)
        J[:, :, j] = (rp - rm) / (2 * step)
    return J


@pytest.mark.parametrize("columns", [3, 6])
@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_latency_jacobian_analytic_matches_numerical(ins_model, columns):
    rng = np.random.default_rng(23)
    n = 60
    model = frames.Model(ins_model, frames.DEFAULT_PARAMS[ins_model] + ("latency",))
    az, el = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.2, 1.2, n)
    roll, pitch = rng.normal(0, 0.1, n), rng.normal(0, 0.05, n)
    heading = rng.uniform(0, 2 * np.pi, n)
    rates = rng.normal(0, 0.08, (n, 3))  # rad/s: up to ~15 deg/s
    if columns == 6:  # second derivatives too: up to ~0.2 rad/s^2 (a 6 deg, 3 s roll)
        rates = np.concatenate([rates, rng.normal(0, 0.2, (n, 3))], axis=1)
    x = rng.normal(0, 30, model.k) * ARCSEC
    x[model.index("latency")] = 40.0 * ARCSEC  # 40 ms: the second-order part matters
    obs_az, obs_el, _ = frames.predict_reading(az, el, roll, pitch, heading, x, model, rates=rates)
    args = (obs_az + 1e-5, obs_el - 2e-5, az, el, roll, pitch, heading)
    _, J = frames.residual_and_jacobian(*args, x, model, rates=rates)
    Jn = _numerical_jacobian(args, x, model, rates)
    j = model.index("latency")
    scale = np.max(np.abs(J[:, :, j]))
    assert scale > 1.0  # (a 0.08 rad/s rate: the partial is rate * 1e-3 s / ARCSEC ~ 16)
    # central differences of a 1e-3 ms step: truncation ~1e-10, rounding ~1e-13 / 5e-9
    assert np.max(np.abs(J - Jn)) < 1e-6
    assert np.max(np.abs(J[:, :, j] - Jn[:, :, j])) < 1e-7 * scale


def test_latency_is_the_attitude_at_the_shifted_time():
    """A row's reported attitude at t + L (first order: att + L rate) is what the model uses:
    the prediction with latency L equals the prediction at the shifted reported attitude."""
    rng = np.random.default_rng(5)
    n = 20
    model = frames.Model("euler", ("droll", "latency"))
    az, el = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.2, 1.2, n)
    roll, pitch, heading = rng.normal(0, 0.1, n), rng.normal(0, 0.05, n), rng.uniform(0, 6, n)
    rates = rng.normal(0, 0.08, (n, 3))
    L_ms = 7.0
    x = np.array([0.0, L_ms * ARCSEC])
    a1, e1, _ = frames.predict_reading(az, el, roll, pitch, heading, x, model, rates=rates)
    s = L_ms * 1e-3
    a2, e2, _ = frames.predict_reading(
        az, el, roll + s * rates[:, 0], pitch + s * rates[:, 1], heading + s * rates[:, 2],
        np.zeros(2), model,
    )  # fmt: skip
    assert np.max(np.abs(frames.wrap_pi(a1 - a2))) < 1e-12
    assert np.max(np.abs(e1 - e2)) < 1e-12
    # correct_reading inverts it with the same rates
    az_l, el_l = frames.correct_reading(a1, e1, roll, pitch, heading, x, model, rates=rates)
    assert np.max(np.abs(frames.wrap_pi(az_l - az))) < 1e-9
    assert np.max(np.abs(el_l - el)) < 1e-9


def test_latency_is_a_parameter_of_both_models_and_not_a_default():
    for ins in ("euler", "level"):
        assert "latency" in frames.Model(ins, ("latency",)).params
        assert "latency" not in frames.DEFAULT_PARAMS[ins]
        assert frames.is_param("latency", ins)
        assert frames.Model(ins, ("c", "latency")).reading_terms == ("c",)
    assert frames.param_unit("latency") == "ms"
    assert frames.param_unit("c") == "arcsec"
    # the internal unit: ms * ARCSEC, so the arcsec conversions read ms
    m = frames.Model("euler", ("latency",))
    assert frames.params_dict(m, frames.params_vector(m, {"latency": 5.0})) == {"latency": 5.0}


# --------------------------------------------------------------------------------------------
# Rates: the columns, the interpolant, gaps and sparse rows
# --------------------------------------------------------------------------------------------
from inscal_fg.errors import InputError  # noqa: E402

from inscal_fg import session as session_mod  # noqa: E402
from inscal_fg import simulate  # noqa: E402


def _latency_session(seed=1, **overrides):
    sc = simulate.preset("latency", **overrides)
    table, truth = simulate.simulate(sc, seed)
    return session_mod.session_from_frame(table, path="L.csv"), truth


def test_rates_from_columns_and_interpolant_agree_on_a_smooth_series():
    """The simulator's rate columns are the exact rates of the logged attitude (central
    difference of the attitude functions, error ~1e-9 deg/s); the spline of the 10 Hz series
    must match them. Tolerance 2e-3 deg/s: the spline's end slopes (the cubic through four
    samples) err by ~h^3 A w^4 / 4 = 6e-4 deg/s for the 6 deg, 8 s roll (interior: far less);
    2e-3 deg/s times a 5 ms delay is 1e-5 deg = 0.04 arcsec, 1 % of the 3 arcsec noise."""
    s, _ = _latency_session(n=600, write_rates=True)
    assert s.ins_rate is not None and s.rate_info()["source"] == "columns"
    cols = s.attitude_rates()
    spline, ok, gap = session_mod.interpolated_rates(s.t_s, s.roll, s.pitch, s.heading, s.pass_id)
    assert ok.all() and 0.4 < gap < 0.6  # 5 x the 0.1 s step
    err_dps = np.rad2deg(np.abs(spline - cols))
    assert np.rad2deg(np.max(np.abs(cols[:, 0]))) > 4.0  # the roll really turns
    assert err_dps.max() < 2e-3
    interior = np.ones(s.n, dtype=bool)
    first = np.flatnonzero(np.diff(s.pass_id.astype(int), prepend=-1))
    for a in first:
        interior[a : a + 2] = False
        interior[max(a - 2, 0) : a] = False
    interior[-2:] = False
    assert err_dps[interior].max() < 2e-4


def test_rates_written_and_read_back(tmp_path):
    s, _ = _latency_session(n=300, write_rates=True)
    p = tmp_path / "r.csv"
    session_mod.write_session_csv(s, p)
    back = session_mod.read_session(str(p))
    assert np.array_equal(back.ins_rate, s.ins_rate)
    assert back.extra is None or not any("rate" in c for c in back.extra.columns)


def test_gaps_and_sparse_rows_have_no_rate_and_are_said():
    t = np.concatenate([np.arange(50) * 0.1, 20.0 + np.arange(3) * 0.1, 40.0 + np.arange(50) * 0.1])
    w = 2 * np.pi / 8
    roll = 0.1 * np.sin(w * t)
    z = np.zeros_like(t)
    rates, ok, gap = session_mod.interpolated_rates(t, roll, z, z + 1.0)
    assert gap == pytest.approx(0.5)
    assert not ok[50:53].any() and ok[:50].all() and ok[53:].all()
    assert np.all(rates[50:53] == 0.0)
    assert np.max(np.abs(rates[ok, 0] - 0.1 * w * np.cos(w * t[ok]))) < 1e-4
    # a session with a third of its sightings isolated: the latency fit warns
    s, _ = _latency_session(n=400)
    iso = s.subset(np.r_[0:100, 100:400:30])  # a subset keeps the parent's rates
    assert iso.rate_info()["n_without"] == 0
    sparse = session_mod.session_from_frame(
        session_mod.session_to_frame(s).iloc[np.r_[0:100, 100:400:30]], path="sp.csv"
    )
    assert sparse.rate_info()["n_without"] > 0
    text = " ".join(session_mod.latency_warnings(sparse))
    assert "no attitude rate" in text and "no information on latency" in text


def test_unsorted_and_heading_wrap():
    rng = np.random.default_rng(3)
    t = np.arange(200) * 0.1
    heading = (6.2 + 0.05 * t) % (2 * np.pi)  # crosses 0
    order = rng.permutation(200)
    z = np.zeros(200)
    r, ok, _ = session_mod.interpolated_rates(t[order], z, z, heading[order])
    assert ok.all() and np.max(np.abs(r[:, 2] - 0.05)) < 1e-9


@pytest.mark.parametrize(
    ("cell", "what"),
    [("abc", "is not a number"), ("", "empty value"), ("500", "outside [-100, 100]")],
)
def test_a_bad_rate_cell_is_one_line_naming_file_row_column(tmp_path, cell, what):
    s, _ = _latency_session(n=50, write_rates=True)
    frame = session_mod.session_to_frame(s).astype({"ins_pitch_rate_dps": object})
    frame.loc[6, "ins_pitch_rate_dps"] = cell
    p = tmp_path / "bad.csv"
    frame.to_csv(p, index=False)
    with pytest.raises(InputError) as err:
        session_mod.read_session(str(p))
    msg = str(err.value)
    assert msg.startswith(f"{p}:8:ins_pitch_rate_dps: ") and what in msg
    assert "\n" not in msg


def test_rate_columns_all_three_or_none(tmp_path):
    s, _ = _latency_session(n=50, write_rates=True)
    frame = session_mod.session_to_frame(s).drop(columns=["ins_heading_rate_dps"])
    p = tmp_path / "two.csv"
    frame.to_csv(p, index=False)
    with pytest.raises(InputError) as err:
        session_mod.read_session(str(p))
    msg = str(err.value)
    assert msg.startswith(f"{p}:1:ins_heading_rate_dps: ") and "all three" in msg


# --------------------------------------------------------------------------------------------
# Simulator, factor graph, identifiability, the check
# --------------------------------------------------------------------------------------------
from inscal_fg import checks, factors  # noqa: E402

PARAMS_L = ("droll", "dpitch", "dheading", "tilt_bow", "c", "b", "g", "h", "latency")
"""Every term determined: tilt_stbd left out, droll carries droll - tilt_stbd."""


def test_simulated_delay_is_the_attitude_of_t_minus_latency():
    """The logged INS values are the reported attitude of t_s - latency, exactly: a session
    with latency 5 ms is the undelayed session with its INS columns taken 5 ms earlier."""
    s5, _ = _latency_session(n=300)
    s0, _ = _latency_session(n=300, params_arcsec={**simulate.preset("latency").params_arcsec,
                                                     "latency": 0.0})  # fmt: skip
    assert np.array_equal(s5.theo_az, s0.theo_az) and np.array_equal(s5.theo_el, s0.theo_el)
    # roll(t - L) = roll(t) - L rate(t) + O(L^2): the difference follows the rate
    d = s5.roll - s0.roll
    rate = s0.attitude_rates()[:, 0]
    assert np.max(np.abs(d + 5e-3 * rate)) < 1e-6  # rad: 5e-3^2/2 * 3.7 deg/s^2 = 8e-7
    assert np.max(np.abs(d)) > 1e-4


def test_factor_graph_recovers_latency_within_3_sigma():
    s, truth = _latency_session(seed=7, n=1500)
    assert truth["params"]["latency"] == 5.0
    est = factors.solve(s, frames.Model("euler", PARAMS_L))
    p = est.params_arcsec()["latency"]
    assert p["status"] == "determined" and p["unit"] == "ms"
    assert 0 < p["sigma"] < 0.05  # ms
    assert abs(p["value"] - 5.0) < 3 * p["sigma"]
    want = {**truth["params"], "droll": truth["params"]["droll"] - truth["params"]["tilt_stbd"]}
    for name in PARAMS_L[:-1]:  # and the other terms with it
        q = est.params_arcsec()[name]
        assert abs(q["value"] - want[name]) < 4 * q["sigma"], name


def test_a_calm_ship_gives_no_information_on_the_delay():
    """No roll, pitch or yaw: the latency partial is exactly zero, the one rule calls it
    undetermined; a barely rolling ship (5e-4 deg): weak, with the rule's note naming it.
    (A calm ship cannot separate the INS level offsets from the tilt either: the terms here
    are those it can fix.)"""
    calm = dict(roll_amp_deg=(), roll_period_s=(), roll_phase_deg=(), pitch_amp_deg=(),
                pitch_period_s=(), pitch_phase_deg=(), yaw_amp_deg=0.0)  # fmt: skip
    model = frames.Model("euler", ("dheading", "c", "b", "h", "latency"))
    s, _ = _latency_session(seed=2, n=800, **calm)
    assert np.max(np.abs(s.attitude_rates())) < 1e-12  # rad/s: round-off of a constant
    est = factors.solve(s, model)
    assert est.params_arcsec()["latency"]["status"] == "undetermined"
    assert "latency" in est.identifiability["undetermined"]
    notes = " ".join(str(n) for n in est.identifiability.get("notes", []))
    assert "a ship that does not move gives no information on it" in notes
    barely = {**calm, "roll_amp_deg": (0.0005,), "roll_period_s": (8.0,), "roll_phase_deg": (0.0,)}
    s, _ = _latency_session(seed=2, n=800, **barely)
    est = factors.solve(s, model)
    p = est.params_arcsec()["latency"]
    assert p["status"] == "weak" and p["sigma"] > 60.0  # ms: the weak threshold read in ms
    assert any("latency" in str(n) for n in est.identifiability.get("notes", []))


def _checked(session, model, seed_note=""):
    est = factors.solve(session, model)
    fr = checks.fit_residuals(session, est)
    return checks.check_latency(session, fr, est.model), est


def test_the_check_fires_on_a_delay_left_out_and_not_on_a_clean_session():
    model = frames.Model("euler", PARAMS_L[:-1])
    s, _ = _latency_session(seed=11, n=1000)
    lat, _ = _checked(s, model)
    assert lat.failed and "add latency to --params" in lat.advice
    assert abs(lat.statistic["delay_ms"] - 5.0) < 4 * lat.statistic["sigma_ms"]
    clean_params = {**simulate.preset("latency").params_arcsec, "latency": 0.0}
    s0, _ = _latency_session(seed=11, n=1000, params_arcsec=clean_params)
    lat0, _ = _checked(s0, model)
    assert lat0.status == "passed", lat0.message
    # latency estimated: nothing to test
    lat_in, _ = _checked(s, frames.Model("euler", PARAMS_L))
    assert lat_in.status == "not_applicable"


def test_the_latency_advice_comes_before_the_random_walk_advice():
    wh = checks.Check("whiteness", "failed", {}, {}, "a drift", "fit the drift: --random-walk ...")
    lat = checks.Check("latency", "failed", {"z": 9.0}, {"z_max": 2.8}, "delay", "add latency to"
                       " --params")  # fmt: skip
    checks.merge_latency(wh, lat)
    assert wh.advice.index("add latency") < wh.advice.index("--random-walk")
    assert wh.details["latency"]["status"] == "failed"
    ok = checks.Check("whiteness", "passed", {}, {}, "fine")
    checks.merge_latency(ok, checks.Check("latency", "not_applicable", message="x"))
    assert ok.status == "passed" and ok.details["latency"]["status"] == "not_applicable"


# --------------------------------------------------------------------------------------------
# apply: the delay corrects tracking data
# --------------------------------------------------------------------------------------------
def _level_miss_arcsec(out, s):
    az = np.radians(out["level_az_deg"].to_numpy(dtype=float))
    el = np.radians(out["level_el_deg"].to_numpy(dtype=float))
    d = frames.sky_residual(az, el, s.ref_az, s.ref_el)
    return np.sqrt(np.mean(d**2)) / ARCSEC


@pytest.mark.parametrize("rate_columns", [False, True])
def test_apply_corrects_with_the_calibrated_delay(tmp_path, rate_columns):
    from inscal_fg.apply import apply_calibration
    from inscal_fg.calibration import calibration_dict, save_calibration

    s, _ = _latency_session(seed=4, n=1200, write_rates=rate_columns)
    track = tmp_path / "track.csv"
    session_mod.write_session_csv(s, track)
    rms = {}
    for ps in (PARAMS_L, PARAMS_L[:-1]):
        est = factors.solve(s, frames.Model("euler", ps))
        cal = tmp_path / f"cal{len(ps)}.json"
        save_calibration(cal, calibration_dict(est, str(track), s.n))
        out, _ = apply_calibration(cal, track)
        rms[len(ps)] = _level_miss_arcsec(out, s)
    # with the delay: the 3 arcsec noise (sky rms per component); without it the delay's
    # 5 ms x up to 4.7 deg/s (85 arcsec peak) stays in the corrected directions
    assert rms[len(PARAMS_L)] < 3.5
    assert rms[len(PARAMS_L) - 1] > 10.0


def test_second_order_delay_is_the_attitude_at_the_shifted_time():
    """A 35 ms delay on the rolling preset (6 deg in 8 s): the logged attitude carried to the
    sighting's time by ``frames.delayed_attitude`` with the session's rates and second
    derivatives (:meth:`Session.latency_rates`) is the undelayed one to third order,
    L^3 / 6 * 6 deg * w^3 = 3.6e-7 rad; the first-order step alone misses by L^2 / 2 *
    6 deg * w^2 = 4e-5 rad (9 arcsec)."""
    base = simulate.preset("latency").params_arcsec
    s35, _ = _latency_session(n=600, params_arcsec={**base, "latency": 35.0})
    s0, _ = _latency_session(n=600, params_arcsec={**base, "latency": 0.0})
    motion = s35.latency_rates(frames.Model("euler", PARAMS_L), None)
    assert motion.shape == (s35.n, 6)
    L = 35e-3
    second = frames.delayed_attitude(s35.roll, s35.pitch, s35.heading, L, motion)
    first = frames.delayed_attitude(s35.roll, s35.pitch, s35.heading, L, motion[:, :3])
    interior = np.ones(s35.n, dtype=bool)  # the spline's ends (per pass) are cruder
    for a in np.flatnonzero(np.diff(s35.pass_id.astype(int), prepend=-1)):
        interior[max(a - 3, 0) : a + 3] = False
    interior[-3:] = False
    for i, want in enumerate((s0.roll, s0.pitch)):
        miss2 = np.abs(second[i] - want)[interior]
        miss1 = np.abs(first[i] - want)[interior]
        assert miss2.max() < 1e-6, i
        assert miss1.max() > 1e-5, i
    # a subset takes its parent's second derivatives (its neighbours are the file's)
    sub = s35.subset(np.arange(s35.n) % 3 == 0)
    assert np.array_equal(sub.attitude_accels(), s35.attitude_accels()[::3])


def test_a_long_delay_is_fitted_to_the_noise():
    """A 35 ms delay: with the first-order step the residuals kept an 8 arcsec roll-period
    term (whiteness and resonance failed, dheading and g 4-5 sigma off); with the second-order
    step every term is within 4 sigma and the checks pass."""
    base = simulate.preset("latency").params_arcsec
    s, truth = _latency_session(seed=3, n=2000, params_arcsec={**base, "latency": 35.0})
    est = factors.solve(s, frames.Model("euler", PARAMS_L))
    want = {**truth["params"], "droll": truth["params"]["droll"] - truth["params"]["tilt_stbd"]}
    p = est.params_arcsec()
    for name in PARAMS_L:
        assert abs(p[name]["value"] - want[name]) < 4 * p[name]["sigma"], name
    from inscal_fg.diagnostics import resonance

    fr = checks.fit_residuals(s, est)
    wh = checks.check_whiteness(fr, est.model, {})
    assert wh.status == "passed", wh.message
    res = resonance.check_resonance(fr, est.model.params)
    assert res.status == "passed", res.message
