"""Tests of the exact measurement model (frames.py) against independent references.

References: the paper's linearized eq. (1)-(4) (first order, with a quadratic error), central
differences (the analytic Jacobian), GTSAM's Rot3.Expmap (the SO(3) exponential), round trips,
and hand-derived special cases (pure heading offset, small level errors, tilt sign).
"""

from __future__ import annotations

import numpy as np
import pytest
from inscal_fg.frames import ARCSEC, Model

from inscal_fg import frames

DEG = np.pi / 180.0
THEO_ONLY = ("tilt_bow", "tilt_stbd", "c", "b", "g", "h")


def _theodolite_state(rng: np.random.Generator, scale_rad: float) -> dict[str, float]:
    """Random theodolite errors of about ``scale_rad`` each (rad), fixed signs per draw."""
    return {
        name: float(scale_rad * rng.uniform(0.5, 1.0) * rng.choice([-1, 1])) for name in THEO_ONLY
    }


def _exact_minus_paper(
    deck_az: np.ndarray, deck_el: np.ndarray, p: dict[str, float]
) -> tuple[np.ndarray, np.ndarray]:
    """(exact correction - paper eq. (1)-(2) correction) in azimuth and elevation (rad).

    With the INS attitude zero, the forward model maps the deck direction to the reading;
    the correction is deck minus reading.
    """
    model = Model("euler", THEO_ONLY)
    x = np.array([p[n] for n in THEO_ONLY])
    zero = np.zeros_like(deck_az)
    read_az, read_el, _ = frames.predict_reading(deck_az, deck_el, zero, zero, zero, x, model)
    exact_dA = frames.wrap_pi(deck_az - read_az)
    exact_dE = deck_el - read_el
    I_rad, A_c = frames.tilt_polar(p["tilt_bow"], p["tilt_stbd"])
    paper_dA, paper_dE = frames.paper_theodolite_correction(
        deck_az, deck_el, I_rad, A_c, c=p["c"], b=p["b"], g=p["g"], h=p["h"]
    )  # paper eq. (1)-(2)
    return exact_dA - paper_dA, exact_dE - paper_dE


def test_exact_model_matches_paper_eq_1_2_to_first_order_with_quadratic_error():
    rng = np.random.default_rng(20260101)
    deck_az = rng.uniform(0.0, 2 * np.pi, 200)
    deck_el = rng.uniform(5 * DEG, 60 * DEG, 200)
    base = _theodolite_state(rng, 1.0 * DEG)
    scales = 0.5 ** np.arange(13)  # 1 degree down to 0.88 arcsec
    assert scales[-1] * 3600.0 < 1.0
    diffs = []
    for s in scales:
        p = {k: v * s for k, v in base.items()}
        dA, dE = _exact_minus_paper(deck_az, deck_el, p)
        diffs.append(max(np.max(np.abs(dA * np.cos(deck_el))), np.max(np.abs(dE))))
    diffs = np.array(diffs)
    # first order: the difference is tiny compared with the errors themselves
    size = scales * np.max(np.abs(list(base.values())))
    assert np.all(diffs < 0.05 * size)
    # second order: halving every error divides the difference by ~4
    ratios = diffs[:-1] / diffs[1:]
    np.testing.assert_allclose(ratios, 4.0, rtol=0.1)


def test_paper_eq_3_4_pure_tilt_quadratic():
    """Eq. (3)-(4): only the vertical-axis tilt, sizes from 1 degree to 1 arcsec."""
    rng = np.random.default_rng(7)
    deck_az = rng.uniform(0.0, 2 * np.pi, 100)
    deck_el = rng.uniform(10 * DEG, 60 * DEG, 100)
    A_c = 1.234
    prev = None
    for I_arcsec in 3600.0 * 0.5 ** np.arange(13):
        I_rad = I_arcsec * ARCSEC
        p = dict.fromkeys(THEO_ONLY, 0.0)
        p["tilt_bow"], p["tilt_stbd"] = frames.paper_tilt_components(I_rad, A_c)  # eq. (5)-(6)
        dA, dE = _exact_minus_paper(deck_az, deck_el, p)
        d = max(np.max(np.abs(dA * np.cos(deck_el))), np.max(np.abs(dE)))
        assert d < 0.05 * I_rad
        if prev is not None:
            assert 3.6 < prev / d < 4.4
        prev = d


def test_tilt_toward_the_star_raises_the_reading():
    """Sign of eq. (2): a vertical axis tilted by I toward the star's deck azimuth makes the
    theodolite read the star I higher (its zenith leans toward the star), so the correction
    dE = -h - I cos(A - A_c) is -I; the same tilt away from the star reads it I lower.
    docs/conventions.md: tilt_bow = I cos A_c > 0 is a tilt toward the bow."""
    I_rad = 30.0 * ARCSEC
    model = Model("euler", ("tilt_bow", "tilt_stbd"))
    el = np.array([20 * DEG])
    for A_c in (0.0, 0.7, np.pi / 2, 4.0):
        tb, ts = frames.paper_tilt_components(I_rad, A_c)
        x = np.array([tb, ts])
        zero = np.zeros(1)
        _, el_toward, _ = frames.predict_reading(np.array([A_c]), el, zero, zero, zero, x, model)
        _, el_away, _ = frames.predict_reading(
            np.array([A_c + np.pi]), el, zero, zero, zero, x, model
        )
        np.testing.assert_allclose(el_toward - el, I_rad, rtol=1e-6)
        np.testing.assert_allclose(el_away - el, -I_rad, rtol=1e-6)
        _, dE = frames.paper_theodolite_correction(np.array([A_c]), el, I_rad, A_c)
        np.testing.assert_allclose(dE, -(el_toward - el), rtol=1e-6)
    # the bow direction: tilt_bow > 0 raises a star seen over the bow
    x = np.array([I_rad, 0.0])
    _, el_bow, _ = frames.predict_reading(np.zeros(1), el, zero, zero, zero, x, model)
    assert el_bow[0] - el[0] == pytest.approx(I_rad, rel=1e-6)


# --------------------------------------------------------------------------------------------
# Analytic Jacobian vs central differences
# --------------------------------------------------------------------------------------------
def _random_sightings(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    ref_az = rng.uniform(0.0, 2 * np.pi, n)
    ref_el = rng.uniform(15 * DEG, 60 * DEG, n)
    ref_el[:3] = 60 * DEG  # include the 60-degree elevations explicitly
    roll = rng.uniform(-10 * DEG, 10 * DEG, n)
    pitch = rng.uniform(-5 * DEG, 5 * DEG, n)
    heading = rng.uniform(0.0, 2 * np.pi, n)
    return ref_az, ref_el, roll, pitch, heading


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_analytic_jacobian_matches_central_differences(ins_model):
    rng = np.random.default_rng(42 if ins_model == "euler" else 43)
    params = frames.INS_PARAMS[ins_model] + frames.THEODOLITE_PARAMS
    model = Model(ins_model, params)
    data = _random_sightings(rng, 40)
    step = 1e-6
    for trial in range(3):
        # 1-degree biases and tilts; tx kept modest so tx cotE stays invertible at low el
        x = rng.uniform(-1.0, 1.0, model.k) * DEG
        x[model.index("tx")] = rng.uniform(-60, 60) * ARCSEC
        if trial == 2:
            x[:] = 0.0  # the linearization point of a fresh solve
        _, _, J = frames.predict_reading(*data, x, model, jacobian=True)
        for j, name in enumerate(model.params):
            dx = np.zeros(model.k)
            dx[j] = step
            az_p, el_p, _ = frames.predict_reading(*data, x + dx, model)
            az_m, el_m, _ = frames.predict_reading(*data, x - dx, model)
            num = np.stack(
                [frames.wrap_pi(az_p - az_m) / (2 * step), (el_p - el_m) / (2 * step)], -1
            )
            scale = max(1.0, float(np.max(np.abs(num))))
            err = np.max(np.abs(J[:, :, j] - num))
            assert err < 1e-6 * scale, f"{ins_model} {name}: {err:.2e}"


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_residual_jacobian_is_minus_cos_scaled_reading_jacobian(ins_model):
    rng = np.random.default_rng(5)
    model = Model(ins_model, frames.DEFAULT_PARAMS[ins_model])
    data = _random_sightings(rng, 10)
    x = rng.normal(0.0, 100 * ARCSEC, model.k)
    obs_az = rng.uniform(0, 2 * np.pi, 10)
    obs_el = rng.uniform(0.2, 1.0, 10)
    r, Jr = frames.residual_and_jacobian(obs_az, obs_el, *data, x, model)
    step = 1e-6
    for j in range(model.k):
        dx = np.zeros(model.k)
        dx[j] = step
        rp, _ = frames.residual_and_jacobian(obs_az, obs_el, *data, x + dx, model, jacobian=False)
        rm, _ = frames.residual_and_jacobian(obs_az, obs_el, *data, x - dx, model, jacobian=False)
        np.testing.assert_allclose(Jr[:, :, j], (rp - rm) / (2 * step), atol=1e-6)


# --------------------------------------------------------------------------------------------
# Round trips and SO(3)
# --------------------------------------------------------------------------------------------
def test_azel_vector_round_trip():
    rng = np.random.default_rng(1)
    az = rng.uniform(0.0, 2 * np.pi, 1000)
    el = rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, 1000)
    u = frames.azel_to_vector(az, el)
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0, atol=1e-15)
    az2, el2 = frames.vector_to_azel(u)
    assert np.max(np.abs(frames.wrap_pi(az2 - az))) < 1e-12
    assert np.max(np.abs(el2 - el)) < 1e-12
    # the convention itself: north horizon, east horizon, zenith (z down)
    np.testing.assert_allclose(frames.azel_to_vector(0.0, 0.0), [1, 0, 0], atol=1e-16)
    np.testing.assert_allclose(frames.azel_to_vector(np.pi / 2, 0.0), [0, 1, 0], atol=1e-16)
    np.testing.assert_allclose(frames.azel_to_vector(0.3, np.pi / 2), [0, 0, -1], atol=1e-16)


def test_attitude_euler_round_trip():
    rng = np.random.default_rng(2)
    roll = rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, 1000)
    pitch = rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, 1000)
    heading = rng.uniform(0.0, 2 * np.pi, 1000)
    R = frames.attitude_matrix(roll, pitch, heading)
    r2, p2, h2 = frames.attitude_from_matrix(R)
    R2 = frames.attitude_matrix(r2, p2, h2)
    assert np.max(np.abs(R2 - R)) < 1e-12
    assert np.max(np.abs(frames.wrap_pi(r2 - roll))) < 1e-12
    assert np.max(np.abs(p2 - pitch)) < 1e-12
    assert np.max(np.abs(frames.wrap_pi(h2 - heading))) < 1e-12
    # orthonormal, right-handed
    np.testing.assert_allclose(
        R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_attitude_sign_conventions():
    """Bow-up pitch raises the bow; starboard-down roll lowers starboard; heading from N to E."""
    th = 0.2
    bow_L = frames.attitude_matrix(0.0, th, 0.0) @ np.array([1.0, 0, 0])
    assert bow_L[2] < 0  # z down: the bow points up
    stbd_L = frames.attitude_matrix(th, 0.0, 0.0) @ np.array([0, 1.0, 0])
    assert stbd_L[2] > 0  # starboard goes down
    bow_L = frames.attitude_matrix(0.0, 0.0, np.pi / 2) @ np.array([1.0, 0, 0])
    np.testing.assert_allclose(bow_L, [0, 1, 0], atol=1e-15)  # heading 90: bow points East


def test_so3_exp_matches_gtsam_expmap():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(3)
    vs = np.concatenate(
        [rng.normal(0, 1.0, (50, 3)), rng.normal(0, 1e-6, (10, 3)), np.zeros((1, 3))]
    )
    R = frames.so3_exp(vs)
    for v, Ri in zip(vs, R, strict=True):
        np.testing.assert_allclose(Ri, gtsam.Rot3.Expmap(v).matrix(), atol=1e-14)


def test_so3_log_inverts_exp_and_left_jacobian():
    rng = np.random.default_rng(4)
    v = rng.normal(0, 1.0, (200, 3))
    v = v[np.linalg.norm(v, axis=-1) < np.pi - 1e-3]
    v = np.concatenate([v, rng.normal(0, 1e-7, (5, 3))])
    np.testing.assert_allclose(frames.so3_log(frames.so3_exp(v)), v, atol=1e-12)
    # left Jacobian: Exp(v + d) ~ Exp(J_l(v) d) Exp(v) to second order in d
    d = 1e-7 * rng.normal(size=(len(v), 3))
    lhs = frames.so3_exp(v + d)
    rhs = frames.so3_exp(np.einsum("nij,nj->ni", frames.so3_left_jacobian(v), d)) @ frames.so3_exp(
        v
    )
    assert np.max(np.abs(lhs - rhs)) < 1e-12


# --------------------------------------------------------------------------------------------
# euler vs level, inverse model, residual wrapping
# --------------------------------------------------------------------------------------------
def test_heading_offset_is_eps_d_of_the_same_sign_at_any_attitude():
    """Euler: heading_rep = heading_true + dheading. Level: R_rep = Exp((0,0,eps_d)) R_true
    = Rz(eps_d) Rz(heading) ..., i.e. heading_rep = heading_true + eps_d: the same rotation."""
    rng = np.random.default_rng(6)
    data = list(_random_sightings(rng, 200))
    data[2] = rng.uniform(-30 * DEG, 30 * DEG, 200)  # large rolls too
    for d in (5 * ARCSEC, 1.0 * DEG, -2.0 * DEG):
        ae, ee, _ = frames.predict_reading(*data, np.array([d]), Model("euler", ("dheading",)))
        al, el_, _ = frames.predict_reading(*data, np.array([d]), Model("level", ("eps_d",)))
        assert np.max(np.abs(frames.wrap_pi(ae - al))) < 1e-12
        assert np.max(np.abs(ee - el_)) < 1e-12
        # and the opposite sign is really different
        al2, _, _ = frames.predict_reading(*data, np.array([-d]), Model("level", ("eps_d",)))
        assert np.max(np.abs(frames.wrap_pi(ae - al2))) > 0.5 * abs(d)


def test_small_roll_pitch_offsets_are_level_errors_at_zero_attitude():
    """At roll = pitch = heading = 0: Ry(dpitch) Rx(droll) = Exp((droll, dpitch, 0)) + O(d^2),
    so (droll, dpitch) act as (eps_n, eps_e) to first order."""
    rng = np.random.default_rng(8)
    n = 100
    ref_az = rng.uniform(0, 2 * np.pi, n)
    ref_el = rng.uniform(10 * DEG, 60 * DEG, n)
    zero = np.zeros(n)
    prev = None
    for s in 0.5 ** np.arange(8):
        d = np.array([0.8, -0.5]) * DEG * s
        ae, ee, _ = frames.predict_reading(
            ref_az, ref_el, zero, zero, zero, d, Model("euler", ("droll", "dpitch"))
        )
        al, el_, _ = frames.predict_reading(
            ref_az, ref_el, zero, zero, zero, d, Model("level", ("eps_n", "eps_e"))
        )
        diff = max(
            np.max(np.abs(frames.wrap_pi(ae - al)) * np.cos(ref_el)), np.max(np.abs(ee - el_))
        )
        effect = np.max(np.abs(ee - ref_el))
        assert diff < 0.02 * effect
        if prev is not None:
            assert 3.6 < prev / diff < 4.4
        prev = diff


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_correct_reading_inverts_predict_reading(ins_model):
    rng = np.random.default_rng(9)
    params = frames.INS_PARAMS[ins_model] + frames.THEODOLITE_PARAMS
    model = Model(ins_model, params)
    data = _random_sightings(rng, 500)
    x = rng.uniform(-1.0, 1.0, model.k) * DEG
    x[model.index("tx")] = 30 * ARCSEC
    read_az, read_el, _ = frames.predict_reading(*data, x, model)
    az, el = frames.correct_reading(read_az, read_el, *data[2:], x, model)
    err_az = np.max(np.abs(frames.wrap_pi(az - data[0])) * np.cos(data[1]))
    err_el = np.max(np.abs(el - data[1]))
    assert max(err_az, err_el) < 1e-9 * ARCSEC


def test_sky_residual_wraps_azimuth():
    el = np.array([30 * DEG])
    r = frames.sky_residual(np.array([359.9 * DEG]), el, np.array([0.1 * DEG]), el)
    np.testing.assert_allclose(r[0, 0], -0.2 * DEG * np.cos(el[0]), rtol=1e-9)
    assert r[0, 1] == 0.0
    r = frames.sky_residual(np.array([0.1 * DEG]), el, np.array([359.9 * DEG]), el)
    np.testing.assert_allclose(r[0, 0], 0.2 * DEG * np.cos(el[0]), rtol=1e-9)


def test_reading_to_level_is_correct_reading_without_errors():
    rng = np.random.default_rng(10)
    data = _random_sightings(rng, 50)
    model = Model("euler")
    read_az, read_el, _ = frames.predict_reading(*data, np.zeros(model.k), model)
    az, el = frames.reading_to_level(read_az, read_el, *data[2:])
    assert np.max(np.abs(frames.wrap_pi(az - data[0]))) < 1e-12
    assert np.max(np.abs(el - data[1])) < 1e-12


# --------------------------------------------------------------------------------------------
# Exact degeneracies of the euler model (what docs/conventions.md says the data cannot tell)
# --------------------------------------------------------------------------------------------
def _reading(data, names, values, ins_model="euler"):
    return frames.predict_reading(*data, np.array(values), Model(ins_model, names))[:2]


def _same_reading(a, b, tol=1e-12):
    return np.max(np.abs(frames.wrap_pi(a[0] - b[0]))) < tol and np.max(np.abs(a[1] - b[1])) < tol


def test_droll_and_tilt_stbd_enter_only_as_their_difference():
    """u_B = Rx(droll) u_B,reported and u_T = Rx(-tilt_stbd) u_B: only droll - tilt_stbd
    matters, exactly, at any attitude."""
    rng = np.random.default_rng(11)
    data = list(_random_sightings(rng, 300))
    data[2] = rng.uniform(-30 * DEG, 30 * DEG, 300)
    names = ("droll", "tilt_stbd")
    base = _reading(data, names, [0.3 * DEG, 0.1 * DEG])
    assert _same_reading(base, _reading(data, names, [0.2 * DEG, 0.0]))
    assert _same_reading(base, _reading(data, names, [0.5 * DEG, 0.3 * DEG]))
    assert not _same_reading(base, _reading(data, names, [0.4 * DEG, 0.0]), tol=1e-6)


def test_dpitch_tilt_bow_and_dheading_g_degenerate_without_motion():
    """At zero roll: only dpitch + tilt_bow matters; at zero roll and pitch: dheading + g.
    With roll (and pitch) they separate."""
    rng = np.random.default_rng(12)
    n = 300
    ref_az, ref_el = rng.uniform(0, 2 * np.pi, n), rng.uniform(10 * DEG, 60 * DEG, n)
    zero = np.zeros(n)
    heading = rng.uniform(0, 2 * np.pi, n)
    pitch = rng.uniform(-5 * DEG, 5 * DEG, n)
    still = [ref_az, ref_el, zero, pitch, heading]
    names = ("dpitch", "tilt_bow")
    a = _reading(still, names, [0.4 * DEG, 0.1 * DEG])
    assert _same_reading(a, _reading(still, names, [0.5 * DEG, 0.0]))
    rolling = [ref_az, ref_el, rng.uniform(-10 * DEG, 10 * DEG, n), pitch, heading]
    b = _reading(rolling, names, [0.4 * DEG, 0.1 * DEG])
    assert not _same_reading(b, _reading(rolling, names, [0.5 * DEG, 0.0]), tol=1e-6)
    flat = [ref_az, ref_el, zero, zero, heading]
    names = ("dheading", "g")
    a = _reading(flat, names, [0.4 * DEG, 0.1 * DEG])
    assert _same_reading(a, _reading(flat, names, [0.5 * DEG, 0.0]))
    b = _reading(rolling, names, [0.4 * DEG, 0.1 * DEG])
    assert not _same_reading(b, _reading(rolling, names, [0.5 * DEG, 0.0]), tol=1e-6)


def test_level_errors_and_tilt_degenerate_at_constant_heading():
    """Level model, one attitude R = R_LB: the level error Exp(eps) in L and the tilt in B
    give the same readings, exactly, for eps = -R tau with tau = (tilt_stbd, -tilt_bow, 0),
    since R^T Exp(eps) u_L = Exp(R^T eps) R^T u_L. A heading change separates them."""
    rng = np.random.default_rng(13)
    n = 200
    ref_az, ref_el = rng.uniform(0, 2 * np.pi, n), rng.uniform(10 * DEG, 60 * DEG, n)
    zero = np.zeros(n)
    h0 = 0.7
    tau_B = np.array([30.0, -20.0, 0.0]) * ARCSEC  # (tilt_stbd, -tilt_bow, 0)
    eps = -frames.rot_z(h0) @ tau_B
    names = ("eps_n", "eps_e", "tilt_bow", "tilt_stbd")
    tilt_only = [0.0, 0.0, 20.0 * ARCSEC, 30.0 * ARCSEC]
    level_only = [eps[0], eps[1], 0.0, 0.0]
    one_heading = [ref_az, ref_el, zero, zero, np.full(n, h0)]
    a = _reading(one_heading, names, tilt_only, "level")
    b = _reading(one_heading, names, level_only, "level")
    assert _same_reading(a, b, tol=1e-12)
    turned = [ref_az, ref_el, zero, zero, np.full(n, h0 + 1.0)]
    a = _reading(turned, names, tilt_only, "level")
    b = _reading(turned, names, level_only, "level")
    assert not _same_reading(a, b, tol=5 * ARCSEC)
