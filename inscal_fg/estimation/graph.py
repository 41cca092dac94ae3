"""The factor graph's parts, below the staged estimator (:mod:`inscal_fg.staging`) and the
solves built on it (:func:`inscal_fg.factors.solve`, :mod:`inscal_fg.drift`,
:mod:`inscal_fg.joint`): the sightings' data (:class:`SightingData`), the layout of the unknowns
(:class:`ParamLayout`), the chunked sighting factors with their caches (:class:`BlockCache`,
:class:`ChunkCache`, :func:`make_chunk_factor`), the :class:`Problem` they make, the robust
kernels (:func:`kernel_weight_loss`), the optimizer (:func:`optimize`) and the residuals at an
answer (:func:`sighting_residuals`). The physics is :func:`inscal_fg.frames.residual_and_jacobian`;
:mod:`inscal_fg.factors` documents the whole solve and re-exports every name defined here.

Units: radians inside.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import gtsam
import numpy as np

from ..inputs.session import Session
from ..model import frames
from ..model.frames import ARCSEC, Model
from ..plumbing.errors import EstimationError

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


def random_walk_factors(
    keys: Sequence[int], t_s: np.ndarray, q: float
) -> list[gtsam.BetweenFactorVector]:
    """Between-factors of a scalar random walk: ``p_j+1 - p_j ~ N(0, q^2 (t_j+1 - t_j))``.

    ``keys``: the knot keys in time order (1-D Vector values); ``t_s``: their times (s);
    ``q``: the intensity (unit / sqrt(s)). The increments of a random walk over disjoint
    intervals are independent, so these factors are its exact prior given the first knot."""
    out = []
    for a, b, dt in zip(keys[:-1], keys[1:], np.diff(np.asarray(t_s, dtype=float)), strict=True):
        if not dt > 0.0:
            raise ValueError("knot times must increase")
        noise = gtsam.noiseModel.Isotropic.Sigma(1, float(q) * math.sqrt(dt))
        out.append(gtsam.BetweenFactorVector(a, b, np.zeros(1), noise))
    return out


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
    rate: np.ndarray | None = None  # (N, 3) attitude rates (rad/s) for latency, or None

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
            None if self.rate is None else self.rate[rows],
        )  # fmt: skip

    def take(self, index: np.ndarray | slice) -> SightingData:
        """The sightings selected by an index array or slice (copies: an index array's
        selection is one already, a slice's view is copied)."""
        fancy = not isinstance(index, slice)

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            if a is None:
                return None
            return np.asarray(a)[index] if fancy else np.array(a[index])

        return SightingData(**{f: pick(getattr(self, f)) for f in self.__dataclass_fields__})

    @classmethod
    def from_session(
        cls,
        session: Session,
        sigma_rad: float | None = None,
        *,
        model: Model | None = None,
        fixed: dict[str, float] | None = None,
    ) -> SightingData:
        """From a Session: its per-sighting sigmas if it has them, else ``sigma_rad`` on both
        components (the nominal noise, ``NOMINAL_SIGMA_ARCSEC`` if None). With a ``model``
        (and its held values ``fixed``), the attitude rates only when it estimates or holds a
        ``latency`` (:meth:`Session.latency_rates`: 0.8 s at 10^6 sightings that a model
        without it does not pay; ``rate`` None); without, always."""
        n = session.n
        sig = session.sky_sigma_rad()
        if sig is None:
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
            rate=(
                session.attitude_rates() if model is None else session.latency_rates(model, fixed)
            ),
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

    def take(self, index: np.ndarray | slice) -> ParamLayout:
        """The layout of the sightings selected by ``index`` (as :meth:`SightingData.take`):
        the same keys, the per-sighting index and weight arrays sliced."""
        return ParamLayout(
            model=self.model,
            keys=list(self.keys),
            labels=list(self.labels),
            index=[ix if isinstance(ix, int | np.integer) else ix[index] for ix in self.index],
            weight=[
                w if isinstance(ix, int | np.integer) else np.asarray(w)[index]
                for ix, w in zip(self.index, self.weight, strict=True)
            ],
            prior_keys=[list(p) for p in self.prior_keys],
        )

    def chunk_map(self, start: int, stop: int) -> ChunkMap:
        """The keys sightings ``start:stop`` touch and their local parameter terms."""
        used: list[int] = []
        for ix in self.index:
            if isinstance(ix, int | np.integer):
                used.append(int(ix))
            elif _uniform(ix[start:stop]):
                used.append(int(ix[start, 0]))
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
                if sub_ix.shape[1] == 1 and _uniform(sub_ix) and _uniform(sub_w):
                    # every sighting of the chunk sees the same key with the same weight: a
                    # constant term (the chunk's model at one parameter vector)
                    terms.append([(pos[int(sub_ix[0, 0])], float(sub_w[0, 0]))])
                    continue
                lt = np.vectorize(pos.__getitem__, otypes=[int])(sub_ix)
                terms.append([(lt[:, s], sub_w[:, s]) for s in range(sub_ix.shape[1])])
        return ChunkMap(
            start=start,
            stop=stop,
            positions=local,
            keys=[self.keys[g] for g in local],
            terms=terms,
        )


def _uniform(a: np.ndarray) -> bool:
    """All entries of a non-empty array equal."""
    return a.size > 0 and bool(np.all(a == a.flat[0]))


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
                else:  # one slot per sighting: (i, slot_i) never repeats, no np.add.at
                    H[np.arange(n), :, slot] += w[:, None] * J[:, :, j]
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
    group: np.ndarray | None = field(default=None, repr=False)
    """Each sighting's group (a labelled problem's session and instrument:
    :attr:`inscal_fg.labels.Plan.group`) in the problem's order, or None (one group)."""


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
    try:
        graph, initial, opt, e0 = _lm_optimizer(problem, v0, max_iterations, stage, qr)
        iterations, errors, polish_first = _lm_iterations(
            graph, opt, keys, v0, e0, max_iterations, relative_tol, polish_step_rad, progress,
            stage, qr,
        )  # fmt: skip
        values = opt.values() if iterations > 0 else initial
        return _gauss_newton_polish(
            problem, graph, values, iterations, errors, polish_first,
            polish_step_rad=polish_step_rad, tol_rad=tol_rad, final_step_rad=final_step_rad,
            stage=stage, qr=qr,
        )  # fmt: skip
    except _CholeskyLost:
        return with_qr()


class _CholeskyLost(Exception):
    """GTSAM's Cholesky of the normal equations failed ("Indeterminant linear system" and the
    like) in a solve without QR: :func:`_optimize` runs the same solve again with QR."""


def _linear_solver_failed(stage: str, err: RuntimeError, qr: bool) -> Exception:
    """The exception for a GTSAM linear-solve failure: :class:`_CholeskyLost` (try QR) unless
    QR was already used, then the EstimationError that names the indeterminate system."""
    if not qr:
        return _CholeskyLost()
    return EstimationError(_indeterminant(stage, err))


def _lm_optimizer(
    problem: Problem, v0: np.ndarray, max_iterations: int, stage: str, qr: bool
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, gtsam.LevenbergMarquardtOptimizer, float]:
    """(graph with its gauge factors, start values, GTSAM's LM optimizer, cost at the start)
    for the solve from
    v0: no cost-based stopping rule of GTSAM's (:func:`_lm_iterations` decides), QR when
    ``qr``. Refuses a non-finite cost at the start (EstimationError naming the likely cause)."""
    graph = gtsam.NonlinearFactorGraph(full_row_graph(problem) if qr else problem.graph)
    for f in problem.gauge:
        graph.add(f)
    initial = _values(problem.layout.keys, v0)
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
    return graph, initial, opt, e0


def _lm_iterations(
    graph: gtsam.NonlinearFactorGraph,
    opt: gtsam.LevenbergMarquardtOptimizer,
    keys: Any,
    v0: np.ndarray,
    e0: float,
    max_iterations: int,
    relative_tol: float,
    polish_step_rad: float,
    progress: Callable[[str, int, int], None] | None,
    stage: str,
    qr: bool,
) -> tuple[int, list[float], tuple[Any, Any, float] | None]:
    """Levenberg-Marquardt iterations until a step moves no key by more than
    ``polish_step_rad``, the cost decrease is below ``relative_tol`` (or none), or the
    Gauss-Newton step from the current values is below ``polish_step_rad``. Returns
    (iterations, cost before and after each, the polish's first (linearization, step, size)
    when that look-ahead computed it). Raises EstimationError on a non-finite cost or no
    convergence in ``max_iterations``, :class:`_CholeskyLost` when Cholesky fails."""
    errors = [e0]
    polish_first = None
    v_prev = np.asarray(v0, dtype=float)
    iterations = 0
    for it in range(max_iterations):
        try:
            opt.iterate()
        except RuntimeError as err:  # GTSAM: "Indeterminant linear system" and the like
            raise _linear_solver_failed(stage, err, qr) from None
        e = opt.error()
        if not math.isfinite(e):
            raise EstimationError(f"{stage}: the cost became non-finite in iteration {it + 1}")
        decrease = errors[-1] - e
        if decrease <= 0.0:  # LM could not lower the cost with any damping
            return iterations, errors, polish_first
        v = _read(opt.values(), keys)
        iterations += 1
        errors.append(e)
        step = float(np.max(np.abs(v - v_prev))) if v.size else 0.0
        v_prev = v
        if progress is not None:
            progress(stage, iterations, max_iterations)
        if step <= polish_step_rad or decrease <= relative_tol * max(errors[-2], 1e-300):
            return iterations, errors, polish_first
        # the Gauss-Newton step from here (the Jacobian is already evaluated: eager): once it
        # is below polish_step_rad, LM is done. Without this look-ahead LM would take one more
        # step whose cost decrease is below the cost's rounding near the minimum, rejecting it
        # and raising its damping several times (each time a pass of frames) before it stops
        ahead = _gauss_newton_step(graph, opt.values(), keys, qr)
        if ahead is not None and ahead[2] <= polish_step_rad:
            return iterations, errors, ahead
    raise EstimationError(
        f"{stage}: Levenberg-Marquardt did not converge in {max_iterations} iterations "
        f"(cost {errors[0]:.6g} -> {errors[-1]:.6g}); check the session for gross errors "
        "or raise max_iterations"
    )


def _gauss_newton_polish(
    problem: Problem,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    iterations: int,
    errors: list[float],
    polish_first: tuple[Any, Any, float] | None,
    *,
    polish_step_rad: float,
    tol_rad: float,
    final_step_rad: float,
    stage: str,
    qr: bool,
) -> tuple[np.ndarray, int, list[float], gtsam.GaussianFactorGraph]:
    """Up to 5 Gauss-Newton steps after LM (:func:`optimize`'s docstring): stop when the step
    is below ``tol_rad``, or after a step below ``final_step_rad`` (quadratic convergence);
    a step above ``polish_step_rad`` ends the polish (an error if LM took no step at all).
    ``errors`` is extended with the cost after each step. Returns :func:`optimize`'s tuple."""
    keys = problem.layout.keys
    lin = None
    for _ in range(5):  # Gauss-Newton polish
        if polish_first is not None:
            lin, delta, gn = polish_first
            polish_first = None
        else:
            lin, delta, gn = _polish_step(graph, values, keys, stage, qr)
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


def _polish_step(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: Any, stage: str, qr: bool
) -> tuple[gtsam.GaussianFactorGraph, gtsam.VectorValues, float]:
    """(linearization at values, its Gauss-Newton step, the step's largest key move in rad);
    :class:`_CholeskyLost` or EstimationError when the linear solve fails."""
    lin = graph.linearize(values)
    try:
        delta = lin.optimize() if not qr else _optimize_qr(lin, keys)
    except RuntimeError as err:
        raise _linear_solver_failed(stage, err, qr) from None
    gn = max((abs(float(delta.at(key)[0])) for key in keys), default=0.0)
    return lin, delta, gn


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
