"""Gauss-Markov processes of time-varying terms: dynamic deck flexure (issue 23; docs/drift.md).

A term declared a process (``--process tilt_bow=gm2:zeta=0.1,period_s=8,sigma_arcsec=5``) is
its constant (the static mounting value, keeping its meaning) plus a zero-mean stationary
process on knots:

* ``gm1`` (first-order Gauss-Markov, an INS bias): ``dx = -x/tau dt + w``, steady-state sigma
  ``s``. Between knots ``dt`` apart, exactly: ``x_b = phi x_a + e``, ``phi = exp(-dt/tau)``,
  ``e ~ N(0, s^2 (1 - phi^2))``.
* ``gm2`` (second-order Gauss-Markov, the ship-deformation model): ``x'' + 2 zeta wn x' +
  wn^2 x = w``, white ``w`` of intensity ``q = 4 zeta wn^3 s^2`` (so that var x = s^2), two
  states per knot ``[x, x']``. Between knots, exactly: ``F = expm(A dt)`` and ``Qd`` from Van
  Loan's matrix exponential; the steady state is ``P = diag(s^2, wn^2 s^2)`` (so ``Qd = P -
  F P F^T``, the closed form the tests check the Van Loan one against).

The first knot has the steady-state prior (the process is zero-mean: it cannot take the
constant's place), every further knot a between-factor; a sighting sees the constant plus
the process's value linearly interpolated between the two knots around it. The factors are
linear: GTSAM ``JacobianFactor`` s (whitened) on the knot keys (1-D vectors, rad), carried
into the nonlinear graph by ``LinearContainerFactor`` at zero (so they are exactly
``A v - b``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..model.frames import ARCSEC
from ..plumbing.errors import EstimationError, InputError

KINDS = ("gm1", "gm2")
KNOTS_PER_PERIOD: int = 16
"""Default knot spacing of a gm2 process: its natural period / 16 (linear interpolation of a
sinusoid at 16 knots per period is within 2 % of its amplitude)."""
KNOTS_PER_TAU: int = 10
"""Default knot spacing of a gm1 process: tau / 10."""

_KEYS = {
    "gm1": {"tau_s", "sigma_arcsec", "knot_s"},
    "gm2": {"zeta", "period_s", "omega_n", "sigma_arcsec", "knot_s"},
}
HYPERPARAMETERS = {"gm1": ("tau_s", "sigma_arcsec"), "gm2": ("zeta", "period_s", "sigma_arcsec")}
"""The hyperparameters ``auto`` can fit (by restricted maximum likelihood:
:mod:`inscal_fg.diagnostics.process_auto`), per kind."""
_EXAMPLE = {
    "gm1": "ins_roll=gm1:tau_s=600,sigma_arcsec=3",
    "gm2": "tilt_bow=gm2:zeta=0.1,period_s=8,sigma_arcsec=5",
}


@dataclass(frozen=True)
class ProcessSpec:
    """One term's process: ``kind`` (gm1 | gm2), ``sigma_arcsec`` (steady state), ``tau_s``
    (gm1), ``zeta`` and ``omega_n`` (rad/s; gm2) and the knot spacing ``knot_s`` (None: the
    default of the kind). ``auto``: the hyperparameters to fit (``--process NAME=gm2:auto``;
    their values here are NaN until :mod:`inscal_fg.diagnostics.process_auto` fits them),
    ``fit``: that fit's record for the JSON (None: given)."""

    kind: str
    sigma_arcsec: float
    tau_s: float | None = None
    zeta: float | None = None
    omega_n: float | None = None
    knot_s: float | None = None
    auto: tuple[str, ...] = ()
    fit: dict[str, Any] | None = field(default=None, compare=False, hash=False)

    @property
    def states(self) -> int:
        return 1 if self.kind == "gm1" else 2

    @property
    def period_s(self) -> float | None:
        return None if self.omega_n is None else 2.0 * math.pi / self.omega_n

    def spacing(self) -> float:
        """The knot spacing (s): given, or the kind's default."""
        if self.knot_s is not None:
            return float(self.knot_s)
        if self.kind == "gm1":
            return float(self.tau_s) / KNOTS_PER_TAU
        return float(self.period_s) / KNOTS_PER_PERIOD

    def transition(self, dt: float, sigma: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(F, Qd)`` of one step of ``dt`` seconds (exact), for steady-state ``sigma``
        (default ``sigma_arcsec``, in whatever unit it is given)."""
        s = self.sigma_arcsec if sigma is None else sigma
        if self.kind == "gm1":
            return gm1_discrete(float(self.tau_s), s, dt)
        return gm2_discrete(float(self.zeta), float(self.omega_n), s, dt)

    def steady(self, sigma: float | None = None) -> np.ndarray:
        """The steady-state covariance of the states."""
        s = self.sigma_arcsec if sigma is None else sigma
        if self.kind == "gm1":
            return np.array([[s * s]])
        return gm2_steady(float(self.omega_n), s)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "sigma_arcsec": float(self.sigma_arcsec)}
        if self.kind == "gm1":
            out["tau_s"] = float(self.tau_s)
        else:
            out.update(
                zeta=float(self.zeta), omega_n_rad_s=float(self.omega_n), period_s=self.period_s
            )
        out["knot_s"] = self.spacing()
        out["fitted"] = self.fit is not None  # False: given by the option
        if self.fit is not None:
            out["fit"] = self.fit
        return out


def gm1_discrete(tau: float, sigma: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """First-order Gauss-Markov over ``dt``: ``phi = exp(-dt/tau)``, ``Q = s^2 (1 - phi^2)``."""
    phi = math.exp(-dt / tau)
    return np.array([[phi]]), np.array([[sigma * sigma * (1.0 - phi * phi)]])


def gm2_system(zeta: float, omega_n: float) -> np.ndarray:
    """The continuous system matrix of ``[x, x']``."""
    return np.array([[0.0, 1.0], [-omega_n * omega_n, -2.0 * zeta * omega_n]])


def gm2_intensity(zeta: float, omega_n: float, sigma: float) -> float:
    """The white-noise intensity that gives var x = sigma^2: ``4 zeta wn^3 sigma^2``."""
    return 4.0 * zeta * omega_n**3 * sigma * sigma


def gm2_steady(omega_n: float, sigma: float) -> np.ndarray:
    """The steady-state covariance of ``[x, x']``: ``diag(s^2, wn^2 s^2)`` (the Lyapunov
    equation's solution; x and x' are uncorrelated in steady state)."""
    return np.diag([sigma * sigma, (omega_n * sigma) ** 2])


def gm2_discrete(
    zeta: float, omega_n: float, sigma: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(F, Qd)`` of the second-order process over ``dt``, exactly: Van Loan's exponential of
    ``[[-A, G q G^T], [0, A^T]] dt`` gives ``F = expm(A dt)`` and ``Qd = F (upper right)``."""
    from scipy.linalg import expm

    A = gm2_system(zeta, omega_n)
    Gq = np.array([[0.0, 0.0], [0.0, gm2_intensity(zeta, omega_n, sigma)]])
    M = np.zeros((4, 4))
    M[:2, :2] = -A
    M[:2, 2:] = Gq
    M[2:, 2:] = A.T
    E = expm(M * dt)
    F = E[2:, 2:].T
    Q = F @ E[:2, 2:]
    return F, 0.5 * (Q + Q.T)


def _number(name: str, key: str, text: str, item: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"--process {item!r}: {key}={text!r} must be a positive number")
    return v


def parse_process(items: Sequence[str], allow_auto: bool = False) -> dict[str, ProcessSpec]:
    """``--process NAME=KIND:KEY=VALUE,...`` (repeatable) as ``{NAME: ProcessSpec}``; NAME is a
    parameter name or a label (``tilt_bow@T1``). InputError (one line, the fix) for anything
    else. ``auto`` (``gm2:auto``, ``gm2:auto,period_s=8``, ``gm1:tau_s=auto,sigma_arcsec=3``):
    the hyperparameters not given (or given as ``auto``) are fitted by compare
    (:mod:`inscal_fg.diagnostics.process_auto`); refused where ``allow_auto`` is False (the
    simulator needs them given)."""
    out: dict[str, ProcessSpec] = {}
    for item in items:
        name, eq, rest = item.partition("=")
        kind, colon, body = rest.partition(":")
        name, kind = name.strip(), kind.strip().lower()
        if not eq or not name or kind not in KINDS:
            raise InputError(
                f"--process {item!r}: not NAME=gm1:... or NAME=gm2:...; e.g. --process "
                f"{_EXAMPLE['gm2']} or --process {_EXAMPLE['gm1']}"
            )
        parts = [p for p in body.split(",") if p.strip()] if colon else []
        auto_all = any(p.strip().lower() == "auto" for p in parts)
        auto_keys = [p.partition("=")[0].strip() for p in parts
                     if p.partition("=")[2].strip().lower() == "auto"]  # fmt: skip
        if (auto_all or auto_keys) and not allow_auto:
            raise InputError(
                f"--process {item!r}: 'auto' hyperparameters are fitted by compare only; give "
                f"them here, e.g. --process {_EXAMPLE[kind]}"
            )
        vals: dict[str, float] = {}
        for part in parts:
            if part.strip().lower() == "auto":
                continue
            key, eq2, text = part.partition("=")
            key = key.strip()
            if key in auto_keys and key not in HYPERPARAMETERS[kind]:
                raise InputError(
                    f"--process {item!r}: {key}=auto: only {', '.join(HYPERPARAMETERS[kind])} "
                    f"can be fitted; give {key} a number"
                )
            if key in auto_keys:
                if key in vals or f"{key}:auto" in vals:
                    raise InputError(f"--process {item!r}: {key} given twice")
                vals[f"{key}:auto"] = math.nan
                continue
            if not eq2 or key not in _KEYS[kind]:
                raise InputError(
                    f"--process {item!r}: {key!r} is not a {kind} setting; give "
                    f"{', '.join(sorted(_KEYS[kind]))} (e.g. {_EXAMPLE[kind]})"
                )
            if key in vals:
                raise InputError(f"--process {item!r}: {key} given twice")
            vals[key] = _number(name, key, text.strip(), item)
        if name in out:
            raise InputError(f"--process {name!r} given twice; give one process per term")
        if auto_all or auto_keys:
            out[name] = _auto_spec(kind, vals, item)
        else:
            out[name] = _spec(kind, vals, item)
    return out


def _auto_spec(kind: str, vals: dict[str, float], item: str) -> ProcessSpec:
    """A spec whose hyperparameters not given are to be fitted (NaN until then)."""
    given = {k: v for k, v in vals.items() if not k.endswith(":auto")}
    if "omega_n" in given and ("period_s" in given or "period_s:auto" in vals):
        raise InputError(
            f"--process {item!r}: give the natural frequency once, period_s=S or omega_n=RAD_S"
        )
    if "omega_n" in given:
        given["period_s"] = 2.0 * math.pi / given.pop("omega_n")
    free = tuple(k for k in HYPERPARAMETERS[kind] if k not in given)
    if not free:
        raise InputError(
            f"--process {item!r}: auto with every hyperparameter given: drop auto (nothing to fit)"
        )
    sigma = given.get("sigma_arcsec", math.nan)
    knot = given.get("knot_s")
    if kind == "gm1":
        return ProcessSpec("gm1", sigma, tau_s=given.get("tau_s", math.nan), knot_s=knot,
                           auto=free)  # fmt: skip
    period = given.get("period_s", math.nan)
    return ProcessSpec("gm2", sigma, zeta=given.get("zeta", math.nan),
                       omega_n=2.0 * math.pi / period, knot_s=knot, auto=free)  # fmt: skip


def _spec(kind: str, vals: dict[str, float], item: str) -> ProcessSpec:
    need = ["sigma_arcsec"] + (["tau_s"] if kind == "gm1" else ["zeta"])
    if kind == "gm2" and ("period_s" in vals) == ("omega_n" in vals):
        raise InputError(
            f"--process {item!r}: give the natural frequency once, period_s=S or omega_n=RAD_S"
        )
    missing = [k for k in need if k not in vals]
    if missing:
        raise InputError(
            f"--process {item!r}: {', '.join(missing)} missing; e.g. --process {_EXAMPLE[kind]}"
        )
    if kind == "gm1":
        return ProcessSpec("gm1", vals["sigma_arcsec"], tau_s=vals["tau_s"],
                           knot_s=vals.get("knot_s"))  # fmt: skip
    wn = vals["omega_n"] if "omega_n" in vals else 2.0 * math.pi / vals["period_s"]
    return ProcessSpec("gm2", vals["sigma_arcsec"], zeta=vals["zeta"], omega_n=wn,
                       knot_s=vals.get("knot_s"))  # fmt: skip


def linear_factor(keys: Sequence[int], A: np.ndarray) -> Any:
    """The whitened linear factor ``A v`` (b = 0, unit noise) on scalar ``keys`` as a GTSAM
    ``JacobianFactor`` carried by a ``LinearContainerFactor`` linearized at zero (exactly
    linear in the nonlinear graph, evaluated in C++). The python constructors of
    ``JacobianFactor`` take at most three keys; a gm2 between-factor has four (two knots of two
    states): it is made as the marginal of an auxiliary 2-vector ``z`` with the two 3-key
    factors ``z + sqrt(2) A_a s_a`` and ``-z + sqrt(2) A_b s_b`` (eliminating ``z`` leaves
    exactly ``||A_a s_a + A_b s_b||^2``; tests/test_process.py checks the matrix)."""
    import gtsam  # (here: parsing the option, from compare, loads no GTSAM)

    ks = [int(k) for k in keys]
    A = np.ascontiguousarray(A, dtype=float)
    rows = A.shape[0]
    unit = gtsam.noiseModel.Unit.Create(rows)
    b = np.zeros(rows)
    if len(ks) <= 3:
        pairs = [x for c, k in enumerate(ks) for x in (k, A[:, [c]])]
        jf = gtsam.JacobianFactor(*pairs, b, unit)
    elif len(ks) <= 6:
        z = gtsam.symbol("z", 0)  # (eliminated here: never a key of the problem)
        half = (len(ks) + 1) // 2
        r2 = math.sqrt(2.0)
        gfg = gtsam.GaussianFactorGraph()
        for sign, part in ((1.0, range(half)), (-1.0, range(half, len(ks)))):
            pairs = [x for c in part for x in (ks[c], r2 * A[:, [c]])]
            gfg.add(gtsam.JacobianFactor(z, sign * np.eye(rows), *pairs, b, unit))
        order = gtsam.Ordering()
        order.push_back(z)
        _, rest = gfg.eliminatePartialSequential(order)
        jf = gtsam.JacobianFactor(rest.at(0))
    else:
        raise ValueError(f"a linear factor on {len(ks)} scalar keys (at most 6)")
    zero = gtsam.Values()
    for k in ks:
        zero.insert(k, np.zeros(1))
    return gtsam.LinearContainerFactor(jf, zero)


def _whiten(Q: np.ndarray) -> np.ndarray:
    """``W`` with ``W Q W^T = I`` (the inverse of Q's Cholesky factor)."""
    return np.linalg.inv(np.linalg.cholesky(Q))


def chain_blocks(spec: ProcessSpec, t_knots: np.ndarray, sigma: float) -> list[np.ndarray]:
    """The whitened rows of the process prior on its knots' states, one block per factor:
    the first the steady-state prior on knot 0 (columns: knot 0's states), each further one
    the between-factor ``W (s_r+1 - F s_r)`` of knots r, r+1 (columns: knot r's states, then
    knot r+1's), ``W`` the whitening of the step's ``Qd``."""
    out = [_whiten(spec.steady(sigma))]
    for dt in np.diff(np.asarray(t_knots, dtype=float)):
        if not dt > 0:
            raise ValueError("knot times must increase")
        F, Q = spec.transition(float(dt), sigma)
        W = _whiten(Q)
        out.append(np.hstack([-W @ F, W]))
    return out


def chain_precision_blocks(
    spec: ProcessSpec, t_knots: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """The information of :func:`chain_blocks`' factors (the process prior's precision on its
    knots) as its block tridiagonal parts: ``diag`` (knots, states, states), ``lower``
    (knots - 1, states, states: the block of knot r + 1's row and knot r's column), and its
    log-determinant ``log |Lambda| = -log |P| - sum log |Qd_r|`` (the stacked whitened
    blocks are square and block lower bidiagonal: their determinant is the product of the
    W's). The transition of each distinct step is computed once (equal spacing: one)."""
    t = np.asarray(t_knots, dtype=float)
    s, K = spec.states, t.size
    dts = np.diff(t)
    if not np.all(dts > 0):
        raise ValueError("knot times must increase")
    steps, inv = np.unique(np.round(dts, 12), return_inverse=True)
    FQF, Qi, QiF = (np.empty((steps.size, s, s)) for _ in range(3))
    lq = np.empty(steps.size)
    for u, dt in enumerate(steps):
        F, Q = spec.transition(float(dt), sigma)
        Qi[u] = np.linalg.inv(Q)
        QiF[u] = Qi[u] @ F
        FQF[u] = F.T @ QiF[u]
        lq[u] = np.linalg.slogdet(Q)[1]
    P = spec.steady(sigma)
    diag = np.zeros((K, s, s))
    diag[0] = np.linalg.inv(P)
    diag[:-1] += FQF[inv]
    diag[1:] += Qi[inv]
    logdet = -float(np.linalg.slogdet(P)[1]) - float(np.sum(lq[inv]))
    return diag, -QiF[inv], logdet


def chain_precision(
    spec: ProcessSpec, t_knots: np.ndarray, sigma: float
) -> tuple[np.ndarray, float]:
    """:func:`chain_precision_blocks` as one dense matrix ((knots x states) square, the
    states of a knot together) and its log-determinant."""
    diag, lower, logdet = chain_precision_blocks(spec, t_knots, sigma)
    K, s = diag.shape[0], diag.shape[1]
    L = np.zeros((K * s, K * s))
    for r in range(K):
        L[r * s : (r + 1) * s, r * s : (r + 1) * s] = diag[r]
    for r in range(K - 1):
        L[(r + 1) * s : (r + 2) * s, r * s : (r + 1) * s] = lower[r]
        L[r * s : (r + 1) * s, (r + 1) * s : (r + 2) * s] = lower[r].T
    return L, logdet


def chain_factors(
    spec: ProcessSpec, pos: np.ndarray, keys: Sequence[int], t_knots: np.ndarray, sigma: float
) -> tuple[list[Any], list[tuple[list[int], np.ndarray]]]:
    """The GTSAM factors of a process on knots whose states are at key positions ``pos``
    ((knots, states); ``keys`` the layout's keys), steady-state ``sigma`` (rad); and the same
    factors as ``(key positions, whitened A)`` (the share of the unknowns they determine)."""
    facs, dense = [], []
    for r, A in enumerate(chain_blocks(spec, t_knots, sigma)):
        ps = [int(p) for p in (pos[0] if r == 0 else np.concatenate([pos[r - 1], pos[r]]))]
        facs.append(linear_factor([keys[p] for p in ps], A))
        dense.append((ps, A))
    return facs, dense


def _round(x: float) -> str:
    """A knot spacing to suggest: ``x`` rounded up to two significant digits."""
    e = math.floor(math.log10(x)) - 1
    return f"{math.ceil(x / 10**e) * 10**e:.6g}"


def sample(spec: ProcessSpec, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A draw of the stationary process's value x at increasing times ``t`` (exact: the steady
    state at the first time, the exact transition between times)."""
    t = np.asarray(t, dtype=float)
    n = spec.states
    L0 = np.linalg.cholesky(spec.steady())
    s = L0 @ rng.standard_normal(n)
    out = np.empty(t.size)
    out[0] = s[0]
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    for i in range(1, t.size):
        dt = round(float(t[i] - t[i - 1]), 12)
        if dt not in cache:
            F, Q = spec.transition(dt)
            cache[dt] = (F, np.linalg.cholesky(Q))
        F, L = cache[dt]
        s = F @ s + L @ rng.standard_normal(n)
        out[i] = s[0]
    return out


def add_processes(
    plan: Any,
    layout: Any,
    t_s: np.ndarray,
    process: dict[str, ProcessSpec],
    walks: dict[str, Any],
) -> None:
    """Make the process labels constants plus knot tracks in ``layout`` (in place) and record
    them in ``walks`` (:func:`inscal_fg.joint._random_walks`' dict): the constant keeps its
    key, every session of the label gets its own knot grid (a process runs within a session;
    a label shared by sessions shares its constant), the states' keys appended (``f{n}``), the
    sightings' columns (the two knots around each, linear weights) appended to the term's
    index. ``walks["factors"]`` gets the process factors, ``walks["dense"]`` their
    ``(key positions, whitened A)``, ``walks["process"]`` ``{label position: {"spec",
    "sessions": [(session number, knot times, (knots, states) key positions)]}}``, and
    ``walks["T"]`` columns for the new keys (zero: the label is its constant)."""
    import gtsam

    from ..model.limits import MAX_JOINT_KNOTS_ENV, max_joint_knots

    walks.setdefault("dense", [])
    walks.setdefault("process", {})
    names = walks["names"]
    chosen: dict[int, ProcessSpec] = {}
    for name, spec in process.items():
        for q in plan.expand(name, "--process"):
            if q in walks["knots"]:
                raise InputError(
                    f"--process {name}: {plan.names[q]} is a random walk already; give one of "
                    "--random-walk and --process for it"
                )
            if q in chosen:
                raise InputError(f"--process {name}: {plan.names[q]} has a process already")
            chosen[q] = spec
    # the knots of every process counted and bounded before any key is made
    grids: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {}
    n_states = []
    for q, spec in chosen.items():
        j = plan.model.params.index(plan.parts[q][0])
        cp = plan.copy[j]
        rows = np.flatnonzero(cp == q)
        for m in range(plan.n_sessions):
            a, b = plan.offsets[m], plan.offsets[m + 1]
            s = rows[(rows >= a) & (rows < b)]
            if not s.size:
                continue
            t = t_s[s]
            t0, t1 = float(t.min()), float(t.max())
            dk = spec.spacing()
            n_knot = max(2, int(math.ceil((t1 - t0) / dk - 1e-9)) + 1)
            tk = t0 + dk * np.arange(n_knot)
            grids.setdefault(q, []).append((m + 1, tk, s))
            n_states.append(n_knot * spec.states)
    if not grids:
        return
    states = int(sum(n_states))
    bound = max_joint_knots()
    if states > bound:
        raise InputError(
            f"--process: {states} knot states over the sessions exceed the bound of {bound} "
            f"(dense over every key); give a larger knot_s=S in --process (e.g. knot_s="
            f"{_round(max(spec.spacing() for spec in chosen.values()) * states / bound)}), "
            f"fewer processes or shorter sessions (or raise the bound with {MAX_JOINT_KNOTS_ENV})"
        )
    unknowns = plan.k + sum(len(v[0]) for v in walks["knots"].values()) + states
    if 2 * t_s.size <= unknowns:
        raise EstimationError(
            f"{t_s.size:,} sightings give {2 * t_s.size:,} residuals for {unknowns:,} unknowns "
            "(the processes' knot states among them); give a larger knot_s=S in --process, "
            "fewer processes or more sightings"
        )
    extra_cols: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    n = t_s.size
    for q, sessions in grids.items():
        spec = chosen[q]
        j = plan.model.params.index(plan.parts[q][0])
        if j not in extra_cols:
            extra_cols[j] = (np.zeros((n, 2), dtype=int) + q, np.zeros((n, 2)))
        idx, w = extra_cols[j]
        rec = []
        for m, tk, s in sessions:
            pos = np.empty((tk.size, spec.states), dtype=int)
            for r in range(tk.size):
                for c in range(spec.states):
                    pos[r, c] = len(layout.keys)
                    layout.keys.append(gtsam.symbol("f", len(layout.keys)))
                    state = "" if c == 0 else "'"
                    sess = f"#{m}" if plan.n_sessions > 1 and plan.parts[q][2] is None else ""
                    names.append(f"{plan.names[q]}{sess}{state}[t={tk[r]:.3f}s]")
            dk = tk[1] - tk[0]
            a = np.clip(np.floor((t_s[s] - tk[0]) / dk).astype(int), 0, tk.size - 2)
            f = np.clip((t_s[s] - tk[a]) / dk, 0.0, 1.0)
            idx[s, 0], idx[s, 1] = pos[a, 0], pos[a + 1, 0]
            w[s, 0], w[s, 1] = 1.0 - f, f
            facs, dense = chain_factors(spec, pos, layout.keys, tk, spec.sigma_arcsec * ARCSEC)
            walks["factors"] += facs
            walks["dense"] += dense
            rec.append((m, tk, pos))
        walks["process"][q] = {"spec": spec, "sessions": rec}
    for j, (idx, w) in extra_cols.items():
        ix0, w0 = layout.index[j], layout.weight[j]
        if isinstance(ix0, int | np.integer):
            ix0 = np.full((n, 1), int(ix0))
            w0 = np.full((n, 1), float(w0))
        layout.index[j] = np.hstack([np.asarray(ix0), idx])
        layout.weight[j] = np.hstack([np.asarray(w0, dtype=float), w])
    layout.labels = names
    T = walks["T"]
    walks["T"] = np.hstack([T, np.zeros((T.shape[0], len(layout.keys) - T.shape[1]))])


def tracks(
    walks: dict[str, Any], names: Sequence[str], v: np.ndarray, C: np.ndarray
) -> dict[str, dict[str, Any]]:
    """Every process label's answer: ``{label: {"process": its settings (JSON), "constant":
    {value, sigma} arcsec, "series": [{t_s, value, sigma, session}]}}``, the series being the
    term (constant + process) at each knot with its sigma (the constant's and the process's
    covariance both), arcsec; ``v``, ``C`` the keys' values and covariance (rad, rad^2)."""
    out: dict[str, dict[str, Any]] = {}
    for q, rec in (walks or {}).get("process", {}).items():
        sd_c = math.sqrt(max(float(C[q, q]), 0.0))
        series = []
        for m, tk, pos in rec["sessions"]:
            p = pos[:, 0]
            var = C[q, q] + C[p, p] + 2.0 * C[q, p]
            val = (v[q] + v[p]) / ARCSEC
            sd = np.sqrt(np.clip(var, 0.0, None)) / ARCSEC
            series += [
                {"t_s": float(t), "value": float(a), "sigma": float(e), "session": int(m)}
                for t, a, e in zip(tk, val, sd, strict=True)
            ]
        out[names[q]] = {
            "process": rec["spec"].to_json(),
            "constant": {"value": float(v[q] / ARCSEC), "sigma": sd_c / ARCSEC},
            "series": series,
        }
    return out
