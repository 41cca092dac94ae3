"""The factor-graph batch estimator: every sighting tied to the unknowns by the exact model.

GTSAM is a thin adapter here: the residual and its analytic Jacobian come from
:func:`inscal_fg.frames.residual_and_jacobian`, the one place the physics lives.

Graph layout
------------
* **Keys**: every unknown is a 1-D GTSAM ``Vector`` value (radians). A constant parameter j
  has the key ``gtsam.symbol("p", j)``; other engineers may add keys of their own (e.g. random
  walk knots, ``gtsam.symbol("k", ...)``) through a :class:`ParamLayout`.
* **Parameter values of a sighting** are linear combinations of key values
  (:class:`ParamLayout`): ``x[i, j] = sum_s weight[j][i, s] * key_value(index[j][i, s])``.
  A constant parameter is one key with weight 1 for every sighting; a random-walk parameter
  would be the two knot keys around ``t_i`` with interpolation weights. The sighting factors do
  not care which.
* **Sighting factors**: :func:`make_chunk_factor` builds one ``gtsam.CustomFactor`` for a block
  of consecutive sightings (the fast form, about 1000 sightings each, vectorized numpy); with a
  block of one sighting it is the one-factor-per-sighting reference form (whose model rows a
  :class:`BlockCache` evaluates per block, vectorized, so it pays only GTSAM's per-factor
  cost). The error vector is the
  whitened sky residual ``(daz cos(el_obs), del) / sigma`` of each sighting, stacked
  ``[az_0, el_0, az_1, el_1, ...]``.
* **Robust kernels per sighting** inside the chunk (GTSAM's ``noiseModel.Robust`` on a chunk would
  weight the whole chunk as one residual): the factor has a unit noise model; the callback
  whitens, takes each sighting's 2-D Mahalanobis norm ``s_i``, and, as GTSAM's Robust noise model
  does, returns errors whose squared norm is ``2 rho(s_i)`` for the cost and ``sqrt(w(s_i))``-
  scaled residual and Jacobian rows for the linearization.
* **Priors**: ``gtsam.PriorFactorVector`` on the parameter keys (user priors in arcsec), and
  internal *gauge* priors that pin exactly unobservable directions (reported as undetermined).

Noise
-----
With per-sighting sigmas in the session (``sigma_az`` is an azimuth *angle* sigma; its sky sigma
is ``sigma_az cos(el)``) those whiten the residuals. Without, a nominal sigma whitens them and the
noise level is estimated from the residuals: ``s0^2 = sum(r^2) / (n - k)`` over the ``n = 2N`` sky
residuals (the a-posteriori variance factor of docs/conventions.md section 5); the covariance
is scaled by ``s0^2`` (the data are re-whitened with the estimated sigma, so user priors keep
their stated sigma). The stages are :mod:`inscal_fg.staging`'s, shared with the drift solver.

Units: radians inside; priors, fixed values and report figures in arcseconds.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from . import frames, staging
from .errors import EstimationError, InputError
from .frames import ARCSEC, Model
from .graph import (  # noqa: F401 (re-exported: callers import them from here)
    DEFAULT_ROBUST_K,
    NOMINAL_SIGMA_ARCSEC,
    RAYLEIGH_MEDIAN,
    REJECT_K,
    ROBUST_KERNELS,
    BlockCache,
    ChunkCache,
    ChunkMap,
    Evaluation,
    ParamLayout,
    Problem,
    RobustState,
    SightingData,
    _gauss_newton_step,
    _indeterminant,
    _model_block,
    _optimize,
    _optimize_qr,
    _read,
    _values,
    chunk_error,
    condensed_rows,
    extrapolate_chunks,
    full_row_graph,
    kernel_weight_loss,
    make_chunk_factor,
    optimize,
    param_key,
    qr_ordering,
    sighting_residuals,
)
from .identifiability import (
    WEAK_SIGMA_ARCSEC,
    analyze,
    geometry_sigma,
    information_from_jacobian,
)
from .priors import check_priors, parse_prior  # noqa: F401  (parse_prior: public here too)
from .results import Estimate, held_values
from .session import Session


# --------------------------------------------------------------------------------------------
# The graph of a session (its parts: inscal_fg.graph)
# --------------------------------------------------------------------------------------------
def build_graph(
    data: SightingData,
    model: Model,
    layout: ParamLayout | None = None,
    *,
    priors_rad: dict[str, tuple[float, float]] | None = None,
    chunk_size: int = 1000,
    per_sighting: bool = False,
    fixed_rad: dict[str, float] | None = None,
    extra_factors: Sequence[gtsam.NonlinearFactor] = (),
    robust: RobustState | None = None,
    model_cache: bool = True,
    condense: bool = True,
) -> Problem:
    """The factor graph of a session: chunked sighting factors (or one per sighting), a
    ``PriorFactorVector`` per user prior ``{NAME: (value_rad, sigma_rad)}`` on the parameter's
    ``prior_keys``, and any ``extra_factors`` (e.g. random-walk between-factors).
    ``model_cache``: each chunk factor keeps its last model evaluation (:class:`ChunkCache`;
    the one-factor-per-sighting form has its :class:`BlockCache` instead). ``condense``: the
    chunk factors hand GTSAM q + 1 rows instead of 2n (:func:`condensed_rows`); the full rows
    stay available (:func:`full_row_graph`) for the QR fallback."""
    layout = layout or ParamLayout.constant(model)
    robust = robust or RobustState()
    graph = gtsam.NonlinearFactorGraph()
    step = 1 if per_sighting else max(1, int(chunk_size))
    cache = BlockCache(data, model, layout, fixed_rad) if per_sighting else None
    evaluation = Evaluation()
    chunks: list[tuple[ChunkMap, ChunkCache | None]] = []
    for a in range(0, data.n, step):
        b = min(a + step, data.n)
        cc = cm = None
        if cache is None:
            cm = layout.chunk_map(a, b)
            cc = ChunkCache(evaluation) if model_cache else None
            chunks.append((cm, cc))
        graph.add(
            make_chunk_factor(
                data, model, layout, a, b, robust, fixed_rad, cache, cc, cm, condense=condense
            )
        )
    priors_rad = dict(priors_rad or {})
    for name, (value, sigma) in priors_rad.items():
        j = model.index(name)
        for g in layout.prior_keys[j]:
            graph.add(
                gtsam.PriorFactorVector(
                    layout.keys[g], np.array([value]), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
                )
            )
    for f in extra_factors:
        graph.add(f)
    return Problem(
        data, model, layout, graph, robust, fixed_rad, priors_rad, chunks=chunks,
        evaluation=evaluation, condensed=bool(condense and chunks),
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Solving
# --------------------------------------------------------------------------------------------


def _whitened(J: np.ndarray, sigma: np.ndarray, sqrt_w: np.ndarray) -> np.ndarray:
    """Jacobian rows (n, 2, k) divided by their sigmas (n, 2) and times sqrt(weight) (n,)."""
    return J / sigma[:, :, None] * sqrt_w[:, None, None]


def parameter_information(
    data: SightingData,
    model: Model,
    x: np.ndarray,
    fixed_rad: dict[str, float] | None = None,
    weights: np.ndarray | None = None,
    chunk_size: int = 20000,
    cumulative: bool = False,
) -> np.ndarray:
    """Fisher information ``sum_i w_i J_i^T Sigma_i^-1 J_i`` (k, k) rad^-2 of the constant
    parameters x (k,) at the session's geometry (``cumulative``: (N, k, k) running sums)."""
    w = data.active if weights is None else weights * data.active
    blocks = []
    total = np.zeros((model.k, model.k))
    for a in range(0, data.n, chunk_size):
        b = min(a + chunk_size, data.n)
        _, J = data.residual_and_jacobian(x, model, fixed_rad, True, slice(a, b))
        Jw = _whitened(J, data.sky_sigma[a:b], np.sqrt(w[a:b]))
        if cumulative:
            blocks.append(total + np.cumsum(np.einsum("nri,nrj->nij", Jw, Jw), axis=0))
            total = blocks[-1][-1].copy()
        else:
            total += information_from_jacobian(Jw)
    return np.concatenate(blocks) if cumulative else total


def linearized_information(problem: Problem, lin: gtsam.GaussianFactorGraph) -> np.ndarray:
    """Information (key x key, ``layout.keys`` order) of the sighting factors, user priors and
    extra factors of a linearized ``problem`` (the gauge factors, appended last by
    :func:`optimize`, left out): ``F + P`` without a new pass over the sightings."""
    sub = gtsam.GaussianFactorGraph()
    for i in range(problem.graph.size()):
        sub.push_back(lin.at(i))
    ordering = gtsam.Ordering()
    for key in problem.layout.keys:
        ordering.push_back(key)
    info, _ = sub.hessian(ordering)
    return 0.5 * (info + info.T)


def _geometry_information(
    data: SightingData, model: Model, x: np.ndarray, fixed_rad: dict[str, float] | None
) -> np.ndarray:
    """The information the null test is made on: :func:`parameter_information` with the sky
    sigmas clipped to a robust range (:func:`inscal_fg.identifiability.geometry_sigma`)."""
    geo = dataclasses.replace(data, sky_sigma=geometry_sigma(data.sky_sigma, data.active))
    return parameter_information(geo, model, x, fixed_rad)


def information_and_geometry(
    data: SightingData,
    model: Model,
    x: np.ndarray,
    fixed_rad: dict[str, float] | None = None,
    chunk_size: int = 20000,
) -> tuple[np.ndarray, np.ndarray]:
    """``(parameter_information, _geometry_information)`` of the same sightings at the same x
    from one evaluation of the Jacobian (the same numbers, bitwise: the same operations on the
    same chunks), for the null test before a solve."""
    geo = geometry_sigma(data.sky_sigma, data.active)
    sw = np.sqrt(data.active)
    F = np.zeros((model.k, model.k))
    G = np.zeros((model.k, model.k))
    for a in range(0, data.n, chunk_size):
        b = min(a + chunk_size, data.n)
        _, J = data.residual_and_jacobian(x, model, fixed_rad, True, slice(a, b))
        F += information_from_jacobian(_whitened(J, data.sky_sigma[a:b], sw[a:b]))
        G += information_from_jacobian(_whitened(J, geo[a:b], sw[a:b]))
    return F, G


def _dominance_error(
    err: EstimationError,
    data: SightingData,
    sigma0: np.ndarray,
    path: str | None,
    ident_geometry: dict,
    ident_weighted: dict,
) -> EstimationError:
    """``err`` (an indeterminate system) said as what it is when the geometry has no null
    direction the gauge priors do not hold but the weighted information has more: one
    sighting's sigma so much smaller than the others' that the normal equations are singular
    in float64 (their condition number grows with the weight ratio). Names the row and the
    column of the sighting with the largest weight relative to the median. Else ``err``."""
    n_geo = sum(1 for wd in ident_geometry["weak_directions"] if wd["null"])
    n_w = sum(1 for wd in ident_weighted["weak_directions"] if wd["null"])
    act = data.active > 0
    if n_w <= n_geo or not act.any():
        return err
    med = np.median(sigma0[act], axis=0)
    ratio = np.where(act[:, None], med[None, :] / sigma0, 0.0)
    i, c = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    sig = sigma0[i, c] / (math.cos(data.obs_el[i]) if c == 0 else 1.0)
    column = ("sigma_az_arcsec", "sigma_el_arcsec")[c]
    return EstimationError(
        f"{path or 'session'}:{int(data.row[i])}:{column}: {sig / ARCSEC:.3g} dominates the fit "
        f"(its weight is "
        f"{ratio[i, c] ** 2:.3g} times the median sighting's): the other sightings' information "
        "is lost to rounding and the linear system cannot be solved in double precision; give "
        "that sighting a realistic sigma or remove it"
    )


def gauge_order(loadings: dict[str, float]) -> list[str]:
    """The parameters of a null direction in the order a gauge prior is tried on them: the
    largest loading first, loadings equal to 1e-6 in the order given (the model's or the
    labels'). Loadings that differ only by round-off (a roll offset and a starboard tilt load a
    null direction equally, to 1e-13) must not decide the gauge: which one is held moves the
    determined terms by milli-arcseconds (``g``), and a rounding change would flip it."""
    return sorted(loadings, key=lambda nm: -round(abs(loadings[nm]), 6))


def _gauge_factors(
    problem: Problem, ident: dict[str, Any], v: np.ndarray, info_scale: float
) -> list[gtsam.NonlinearFactor]:
    """Strong priors holding each exactly unobservable direction at its current value: on the
    parameter with the largest loading of each null direction (a gauge choice; estimable
    combinations do not depend on it)."""
    out = []
    pinned: set[int] = set()
    sigma = 1e-3 / math.sqrt(max(info_scale, 1e-300))
    for wd in ident["weak_directions"]:
        if not wd["null"]:
            continue
        for nm in gauge_order(wd["loadings"]):
            j = problem.model.index(nm)
            if j not in pinned:
                pinned.add(j)
                for g in problem.layout.prior_keys[j]:
                    out.append(
                        gtsam.PriorFactorVector(
                            problem.layout.keys[g],
                            np.array([v[g]]),
                            gtsam.noiseModel.Isotropic.Sigma(1, sigma),
                        )
                    )
                break
    return out


def _prior_information(model: Model, priors_rad: dict[str, tuple[float, float]]) -> np.ndarray:
    P = np.zeros((model.k, model.k))
    for name, (_, sigma) in priors_rad.items():
        P[model.index(name), model.index(name)] += 1.0 / sigma**2
    return P


@dataclass
class GaussianPrior:
    """A joint Gaussian prior on several parameters (a previous calibration): ``names``, their
    ``mean_arcsec`` (m,) and ``information_arcsec2`` (m, m), the inverse covariance in
    arcsec^-2 (positive semi-definite: a previous session that left a combination undetermined
    gives no information along it). Cost ``(x - mean)^T W (x - mean)``."""

    names: tuple[str, ...]
    mean_arcsec: np.ndarray
    information_arcsec2: np.ndarray

    def information_rad(self, model: Model) -> np.ndarray:
        """The prior's information (k, k) rad^-2 in ``model.params`` order."""
        P = np.zeros((model.k, model.k))
        idx = [model.index(n) for n in self.names]
        P[np.ix_(idx, idx)] = np.asarray(self.information_arcsec2, dtype=float) / ARCSEC**2
        return P

    def factor(self, model: Model, layout: ParamLayout) -> gtsam.NonlinearFactor | None:
        """One factor on the parameters' keys (constant layout): error ``R (x - mean)`` with
        ``R^T R = W`` (eigen-decomposition, the positive part), unit noise."""
        W = np.asarray(self.information_arcsec2, dtype=float) / ARCSEC**2
        lam, V = np.linalg.eigh(0.5 * (W + W.T))
        keep = lam > lam.max() * 1e-12 if lam.size and lam.max() > 0 else np.zeros(0, bool)
        if not keep.any():
            return None
        R = np.sqrt(lam[keep])[:, None] * V[:, keep].T  # (r, m)
        mean = np.asarray(self.mean_arcsec, dtype=float) * ARCSEC
        keys = [layout.keys[model.index(n)] for n in self.names]

        def error(this, values, H):
            x = np.array([values.atVector(key)[0] for key in keys])
            if H is not None:
                for i in range(len(keys)):
                    H[i] = np.ascontiguousarray(R[:, i : i + 1])
            return R @ (x - mean)

        return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(R.shape[0]), keys, error)


# --------------------------------------------------------------------------------------------
# User-facing helpers
# --------------------------------------------------------------------------------------------
def auto_chunk_size(n: int) -> int:
    """Sightings per chunk factor for a session of n: 1000 (docs/gtsam_notes.md's figure) up to
    20,000 sightings, then n / 20, at most 5000 (chunks of that size amortize numpy's per-call cost;
    GTSAM's per-factor cost is negligible either way)."""
    return int(max(1000, min(5000, n // 20)))


@dataclass
class FinalModel:
    """frames' residuals ``r`` (N, 2) and Jacobian ``J`` (N, 2, k) of a session's sightings at
    the constant answer ``x`` (rad, model order), in the solve's chunks (``starts``: the first
    sighting of each): the chunk caches after the solve (residuals exact at ``x`` to frames'
    rounding, the Jacobian evaluated at most ``final_step_rad`` (1e-4 arcsec) from it:
    :meth:`ChunkCache.extrapolate`). ``row``: the session's row array it belongs to (checked by
    identity: a subset or another session is not served). ``fixed``: the held values (rad) it
    was evaluated with. ``r_start``: the residuals (N, 2) at the solve's start ``x_start``
    (computed by the solve for ``rms_before``). The model checks take the Jacobian (and drop
    it: :func:`inscal_fg.checks.fit_residuals`), the report the residuals
    (:func:`inscal_fg.report.method_numbers`)."""

    x: np.ndarray
    row: np.ndarray
    starts: np.ndarray
    r: list[np.ndarray]
    J: list[np.ndarray] | None
    fixed: dict[str, float]
    x_start: np.ndarray
    r_start: np.ndarray

    @classmethod
    def of(
        cls,
        problem: Problem,
        session: Session,
        x: np.ndarray,
        x_start: np.ndarray,
        r_start: np.ndarray,
    ) -> FinalModel | None:
        """From the constant solve's chunk caches, when every chunk holds r and J at exactly
        ``x``; else None."""
        if not problem.chunks:
            return None
        starts, rs, Js = [], [], []
        for cm, cc in problem.chunks:
            if cc is None or cc.J is None or not cm.identity:
                return None
            if cc.v is None or not np.array_equal(cc.v, x[cm.positions]):
                return None
            starts.append(cm.start)
            rs.append(cc.r)
            Js.append(cc.J)
        return cls(
            np.array(x, dtype=float), session.row, np.array(starts), rs, Js,
            dict(problem.fixed_rad or {}), np.array(x_start, dtype=float), r_start,
        )  # fmt: skip

    def serves(
        self, session: Session, x: np.ndarray, fixed: dict[str, float] | None = None
    ) -> bool:
        """For these sightings (the very session), parameters and held values."""
        return (
            self.row is session.row
            and np.array_equal(self.x, np.asarray(x, dtype=float))
            and self.fixed == dict(fixed or {})
        )

    def residuals(self) -> np.ndarray:
        """The residuals (N, 2) at ``x``, in session order."""
        return np.concatenate(self.r)

    def rows(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r (m, 2), J (m, 2, k)) of the sightings ``idx`` (any order; the Jacobian must
        still be held)."""
        assert self.J is not None
        idx = np.asarray(idx, dtype=int)
        k = self.J[0].shape[2]
        r = np.empty((idx.size, 2))
        J = np.empty((idx.size, 2, k))
        order = np.argsort(idx, kind="stable")
        sidx = idx[order]
        stops = np.append(self.starts[1:], np.iinfo(np.int64).max)
        for a, b, rc, Jc in zip(self.starts, stops, self.r, self.J, strict=True):
            lo, hi = np.searchsorted(sidx, [a, b])
            if hi > lo:
                sel = order[lo:hi]
                r[sel] = rc[sidx[lo:hi] - a]
                J[sel] = Jc[sidx[lo:hi] - a]
        return r, J


WARM_START_MIN: int = 100_000
"""Sessions of at least this many sightings start the solve from the same estimator's answer
on every k-th sighting (:data:`WARM_START_ROWS` of them; :func:`solve`)."""
WARM_START_ROWS: int = 10_000


def _warm_start(session: Session, solve_kw: dict[str, Any]) -> np.ndarray | None:
    """Start values for a large session: :func:`solve` (the same model, priors, kernel and
    fixed values) on every k-th sighting, ~``WARM_START_ROWS`` of them spread over the whole
    session. From there the full solve's first step is of the order of the subsample's
    sigmas, and Gauss-Newton's next one (quadratic convergence) far below its tolerance: on a
    10^6-sighting star session the least-squares solve linearizes twice instead of three
    times and the robust stages need no second Huber pass (benchmarks/star_sessions.py). Only
    the start changes: the full solve's stopping rules are the same. None when the subsample
    gives no estimate (the full solve then starts from the given start values)."""
    stride = max(1, session.n // WARM_START_ROWS)
    try:
        sub = solve(session.subset(np.arange(0, session.n, stride)), **solve_kw)
    except (EstimationError, InputError):
        return None
    return sub.x if np.all(np.isfinite(sub.x)) else None


def _gaussian_prior_share(
    prior: GaussianPrior | None, model: Model, layout: ParamLayout, joint: Callable
) -> float:
    """``tr(W Cov)`` of a joint Gaussian prior: the share of the unknowns it determines."""
    if prior is None:
        return 0.0
    keys = [layout.keys[model.index(n)] for n in prior.names]
    W = np.asarray(prior.information_arcsec2, dtype=float) / ARCSEC**2
    return float(np.sum(W * joint(keys)))


def _check_priors(model: Model, priors: dict[str, tuple[float, float]] | None) -> None:
    check_priors(model, priors)


def _derived_tilt(model: Model, x: np.ndarray, cov: np.ndarray | None, det: np.ndarray) -> dict:
    """I (arcsec) and A_c (deg) from (tilt_bow, tilt_stbd) with first-order propagated sigmas
    (all None when either tilt component is undetermined)."""
    if "tilt_bow" not in model.params or "tilt_stbd" not in model.params:
        return {}
    jb, js = model.index("tilt_bow"), model.index("tilt_stbd")
    tb, ts = float(x[jb]), float(x[js])
    i_rad, ac_rad = frames.tilt_polar(tb, ts)
    out: dict[str, Any] = {"I_arcsec": i_rad / ARCSEC, "A_c_deg": math.degrees(ac_rad)}
    out["I_sigma_arcsec"] = out["A_c_sigma_deg"] = None
    if not (det[jb] and det[js]):  # the tilt is not determined: no confident number for it
        out["I_arcsec"] = out["A_c_deg"] = None
    elif cov is not None and i_rad > 0:
        C = cov[np.ix_([jb, js], [jb, js])]
        gI = np.array([tb, ts]) / i_rad  # dI/d(tb, ts)
        gA = np.array([-ts, tb]) / i_rad**2  # dA_c/d(tb, ts)
        out["I_sigma_arcsec"] = float(np.sqrt(gI @ C @ gI)) / ARCSEC
        out["A_c_sigma_deg"] = math.degrees(float(np.sqrt(gA @ C @ gA)))
    return out


def _x0_vector(model: Model, x0: Any) -> np.ndarray:
    if x0 is None:
        return np.zeros(model.k)
    if isinstance(x0, dict):
        return frames.params_vector(model, x0)
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (model.k,):
        raise InputError(f"x0 must have {model.k} entries (rad, model order), not {x0.shape}")
    return x0


# --------------------------------------------------------------------------------------------
# The estimator
# --------------------------------------------------------------------------------------------
def solve(
    session: Session,
    model: Model,
    *,
    priors: dict[str, tuple[float, float]] | None = None,
    robust: str = "huber",
    robust_k: float | None = None,
    sigma_arcsec: float | None = None,
    chunk_size: int | None = None,
    per_sighting: bool = False,
    fixed: dict[str, float] | None = None,
    x0: Any = None,
    max_iterations: int = 100,
    progress: Callable[[str, int, int], None] | None = None,
    history_points: int = 0,
    refit: bool = True,
    weak_sigma_arcsec: float = WEAK_SIGMA_ARCSEC,
    trust_sigmas: bool = False,
    undetermined_sigma_arcsec: float | None = None,
    prior_gaussian: GaussianPrior | None = None,
) -> Estimate:
    """Calibrate: the joint batch estimate of ``model.params`` from a session (method
    ``"factor_graph"``).

    Parameters
    ----------
    session : the sightings (radians inside).
    model : INS model and the estimated parameters.
    priors : ``{NAME: (value_arcsec, sigma_arcsec)}`` (a dockside theodolite calibration, an INS
        specification).
    robust : ``huber`` (default), ``cauchy``, ``tukey`` or ``none``. Robust solves start with
        Huber, re-estimating the noise scale (median of the 2-D sighting norms), then apply the
        redescending kernel if asked; sightings beyond ``REJECT_K`` robust sigmas are rejected
        and, with ``refit`` (default), the final estimate is least squares on the kept ones.
    robust_k : kernel threshold in robust sigmas (default ``DEFAULT_ROBUST_K[robust]``).
    sigma_arcsec : nominal per-component sky noise for whitening when the session has no sigmas
        (the noise level is estimated anyway; this only sets the unit of ``s0``).
    chunk_size, per_sighting : sightings per factor, or one factor per sighting. ``None``:
        :func:`auto_chunk_size` (1000, growing to 5000 on large sessions, where numpy's
        per-call overhead on 1000-row blocks is a third of the solve: measured 5.0 s -> 3.4 s
        at 1e6 sightings).
    fixed : ``{NAME: arcsec}`` values of parameters not estimated (others are zero).
    x0 : start, (k,) rad in model order or ``{NAME: arcsec}``; zeros by default.
    max_iterations : LM iteration limit per stage.
    progress : ``progress(stage, done, total)`` called as the solve advances.
    history_points : if > 0, also solve on about that many log-spaced prefixes of the session
        (warm-started) for convergence plots: ``Estimate.history``.
    weak_sigma_arcsec : a determined parameter whose sigma exceeds this is reported *weak*
        (value and sigma shown, flagged); only a null direction of the information makes a
        parameter *undetermined* (docs/conventions.md section 7).
    trust_sigmas : keep the session's sigma columns even when the residuals say they are too
        small (s0 significantly above 1); by default the covariance is then scaled by s0^2.
    undetermined_sigma_arcsec : the old name of ``weak_sigma_arcsec`` (still accepted).
    prior_gaussian : a joint Gaussian prior (:class:`GaussianPrior`, e.g. a previous
        calibration's values and covariance), beside ``priors``.

    Returns an :class:`inscal_fg.results.Estimate`; see ``docs/factor_graph.md`` for every field.
    Raises InputError (bad arguments) or EstimationError (no estimate could be formed).
    """
    t_start = time.perf_counter()
    if undetermined_sigma_arcsec is not None:
        weak_sigma_arcsec = undetermined_sigma_arcsec
    if robust not in ROBUST_KERNELS:
        raise InputError(f"robust kernel {robust!r} unknown; use one of {'|'.join(ROBUST_KERNELS)}")
    _check_priors(model, priors)
    if model.k == 0:
        raise InputError("no parameters to estimate; give at least one (--params)")
    if session.n == 0:
        raise EstimationError("the session has no sightings")
    if 2 * session.n < model.k:
        raise EstimationError(
            f"{session.n} sightings give {2 * session.n} residuals for {model.k} parameters; "
            "sight more stars or estimate fewer parameters"
        )
    for name, value in (fixed or {}).items():
        allowed = frames.is_param(name, model.ins_model)
        if not allowed or name in model.params or not math.isfinite(value):
            why = "is estimated" if name in model.params else "is not a parameter of this model"
            raise InputError(
                f"fixed value {name}={value}: {why if math.isfinite(value) else 'not finite'}; "
                f"fix only parameters of the {model.ins_model!r} model that are not estimated"
            )
    fixed_rad = {k: v * ARCSEC for k, v in (fixed or {}).items()} or None
    priors_rad = {k: (v * ARCSEC, s * ARCSEC) for k, (v, s) in (priors or {}).items()}
    noise_given = session.sigma_az is not None and session.sigma_el is not None
    sigma_nom = (sigma_arcsec if sigma_arcsec is not None else NOMINAL_SIGMA_ARCSEC) * ARCSEC
    data = SightingData.from_session(session, sigma_nom)
    if not np.all(np.isfinite(data.sky_sigma)) or np.any(data.sky_sigma <= 0):
        bad = int(np.argmax(~(np.isfinite(data.sky_sigma) & (data.sky_sigma > 0)).all(1)))
        raise InputError(
            f"{session.path or 'session'}:{int(data.row[bad])}: sigma_az/sigma_el not positive "
            "(or a sighting at the zenith); fix the sigma columns"
        )
    layout = ParamLayout.constant(model)
    rstate = RobustState()
    if chunk_size is None:
        chunk_size = auto_chunk_size(session.n)
    problem = build_graph(
        data,
        model,
        layout,
        priors_rad=priors_rad,
        chunk_size=chunk_size,
        per_sighting=per_sighting,
        fixed_rad=fixed_rad,
        robust=rstate,
    )
    if prior_gaussian is not None:
        unknown = [n for n in prior_gaussian.names if n not in model.params]
        if unknown:
            raise InputError(f"joint prior on {unknown}, which are not estimated")
        f = prior_gaussian.factor(model, layout)
        if f is not None:
            problem.graph.add(f)
    x = x_initial = _x0_vector(model, x0)
    warm = session.n >= WARM_START_MIN and not per_sighting
    # the solve linearizes at x, unless it starts from the warm start
    with np.errstate(divide="ignore", invalid="ignore"):  # said below, row by row
        r0 = sighting_residuals(problem, x, keep_jacobian=not warm)
    frames.check_finite_residuals(r0, data.row)
    rms_before = math.sqrt(float(np.dot(r0.ravel(), r0.ravel())) / r0.size) / ARCSEC
    P = _prior_information(model, priors_rad)
    if prior_gaussian is not None:
        P = P + prior_gaussian.information_rad(model)

    # 1. identifiability before trusting anything: exact null directions get gauge priors
    # (exact null directions do not depend on which sightings are used: a strided subsample of
    # about 10000 sightings finds them at 1e6 sightings for 1 % of the cost)
    # (the null test on the geometry: sigmas clipped to a robust range, so that one sighting
    # with a tiny sigma cannot push a weak direction below the null threshold)
    sub = data.take(slice(None, None, max(1, data.n // 10000)))
    F0, G0 = information_and_geometry(sub, model, x, fixed_rad)
    ident0 = analyze(F0 + P, model.params, geometry=G0 + P)
    problem.gauge = _gauge_factors(problem, ident0, x, float(np.max(np.diag(F0 + P))))
    n_null = sum(1 for wd in ident0["weak_directions"] if wd["null"])

    sigma0 = data.sky_sigma.copy()  # the session's (the stages rescale data.sky_sigma)
    x_start = x
    warm_info: dict[str, Any] | None = None
    if warm:
        xw = _warm_start(
            session,
            dict(
                model=model, priors=priors, robust=robust, robust_k=robust_k,
                sigma_arcsec=sigma_arcsec, fixed=fixed, x0=x, max_iterations=max_iterations,
                refit=refit, trust_sigmas=trust_sigmas, prior_gaussian=prior_gaussian,
            ),
        )  # fmt: skip
        stride = max(1, session.n // WARM_START_ROWS)
        warm_info = {
            "rows": len(range(0, session.n, stride)),
            "stride": stride,
            "used": xw is not None,
            "start_offset_arcsec": None,
        }
        if xw is not None:
            x_start = xw
            sighting_residuals(problem, x_start, keep_jacobian=True)  # the first linearization
    # 2.-5. the staged estimator: robust pass, rejection, refit, noise level and scale
    # (and 6. the covariance): a failure of the linear algebra on a geometry without further
    # null directions is a weighting problem, said as such (_dominance_error)
    try:
        st = staging.run_stages(
            problem,
            x_start,
            robust=robust,
            robust_k=robust_k,
            refit=refit,
            noise_source="session" if noise_given else "estimated",
            n_unknowns=model.k - n_null,
            trust_sigmas=trust_sigmas,
            absolute_factors=bool(priors_rad) or prior_gaussian is not None,
            absolute_share=(
                (
                    lambda joint: (
                        staging.prior_share(layout, priors_rad, joint)
                        + _gaussian_prior_share(prior_gaussian, model, layout, joint)
                    )
                )
                if priors_rad or prior_gaussian is not None
                else None
            ),
            max_iterations=max_iterations,
            progress=progress,
        )
        x = st.v
        cov = staging.joint_covariance(st.lin, layout.keys, x, st.cov_scale)(list(layout.keys))
    except EstimationError as err:
        raise _dominance_error(
            err, data, sigma0, session.path, ident0, analyze(F0 + P, model.params)
        ) from None
    rejected = st.rejected
    weights = st.weights
    kept = (data.active > 0) & ~rejected
    n_kept = int(kept.sum())
    r = sighting_residuals(problem, x)

    # 6. covariance: joint marginal of the parameter keys (from the final linearization, above)
    FP = linearized_information(problem, st.lin) * st.info_scale  # F + P, final noise level

    # 7. identifiability of the answer (information at the solution, final noise level; the
    # null test on the geometry at the solution, a strided subsample of the kept sightings)
    stride = max(1, data.n // 10000)
    sub = data.take(slice(None, None, stride))
    sub.active = sub.active * ~rejected[::stride]
    G = _geometry_information(sub, model, x, fixed_rad) * (n_kept / max(sub.active.sum(), 1.0))
    ident = staging.identify(
        FP,
        model,
        x=x,
        cov=cov,
        weak_sigma_arcsec=weak_sigma_arcsec,
        geometry=G + P,
        noise=st.noise_for_advice(robust),
    )
    determined = np.array([nm not in ident["undetermined"] for nm in model.params])

    rk = r if n_kept == data.n else r[kept]
    ss = float(np.dot(rk.ravel(), rk.ravel()))  # sum of squares of the kept residuals
    sky_rms = math.sqrt(ss / n_kept) / ARCSEC
    rms = math.sqrt(ss / rk.size) / ARCSEC
    rej_idx = np.flatnonzero(rejected)
    s0 = st.s0
    info: dict[str, Any] = {
        "rms_before_arcsec": rms_before,
        "errors": st.errors,
        "stages": st.stages,
        "n_sightings": data.n,
        "n_used": n_kept,
        "dof": st.dof,
        "noise": "session sigmas" if noise_given else "estimated from the residuals",
        "sigma_sky_arcsec": None if noise_given else s0 * sigma_nom / ARCSEC,
        "noise_level": st.noise_level,
        "weak_sigma_arcsec": float(weak_sigma_arcsec),
        "robust": {
            "kernel": robust,
            "k": st.robust["k"],
            "scale": st.robust["scale"],
            "reject_k": st.robust["reject_k"],
            "refit": bool(refit and robust != "none"),
        },
        "rejected": [
            {
                "row": int(data.row[i]),
                "daz_arcsec": float(r[i, 0] / ARCSEC),
                "del_arcsec": float(r[i, 1] / ARCSEC),
                "weight": float(weights[i]),
            }
            for i in rej_idx
        ],
        "priors": {k: {"value": v, "sigma": s} for k, (v, s) in (priors or {}).items()},
        **held_values(fixed),
        "chunk_size": 1 if per_sighting else chunk_size,
        "information_rad": FP.tolist(),  # F + P at the answer, final noise level (rad^-2)
        "warnings": list(st.warnings),
    }
    if warm_info is not None:
        if warm_info["used"]:  # how far the subsample's answer was from the full one
            warm_info["start_offset_arcsec"] = float(np.max(np.abs(x_start - x))) / ARCSEC
        info["warm_start"] = warm_info
    info.update(_derived_tilt(model, x, cov, determined))
    est = Estimate(
        method="factor_graph",
        model=model,
        x=x,
        cov=cov,
        determined=determined,
        iterations=st.iterations,
        rms_arcsec=rms,
        s0=s0,
        sky_rms_arcsec=sky_rms,
        rejected_rows=[int(rw) for rw in data.row[rej_idx]],
        weights=weights,
        identifiability=ident,
        info=info,
        weak_sigma_arcsec=float(weak_sigma_arcsec),
    )
    if history_points > 0:
        est.history = _history(problem, x, history_points, P, weak_sigma_arcsec, progress)
    est.final_model = FinalModel.of(problem, session, x, x_initial, r0)
    est.time_s = time.perf_counter() - t_start
    return est


def _history(
    problem: Problem,
    x_final: np.ndarray,
    n_points: int,
    P: np.ndarray,
    weak_sigma_arcsec: float,
    progress: Callable[[str, int, int], None] | None,
) -> dict[str, Any]:
    """Batch solutions on growing prefixes (time order, kept sightings), warm-started.

    Sigmas come from the information of the prefix at the final solution with the session's
    final noise level; undetermined parameters of a prefix get NaN sigma."""
    data, model = problem.data, problem.model
    order = np.argsort(data.t_s, kind="stable")
    order = order[data.active[order] > 0]
    n_all = order.size
    n_min = min(n_all, max(model.k, 3))
    ns = np.unique(np.round(np.geomspace(n_min, n_all, n_points)).astype(int))
    sub = data.take(order)
    sub.active = np.ones(n_all)
    Fcum = parameter_information(sub, model, x_final, problem.fixed_rad, cumulative=True)
    xs, sigmas = [], []
    x = np.zeros(model.k)
    for m, n in enumerate(ns):
        prefix = sub.take(slice(0, n))
        p = build_graph(prefix, model, priors_rad=problem.priors_rad, fixed_rad=problem.fixed_rad)
        Fn = Fcum[n - 1] + P
        ident = analyze(Fn, model.params, weak_sigma_arcsec=weak_sigma_arcsec)
        # unobservable directions held at the final solution's gauge (not the previous
        # prefix's): the exact model's null directions are null only to first order, so a
        # gauge that wanders over early prefixes would shift the determined terms
        p.gauge = _gauge_factors(p, ident, x_final, float(np.max(np.diag(Fn))))
        try:
            x, _, _, _ = optimize(p, x, stage=f"history n={n}")
            cov = np.linalg.pinv(Fn)
            sig = np.sqrt(np.clip(np.diag(cov), 0, None))
            sig[[model.index(nm) for nm in ident["undetermined"]]] = np.nan
        except EstimationError:
            sig = np.full(model.k, np.nan)
        xs.append(x.copy())
        sigmas.append(sig)
        if progress is not None:
            progress("history", m + 1, len(ns))
    return {"n": ns, "x": np.array(xs), "sigma": np.array(sigmas)}
