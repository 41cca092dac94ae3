"""Drifting biases: random-walk parameters as knot states, batch smoothing and an incremental mode.

The paper (section 2.1) names the gyros' random-walk drift as the error a long-running INS cannot
shed; its forward filter follows it with the past only. Here the drift is smoothed: every point
of the bias track is estimated from all the sightings.

Glossary (symbols of the docstrings and comments)::

    t_j     knot times, t_j = t0 + j knot_s, j = 0 .. M (t0 = the first sighting; t_M >= the last)
    p_j     value of a random-walk parameter at knot j (rad): key ``knot_key(r, j)``, a 1-D Vector
    q       random-walk intensity (rad / sqrt(s)); the user gives it in arcsec / sqrt(s)
    w       interpolation weight of a sighting at time t in [t_j, t_j+1]: w = (t - t_j) / knot_s
    a, b    Schuler pair of an INS level error: a sin(omega t) + b cos(omega t),
            omega = 2 pi / 84.4 min; keys ``schuler_key(s, False / True)``
    c       a constant parameter: key ``factors.param_key(j)``, as in the constant-bias solve

The time model of a parameter of the sighting at time t (a linear combination of key values,
expressed as a :class:`inscal_fg.factors.ParamLayout`, so the measurement factors are
factors.py's chunk factors over frames.py's exact model)::

    random walk:   p(t) = (1 - w) p_j + w p_j+1                    (+ a sin + b cos if asked)
    constant:      p(t) = c                                        (+ a sin + b cos if asked)
    between knots: p_j+1 - p_j ~ N(0, q^2 (t_j+1 - t_j))           (the walk's increments)

**Why linear interpolation between knots, not piecewise-constant.** A random walk (Brownian
motion) known at two knots has, in between, the conditional mean that is exactly the straight
line between them (the Brownian bridge); so with the between-factor of a random walk, linear
interpolation is the best estimate of the bias between knots given the knots, and it makes the
modelled track continuous. A piecewise-constant layout would put a step at every knot that the
between-factor does not model; its modelling error per interval is as large as the whole
increment q sqrt(knot_s). With interpolation the residual modelling error is the bridge's
spread, q sqrt(knot_s) / 2 at mid-interval (RMS q sqrt(knot_s / 6) over the interval); where it
is not small beside the knot sigmas those sigmas are optimistic, and the solve says so
(``info["warnings"]``, docs/drift.md).

Sightings are taken in time order and grouped in chunk factors of at most 4 knot intervals, so
the graph is a narrow band along the knot chain plus the few constant keys.

Estimators (:func:`solve_drift`):

* batch (``incremental=False``): the one solver of every run, ``factors.solve_problem``, on the
  session's labelled problem (``joint._labelled_problem`` with ``value_at="last"``: the walks'
  knots and the Schuler pairs are keys of the labelled layout, each walk's label its value at
  the last sighting), all knots jointly (Levenberg-Marquardt through ``factors.optimize``),
  with the sigma of every knot from ``gtsam.Marginals`` (one joint marginal per block of knots,
  read through this module's keys: :func:`_key_view`);
* incremental (``incremental=True``, :class:`IncrementalDrift`): sightings in time order, chunk
  by chunk, into ``gtsam.IncrementalFixedLagSmoother`` (docs/gtsam_notes.md: only new factors per
  update, the timestamps of the constant keys refreshed on every update so they never leave the
  window, relinearize threshold 1e-7 rad). Its current estimate after each chunk is in
  ``Estimate.history``; without a window its final estimate equals the batch solution.

Units: radians inside; the user-facing intensity is arcsec / sqrt(s), results in arcsec.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from ..inputs.session import Session
from ..inputs.stdio import resolve
from ..model.frames import ALL_PARAMS, ARCSEC, DEFAULT_PARAMS, Model, bridge_variance, is_param
from ..model.identifiability import WEAK_SIGMA_ARCSEC
from ..model.limits import (
    KNOT_S,
    PARAM_ARCSEC,
    check_knots,
    check_random_walk,
    check_range,
    check_walk_unknowns,
    check_weak_sigma,
)
from ..model.priors import check_priors, parse_prior
from ..plumbing.errors import EstimationError, InputError, name_values
from ..plumbing.guard import run
from ..plumbing.outputs import (
    atomic_write_text,
    check_paths,
    human_text_off,
    protect,
    stdout_taken,
    write_json,
)
from .factors import (
    DEFAULT_ROBUST_K,
    ParamLayout,
    Problem,
    RobustState,
    SightingData,
    Solution,
    SolveOptions,
    make_chunk_factor,
    param_key,
    sighting_residuals,
    solve_problem,
)
from .graph import random_walk_factors  # noqa: F401 (its public path here too)
from .joint import _labelled_problem
from .results import Estimate, held_values

SCHULER_PERIOD_S = 84.4 * 60.0
"""Schuler period 2 pi sqrt(R_earth / g) = 84.4 min (R = 6371 km, g = 9.81 m/s^2)."""

LEVEL_ERROR_PARAMS: dict[str, tuple[str, ...]] = {
    "euler": ("droll", "dpitch"),
    "level": ("eps_n", "eps_e"),
}
"""The INS level-error parameters of each INS model: the ones a Schuler oscillation can move."""

INTERPOLATION_WARN_RATIO = 0.5
"""Warn when the bridge RMS q sqrt(knot_s / 6) exceeds this fraction of the median knot sigma."""

UNDETERMINED_SIGMA_ARCSEC = WEAK_SIGMA_ARCSEC
"""The old name of the three-way rule's threshold: a parameter (at the last sighting) with a
larger sigma is reported *weak* (docs/conventions.md section 7)."""

DEFAULT_KNOT_S = 60.0
"""Knot spacing (s) when none is given: one knot a minute."""

RELINEARIZE_THRESHOLD_RAD = 1e-7
"""ISAM2 relinearization threshold near the bias scale (docs/gtsam_notes.md), about 0.02 arcsec."""

RELINEARIZE_SKIP = 10
"""ISAM2 checks for relinearization every this many updates in the incremental mode without a
window. Every chunk factor touches the constant keys, so relinearizing them relinearizes
everything: a skip of 10 made a 2-hour session at 10 Hz 5 times faster (10 hours: 209 s ->
32 s), the final estimate still equal to the batch one (3e-7 arcsec) once
:meth:`IncrementalDrift.finish` has settled it. With a window the skip is 1: knots are
marginalized at their linearization point, which a skip would leave stale (0.4 sigma off)."""

KNOT_STRIDE = 1 << 32
"""Knot keys: ``gtsam.symbol("k", r * KNOT_STRIDE + j)`` for random-walk parameter r, knot j."""


def knot_key(r: int, j: int) -> int:
    """GTSAM key (a 1-D Vector, rad) of random-walk parameter number ``r`` (in
    :attr:`DriftModel.rw_names` order) at knot ``j``."""
    return gtsam.symbol("k", r * KNOT_STRIDE + j)


def schuler_key(s: int, cosine: bool) -> int:
    """GTSAM key of the sin (``cosine=False``) or cos amplitude of Schuler parameter ``s``."""
    return gtsam.symbol("s", 2 * s + int(cosine))


# --------------------------------------------------------------------------------------------
# Knot layout and the drift model
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KnotLayout:
    """Knots at ``t0_s + j * knot_s`` for j = 0 .. n_knots - 1 (seconds)."""

    t0_s: float
    knot_s: float
    n_knots: int

    @classmethod
    def covering(cls, t_s: np.ndarray, knot_s: float) -> KnotLayout:
        """The uniform grid from the first time that covers all of ``t_s`` (at least 2 knots)."""
        t_s = np.asarray(t_s, dtype=float)
        t0 = float(np.min(t_s))
        n_intervals = max(1, math.ceil((float(np.max(t_s)) - t0) / knot_s - 1e-9))
        return cls(t0, float(knot_s), n_intervals + 1)

    def times_s(self) -> np.ndarray:
        """Knot times (s), shape (n_knots,)."""
        return self.t0_s + self.knot_s * np.arange(self.n_knots)

    def locate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval index ``j`` (the sighting lies between knots j and j+1) and the weight
        ``w = (t - t_j) / knot_s`` in [0, 1] of knot j+1, for times inside the grid."""
        u = (np.asarray(t_s, dtype=float) - self.t0_s) / self.knot_s
        j = np.clip(np.floor(u).astype(np.int64), 0, self.n_knots - 2)
        w = np.clip(u - j, 0.0, 1.0)
        return j, w


@dataclass(frozen=True)
class DriftModel:
    """Which parameters drift and how.

    ``random_walk``: ``{NAME: q}`` with q in rad / sqrt(s) (use :func:`drift_model` to give it in
    arcsec / sqrt(s)); ``knot_s``: knot spacing (s); ``schuler``: names of INS level-error
    parameters that get a Schuler-period sin/cos pair; ``schuler_period_s``: that period.
    Parameters of ``model`` not in ``random_walk`` are constant: one key each, ``param_key(j)``
    of factors.py, as in the constant-bias solve.
    """

    model: Model
    random_walk: Mapping[str, float]
    knot_s: float
    schuler: tuple[str, ...] = ()
    schuler_period_s: float = SCHULER_PERIOD_S

    def __post_init__(self) -> None:
        object.__setattr__(self, "random_walk", dict(self.random_walk))
        object.__setattr__(self, "schuler", tuple(self.schuler))
        for name, q in self.random_walk.items():
            if name not in self.model.params:
                raise InputError(
                    f"--random-walk {name}: not an estimated parameter "
                    f"({' '.join(self.model.params)}); add it to --params or drop it"
                )
            if not (np.isfinite(q) and q > 0.0):
                raise InputError(
                    f"--random-walk {name}={q / ARCSEC:g}: the intensity must be a positive "
                    "number (arcsec per sqrt(second)); leave the parameter out to keep it constant"
                )
        if not (np.isfinite(self.knot_s) and self.knot_s > 0.0):
            raise InputError(f"--knot-s {self.knot_s:g}: the knot spacing must be positive seconds")
        for name in self.schuler:
            if (
                name not in LEVEL_ERROR_PARAMS[self.model.ins_model]
                or name not in self.model.params
            ):
                raise InputError(
                    f"Schuler term for {name!r}: only estimated INS level errors "
                    f"({' '.join(LEVEL_ERROR_PARAMS[self.model.ins_model])}) oscillate at the "
                    "Schuler period; estimate them or drop the Schuler option"
                )
        if not self.random_walk and not self.schuler:
            raise InputError(
                "nothing drifts: declare a random walk (--random-walk NAME=Q) or a Schuler term"
            )

    @property
    def rw_names(self) -> tuple[str, ...]:
        """Random-walk parameters, in model order (r = their position here)."""
        return tuple(n for n in self.model.params if n in self.random_walk)

    @property
    def const_names(self) -> tuple[str, ...]:
        """Constant parameters, in model order."""
        return tuple(n for n in self.model.params if n not in self.random_walk)

    @property
    def q_rad(self) -> np.ndarray:
        """Intensities (rad / sqrt(s)) in the order of :attr:`rw_names`."""
        return np.array([self.random_walk[n] for n in self.rw_names])

    @property
    def omega_rad_s(self) -> float:
        return 2.0 * np.pi / self.schuler_period_s


def drift_model(
    model: Model,
    random_walk_arcsec: Mapping[str, float],
    knot_s: float,
    schuler: bool | Sequence[str] = False,
    schuler_period_s: float = SCHULER_PERIOD_S,
) -> DriftModel:
    """A :class:`DriftModel` from user units: ``{NAME: q}`` in arcsec / sqrt(s).

    ``schuler=True`` gives every estimated INS level error (``droll dpitch`` for the euler
    model, ``eps_n eps_e`` for the level model) a Schuler sin/cos pair; a list names them.
    """

    rw = {name: check_random_walk(name, q) * ARCSEC for name, q in random_walk_arcsec.items()}
    check_range(knot_s, *KNOT_S, "--knot-s", "a positive knot spacing in seconds, e.g. --knot-s 60")
    if schuler is True:
        names = tuple(n for n in LEVEL_ERROR_PARAMS[model.ins_model] if n in model.params)
    elif schuler is False:
        names = ()
    else:
        names = tuple(schuler)
    return DriftModel(model, rw, float(knot_s), names, float(schuler_period_s))


def parse_random_walk(specs: Sequence[str]) -> dict[str, float]:
    """``["eps_n=0.05", ...]`` (the CLI's ``--random-walk NAME=Q``) -> ``{NAME: q_arcsec}``."""
    return name_values(
        specs,
        "--random-walk",
        example="eps_n=0.05",
        unit="arcsec per sqrt(second)",
        placeholder="Q",
        positive=True,
    )


# --------------------------------------------------------------------------------------------
# The layout: parameters of every sighting as linear combinations of key values
# --------------------------------------------------------------------------------------------
def drift_layout(
    dm: DriftModel, knots: KnotLayout, t_s: np.ndarray, only_touched: bool = False
) -> ParamLayout:
    """The :class:`inscal_fg.factors.ParamLayout` of a drift model for sightings at ``t_s``.

    Keys: ``param_key(j)`` for each constant parameter, ``knot_key(r, j)`` for each random-walk
    parameter r and knot j of ``knots``, ``schuler_key(s, cos)`` for the Schuler pairs. A random
    walk is interpolated between the two knots around each sighting, ``p(t) = (1 - w) p_j +
    w p_j+1``; a Schuler parameter adds ``a sin(omega t) + b cos(omega t)``. A user prior on a
    random walk goes on its first knot. ``only_touched``: list only the knots these sightings
    touch (the incremental mode's batches: the layout then does not grow with the session; a
    prior on a walk needs knot 0 among them)."""
    model = dm.model
    jint, w = knots.locate(np.asarray(t_s, dtype=float))
    j_lo = int(jint.min()) if only_touched and jint.size else 0
    j_hi = int(jint.max()) + 1 if only_touched and jint.size else knots.n_knots - 1
    keys: list[int] = []
    labels: list[str] = []
    pos_const: dict[str, int] = {}
    for jp, name in enumerate(model.params):
        if name not in dm.random_walk:
            pos_const[name] = len(keys)
            keys.append(param_key(jp))
            labels.append(name)
    n_rw, n_knots = len(dm.rw_names), knots.n_knots
    pos_knot = np.full((n_rw, n_knots), -1, dtype=np.int64)
    for j in range(j_lo, j_hi + 1):
        for r, name in enumerate(dm.rw_names):
            pos_knot[r, j] = len(keys)
            keys.append(knot_key(r, j))
            labels.append(f"{name}[{j}]")
    pos_s = np.empty((len(dm.schuler), 2), dtype=np.int64)
    for s, name in enumerate(dm.schuler):
        for c in (0, 1):
            pos_s[s, c] = len(keys)
            keys.append(schuler_key(s, bool(c)))
            labels.append(f"{name}.{'cos' if c else 'sin'}")
    t = np.asarray(t_s, dtype=float)
    n = t.shape[0]
    phase = dm.omega_rad_s * t
    index: list[int | np.ndarray] = []
    weight: list[float | np.ndarray] = []
    prior_keys: list[list[int]] = []
    for name in model.params:
        if name in dm.random_walk:
            r = dm.rw_names.index(name)
            ix = [pos_knot[r, jint], pos_knot[r, jint + 1]]
            wt = [1.0 - w, w]
            prior_keys.append([int(pos_knot[r, 0])] if pos_knot[r, 0] >= 0 else [])
        else:
            ix = [np.full(n, pos_const[name])]
            wt = [np.ones(n)]
            prior_keys.append([pos_const[name]])
        if name in dm.schuler:
            s = dm.schuler.index(name)
            ix += [np.full(n, pos_s[s, 0]), np.full(n, pos_s[s, 1])]
            wt += [np.sin(phase), np.cos(phase)]
        if len(ix) == 1:
            index.append(int(pos_const[name]))
            weight.append(1.0)
        else:
            index.append(np.stack(ix, 1))
            weight.append(np.stack(wt, 1))
    return ParamLayout(model, keys, labels, index, weight, prior_keys)


def _map_at(dm: DriftModel, knots: KnotLayout, t_s: float) -> tuple[list[int], np.ndarray]:
    """Keys and the matrix A (k, len(keys)) with ``x(t_s) = A v(keys)`` (keys with a zero
    coefficient left out)."""
    j_arr, w_arr = knots.locate(np.array([t_s]))
    j, w = int(j_arr[0]), float(w_arr[0])
    ph = dm.omega_rad_s * t_s
    terms: list[tuple[int, int, float]] = []
    for jp, name in enumerate(dm.model.params):
        if name in dm.random_walk:
            r = dm.rw_names.index(name)
            terms += [(jp, knot_key(r, j), 1.0 - w), (jp, knot_key(r, j + 1), w)]
        else:
            terms.append((jp, param_key(jp), 1.0))
        if name in dm.schuler:
            s = dm.schuler.index(name)
            terms += [
                (jp, schuler_key(s, False), np.sin(ph)),
                (jp, schuler_key(s, True), np.cos(ph)),
            ]
    keys: list[int] = []
    for _, key, coef in terms:
        if coef != 0.0 and key not in keys:
            keys.append(key)
    A = np.zeros((dm.model.k, len(keys)))
    for jp, key, coef in terms:
        if coef != 0.0:
            A[jp, keys.index(key)] += coef
    return keys, A


def _read(values: gtsam.Values, keys: Sequence[int]) -> np.ndarray:
    return np.array([values.atVector(key)[0] for key in keys])


def _to_values(keys: Sequence[int], v: np.ndarray) -> gtsam.Values:
    vals = gtsam.Values()
    for key, val in zip(keys, v, strict=True):
        vals.insert(key, np.array([float(val)]))
    return vals


# --------------------------------------------------------------------------------------------
# Factors
# --------------------------------------------------------------------------------------------
def _chunk_bounds(jint: np.ndarray, chunk_size: int, max_intervals: int = 4) -> list[tuple]:
    """Consecutive (time-ordered) sightings in blocks of at most ``chunk_size`` spanning at most
    ``max_intervals`` knot intervals, so each chunk factor touches few knots (a narrow band)."""
    out = []
    n = jint.shape[0]
    a = 0
    while a < n:
        b = min(n, a + max(1, int(chunk_size)))
        over = np.flatnonzero(jint[a:b] > jint[a] + max_intervals - 1)
        if over.size:
            b = a + int(over[0])
        out.append((a, b))
        a = b
    return out


def _sighting_factors(
    data: SightingData,
    dm: DriftModel,
    layout: ParamLayout,
    knots: KnotLayout,
    rstate: RobustState,
    fixed_rad: dict[str, float] | None,
    chunk_size: int,
) -> list[gtsam.CustomFactor]:
    jint, _ = knots.locate(data.t_s)
    return [
        make_chunk_factor(data, dm.model, layout, a, b, rstate, fixed_rad)
        for a, b in _chunk_bounds(jint, chunk_size)
    ]


def _knot_factors(dm: DriftModel, knots: KnotLayout, j0: int, j1: int) -> list:
    """Between-factors of every random walk over knots j0 .. j1 (inclusive)."""
    t = knots.times_s()[j0 : j1 + 1]
    out = []
    for r, q in enumerate(dm.q_rad):
        out += random_walk_factors([knot_key(r, j) for j in range(j0, j1 + 1)], t, q)
    return out


def _prior_factors(layout: ParamLayout, priors_rad: Mapping[str, tuple[float, float]]) -> list:
    out = []
    for name, (value, sigma) in priors_rad.items():
        j = layout.model.index(name)
        for g in layout.prior_keys[j]:
            noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
            out.append(gtsam.PriorFactorVector(layout.keys[g], np.array([value]), noise))
    return out


def _check_priors(dm: DriftModel, priors) -> dict[str, tuple[float, float]]:
    """The priors in radians (:func:`inscal_fg.priors.check_priors`, as every estimator)."""
    return check_priors(dm.model, priors)


# --------------------------------------------------------------------------------------------
# Incremental smoother (GTSAM IncrementalFixedLagSmoother used as docs/gtsam_notes.md says)
# --------------------------------------------------------------------------------------------
class IncrementalRunner:
    """A thin wrapper of ``gtsam.IncrementalFixedLagSmoother`` for random-walk chains.

    Rules it keeps (docs/gtsam_notes.md): pass only the new factors to each update; refresh the
    timestamps of the ``constant_keys`` to the current time on every update so they never leave
    the window; relinearize threshold near the bias scale. ``lag_s=None`` keeps every key
    (the window never closes). ``on_marginalize(key)`` is called just before a key leaves the
    window, while its fixed-lag estimate can still be read."""

    def __init__(
        self,
        lag_s: float | None,
        constant_keys: Sequence[int] = (),
        relinearize_threshold: float = RELINEARIZE_THRESHOLD_RAD,
        on_marginalize: Callable[[int], None] | None = None,
        relinearize_skip: int = 1,
    ) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = relinearize_skip
        self.relinearize_skip = relinearize_skip
        self.lag_s = math.inf if lag_s is None else float(lag_s)
        self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag_s, params)
        self.constant_keys = set(constant_keys)
        self.key_times: dict[int, float] = {}
        self.known: set[int] = set()
        self.on_marginalize = on_marginalize
        self.t_now_s = -math.inf
        self.updates = 0

    def update(
        self,
        factors: gtsam.NonlinearFactorGraph | None = None,
        values: gtsam.Values | None = None,
        key_times: Mapping[int, float] | None = None,
        t_now_s: float | None = None,
    ) -> None:
        """Add new factors and new keys (``key_times``: the time of each new key); the current
        time is the newest of ``t_now_s`` and the key times."""
        key_times = dict(key_times or {})
        self.t_now_s = max(
            [self.t_now_s, *key_times.values()] + ([float(t_now_s)] if t_now_s is not None else [])
        )
        if self.on_marginalize is not None and math.isfinite(self.lag_s):
            cutoff = self.t_now_s - self.lag_s
            for key, tk in list(self.key_times.items()):
                if tk < cutoff:
                    self.on_marginalize(key)
                    del self.key_times[key]
        self.known.update(key_times)
        stamps = dict(key_times)
        for key in self.constant_keys & self.known:
            stamps[key] = self.t_now_s
        self.key_times.update({k: t for k, t in key_times.items() if k not in self.constant_keys})
        self.smoother.update(
            factors if factors is not None else gtsam.NonlinearFactorGraph(),
            values if values is not None else gtsam.Values(),
            stamps,
        )
        self.updates += 1

    def estimate(self) -> gtsam.Values:
        return self.smoother.calculateEstimate()

    def marginal_covariance(self, key: int) -> np.ndarray:
        return self.smoother.marginalCovariance(key)


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------
def _joint_from_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values):
    """``joint(keys) -> covariance`` from ``gtsam.Marginals`` (EstimationError if singular)."""
    try:
        marg = gtsam.Marginals(graph, values)
    except RuntimeError as err:
        raise EstimationError(
            "the drift solution's covariance could not be formed "
            f"({str(err).strip().splitlines()[0]}); a combination of "
            "the parameters is not determined: estimate fewer parameters or add a --prior"
        ) from None

    def joint(keys: list[int]) -> np.ndarray:
        if len(keys) == 1:
            return np.atleast_2d(marg.marginalCovariance(keys[0]))
        return marg.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()

    return joint


def _value_sigma(dm, knots, values, joint, t_s) -> tuple[np.ndarray, np.ndarray | None]:
    """The parameters at ``t_s`` and their covariance: the interpolation of the knots'
    (``A C A^T``) plus, for each walk, its bridge variance between the two knots (the true walk
    is not the straight line; :func:`bridge_variance`)."""
    keys, A = _map_at(dm, knots, t_s)
    x = A @ _read(values, keys)
    if joint is None:
        return x, None
    C = joint(keys)
    cov = A @ (0.5 * (C + C.T)) @ A.T
    _, w = knots.locate(np.array([t_s]))
    for name, q in dm.random_walk.items():
        jp = dm.model.index(name)
        cov[jp, jp] += float(bridge_variance(q, knots.knot_s, w)[0])
    return x, cov


def _series(
    dm: DriftModel,
    knots: KnotLayout,
    values: gtsam.Values,
    joint: Callable[[list[int]], np.ndarray] | None,
    block: int = 16,
) -> dict[str, list[dict[str, float | None]]]:
    """``{NAME: [{"t_s", "value", "sigma"}, ...]}`` (arcsec), one entry per knot, for the
    random-walk parameters and those with a Schuler term (sigma None without ``joint``).

    The covariances come from one joint marginal per ``block`` consecutive knots (with the
    constants): each marginal query walks the Bayes tree to its root, so asking for a block at
    once is about ``block`` times cheaper than one query per knot."""
    names = [n for n in dm.model.params if n in dm.random_walk or n in dm.schuler]
    out: dict[str, list[dict[str, float | None]]] = {n: [] for n in names}
    t_knots = knots.times_s()
    for a in range(0, t_knots.size, block):
        maps = [_map_at(dm, knots, float(t)) for t in t_knots[a : a + block]]
        union: list[int] = []
        for keys, _ in maps:
            union += [k for k in keys if k not in union]
        v = _read(values, union)
        C = None
        if joint is not None:
            C = joint(union)
            C = 0.5 * (C + C.T)
        for t, (keys, A) in zip(t_knots[a : a + block], maps, strict=True):
            ix = [union.index(k) for k in keys]
            x = A @ v[ix]
            cov = None if C is None else A @ C[np.ix_(ix, ix)] @ A.T
            for name in names:
                jp = dm.model.index(name)
                sig = None if cov is None else float(np.sqrt(max(cov[jp, jp], 0.0)) / ARCSEC)
                out[name].append({"t_s": float(t), "value": float(x[jp] / ARCSEC), "sigma": sig})
    return out


def block_keys(dm: DriftModel, j: int) -> tuple[list[int], list[str]]:
    """The keys of the state of knot interval j and their labels, in the order of a track block
    (:func:`track_blocks`): the constants (model order), the Schuler pairs (sin, cos), then for
    each random walk its knots j and j+1."""
    keys: list[int] = []
    labels: list[str] = []
    for jp, name in enumerate(dm.model.params):
        if name not in dm.random_walk:
            keys.append(param_key(jp))
            labels.append(name)
    for s, name in enumerate(dm.schuler):
        keys += [schuler_key(s, False), schuler_key(s, True)]
        labels += [f"{name}.sin", f"{name}.cos"]
    for r, name in enumerate(dm.rw_names):
        keys += [knot_key(r, j), knot_key(r, j + 1)]
        labels += [f"{name}[j]", f"{name}[j+1]"]
    return keys, labels


def track_blocks(
    dm: DriftModel,
    knots: KnotLayout,
    values: gtsam.Values,
    joint: Callable[[list[int]], np.ndarray] | None,
    block: int = 16,
) -> dict[str, Any]:
    """What ``apply`` needs to evaluate a random-walk calibration at any time (arcsec units):
    the knot grid, the model of the tracks, and per knot interval j the state
    ``z_j`` = :func:`block_keys` values and its joint covariance (the constants, the Schuler
    pairs and both knots of every walk), so that ``x(t) = A(t) z_j`` and
    ``Cov x(t) = A(t) C_j A(t)^T`` for ``t`` in ``[t_j, t_j+1]``
    (:func:`inscal_fg.apply.track_state`). Joint marginals are asked for blocks of ``block``
    intervals at once (one Bayes-tree walk per block, as :func:`_series`)."""
    n_int = knots.n_knots - 1
    _, labels = block_keys(dm, 0)
    z_all: list[list[float]] = []
    c_all: list[list[list[float]] | None] = []
    for a in range(0, n_int, block):
        b = min(a + block, n_int)
        union: list[int] = []
        per: list[list[int]] = []
        for j in range(a, b):
            keys, _ = block_keys(dm, j)
            per.append(keys)
            union += [k for k in keys if k not in union]
        v = _read(values, union)
        C = None if joint is None else joint(union)
        for keys in per:
            ix = [union.index(k) for k in keys]
            z_all.append((v[ix] / ARCSEC).tolist())
            c_all.append(None if C is None else (C[np.ix_(ix, ix)] / ARCSEC**2).tolist())
    return {
        "knot_t0_s": knots.t0_s,
        "knot_s": knots.knot_s,
        "n_knots": knots.n_knots,
        "random_walk_arcsec_per_sqrt_s": {n: dm.random_walk[n] / ARCSEC for n in dm.rw_names},
        "schuler": list(dm.schuler),
        "schuler_period_s": dm.schuler_period_s,
        "block_labels": labels,
        "interval_state_arcsec": z_all,
        "interval_covariance_arcsec2": None if joint is None else c_all,
    }


def _schuler_info(dm: DriftModel, values, joint) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for s, name in enumerate(dm.schuler):
        keys = [schuler_key(s, False), schuler_key(s, True)]
        a = _read(values, keys)
        C = joint(keys) if joint is not None else None
        out[name] = {
            "sin_arcsec": float(a[0] / ARCSEC),
            "cos_arcsec": float(a[1] / ARCSEC),
            "amplitude_arcsec": float(np.hypot(a[0], a[1]) / ARCSEC),
            "sin_sigma_arcsec": None if C is None else float(np.sqrt(C[0, 0]) / ARCSEC),
            "cos_sigma_arcsec": None if C is None else float(np.sqrt(C[1, 1]) / ARCSEC),
        }
    return out


def _n_unknowns(dm: DriftModel, knots: KnotLayout) -> int:
    return len(dm.const_names) + 2 * len(dm.schuler) + len(dm.rw_names) * knots.n_knots


def _check_unknowns(dm: DriftModel, knots: KnotLayout, n_sightings: int) -> None:
    """:func:`inscal_fg.limits.check_walk_unknowns` for the batch smoother: the same count as
    :func:`_n_unknowns` (which the staged estimator tests after its robust stages), decided
    before the graph is built."""

    check_walk_unknowns(
        n_sightings,
        len(dm.const_names) + 2 * len(dm.schuler),
        [knots.n_knots] * len(dm.rw_names),
        dm.knot_s,
        knots.knot_s * (knots.n_knots - 1),
    )


# --------------------------------------------------------------------------------------------
# Batch smoothing
# --------------------------------------------------------------------------------------------
def _sorted_session(session: Session) -> Session:
    if session.n < 2:
        raise InputError(
            f"{session.path or 'session'}: a drift solve needs at least 2 sightings, got "
            f"{session.n}"
        )
    t = np.asarray(session.t_s, dtype=float)
    if not np.all(np.isfinite(t)):
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise InputError(
            f"{session.path or 'session'}:{int(session.row[bad])}:t_s: no time; every sighting "
            "of a drift solve needs one"
        )
    if np.all(np.diff(t) >= 0):
        return session
    return session.subset(np.argsort(t, kind="stable"))


def _sighting_data(
    session: Session,
    sigma_arcsec: float | None,
    model: Model | None = None,
    fixed: dict | None = None,
) -> tuple[SightingData, str]:
    data = SightingData.from_session(session, ARCSEC, model=model, fixed=fixed)
    if sigma_arcsec is not None:
        if not sigma_arcsec > 0:
            raise InputError(f"--sigma-arcsec {sigma_arcsec:g}: must be a positive number")
        data.sky_sigma = np.full((session.n, 2), sigma_arcsec * ARCSEC)
        return data, "given"
    if session.sigma_az is not None and session.sigma_el is not None:
        ok = np.all(np.isfinite(data.sky_sigma) & (data.sky_sigma > 0), axis=1)
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            raise InputError(
                f"{session.path or 'session'}:{int(session.row[bad])}: sigma_az/sigma_el not "
                "positive; fix the sigma columns"
            )
        return data, "session sigmas"
    return data, "estimated from the residuals"


def _batch(
    session: Session,
    dm: DriftModel,
    *,
    priors,
    fixed,
    robust: str,
    sigma_arcsec: float | None,
    chunk_size: int | None,
    max_iterations: int,
    covariance: bool,
    robust_k: float | None = None,
    trust_sigmas: bool = False,
    weak_sigma_arcsec: float = WEAK_SIGMA_ARCSEC,
    progress: Callable[[str, int, int], None] | None = None,
    prior_gaussian: Any = None,
) -> Estimate:
    """The batch smoother: the one solver of every run (:func:`inscal_fg.factors.solve_problem`)
    on the session's labelled problem, the walks as knot tracks whose labels stand for their
    value at the last sighting (:func:`inscal_fg.joint._labelled_problem`, ``value_at="last"``),
    the Schuler pairs as further constant keys; its answer in this module's form
    (:func:`_smoother_estimate`). The warm start, the gauge ties of null directions, the rows
    named on non-finite residuals and the weighting diagnosis are the one solver's."""

    t_start = time.perf_counter()
    session = _sorted_session(session)
    _check_priors(dm, priors)  # this module's words for a bad prior, before the solver's
    noise = _noise_words(session, sigma_arcsec)
    t = np.asarray(session.t_s, dtype=float)
    if t.size:  # the knots are bounded before any is allocated (a single session's bound)
        check_knots(float(np.max(t) - np.min(t)), dm.knot_s, len(dm.random_walk))
    knots = KnotLayout.covering(t, dm.knot_s)  # three numbers: nothing allocated yet
    _check_unknowns(dm, knots, session.n)
    lp = _labelled_problem(
        [session], dm.model, {}, {n: q / ARCSEC for n, q in dm.random_walk.items()}, dm.knot_s,
        value_at="last", schuler=dm.schuler, schuler_period_s=dm.schuler_period_s,
        joint_bound=False,
    )  # fmt: skip
    opts = SolveOptions(
        priors=dict(priors) if priors else None, robust=robust, robust_k=robust_k,
        sigma_arcsec=sigma_arcsec, sigma_stated=sigma_arcsec is not None, chunk_size=chunk_size,
        fixed=dict(fixed) if fixed else None, max_iterations=max_iterations,
        weak_sigma_arcsec=weak_sigma_arcsec, trust_sigmas=trust_sigmas, key_covariance=False,
        progress=progress, prior_gaussian=prior_gaussian,
    )  # fmt: skip
    sol = solve_problem(lp, opts)
    est = _smoother_estimate(sol, dm, knots, noise, covariance, opts)
    est.time_s = time.perf_counter() - t_start
    return est


def _noise_words(session: Session, sigma_arcsec: float | None) -> str:
    """Where the noise level comes from, in the words of ``info["noise"]``."""
    if sigma_arcsec is not None:
        if not sigma_arcsec > 0:
            raise InputError(f"--sigma-arcsec {sigma_arcsec:g}: must be a positive number")
        return "given"
    if session.sigma_az is not None and session.sigma_el is not None:
        return "session sigmas"
    return "estimated from the residuals"


def _key_view(sol: Solution, dm: DriftModel, knots: KnotLayout):
    """The one solver's answer under this module's keys (``param_key(j)`` for a constant,
    :func:`knot_key` for a knot, :func:`schuler_key` for a Schuler amplitude): their values and
    ``joint(keys) -> covariance`` (rad^2, final noise level), for :func:`_series`,
    :func:`track_blocks` and :func:`_schuler_info`."""
    lp = sol.lp
    walks = lp.walks or {}
    pos: dict[int, int] = {}
    for jp, name in enumerate(dm.model.params):
        q = lp.plan.names.index(name)
        if name in dm.random_walk:
            at, _ = walks["knots"][q]
            if len(at) != knots.n_knots:  # one rule for the knots (limits.check_knots's count)
                raise EstimationError(f"{name}: {len(at)} knots, not {knots.n_knots}")
            r = dm.rw_names.index(name)
            pos.update({knot_key(r, j): int(p) for j, p in enumerate(at)})
        else:
            pos[param_key(jp)] = q
        if name in dm.schuler:
            s = dm.schuler.index(name)
            ps, pc = walks["schuler"][q]
            pos[schuler_key(s, False)], pos[schuler_key(s, True)] = ps, pc
    keys = list(pos)
    values = _to_values(keys, sol.v[[pos[k] for k in keys]])
    solver_keys = lp.layout.keys

    def joint(ks: list[int]) -> np.ndarray:
        return sol.joint([solver_keys[pos[k]] for k in ks])

    return values, joint


def _smoother_estimate(
    sol: Solution,
    dm: DriftModel,
    knots: KnotLayout,
    noise: str,
    covariance: bool,
    opts: SolveOptions,
) -> Estimate:
    """The :class:`Estimate` of a batch smoothing (method ``factor_graph_smoother``): the
    labels at the last sighting (``x``, ``cov``: the solver's, bridge variance included), the
    knot ``series``, the ``tracks`` for ``apply``, and the ``info`` this module has always
    written."""
    st, data, session = sol.st, sol.problem.data, sol.lp.sessions[0]
    values, joint = _key_view(sol, dm, knots)
    joint = joint if covariance else None
    series = _series(dm, knots, values, joint)
    t_end = float(np.max(data.t_s))
    rej = np.flatnonzero(sol.rejected)
    info: dict[str, Any] = {
        **_walk_info(
            dm,
            knots,
            values,
            joint,
            t_end=t_end,
            noise=noise,
            sigma_sky_arcsec=float(np.median(data.sky_sigma) / ARCSEC),
            n_sightings=int(data.n),
            dof=st.dof,
        ),
        "warnings": list(st.warnings) + _interpolation_warnings(dm, series),
        "noise_level": st.noise_level,
        "weak_sigma_arcsec": float(opts.weak_sigma_arcsec),
        "stages": st.stages,
        "robust": opts.robust,
        "rejected": [  # the same form as factors.solve's
            {
                "row": int(session.row[i]),
                "daz_arcsec": float(sol.r[i, 0] / ARCSEC),
                "del_arcsec": float(sol.r[i, 1] / ARCSEC),
                "weight": float(sol.weights[i]),
            }
            for i in rej
        ],
    }
    if sol.warm_info is not None:
        info["warm_start"] = sol.warm_info
    est = Estimate(
        method="factor_graph_smoother",
        model=dm.model,
        x=sol.x,
        cov=sol.cov if covariance else None,
        determined=np.array([nm not in sol.ident["undetermined"] for nm in dm.model.params]),
        iterations=st.iterations,
        rms_arcsec=sol.rms,
        s0=st.s0,  # relative to the whitening the data came with, as factors.solve's
        sky_rms_arcsec=sol.sky_rms,
        rejected_rows=[int(session.row[i]) for i in rej],
        weights=sol.weights,
        series=series,
        identifiability=sol.ident,
        info=info,
        weak_sigma_arcsec=float(opts.weak_sigma_arcsec),
    )
    est.tracks = track_blocks(dm, knots, values, joint)
    est.tracks["t_start_s"] = float(np.min(data.t_s))
    est.tracks["t_end_s"] = t_end
    return est


def _estimate(
    method: str,
    dm: DriftModel,
    knots: KnotLayout,
    parts: Sequence[tuple[SightingData, ParamLayout]],
    values: gtsam.Values,
    joint,
    noise: str,
    iterations: int,
    fixed_rad: dict[str, float] | None,
) -> Estimate:
    """The common :class:`Estimate` of the batch and incremental modes."""
    t_end = float(max(np.max(d.t_s) for d, _ in parts))
    x, cov = _value_sigma(dm, knots, values, joint, t_end)
    r_all, e_all, act_all = [], [], []
    for data, layout in parts:
        prob = Problem(
            data, dm.model, layout, gtsam.NonlinearFactorGraph(), RobustState(), None, {}
        )
        r = sighting_residuals(prob, _read(values, layout.keys))
        r_all.append(r)
        e_all.append(r / data.sky_sigma)
        act_all.append(data.active)
    r = np.concatenate(r_all)
    e = np.concatenate(e_all)
    kept = np.concatenate(act_all) > 0
    dof = max(2 * int(kept.sum()) - _n_unknowns(dm, knots), 1)
    s0 = math.sqrt(float(np.sum(e[kept] ** 2)) / dof)
    sigma_sky = float(np.median(np.concatenate([d.sky_sigma for d, _ in parts])) / ARCSEC)
    series = _series(dm, knots, values, joint)
    return Estimate(
        method=method,
        model=dm.model,
        x=x,
        cov=cov,
        # an exactly unobservable combination stops the batch solve before it starts
        # (_precheck); a large sigma makes a parameter weak, not undetermined (Estimate.status)
        determined=np.ones(dm.model.k, dtype=bool),
        iterations=iterations,
        rms_arcsec=float(np.sqrt(np.mean(r[kept] ** 2)) / ARCSEC),
        s0=s0,
        sky_rms_arcsec=float(np.sqrt(np.sum(r[kept] ** 2) / max(int(kept.sum()), 1)) / ARCSEC),
        series=series,
        info={
            **_walk_info(
                dm,
                knots,
                values,
                joint,
                t_end=t_end,
                noise=noise,
                sigma_sky_arcsec=sigma_sky,
                n_sightings=int(sum(d.n for d, _ in parts)),
                dof=dof,
            ),
            "warnings": _interpolation_warnings(dm, series),
        },
    )


def _walk_info(
    dm: DriftModel,
    knots: KnotLayout,
    values: gtsam.Values,
    joint,
    *,
    t_end: float,
    noise: str,
    sigma_sky_arcsec: float,
    n_sightings: int,
    dof: float,
) -> dict[str, Any]:
    """The ``info`` keys every random-walk solve writes (the batch smoother's and the
    incremental mode's): the knots, the walks, the Schuler terms, the noise and the bridge RMS
    between knots (:func:`bridge_rms_rad`)."""
    return {
        "x_at_t_s": t_end,
        "knot_s": dm.knot_s,
        "n_knots": knots.n_knots,
        "t0_s": knots.t0_s,
        "interpolation": "linear between knots",
        "random_walk_arcsec_per_sqrt_s": {n: q / ARCSEC for n, q in dm.random_walk.items()},
        "constant": list(dm.const_names),
        "schuler": _schuler_info(dm, values, joint),
        "schuler_period_s": dm.schuler_period_s if dm.schuler else None,
        "noise": noise,
        "sigma_sky_arcsec": sigma_sky_arcsec,
        "n_sightings": n_sightings,
        "dof": dof,
        "interpolation_rms_arcsec": {
            n: bridge_rms_rad(q, dm.knot_s) / ARCSEC for n, q in dm.random_walk.items()
        },
    }


def bridge_rms_rad(q_rad_per_sqrt_s: float, knot_s: float) -> float:
    """The RMS over a knot interval of a random walk's Brownian bridge from the straight line
    between its knots, ``q sqrt(knot_s / 6)`` (rad; module docstring)."""
    return q_rad_per_sqrt_s * math.sqrt(knot_s / 6.0)


def knot_budget_s(
    random_walk_rad: Mapping[str, float], series: Mapping[str, list]
) -> dict[str, float]:
    """Per walk, the longest knot spacing whose Brownian-bridge RMS ``q sqrt(knot_s / 6)`` stays
    within ``INTERPOLATION_WARN_RATIO`` times the median knot sigma of ``series``:
    ``knot_s <= 6 (ratio sigma / q)^2`` (s); walks without sigmas are left out. The knot sigma
    hardly grows as the knots get shorter (it tends to the continuous smoother's), so a spacing
    within this budget at the sigmas of a coarser solve is within it at its own."""
    out = {}
    for name, q in random_walk_rad.items():
        sig = [p["sigma"] for p in series.get(name, []) if p["sigma"] is not None]
        if not sig or not q > 0.0:
            continue
        out[name] = 6.0 * (INTERPOLATION_WARN_RATIO * float(np.median(sig)) * ARCSEC / q) ** 2
    return out


def _interpolation_warnings(dm: DriftModel, series: Mapping[str, list]) -> list[str]:
    """Plain-words warnings where the knots are too coarse for the data.

    The knot sigmas assume the bias is linear between knots; the true random walk deviates from
    that line by its Brownian bridge, RMS ``q sqrt(knot_s / 6)`` over an interval, which the
    sightings see as correlated noise the model does not know. Where that is not small beside
    the knot sigma (ratio > ``INTERPOLATION_WARN_RATIO``), the stated sigmas are optimistic
    (measured: knot errors 1.28 times the sigma at 10 Hz with 60-s knots, ratio 0.8; 1.0-1.2
    times with 10-20-s knots)."""
    out = []
    limits = knot_budget_s(dm.random_walk, series)
    for name, q in dm.random_walk.items():
        if name not in limits:
            continue
        sig = [p["sigma"] for p in series[name] if p["sigma"] is not None]
        bridge = bridge_rms_rad(q, dm.knot_s) / ARCSEC
        median = float(np.median(sig))
        shorter = limits[name]
        if shorter < dm.knot_s:
            out.append(
                f"{name}: the knots are coarse for these data: between knots the walk strays "
                f"{bridge:.2g} arcsec RMS from the straight line, beside a knot sigma of "
                f"{median:.2g} arcsec, so the knot sigmas are optimistic; use --knot-s "
                f"{max(shorter, 1.0):.3g} or less for honest sigmas"
            )
    return out


# --------------------------------------------------------------------------------------------
# Incremental mode
# --------------------------------------------------------------------------------------------
class IncrementalDrift:
    """Online smoothing of drifting biases: feed sightings in time order, read the current
    estimate at any time (for use during a cruise).

    ``add(session)`` takes the next sightings (a :class:`Session` whose times do not go back
    before the previous ones); ``current()`` gives the parameters at the newest sighting time
    (rad) and their sigmas; ``finish()`` returns the :class:`Estimate`. Each chunk of sightings
    is one ``IncrementalFixedLagSmoother.update`` with only the new factors: the chunk factor,
    and the new knots with their between-factors. The noise level must be known (per-sighting
    sigmas in the session, or ``sigma_arcsec``). ``lag_s=None`` keeps every knot in the
    smoother, so the final track equals the batch smoother's; a finite lag (at least two knot
    intervals) bounds memory and time per update: knots older than the lag are marginalized out
    and keep the estimate and sigma they had when they left.
    """

    def __init__(
        self,
        dm: DriftModel,
        *,
        lag_s: float | None = None,
        priors: Mapping[str, tuple[float, float]] | None = None,
        fixed: dict[str, float] | None = None,
        robust: str = "none",
        sigma_arcsec: float | None = None,
        chunk_size: int = 1000,
        relinearize_threshold: float = RELINEARIZE_THRESHOLD_RAD,
        relinearize_skip: int | None = None,
        history_sigma: bool = True,
    ) -> None:
        if lag_s is not None and not lag_s >= 2.0 * dm.knot_s:
            raise InputError(
                f"--lag-s {lag_s:g}: the smoother lag must be at least two knot intervals "
                f"({2.0 * dm.knot_s:g} s)"
            )
        if robust not in ("none", "huber"):
            raise InputError(f"--robust {robust}: the incremental mode knows huber or none")
        self.dm = dm
        self.priors_rad = _check_priors(dm, priors)
        self.fixed_rad = {k: v * ARCSEC for k, v in (fixed or {}).items()} or None
        self.rstate = RobustState()
        if robust == "huber":
            self.rstate.kind, self.rstate.k = "huber", DEFAULT_ROBUST_K["huber"]
        self.sigma_arcsec = sigma_arcsec
        self.chunk_size = chunk_size
        self.lag_s = lag_s
        self.history_sigma = history_sigma
        constant_keys = [param_key(dm.model.index(n)) for n in dm.const_names]
        constant_keys += [schuler_key(s, c) for s in range(len(dm.schuler)) for c in (False, True)]
        if relinearize_skip is None:
            # with a window, knots are marginalized at their linearization point: keep it fresh
            relinearize_skip = RELINEARIZE_SKIP if lag_s is None else 1
        self.runner = IncrementalRunner(
            lag_s, constant_keys, relinearize_threshold, self._leaving, relinearize_skip
        )
        self.knots: KnotLayout | None = None
        self.n_knots_added = 0
        self.parts: list[tuple[SightingData, ParamLayout]] = []
        self.gone: dict[int, tuple[float, float]] = {}
        self.history: dict[str, list] = {"n": [], "t_s": [], "x": [], "sigma": []}
        self.n_seen = 0
        self.t_now_s = -math.inf
        self.noise = ""
        self.t_start = time.perf_counter()

    def _leaving(self, key: int) -> None:
        value = float(self.runner.estimate().atVector(key)[0])
        var = float(self.runner.marginal_covariance(key)[0, 0])
        self.gone[key] = (value, var)

    def add(self, session: Session) -> None:
        """Add the next sightings, chunk by chunk (one smoother update per chunk)."""
        if session.n == 0:
            return
        session = _sorted_session(session) if session.n >= 2 else session
        if float(session.t_s[0]) < self.t_now_s:
            raise InputError(
                f"{session.path or 'session'}:{int(session.row[0])}:t_s: the incremental mode "
                "takes sightings in time order; this one is older than the previous ones"
            )
        data, noise = _sighting_data(session, self.sigma_arcsec, self.dm.model, self.fixed_rad)
        if noise.startswith("estimated"):
            raise InputError(
                f"{session.path or 'session'}: the incremental mode needs the noise level: give "
                "sigma_az_arcsec/sigma_el_arcsec columns or --sigma-arcsec"
            )
        self.noise = noise
        dm = self.dm
        t0 = float(data.t_s[0]) if self.knots is None else self.knots.t0_s
        need = max(1, math.ceil((float(data.t_s[-1]) - t0) / dm.knot_s - 1e-9)) + 1
        have = self.knots.n_knots if self.knots is not None else 0
        self.knots = KnotLayout(t0, dm.knot_s, max(need, have))
        layout = drift_layout(dm, self.knots, data.t_s, only_touched=True)
        self.parts.append((data, layout))
        jint, _ = self.knots.locate(data.t_s)
        for a, b in _chunk_bounds(jint, self.chunk_size):
            self._update(data, layout, a, b, int(jint[b - 1]) + 1)
            self.n_seen += b - a

    def _update(self, data: SightingData, layout: ParamLayout, a: int, b: int, j_max: int) -> None:
        dm = self.dm
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        t_knots = self.knots.times_s()
        if self.n_knots_added == 0:
            for key in self.runner.constant_keys:
                values.insert(key, np.zeros(1))
                stamps[key] = float(t_knots[0])
            for f in _prior_factors(layout, self.priors_rad):
                graph.add(f)
        if j_max >= self.n_knots_added:
            est = self.runner.estimate() if self.n_knots_added else None
            for r in range(len(dm.rw_names)):
                start = (
                    est.atVector(knot_key(r, self.n_knots_added - 1)) if est is not None else None
                )
                for j in range(self.n_knots_added, j_max + 1):
                    values.insert(knot_key(r, j), start if start is not None else np.zeros(1))
                    stamps[knot_key(r, j)] = float(t_knots[j])
            for f in _knot_factors(dm, self.knots, max(self.n_knots_added - 1, 0), j_max):
                graph.add(f)
            self.n_knots_added = j_max + 1
        graph.add(make_chunk_factor(data, dm.model, layout, a, b, self.rstate, self.fixed_rad))
        self.t_now_s = max(self.t_now_s, float(data.t_s[b - 1]))
        self.runner.update(graph, values, stamps, self.t_now_s)
        x, sig = self.current()
        self.history["n"].append(self.n_seen + b - a)
        self.history["t_s"].append(self.t_now_s)
        self.history["x"].append(x)
        self.history["sigma"].append(sig)

    def current(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Parameters (k,) rad at the newest sighting time, and their sigmas (k,) rad: the
        marginal sigma of each parameter's newest key (the Schuler terms' share left out), or
        None when ``history_sigma`` is off."""
        dm = self.dm
        est = self.runner.estimate()
        keys, A = _map_at(dm, self.knots, self.t_now_s)
        x = A @ _read(est, keys)
        if not self.history_sigma:
            return x, None
        sig = np.zeros(dm.model.k)
        for jp, name in enumerate(dm.model.params):
            if name in dm.random_walk:
                key = knot_key(dm.rw_names.index(name), self.n_knots_added - 1)
            else:
                key = param_key(jp)
            sig[jp] = math.sqrt(max(float(self.runner.marginal_covariance(key)[0, 0]), 0.0))
        return x, sig

    def finish(self, settle_updates: int = 30) -> Estimate:
        """Let ISAM2 finish relinearizing (empty updates until no key moves by more than 1e-12
        rad) and return the :class:`Estimate`: ``x`` at the last sighting time, ``series`` per
        knot, ``history`` the current estimate after every chunk."""
        if self.knots is None:
            raise EstimationError("the incremental solve got no sightings")
        dm = self.dm
        before = self.runner.estimate()
        settled = 0
        skip = self.runner.relinearize_skip
        for _ in range(settle_updates * skip):
            self.runner.update(t_now_s=self.t_now_s)
            settled += 1
            if self.runner.updates % skip:
                continue  # ISAM2 looks at relinearization every `skip` updates only
            after = self.runner.estimate()
            step = max(
                float(np.max(np.abs(after.atVector(k) - before.atVector(k)))) for k in after.keys()
            )
            before = after
            if step < 1e-12:
                break
        window = self.runner.estimate()
        full = gtsam.Values(window)
        for key, (value, _) in self.gone.items():
            if not full.exists(key):
                full.insert(key, np.array([value]))
        joint = self._joint(window)
        est = _estimate(
            "factor_graph_incremental",
            dm,
            self.knots,
            self.parts,
            full,
            joint,
            self.noise,
            self.runner.updates,
            self.fixed_rad,
        )
        hs = self.history["sigma"]
        est.history = {
            "n": np.array(self.history["n"]),
            "t_s": np.array(self.history["t_s"]),
            "x": np.array(self.history["x"]),
            "sigma": None if not hs or hs[0] is None else np.array(hs),
        }
        est.info.update(
            lag_s=self.lag_s,
            updates=self.runner.updates,
            settle_updates=settled,
            marginalized_keys=len(self.gone),
        )
        est.time_s = time.perf_counter() - self.t_start
        return est

    def _joint(self, window: gtsam.Values) -> Callable[[list[int]], np.ndarray]:
        """Joint marginals of keys in the window (the smoother's factors, with its marginal
        factors, at its estimate); a key that left the window keeps its stored variance, with no
        correlation to the others."""
        graph = gtsam.NonlinearFactorGraph()
        factors = self.runner.smoother.getFactors()
        for i in range(factors.size()):
            f = factors.at(i)
            if f is not None:
                graph.add(f)
        inner = _joint_from_marginals(graph, window)

        def joint(keys: list[int]) -> np.ndarray:
            here = [k for k in keys if window.exists(k)]
            C = np.zeros((len(keys), len(keys)))
            if here:
                Ch = inner(here)
                ih = [keys.index(k) for k in here]
                C[np.ix_(ih, ih)] = Ch
            for i, k in enumerate(keys):
                if not window.exists(k):
                    C[i, i] = self.gone[k][1]
            return C

        return joint


# --------------------------------------------------------------------------------------------
# The entry point
# --------------------------------------------------------------------------------------------
def solve_drift(
    session: Session,
    model: Model,
    random_walk: Mapping[str, float],
    knot_s: float | None = None,
    *,
    schuler: bool | Sequence[str] = False,
    priors: Mapping[str, tuple[float, float]] | None = None,
    fixed: Mapping[str, float] | None = None,
    robust: str = "huber",
    sigma_arcsec: float | None = None,
    incremental: bool = False,
    lag_s: float | None = None,
    chunk_size: int = 1000,
    max_iterations: int = 100,
    covariance: bool = True,
    trust_sigmas: bool = False,
    weak_sigma_arcsec: float = WEAK_SIGMA_ARCSEC,
    progress: Callable[[str, int, int], None] | None = None,
    prior_gaussian: Any = None,
) -> Estimate:
    """Estimate drifting (random-walk) and constant parameters of a session jointly.

    The batch smoother is the one-session case of the one solver of every run
    (:func:`inscal_fg.factors.solve_problem`, as a joint run's random walks): its warm start,
    held values, priors, robust weights, gauge ties of null directions, naming of bad rows
    and weighting diagnosis; each walk's label stands for its value at the last sighting (a
    joint run's for the mean over its sightings; the same track). The incremental mode is
    this module's own (ISAM2).

    Parameters
    ----------
    session : the sightings (any order; they are taken in time order).
    model : INS model and estimated parameters (``frames.Model``).
    random_walk : ``{NAME: q}``, q in arcsec per sqrt(second) (the CLI's ``--random-walk``): the
        parameter is a random walk whose variance grows by q^2 per second.
    knot_s : knot spacing in seconds (``--knot-s``; default ``DEFAULT_KNOT_S`` = 60 s).
    schuler : True adds a Schuler-period (84.4 min) sin/cos pair to every estimated INS level
        error (droll dpitch | eps_n eps_e); or a list of names.
    priors : ``{NAME: (value_arcsec, sigma_arcsec)}``; for a random walk on its first knot.
    prior_gaussian : a joint Gaussian prior (:class:`inscal_fg.factors.GaussianPrior`, a previous
        calibration's values and information: ``--prior-from``), as the priors: on a random
        walk's first knot (its value at the session's start), on a constant itself; the batch
        smoother only. ``compare`` takes the walking parameters out of it first
        (:func:`inscal_fg.calibration.walks_out_of_prior`: a previous constant is no walk's
        start).
    fixed : ``{NAME: arcsec}`` values of parameters not estimated.
    robust : ``huber`` (default: Huber with the noise scale re-estimated, sightings beyond
        ``REJECT_K`` robust sigmas rejected, then least squares on the rest), ``cauchy`` or
        ``tukey`` (a redescending kernel after the Huber stage; batch only), or ``none``.
    sigma_arcsec : the sky noise of every sighting (overrides the session's sigmas). Without
        it and without session sigmas the batch solve estimates the noise level (the
        a-posteriori variance factor, iterated because the between-factors carry absolute
        sigmas); the incremental mode then takes it from a batch solve of the first
        ``chunk_size`` sightings.
    incremental : feed the sightings in time order to an IncrementalFixedLagSmoother (one
        update per chunk) instead of smoothing the batch; ``lag_s`` its window (None: all).
    chunk_size : sightings per chunk factor (chunks never span more than 4 knot intervals).
    covariance : compute the sigmas (gtsam.Marginals); off for speed.
    trust_sigmas : keep the session's (or the given) sigmas even when s0 is significantly above
        1 (batch; by default the data are then re-whitened with s0 and the solve repeated).
    weak_sigma_arcsec : the three-way rule's threshold (docs/conventions.md section 7).
    progress : ``progress(stage, done, total)`` as the batch solve advances (as
        :func:`inscal_fg.factors.solve`'s).

    Returns
    -------
    :class:`Estimate`, method ``factor_graph_smoother`` or ``factor_graph_incremental``:
    ``x`` every parameter at the last sighting time (rad), ``cov`` its covariance (a walk's
    Brownian-bridge variance there included), ``series`` ``{NAME: [{"t_s", "value",
    "sigma"}, ...]}`` (arcsec, one entry per knot) for random-walk and Schuler parameters,
    ``info["schuler"]`` the Schuler amplitudes, ``identifiability`` (batch) the one solver's
    analysis of the parameters taken as constants (at the last sighting; a null direction is
    held by a gauge prior and its parameters reported undetermined), and for the incremental
    mode ``history`` = ``{"n", "t_s", "x", "sigma"}`` after every chunk.
    """
    _check_mode(robust, incremental, prior_gaussian)
    dm = drift_model(model, random_walk, DEFAULT_KNOT_S if knot_s is None else knot_s, schuler)
    if not incremental:
        est = _batch(
            session,
            dm,
            priors=priors,
            fixed=fixed,
            robust=robust,
            sigma_arcsec=sigma_arcsec,
            chunk_size=chunk_size,
            max_iterations=max_iterations,
            covariance=covariance,
            trust_sigmas=trust_sigmas,
            weak_sigma_arcsec=weak_sigma_arcsec,
            progress=progress,
            prior_gaussian=prior_gaussian,
        )
        return _record_fixed(est, fixed)
    session = _sorted_session(session)
    noise_note = None
    if sigma_arcsec is None and (session.sigma_az is None or session.sigma_el is None):
        sigma_arcsec, noise_note = _pilot_sigma_arcsec(
            session, dm, priors=priors, fixed=fixed, robust=robust, chunk_size=chunk_size
        )
    inc = IncrementalDrift(
        dm,
        lag_s=lag_s,
        priors=priors,
        fixed=dict(fixed) if fixed else None,
        robust=robust,
        sigma_arcsec=sigma_arcsec,
        chunk_size=chunk_size,
    )
    inc.add(session)
    est = inc.finish()
    est.weak_sigma_arcsec = float(weak_sigma_arcsec)
    if noise_note:
        est.info["noise"] = noise_note
    return _record_fixed(est, fixed)


def _check_mode(robust: str, incremental: bool, prior_gaussian: Any) -> None:
    """The kernel and the mode :func:`solve_drift` can run, refused in one line otherwise."""
    if robust not in ("none", "huber", "cauchy", "tukey"):
        raise InputError(f"--robust {robust}: use huber, cauchy, tukey or none")
    if incremental and robust not in ("none", "huber"):
        raise InputError(
            f"--robust {robust}: the incremental mode uses huber or none (a redescending kernel "
            "needs the batch solve's Huber start)"
        )
    if incremental and prior_gaussian is not None:
        raise InputError(
            "a previous calibration as the prior (--prior-from) works with the batch smoother; "
            "drop --incremental or the prior"
        )


def _record_fixed(est: Estimate, fixed: Mapping[str, float] | None) -> Estimate:
    """The held values the solve used, in ``est.info`` (:func:`inscal_fg.results.held_values`)."""
    est.info.update(held_values(fixed))
    return est


def _pilot_sigma_arcsec(
    session: Session, dm: DriftModel, *, priors, fixed, robust: str, chunk_size: int
) -> tuple[float, str]:
    """The noise level for an incremental run without one: a batch solve of the first
    ``chunk_size`` sightings (time order) estimates it. Returns (sigma, a note saying so)."""
    first = session.subset(np.arange(min(session.n, max(chunk_size, 2))))
    pilot = _batch(
        first,
        dm,
        priors=priors,
        fixed=fixed,
        robust=robust,
        sigma_arcsec=None,
        chunk_size=chunk_size,
        max_iterations=100,
        covariance=False,
    )
    sigma = float(pilot.info["sigma_sky_arcsec"])
    return sigma, (
        f"estimated by a batch solve of the first {first.n} sightings: {sigma:.4g} arcsec"
    )


# --------------------------------------------------------------------------------------------
# Command line: python -m inscal_fg.drift
# --------------------------------------------------------------------------------------------


def build_parser(prog: str = "python -m inscal_fg.drift"):
    """The options of the drift command (the batch smoother, or the incremental mode replaying
    a session in time order as it would run during a cruise)."""

    p = argparse.ArgumentParser(
        prog=prog,
        description="Smooth drifting INS/theodolite biases over a session (random-walk knots), "
        "or follow them incrementally as during a cruise.",
    )
    p.add_argument("session", metavar="SESSION", help="session CSV file ('-': standard input)")
    p.add_argument("--ins-model", choices=("euler", "level"), default="euler")
    p.add_argument("--params", metavar="LIST", help="parameters to estimate, comma separated")
    p.add_argument(
        "--random-walk",
        metavar="NAME=Q",
        action="append",
        default=[],
        help="NAME drifts as a random walk of Q arcsec/sqrt(s) (repeatable)",
    )
    p.add_argument("--knot-s", type=float, default=DEFAULT_KNOT_S, help="knot spacing (s)")
    p.add_argument("--schuler", action="store_true", help="84.4-min terms on the level errors")
    p.add_argument("--prior", metavar="NAME=VALUE+-SIGMA", action="append", default=[])
    p.add_argument("--fixed", metavar="NAME=ARCSEC", action="append", default=[])
    p.add_argument("--robust", choices=("huber", "cauchy", "tukey", "none"), default="huber")
    p.add_argument("--sigma-arcsec", type=float, help="noise of every sighting (sky arcsec)")
    p.add_argument(
        "--trust-sigmas",
        action="store_true",
        help="keep the session's (or --sigma-arcsec) sigmas even when s0 is significantly above 1",
    )
    p.add_argument(
        "--weak-sigma-arcsec",
        type=float,
        default=WEAK_SIGMA_ARCSEC,
        help="a parameter with a larger sigma is flagged weak (default 60)",
    )
    p.add_argument("--incremental", action="store_true", help="follow the session in time order")
    p.add_argument("--lag-s", type=float, help="incremental window (s); default: keep all")
    p.add_argument(
        "--every-s",
        type=float,
        default=600.0,
        help="incremental: feed and report the current estimate every S seconds of data",
    )
    p.add_argument(
        "--json", metavar="OUT.json", help="write the estimate as JSON ('-': standard output)"
    )
    p.add_argument(
        "--series", metavar="OUT.csv", help="write the knot tracks as CSV ('-': standard output)"
    )
    return p


def _sigma_text(sigma_arcsec: float) -> str:
    """Two decimals, or two significant digits for a sigma below 0.01 (never 0.00)."""
    return f"{sigma_arcsec:.2f}" if sigma_arcsec >= 0.01 else f"{sigma_arcsec:.2g}"


def _format_values(model: Model, x: np.ndarray, sig: np.ndarray | None, names) -> str:
    parts = []
    for name in names:
        j = model.index(name)
        s = "" if sig is None else f" +- {_sigma_text(sig[j] / ARCSEC)}"
        parts.append(f"{name} {x[j] / ARCSEC:8.2f}{s}")
    return "  ".join(parts)


def main(argv: Sequence[str] | None = None, prog: str = "python -m inscal_fg.drift") -> int:
    """Run the drift command; returns the exit code (0, 2 bad input, 3 estimation failed)."""

    return run(build_parser(prog), _main, argv)


def _main(args) -> int:

    outs = {"--json": args.json, "--series": args.series}
    check_paths(outs)
    args.text_off = stdout_taken(outs)
    with human_text_off(args.text_off):  # that output is stdout: no report text
        return _run(args)


def _run(args) -> int:
    from ..inputs.session import read_session

    args.session = resolve(args.session)  # '-': standard input, named <stdin>
    protect(args.session)
    session = _sorted_session(read_session(args.session))
    names = (
        tuple(n.strip() for n in args.params.split(",") if n.strip())
        if args.params
        else DEFAULT_PARAMS[args.ins_model]
    )
    try:
        model = Model(args.ins_model, names)
    except ValueError as err:
        raise InputError(f"--params: {err}") from None
    rw = parse_random_walk(args.random_walk)
    priors = {}
    for text in args.prior:
        name, value, sigma = parse_prior(text)
        priors[name] = (value, sigma)
    fixed = name_values(args.fixed, "--fixed", example="tilt_stbd=-15")

    for name, v in fixed.items():
        if not is_param(name):
            raise InputError(f"--fixed {name}: unknown parameter; known: {' '.join(ALL_PARAMS)}")
        check_range(v, -PARAM_ARCSEC, PARAM_ARCSEC, f"--fixed {name}", "a value in arcsec")
    kw = dict(priors=priors or None, fixed=fixed or None, robust=args.robust)
    args.weak_sigma_arcsec = check_weak_sigma(args.weak_sigma_arcsec)
    dm = drift_model(model, rw, args.knot_s, args.schuler)
    walks = ", ".join(f"{n} {q:g}" for n, q in rw.items()) or "none"
    print(
        f"{args.session}: {session.n} sightings over {session.t_s[-1] - session.t_s[0]:.0f} s; "
        f"INS model {model.ins_model}; random walks (arcsec/sqrt(s)): {walks}; "
        f"knots every {dm.knot_s:g} s{'; Schuler terms' if dm.schuler else ''}"
    )
    shown = [n for n in model.params if n in dm.random_walk or n in dm.schuler] or list(
        model.params
    )
    if not args.incremental:
        est = solve_drift(
            session, model, rw, args.knot_s, schuler=args.schuler, sigma_arcsec=args.sigma_arcsec,
            trust_sigmas=args.trust_sigmas, weak_sigma_arcsec=args.weak_sigma_arcsec, **kw,
        )  # fmt: skip
    else:
        est = _incremental(session, model, dm, args, kw, shown)
    _print_estimate(est, model, dm, args)
    _write_outputs(est, args)
    return 0


def _incremental(
    session: Session, model: Model, dm: DriftModel, args: Any, kw: dict[str, Any], shown: list
) -> Estimate:
    """``--incremental``: the fixed-lag smoother fed ``--every-s`` seconds at a time, each
    step's values printed; the estimate at the end."""
    sigma, note = args.sigma_arcsec, None
    if sigma is None and (session.sigma_az is None or session.sigma_el is None):
        sigma, note = _pilot_sigma_arcsec(session, dm, chunk_size=1000, **kw)
        print(f"noise level {note}")
    if kw["robust"] not in ("none", "huber"):
        raise InputError(f"--robust {kw['robust']}: the incremental mode uses huber or none")
    inc = IncrementalDrift(dm, lag_s=args.lag_s, sigma_arcsec=sigma, **kw)
    if not args.every_s > 0:
        raise InputError("--every-s must be a positive number of seconds")
    piece = np.floor((session.t_s - session.t_s[0]) / args.every_s).astype(np.int64)
    for p in np.unique(piece):
        try:
            inc.add(session.subset(piece == p))
            x_now, sig_now = inc.current()
        except RuntimeError as err:  # GTSAM: an indeterminate system in the window
            first = " ".join(str(err).split())[:160]
            raise EstimationError(
                f"the incremental smoother cannot solve the window ending at t = "
                f"{float(np.max(session.t_s[piece == p])):.0f} s ({first}); add a --prior, "
                "feed more data per step (--every-s) or run the batch smoother"
            ) from None
        print(
            f"  t = {inc.t_now_s - session.t_s[0]:8.0f} s  n = {inc.n_seen:7d}  "
            + _format_values(model, x_now, sig_now, shown)
        )
    try:
        est = inc.finish()
    except RuntimeError as err:  # GTSAM: an indeterminate system at the end
        first = " ".join(str(err).split())[:160]
        raise EstimationError(
            f"the incremental smoother cannot finish ({first}); add a --prior or run the "
            "batch smoother"
        ) from None
    est.weak_sigma_arcsec = float(args.weak_sigma_arcsec)
    if note:
        est.info["noise"] = note
    return est


def _print_estimate(est: Estimate, model: Model, dm: DriftModel, args: Any) -> None:
    """Every parameter at the last sighting, the Schuler terms, the fit's figures, warnings."""
    print(f"\n{est.method}: every parameter at the last sighting (arcsec, +- 1 sigma):")
    pa = est.params_arcsec()
    for name in model.params:
        kind = (
            "random walk"
            if name in dm.random_walk
            else ("constant + Schuler" if name in dm.schuler else "constant")
        )
        v, s = pa[name]["value"], pa[name]["sigma"]
        sig_text = "undetermined" if s is None else f"+- {_sigma_text(s)}"
        if pa[name].get("status") == "weak":
            kind += " (weak: sigma above the threshold)"
        print(f"  {name:10s} {v:10.2f} {sig_text:>14s}   {kind}")
    for name, sch in est.info["schuler"].items():
        print(
            f"  Schuler {name}: amplitude {sch['amplitude_arcsec']:.2f} arcsec "
            f"(sin {sch['sin_arcsec']:.2f}, cos {sch['cos_arcsec']:.2f})"
        )
    print(
        f"sky RMS {est.rms_arcsec:.3f} arcsec; noise {est.info['noise']}; "
        f"{len(est.rejected_rows)} sightings rejected; {est.info['n_knots']} knots; "
        f"{est.time_s:.2f} s"
    )
    for w in est.info["warnings"]:
        if getattr(args, "text_off", False):  # the report text is off: the warnings on stderr
            print(f"warning: {w}", file=sys.stderr)
        else:
            print(f"! {w}")


def _write_outputs(est: Estimate, args: Any) -> None:
    """``--series`` (the tracks as CSV) and ``--json``."""
    pa = est.params_arcsec()
    if args.series:
        cols: dict[str, Any] = {}
        names_series = list(est.series)
        if names_series:
            cols["t_s"] = [p["t_s"] for p in est.series[names_series[0]]]
            for n in names_series:
                cols[f"{n}_arcsec"] = [p["value"] for p in est.series[n]]
                cols[f"{n}_sigma_arcsec"] = [p["sigma"] for p in est.series[n]]
        import pandas as pd

        atomic_write_text(args.series, pd.DataFrame(cols).to_csv(index=False))
    if args.json:
        write_json(
            args.json,
            {
                "method": est.method,
                "session": args.session,
                "params": pa,
                "series": est.series,
                "info": est.info,
                "rejected_rows": est.rejected_rows,
                "history": est.history,
            },
        )


if __name__ == "__main__":
    from ..plumbing.allocator import tune_for_command

    tune_for_command()  # the command line's allocator settings (docs/compare.md)
    sys.exit(main())
