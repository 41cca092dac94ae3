"""The model checks' shortcuts equal the computations they replace (issue 13: the checks at
10^6 sightings).

Each shortcut of inscal_fg.checks is held against the full computation on small simulated
sessions: the chunked residual pass against one call of the model over all rows, the
per-run segment sums against the per-row bincount, the Gauss-Newton fit of the other INS model
against the factor graph's least-squares solve (``factors.solve``, ``robust="none"``), and the
statistics shared between the whiteness and INS-model checks against those computed anew.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.report import fixed_of
from inscal_fg.session import session_from_frame
from inscal_fg.simulate import preset, simulate

from inscal_fg import checks, factors

PARAMS = ("droll", "dpitch", "dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")
LEVEL = ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")


def _fit(name, seed, ins_model="euler", robust="huber", drop_pass_id=False, **kw):
    table, _ = simulate(preset(name, ins_model=ins_model, **kw), seed)
    session = session_from_frame(table)
    if drop_pass_id:  # passes split by time and direction instead (kept_pass_labels)
        session = dataclasses.replace(session, pass_id=None)
    model = Model(ins_model, PARAMS if ins_model == "euler" else LEVEL)
    return session, factors.solve(session, model, robust=robust)


def _full_other_stats(session, est, e2):
    """The other fit's segment statistics the way drift_likelihoods computes them without
    shortcuts: fit_residuals of the solve's estimate on the kept subset."""
    kept = np.flatnonzero(~np.isin(session.row, np.asarray(est.rejected_rows, dtype=int)))
    sub = session.subset(kept)
    lab, names = checks.pass_labels(sub)
    e = dataclasses.replace(e2, s0=est.s0, rejected_rows=[])
    return checks.segment_stats(checks.fit_residuals(sub, e, lab, names))


def test_chunked_fit_residuals_equal_one_call():
    session, est = _fit("cruise", 3, n=1200, drift_arcsec_per_sqrt_s={})
    # the checks' own chunked pass (without it they take the solve's last evaluation:
    # tests/test_model_cache.py holds that one against a fresh pass)
    est.final_model = None
    fr = checks.fit_residuals(session, est)
    sub = session.subset(fr.idx)
    r, J = sub.residual_and_jacobian(np.asarray(est.x), est.model, fixed=fixed_of(est))
    w = fr.sky_sigma * fr.s0
    np.testing.assert_allclose(fr.z, r / w, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fr.A, J / w[..., None], rtol=1e-12, atol=1e-9)
    # chunks smaller than the session: the same rows in the same order
    parts = list(checks.model_chunks(session, fr.idx, est.model, np.asarray(est.x), chunk=97))
    assert sum(p[1].shape[0] for p in parts) == fr.idx.size
    np.testing.assert_allclose(np.concatenate([p[1] for p in parts]), r, rtol=0, atol=1e-15)


def test_segment_sums_by_runs_equal_the_bincount():
    rng = np.random.default_rng(5)
    n, k, P = 3000, 5, 7
    A = rng.standard_normal((n, 2, k))
    z = rng.standard_normal((n, 2))
    for seg in (
        np.sort(rng.integers(0, P, n)),  # long runs: one matrix product each
        rng.integers(0, P, n),  # interleaved: the bincount fallback
        np.concatenate([np.sort(rng.integers(0, P, n // 2)), rng.integers(0, P, n - n // 2)]),
    ):
        M, v = checks.segment_sums(A, z, seg, P)
        M0, v0 = checks.segment_sums_bincount(A, z, seg, P)
        np.testing.assert_allclose(M, M0, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(v, v0, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize(
    ("name", "seed", "ins_model", "kw"),
    [
        ("cruise", 2, "euler", dict(n=1500, drift_arcsec_per_sqrt_s={})),
        ("cruise", 1, "level", dict(n=1500, drift_arcsec_per_sqrt_s={})),
        ("paper-heading", 4, "euler", dict(n=2000)),
        ("drift", 4, "euler", dict(n=2400, schuler_amp_arcsec=0.0)),
    ],
)
def test_gauss_newton_other_model_equals_the_factor_graph_refit(name, seed, ins_model, kw):
    session, est = _fit(name, seed, ins_model, **kw)
    fr = checks.fit_residuals(session, est)
    labels = checks.kept_pass_labels(session, est, fr)
    fast = checks.fit_other_model(session, est, fr=fr, labels=labels)
    full = checks.fit_other_model(session, est, full=True)
    assert fast["method"] == "gauss-newton" and full["method"] == "factor_graph"
    assert fast["model"] == full["model"]
    np.testing.assert_allclose(fast["estimate"].x / ARCSEC, full["estimate"].x / ARCSEC, atol=1e-6)
    for key in ("chi2_this", "chi2_other"):
        assert fast[key] == pytest.approx(full[key], rel=1e-10)
    assert fast["delta"] == pytest.approx(full["delta"], abs=1e-6 * full["chi2_this"] * 1e-3)
    st_full = _full_other_stats(session, est, full["estimate"])
    if st_full is None:  # fewer than three segments: no drift comparison either way
        assert "segment_stats" not in fast
        assert checks.drift_likelihoods(session, est, full["estimate"]) is None
        return
    st = fast["segment_stats"]
    # M at the point before the last step (<= 1e-3 arcsec away): equal to 1e-9 of its scale
    np.testing.assert_allclose(st.M, st_full.M, rtol=1e-8, atol=1e-9 * np.abs(st_full.M).max())
    np.testing.assert_allclose(st.v, st_full.v, rtol=1e-7, atol=1e-7 * np.abs(st_full.v).max())
    np.testing.assert_allclose(st.t, st_full.t, rtol=1e-14)
    assert st.zz == pytest.approx(st_full.zz, rel=1e-10)
    assert st.n_res == st_full.n_res and st.params == st_full.params
    # the drift comparison: shared statistics against the ones computed anew
    a = checks.drift_likelihoods(
        session, est, fast["estimate"], fr=fr, labels=labels, other_stats=st
    )
    b = checks.drift_likelihoods(session, est, full["estimate"])
    assert a["walks_this"] == b["walks_this"] and a["walks_other"] == b["walks_other"]
    assert a["this"] == pytest.approx(b["this"], abs=1e-6)
    assert a["other"] == pytest.approx(b["other"], abs=1e-6)


def test_close_ins_model_decision_is_the_same_as_with_the_full_refit():
    # a level-model session with INS errors scaled down until the chi-square difference is
    # near the threshold (INS_MODEL_DELTA = 10): both fits must give the same number
    base = dict(n=1500, drift_arcsec_per_sqrt_s={})
    deltas = []
    for scale in (0.0075, 0.01):
        params = {
            "eps_n": 40.0 * scale, "eps_e": -25.0 * scale, "eps_d": 60.0 * scale,
            "tilt_bow": 20.0, "tilt_stbd": -15.0, "c": 8.0, "b": -5.0, "g": 30.0, "h": -12.0,
        }  # fmt: skip
        table, _ = simulate(preset("cruise", ins_model="level", params_arcsec=params, **base), 1)
        session = session_from_frame(table)
        est = factors.solve(session, Model("euler", PARAMS))
        fr = checks.fit_residuals(session, est)
        fast = checks.fit_other_model(session, est, fr=fr, labels=fr.labels)
        full = checks.fit_other_model(session, est, full=True)
        assert fast["method"] == "gauss-newton"
        assert fast["delta"] == pytest.approx(full["delta"], abs=1e-6)
        deltas.append(full["delta"])
    assert min(abs(d - checks.INS_MODEL_DELTA) for d in deltas) < 5, deltas


def test_rejected_rows_without_pass_ids_split_passes_on_the_kept_sightings():
    session, est = _fit("outliers", 3, drop_pass_id=True)
    assert est.rejected_rows and session.pass_id is None
    est.final_model = None  # both sides from the checks' own pass: the split is what is tested
    fr = checks.fit_residuals(session, est)
    labels = checks.kept_pass_labels(session, est, fr)
    kept = np.flatnonzero(~np.isin(session.row, np.asarray(est.rejected_rows, dtype=int)))
    sub = session.subset(kept)
    lab_sub, _ = checks.pass_labels(sub)
    ref = checks.fit_residuals(sub, dataclasses.replace(est, rejected_rows=[]), lab_sub, None)
    np.testing.assert_array_equal(ref.row, fr.row)
    seg, P = checks.segments_of(labels, fr.t_s)
    seg_ref, P_ref = checks.segments_of(ref.labels, ref.t_s)
    assert P == P_ref
    np.testing.assert_array_equal(seg, seg_ref)
    st = checks.segment_stats(fr, labels=labels)
    st_ref = checks.segment_stats(ref)
    np.testing.assert_allclose(st.M, st_ref.M, rtol=1e-10)
    np.testing.assert_allclose(st.v, st_ref.v, rtol=1e-8, atol=1e-10 * np.abs(st_ref.v).max())


def test_other_model_with_priors_uses_the_full_solve():
    session, est = _fit("cruise", 2, n=800, drift_arcsec_per_sqrt_s={})
    fr = checks.fit_residuals(session, est)
    res = checks.fit_other_model(session, est, {"c": (8.0, 2.0)}, fr=fr, labels=fr.labels)
    assert res["method"] == "factor_graph"


def test_label_index_and_sums_by_label_equal_unique_and_add_at():
    rng = np.random.default_rng(8)
    for lab in (
        np.repeat([3, 0, 7, 2], [40, 500, 300, 160]),  # a few long runs, gaps in the labels
        rng.integers(0, 9, 1000),  # interleaved: np.add.at
        np.array([5, 5, 1]),
        np.array(["b", "a", "b"]),  # not integers: np.unique
    ):
        uniq, inv = checks.label_index(lab)
        u0, i0 = np.unique(lab, return_inverse=True)
        np.testing.assert_array_equal(uniq, u0)
        np.testing.assert_array_equal(inv, i0.reshape(-1))
        if lab.dtype.kind != "i":
            continue
        X = rng.standard_normal((lab.size, 4))
        ref = np.zeros((uniq.size, 4))
        np.add.at(ref, inv, X)
        np.testing.assert_allclose(checks.sums_by_label(X, inv, uniq.size), ref, atol=1e-12)
