"""``--process NAME=gm2:auto``: a Gauss-Markov process's hyperparameters by restricted maximum
likelihood (issue 23; docs/drift.md, "Fitted hyperparameters").

The same criterion as ``--random-walk auto``'s drift search (:func:`inscal_fg.checks.reml`:
Harville's restricted likelihood of the constant fit linearized at its estimate, exact for the
linear-Gaussian model), with the process's knots as the random effects in place of one walk
value per pass. With z the constant fit's whitened residuals (n x 2, kept sightings), A their
Jacobian (n x 2 x k), D the sightings' interpolation columns of the processes' knot states and
Lambda(h) the processes' prior precision on their knots at hyperparameters h
(:func:`inscal_fg.process.chain_precision`, the information of the very factors the solve
adds), the noise variance sigma^2 (in units of the constant fit's s0^2) and ``Lambda' =
sigma^2 Lambda``:

    l(h, sigma^2) = -1/2 [(N - k) log sigma^2 + log |C| - log |Lambda'| + RSS / sigma^2],
    C = [[A^T A, A^T D], [D^T A, D^T D + Lambda']],  RSS = z^T z - c^T C^-1 c,  c = [A, D]^T z,

summed over the sessions of a joint run (each session its own constants: the processes run
within a session; the hyperparameters and sigma^2 are common). It is maximized over the log
of every free hyperparameter and of sigma^2 (L-BFGS-B, bounded); the uncertainty is the
curvature there: the inverse of the Hessian of -l in the logs (central differences), the
standard deviation of each log and its 95 % interval (a factor ``exp(1.96 sd)`` either way).
A hyperparameter at its bound has no interval (the curvature does not describe a boundary
maximum). ``lr_vs_constant`` is 2 (l_max - l_constant), the evidence for the processes over
constant terms.

The knot grid is fixed during the search (a likelihood on a changing grid is not one model):
``knot_s`` when given, else the kind's default at the starting value (a gm2's period from the
resonance periodogram of the constant fit's residuals, :func:`inscal_fg.resonance.
resonance_hint`; a gm1's tau a fifth of the span), refined once the fit lands well below it.
The dense system has one row per knot state: above :data:`MAX_STATES` the fit is refused
(give a larger ``knot_s``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..estimation.process import (
    KNOTS_PER_PERIOD,
    KNOTS_PER_TAU,
    ProcessSpec,
    chain_precision_blocks,
)
from ..model.frames import ARCSEC
from ..plumbing.errors import InputError
from .resonance import BAND_S, resonance_hint

MAX_STATES: int = 20000
"""The most knot states (over the sessions) of the likelihood system (banded: memory and time
grow as the states)."""
ZETA_BOUNDS = (0.02, 2.0)
SIGMA_BOUNDS_ARCSEC = (1e-3, 1e3)
NOISE_BOUNDS = (1e-4, 1e2)
"""sigma^2 in units of the constant fit's s0^2."""
HESSIAN_STEP: float = 0.02
"""The step (in the logs) of the central differences of the curvature."""
REGRID: float = 0.7
"""The knot grid is refined when the fitted period (tau) lands below this share of the one
the grid was made for."""
Z95: float = 1.959963984540054
FTOL_LOGLIK: float = 1e-4
"""The search stops when an iteration gains less log-likelihood than this (a change of
1e-4 moves no hyperparameter by a visible share of its standard deviation)."""


@dataclass
class Block:
    """One session's kept sightings, linearized at the constant fit: whitened Jacobian ``A``
    (n, 2, k), residuals ``z`` (n, 2), times ``t`` (n,), and for each process NAME the columns
    of ``A`` it makes processes (a name may stand for several labels)."""

    A: np.ndarray
    z: np.ndarray
    t: np.ndarray
    columns: dict[str, list[int]]


@dataclass
class _Design:
    """A block's likelihood system on a fixed knot grid, the knot states ordered by time (so
    that their block of C is banded): the band of ``D^T D`` (LAPACK lower storage), ``rhs =
    [D^T A, D^T z]`` (Fortran order), ``A^T A`` and ``A^T z``, z^T z, the residual count, k,
    and per chain (NAME, knot times, the band positions its prior's diagonal and lower blocks
    add to, and which of the diagonal blocks' entries are in the lower triangle)."""

    band: np.ndarray
    rhs: np.ndarray
    AtA: np.ndarray
    Atz: np.ndarray
    zz: float
    n_res: int
    k: int
    chains: list[tuple[str, np.ndarray, tuple, tuple, np.ndarray]]

    @property
    def states(self) -> int:
        return self.band.shape[1]


def _chain_columns(block: Block, dk: dict[str, float], states: dict[str, int]):
    """The interpolation columns D (sparse, 2n x states, chains one after another) and per
    chain (NAME, offset, knot times, states per knot)."""
    from scipy import sparse

    n = block.A.shape[0]
    rows, cols, vals = [], [], []
    chains = []
    off = 0
    for name, js in block.columns.items():
        st = states[name]
        for j in js:
            sees = np.flatnonzero(np.any(block.A[:, :, j] != 0, axis=1))
            if sees.size < 2:
                continue
            t = block.t[sees]
            t0, step = float(t.min()), float(dk[name])
            K = max(2, int(math.ceil((float(t.max()) - t0) / step - 1e-9)) + 1)
            tk = t0 + step * np.arange(K)
            a = np.clip(np.floor((t - t0) / step).astype(int), 0, K - 2)
            f = np.clip((t - tk[a]) / step, 0.0, 1.0)
            for comp in (0, 1):
                g = block.A[sees, comp, j]
                rows += [2 * sees + comp, 2 * sees + comp]
                cols += [off + a * st, off + (a + 1) * st]
                vals += [g * (1.0 - f), g * f]
            chains.append((name, off, tk, st))
            off += K * st
    if not chains:
        return None, []
    D = sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * n, off)
    )
    return D, chains


def _design(block: Block, dk: dict[str, float], states: dict[str, int]) -> _Design:
    """The block's system with each process on knots ``dk[name]`` apart from its first
    sighting (the sightings see the two knots around them, linear weights, as the solve's)."""
    n, _, k = block.A.shape
    A2 = block.A.reshape(2 * n, k)
    z2 = block.z.reshape(-1)
    D, chains = _chain_columns(block, dk, states)
    if D is None:
        raise InputError("--process ...:auto: no sightings see the process terms")
    S = D.shape[1]
    t_state = np.empty(S)
    c_state = np.empty(S, dtype=int)
    for c, (_, off, tk, st) in enumerate(chains):
        t_state[off : off + tk.size * st] = np.repeat(tk, st)
        c_state[off : off + tk.size * st] = c
    perm = np.lexsort((np.arange(S), c_state, t_state))  # new position -> old state
    pos = np.empty(S, dtype=int)
    pos[perm] = np.arange(S)
    H = (D.T @ D).tocoo()
    hi, hj = pos[H.row], pos[H.col]
    low = hi >= hj
    prior = []
    width = int(np.max(hi - hj)) if hi.size else 0
    for name, off, tk, st in chains:
        K = tk.size
        idx = pos[off + np.arange(K * st)].reshape(K, st)
        di, dj = idx[:, :, None] + 0 * idx[:, None, :], idx[:, None, :] + 0 * idx[:, :, None]
        sel = (di >= dj).reshape(-1)
        li = np.broadcast_to(idx[1:, :, None], (K - 1, st, st)).reshape(-1)
        lj = np.broadcast_to(idx[:-1, None, :], (K - 1, st, st)).reshape(-1)
        di, dj = di.reshape(-1)[sel], dj.reshape(-1)[sel]
        width = max(width, int(np.max(li - lj)), int(np.max(di - dj)))
        prior.append((name, tk, (di - dj, dj), (li - lj, lj), sel))
    band = np.zeros((width + 1, S))
    band[hi[low] - hj[low], hj[low]] = H.data[low]
    rhs = np.empty((S, k + 1), order="F")
    rhs[:, :k] = np.asarray(D.T @ A2)[perm]
    rhs[:, k] = (D.T @ z2)[perm]
    return _Design(band, rhs, A2.T @ A2, A2.T @ z2, float(z2 @ z2), int(z2.size), k, prior)


def _ridge(d: _Design) -> float:
    return 1e-9 * float(np.max(np.diag(d.AtA)))


def loglik(designs: list[_Design], specs: dict[str, ProcessSpec], s2: float) -> float:
    """l(h, sigma^2) of the module's docstring (``specs``' sigmas in rad), by
    :func:`inscal_fg.checks.arrow_solve` (the knot states' block banded)."""
    from .checks import arrow_solve

    total = 0.0
    sd = math.sqrt(s2)
    for d in designs:
        ab = d.band.copy()
        logdet_prior = 0.0
        for name, tk, (dr, dc), (lr, lc), sel in d.chains:
            spec = specs[name]
            diag, lower, lg = chain_precision_blocks(spec, tk, spec.sigma_arcsec / sd)
            ab[dr, dc] += diag.reshape(-1)[sel]
            ab[lr, lc] += lower.reshape(-1)
            logdet_prior += lg
        A = d.AtA + _ridge(d) * np.eye(d.k)
        got = arrow_solve(ab, d.rhs, A, d.Atz)
        if got is None:
            return -math.inf
        logdet, quad = got
        rss = max(d.zz - quad, 1e-300)
        total += (d.n_res - d.k) * math.log(s2) + logdet - logdet_prior + rss / s2
    return -0.5 * total


def loglik_constant(designs: list[_Design]) -> tuple[float, float]:
    """l of constant terms (no process; sigma^2 at its maximum) and that sigma^2."""
    dof, rss, logdet = 0, 0.0, 0.0
    for d in designs:
        H = d.AtA + _ridge(d) * np.eye(d.k)
        L = np.linalg.cholesky(H)
        logdet += 2.0 * float(np.sum(np.log(np.diag(L))))
        rss += max(d.zz - float(d.Atz @ np.linalg.solve(H, d.Atz)), 1e-300)
        dof += d.n_res - d.k
    s2 = rss / dof
    return -0.5 * (dof * math.log(s2) + logdet + dof), s2


@dataclass
class _Free:
    """The search's variables: (NAME or None for sigma^2, hyperparameter, lower, upper) in
    logs."""

    items: list[tuple[str | None, str, float, float]]


def _with(spec: ProcessSpec, key: str, value: float) -> ProcessSpec:
    if key == "period_s":
        return dataclasses.replace(spec, omega_n=2.0 * math.pi / value)
    if key == "sigma_arcsec":
        return dataclasses.replace(spec, sigma_arcsec=value * ARCSEC)
    return dataclasses.replace(spec, **{key: value})


def _value(spec: ProcessSpec, key: str) -> float:
    if key == "period_s":
        return float(spec.period_s)
    if key == "sigma_arcsec":
        return float(spec.sigma_arcsec) / ARCSEC
    return float(getattr(spec, key))


def _apply(specs: dict[str, ProcessSpec], free: _Free, u: np.ndarray):
    """The specs (sigmas in rad) and sigma^2 at the logs ``u``."""
    out = dict(specs)
    s2 = 1.0
    for (name, key, _, _), v in zip(free.items, u, strict=True):
        if name is None:
            s2 = math.exp(v)
        else:
            out[name] = _with(out[name], key, math.exp(v))
    return out, s2


def _spans(blocks: list[Block]) -> float:
    return max(float(b.t.max() - b.t.min()) for b in blocks if b.t.size)


def _start_period(blocks: list[Block], name: str, item: str) -> float:
    """A gm2's starting period: the resonance periodogram's peak over the band (the block
    with the strongest peak)."""
    best = None
    for b in blocks:
        h = resonance_hint(b.t, b.z * ARCSEC)
        if h.get("period_s") is not None and (best is None or h["statistic"] > best["statistic"]):
            best = h
    if best is None:
        raise InputError(
            f"--process {item}: the sessions (longest {_spans(blocks):.0f} s) are too short for "
            f"the resonance periodogram that starts the period's search (at least "
            f"{2 * BAND_S[1]:g} s): give period_s=S (e.g. {item.split(':')[0]}:auto,period_s=8)"
        )
    return float(best["period_s"])


def _bounds(key: str, dk: float, span: float) -> tuple[float, float]:
    """A free hyperparameter's search range (the grid's spacing ``dk`` bounds a period or
    tau from below: a knot grid cannot carry faster motion)."""
    if key == "zeta":
        return ZETA_BOUNDS
    if key == "sigma_arcsec":
        return SIGMA_BOUNDS_ARCSEC
    if key == "period_s":
        return (4.0 * dk, max(span, 8.0 * dk))
    return (dk, 50.0 * span)  # tau_s


def _internal(spec: ProcessSpec, values: dict[str, float]) -> ProcessSpec:
    """The spec in the search's units (sigma in rad) with the free ``values`` set."""
    s = dataclasses.replace(spec, sigma_arcsec=spec.sigma_arcsec * ARCSEC)
    for key, v in values.items():
        s = _with(s, key, v)
    return s


def _grid_key(spec: ProcessSpec) -> str:
    return "period_s" if spec.kind == "gm2" else "tau_s"


def _spacing(spec: ProcessSpec, knot_s: float | None) -> float:
    if knot_s is not None:
        return float(knot_s)
    if spec.kind == "gm2":
        return float(spec.period_s) / KNOTS_PER_PERIOD
    return float(spec.tau_s) / KNOTS_PER_TAU


def _check_size(designs: list[_Design], dk: dict[str, float], items: dict[str, str]) -> None:
    states = sum(d.states for d in designs)
    if states > MAX_STATES:
        worst = max(dk, key=lambda n: -dk[n])
        raise InputError(
            f"--process {items[worst]}: the fit of its hyperparameters would hold {states} knot "
            f"states (at most {MAX_STATES}); give a larger knot_s=S (e.g. "
            f"knot_s={dk[worst] * states / MAX_STATES:.2g}) or fix the period (period_s=S)"
        )


def _start(blocks: list[Block], specs: dict[str, ProcessSpec], items: dict[str, str]):
    """The search's starting values {(NAME, key): value} (sigma: scanned later)."""
    span = _spans(blocks)
    start: dict[tuple[str, str], float] = {}
    for name, spec in specs.items():
        for key in spec.auto:
            if key == "period_s":
                start[(name, key)] = _start_period(blocks, name, items[name])
            elif key == "zeta":
                start[(name, key)] = 0.2
            elif key == "tau_s":
                start[(name, key)] = span / 5.0
            else:
                start[(name, key)] = 1.0
    return start


def _objective(designs, cur, free, counter):
    def f(u: np.ndarray) -> float:
        counter[0] += 1
        sp, s2 = _apply(cur, free, u)
        v = loglik(designs, sp, s2)
        return 1e300 if not math.isfinite(v) else -v

    return f


def _search(designs, cur, free, u0):
    """L-BFGS-B from ``u0`` (logs), bounded: (u, -l, converged)."""
    from scipy.optimize import minimize

    counter = [0]
    f = _objective(designs, cur, free, counter)
    f0 = f(u0)  # stop when a step gains less than FTOL_LOGLIK of log-likelihood
    res = minimize(
        f, u0, method="L-BFGS-B", bounds=[(lo, hi) for _, _, lo, hi in free.items],
        options={"maxiter": 200, "eps": 1e-4, "ftol": FTOL_LOGLIK / max(abs(f0), 1.0),
                 "gtol": 1e-3},
    )  # fmt: skip
    return np.asarray(res.x, dtype=float), float(res.fun), bool(res.success), counter[0]


def _hessian(f, u: np.ndarray, h: float = HESSIAN_STEP) -> np.ndarray:
    """The Hessian of ``f`` at ``u`` by central differences (step ``h``)."""
    d = u.size
    H = np.zeros((d, d))
    f0 = f(u)
    for i in range(d):
        e = np.zeros(d)
        e[i] = h
        H[i, i] = (f(u + e) - 2.0 * f0 + f(u - e)) / h**2
        for j in range(i):
            g = np.zeros(d)
            g[j] = h
            H[i, j] = H[j, i] = (f(u + e + g) - f(u + e - g) - f(u - e + g) + f(u - e - g)) / (
                4.0 * h * h
            )
    return H


def _items(specs: dict[str, ProcessSpec]) -> dict[str, str]:
    """Each process as the messages name it: ``tilt_bow=gm2:auto``."""
    return {n: f"{n}={s.kind}:auto" if s.auto else f"{n}={s.kind}" for n, s in specs.items()}


def fit_processes(
    blocks: list[Block], specs: dict[str, ProcessSpec], items: dict[str, str] | None = None
) -> tuple[dict[str, ProcessSpec], dict[str, Any]]:
    """The specs with every ``auto`` hyperparameter fitted (``fit`` their record: values,
    the standard deviation of each log from the curvature, 95 % intervals, the bounds hit,
    the likelihood ratio against constant terms) and the run's summary ``{"text", "names"}``
    (the JSON's ``model.auto.process``). ``items``: each NAME's option text, for messages."""
    items = items or _items(specs)
    if not blocks:
        raise InputError(
            f"--process {', '.join(items.values())}: no session has kept sightings with a "
            "Jacobian to fit the hyperparameters on"
        )
    span = _spans(blocks)
    start = _start(blocks, specs, items)
    grid_for: dict[str, float] = {}
    evals = 0
    for _round in range(3):
        cur = {n: _internal(s, {k: start[(n, k)] for k in s.auto}) for n, s in specs.items()}
        dk = {n: _spacing(cur[n], specs[n].knot_s) for n in specs}
        for n in specs:
            grid_for[n] = _value(cur[n], _grid_key(cur[n]))
        designs = [_design(b, dk, {n: s.states for n, s in specs.items()}) for b in blocks]
        _check_size(designs, dk, items)
        free = _Free([(None, "noise", *np.log(NOISE_BOUNDS))])
        for n, s in specs.items():
            for key in s.auto:
                free.items.append((n, key, *np.log(_bounds(key, dk[n], span))))
        if _round == 0:
            _scan_sigma(designs, cur, free, start)
        u0 = np.array([0.0] + [math.log(start[(n, k)]) for n, k, _, _ in free.items[1:]])
        u0 = np.clip(u0, [lo for *_, lo, _ in free.items], [hi for *_, hi in free.items])
        u, fmin, ok, n_eval = _search(designs, cur, free, u0)
        evals += n_eval
        for (n, key, _, _), v in zip(free.items[1:], u[1:], strict=True):
            start[(n, key)] = math.exp(v)
        regrid = [
            n for n, s in specs.items()
            if s.knot_s is None and _grid_key(s) in s.auto
            and start[(n, _grid_key(s))] < REGRID * grid_for[n]
        ]  # fmt: skip
        if not regrid:
            break
    counter = [0]
    H = _hessian(_objective(designs, cur, free, counter), u)
    evals += counter[0]
    l0, _ = loglik_constant(designs)
    return _records(specs, free, u, H, -fmin, l0, dk, ok, evals)


def _scan_sigma(designs, cur, free, start) -> None:
    """The free sigmas' start: the best of a coarse scan (every free sigma alike)."""
    names = [n for n, key, _, _ in free.items if key == "sigma_arcsec"]
    if not names:
        return
    best = (-math.inf, 1.0)
    for g in np.geomspace(0.1, 30.0, 9):
        sp = {n: (_with(s, "sigma_arcsec", g) if n in names else s) for n, s in cur.items()}
        v = loglik(designs, sp, 1.0)
        if v > best[0]:
            best = (v, float(g))
    for n in names:
        start[(n, "sigma_arcsec")] = best[1]


def _records(specs, free, u, H, lmax, l0, dk, ok, evals):
    """The fitted specs (arcsec) and their records (see :func:`fit_processes`)."""
    d = u.size
    at_bound = [
        abs(v - lo) < 1e-6 or abs(v - hi) < 1e-6
        for v, (_, _, lo, hi) in zip(u, free.items, strict=True)
    ]
    inner = [i for i in range(d) if not at_bound[i]]
    sd = np.full(d, math.nan)
    try:
        Hi = np.linalg.inv(H[np.ix_(inner, inner)])
        if np.all(np.diag(Hi) > 0) and np.all(np.linalg.eigvalsh(H[np.ix_(inner, inner)]) > 0):
            sd[inner] = np.sqrt(np.diag(Hi))
    except np.linalg.LinAlgError:
        pass
    noise = math.sqrt(math.exp(u[0]))
    out: dict[str, ProcessSpec] = {}
    texts = []
    lr = 2.0 * (lmax - l0)
    for name, spec in specs.items():
        if not spec.auto:
            out[name] = spec
            continue
        values, sig_ln, interval, bound = {}, {}, {}, []
        for i, (n, key, _, _) in enumerate(free.items):
            if n != name:
                continue
            v = math.exp(u[i])
            values[key] = v
            ok_sd = math.isfinite(sd[i])
            sig_ln[key] = float(sd[i]) if ok_sd else None
            interval[key] = (
                [v * math.exp(-Z95 * sd[i]), v * math.exp(Z95 * sd[i])] if ok_sd else None
            )
            if at_bound[i]:
                bound.append(key)
        fitted = spec
        for key, v in values.items():
            fitted = _with(fitted, key, v)
        fitted = dataclasses.replace(fitted, sigma_arcsec=values.get("sigma_arcsec",
                                     spec.sigma_arcsec), knot_s=dk[name])  # fmt: skip
        rec = {
            "method": "restricted maximum likelihood (the constant fit linearized; docs/drift.md)",
            "free": list(spec.auto),
            "values": values,
            "sigma_ln": sig_ln,
            "interval_95": interval,
            "at_bound": bound,
            "lr_vs_constant": lr,
            "noise_scale": noise,
            "converged": ok,
            "evaluations": int(evals),
        }
        out[name] = dataclasses.replace(fitted, fit=rec)
        texts.append(f"{name} {spec.kind}: " + ", ".join(
            f"{k} {values[k]:.3g}" + (f" (95 % {interval[k][0]:.3g}-{interval[k][1]:.3g})"
                                      if interval[k] else " (at its bound)" if k in bound
                                      else " (flat likelihood)")
            for k in spec.auto))  # fmt: skip
    text = "; ".join(texts) + f"; 2 x log-likelihood ratio against constant terms {lr:.1f}"
    return out, {"text": text, "names": [n for n in specs if specs[n].auto]}


def auto_single(session: Any, est: Any, process: dict[str, ProcessSpec]):
    """:func:`fit_processes` on one session's constant fit ``est`` (the factor graph's)."""
    from . import checks as ck

    items = _items(process)
    fr = ck.fit_residuals(session, est)
    if fr.A is None:
        raise InputError("--process ...:auto: the constant fit has no Jacobian (a random walk)")
    params = list(est.model.params)
    cols = {}
    for name in process:
        if name not in params:
            raise InputError(
                f"--process {items[name]}: {name} is not an estimated parameter; estimated: "
                f"{' '.join(params)}"
            )
        cols[name] = [params.index(name)]
    return fit_processes([Block(fr.A, fr.z, fr.t_s, cols)], process, items)


def auto_joint(est: Any, sessions: list[Any], process: dict[str, ProcessSpec]):
    """:func:`fit_processes` on a joint constant fit: one block per session (its kept
    sightings, the labels each name stands for among its columns)."""
    from .joint_checks import session_views

    blocks = []
    labels = {n: est.plan.expand(n, "--process") for n in process}
    for v in session_views(est, sessions):
        kept = np.flatnonzero(v.kept)
        if v.J is None or kept.size < 2:
            continue
        order = kept[np.argsort(v.session.t_s[kept], kind="stable")]
        z = v.r[order] / (v.sig[order] * v.J_s0)
        cols = {n: [v.cols.index(q) for q in qs if q in v.cols] for n, qs in labels.items()}
        blocks.append(Block(v.J[order], z, np.asarray(v.session.t_s)[order], cols))
    return fit_processes(blocks, process)
