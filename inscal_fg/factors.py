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
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import gtsam
import numpy as np

from . import frames
from .errors import EstimationError, InputError
from .frames import ARCSEC, Model
from .identifiability import (
    WEAK_SIGMA_ARCSEC,
    analyze,
    geometry_sigma,
    information_from_jacobian,
)
from .priors import check_priors, parse_prior  # noqa: F401  (parse_prior: public here too)
from .results import Estimate, held_values
from .session import Session

ROBUST_KERNELS: tuple[str, ...] = ("huber", "cauchy", "tukey", "none")
DEFAULT_ROBUST_K: dict[str, float] = {"huber": 2.0, "cauchy": 3.0, "tukey": 5.0}
"""Kernel thresholds in units of the robust per-component noise sigma, applied to a sighting's
2-D Mahalanobis norm (for Gaussian noise that norm is Rayleigh distributed: P(s > 2) = 13.5 %)."""
REJECT_K: float = 5.0
"""A sighting whose 2-D norm exceeds REJECT_K robust sigmas is rejected (Gaussian false-reject
rate exp(-12.5) = 4e-6 per sighting)."""
RAYLEIGH_MEDIAN: float = math.sqrt(2.0 * math.log(2.0))
"""median(s) / sigma of the norm of a 2-D Gaussian: the MAD-style robust scale divisor."""
NOMINAL_SIGMA_ARCSEC: float = 1.0
"""Whitening sigma when the session gives none and the caller gives no ``sigma_arcsec``."""


def param_key(j: int) -> int:
    """GTSAM key of the constant parameter number j (model order): ``p{j}``."""
    return gtsam.symbol("p", j)


# --------------------------------------------------------------------------------------------
# Robust kernels, vectorized (the same functions as gtsam.noiseModel.mEstimator, tested so)
# --------------------------------------------------------------------------------------------
def kernel_weight_loss(kind: str, u: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Weight ``w(u) = rho'(u)/u`` and loss ``rho(u)`` of a robust kernel at ``u >= 0``.

    huber: ``rho = u^2/2`` (u <= k), ``k u - k^2/2``; cauchy: ``k^2/2 log(1 + (u/k)^2)``;
    tukey: ``k^2/6 (1 - (1 - (u/k)^2)^3)`` (u <= k), ``k^2/6``; none: ``u^2/2``, w = 1.
    Identical to GTSAM's ``mEstimator.<Kind>.Create(k).weight/loss``.
    """
    u = np.abs(np.asarray(u, dtype=float))
    if kind == "none":
        return np.ones_like(u), 0.5 * u * u
    if kind == "huber":
        inside = u <= k
        w = np.where(inside, 1.0, k / np.where(inside, 1.0, u))
        return w, np.where(inside, 0.5 * u * u, k * u - 0.5 * k * k)
    if kind == "cauchy":
        q = (u / k) ** 2
        return 1.0 / (1.0 + q), 0.5 * k * k * np.log1p(q)
    if kind == "tukey":
        q = np.minimum((u / k) ** 2, 1.0)
        return (1.0 - q) ** 2, k * k / 6.0 * (1.0 - (1.0 - q) ** 3)
    raise ValueError(f"unknown robust kernel {kind!r}; use one of {', '.join(ROBUST_KERNELS)}")


@dataclass
class RobustState:
    """The kernel the sighting factors apply now (shared, mutable between solves).

    ``kind`` in ROBUST_KERNELS; ``k`` threshold in units of ``scale``; ``scale`` the robust
    per-component noise level in whitened units (1 when the sigmas are right)."""

    kind: str = "none"
    k: float = 1.0
    scale: float = 1.0


# --------------------------------------------------------------------------------------------
# Data and parameter layout
# --------------------------------------------------------------------------------------------
@dataclass
class SightingData:
    """The arrays the factors read (rad), plus the whitening sigmas and an active mask.

    ``sky_sigma`` (N, 2): sigma of the two sky residual components (azimuth already times
    cos(el)). ``active`` (N,) float, 1 or 0: a 0 removes the sighting from the cost (rejected)
    without rebuilding the graph. Both may be changed between solves.
    """

    obs_az: np.ndarray
    obs_el: np.ndarray
    ref_az: np.ndarray
    ref_el: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    sky_sigma: np.ndarray
    active: np.ndarray
    t_s: np.ndarray
    row: np.ndarray

    @property
    def n(self) -> int:
        return int(self.obs_az.shape[0])

    def residual_and_jacobian(
        self,
        x: np.ndarray,
        model: Model,
        fixed_rad: dict[str, float] | None,
        jacobian: bool,
        rows: slice = slice(None),
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """frames' unwhitened sky residual (n, 2) and Jacobian (n, 2, k) of ``rows``."""
        return frames.residual_and_jacobian(
            self.obs_az[rows], self.obs_el[rows], self.ref_az[rows], self.ref_el[rows],
            self.roll[rows], self.pitch[rows], self.heading[rows], x, model, fixed_rad, jacobian,
        )  # fmt: skip

    def take(self, index: np.ndarray | slice) -> SightingData:
        """The sightings selected by an index array or slice (copies)."""
        return SightingData(
            **{f: np.array(getattr(self, f)[index]) for f in self.__dataclass_fields__}
        )

    @classmethod
    def from_session(cls, session: Session, sigma_rad: float | None = None) -> SightingData:
        """From a Session: its per-sighting sigmas if it has them, else ``sigma_rad`` on both
        components (the nominal noise, ``NOMINAL_SIGMA_ARCSEC`` if None)."""
        n = session.n
        if session.sigma_az is not None and session.sigma_el is not None:
            sig = np.stack(
                [np.asarray(session.sigma_az) * np.cos(session.theo_el), session.sigma_el], -1
            )
        else:
            s = NOMINAL_SIGMA_ARCSEC * ARCSEC if sigma_rad is None else sigma_rad
            sig = np.full((n, 2), float(s))
        return cls(
            obs_az=np.asarray(session.theo_az, dtype=float),
            obs_el=np.asarray(session.theo_el, dtype=float),
            ref_az=np.asarray(session.ref_az, dtype=float),
            ref_el=np.asarray(session.ref_el, dtype=float),
            roll=np.asarray(session.roll, dtype=float),
            pitch=np.asarray(session.pitch, dtype=float),
            heading=np.asarray(session.heading, dtype=float),
            sky_sigma=sig.astype(float),
            active=np.ones(n),
            t_s=np.asarray(session.t_s, dtype=float),
            row=np.asarray(session.row),
        )


@dataclass
class ParamLayout:
    """How the estimated parameters of every sighting are built from GTSAM key values.

    All keys hold 1-D ``Vector`` values (rad). For parameter j (``model.params`` order) of
    sighting i: ``x[i, j] = sum_s weight[j][i, s] * value(keys[index[j][i, s]])``.
    ``index[j]`` is an ``int`` (a constant parameter: that key for every sighting, weight 1) or an
    (N, m) int array with ``weight[j]`` an (N, m) float array (e.g. m = 2 for linear
    interpolation between two knot keys, m = 1 for the knot of the sighting's interval).
    ``prior_keys[j]`` lists the key positions a user prior on parameter j is put on (for a random
    walk: its first knot). ``labels`` name each key for reports.

    To add a random-walk parameter: append its knot keys, set ``index[j]``/``weight[j]`` to the
    knot positions and interpolation weights of every sighting, and add between-factors between
    consecutive knots to the graph (``build_graph(..., extra_factors=...)``).
    """

    model: Model
    keys: list[int]
    labels: list[str]
    index: list[int | np.ndarray]
    weight: list[float | np.ndarray]
    prior_keys: list[list[int]]

    @classmethod
    def constant(cls, model: Model) -> ParamLayout:
        """Every parameter constant over the session: key ``p{j}`` for parameter j."""
        k = model.k
        return cls(
            model=model,
            keys=[param_key(j) for j in range(k)],
            labels=list(model.params),
            index=list(range(k)),
            weight=[1.0] * k,
            prior_keys=[[j] for j in range(k)],
        )

    @property
    def is_constant(self) -> bool:
        return all(isinstance(ix, int | np.integer) for ix in self.index)

    def chunk_map(self, start: int, stop: int) -> ChunkMap:
        """The keys sightings ``start:stop`` touch and their local parameter terms."""
        used: list[int] = []
        for ix in self.index:
            if isinstance(ix, int | np.integer):
                used.append(int(ix))
            else:
                used.extend(np.unique(ix[start:stop]).tolist())
        local = sorted(set(used))
        pos = {g: q for q, g in enumerate(local)}
        terms: list[list[tuple[Any, Any]]] = []
        for ix, w in zip(self.index, self.weight, strict=True):
            if isinstance(ix, int | np.integer):
                terms.append([(pos[int(ix)], float(w))])
            else:
                sub_ix = ix[start:stop]
                sub_w = np.asarray(w)[start:stop]
                lt = np.vectorize(pos.__getitem__, otypes=[int])(sub_ix)
                terms.append([(lt[:, s], sub_w[:, s]) for s in range(sub_ix.shape[1])])
        return ChunkMap(
            start=start,
            stop=stop,
            positions=local,
            keys=[self.keys[g] for g in local],
            terms=terms,
        )


@dataclass
class ChunkMap:
    """Local view of a :class:`ParamLayout` for sightings ``start:stop``: ``keys`` (q local
    keys), ``terms[j]`` = list of (local slot, weight), each an int/float or an (n,) array."""

    start: int
    stop: int
    positions: list[int]
    keys: list[int]
    terms: list[list[tuple[Any, Any]]]

    @property
    def constant(self) -> bool:
        return all(len(t) == 1 and isinstance(t[0][0], int) for t in self.terms)

    @property
    def identity(self) -> bool:
        """Parameter j is local key j with weight 1 (the constant layout)."""
        return len(self.terms) == len(self.keys) and all(
            len(t) == 1 and isinstance(t[0][0], int) and t[0][0] == j and t[0][1] == 1.0
            for j, t in enumerate(self.terms)
        )

    def params(self, v: np.ndarray) -> np.ndarray:
        """Parameter values (k,) (all constant) or (n, k) from the local key values v (q,)."""
        if self.constant:
            return np.array([v[t[0][0]] * t[0][1] for t in self.terms])
        n = self.stop - self.start
        x = np.zeros((n, len(self.terms)))
        for j, tj in enumerate(self.terms):
            for slot, w in tj:
                x[:, j] += w * v[slot]
        return x

    def key_jacobian(self, J: np.ndarray) -> np.ndarray:
        """d r / d (local key values) (n, 2, q) from d r / d params J (n, 2, k)."""
        n = J.shape[0]
        H = np.zeros((n, 2, len(self.keys)))
        for j, tj in enumerate(self.terms):
            for slot, w in tj:
                if isinstance(slot, int):
                    H[:, :, slot] += w * J[:, :, j]
                else:
                    np.add.at(H, (np.arange(n), slice(None), slot), (w[:, None] * J[:, :, j]))
        return H


def _model_block(
    data: SightingData,
    model: Model,
    fixed_rad: dict[str, float] | None,
    cmap: ChunkMap,
    values: gtsam.Values,
    want_j: bool,
) -> tuple[np.ndarray, np.ndarray | None]:
    """frames' sky residual (n, 2) and Jacobian (n, 2, k) of sightings ``cmap.start:stop`` at
    the key values in ``values``."""
    a, b = cmap.start, cmap.stop
    v = np.array([values.atVector(key)[0] for key in cmap.keys])
    return data.residual_and_jacobian(cmap.params(v), model, fixed_rad, want_j, slice(a, b))


class BlockCache:
    """The model evaluated for blocks of sightings at once, for one-factor-per-sighting graphs.

    GTSAM evaluates the factors of a graph one after the other at the same values; the first
    sighting factor of a block computes frames' residual and Jacobian for the whole block
    (vectorized) and the others read their row, so the one-factor-per-sighting form pays
    GTSAM's per-factor cost but not numpy's per-call overhead. Entries are keyed by the block's
    exact key values (and whether the Jacobian is there); only the geometry of ``data``, which
    never changes, is cached: whitening, weights and the active mask are applied by each
    factor at call time.
    """

    def __init__(
        self,
        data: SightingData,
        model: Model,
        layout: ParamLayout,
        fixed_rad: dict[str, float] | None,
        block: int = 1000,
    ) -> None:
        self.data, self.model, self.layout, self.fixed_rad = data, model, layout, fixed_rad
        self.block = int(block)
        self.maps: dict[int, ChunkMap] = {}
        self.entries: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}

    def rows(
        self, start: int, stop: int, values: gtsam.Values, want_j: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Residual and Jacobian rows ``start:stop`` (inside one block) at ``values``."""
        blk = start // self.block
        cm = self.maps.get(blk)
        if cm is None:
            a = blk * self.block
            cm = self.maps[blk] = self.layout.chunk_map(a, min(a + self.block, self.data.n))
        v = np.array([values.atVector(key)[0] for key in cm.keys])
        ent = self.entries.get(blk)
        if ent is None or not np.array_equal(ent[0], v) or (want_j and ent[2] is None):
            r, J = _model_block(self.data, self.model, self.fixed_rad, cm, values, want_j)
            ent = self.entries[blk] = (v, r, J)
        i, j = start - cm.start, stop - cm.start
        return ent[1][i:j], (ent[2][i:j] if want_j else None)


class Evaluation:
    """How the chunk factors of one graph evaluate the model (shared by them, set by
    :func:`optimize`): ``eager`` -- an error-only call at new key values also computes the
    Jacobian and keeps it, because a linearization at those values is about to follow
    (Levenberg-Marquardt asks for the cost at a trial point and, when the step is accepted,
    linearizes there next). ``model_calls`` / ``jacobian_calls`` count the chunk evaluations of
    frames (all, and those with the Jacobian: for tests and benchmarks)."""

    __slots__ = ("eager", "model_calls", "jacobian_calls")

    def __init__(self) -> None:
        self.eager = False
        self.model_calls = 0
        self.jacobian_calls = 0


class ChunkCache:
    """The last model evaluation of one chunk factor: frames' unwhitened sky residual ``r``
    (n, 2) and Jacobian ``J`` (n, 2, k) (or None) of its sightings at local key values ``v``.

    GTSAM asks a factor for its error and then for its linearization at the same values
    (Levenberg-Marquardt's trial point, then its next iteration), and the staged estimator asks
    for the residuals at the answer; one evaluation serves them all. An entry is used only when
    the key values are bitwise equal and the geometry arrays of the data are the very objects
    it was computed from (the model and fixed values are bound to the factor); whitening,
    robust weights and the active mask are applied at every call (they change between stages),
    so the cache never holds anything but the deterministic model output at ``v``."""

    __slots__ = ("v", "r", "J", "geometry", "evaluation")

    GEOMETRY = ("obs_az", "obs_el", "ref_az", "ref_el", "roll", "pitch", "heading")

    def __init__(self, evaluation: Evaluation | None = None) -> None:
        self.v: np.ndarray | None = None
        self.r: np.ndarray | None = None
        self.J: np.ndarray | None = None
        self.geometry: tuple = ()
        self.evaluation = evaluation if evaluation is not None else Evaluation()

    def _geometry_of(self, data: SightingData) -> tuple:
        return tuple(getattr(data, f) for f in self.GEOMETRY)

    def lookup(
        self, data: SightingData, v: np.ndarray, want_j: bool
    ) -> tuple[np.ndarray, np.ndarray | None] | None:
        """(r, J) at exactly ``v`` (J None unless ``want_j``), or None when not held."""
        if self.v is None or (want_j and self.J is None):
            return None
        if self.v.shape != v.shape or not np.array_equal(self.v, v):
            return None
        geo = self._geometry_of(data)
        if len(geo) != len(self.geometry) or any(
            a is not b for a, b in zip(geo, self.geometry, strict=True)
        ):
            return None
        return self.r, (self.J if want_j else None)

    def evaluate(
        self,
        data: SightingData,
        model: Model,
        fixed_rad: dict[str, float] | None,
        cmap: ChunkMap,
        v: np.ndarray,
        want_j: bool,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """frames' (r, J) of the chunk at key values ``v``: from the cache when held, else
        evaluated (with the Jacobian when asked or when the evaluation is ``eager``) and kept."""
        hit = self.lookup(data, v, want_j)
        if hit is not None:
            return hit
        with_j = want_j or self.evaluation.eager
        r, J = data.residual_and_jacobian(
            cmap.params(v), model, fixed_rad, with_j, slice(cmap.start, cmap.stop)
        )
        self.evaluation.model_calls += 1
        self.evaluation.jacobian_calls += int(with_j)
        self.v, self.r, self.J = v.copy(), r, J
        self.geometry = self._geometry_of(data)
        return r, (J if want_j else None)

    def extrapolate(self, data: SightingData, cmap: ChunkMap, v: np.ndarray) -> bool:
        """Move the entry to key values ``v`` along its Jacobian: ``r(v) = r + J (p(v) - p)``
        (p the chunk's parameter values, :meth:`ChunkMap.params`), keeping ``J``. For the
        optimizer's last step only (:func:`optimize`: a step below ``final_step_rad``, 1e-4
        arcsec, so the neglected second-order term is below ~(5e-10 rad)^2, 1e-19 rad, far
        below frames' own rounding of a residual, a few 1e-16 rad from angles of order 1 rad in
        double precision; tests/test_model_cache.py holds it to 1e-14 rad). Returns
        False (nothing changed) when the entry has no Jacobian or other geometry."""
        if self.v is None or self.J is None or self.v.shape != v.shape:
            return False
        geo = self._geometry_of(data)
        if len(geo) != len(self.geometry) or any(
            a is not b for a, b in zip(geo, self.geometry, strict=True)
        ):
            return False
        dp = cmap.params(v) - cmap.params(self.v)
        if dp.ndim == 1:  # one gemv over the (2n, k) rows (a 3-D matmul is ~6x slower)
            k = self.J.shape[2]
            r = self.r + (self.J.reshape(-1, k) @ dp).reshape(self.r.shape)
        else:
            r = self.r + np.einsum("nik,nk->ni", self.J, dp)
        self.v, self.r = np.array(v, dtype=float), r
        return True

    def clear(self) -> None:
        self.v = self.r = self.J = None
        self.geometry = ()


def extrapolate_chunks(problem: Problem, values: gtsam.Values) -> bool:
    """Every chunk cache of ``problem`` moved to ``values`` along its Jacobian
    (:meth:`ChunkCache.extrapolate`); False, with nothing changed, unless all can be."""
    if not problem.chunks or any(cc is None for _, cc in problem.chunks):
        return False
    d = problem.data
    entries = [(cm, cc, _read(values, cm.keys)) for cm, cc in problem.chunks]
    if any(cc.J is None or cc.v is None or cc.v.shape != v.shape for cm, cc, v in entries):
        return False
    for cm, cc, v in entries:
        if not cc.extrapolate(d, cm, v):  # geometry replaced under the solve: evaluate anew
            for _cm2, cc2 in problem.chunks:
                cc2.clear()
            return False
    return True


def chunk_error(
    data: SightingData,
    model: Model,
    fixed_rad: dict[str, float] | None,
    cmap: ChunkMap,
    robust: RobustState,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[np.ndarray] | None,
    *,
    cache: BlockCache | None = None,
    chunk_cache: ChunkCache | None = None,
    condense: bool = False,
) -> np.ndarray:
    """Error callback of a block of sightings (bind everything but ``this, values, H`` with
    ``functools.partial``).

    Returns the whitened sky residuals (2n,), robustly reweighted per sighting; fills ``H[q]``
    (2n, 1) with the Jacobian w.r.t. each local key when asked. With a ``cache`` the model rows
    come from its block evaluation (one-factor-per-sighting graphs); with a ``chunk_cache``
    from the chunk's last evaluation when that was at the same key values (:class:`ChunkCache`).
    ``condense``: the factor has q + 1 rows instead of 2n (:func:`condensed_rows`): the same
    cost, and a linearization with the same normal equations.
    """
    a, b = cmap.start, cmap.stop
    want_j = H is not None
    if cache is not None:
        r, J = cache.rows(a, b, values, want_j)
    elif chunk_cache is not None:
        v = np.array([values.atVector(key)[0] for key in cmap.keys])
        r, J = chunk_cache.evaluate(data, model, fixed_rad, cmap, v, want_j)
    else:
        r, J = _model_block(data, model, fixed_rad, cmap, values, want_j)
    sig = data.sky_sigma[a:b]
    act = data.active[a:b]
    if robust.kind != "none":
        e = r / sig  # whitened sky residual (n, 2)
        s = np.hypot(e[:, 0], e[:, 1])  # 2-D Mahalanobis norm of each sighting
        w, rho = kernel_weight_loss(robust.kind, s / robust.scale, robust.k)
        if want_j:
            f = np.sqrt(w) * act  # linearization: sqrt(w) on both rows (IRLS)
        else:  # cost: |e'|^2 = 2 scale^2 rho(s / scale)
            f = np.where(s > 0, np.sqrt(2.0 * rho) * robust.scale / np.where(s > 0, s, 1.0), 1.0)
            f = f * act
    else:
        f = act
    if want_j:  # one weight per row (whitening times robust weight) for e and J
        wt = f[:, None] / sig
        e = r * wt
        Jw = J * wt[:, :, None]
    else:
        e = r / sig
        e *= f[:, None]
    if want_j:
        if cmap.identity:  # constant layout: the keys are the parameters (H = J, exactly)
            Hk = Jw.reshape(2 * (b - a), len(cmap.keys))
        else:
            Hk = cmap.key_jacobian(Jw).reshape(2 * (b - a), len(cmap.keys))
        q_keys = len(cmap.keys)
        if condense:
            R = condensed_rows(Hk, e.reshape(-1))
            for q in range(q_keys):
                H[q] = np.ascontiguousarray(R[:, q : q + 1])
            return np.ascontiguousarray(R[:, q_keys])
        for q in range(q_keys):
            H[q] = np.ascontiguousarray(Hk[:, q : q + 1])
    if condense:  # the cost only: any vector of the same norm
        out = np.zeros(len(cmap.keys) + 1)
        out[-1] = math.sqrt(float(np.dot(e.reshape(-1), e.reshape(-1))))
        return out
    return e.reshape(-1)


def condensed_rows(A: np.ndarray, e: np.ndarray) -> np.ndarray:
    """A (q + 1, q + 1) matrix ``R`` with ``R^T R = M^T M`` for ``M = [A | e]`` (A (m, q) the
    whitened Jacobian of a chunk, e (m,) its whitened error): the linear factor
    ``|R[:, :q] d + R[:, q]|^2`` equals ``|A d + e|^2`` for every step d, so GTSAM's normal
    equations, their right-hand side and the linear cost are those of the 2n rows, from q + 1.
    (GTSAM's Cholesky solvers form the same normal equations from the full rows; the QR
    fallback of :func:`optimize` uses the full rows.) From the eigen-decomposition of the Gram
    matrix scaled to unit diagonal: its Cholesky factor (backward stable: ``R^T R`` is the
    scaled Gram matrix to rounding, whatever its condition), or, when Cholesky meets a pivot
    that is not positive (rank-deficient chunks, e.g. droll and tilt_stbd, where rounding
    makes a zero eigenvalue negative), from its eigen-decomposition with negative rounding
    eigenvalues clipped to 0."""
    q = A.shape[1]
    G = np.empty((q + 1, q + 1))
    G[:q, :q] = A.T @ A
    G[:q, q] = G[q, :q] = A.T @ e
    G[q, q] = float(e @ e)
    d = np.sqrt(np.diag(G))
    d = np.where(d > 0, d, 1.0)
    Gs = G / np.outer(d, d)
    try:
        return np.linalg.cholesky(Gs).T * d[None, :]
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(Gs)
        return (np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T) * d[None, :]


def make_chunk_factor(
    data: SightingData,
    model: Model,
    layout: ParamLayout,
    start: int,
    stop: int,
    robust: RobustState,
    fixed_rad: dict[str, float] | None = None,
    cache: BlockCache | None = None,
    chunk_cache: ChunkCache | None = None,
    cmap: ChunkMap | None = None,
    condense: bool = False,
) -> gtsam.CustomFactor:
    """One CustomFactor over sightings ``start:stop`` (unit noise model: whitening and robust
    weighting happen inside :func:`chunk_error`); ``cache``: see :class:`BlockCache` (the
    sightings must lie in one of its blocks); ``chunk_cache``: see :class:`ChunkCache` (one per
    factor); ``condense``: q + 1 rows for q keys instead of 2n (:func:`condensed_rows`; only
    when that is fewer)."""
    cmap = cmap if cmap is not None else layout.chunk_map(start, stop)
    condense = bool(condense) and len(cmap.keys) + 1 < 2 * (stop - start)
    rows = len(cmap.keys) + 1 if condense else 2 * (stop - start)
    noise = gtsam.noiseModel.Unit.Create(rows)
    return gtsam.CustomFactor(
        noise,
        cmap.keys,
        partial(
            chunk_error,
            data,
            model,
            fixed_rad,
            cmap,
            robust,
            cache=cache,
            chunk_cache=chunk_cache,
            condense=condense,
        ),  # fmt: skip
    )


@dataclass
class Problem:
    """A built graph and everything needed to solve and re-solve it.

    ``graph`` holds only the sighting factors, user priors and ``extra_factors``; the gauge priors
    live in ``gauge`` and are added by :func:`optimize`.
    """

    data: SightingData
    model: Model
    layout: ParamLayout
    graph: gtsam.NonlinearFactorGraph
    robust: RobustState
    fixed_rad: dict[str, float] | None
    priors_rad: dict[str, tuple[float, float]]
    gauge: list[gtsam.NonlinearFactor] = field(default_factory=list)
    residual_cache: tuple | None = field(default=None, repr=False)
    """The last :func:`sighting_residuals` (its key and value): the staged estimator asks for
    the residuals at the same answer several times (noise level, outlier count, report)."""
    chunks: list[tuple[ChunkMap, ChunkCache | None]] = field(default_factory=list, repr=False)
    """The chunk factors' maps and model caches (None: not cached), in sighting order (empty:
    one factor per sighting, or a graph built elsewhere)."""
    evaluation: Evaluation = field(default_factory=Evaluation, repr=False)
    """The chunk factors' shared evaluation policy and counters (:class:`Evaluation`)."""
    condensed: bool = False
    """The chunk factors (the first ``len(chunks)`` factors of ``graph``) are condensed
    (:func:`condensed_rows`); :func:`full_row_graph` gives the full-row form."""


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


def full_row_graph(problem: Problem) -> gtsam.NonlinearFactorGraph:
    """``problem.graph`` with its chunk factors in full-row form (2n rows each, sharing their
    model caches): what the QR solvers need (QR of the rows keeps the condition number of the
    Jacobian; the condensed rows carry that of the normal equations). The graph itself when it
    is not condensed."""
    if not problem.condensed:
        return problem.graph
    out = gtsam.NonlinearFactorGraph()
    for cm, cc in problem.chunks:
        out.add(
            make_chunk_factor(
                problem.data,
                problem.model,
                problem.layout,
                cm.start,
                cm.stop,
                problem.robust,
                problem.fixed_rad,
                None,
                cc,
                cm,
                condense=False,
            )  # fmt: skip
        )
    for i in range(len(problem.chunks), problem.graph.size()):
        out.add(problem.graph.at(i))
    return out


# --------------------------------------------------------------------------------------------
# Solving
# --------------------------------------------------------------------------------------------
def _values(keys: Sequence[int], v: np.ndarray) -> gtsam.Values:
    vals = gtsam.Values()
    for key, val in zip(keys, v, strict=True):
        vals.insert(key, np.array([float(val)]))
    return vals


def _read(values: gtsam.Values, keys: Sequence[int]) -> np.ndarray:
    return np.array([values.atVector(key)[0] for key in keys])


def _indeterminant(stage: str, err: Exception) -> str:
    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return (
        f"{stage}: the linearized system cannot be solved ({first}); a combination of the "
        "parameters is not determined by these sightings: add a prior or more varied sightings"
    )


def _optimize_qr(lin: gtsam.GaussianFactorGraph, keys: list[int]) -> gtsam.VectorValues:
    """The Gauss-Newton step of ``lin`` (over ``keys``) by sequential QR elimination
    (``lin.optimize()`` uses Cholesky of the normal equations, whose condition number is the
    square of QR's), in COLAMD's fill-reducing order. Not in the layout's order: that puts the
    constants first, and eliminating them first joins every knot of a random walk into one
    dense block (20,000 knots: more than 100 s and gigabytes in one C++ call, which holds the
    GIL, so Ctrl-C went unheard; 1.2 s in COLAMD's order, the same step to 1e-14 rad)."""
    return lin.eliminateSequential(qr_ordering(lin, keys), gtsam.EliminateQR).optimize()


def qr_ordering(lin: gtsam.GaussianFactorGraph, keys: list[int]) -> gtsam.Ordering:
    """:func:`_optimize_qr`'s elimination order: COLAMD's, or ``keys`` as given when some key
    is in no factor of ``lin`` (COLAMD would leave it out)."""
    ordering = gtsam.Ordering.ColamdGaussianFactorGraph(lin)
    if ordering.size() != len(keys):
        ordering = gtsam.Ordering()
        for key in keys:
            ordering.push_back(key)
    return ordering


def _gauss_newton_step(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: Sequence[int], qr: bool
) -> tuple[gtsam.GaussianFactorGraph, gtsam.VectorValues, float] | None:
    """(linearization, Gauss-Newton step, its largest key change) at ``values``; None when the
    linear system cannot be solved or the step is not finite (the caller goes on as if it had
    not asked)."""
    lin = graph.linearize(values)
    try:
        delta = lin.optimize() if not qr else _optimize_qr(lin, list(keys))
    except RuntimeError:
        return None
    gn = max((abs(float(delta.at(key)[0])) for key in keys), default=0.0)
    return (lin, delta, gn) if math.isfinite(gn) else None


def optimize(
    problem: Problem,
    v0: np.ndarray,
    *,
    max_iterations: int = 100,
    relative_tol: float = 1e-12,
    polish_step_rad: float = 0.1 * ARCSEC,
    tol_rad: float = 1e-8 * ARCSEC,
    final_step_rad: float = 1e-4 * ARCSEC,
    progress: Callable[[str, int, int], None] | None = None,
    stage: str = "solve",
    qr: bool = False,
) -> tuple[np.ndarray, int, list[float]]:
    """Levenberg-Marquardt from key values v0 (rad, ``layout.keys`` order), then Gauss-Newton
    polish, with checks.

    LM runs until a step moves no key by more than ``polish_step_rad`` (or lowers the cost by
    less than ``relative_tol``, or cannot lower it at all); then up to 5 Gauss-Newton steps
    polish the answer until the step is below ``tol_rad`` (a step below ``final_step_rad`` is
    taken as the last one: Gauss-Newton converges quadratically there, so the step after it
    would be far below ``tol_rad``; the returned linearization is then that of the last step).
    Near the minimum the cost itself is only known to ~1e-12 relative, from the rounding of the
    residuals, so a cost-based LM test cannot confirm the last 1e-6 arcsec; the Gauss-Newton
    step, from J^T r, can.

    Raises EstimationError on a non-finite cost, when LM has not converged after
    ``max_iterations``, or when LM cannot lower the cost although the Gauss-Newton step is
    large. Zero iterations are returned only when v0 is already the optimum (the Gauss-Newton
    step from v0 is below ``tol_rad``). Returns (key values, iterations, cost after each
    iteration (the first the start), the linearized graph (``gtsam.GaussianFactorGraph``, gauge
    factors last) at the returned values).
    """
    ev = problem.evaluation
    eager = ev.eager
    ev.eager = True  # every cost GTSAM asks for is followed by a linearization there ...
    try:
        return _optimize(
            problem, v0, max_iterations=max_iterations, relative_tol=relative_tol,
            polish_step_rad=polish_step_rad, tol_rad=tol_rad, final_step_rad=final_step_rad,
            progress=progress, stage=stage, qr=qr,
        )  # fmt: skip
    finally:
        ev.eager = eager


def _optimize(
    problem: Problem,
    v0: np.ndarray,
    *,
    max_iterations: int,
    relative_tol: float,
    polish_step_rad: float,
    tol_rad: float,
    final_step_rad: float,
    progress: Callable[[str, int, int], None] | None,
    stage: str,
    qr: bool,
) -> tuple[np.ndarray, int, list[float], gtsam.GaussianFactorGraph]:
    """:func:`optimize`'s body (with ``problem.evaluation.eager`` set)."""

    def with_qr() -> tuple[np.ndarray, int, list[float], gtsam.GaussianFactorGraph]:
        """The same solve again with QR (Cholesky of the normal equations lost it)."""
        return optimize(
            problem, v0, max_iterations=max_iterations, relative_tol=relative_tol,
            polish_step_rad=polish_step_rad, tol_rad=tol_rad, final_step_rad=final_step_rad,
            progress=progress, stage=stage, qr=True,
        )  # fmt: skip

    keys = problem.layout.keys
    graph = gtsam.NonlinearFactorGraph(full_row_graph(problem) if qr else problem.graph)
    for f in problem.gauge:
        graph.add(f)
    initial = _values(keys, v0)
    params = gtsam.LevenbergMarquardtParams()
    if qr:  # QR of the whitened Jacobian: the square root of Cholesky's condition number
        params.setLinearSolverType("MULTIFRONTAL_QR")
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(0.0)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    e0 = opt.error()
    if not math.isfinite(e0):
        raise EstimationError(
            f"{stage}: the cost is not finite at the start values: a sighting has a non-finite "
            "residual or sigma (a reading at the zenith or a NaN in the input); remove it"
        )
    errors = [e0]
    polish_first = None  # the polish's first (linearization, step, size), when LM computed it
    v_prev = np.asarray(v0, dtype=float)
    iterations = 0
    converged = False
    for it in range(max_iterations):
        try:
            opt.iterate()
        except RuntimeError as err:  # GTSAM: "Indeterminant linear system" and the like
            if not qr:  # Cholesky of the normal equations lost it: again with QR
                return with_qr()
            raise EstimationError(_indeterminant(stage, err)) from None
        e = opt.error()
        if not math.isfinite(e):
            raise EstimationError(f"{stage}: the cost became non-finite in iteration {it + 1}")
        decrease = errors[-1] - e
        if decrease <= 0.0:  # LM could not lower the cost with any damping
            converged = True
            break
        v = _read(opt.values(), keys)
        iterations += 1
        errors.append(e)
        step = float(np.max(np.abs(v - v_prev))) if v.size else 0.0
        v_prev = v
        if progress is not None:
            progress(stage, iterations, max_iterations)
        if step <= polish_step_rad or decrease <= relative_tol * max(errors[-2], 1e-300):
            converged = True
            break
        # the Gauss-Newton step from here (the Jacobian is already evaluated: eager): once it
        # is below polish_step_rad, LM is done. Without this look-ahead LM would take one more
        # step whose cost decrease is below the cost's rounding near the minimum, rejecting it
        # and raising its damping several times (each time a pass of frames) before it stops
        ahead = _gauss_newton_step(graph, opt.values(), keys, qr)
        if ahead is not None and ahead[2] <= polish_step_rad:
            polish_first = ahead
            converged = True
            break
    if not converged:
        raise EstimationError(
            f"{stage}: Levenberg-Marquardt did not converge in {max_iterations} iterations "
            f"(cost {errors[0]:.6g} -> {errors[-1]:.6g}); check the session for gross errors "
            "or raise max_iterations"
        )
    values = opt.values() if iterations > 0 else initial
    lin = None
    for _ in range(5):  # Gauss-Newton polish
        if polish_first is not None:
            lin, delta, gn = polish_first
            polish_first = None
        else:
            lin = graph.linearize(values)
            try:
                delta = lin.optimize() if not qr else _optimize_qr(lin, keys)
            except RuntimeError as err:
                if not qr:
                    return with_qr()
                raise EstimationError(_indeterminant(stage, err)) from None
            gn = max((abs(float(delta.at(key)[0])) for key in keys), default=0.0)
        if not math.isfinite(gn):
            raise EstimationError(f"{stage}: the linearized system is singular or not finite")
        if gn > polish_step_rad:
            if iterations == 0:
                raise EstimationError(
                    f"{stage}: Levenberg-Marquardt could not lower the cost although a "
                    f"Gauss-Newton step of {gn / ARCSEC:.3g} arcsec remains; the problem is "
                    "ill-posed at the start values"
                )
            break
        if gn <= tol_rad:
            break
        values = values.retract(delta)
        iterations += 1
        # ... except the polish's last one (a step below final_step_rad ends the polish): its
        # residuals follow from the last evaluation along its Jacobian (exact to ~1e-19 rad,
        # ChunkCache.extrapolate) instead of another pass of frames
        if gn <= final_step_rad:
            extrapolate_chunks(problem, values)
        problem.evaluation.eager = gn > final_step_rad
        errors.append(graph.error(values))
        problem.evaluation.eager = True
        if not math.isfinite(errors[-1]):
            raise EstimationError(f"{stage}: the cost became non-finite in the polish")
        if gn <= final_step_rad:
            # quadratic convergence: the next step would be ~(gn / polish_step)^2 smaller, far
            # below tol; keep the linearization of this step (a relative change of J ~1e-11)
            break
        lin = None
    if lin is None:
        lin = graph.linearize(values)
    return _read(values, keys), iterations, errors, lin


def sighting_residuals(
    problem: Problem, v: np.ndarray, chunk_size: int = 20000, *, keep_jacobian: bool = False
) -> np.ndarray:
    """Unwhitened sky residuals (N, 2) rad at key values v (no robust weighting).

    The last result is kept on the problem: asked again at the same key values (and the same
    sightings, model and fixed values) it is returned without evaluating the model again (a
    copy, identical to a new evaluation: the model is deterministic). A graph with chunk caches
    (:func:`build_graph`) is evaluated through them, chunk by chunk: residuals the solve has
    just computed at ``v`` are not computed again, and ``keep_jacobian`` also evaluates (and
    keeps) the Jacobian for a linearization at ``v`` that follows (the solve's start)."""
    d = problem.data
    v = np.asarray(v, dtype=float)
    key = (
        v.tobytes(), chunk_size, id(d), id(d.obs_az), id(d.ref_az), d.n, id(problem.model),
        repr(problem.fixed_rad),
    )  # fmt: skip
    hit = problem.residual_cache
    if hit is not None and hit[0] == key:
        return hit[1].copy()
    out = np.empty((d.n, 2))
    if problem.chunks and all(cc is not None for _, cc in problem.chunks):
        ev = problem.evaluation
        eager, ev.eager = ev.eager, keep_jacobian
        try:
            for cm, cc in problem.chunks:
                out[cm.start : cm.stop], _ = cc.evaluate(
                    d, problem.model, problem.fixed_rad, cm, v[cm.positions], False
                )
        finally:
            ev.eager = eager
        problem.residual_cache = (key, out.copy())
        return out
    layout = problem.layout
    for a in range(0, d.n, chunk_size):
        b = min(a + chunk_size, d.n)
        cm = layout.chunk_map(a, b)
        x = cm.params(v[cm.positions])
        out[a:b], _ = d.residual_and_jacobian(
            x, problem.model, problem.fixed_rad, False, slice(a, b)
        )
    problem.residual_cache = (key, out.copy())
    return out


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
    from . import staging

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
