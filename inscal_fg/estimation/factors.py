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

from ..inputs.session import Session
from ..model import frames
from ..model.frames import ARCSEC, Model
from ..model.identifiability import (
    WEAK_SIGMA_ARCSEC,
    analyze,
    geometry_sigma,
    information_from_jacobian,
)
from ..model.limits import check_prior
from ..model.priors import check_priors, parse_prior  # noqa: F401  (parse_prior: public here too)
from ..plumbing.errors import EstimationError, InputError
from . import staging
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
from .labels import Plan, combined_data, plan_instruments
from .results import Estimate, held_values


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
    bounds: Sequence[int] = (),
) -> Problem:
    """The factor graph of a session: chunked sighting factors (or one per sighting), a
    ``PriorFactorVector`` per user prior ``{NAME: (value_rad, sigma_rad)}`` on the parameter's
    ``prior_keys``, and any ``extra_factors`` (e.g. random-walk between-factors).
    ``model_cache``: each chunk factor keeps its last model evaluation (:class:`ChunkCache`;
    the one-factor-per-sighting form has its :class:`BlockCache` instead). ``condense``: the
    chunk factors hand GTSAM q + 1 rows instead of 2n (:func:`condensed_rows`); the full rows
    stay available (:func:`full_row_graph`) for the QR fallback. ``bounds``: sightings where
    a chunk must start (a labelled problem's group boundaries: no chunk mixes groups)."""
    layout = layout or ParamLayout.constant(model)
    robust = robust or RobustState()
    graph = gtsam.NonlinearFactorGraph()
    step = 1 if per_sighting else max(1, int(chunk_size))
    cache = BlockCache(data, model, layout, fixed_rad) if per_sighting else None
    evaluation = Evaluation()
    chunks: list[tuple[ChunkMap, ChunkCache | None]] = []
    for a, b in _spans(data.n, step, bounds):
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


def _spans(n: int, step: int, bounds: Sequence[int] = ()) -> list[tuple[int, int]]:
    """Blocks ``(a, b)`` of at most ``step`` of n sightings, a new block at every bound."""
    edges = sorted({0, n, *(int(e) for e in bounds if 0 < e < n)})
    return [
        (a, min(a + step, hi))
        for lo, hi in zip(edges[:-1], edges[1:], strict=True)
        for a in range(lo, hi, step)
    ]


def _group_bounds(group: np.ndarray | None) -> list[int]:
    """Where the group changes (the first sighting of each group but the first)."""
    if group is None or group.size < 2:
        return []
    return (np.flatnonzero(group[1:] != group[:-1]) + 1).tolist()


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
    layout: ParamLayout | None = None,
    bounds: Sequence[int] = (),
) -> np.ndarray:
    """Fisher information ``sum_i w_i J_i^T Sigma_i^-1 J_i`` (k, k) rad^-2 of the constant
    parameters x (k,) at the session's geometry (``cumulative``: (N, k, k) running sums).
    ``layout``: x are the values of its keys (labels: a joint problem's), the information is
    over them (None: the model's parameters); ``bounds``: sightings where a block must start
    (a labelled problem's groups: each block's model at one parameter vector)."""
    w = data.active if weights is None else weights * data.active
    k = model.k if layout is None else len(layout.keys)
    blocks = []
    total = np.zeros((k, k))
    for a, b in _spans(data.n, chunk_size, bounds):
        J = _chunk_jacobian(data, model, x, fixed_rad, a, b, layout)
        Jw = _whitened(J, data.sky_sigma[a:b], np.sqrt(w[a:b]))
        if cumulative:
            blocks.append(total + np.cumsum(np.einsum("nri,nrj->nij", Jw, Jw), axis=0))
            total = blocks[-1][-1].copy()
        else:
            total += information_from_jacobian(Jw)
    return np.concatenate(blocks) if cumulative else total


def _chunk_jacobian(
    data: SightingData,
    model: Model,
    x: np.ndarray,
    fixed_rad: dict[str, float] | None,
    a: int,
    b: int,
    layout: ParamLayout | None,
) -> np.ndarray:
    """d r / d x (n, 2, q) of sightings a:b: x the model's parameters (``layout`` None) or the
    values of ``layout``'s keys (the chunk's terms mapped onto them; the constant layout's
    identity map gives the model Jacobian itself, bitwise)."""
    if layout is None:
        return data.residual_and_jacobian(x, model, fixed_rad, True, slice(a, b))[1]
    cm = layout.chunk_map(a, b)
    _, J = data.residual_and_jacobian(
        cm.params(x[cm.positions]), model, fixed_rad, True, slice(a, b)
    )
    if cm.identity and len(cm.keys) == len(layout.keys):
        return J
    H = np.zeros((b - a, 2, len(layout.keys)))
    H[:, :, cm.positions] = cm.key_jacobian(J)
    return H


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
    data: SightingData,
    model: Model,
    x: np.ndarray,
    fixed_rad: dict[str, float] | None,
    layout: ParamLayout | None = None,
    bounds: Sequence[int] = (),
) -> np.ndarray:
    """The information the null test is made on: :func:`parameter_information` with the sky
    sigmas clipped to a robust range (:func:`inscal_fg.identifiability.geometry_sigma`)."""
    geo = dataclasses.replace(data, sky_sigma=geometry_sigma(data.sky_sigma, data.active))
    return parameter_information(geo, model, x, fixed_rad, layout=layout, bounds=bounds)


def information_and_geometry(
    data: SightingData,
    model: Model,
    x: np.ndarray,
    fixed_rad: dict[str, float] | None = None,
    chunk_size: int = 20000,
    layout: ParamLayout | None = None,
    bounds: Sequence[int] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """``(parameter_information, _geometry_information)`` of the same sightings at the same x
    from one evaluation of the Jacobian (the same numbers, bitwise: the same operations on the
    same chunks), for the null test before a solve (``layout``: as
    :func:`parameter_information`'s)."""
    geo = geometry_sigma(data.sky_sigma, data.active)
    sw = np.sqrt(data.active)
    k = model.k if layout is None else len(layout.keys)
    F = np.zeros((k, k))
    G = np.zeros((k, k))
    for a, b in _spans(data.n, chunk_size, bounds):
        J = _chunk_jacobian(data, model, x, fixed_rad, a, b, layout)
        F += information_from_jacobian(_whitened(J, data.sky_sigma[a:b], sw[a:b]))
        G += information_from_jacobian(_whitened(J, geo[a:b], sw[a:b]))
    return F, G


def _dominance_error(
    err: EstimationError,
    data: SightingData,
    sigma0: np.ndarray,
    path: str | None | Callable[[int], str],
    ident_geometry: dict,
    ident_weighted: dict,
) -> EstimationError:
    """``err`` (an indeterminate system) said as what it is when the geometry has no null
    direction the gauge priors do not hold but the weighted information has more: one
    sighting's sigma so much smaller than the others' that the normal equations are singular
    in float64 (their condition number grows with the weight ratio). Names the row and the
    column of the sighting with the largest weight relative to the median. Else ``err``.
    ``path``: the session's file, or ``place(i) -> "FILE:ROW"`` of sighting i (several
    sessions)."""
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
    where = path(int(i)) if callable(path) else f"{path or 'session'}:{int(data.row[i])}"
    return EstimationError(
        f"{where}:{column}: {sig / ARCSEC:.3g} dominates the fit "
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
    problem: Problem,
    ident: dict[str, Any],
    v: np.ndarray,
    info_scale: float,
    labels: Sequence[str] | None = None,
) -> list[gtsam.NonlinearFactor]:
    """Strong priors holding each exactly unobservable direction at its current value: on the
    parameter with the largest loading of each null direction (a gauge choice; estimable
    combinations do not depend on it). ``labels``: the names ``ident`` speaks of when they are
    a labelled problem's (label q is key q: :meth:`inscal_fg.labels.Plan.layout`); None: the
    model's parameters, on their ``prior_keys``."""
    out = []
    sigma = 1e-3 / math.sqrt(max(info_scale, 1e-300))
    layout = problem.layout
    names = list(problem.model.params) if labels is None else list(labels)
    for j in gauge_pins(ident, names):
        for g in layout.prior_keys[j] if labels is None else [j]:
            out.append(
                gtsam.PriorFactorVector(
                    layout.keys[g], np.array([v[g]]), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
                )
            )
    return out


GAUGE_CONDITION: float = 1e-2
"""The held parameters' share of the null directions (their submatrix of the null basis) must
have its smallest singular value above this fraction of its largest: a nearly dependent set
(1e-4 on two calm nights under the euler model) leaves the free parameters a nearly singular
system, and the solve stalls short of the answer."""


def gauge_pins(ident: dict[str, Any], names: list[str]) -> list[int]:
    """The parameters (positions in ``names``) a gauge prior holds: for each exactly
    unobservable direction the one with the largest loading not yet held (:func:`gauge_order`).
    The held set must be complementary to what the data determine (the null directions
    restricted to the held parameters nonsingular), else the free parameters cannot reach the
    answer and the solve stalls: when several null directions share an eigenvalue (sightings
    that repeat one another), their eigenvectors are any rotation of the null space and the
    greedy choice can fail (a dependent or nearly dependent set, :data:`GAUGE_CONDITION`);
    then the held set is taken by column-pivoted QR of the null basis (the best-conditioned
    choice)."""
    null = [wd for wd in ident["weak_directions"] if wd["null"]]
    pinned: list[int] = []
    for wd in null:
        for nm in gauge_order(wd["loadings"]):
            j = names.index(nm)
            if j not in pinned:
                pinned.append(j)
                break
    if len(null) < 2:
        return pinned
    N = np.zeros((len(names), len(null)))
    for c, wd in enumerate(null):
        for nm, load in wd["loadings"].items():
            N[names.index(nm), c] = load
    sv = np.linalg.svd(N[pinned], compute_uv=False) if len(pinned) == len(null) else [0.0]
    if min(sv) > GAUGE_CONDITION * max(sv):
        return pinned
    from scipy.linalg import qr  # (only here: a degenerate geometry)

    _, _, piv = qr(N.T, pivoting=True, mode="economic")
    return [int(j) for j in piv[: len(null)]]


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
        return self.information_over(model.params)

    def information_over(self, labels: Sequence[str]) -> np.ndarray:
        """The prior's information (q, q) rad^-2 over ``labels`` (its names among them)."""
        labels = list(labels)
        P = np.zeros((len(labels), len(labels)))
        idx = [labels.index(n) for n in self.names]
        P[np.ix_(idx, idx)] = np.asarray(self.information_arcsec2, dtype=float) / ARCSEC**2
        return P

    def without(self, drop: Sequence[str]) -> GaussianPrior | None:
        """The prior on the other names, ``drop`` marginalized out of its information (the
        Schur complement ``W_kk - W_kd W_dd^+ W_dk``: what the prior says of the others when
        nothing is known of ``drop``); None when no name is left."""
        keep = [i for i, n in enumerate(self.names) if n not in set(drop)]
        if not keep:
            return None
        out = [i for i in range(len(self.names)) if i not in keep]
        W = np.asarray(self.information_arcsec2, dtype=float)
        Wk = W[np.ix_(keep, keep)]
        if out:
            cross = W[np.ix_(keep, out)]
            Wk = Wk - cross @ np.linalg.pinv(W[np.ix_(out, out)]) @ cross.T
        return GaussianPrior(
            tuple(self.names[i] for i in keep),
            np.asarray(self.mean_arcsec, dtype=float)[keep],
            0.5 * (Wk + Wk.T),
        )

    def factor(self, model: Model, layout: ParamLayout) -> gtsam.NonlinearFactor | None:
        """One factor on the parameters' keys (constant layout): :meth:`factor_on`."""
        return self.factor_on([layout.keys[model.index(n)] for n in self.names])

    def factor_on(self, keys: Sequence[int]) -> gtsam.NonlinearFactor | None:
        """One factor on the GTSAM ``keys`` of ``names`` (a label's key in a labelled problem):
        error ``R (x - mean)`` with ``R^T R = W`` (eigen-decomposition, the positive part),
        unit noise; None when the prior holds no information."""
        W = np.asarray(self.information_arcsec2, dtype=float) / ARCSEC**2
        lam, V = np.linalg.eigh(0.5 * (W + W.T))
        keep = lam > lam.max() * 1e-12 if lam.size and lam.max() > 0 else np.zeros(0, bool)
        if not keep.any():
            return None
        R = np.sqrt(lam[keep])[:, None] * V[:, keep].T  # (r, m)
        mean = np.asarray(self.mean_arcsec, dtype=float) * ARCSEC
        keys = list(keys)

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


@dataclass
class FinalJacobian:
    """frames' Jacobian (over the model's terms) of every sighting of a labelled problem at
    its constant answer, from the solve's chunk caches, as :class:`FinalModel` keeps it for
    one session (evaluated at most ``final_step_rad``, 1e-4 arcsec, from the answer:
    :meth:`inscal_fg.graph.ChunkCache.extrapolate`): ``J`` per chunk (n_c, 2, k), ``starts``
    the first sighting of each chunk in the solve's order, ``inv`` the solve's position of
    each sighting in the sessions' order (None: the same order), ``v`` the key values and
    ``fixed`` the held values (rad) it is at. Every chunk of a labelled solve sees one
    parameter vector (no chunk mixes groups: :func:`_build`), the one its group's labels
    give. The joint model checks take it (and drop it:
    :func:`inscal_fg.joint_checks.session_views`)."""

    v: np.ndarray
    starts: np.ndarray
    J: list[np.ndarray] | None
    inv: np.ndarray | None
    fixed: dict[str, float]

    @classmethod
    def of(cls, problem: Problem, v: np.ndarray, inv: np.ndarray | None) -> FinalJacobian | None:
        """From the solve's chunk caches, when every chunk holds J at exactly ``v`` and sees
        one parameter vector; else None."""
        if not problem.chunks:
            return None
        starts, Js = [], []
        for cm, cc in problem.chunks:
            if cc is None or cc.J is None or cc.v is None or not cm.constant:
                return None
            if not np.array_equal(cc.v, v[cm.positions]):
                return None
            starts.append(cm.start)
            Js.append(cc.J)
        return cls(np.array(v, dtype=float), np.array(starts), Js, inv,
                   dict(problem.fixed_rad or {}))  # fmt: skip

    def serves(self, v: np.ndarray, fixed: dict[str, float] | None) -> bool:
        """At these key values and held values, and the Jacobian still held."""
        return (
            self.J is not None
            and np.array_equal(self.v, np.asarray(v, dtype=float))
            and self.fixed == dict(fixed or {})
        )

    def rows(self, pos: np.ndarray) -> np.ndarray:
        """J (m, 2, k) of the sightings at positions ``pos`` (the sessions' order, any order)."""
        assert self.J is not None
        pos = np.asarray(pos, dtype=int)
        where = pos if self.inv is None else self.inv[pos]
        out = np.empty((pos.size, 2, self.J[0].shape[2]))
        order = np.argsort(where, kind="stable")
        sw = where[order]
        chunk = np.searchsorted(self.starts, sw, side="right") - 1
        cut = np.concatenate([[0], np.flatnonzero(chunk[1:] != chunk[:-1]) + 1, [sw.size]])
        for lo, hi in zip(cut[:-1], cut[1:], strict=True):  # the chunks these rows are in
            if hi > lo:
                c = int(chunk[lo])
                out[order[lo:hi]] = self.J[c][sw[lo:hi] - self.starts[c]]
        return out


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
# The one solver: a labelled problem (sessions x instruments x labelled parameters)
# --------------------------------------------------------------------------------------------
@dataclass
class LabelledProblem:
    """What :func:`solve_problem` solves: ``sessions`` (their sightings one after another),
    the ``model``, the ``plan`` of labelled parameters (:class:`inscal_fg.labels.Plan`; one
    session without instruments: :meth:`Plan.single`, labels = ``model.params``) and, for
    random walks, ``walks`` (:func:`inscal_fg.joint._random_walks`: further knot keys in
    ``layout``, between-factors, ``links``, ``knots``, key ``names`` and ``T``, the labels as
    combinations of the keys). ``replan(sessions)``: the plan of the same rule on other
    sessions (the warm start's subsample)."""

    sessions: list[Session]
    model: Model
    plan: Plan
    layout: ParamLayout
    walks: dict[str, Any] | None = None
    replan: Callable[[Sequence[Session]], Plan] | None = None

    @classmethod
    def single(cls, session: Session, model: Model) -> LabelledProblem:
        """One session, one (unnamed) instrument: the labels are the model's parameters."""
        plan = Plan.single(model, session.n)
        return cls(
            [session], model, plan, plan.layout(), None, lambda ss: Plan.single(model, ss[0].n)
        )

    @property
    def n(self) -> int:
        return int(sum(s.n for s in self.sessions))

    def place(self, i: int) -> str:
        """``FILE:ROW`` of combined sighting i (``session N`` for a session without a file)."""
        m = int(np.searchsorted(self.plan.offsets, i, side="right")) - 1
        s = self.sessions[m]
        return f"{s.path or ('session' if len(self.sessions) == 1 else f'session {m + 1}')}:" + str(
            int(s.row[i - self.plan.offsets[m]])
        )


@dataclass
class SolveOptions:
    """The options of :func:`solve_problem` (those of :func:`solve`; names are labels)."""

    priors: dict[str, tuple[float, float]] | None = None
    robust: str = "huber"
    robust_k: float | None = None
    sigma_arcsec: float | None = None
    chunk_size: int | None = None
    per_sighting: bool = False
    fixed: dict[str, float] | None = None
    x0: Any = None
    max_iterations: int = 100
    progress: Callable[[str, int, int], None] | None = None
    refit: bool = True
    weak_sigma_arcsec: float = WEAK_SIGMA_ARCSEC
    trust_sigmas: bool = False
    prior_gaussian: GaussianPrior | None = None
    warm_start: bool = True
    sigma_stated: bool = False
    """``sigma_arcsec`` is the stated noise of every sighting (the drift command's
    ``--sigma-arcsec``): it replaces the sessions' sigma columns and is tested and applied as
    they are (noise source ``given``); by default it only sets the unit of ``s0``."""
    key_covariance: bool = True
    """Form the covariance of every key (``Solution.C``, dense); False: only the labels'
    (``cov``, from the keys ``T`` reads) and ``Solution.joint`` for any block of keys (a
    single session's random walks: up to 20,000 knots, whose dense covariance would take
    gigabytes; their tracks are read block by block)."""

    @property
    def fixed_rad(self) -> dict[str, float] | None:
        """The held values in radians (None without any)."""
        return {k: v * ARCSEC for k, v in (self.fixed or {}).items()} or None


@dataclass
class Solution:
    """What :func:`solve_problem` leaves: the key values ``v`` and their covariance ``C``
    (rad, rad^2, ``layout.keys`` order), the labels' ``x`` and ``cov``, the information
    ``FP`` (labels, rad^-2, final noise level, priors included), the identifiability report
    ``ident``, the residuals ``r`` at the answer and ``r0`` at the start (N, 2, rad), the
    stages' :class:`inscal_fg.staging.StageResult` ``st`` and the bookkeeping the result
    classes of :func:`solve` and :func:`inscal_fg.joint.solve_joint` are made of. Per-sighting
    arrays (``r``, ``r0``, ``kept``, ``weights``, ``rejected``) are in the sessions' order;
    ``problem`` (its data, chunks) may be in the solve's (:meth:`Plan.group_order`)."""

    lp: LabelledProblem
    problem: Problem
    st: Any
    v: np.ndarray
    C: np.ndarray
    x: np.ndarray
    cov: np.ndarray
    FP: np.ndarray
    ident: dict[str, Any]
    r: np.ndarray
    r0: np.ndarray
    x_initial: np.ndarray
    P: np.ndarray
    priors_rad: dict[int, tuple[float, float]]
    noise_given: bool
    sigma_nom: float
    chunk_size: int
    rms_before: float
    rms: float
    sky_rms: float
    kept: np.ndarray
    weights: np.ndarray
    rejected: np.ndarray
    sessions: list[dict[str, Any]]
    warm_info: dict[str, Any] | None = None
    inv: np.ndarray | None = None
    """The solve's position of each sighting (the sessions' order); None: the same order."""
    joint: Callable[[list[int]], np.ndarray] | None = None
    """``joint(keys) -> covariance`` (rad^2, final noise level) of any keys of the layout
    (:func:`inscal_fg.staging.joint_covariance`); ``C`` is None without ``key_covariance``."""
    ident_inputs: dict[str, Any] | None = None
    """What the identifiability at the answer was made on besides the information: the
    geometry of the null test (``geometry_rad``) and the noise advice (``noise``), so that it
    can be made again on another covariance (:func:`inscal_fg.consider.apply`)."""


def solve_problem(lp: LabelledProblem, opts: SolveOptions) -> Solution:
    """The staged estimate of a labelled problem (every kind of run: one session, several
    instruments, several nights, random walks): validation -> data and graph -> priors by
    label -> start residuals (non-finite rows named) -> identifiability and gauge ->
    warm start -> the stages (:func:`inscal_fg.staging.run_stages`; a singular system on a
    well-posed geometry said as the weighting problem it is) -> covariance -> identifiability
    at the answer -> per-session summaries. Raises InputError or EstimationError."""
    _validate(lp, opts)
    problem, gauss, priors_rad, noise_given, sigma_nom, chunk, perm = _build(lp, opts)
    data, plan = problem.data, lp.plan
    inv = None if perm is None else np.argsort(perm)  # the solve's order -> the sessions'
    x = _start_keys(lp, opts)
    warm = opts.warm_start and lp.n >= WARM_START_MIN and not opts.per_sighting
    r0, rms_before = _start_residuals(lp, problem, x, not warm, inv)
    P = _label_prior_information(plan.names, priors_rad, opts.prior_gaussian)
    ident0, F0, n_null = _gauge(lp, problem, x, P, opts.fixed_rad, perm)
    sigma0 = data.sky_sigma.copy()  # the sessions' (the stages rescale data.sky_sigma)
    x_start, warm_info = x, None
    if warm:
        x_start, warm_info = _warm(lp, opts, problem, x)
    try:
        st, v, joint = _stages(lp, opts, problem, x_start, n_null, priors_rad, gauss, noise_given)
    except EstimationError as err:
        raise _dominance_error(
            err,
            data,
            sigma0,
            lp.sessions[0].path
            if len(lp.sessions) == 1 and perm is None
            else (lambda i: lp.place(i if perm is None else int(perm[i]))),
            ident0,
            analyze(F0 + P, plan.names),
        ) from None
    keys = problem.layout.keys
    C = joint(list(keys)) if opts.key_covariance else None
    xl, cov = _label_values(lp, v, C, joint, keys)
    kept = (data.active > 0) & ~st.rejected
    r = sighting_residuals(problem, v)
    if lp.walks and len(keys) > plan.k:  # knots, Schuler pairs: the labels as constants
        FP = _constant_information(lp, opts, data, xl, priors_rad, perm)
    else:
        FP = linearized_information(problem, st.lin) * st.info_scale  # F + P, final noise
    ident, ident_inputs = _answer_identifiability(lp, opts, problem, st, xl, cov, FP, P, kept, perm)
    weights, rejected = st.weights, st.rejected
    if inv is not None:  # per-sighting results in the sessions' order
        r, kept, weights, rejected = r[inv], kept[inv], weights[inv], rejected[inv]
    n_kept = int(kept.sum())
    rk = r if n_kept == data.n else r[kept]
    ss = float(np.dot(rk.ravel(), rk.ravel()))  # sum of squares of the kept residuals
    if warm_info is not None and warm_info["used"]:  # how far the subsample's answer was
        warm_info["start_offset_arcsec"] = float(np.max(np.abs(x_start - v))) / ARCSEC
    return Solution(
        lp=lp, problem=problem, st=st, v=v, C=C, x=xl, cov=cov, FP=FP, ident=ident, r=r, r0=r0,
        x_initial=x, P=P, priors_rad=priors_rad, noise_given=noise_given, sigma_nom=sigma_nom,
        chunk_size=chunk, rms_before=rms_before, rms=math.sqrt(ss / rk.size) / ARCSEC,
        sky_rms=math.sqrt(ss / n_kept) / ARCSEC, kept=kept, weights=weights, rejected=rejected,
        sessions=_session_summaries(lp, r, kept, rejected), warm_info=warm_info, inv=inv,
        joint=joint, ident_inputs=ident_inputs,
    )  # fmt: skip


def _label_values(
    lp: LabelledProblem,
    v: np.ndarray,
    C: np.ndarray | None,
    joint: Callable[[list[int]], np.ndarray],
    keys: list[int],
) -> tuple[np.ndarray, np.ndarray]:
    """The labels' values and covariance from the keys': ``T v`` and ``T C T^T`` (``T``, the
    labels as combinations of the keys: a walk's mean over its sightings or its value at its
    last sighting, :func:`inscal_fg.joint._random_walks`), plus ``label_var`` (a walk's bridge
    variance there); without ``C``, from the covariance of the keys ``T`` reads only."""
    T = lp.walks["T"] if lp.walks else None
    if T is None:
        return v, C if C is not None else joint(list(keys))
    if C is None:
        cols = np.flatnonzero(np.any(T != 0.0, axis=0))
        Tc = T[:, cols]
        cov = Tc @ joint([keys[p] for p in cols]) @ Tc.T
    else:
        cov = T @ C @ T.T
    extra = lp.walks.get("label_var")
    if extra is not None:
        cov = cov + np.diag(extra)
    return T @ v, cov


def _validate(lp: LabelledProblem, opts: SolveOptions) -> None:
    """The arguments' checks, before any sighting is looked at (InputError), and the counts
    (EstimationError)."""
    model = lp.model
    if not lp.sessions:
        raise InputError("no session given")
    if opts.robust not in ROBUST_KERNELS:
        raise InputError(
            f"robust kernel {opts.robust!r} unknown; use one of {'|'.join(ROBUST_KERNELS)}"
        )
    label_priors(lp.plan, opts.priors)
    if model.k == 0:
        raise InputError("no parameters to estimate; give at least one (--params)")
    n, k = lp.n, lp.plan.k
    if n == 0:
        several = len(lp.sessions) > 1
        raise EstimationError(f"the session{'s have' if several else ' has'} no sightings")
    if 2 * n < k:
        raise EstimationError(
            f"{n} sightings give {2 * n} residuals for {k} parameters; "
            "sight more stars or estimate fewer parameters"
        )
    for name, value in (opts.fixed or {}).items():
        allowed = frames.is_param(name, model.ins_model)
        if not allowed or name in model.params or not math.isfinite(value):
            why = "is estimated" if name in model.params else "is not a parameter of this model"
            raise InputError(
                f"fixed value {name}={value}: {why if math.isfinite(value) else 'not finite'}; "
                f"fix only parameters of the {model.ins_model!r} model that are not estimated"
            )
    given = [s.sigma_az is not None and s.sigma_el is not None for s in lp.sessions]
    if any(given) and not all(given):
        raise InputError("some sessions give sigma columns and some do not; give them in all")


def label_priors(
    plan: Plan, priors: dict[str, tuple[float, float]] | None
) -> dict[int, tuple[float, float]]:
    """``{NAME: (value, sigma)}`` arcsec, NAME a label or a name standing for every copy
    (:meth:`Plan.expand`), as ``{label position: (value, sigma)}`` in radians. InputError for a
    prior on a parameter that is not estimated, a value or sigma out of range, or a label given
    two priors."""
    out: dict[int, tuple[float, float]] = {}
    for name, (value, sigma) in (priors or {}).items():
        try:
            qs = plan.expand(name, "--prior")
        except InputError:
            raise InputError(
                f"prior on {name!r}, which is not estimated (parameters: "
                f"{' '.join(plan.names)}); add it to --params or drop the prior"
            ) from None
        if not (math.isfinite(value) and math.isfinite(sigma) and sigma > 0):
            raise InputError(
                f"prior on {name!r}: value and sigma must be finite numbers and sigma > 0 "
                f"(got {value:g} +- {sigma:g} arcsec)"
            )
        check_prior(name, value, sigma, "prior")
        for q in qs:
            if q in out:
                raise InputError(f"--prior {name!r}: {plan.names[q]} has a prior already")
            out[q] = (float(value) * ARCSEC, float(sigma) * ARCSEC)
    return out


def _build(lp: LabelledProblem, opts: SolveOptions) -> tuple:
    """The sightings, their sigmas checked, and the graph: chunked sighting factors, the
    walks' between-factors, a prior factor per label prior, the joint Gaussian prior.
    Returns (problem, (gaussian factor's keys, W) or None, priors by label, noise given,
    nominal sigma, chunk size, the solve's order of the sightings or None: theirs). The
    sightings of a group (session, instrument) are put together (:meth:`Plan.group_order`)
    and no chunk mixes groups, so that every chunk's model is evaluated at one parameter
    vector, as a single session's."""
    plan, layout, model = lp.plan, lp.layout, lp.model
    priors_rad = label_priors(plan, opts.priors)
    noise_given = all(s.sigma_az is not None and s.sigma_el is not None for s in lp.sessions)
    sigma_nom = (
        opts.sigma_arcsec if opts.sigma_arcsec is not None else NOMINAL_SIGMA_ARCSEC
    ) * ARCSEC
    data = combined_data(lp.sessions, sigma_nom, model=model, fixed=opts.fixed)
    if opts.sigma_stated and opts.sigma_arcsec is not None:  # the stated noise of every sighting
        if not opts.sigma_arcsec > 0:
            raise InputError(f"--sigma-arcsec {opts.sigma_arcsec:g}: must be a positive number")
        data.sky_sigma = np.full((data.n, 2), sigma_nom)
        noise_given = True
    ok = np.isfinite(data.sky_sigma) & (data.sky_sigma > 0)
    if not np.all(ok):
        bad = int(np.argmax(~ok.all(1)))
        raise InputError(
            f"{lp.place(bad)}: sigma_az/sigma_el not positive (or a sighting at the zenith); "
            "fix the sigma columns"
        )
    perm, g = None, None
    if plan.group is not None:  # the groups' sightings together, no chunk mixing groups
        perm = plan.group_order()
        if perm is not None:
            data, layout = data.take(perm), layout.take(perm)
        g = plan.group if perm is None else plan.group[perm]
    bounds = _group_bounds(g)
    bounds += _walk_bounds(lp, perm, [*bounds, *lp.plan.offsets])
    chunk = opts.chunk_size if opts.chunk_size is not None else auto_chunk_size(lp.n)
    problem = build_graph(
        data,
        model,
        layout,
        chunk_size=chunk,
        per_sighting=opts.per_sighting,
        fixed_rad=opts.fixed_rad,
        robust=RobustState(),
        extra_factors=lp.walks["factors"] if lp.walks else (),
        bounds=bounds,
    )
    problem.group = g
    for q, (value, sigma) in priors_rad.items():
        problem.graph.add(
            gtsam.PriorFactorVector(
                layout.keys[q], np.array([value]), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
            )
        )
    problem.priors_rad = {plan.names[q]: vs for q, vs in priors_rad.items()}
    gauss = None
    pg = opts.prior_gaussian
    if pg is not None:
        unknown = [n for n in pg.names if n not in plan.names]
        if unknown:
            raise InputError(f"joint prior on {unknown}, which are not estimated")
        keys = [layout.keys[plan.names.index(n)] for n in pg.names]
        f = pg.factor_on(keys)
        if f is not None:
            problem.graph.add(f)
        gauss = (keys, np.asarray(pg.information_arcsec2, dtype=float) / ARCSEC**2)
    chunk = 1 if opts.per_sighting else chunk
    return problem, gauss, priors_rad, noise_given, sigma_nom, chunk, perm


def _walk_bounds(lp: LabelledProblem, perm: np.ndarray | None, starts: list[int]) -> list[int]:
    """Where a chunk factor must start so that it spans at most 4 knot intervals of a walk
    (``walks["cell"]``, in the solve's order): a chunk then touches a few knots and the
    system stays a narrow band along the knot chains (the drift smoother's chunks did the
    same). Only where the cells run in order (sightings in time order within each session
    and group: ``starts``, where a cell may go back): otherwise nothing, as before (a bound at
    nearly every sighting would make every chunk one sighting)."""
    cell = (lp.walks or {}).get("cell")
    if cell is None or cell.size < 2:
        return []
    cell = cell if perm is None else cell[perm]
    step = np.diff(cell)
    edges = np.flatnonzero(step != 0) + 1
    back = np.setdiff1d(np.flatnonzero(step < 0) + 1, starts)  # a cell going back: unordered
    if back.size:
        return []
    return edges.tolist()


def _start_keys(lp: LabelledProblem, opts: SolveOptions) -> np.ndarray:
    """The start: ``x0`` (labels: (K,) rad, or ``{LABEL: arcsec}``; zeros by default) as key
    values, a walk's knots at its label's start value."""
    plan = lp.plan
    x0 = opts.x0
    if x0 is None:
        xl = np.zeros(plan.k)
    elif isinstance(x0, dict):
        xl = (
            frames.params_vector(lp.model, x0)
            if plan.names == list(lp.model.params)
            else np.array([float(x0.get(nm, 0.0)) * ARCSEC for nm in plan.names])
        )
    else:
        xl = np.asarray(x0, dtype=float)
        if xl.shape != (plan.k,):
            raise InputError(f"x0 must have {plan.k} entries (rad, label order), not {xl.shape}")
    if len(lp.layout.keys) == plan.k:
        return xl
    v = np.zeros(len(lp.layout.keys))
    v[: plan.k] = xl
    for q, (pos, _) in (lp.walks or {}).get("knots", {}).items():
        v[pos] = xl[q]
    return v


def _start_residuals(
    lp: LabelledProblem,
    problem: Problem,
    x: np.ndarray,
    keep_jacobian: bool,
    inv: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """The residuals at the start (the solve linearizes there unless it starts from the warm
    start; the sessions' order, ``inv`` from the solve's) and their RMS (arcsec);
    EstimationError naming the rows (FILE:ROW) of any that is not finite."""
    with np.errstate(divide="ignore", invalid="ignore"):  # said below, row by row
        r0 = sighting_residuals(problem, x, keep_jacobian=keep_jacobian)
    if inv is not None:
        r0 = r0[inv]
    if not np.isfinite(np.sum(r0)):
        offsets = lp.plan.offsets
        for m, s in enumerate(lp.sessions):
            seg = r0[offsets[m] : offsets[m + 1]]
            if np.isfinite(np.sum(seg)):
                continue
            first = int(np.argmax(~np.all(np.isfinite(seg), axis=1)))
            frames.check_finite_residuals(seg, s.row, f"{lp.place(offsets[m] + first)}: ")
    return r0, math.sqrt(float(np.dot(r0.ravel(), r0.ravel())) / r0.size) / ARCSEC


def _label_prior_information(
    labels: Sequence[str], priors_rad: dict[int, tuple[float, float]], pg: GaussianPrior | None
) -> np.ndarray:
    """The priors' information (labels x labels, rad^-2)."""
    P = np.zeros((len(labels), len(labels)))
    for q, (_, sigma) in priors_rad.items():
        P[q, q] += 1.0 / sigma**2
    if pg is not None:
        P = P + pg.information_over(labels)
    return P


NULL_TEST_ROWS: int = 10_000
"""The null test before and after a solve reads every k-th sighting, about this many."""


def _gauge(
    lp: LabelledProblem,
    problem: Problem,
    x: np.ndarray,
    P: np.ndarray,
    fixed_rad: Any,
    perm: np.ndarray | None = None,
) -> tuple[dict[str, Any], np.ndarray, int]:
    """Identifiability before trusting anything, over the labels as constants: exact null
    directions get gauge priors (``problem.gauge``) at their start values. Exact null
    directions do not depend on which sightings are used: a strided subsample of about
    :data:`NULL_TEST_ROWS` sightings finds them at 1e6 sightings for 1 % of the cost; the
    null test is made on the geometry (sigmas clipped to a robust range, so that one sighting
    with a tiny sigma cannot push a weak direction below the null threshold). Returns the
    report, the (weighted) information of the subsample and the number of null directions."""
    data, plan = problem.data, lp.plan
    stride = slice(None, None, max(1, data.n // NULL_TEST_ROWS))
    sub_layout = _constant_layout(lp, problem, perm).take(stride)
    sub_group = None if problem.group is None else problem.group[stride]
    F0, G0 = information_and_geometry(
        data.take(stride), lp.model, x[: plan.k], fixed_rad, layout=sub_layout,
        bounds=_group_bounds(sub_group),
    )  # fmt: skip
    ident0 = analyze(F0 + P, plan.names, geometry=G0 + P)
    labels = None if plan.names == list(lp.model.params) else plan.names
    problem.gauge = _gauge_factors(problem, ident0, x, float(np.max(np.diag(F0 + P))), labels)
    return ident0, F0, sum(1 for wd in ident0["weak_directions"] if wd["null"])


def _constant_layout(lp: LabelledProblem, problem: Problem, perm: np.ndarray | None) -> ParamLayout:
    """The labels as constants (the walks' knots left out), in the solve's order."""
    if lp.walks is None:
        return problem.layout
    layout = lp.plan.layout()
    return layout if perm is None else layout.take(perm)


def _warm(
    lp: LabelledProblem, opts: SolveOptions, problem: Problem, x: np.ndarray
) -> tuple[np.ndarray, dict[str, Any]]:
    """The warm start (:func:`_warm_start`) and what it reports; the first linearization at
    the start it gives."""
    xw = _warm_start(lp, opts, x)
    stride = max(1, lp.n // WARM_START_ROWS)
    info = {
        "rows": sum(idx.size for idx in _warm_rows(lp, stride)),
        "stride": stride,
        "used": xw is not None,
        "start_offset_arcsec": None,
    }
    if xw is None:
        return x, info
    sighting_residuals(problem, xw, keep_jacobian=True)  # the first linearization
    return xw, info


def _stages(
    lp: LabelledProblem,
    opts: SolveOptions,
    problem: Problem,
    x_start: np.ndarray,
    n_null: int,
    priors_rad: dict[int, tuple[float, float]],
    gauss: tuple[list[int], np.ndarray] | None,
    noise_given: bool,
) -> tuple[Any, np.ndarray, np.ndarray]:
    """2.-5. the staged estimator (robust pass, rejection, refit, noise level and scale) and
    6. the covariance from the final linearization. Returns (stages, v, ``joint(keys)``)."""
    keys = problem.layout.keys
    links = lp.walks["links"] if lp.walks else []
    dense = (lp.walks or {}).get("dense", [])  # the processes' whitened linear factors
    absolute = bool(priors_rad) or bool(links) or bool(dense) or opts.prior_gaussian is not None

    def share(joint: Callable[[list[int]], np.ndarray]) -> float:
        """``tr(F_abs Cov)``: the share of the unknowns the priors and walks determine."""
        total = sum(float(joint([keys[q]])[0, 0]) / s**2 for q, (_, s) in priors_rad.items())
        for chain in _link_chains(links):  # one joint marginal per run of linked knots
            pos = [chain[0][0]] + [b for _, b, _ in chain]
            Cc = joint([keys[p] for p in pos])
            d = np.diag(Cc)
            var = d[1:] + d[:-1] - 2.0 * np.diag(Cc, 1)
            total += float(np.sum(var / np.array([sg for _, _, sg in chain]) ** 2))
        if gauss is not None:
            total += float(np.sum(gauss[1] * joint(gauss[0])))
        if dense:  # tr(A C A^T) of every process factor, from one covariance of their keys
            used = sorted({p for ps, _ in dense for p in ps})
            at = {p: i for i, p in enumerate(used)}
            Cd = joint([keys[p] for p in used])
            for ps, A in dense:
                ix = [at[p] for p in ps]
                total += float(np.sum((A @ Cd[np.ix_(ix, ix)]) * A))
        return total

    st = staging.run_stages(
        problem,
        x_start,
        robust=opts.robust,
        robust_k=opts.robust_k,
        refit=opts.refit,
        noise_source=(
            ("given" if opts.sigma_stated else "session") if noise_given else "estimated"
        ),
        n_unknowns=len(keys) - n_null,
        trust_sigmas=opts.trust_sigmas,
        absolute_factors=absolute,
        absolute_share=share if absolute else None,
        max_iterations=opts.max_iterations,
        progress=opts.progress,
        ill_posed_hint=WALK_HINT if links else None,
    )
    return st, st.v, staging.joint_covariance(st.lin, keys, st.v, st.cov_scale)


WALK_HINT: str = (
    "a random-walk intensity far below the noise makes the knots stiff: declare that "
    "parameter constant, or use a larger --knot-s"
)
"""What the optimizer's failure of a problem with random walks adds (the drift smoother's
advice, now the one solver's for every run with walks)."""


LINK_BLOCK: int = 32
"""The absolute share reads the walks' links in runs of up to this many (one joint marginal
of 33 knots instead of 32 of two: each marginal query walks the Bayes tree to its root)."""


def _link_chains(links: Sequence[tuple[int, int, float]]) -> list[list[tuple[int, int, float]]]:
    """The links (a, b, sigma) in runs where each link starts at the previous one's end
    (a walk's consecutive knots), at most :data:`LINK_BLOCK` links a run."""
    out: list[list[tuple[int, int, float]]] = []
    for link in links:
        if out and out[-1][-1][1] == link[0] and len(out[-1]) < LINK_BLOCK:
            out[-1].append(link)
        else:
            out.append([link])
    return out


def _constant_information(
    lp: LabelledProblem,
    opts: SolveOptions,
    data: SightingData,
    x: np.ndarray,
    priors_rad: dict[int, tuple[float, float]],
    perm: np.ndarray | None = None,
) -> np.ndarray:
    """The information (labels, rad^-2) of the labels as constants at the answer ``x`` (the
    identifiability of a random-walk solve, as :func:`inscal_fg.drift.solve_drift`'s): the
    sightings at their final weighting, the priors."""
    layout = lp.plan.layout()
    const = build_graph(
        data, lp.model, layout if perm is None else layout.take(perm),
        chunk_size=auto_chunk_size(data.n), fixed_rad=opts.fixed_rad,
    )  # fmt: skip
    keys = const.layout.keys
    for q, (value, sigma) in priors_rad.items():
        const.graph.add(
            gtsam.PriorFactorVector(
                keys[q], np.array([value]), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
            )
        )
    pg = opts.prior_gaussian
    if pg is not None:
        f = pg.factor_on([keys[lp.plan.names.index(n)] for n in pg.names])
        if f is not None:
            const.graph.add(f)
    return linearized_information(const, const.graph.linearize(_values(keys, x)))


def _answer_identifiability(
    lp: LabelledProblem,
    opts: SolveOptions,
    problem: Problem,
    st: Any,
    x: np.ndarray,
    cov: np.ndarray,
    FP: np.ndarray,
    P: np.ndarray,
    kept: np.ndarray,
    perm: np.ndarray | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """7. identifiability of the answer: the information at the solution (final noise level);
    the null test on the geometry at the solution, a strided subsample of the kept
    sightings (:data:`NULL_TEST_ROWS`). Returns the report and what it was made on besides the
    information (``geometry_rad``, ``noise``: :attr:`Solution.ident_inputs`)."""
    plan, data = lp.plan, problem.data
    stride = max(1, data.n // NULL_TEST_ROWS)
    sub = data.take(slice(None, None, stride))
    sub.active = sub.active * ~st.rejected[::stride]
    layout = _constant_layout(lp, problem, perm).take(slice(None, None, stride))
    sub_group = None if problem.group is None else problem.group[::stride]
    G = _geometry_information(
        sub, lp.model, x, opts.fixed_rad, layout=layout, bounds=_group_bounds(sub_group)
    )
    G = G * (int(kept.sum()) / max(sub.active.sum(), 1.0))
    noise = st.noise_for_advice(opts.robust)
    ident = staging.identify(
        FP,
        lp.model,
        x=x,
        cov=cov,
        weak_sigma_arcsec=opts.weak_sigma_arcsec,
        geometry=G + P,
        noise=noise,
        names=plan.names,
    )
    return ident, {"geometry_rad": (G + P).tolist(), "noise": noise}


def _session_summaries(
    lp: LabelledProblem, r: np.ndarray, kept: np.ndarray, rejected: np.ndarray
) -> list[dict[str, Any]]:
    """Per session: its sightings, those used, the rejected rows, its sky RMS (arcsec) and
    its instruments."""
    out: list[dict[str, Any]] = []
    for m, s in enumerate(lp.sessions):
        a, b = lp.plan.offsets[m], lp.plan.offsets[m + 1]
        k_m = kept[a:b]
        rr = r[a:b][k_m]
        out.append(
            {
                "session": m + 1,
                "path": s.path,
                "n_sightings": int(s.n),
                "n_used": int(k_m.sum()),
                "rejected_rows": [int(w) for w in s.row[rejected[a:b]]],
                "sky_rms_arcsec": (
                    math.sqrt(float(np.sum(rr**2)) / max(1, rr.shape[0])) / ARCSEC
                    if rr.size
                    else None
                ),
                "instruments": sorted({str(i) for i in plan_instruments(lp.plan, a, b)}),
            }
        )
    return out


WARM_START_MIN: int = 100_000
"""Runs of at least this many sightings start the solve from the same estimator's answer
on every k-th sighting (:data:`WARM_START_ROWS` of them; :func:`solve_problem`)."""
WARM_START_ROWS: int = 10_000


def _warm_rows(lp: LabelledProblem, stride: int) -> list[np.ndarray]:
    """Per session, the rows of the warm start's subsample: every ``stride``-th sighting of
    each group (session, instrument), so that every label is in it (the rows of two
    theodolites alternate in a file: every 20th row would be one theodolite's only)."""
    out = []
    for m, s in enumerate(lp.sessions):
        g = (
            None
            if lp.plan.group is None
            else lp.plan.group[lp.plan.offsets[m] : lp.plan.offsets[m + 1]]
        )
        if g is None or g.size == 0 or np.all(g == g[0]):
            out.append(np.arange(0, s.n, stride))
            continue
        order = np.argsort(g, kind="stable")
        gs = g[order]
        starts = np.r_[0, np.flatnonzero(gs[1:] != gs[:-1]) + 1]
        rank = np.arange(gs.size) - np.repeat(starts, np.diff(np.r_[starts, gs.size]))
        out.append(np.sort(order[rank % stride == 0]))
    return out


def _warm_start(lp: LabelledProblem, opts: SolveOptions, x: np.ndarray) -> np.ndarray | None:
    """Start values (keys) for a large problem: :func:`solve_problem` (the same plan rule,
    model, priors, kernel and fixed values; the labels as constants) on every k-th sighting
    of each group (:func:`_warm_rows`), ~``WARM_START_ROWS`` of them spread over the whole
    run; a walk's knots
    start at its label's value there. From there the full solve's first step is of the order
    of the subsample's sigmas, and Gauss-Newton's next one (quadratic convergence) far below
    its tolerance: on a 10^6-sighting star session the least-squares solve linearizes twice
    instead of three times and the robust stages need no second Huber pass
    (benchmarks/star_sessions.py). Only the start changes: the full solve's stopping rules are
    the same. None when the subsample gives no estimate (the full solve then starts from the
    given start values)."""
    stride = max(1, lp.n // WARM_START_ROWS)
    subs = [s.subset(idx) for s, idx in zip(lp.sessions, _warm_rows(lp, stride), strict=True)]
    plan = lp.plan
    try:
        sub_plan = (lp.replan or (lambda ss: Plan.single(lp.model, ss[0].n)))(subs)
        sub_lp = LabelledProblem(subs, lp.model, sub_plan, sub_plan.layout(), None, lp.replan)
        x0 = np.array(
            [x[plan.names.index(nm)] if nm in plan.names else 0.0 for nm in sub_plan.names]
        )
        sub_opts = dataclasses.replace(
            opts, x0=x0, chunk_size=None, progress=None, warm_start=False,
            weak_sigma_arcsec=WEAK_SIGMA_ARCSEC,
        )  # fmt: skip
        sub = solve_problem(sub_lp, sub_opts)
    except (EstimationError, InputError):
        return None
    if not np.all(np.isfinite(sub.x)):
        return None
    xw = np.array(x, dtype=float)
    for q, nm in enumerate(plan.names):
        if nm in sub_plan.names:
            xw[q] = sub.x[sub_plan.names.index(nm)]
    for q, (pos, _) in (lp.walks or {}).get("knots", {}).items():
        xw[pos] = xw[q]
    return xw


# --------------------------------------------------------------------------------------------
# The estimator of one session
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
    ``"factor_graph"``): :func:`solve_problem` on the one-session problem
    (:meth:`LabelledProblem.single`).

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
    opts = SolveOptions(
        priors=priors, robust=robust, robust_k=robust_k, sigma_arcsec=sigma_arcsec,
        chunk_size=chunk_size, per_sighting=per_sighting, fixed=fixed,
        x0=_x0_vector(model, x0), max_iterations=max_iterations, progress=progress,
        refit=refit, weak_sigma_arcsec=weak_sigma_arcsec, trust_sigmas=trust_sigmas,
        prior_gaussian=prior_gaussian,
    )  # fmt: skip
    sol = solve_problem(LabelledProblem.single(session, model), opts)
    est = _estimate(sol, opts)
    if history_points > 0:
        est.history = _history(
            sol.problem, sol.x, history_points, sol.P, weak_sigma_arcsec, progress
        )
    est.final_model = FinalModel.of(sol.problem, session, sol.x, sol.x_initial, sol.r0)
    est.time_s = time.perf_counter() - t_start
    return est


def _estimate(sol: Solution, opts: SolveOptions) -> Estimate:
    """The :class:`inscal_fg.results.Estimate` of a one-session solution."""
    st, data, model = sol.st, sol.problem.data, sol.lp.model
    ident, x, cov, r = sol.ident, sol.x, sol.cov, sol.r
    determined = np.array([nm not in ident["undetermined"] for nm in model.params])
    rej_idx = np.flatnonzero(sol.rejected)
    noise_given = sol.noise_given
    info: dict[str, Any] = {
        "rms_before_arcsec": sol.rms_before,
        "errors": st.errors,
        "stages": st.stages,
        "n_sightings": data.n,
        "n_used": int(sol.kept.sum()),
        "dof": st.dof,
        "noise": "session sigmas" if noise_given else "estimated from the residuals",
        "sigma_sky_arcsec": None if noise_given else st.s0 * sol.sigma_nom / ARCSEC,
        "noise_level": st.noise_level,
        "weak_sigma_arcsec": float(opts.weak_sigma_arcsec),
        "robust": {
            "kernel": opts.robust,
            "k": st.robust["k"],
            "scale": st.robust["scale"],
            "reject_k": st.robust["reject_k"],
            "refit": bool(opts.refit and opts.robust != "none"),
        },
        "rejected": [
            {
                "row": int(data.row[i]),
                "daz_arcsec": float(r[i, 0] / ARCSEC),
                "del_arcsec": float(r[i, 1] / ARCSEC),
                "weight": float(sol.weights[i]),
            }
            for i in rej_idx
        ],
        "priors": {k: {"value": v, "sigma": s} for k, (v, s) in (opts.priors or {}).items()},
        **held_values(opts.fixed),
        "chunk_size": sol.chunk_size,
        "information_rad": sol.FP.tolist(),  # F + P at the answer, final noise level (rad^-2)
        "identifiability_inputs": sol.ident_inputs,  # to make it again (consider.apply)
        "warnings": list(st.warnings),
    }
    if sol.warm_info is not None:
        info["warm_start"] = sol.warm_info
    info.update(_derived_tilt(model, x, cov, determined))
    return Estimate(
        method="factor_graph",
        model=model,
        x=x,
        cov=cov,
        determined=determined,
        iterations=st.iterations,
        rms_arcsec=sol.rms,
        s0=st.s0,
        sky_rms_arcsec=sol.sky_rms,
        rejected_rows=[int(rw) for rw in data.row[rej_idx]],
        weights=sol.weights,
        identifiability=ident,
        info=info,
        weak_sigma_arcsec=float(opts.weak_sigma_arcsec),
    )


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
