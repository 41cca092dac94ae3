"""The joint model checks' shortcuts give the answers of the computations they replace (as
tests/test_checks_fast.py holds a single run's): the other INS model by Gauss-Newton over the
labels (joint_checks.other_model_gauss_newton) against its full joint solve (other_model_fit),
and the session views' Jacobian from the solve's own last evaluation (factors.FinalJacobian)
against a new evaluation of the model."""

from __future__ import annotations

import numpy as np
import pytest
from inscal_fg.frames import Model
from inscal_fg.session import session_from_frame
from inscal_fg.simulate import preset, simulate

from inscal_fg import joint, joint_checks
from inscal_fg import simulate as sim

LEVEL9 = ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")
EULER9 = ("droll", "dpitch", "dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")


def _ship(scenario: str, seed: int) -> list:
    nights = sim.simulate_ship(scenario, seed, n=1200)
    return [session_from_frame(t, path=f"night{m + 1}.csv") for m, (t, _) in enumerate(nights)]


def _degenerate() -> list:
    out = []
    for m, seed in enumerate((1, 3)):
        table, _ = simulate(preset("degenerate", ins_model="euler", n=600, yaw_amp_deg=2.0), seed)
        out.append(session_from_frame(table, path=f"night{m + 1}.csv"))
    return out


CASES = [
    ("two-nights", lambda: _ship("two-nights", 7)),
    ("two-instruments", lambda: _ship("two-instruments", 3)),
    ("degenerate", _degenerate),
]


@pytest.mark.parametrize("case", [c[0] for c in CASES])
@pytest.mark.parametrize("params", [LEVEL9, EULER9], ids=["level", "euler"])
@pytest.mark.parametrize("robust", ["huber", "none"])
def test_gauss_newton_is_the_full_joint_solve(case, params, robust):
    """Chi-square of each session, values of the determined labels, sigmas and statuses of the
    other INS model's joint fit: the shortcut's equal the full solve's (null directions
    included: the degenerate nights leave INS terms and tilts undetermined)."""
    sessions = dict(CASES)[case]()
    model = Model("level" if params is LEVEL9 else "euler", params)
    est = joint.solve_joint(sessions, model, robust=robust)
    gn = joint_checks.other_model_gauss_newton(est, sessions, {})
    full = joint_checks.other_model_fit(est, sessions, {})
    assert gn is not None and full is not None
    e2, other, kept_sessions = full
    assert gn.model == other and gn.names == e2.names
    for m, s in enumerate(kept_sessions):
        a, b = e2.plan.offsets[m], e2.plan.offsets[m + 1]
        sig = joint_checks.ck.sky_sigma_of(s)[0]
        zz = float(np.sum((e2.residuals_rad[a:b] / sig) ** 2))
        assert gn.zz[m] == pytest.approx(zz, rel=1e-9)
    status = e2.identifiability["status"]
    assert gn.identifiability["status"] == status
    det = [q for q, n in enumerate(e2.names) if status[n] != "undetermined"]
    assert det
    np.testing.assert_allclose(gn.x[det] / joint_checks.ARCSEC, e2.x[det] / joint_checks.ARCSEC,
                               rtol=0, atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(gn.sigma_arcsec()[det], e2.sigma_arcsec()[det], rtol=1e-9)


def test_a_prior_on_the_other_model_takes_the_full_solve():
    """With a prior on one of the other model's terms the shortcut does not apply (None): the
    check runs the full solve, which honours it."""
    sessions = _ship("two-instruments", 3)
    est = joint.solve_joint(sessions, Model("level", LEVEL9))
    opts = {"priors": {"droll": (0.0, 5.0)}}
    assert joint_checks.other_model_gauss_newton(est, sessions, opts) is None
    res = joint_checks.ins_model_deltas(est, sessions, opts)
    assert res is not None and res["other"][2] is not None  # (JointEstimate, Model, sessions)


@pytest.mark.parametrize("case", ["two-nights", "two-instruments"])
def test_views_take_the_solves_jacobian(case):
    """The session views' whitened Jacobian from the solve's chunk caches equals a new
    evaluation of the model (to the 1e-4 arcsec the last linearization may be from the
    answer); the caches are dropped once read."""
    sessions = dict(CASES)[case]()
    est = joint.solve_joint(sessions, Model("level", LEVEL9))
    assert est.final_jacobian is not None and est.final_jacobian.J is not None
    from_solve = joint_checks.session_views(est, sessions)
    assert est.final_jacobian.J is None
    evaluated = joint_checks.session_views(est, sessions)
    for a, b in zip(from_solve, evaluated, strict=True):
        assert a.J is not None and b.J is not None
        assert float(np.max(np.abs(a.J - b.J))) <= 1e-9 * float(np.max(np.abs(b.J)))
        np.testing.assert_array_equal(a.r, b.r)


@pytest.mark.parametrize("params", [LEVEL9, EULER9], ids=["level", "euler"])
def test_model_dependence_of_one_session_is_the_single_runs(params):
    """The joint check's terms that depend on the INS model, on one session, are the single
    run's (checks.model_dependence: the other fit's sigmas at this fit's s0), through both
    other fits (the Gauss-Newton shortcut and the full joint solve). The paper preset has no
    sigma columns, so each other fit estimates its own noise level (s0 about 10 here): that
    scaling was once applied on top of this fit's s0, which made the joint sigma_other about
    ten times the single run's and its z about ten times smaller."""
    from inscal_fg import checks, factors

    table, _ = simulate(preset("paper"), 1)
    s = session_from_frame(table, path="a.csv")
    model = Model("level" if params is LEVEL9 else "euler", params)
    e1 = factors.solve(s, model)
    single = checks.model_dependence(e1, checks.fit_other_model(s, e1))
    assert single and single[0]["z"] is not None  # the case carries a dependent term
    ej = joint.solve_joint([s], model)
    gn = joint_checks.other_model_gauss_newton(ej, [s], {})
    full = joint_checks.other_model_fit(ej, [s], {})[0]
    for e2 in (gn, full):
        got = joint_checks.joint_model_dependence(ej, e2)
        assert [d["name"] for d in got] == [d["name"] for d in single]
        for a, b in zip(got, single, strict=True):
            assert a["sigma_other"] == pytest.approx(b["sigma_other"], rel=1e-4)
            assert a["z"] == pytest.approx(b["z"], rel=1e-4)
