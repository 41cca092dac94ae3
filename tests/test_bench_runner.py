"""The benchmark infrastructure: seeds, the parallel / Dask trial runner, the writers and the
accuracy measures (CRLB against a numerical Fisher information, coverage and NEES against
their known distributions)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

# benchmarks/ is a folder of the repository, not part of the installed package: make it
# importable however pytest is started (``python -m pytest`` adds the cwd, bare ``pytest`` not)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inscal_fg.frames import ARCSEC, DEFAULT_PARAMS, Model

from benchmarks import metrics, runner
from benchmarks.baselines import scipy_solve
from benchmarks.synthetic import synthetic_session, synthetic_trial
from inscal_fg import frames

LEVEL = Model("level", DEFAULT_PARAMS["level"])


def _tasks(n_trials: int, base: int = 7) -> list[dict]:
    return [{"seed": s, "n": 150} for s in runner.trial_seeds(base, n_trials)]


# --------------------------------------------------------------------------------------------
# seeds and the runner
# --------------------------------------------------------------------------------------------
def test_trial_seeds_depend_only_on_base_and_index():
    a = runner.trial_seeds(12345, 10)
    b = runner.trial_seeds(12345, 3)
    assert a[:3] == b  # trial i's seed does not depend on how many trials there are
    assert len(set(a)) == 10
    assert runner.trial_seeds(12346, 3) != b
    assert all(0 <= s < 2**63 for s in a)


def test_results_do_not_depend_on_worker_count():
    tasks = _tasks(4)
    serial = runner.rows_frame(runner.run_trials(synthetic_trial, tasks, workers=1, progress=False))
    parallel = runner.rows_frame(
        runner.run_trials(synthetic_trial, tasks, workers=2, progress=False)
    )
    assert len(serial) == 4 * LEVEL.k
    pd.testing.assert_frame_equal(serial, parallel, check_exact=True)
    # and the trials are not all the same trial
    assert serial.groupby("seed")["err_arcsec"].first().nunique() == 4


def test_dask_local_cluster_gives_identical_results():
    distributed = pytest.importorskip("distributed", reason="dask distributed (bench extra)")
    tasks = _tasks(3, base=99)
    local = runner.rows_frame(runner.run_trials(synthetic_trial, tasks, workers=1, progress=False))
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = runner.rows_frame(
            runner.run_trials(
                synthetic_trial, tasks, scheduler=cluster.scheduler_address, progress=False
            )
        )
    pd.testing.assert_frame_equal(local, remote, check_exact=True)


def _boom(seed: int) -> list[dict]:
    raise RuntimeError(f"trial {seed} failed")


def test_a_failing_trial_stops_the_run():
    with pytest.raises(RuntimeError, match="trial 3 failed"):
        runner.run_trials(_boom, [{"seed": 3}], workers=1, progress=False)


# --------------------------------------------------------------------------------------------
# writers and targets
# --------------------------------------------------------------------------------------------
def test_writers_make_csv_and_markdown(tmp_path):
    rows = pd.DataFrame({"method": ["fg", "ekf"], "rmse_arcsec": [0.123456, np.nan]})
    targets = [runner.Target("efficiency fg", 1.02, "<=", 1.05), runner.Target("x", 1.4, ">=", 1.5)]
    paths = runner.write_results(
        "demo", rows, rows, title="Demo", out_dir=tmp_path, targets=targets, notes=["a note"]
    )
    back = pd.read_csv(paths["csv"])
    pd.testing.assert_frame_equal(back, rows)
    md = paths["md"].read_text()
    assert "| method | rmse_arcsec |" in md
    assert "| fg | 0.1235 |" in md and "| ekf | - |" in md
    assert "[MET] efficiency fg: 1.02" in md and "[NOT MET] x: 1.4" in md
    assert md.rstrip().endswith("a note")


def test_target_verdicts():
    assert runner.Target("a", 1.05, "<=", 1.05).met
    assert not runner.Target("a", 1.0501, "<=", 1.05).met
    assert runner.Target("b", 2.0, ">=", 1.5).met
    assert not runner.Target("c", float("nan"), "<=", 1.0).met


# --------------------------------------------------------------------------------------------
# accuracy measures
# --------------------------------------------------------------------------------------------
def test_fisher_information_matches_central_differences():
    """F = J^T W J with frames' analytic Jacobian, against a Jacobian by central differences of
    the forward model (independent of the analytic chain rule)."""
    session, x_true = synthetic_session(60, 3, LEVEL)
    sig = metrics.sky_sigmas(session.theo_el, session.sigma_az, session.sigma_el)
    F = metrics.fisher_information(session, LEVEL, x_true, sig)
    s = session
    h = 1e-7
    cols = []
    for j in range(LEVEL.k):
        dx = np.zeros(LEVEL.k)
        dx[j] = h
        rp, _ = frames.residual_and_jacobian(
            s.theo_az, s.theo_el, s.ref_az, s.ref_el, s.roll, s.pitch, s.heading,
            x_true + dx, LEVEL, jacobian=False,
        )  # fmt: skip
        rm, _ = frames.residual_and_jacobian(
            s.theo_az, s.theo_el, s.ref_az, s.ref_el, s.roll, s.pitch, s.heading,
            x_true - dx, LEVEL, jacobian=False,
        )  # fmt: skip
        cols.append(((rp - rm) / (2 * h) / sig).ravel())
    Jn = np.stack(cols, -1)
    np.testing.assert_allclose(F, Jn.T @ Jn, rtol=1e-6, atol=1e-6 * np.abs(F).max())


def test_crlb_is_the_inverse_and_flags_the_roll_tilt_degeneracy():
    session, x_true = synthetic_session(400, 4, LEVEL)
    sig = metrics.sky_sigmas(session.theo_el, session.sigma_az, session.sigma_el)
    F = metrics.fisher_information(session, LEVEL, x_true, sig)
    cov, det = metrics.crlb(F)
    assert det.all()
    np.testing.assert_allclose(cov @ F, np.eye(LEVEL.k), atol=1e-8)
    # docs/conventions.md: with the euler model droll and tilt_stbd enter as one combination
    euler = Model("euler", DEFAULT_PARAMS["euler"])
    session, x_true = synthetic_session(400, 4, euler)
    F = metrics.fisher_information(
        session, euler, x_true, metrics.sky_sigmas(session.theo_el, 3 * ARCSEC, 3 * ARCSEC)
    )
    cov, det = metrics.crlb(F)
    flagged = {n for n, d in zip(euler.params, det, strict=True) if not d}
    assert flagged == {"droll", "tilt_stbd"}
    assert np.isinf(cov[euler.index("droll"), euler.index("droll")])
    assert np.isfinite(np.diag(cov)[det]).all()


def test_coverage_and_nees_of_right_sigmas():
    rng = np.random.default_rng(11)
    k, n = 4, 4000
    A = rng.normal(size=(k, k))
    P = A @ A.T + k * np.eye(k)
    e = rng.multivariate_normal(np.zeros(k), P, size=n)
    s = metrics.error_summary(e[:, 0], np.full(n, np.sqrt(P[0, 0])))
    # binomial standard errors at n = 4000: 0.0074 and 0.0033
    assert abs(s["cover1"] - 0.6827) < 4 * 0.0074
    assert abs(s["cover2"] - 0.9545) < 4 * 0.0033
    assert abs(s["sigma_ratio"] - 1.0) < 0.05
    q = np.array([metrics.nees(ei, P) for ei in e])
    assert abs(q.mean() - k) < 4 * np.sqrt(2 * k / n)  # chi^2_k: mean k, variance 2k
    # sigmas twice too small are caught
    s2 = metrics.error_summary(e[:, 0], np.full(n, 0.5 * np.sqrt(P[0, 0])))
    assert s2["cover1"] < 0.45 and abs(s2["sigma_ratio"] - 0.5) < 0.03


def test_scipy_baseline_recovers_the_truth_without_noise():
    session, x_true = synthetic_session(300, 5, LEVEL, sigma_arcsec=0.0)
    session.sigma_az[:] = ARCSEC  # unit weights of 1 arcsec; the data are exact
    session.sigma_el[:] = ARCSEC
    est = scipy_solve(session, LEVEL)
    np.testing.assert_allclose(est.x / ARCSEC, x_true / ARCSEC, atol=1e-6)


def test_least_squares_is_efficient_on_synthetic_trials():
    """Monte Carlo of the yardstick itself: its RMSE is the CRLB and its sigmas the spread
    (40 trials: the RMSE of each parameter is known to ~ +-11%; all 9 averaged to ~ +-4%)."""
    seeds = runner.trial_seeds(2024, 40)
    rows = runner.rows_frame(
        runner.run_trials(synthetic_trial, [{"seed": s, "n": 150} for s in seeds], workers=1,
                          progress=False)
    )  # fmt: skip
    ratios = []
    for name, g in rows.groupby("param"):
        summ = metrics.error_summary(g["err_arcsec"].to_numpy(), g["sigma_arcsec"].to_numpy())
        ratios.append(summ["rmse"] / summ["sigma_rms"])
        assert 0.6 < ratios[-1] < 1.5, name
    assert abs(np.mean(ratios) - 1.0) < 0.15


# --------------------------------------------------------------------------------------------
# the studies' bookkeeping
# --------------------------------------------------------------------------------------------
def test_sightings_to_target_is_where_the_curve_stays_below():
    from benchmarks.convergence import _first_below

    n = np.array([10, 20, 40, 80, 160])
    assert _first_below(n, np.array([5.0, 0.9, 1.2, 0.8, 0.5]), 1.0) == 80  # dips, then stays
    assert _first_below(n, np.array([0.5, 0.4, 0.3, 0.2, 0.1]), 1.0) == 10
    assert np.isnan(_first_below(n, np.array([5.0, 3.0, 2.0, 0.5, 1.5]), 1.0))


def test_filter_history_is_read_as_the_estimate_after_n_sightings():
    from inscal_fg.results import Estimate

    from benchmarks.convergence import _history_at

    hist = {"n": np.array([1, 2, 5]), "x": np.array([[1.0], [2.0], [np.nan]]), "sigma": None}
    est = Estimate(method="f", model=Model("euler", ("droll",)), x=np.zeros(1), history=hist)
    x, det = _history_at(est, np.array([1, 3, 4, 6]), 1)
    np.testing.assert_array_equal(x[:3, 0], [1.0, 2.0, 2.0])  # the latest entry at or before n
    np.testing.assert_array_equal(det[:, 0], [True, True, True, False])  # NaN: undetermined


def _fake_mc_rows(rng, trials: int) -> pd.DataFrame:
    """Errors drawn with known spread: fg efficient with right sigmas on droll, 1.3x worse on
    dpitch; fg_huber with outliers 1.1x its clean spread."""
    rows = []
    for t in range(trials):
        for method, scen, sd, sig in (
            ("fg", "paper", {"droll": 1.0, "dpitch": 1.3}, 1.0),
            ("fg_huber", "outliers", {"droll": 1.1, "dpitch": 1.1}, 1.0),
            ("fg_huber_clean", "outliers", {"droll": 1.0, "dpitch": 1.0}, 1.0),
        ):
            for p in ("droll", "dpitch"):
                rows.append(
                    {"scenario": scen, "case": "ins", "method": method, "param": p, "trial": t,
                     "err_arcsec": rng.normal(0.0, sd[p]), "sigma_arcsec": sig,
                     "crlb_arcsec": 1.0, "identifiable": True, "nees": 2.0, "nees_dof": 2,
                     "time_s": 0.1, "failure": ""}
                )  # fmt: skip
    return pd.DataFrame(rows)


def test_monte_carlo_summary_and_targets_measure_what_they_say():
    from benchmarks import monte_carlo

    summ = monte_carlo.summarize(_fake_mc_rows(np.random.default_rng(5), 4000))
    fg = summ[summ["method"] == "fg"].set_index("param")
    # RMSE of 4000 draws is known to 1/sqrt(8000) = 1.1%
    assert abs(fg.loc["droll", "efficiency"] - 1.0) < 0.04
    assert abs(fg.loc["dpitch", "efficiency"] - 1.3) < 0.05
    assert abs(fg.loc["droll", "cover1"] - 0.683) < 0.03
    tg = monte_carlo.targets(summ)
    (eff,) = [t for t in tg if t.name.startswith("fg efficiency") and "paper/ins" in t.name]
    assert "dpitch" in eff.name and abs(eff.value - 1.3) < 0.05 and not eff.met
    (spread,) = [t for t in tg if t.name.startswith("fg |sigma/spread")]
    assert "dpitch" in spread.name and abs(spread.value - (1 / 1.3 - 1) * -1) < 0.05
    (rob,) = [t for t in tg if t.name.startswith("robust fg")]
    assert abs(rob.value - 1.1) < 0.05 and rob.met


def test_scaling_measures_each_method_in_a_fresh_process(tmp_path):
    from benchmarks import scaling

    path = scaling.write_data(400, 3, tmp_path)
    recs = [scaling.run_child(m, path, timeout_s=120) for m in ("scipy_trf", "fg_chunked")]
    for r in recs:
        assert r.get("failure", "") == "", r
        assert r["n"] == 400 and r["time_s"] > 0
        assert 30 < r["peak_mb"] < 2000 and r["solve_mb"] >= 0
        assert r["ru_maxrss_mb"] >= r["peak_mb"] - 1.0  # ru_maxrss: VmHWM or the parent's
        assert r["max_abs_err_arcsec"] < 100.0  # solved (2 passes only: c, b, g weak, ~10")
    df = pd.DataFrame([dict(r, repeat=0) for r in recs])
    summ = scaling.summarize(df).set_index("method")
    ratio = recs[0]["time_s"] / recs[1]["time_s"]
    assert summ.loc["scipy_trf", "time/fg_chunked"] == pytest.approx(ratio)
    assert summ["excess_chi2"].min() == 0.0


def test_readme_section_is_generated_from_the_result_files(tmp_path):
    from benchmarks import summarize

    assert "No results yet" in summarize.build(tmp_path, tmp_path / "b.md")
    _fake_mc_rows(np.random.default_rng(6), 300).to_csv(tmp_path / "monte_carlo.csv", index=False)
    text = summarize.build(tmp_path, tmp_path / "b.md")
    assert "### Accuracy" in text and "**paper / ins** (300 trials)" in text
    assert "| CRLB | 1 | 1 |" in text
    assert "[NOT MET] fg efficiency RMSE/CRLB, worst parameter (paper/ins: dpitch" in text
    assert "[MET] robust fg RMSE" in text


def test_readme_results_section_replaces_only_its_markers(tmp_path):
    from benchmarks import summarize

    _fake_mc_rows(np.random.default_rng(6), 300).to_csv(tmp_path / "monte_carlo.csv", index=False)
    readme = tmp_path / "README.md"
    readme.write_text(
        f"# t\n\nbefore\n{summarize.README_BEGIN}\nold\n{summarize.README_END}\nafter\n"
    )
    section = summarize.readme_section(tmp_path, readme, tmp_path / "docs" / "benchmarks.md")
    summarize.update_readme(readme, section)
    text = readme.read_text()
    assert text.startswith("# t\n\nbefore\n") and text.endswith("\nafter\n")
    assert "old" not in text and "(docs/benchmarks.md)" in text
    assert "[MET] robust fg RMSE" in text and "[NOT MET] fg efficiency" in text
    summarize.update_readme(readme, section)  # idempotent
    assert readme.read_text() == text
    (tmp_path / "bare.md").write_text("no markers\n")
    with pytest.raises(SystemExit, match="markers"):
        summarize.update_readme(tmp_path / "bare.md", section)


def test_a_real_study_gives_the_same_rows_on_one_or_two_workers():
    """The Monte Carlo trial itself (simulator, factor graph, scipy, CRLB), not a toy."""
    from benchmarks import monte_carlo

    tasks = [{"scenario": "cruise-static", "seed": s, "trial": i}
             for i, s in enumerate(runner.trial_seeds(31, 2))]  # fmt: skip
    one = runner.rows_frame(runner.run_trials(monte_carlo.mc_trial, tasks, workers=1,
                                              progress=False))  # fmt: skip
    two = runner.rows_frame(runner.run_trials(monte_carlo.mc_trial, tasks, workers=2,
                                              progress=False))  # fmt: skip
    cols = [c for c in one.columns if c != "time_s"]  # wall time is the one thing that differs
    pd.testing.assert_frame_equal(one[cols], two[cols], check_exact=True)
    fg = one[(one["method"] == "fg") & one["identifiable"]]
    assert len(fg) == 2 * (3 + 7) and np.isfinite(fg["err_arcsec"]).all()


def test_random_walk_bound_equals_the_smoothers_marginals():
    """Our numpy posterior CRLB of drifting biases against GTSAM's Marginals of the drift
    smoother on the same knots (linearized at the estimate, so 1e-4, not 1e-12)."""
    from inscal_fg.frames import THEODOLITE_PARAMS

    from benchmarks.common import simulate_session
    from benchmarks.monte_carlo import DRIFT_MODEL, DRIFT_RW
    from inscal_fg import drift
    from inscal_fg import simulate as sim

    session, truth = simulate_session("drift", 4, n=1500)
    fixed = {"tilt_stbd": float(truth["params_constant"].get("tilt_stbd", 0.0))}
    assert set(THEODOLITE_PARAMS) - set(DRIFT_MODEL.params) - {"tf", "tx"} == {"tilt_stbd"}
    b = metrics.random_walk_bound(
        session,
        DRIFT_MODEL,
        sim.truth_x(truth, DRIFT_MODEL, session.t_s),
        np.full((session.n, 2), float(truth["sigma_arcsec"]) * ARCSEC),
        {n: q * ARCSEC for n, q in DRIFT_RW.items()},
        60.0,
        fixed={n: v * ARCSEC for n, v in fixed.items()},
    )
    est = drift.solve_drift(
        session, DRIFT_MODEL, DRIFT_RW, 60.0, fixed=fixed, robust="none",
        sigma_arcsec=float(truth["sigma_arcsec"]),
    )  # fmt: skip
    m = b["t_knots"].size
    for a, name in enumerate(b["walks"]):
        gtsam_sigma = np.array([p["sigma"] for p in est.series[name]])
        ours = np.sqrt(np.diag(b["cov"])[a * m : (a + 1) * m]) / ARCSEC
        np.testing.assert_allclose(ours, gtsam_sigma, rtol=1e-4)
    const = [DRIFT_MODEL.index(n) for n in b["constants"]]
    np.testing.assert_allclose(b["sigma_const"], np.sqrt(np.diag(est.cov))[const], rtol=1e-4)
    # the track bound at a knot is that knot's sigma (interpolation weight 0)
    at_knot = np.isin(session.t_s, b["t_knots"])
    if at_knot.any():
        i = np.flatnonzero(at_knot)[0]
        k = int(np.flatnonzero(b["t_knots"] == session.t_s[i])[0])
        assert b["sigma_track"][i, 0] == pytest.approx(np.sqrt(b["cov"][k, k]))
