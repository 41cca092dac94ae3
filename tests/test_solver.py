"""The one solver (factors.solve_problem): a single session and a joint run are the same
problem, solved by the same function, with the same safeguards (issue 22: one problem, one
solver)."""

from __future__ import annotations

import numpy as np
import pytest
from inscal_fg.errors import EstimationError
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.session import read_session, session_from_frame

from inscal_fg import factors, joint
from inscal_fg import simulate as sim

EULER = Model("euler", ("droll", "dpitch", "dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"))


def _cruise(n: int = 800, seed: int = 5, path: str | None = "cruise.csv"):
    table, _ = sim.simulate(sim.preset("cruise", n=n, drift_arcsec_per_sqrt_s={}), seed)
    return session_from_frame(table, path=path)


@pytest.mark.parametrize("robust", ["huber", "none"])
def test_one_session_gives_the_same_answer_through_both_entries(robust):
    """factors.solve and joint.solve_joint on one session without an instrument column are the
    same problem (labels = parameter names) through the same solver: the same values,
    covariance and statuses to 1e-9 arcsec (the null direction droll/tilt_stbd included:
    the same gauge)."""
    s = _cruise()
    s.theo_az[[30, 400]] += 200 * ARCSEC  # two outliers for the robust stages
    ref = factors.solve(s, EULER, robust=robust)
    got = joint.solve_joint([s], EULER, robust=robust)
    assert got.names == list(EULER.params)
    np.testing.assert_allclose(got.x / ARCSEC, ref.x / ARCSEC, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.cov / ARCSEC**2, ref.cov / ARCSEC**2, rtol=0, atol=1e-9)
    assert got.identifiability["status"] == ref.identifiability["status"]
    assert got.identifiability["undetermined"] == ["droll", "tilt_stbd"]
    assert got.s0 == pytest.approx(ref.s0, rel=1e-12)
    assert got.sessions[0]["rejected_rows"] == ref.rejected_rows
    assert (robust == "huber") == bool(ref.rejected_rows)


def test_the_joint_solve_names_the_file_and_row_of_a_non_finite_residual():
    """A sighting whose residual is not finite (here a NaN reading let through) is named by
    file and row, in the second session of a joint run as in a single one (before: a generic
    message naming nothing)."""
    a, b = _cruise(300, 1, "night1.csv"), _cruise(300, 2, "night2.csv")
    b.theo_az[17] = np.nan
    with pytest.raises(EstimationError) as err:
        joint.solve_joint([a, b], EULER)
    row = int(b.row[17])
    assert str(err.value).startswith(f"night2.csv:{row}: non-finite residual at session rows {row}")
    with pytest.raises(EstimationError) as one:
        factors.solve(b, EULER)
    assert str(one.value).startswith(f"night2.csv:{row}: non-finite residual")


def test_a_large_joint_run_starts_from_the_subsample(monkeypatch):
    """A joint run of WARM_START_MIN sightings or more starts from the same solver's answer on
    every k-th sighting of each session (lowered here to reach it on a small run), and the
    answer is that of the cold start."""
    nights = sim.simulate_ship("two-nights", 3, n=600)
    sessions = [session_from_frame(t, path=f"night{m + 1}.csv") for m, (t, _) in enumerate(nights)]
    model = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"))
    cold = joint.solve_joint(sessions, model)
    assert "warm_start" not in cold.info
    n = cold.info["n_sightings"]
    monkeypatch.setattr(factors, "WARM_START_MIN", n)
    monkeypatch.setattr(factors, "WARM_START_ROWS", n // 6)
    calls: list = []
    orig = factors._warm_start

    def spy(*a, **k):
        calls.append(orig(*a, **k))
        return calls[-1]

    monkeypatch.setattr(factors, "_warm_start", spy)
    warm = joint.solve_joint(sessions, model)
    assert len(calls) == 1 and calls[0] is not None
    offset = np.abs(calls[0] - cold.x) / ARCSEC
    assert offset.max() > 0.05  # the start was not the answer ...
    # ... but near it in every label: the subsample has every 6th sighting of each
    # instrument (the two theodolites' rows alternate: every 6th row is T1's only)
    assert offset.max() < 5 * cold.sigma_arcsec().max()
    ws = warm.info["warm_start"]
    assert ws["used"] is True and ws["stride"] == 6
    per_group = [
        int(np.ceil(np.count_nonzero(s.extra["instrument"].to_numpy() == i) / 6))
        for s in sessions
        for i in ("T1", "T2")
    ]
    assert ws["rows"] == sum(per_group)
    assert np.max(np.abs(warm.x - cold.x)) < 1e-8 * ARCSEC
    assert warm.identifiability["status"] == cold.identifiability["status"]
    for w, c in zip(warm.sessions, cold.sessions, strict=True):
        assert (w["n_used"], w["rejected_rows"]) == (c["n_used"], c["rejected_rows"])
        assert w["sky_rms_arcsec"] == pytest.approx(c["sky_rms_arcsec"], abs=1e-9)


def _dominated(path, sigma: float = 1000.0):
    """The 200-sighting cruise session of tests/test_hostile_inputs.py whose file row 7 has
    both sigmas at 1e-3 arcsec among the others' ``sigma``: a weight ratio (~1e12) that leaves
    even QR singular."""
    table, truth = sim.simulate(sim.preset("cruise", n=200, drift_arcsec_per_sqrt_s={}), 5)
    table["sigma_az_arcsec"] = sigma
    table["sigma_el_arcsec"] = sigma
    table.loc[5, ["sigma_az_arcsec", "sigma_el_arcsec"]] = 1e-3
    sim.write_session(table, truth, str(path), force=True)
    return read_session(str(path))


def test_the_weighting_diagnosis_names_the_dominating_sighting_in_a_joint_run(tmp_path):
    """Where one sighting's weight swamps double precision, the joint run says which
    sighting's sigma dominates (file, row, column), as the single run does (before: "a
    combination is not determined")."""
    s = _dominated(tmp_path / "swamp.csv")
    model = Model("euler")  # compare's default parameters
    with pytest.raises(EstimationError) as one:
        factors.solve(s, model)
    assert "swamp.csv:7:sigma_az_arcsec: 0.001 dominates the fit" in str(one.value)
    with pytest.raises(EstimationError) as both:
        joint.solve_joint([s], model)
    assert "swamp.csv:7:sigma_az_arcsec: 0.001 dominates the fit" in str(both.value)
    clean = _dominated(tmp_path / "clean.csv")
    clean.sigma_az[5] = clean.sigma_el[5] = 1000.0 * ARCSEC  # night 1 without the tiny sigma
    with pytest.raises(EstimationError) as two:
        joint.solve_joint([clean, s], model)
    assert "swamp.csv:7:sigma_az_arcsec: 0.001 dominates the fit" in str(two.value)


def test_a_two_instrument_run_evaluates_each_chunk_at_one_parameter_vector():
    """The rows of two theodolites alternate in the file; the solve puts each instrument's
    sightings together, so no chunk factor mixes labels (each evaluates the model at one
    parameter vector, as a single session's: 3x faster at 2 x 100,000 sightings), and hands
    the per-sighting results back in the file's order."""
    (night,) = sim.simulate_ship("two-instruments", 4, n=700)
    s = session_from_frame(night[0], path="two.csv")
    inst = s.extra["instrument"].to_numpy()
    assert (inst[1:] != inst[:-1]).mean() > 0.5  # the rows alternate
    model = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"))
    lp = joint._labelled_problem([s], model, {}, None, 60.0)
    sol = factors.solve_problem(lp, factors.SolveOptions(robust="none"))
    assert all(cm.constant for cm, _ in sol.problem.chunks)
    est = joint.solve_joint([s], model, robust="none")
    X = np.stack([est.x[cp] for cp in lp.plan.copy], axis=1)  # each row's own labels
    r, _ = joint.combined_data([s]).residual_and_jacobian(X, model, None, False)
    np.testing.assert_allclose(est.residuals_rad, r, rtol=0, atol=1e-12)
    assert est.kept.all() and est.weights.shape == (s.n,)
