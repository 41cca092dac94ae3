"""The INS time delay ``latency`` (issue 23): its model, rates, identifiability and check."""

from __future__ import annotations

import numpy as np
import pytest

from inscal_fg import frames
from inscal_fg.frames import ARCSEC


def _numerical_jacobian(args, x, model, rates, step=1e-3 * ARCSEC):
    J = np.empty((args[0].size, 2, model.k))
    for j in range(model.k):
        d = np.zeros(model.k)
        d[j] = step
        rp, _ = frames.residual_and_jacobian(*args, x + d, model, rates=rates, jacobian=False)
        rm, _ = frames.residual_and_jacobian(*args, x - d, model, rates=rates, jacobian=False)
        J[:, :, j] = (rp - rm) / (2 * step)
    return J


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_latency_jacobian_analytic_matches_numerical(ins_model):
    rng = np.random.default_rng(23)
    n = 60
    model = frames.Model(ins_model, frames.DEFAULT_PARAMS[ins_model] + ("latency",))
    az, el = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.2, 1.2, n)
    roll, pitch = rng.normal(0, 0.1, n), rng.normal(0, 0.05, n)
    heading = rng.uniform(0, 2 * np.pi, n)
    rates = rng.normal(0, 0.08, (n, 3))  # rad/s: up to ~15 deg/s
    x = rng.normal(0, 30, model.k) * ARCSEC
    x[model.index("latency")] = 5.0 * ARCSEC  # 5 ms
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
