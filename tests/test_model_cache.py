"""The chunk factors' model cache (factors.ChunkCache): it shares one evaluation of frames
between GTSAM's cost and linearization calls at the same key values, and must never hand back
anything but what a fresh evaluation at the asked values gives (compared with the uncached
factors, bitwise)."""

from __future__ import annotations

import dataclasses
import functools

import gtsam
import numpy as np
import pytest
from inscal_fg.frames import ARCSEC, Model
from test_factors import FULL_RANK, TRUTH, small_session

from inscal_fg import factors, frames, graph, identifiability


def _problems(n=300, chunk=100, robust=None):
    s = small_session(11, n=n)
    data = factors.SightingData.from_session(s, 5 * ARCSEC)
    cached = factors.build_graph(data, FULL_RANK, chunk_size=chunk, robust=robust)
    plain = factors.build_graph(
        data, FULL_RANK, chunk_size=chunk, robust=cached.robust, model_cache=False
    )
    return s, data, cached, plain


def _vals(problem, v):
    return factors._values(problem.layout.keys, v)


def _same_linearization(a: gtsam.GaussianFactorGraph, b: gtsam.GaussianFactorGraph) -> None:
    Aa, ba = a.jacobian()
    Ab, bb = b.jacobian()
    assert np.array_equal(Aa, Ab) and np.array_equal(ba, bb)


def _record(monkeypatch, name: str, module=factors) -> list:
    """Replace ``module.<name>`` by a wrapper that records what each call returns (the module
    whose code makes the call: ``graph`` for the optimizer's own helpers)."""
    out: list = []
    orig = getattr(module, name)

    def spy(*a, **k):
        out.append(orig(*a, **k))
        return out[-1]

    monkeypatch.setattr(module, name, spy)
    return out


def test_cache_follows_changed_values_and_equals_uncached_factors():
    _, _, cached, plain = _problems()
    assert len(cached.chunks) == 3 and all(cc is None for _, cc in plain.chunks)
    v1 = frames.params_vector(FULL_RANK, TRUTH)
    v2 = v1.copy()
    v2[2] += 1e-12  # one key changed by a tiny amount: must not be served from the cache
    for v in (v1, v2, v1, v2 * 3.0):
        assert cached.graph.error(_vals(cached, v)) == plain.graph.error(_vals(plain, v))
        _same_linearization(
            cached.graph.linearize(_vals(cached, v)), plain.graph.linearize(_vals(plain, v))
        )
    # an eager cost evaluation keeps the Jacobian for the linearization at the same values
    ev = cached.evaluation
    ev.eager = True
    calls = ev.model_calls
    e = cached.graph.error(_vals(cached, v1 * 0.5))
    lin = cached.graph.linearize(_vals(cached, v1 * 0.5))
    assert ev.model_calls - calls == len(cached.chunks)  # one evaluation served both
    assert e == plain.graph.error(_vals(plain, v1 * 0.5))
    _same_linearization(lin, plain.graph.linearize(_vals(plain, v1 * 0.5)))


def test_cache_applies_whitening_weights_and_active_mask_at_call_time():
    """Same key values, but the stages changed the sigmas, the kernel and the kept sightings:
    the cached model rows are re-whitened, never the old whitened errors returned."""
    _, data, cached, plain = _problems()
    v = frames.params_vector(FULL_RANK, TRUTH) * 1.1
    cached.graph.linearize(_vals(cached, v))
    data.sky_sigma = data.sky_sigma * 1.7
    data.active = data.active * (np.arange(data.n) % 7 != 0)
    cached.robust.kind, cached.robust.k, cached.robust.scale = "huber", 1.0, 0.5
    assert cached.graph.error(_vals(cached, v)) == plain.graph.error(_vals(plain, v))
    _same_linearization(
        cached.graph.linearize(_vals(cached, v)), plain.graph.linearize(_vals(plain, v))
    )


def test_cache_misses_on_other_keys_and_on_replaced_geometry():
    s, data, cached, _ = _problems()
    cm, cc = cached.chunks[0]
    v = frames.params_vector(FULL_RANK, TRUTH)
    r, _ = cc.evaluate(data, FULL_RANK, None, cm, v[cm.positions], False)
    assert cc.lookup(data, v[cm.positions], False) is not None
    assert cc.lookup(data, v[cm.positions], True) is None  # no Jacobian held
    assert cc.lookup(data, v[cm.positions][:-1], False) is None  # other keys (shape)
    assert cc.lookup(data, v[cm.positions][::-1].copy(), False) is None  # other key order
    # a data object with other geometry arrays (e.g. another session's) misses
    other = data.take(slice(None))
    assert cc.lookup(other, v[cm.positions], False) is None
    # geometry replaced in place of the old arrays: recomputed, equal to a fresh evaluation
    data.ref_el = data.ref_el + 10 * ARCSEC
    assert cc.lookup(data, v[cm.positions], False) is None
    r2, _ = cc.evaluate(data, FULL_RANK, None, cm, v[cm.positions], False)
    fresh, _ = data.residual_and_jacobian(v, FULL_RANK, None, False, slice(cm.start, cm.stop))
    assert np.array_equal(r2, fresh) and not np.array_equal(r, r2)


def test_sighting_residuals_through_the_caches_equal_a_fresh_pass():
    _, data, cached, plain = _problems(n=250, chunk=60)
    for v in (np.zeros(FULL_RANK.k), frames.params_vector(FULL_RANK, TRUTH)):
        a = factors.sighting_residuals(cached, v, keep_jacobian=True)
        b = factors.sighting_residuals(plain, v)
        assert np.array_equal(a, b)
        ev = cached.evaluation
        calls = ev.model_calls
        _same_linearization(
            cached.graph.linearize(_vals(cached, v)), plain.graph.linearize(_vals(plain, v))
        )
        assert ev.model_calls == calls  # the Jacobian kept by keep_jacobian was used


@pytest.mark.parametrize("robust", ["none", "huber", "tukey"])
def test_solve_with_the_cache_equals_the_uncached_solve(monkeypatch, robust):
    s = small_session(5, n=600, model=Model("euler"))
    s.theo_az[[17, 300]] += 200 * ARCSEC  # two outliers for the robust stages to reject
    kw = dict(robust=robust, chunk_size=150, priors={"tilt_stbd": (-20.0, 3.0)})
    cached = factors.solve(s, Model("euler"), **kw)
    monkeypatch.setattr(
        factors, "build_graph", functools.partial(factors.build_graph, model_cache=False)
    )
    plain = factors.solve(s, Model("euler"), **kw)
    # the same steps, bitwise: the same answer, iterations, rejections and weights
    assert np.array_equal(cached.x, plain.x)
    assert cached.iterations == plain.iterations
    assert cached.rejected_rows == plain.rejected_rows
    assert np.array_equal(cached.weights, plain.weights)
    assert cached.identifiability["status"] == plain.identifiability["status"]
    # what follows from the residuals at the answer (s0, the covariance's s0^2, the last cost):
    # the cached solve takes them from its last evaluation moved along the Jacobian (a final
    # step below 1e-4 arcsec: ChunkCache.extrapolate, exact to frames' rounding), the uncached
    # one from a new pass of frames; and a stage that starts where the previous one ended
    # linearizes with that Jacobian, evaluated at most 1e-4 arcsec (5e-10 rad) away: a relative
    # change of the covariance of ~1e-9 of its largest element
    assert cached.s0 == pytest.approx(plain.s0, rel=1e-12)
    np.testing.assert_allclose(cached.cov, plain.cov, rtol=0, atol=1e-8 * np.abs(cached.cov).max())
    np.testing.assert_allclose(cached.info["errors"], plain.info["errors"], rtol=1e-12)
    if robust != "none":
        assert sorted(cached.rejected_rows) == sorted(int(s.row[i]) for i in (17, 300))


def test_the_extrapolated_last_step_gives_the_residuals_of_a_fresh_evaluation(monkeypatch):
    """The polish's last step (below 1e-4 arcsec) moves the chunk caches along their Jacobian
    instead of evaluating frames again: the residuals at the answer must equal a fresh pass at
    the answer to frames' own rounding (angles of order 1 rad in double precision: a few
    1e-16 rad; the neglected second-order term is ~1e-19 rad). Asserted to 1e-14 rad (2e-9
    arcsec), against residuals of arcseconds."""
    s = small_session(6, n=3000)
    seen = _record(monkeypatch, "build_graph")
    moved = _record(monkeypatch, "extrapolate_chunks", graph)
    est = factors.solve(s, FULL_RANK, robust="none", chunk_size=500)
    assert moved and all(moved)  # the last step was extrapolated (else this tests nothing)
    problem = seen[0]
    r_solve = factors.sighting_residuals(problem, est.x)
    fresh, _ = problem.data.residual_and_jacobian(est.x, FULL_RANK, None, False)
    assert np.max(np.abs(r_solve - fresh)) < 1e-14
    assert np.max(np.abs(fresh)) > 1 * ARCSEC  # residuals of arcseconds


def test_least_squares_solve_evaluates_the_model_once_per_linearization(monkeypatch):
    """The constant least-squares solve: every chunk is evaluated with its Jacobian once per
    point the solver linearizes at, and without it at most once more (the polish's last cost)."""
    s = small_session(6, n=2000)
    seen = _record(monkeypatch, "build_graph")
    est = factors.solve(s, FULL_RANK, robust="none", chunk_size=500)
    ev = seen[0].evaluation
    n_chunks = len(seen[0].chunks)
    # linearizations: one per LM iteration and polish step, plus the start
    assert ev.jacobian_calls <= n_chunks * (est.iterations + 1)
    assert ev.model_calls - ev.jacobian_calls <= n_chunks


@pytest.mark.parametrize("kind", ["none", "huber"])
def test_condensed_chunk_factor_has_the_full_rows_normal_equations(kind):
    """A condensed chunk factor (q + 1 rows) against the same factor with its 2n rows: the same
    cost, information A^T A, gradient A^T b and linear cost b^T b (to rounding)."""
    s = small_session(12, n=120)
    data = factors.SightingData.from_session(s, 5 * ARCSEC)
    layout = factors.ParamLayout.constant(FULL_RANK)
    rs = factors.RobustState(kind, 1.5, 1.2)
    full = factors.make_chunk_factor(data, FULL_RANK, layout, 10, 110, rs)
    cond = factors.make_chunk_factor(data, FULL_RANK, layout, 10, 110, rs, condense=True)
    assert full.dim() == 200 and cond.dim() == FULL_RANK.k + 1
    v = frames.params_vector(FULL_RANK, TRUTH) * 1.3
    vals = factors._values(layout.keys, v)
    assert cond.error(vals) == pytest.approx(full.error(vals), rel=1e-13)
    Af, bf = full.linearize(vals).jacobian()
    Ac, bc = cond.linearize(vals).jacobian()
    scale = np.sqrt(np.diag(Af.T @ Af))
    np.testing.assert_allclose(
        (Ac.T @ Ac) / np.outer(scale, scale), (Af.T @ Af) / np.outer(scale, scale), atol=1e-13
    )
    np.testing.assert_allclose(
        Ac.T @ bc, Af.T @ bf, rtol=1e-11, atol=1e-12 * np.abs(Af.T @ bf).max()
    )
    assert bc @ bc == pytest.approx(bf @ bf, rel=1e-12)


@pytest.mark.parametrize("deficient", [False, True])
def test_condensed_rows_reproduce_the_gram_matrix_with_and_without_full_rank(
    deficient, monkeypatch
):
    """``condensed_rows``: ``R^T R = [A | e]^T [A | e]`` to rounding, from Cholesky when the
    Gram matrix is positive definite and from the clipped eigen-decomposition when a column is
    a multiple of another (droll and tilt_stbd in one chunk): the test records which path ran,
    so each case proves its own path."""
    rng = np.random.default_rng(41)
    A = rng.normal(size=(400, 6)) * np.array([1.0, 1e3, 1e-3, 1.0, 5.0, 1.0])
    if deficient:
        A[:, 4] = -2.5 * A[:, 0]
    e = rng.normal(size=400)
    M = np.column_stack([A, e])
    eigh_calls = []
    orig = np.linalg.eigh
    monkeypatch.setattr(np.linalg, "eigh", lambda G: eigh_calls.append(1) or orig(G))
    R = factors.condensed_rows(A, e)
    assert R.shape == (7, 7)
    assert bool(eigh_calls) == deficient  # positive definite: Cholesky; else the fallback
    G = M.T @ M
    d = np.sqrt(np.diag(G))
    np.testing.assert_allclose((R.T @ R) / np.outer(d, d), G / np.outer(d, d), atol=1e-13)


def test_condensed_graph_solves_like_the_full_rows_and_qr_uses_the_full_rows():
    s = small_session(13, n=900, model=Model("euler"))
    kw = dict(robust="huber", chunk_size=200)
    cond = factors.solve(s, Model("euler"), **kw)
    orig = factors.build_graph
    try:
        factors.build_graph = functools.partial(orig, condense=False)
        full = factors.solve(s, Model("euler"), **kw)
    finally:
        factors.build_graph = orig
    det = cond.determined
    np.testing.assert_allclose(cond.x[det] / ARCSEC, full.x[det] / ARCSEC, atol=1e-9)
    sc, sf = np.sqrt(np.diag(cond.cov))[det], np.sqrt(np.diag(full.cov))[det]
    np.testing.assert_allclose(sc, sf, rtol=1e-9)
    assert cond.s0 == pytest.approx(full.s0, rel=1e-12)
    assert cond.rejected_rows == full.rejected_rows
    assert cond.identifiability["status"] == full.identifiability["status"]
    # the QR fallback's graph: the same chunks with their full rows, the other factors as they are
    data = factors.SightingData.from_session(s, 5 * ARCSEC)
    p = factors.build_graph(data, FULL_RANK, chunk_size=200, priors_rad={"c": (0.0, 1e-4)})
    g = factors.full_row_graph(p)
    assert g.size() == p.graph.size()
    assert [g.at(i).dim() for i in range(len(p.chunks))] == [
        2 * (cm.stop - cm.start) for cm, _ in p.chunks
    ]
    assert all(p.graph.at(i).dim() == FULL_RANK.k + 1 for i in range(len(p.chunks)))
    assert g.at(g.size() - 1).dim() == 1  # the prior
    v = frames.params_vector(FULL_RANK, TRUTH)
    assert g.error(factors._values(p.layout.keys, v)) == pytest.approx(
        p.graph.error(factors._values(p.layout.keys, v)), rel=1e-13
    )


def test_the_checks_take_the_solves_last_evaluation_and_get_a_fresh_passs_numbers():
    """checks.fit_residuals on a factor-graph estimate uses the solve's own last evaluation
    (factors.FinalModel) instead of a pass of its own: the whitened residuals and Jacobian must
    be those of a fresh pass at the answer (residuals to frames' rounding; the Jacobian from at
    most 1e-4 arcsec away, a relative ~1e-9), also for sightings out of session order and with
    rejections; its Jacobian is released once taken, and a subset session is not served."""
    from inscal_fg import checks

    s = small_session(7, n=3000, model=Model("euler"))
    s.theo_az[[5, 2000]] += 300 * ARCSEC  # rejected by the robust stages
    s.t_s[1000:1100] = s.t_s[1000:1100][::-1].copy()  # rows out of time order
    est = factors.solve(s, Model("euler"), chunk_size=400)
    assert est.final_model is not None and sorted(est.rejected_rows) == sorted(
        int(s.row[i]) for i in (5, 2000)
    )
    assert not est.final_model.serves(s.subset(np.arange(100)), est.x)
    fast = checks.fit_residuals(s, est)
    assert est.final_model.J is None  # the Jacobian taken and released (the residuals kept)
    fresh = checks.fit_residuals(s, est)  # now from a pass of its own
    assert np.array_equal(fast.idx, fresh.idx) and fast.s0 == fresh.s0
    assert np.max(np.abs(fast.z - fresh.z)) * fast.s0 * np.median(fast.sky_sigma) < 1e-14
    np.testing.assert_allclose(fast.A, fresh.A, rtol=0, atol=1e-8 * np.abs(fresh.A).max())


def test_compare_numbers_are_those_without_the_solves_shared_evaluation(tmp_path, monkeypatch):
    """The whole command on the bundled example, with and without factors.FinalModel (the
    checks' Jacobian and the report's residuals from the solve's own evaluation, instead of
    passes of their own): the same estimates, the same checks' decisions, and the RMS figures
    equal to their rounding."""
    import importlib.resources
    import json

    from inscal_fg import compare

    example = str(importlib.resources.files("inscal_fg") / "data" / "example_session.csv")

    def run(name):
        out = tmp_path / f"{name}.json"
        assert compare.main(
            [example, "--methods", "factor_graph", "--quiet", "--json", str(out)]
        ) in (0, 3)
        return json.loads(out.read_text())

    shared = run("shared")
    monkeypatch.setattr(factors.FinalModel, "of", classmethod(lambda cls, *a, **k: None))
    own = run("own")
    a, b = shared["estimators"]["factor_graph"], own["estimators"]["factor_graph"]
    assert a["rejected_rows"] == b["rejected_rows"]
    assert {n: (p["value"], p["status"]) for n, p in a["params"].items()} == {
        n: (p["value"], p["status"]) for n, p in b["params"].items()
    }
    pa, pb = shared["parameters"], own["parameters"]
    assert {n: p["sigma_model"] for n, p in pa.items()} == {
        n: p["sigma_model"] for n, p in pb.items()
    }
    # the delivered sigma is the consider covariance here (the example's tilt_bow walk), whose
    # walk term reads the checks' Jacobian: the solve's own or a pass of its own, equal to
    # round-off (the test above: 1e-8 of its largest entry), so to 1e-12 here
    assert shared["model"]["consider"]["delivered"] and own["model"]["consider"]["delivered"]
    for n, p in pa.items():
        if p["sigma"] is not None:
            assert p["sigma"] == pytest.approx(pb[n]["sigma"], rel=1e-12), n
    for key in ("rms_arcsec", "rms_all_arcsec", "rms_before_arcsec", "sky_rms_arcsec", "s0"):
        assert a[key] == pytest.approx(b[key], rel=1e-12), key
    sa, sb = shared["checks"]["items"], own["checks"]["items"]
    assert {k: v["status"] for k, v in sa.items()} == {k: v["status"] for k, v in sb.items()}
    assert shared["checks"]["all_passed"] == own["checks"]["all_passed"]


def test_a_pickled_estimate_leaves_the_shared_evaluation_behind():
    import pickle

    s = small_session(8, n=400)
    est = factors.solve(s, FULL_RANK, robust="none")
    assert est.final_model is not None
    back = pickle.loads(pickle.dumps(est))
    assert back.final_model is None and np.array_equal(back.x, est.x)
    assert est.final_model is not None  # the original keeps it


@pytest.mark.parametrize(
    "robust, priors, model",
    [
        ("none", None, FULL_RANK),
        ("huber", None, FULL_RANK),
        ("huber", {"tilt_stbd": (-20.0, 3.0)}, Model("euler")),  # droll: a null direction
    ],
)
def test_the_warm_start_changes_the_path_not_the_answer(monkeypatch, robust, priors, model):
    """Sessions of WARM_START_MIN sightings or more start from the same estimator on every
    k-th sighting (lowered here to reach it on a small session): the answer, its covariance,
    rejections and statuses must be those of the solve from the given start (both converge to
    the same minimum within the polish's tolerance, 1e-8 arcsec)."""
    s = small_session(9, n=4000, model=model)
    s.theo_az[[100, 2500]] += 300 * ARCSEC
    kw = dict(robust=robust, priors=priors, chunk_size=500)
    cold = factors.solve(s, model, **kw)
    monkeypatch.setattr(factors, "WARM_START_MIN", 2000)
    monkeypatch.setattr(factors, "WARM_START_ROWS", 600)
    starts = _record(monkeypatch, "_warm_start")
    warm = factors.solve(s, model, **kw)
    assert len(starts) == 1 and starts[0] is not None  # it did start from the subsample
    assert np.max(np.abs(starts[0] - cold.x)) > 0.05 * ARCSEC  # ... which was not the answer
    assert np.max(np.abs(warm.x - cold.x)) < 1e-8 * ARCSEC
    np.testing.assert_allclose(warm.cov, cold.cov, rtol=0, atol=1e-8 * np.abs(cold.cov).max())
    assert warm.rejected_rows == cold.rejected_rows
    assert warm.s0 == pytest.approx(cold.s0, rel=1e-9)
    assert warm.identifiability["status"] == cold.identifiability["status"]
    assert warm.info["rms_before_arcsec"] == cold.info["rms_before_arcsec"]  # at the given start
    # said in the JSON's details (docs/compare.md): the subsample and how far its answer was
    assert "warm_start" not in cold.info
    ws = warm.info["warm_start"]
    assert ws["stride"] == 4000 // 600 and ws["rows"] == len(range(0, 4000, ws["stride"]))
    assert ws["used"] is True
    assert ws["start_offset_arcsec"] == pytest.approx(
        float(np.max(np.abs(starts[0] - warm.x))) / ARCSEC
    )


def test_a_subsample_without_an_estimate_leaves_the_given_start(monkeypatch):
    s = small_session(10, n=3000)
    cold = factors.solve(s, FULL_RANK, robust="none")
    monkeypatch.setattr(factors, "WARM_START_MIN", 2000)
    monkeypatch.setattr(factors, "WARM_START_ROWS", 3)  # 3 sightings: 6 residuals, 8 unknowns
    starts = _record(monkeypatch, "_warm_start")
    warm = factors.solve(s, FULL_RANK, robust="none")
    assert starts == [None]  # the subsample gave no estimate
    assert warm.info["warm_start"]["used"] is False
    assert warm.info["warm_start"]["start_offset_arcsec"] is None
    assert np.max(np.abs(warm.x - cold.x)) < 1e-8 * ARCSEC


def test_the_null_test_informations_from_one_jacobian_are_the_two_separate_ones():
    """``information_and_geometry`` (one Jacobian evaluation, two weightings) gives bitwise the
    information and the clipped-sigma geometry information of the two separate functions, on
    sightings whose sigmas spread beyond the clipping range and with a rejected sighting."""
    s = small_session(14, n=700)
    data = factors.SightingData.from_session(s, 5 * ARCSEC)
    rng = np.random.default_rng(14)
    data.sky_sigma = data.sky_sigma * rng.uniform(0.05, 20.0, size=data.sky_sigma.shape)
    data.active = np.ones(data.n)
    data.active[[3, 400]] = 0.0
    x = frames.params_vector(FULL_RANK, TRUTH)
    F, G = factors.information_and_geometry(data, FULL_RANK, x, None, chunk_size=300)
    F_ref = factors.parameter_information(data, FULL_RANK, x, None, chunk_size=300)
    geo = dataclasses.replace(
        data, sky_sigma=identifiability.geometry_sigma(data.sky_sigma, data.active)
    )
    G_ref = factors.parameter_information(geo, FULL_RANK, x, None, chunk_size=300)
    assert np.array_equal(F, F_ref) and np.array_equal(G, G_ref)
    assert not np.allclose(F / np.abs(F).max(), G / np.abs(G).max())  # the clipping mattered
