"""What a session can and cannot tell: the information matrix examined before the answer is
trusted.

The Fisher information of the constant parameters is ``F = sum_i J_i^T Sigma_i^-1 J_i`` (+ the
priors' ``1/sigma^2`` on the diagonal), ``J_i`` the (2, k) Jacobian of sighting i's sky residual
(:func:`inscal_fg.frames.residual_and_jacobian`) at the estimate (or, for planning, at the
assumed truth). It needs no readings, only geometry and noise: the Cramer-Rao bound is
``sqrt(diag(F^-1))``.

Method (:func:`analyze`): columns are normalized first, ``Fn = D F D`` with
``D = diag(1/sqrt(F_jj))``, so the eigen-decomposition measures collinearity independently of
units and of the number of sightings. An eigenvector ``v`` of ``Fn`` with eigenvalue ``lam`` is
the physical direction ``n = D v`` of parameter space; moving the parameters by ``t n`` changes
the fit by ``lam t^2`` (normalized units), so the 1-sigma extent of that direction, measured on
its largest loading, is ``max|D v| / sqrt(lam)``.

The three-way rule (docs/conventions.md section 7), the same for every estimator and ``plan``:

* **undetermined**: the parameter loads a *null* direction, ``lam / lam_max < null_rcond`` -- an
  exact or numerical null direction of the information, which depends on the geometry only,
  never on the noise level. No value or sigma is given for it, only the combinations the data
  do fix;
* **weak**: determined, but its 1-sigma exceeds ``weak_sigma_arcsec`` (default 60): value and
  sigma are shown and flagged, with the cause -- *geometry* (it loads a direction with
  ``lam / lam_max < weak_rcond``: the sightings barely separate it), *noise* (the geometry
  separates it; the noise level leaves it loose) or *outliers* (``--robust none`` kept sightings
  a robust kernel would reject);
* **determined** otherwise.

For undetermined parameters the combinations orthogonal to the null directions (the estimable
functions ``c^T x`` with ``c`` orthogonal to every null ``n``) are given in reduced row echelon
form, coefficients near simple ratios rounded for display, value and sigma from the covariance
(any generalized inverse gives the same ``c^T F^- c`` for an estimable ``c``). Only the
well-conditioned part is called determined (:func:`_well_determined`, :func:`_rref`): the
subspace is first split by the covariance -- the combinations whose 1-sigma exceeds
``weak_sigma_arcsec`` are the weak directions' share and are only counted in the note -- and
the echelon form's pivots are chosen by relaxed column pivoting (``PIVOT_RELAX``: a pivot's
residual is at least a tenth of the largest left, ties in model order), never a round-off
residue; a row with a coefficient above ``COEFFICIENT_MAX`` or a sigma above the threshold is
not reported as determined.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..plumbing.errors import EstimationError
from .frames import ARCSEC

NULL_RCOND: float = 1e-9
WEAK_RCOND: float = 1e-3
LOADING_TOL: float = 1e-3
STRONG_CORRELATION: float = 0.95
WEAK_SIGMA_ARCSEC: float = 60.0
"""Default threshold of the three-way rule: a determined parameter with a larger sigma is weak."""
STATUSES: tuple[str, ...] = ("determined", "weak", "undetermined")


def status_of(determined: bool, sigma_arcsec: float | None, weak_sigma_arcsec: float) -> str:
    """The three-way status of one parameter: ``undetermined`` when the data cannot fix it
    (a null direction), ``weak`` when determined with a sigma above ``weak_sigma_arcsec``,
    else ``determined``. A determined parameter without a sigma (an estimator that gives none)
    is ``determined``."""
    if not determined:
        return "undetermined"
    if (
        sigma_arcsec is not None
        and math.isfinite(sigma_arcsec)
        and sigma_arcsec > weak_sigma_arcsec
    ):
        return "weak"
    return "determined"


def information_from_jacobian(Jw: np.ndarray) -> np.ndarray:
    """``sum_i Jw_i^T Jw_i`` (k, k) of whitened Jacobians Jw (N, 2, k)."""
    Jw = np.asarray(Jw, dtype=float)
    A = Jw.reshape(-1, Jw.shape[-1])
    return A.T @ A


GEOMETRY_SIGMA_RANGE: float = 3.0
"""The null test's weights: every sky sigma clipped to within this factor of the median."""


def geometry_sigma(sky_sigma: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
    """The sightings' sky sigmas (N, 2) clipped to ``[m / R, m R]``, ``m`` the median sigma of
    each component over the active sightings and ``R = GEOMETRY_SIGMA_RANGE``: the whitening of
    the information the null test is made on. The null space of ``sum w_i J_i^T J_i`` is that
    of ``sum J_i^T J_i`` for any positive weights; numerically, though, one sighting with a
    sigma 3000 times the others' smaller (weight 1e7 times larger) compresses the normalized
    eigenvalues of every direction it does not fix by its share of the total, and pushes a
    merely weak direction below the null threshold. With weights within a factor ``R^2`` of each
    other the normalized eigenvalues stay within ``R^-8`` of those of equal weights
    (``a A <= B <= b A`` in the Loewner order bounds each by ``(a/b)^2``), and a session whose
    sigmas already lie in that range is tested on its own information unchanged."""
    sig = np.asarray(sky_sigma, dtype=float)
    act = np.ones(sig.shape[0], bool) if active is None else np.asarray(active) > 0
    out = sig.copy()
    if not act.any():
        return out
    for c in range(sig.shape[1]):
        m = float(np.median(sig[act, c]))
        if m > 0 and math.isfinite(m):
            out[:, c] = np.clip(sig[:, c], m / GEOMETRY_SIGMA_RANGE, m * GEOMETRY_SIGMA_RANGE)
    return out


def _normalized(F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Fn, scale, d)``: ``Fn = D F D``, ``D = diag(scale)``, ``scale = 1/sqrt(F_jj)`` (1 and
    a zero row/column where a parameter has no information), ``d = sqrt(F_jj)``."""
    d = np.sqrt(np.clip(np.diag(F), 0.0, None))
    dmax = d.max() if d.size else 0.0
    has_info = d > 1e-12 * max(dmax, 1e-300)
    scale = np.where(has_info, 1.0 / np.where(has_info, d, 1.0), 1.0)
    Fn = scale[:, None] * F * scale[None, :]
    Fn[~has_info, :] = 0.0
    Fn[:, ~has_info] = 0.0
    return Fn, scale, d


def _directions(
    F: np.ndarray,
    Fn: np.ndarray,
    scale: np.ndarray,
    lam: np.ndarray,
    V: np.ndarray,
    lam_max: float,
    geometry: np.ndarray | None,
    null_rcond: float,
) -> list[tuple[bool, float, float, float, np.ndarray]]:
    """The directions examined, smallest first: ``(null, rel_geometry, rel, lam, n_phys)`` with
    ``n_phys = D v`` (``v`` a unit vector of the normalized information), ``lam = v^T Fn v``,
    ``rel = lam / lam_max`` and ``rel_geometry`` the same on the ``geometry`` information.

    Without ``geometry``: the eigenpairs of ``Fn``. With it: the null directions are the
    eigenvectors of the normalized ``geometry`` with ``rel < null_rcond``; the others are the
    eigenpairs of ``Fn`` restricted to the complement of those null directions (so values and
    extents come from the real information), each with the Rayleigh quotient of ``geometry``
    as ``rel_geometry``."""
    k = F.shape[0]
    if geometry is None:
        out = []
        for i in range(k):
            rel = float(lam[i] / lam_max)
            out.append((rel < null_rcond, rel, rel, float(lam[i]), scale * V[:, i]))
        return out
    G = 0.5 * (np.asarray(geometry, dtype=float) + np.asarray(geometry, dtype=float).T)
    Gn, scale_g, d_g = _normalized(G)
    lam_g, V_g = np.linalg.eigh(Gn)
    lam_g_max = max(float(lam_g.max()) if k else 0.0, 1e-300)
    out = []
    null_u = []
    for i in range(k):
        rel_g = float(lam_g[i] / lam_g_max)
        if rel_g < null_rcond:
            n_phys = scale_g * V_g[:, i]
            out.append((True, rel_g, rel_g, 0.0, n_phys))
            null_u.append(n_phys / scale)  # the same direction in F's normalized coordinates
    if null_u:
        U, sv, _ = np.linalg.svd(np.array(null_u).T, full_matrices=True)
        rank = int(np.sum(sv > 1e-12 * max(float(sv.max()), 1e-300)))
        Q = U[:, rank:]
    else:
        Q = np.eye(k)
    if Q.shape[1]:
        lr, Vr = np.linalg.eigh(Q.T @ Fn @ Q)
        for i in range(Q.shape[1]):
            v = Q @ Vr[:, i]
            n_phys = scale * v
            w = n_phys * d_g
            rq = float(w @ Gn @ w) / max(float(w @ w), 1e-300) / lam_g_max
            out.append((False, rq, float(lr[i] / lam_max), float(lr[i]), n_phys))
    return out


def _round_ratio(c: float) -> float:
    """c rounded to the nearest multiple of 1/2 when within 2 % of it (for display)."""
    r = round(2.0 * c) / 2.0
    return r if abs(c - r) <= 0.02 * max(1.0, abs(r)) else c


def _expression(coef: dict[str, float]) -> str:
    parts = []
    for name, c in coef.items():
        c = _round_ratio(c)
        if abs(c) < LOADING_TOL:
            continue
        mag = abs(c)
        term = name if mag == 1.0 else f"{mag:.3g} {name}"
        sign = "-" if c < 0 else "+"
        parts.append((sign, term))
    if not parts:
        return "0"
    text = ("-" if parts[0][0] == "-" else "") + parts[0][1]
    for sign, term in parts[1:]:
        text += f" {sign} {term}"
    return text


PIVOT_RELAX: float = 0.1
"""Pivoting of the determined combinations' echelon form: the pivot is the first parameter in
model order whose residual (its column, beyond the pivots already chosen) is at least this
fraction of the largest residual left."""
COEFFICIENT_MAX: float = 1e3
"""A combination with a coefficient larger than this (after the pivot's 1) is not reported as
determined: it would be a difference of huge multiples, fixed by round-off."""
RANK_TOL: float = 1e-8
"""Singular values below this fraction of the largest are a rank deficiency (the same
tolerance as the complement of the null directions)."""


def _pivots(M: np.ndarray, relax: float = PIVOT_RELAX) -> list[int]:
    """Pivot columns of M (r, m), rows orthonormal: Gram-Schmidt on the columns, at each step
    the first column in model order whose residual is at least ``relax`` times the largest
    residual left (column pivoting, relaxed so that ties -- residuals equal to round-off --
    go in model order and the choice does not depend on the last bits)."""
    r, m = M.shape
    Q = np.zeros((r, 0))
    piv: list[int] = []
    for _ in range(r):
        R = M - Q @ (Q.T @ M)
        res = np.linalg.norm(R, axis=0)
        res[piv] = 0.0
        top = float(res.max()) if m else 0.0
        if top < RANK_TOL:
            break
        j = int(np.flatnonzero(res >= relax * top)[0])
        piv.append(j)
        Q = np.column_stack([Q, R[:, j] / res[j]])
    return piv


def _rref(M: np.ndarray, tol: float = 1e-10) -> np.ndarray:
    """Reduced row echelon form of M (r, m), rows orthonormal (a basis of a subspace): the
    pivots from :func:`_pivots` (model order first among the well-conditioned choices), each
    row scaled to 1 on its pivot, rows in pivot order; entries below ``tol`` set to 0. The
    pivot block is well conditioned (every pivot's residual is at least ``PIVOT_RELAX`` times
    the largest left), so the coefficients stay of order 1 where the subspace allows it: no
    pivot is a round-off residue divided into the others."""
    A = np.array(M, dtype=float)
    piv = _pivots(A)
    if not piv:
        return np.zeros((0, A.shape[1]))
    order = sorted(piv)
    B = A[:, order]
    if len(order) == A.shape[0]:
        rows = np.linalg.solve(B, A)
    else:  # M rank deficient: one row per pivot
        rows = np.linalg.lstsq(B, A, rcond=None)[0]
    rows[:, order] = np.eye(len(order))
    rows[np.abs(rows) < tol] = 0.0
    return rows


def _well_determined(
    comp: np.ndarray, C: np.ndarray, weak_rad: float
) -> tuple[np.ndarray, list[float]]:
    """Split the subspace of combinations with orthonormal rows ``comp`` (r, m) by their
    variance under ``C`` (m, m): ``(strong, weak_sigmas)``, ``strong`` orthonormal rows spanning
    the combinations whose 1-sigma is at most ``weak_rad`` (the eigenvectors of
    ``comp C comp^T`` with eigenvalues up to ``weak_rad^2``), ``weak_sigmas`` (arcsec) the
    1-sigma of the rest. Without a finite ``C`` nothing is split."""
    S = comp @ C @ comp.T
    S = 0.5 * (S + S.T)
    if not np.all(np.isfinite(S)) or comp.shape[0] == 0:
        return comp, []
    w, U = np.linalg.eigh(S)
    good = w <= weak_rad**2
    weak = [float(math.sqrt(max(v, 0.0))) / ARCSEC for v in w[~good]]
    return U[:, good].T @ comp, weak


def _advice(group: set[str], ins_model: str | None) -> str:
    tips = []
    if ins_model == "euler" and {"droll", "tilt_stbd"} <= group:
        tips.append(
            "a roll offset and a starboard tilt of the theodolite are the same rotation whatever "
            "the ship does: only a prior separates them (e.g. a dockside levelling of the "
            "theodolite, --prior tilt_stbd=VALUE+-SIGMA)"
        )
    if group & {"eps_n", "eps_e"} and group & {"tilt_bow", "tilt_stbd"}:
        tips.append("sight stars on other headings (a turn separates INS level errors from tilt)")
    if group & {"dpitch", "dheading", "eps_d"} and group & {"tilt_bow", "g"}:
        tips.append("more roll/pitch motion separates them")
    if "latency" in group:
        tips.append(
            "the INS time delay shows only through the attitude rates: a ship that does not "
            "move gives no information on it (sight while the ship rolls and pitches, or give "
            "--prior latency=MS+-SIGMA from the INS data sheet)"
        )
    if group & {"c", "b", "g", "h", "tf", "tx"} and not tips:
        tips.append("sight stars over a wider elevation range")
    if not (ins_model == "euler" and {"droll", "tilt_stbd"} == group):
        tips.append("or add a prior (--prior NAME=VALUE+-SIGMA)")
    return "; ".join(tips)


def _names_list(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _noise_advice(noise: dict[str, Any] | None, weak_sigma_arcsec: float) -> str:
    sig = (noise or {}).get("sigma_sky_arcsec")
    level = f" (sky sigma {sig:.3g} arcsec)" if sig else ""
    return (
        f"the geometry separates them; the noise level{level} leaves the sigma above the "
        f"{weak_sigma_arcsec:g}-arcsec threshold: more sightings (the sigma falls as 1/sqrt(N)) "
        "or a prior (--prior NAME=VALUE+-SIGMA) tighten it"
    )


def _outlier_advice(noise: dict[str, Any]) -> str:
    n = int(noise.get("residual_outliers") or 0)
    return (
        f"a noise problem, not geometry: {n} sighting{'s' if n != 1 else ''} lie beyond 5 robust "
        "sigmas and --robust none keeps them, inflating the noise level; --robust huber "
        "rejects them"
    )


def analyze(
    information: np.ndarray,
    names: tuple[str, ...] | list[str],
    *,
    x: np.ndarray | None = None,
    cov: np.ndarray | None = None,
    weak_sigma_arcsec: float = WEAK_SIGMA_ARCSEC,
    null_rcond: float = NULL_RCOND,
    weak_rcond: float = WEAK_RCOND,
    ins_model: str | None = None,
    noise: dict[str, Any] | None = None,
    undetermined_sigma_arcsec: float | None = None,
    geometry: np.ndarray | None = None,
) -> dict[str, Any]:
    """Examine an information matrix (k, k) rad^-2 of parameters ``names``.

    ``x`` (k,) rad and ``cov`` (k, k) rad^2 (the estimate and its covariance, possibly gauge
    fixed) give values and sigmas to the determined combinations; without them (planning) the
    sigmas come from the pseudo-inverse of the information and no values are given.
    ``weak_sigma_arcsec``: the three-way rule's threshold (``undetermined_sigma_arcsec`` is its
    old name). ``noise``: ``{"robust", "sigma_sky_arcsec", "residual_outliers"}`` of the fit,
    for the advice on weak parameters (geometry vs noise). ``geometry`` (k, k): the information
    the null test (and the *geometry* cause of a weak direction) is made on, when it differs
    from ``information`` only by the sightings' weights: :func:`geometry_sigma` clips them to a
    robust range, so that one sighting with a tiny sigma cannot make a merely weak direction
    look null (the null test is a property of the geometry, not of the weights). Values,
    sigmas and extents always come from ``information``.

    Returns a JSON-serialisable dict: ``params``, ``condition_number`` (of the normalized
    information; None if singular), ``eigenvalues_normalized``, ``weak_directions`` (each:
    ``loadings`` {name: loading, largest = 1}, ``eigenvalue_normalized``, ``sigma_arcsec`` (1-sigma
    extent along it, None if unbounded), ``null``, ``undetermined`` (= null), ``weak`` (extent
    above the threshold), ``cause`` (``geometry``, ``noise``, ``outliers`` or None)),
    ``undetermined`` (names), ``weak`` (names), ``status`` ({name: determined | weak |
    undetermined}), ``sigma_arcsec`` ({name: sigma or None where undetermined}),
    ``weak_sigma_arcsec``, ``determined_combinations`` (each: ``expression``, ``coefficients``,
    ``value_arcsec``, ``sigma_arcsec``), ``correlation`` (k x k, None where undetermined),
    ``notes`` (plain words).
    """
    if undetermined_sigma_arcsec is not None:
        weak_sigma_arcsec = undetermined_sigma_arcsec
    names = list(names)
    k = len(names)
    F = 0.5 * (np.asarray(information, dtype=float) + np.asarray(information, dtype=float).T)
    if not np.all(np.isfinite(F)):
        bad = [n for j, n in enumerate(names) if not np.all(np.isfinite(F[j]))]
        raise EstimationError(
            f"the information of {', '.join(bad)} is not finite (a sighting at elevation 0 or "
            "+-90 deg makes sec, tan or cot of the elevation infinite); drop those sightings or "
            "those parameters (--params)"
        )
    Fn, scale, _ = _normalized(F)
    lam, V = np.linalg.eigh(Fn)
    lam_max = max(float(lam.max()) if k else 0.0, 1e-300)
    directions = _directions(F, Fn, scale, lam, V, lam_max, geometry, null_rcond)
    cond = float(lam_max / lam.min()) if k and lam.min() > 0 else None
    if cond is not None and not math.isfinite(cond):
        cond = None
    weak_rad = weak_sigma_arcsec * ARCSEC
    outliers = bool(
        noise and noise.get("robust") == "none" and int(noise.get("residual_outliers") or 0) > 0
    )

    weak, undetermined, undet_dirs, geometry_weak = _classify_directions(
        directions, names, weak_rad, weak_rcond, outliers
    )
    # covariance for combinations and correlations
    C = np.asarray(cov, dtype=float) if cov is not None else np.linalg.pinv(F, rcond=1e-14)
    combos: list[dict[str, Any]] = []
    notes: list[str] = []
    for group in _undetermined_groups(undet_dirs, names, undetermined):
        _group_combinations(
            group, names, undet_dirs, C, x, weak_rad, weak_sigma_arcsec, ins_model, combos, notes
        )
    s = np.sqrt(np.clip(np.diag(C), 0.0, None))
    sigma_arcsec: dict[str, float | None] = {}
    status: dict[str, str] = {}
    for j, nm in enumerate(names):
        sig_j = None if nm in undetermined else float(s[j] / ARCSEC)
        sigma_arcsec[nm] = sig_j
        status[nm] = status_of(nm not in undetermined, sig_j, weak_sigma_arcsec)
    weak_names = [nm for nm in names if status[nm] == "weak"]
    notes += _weak_notes(
        weak, weak_names, sigma_arcsec, geometry_weak, outliers, noise, weak_sigma_arcsec,
        ins_model,
    )  # fmt: skip
    corr = _correlations(C, s, names, undetermined, notes)
    return {
        "params": names,
        "condition_number": cond,
        "eigenvalues_normalized": [float(v / lam_max) for v in lam],
        "weak_directions": weak,
        "undetermined": [nm for nm in names if nm in undetermined],
        "weak": weak_names,
        "status": status,
        "sigma_arcsec": sigma_arcsec,
        "weak_sigma_arcsec": float(weak_sigma_arcsec),
        "determined_combinations": combos,
        "correlation": corr,
        "notes": notes,
    }


def _classify_directions(
    directions: list,
    names: list[str],
    weak_rad: float,
    weak_rcond: float,
    outliers: bool,
) -> tuple[list[dict[str, Any]], set[str], list[np.ndarray], set[str]]:
    """The null and weak directions of :func:`analyze` as report records; the undetermined
    names, the null directions' loadings and the parameters loading an ill-conditioned one."""
    k = len(names)
    weak: list[dict[str, Any]] = []
    undetermined: set[str] = set()
    undet_dirs: list[np.ndarray] = []
    geometry_weak: set[str] = set()  # parameters loading an ill-conditioned direction
    for null, rel_geo, rel, lam_i, n_phys in directions:
        amp = float(np.max(np.abs(n_phys)))
        loads = n_phys / amp
        loads = loads * np.sign(loads[int(np.argmax(np.abs(loads)))])
        sig_dir = amp / math.sqrt(lam_i) if lam_i > 0 and not null else math.inf
        is_weak = not null and sig_dir > weak_rad
        if not (null or is_weak or rel_geo < weak_rcond):
            continue
        if not null and rel_geo < weak_rcond:
            geometry_weak |= {names[j] for j in range(k) if abs(loads[j]) >= 0.05}
        cause = None
        if null:
            cause = "geometry"
        elif is_weak:
            cause = "outliers" if outliers else ("geometry" if rel_geo < weak_rcond else "noise")
        sig_loads = {names[j]: float(loads[j]) for j in range(k) if abs(loads[j]) > LOADING_TOL}
        weak.append(
            {
                "loadings": sig_loads,
                "eigenvalue_normalized": rel,
                "sigma_arcsec": None if not math.isfinite(sig_dir) else sig_dir / ARCSEC,
                "null": bool(null),
                "undetermined": bool(null),
                "weak": bool(is_weak),
                "cause": cause,
            }
        )
        if null:
            undet_dirs.append(loads)
            for j in range(k):
                if abs(loads[j]) > LOADING_TOL:
                    undetermined.add(names[j])
    return weak, undetermined, undet_dirs, geometry_weak


def _undetermined_groups(
    undet_dirs: list[np.ndarray], names: list[str], undetermined: set[str]
) -> list[set[str]]:
    """The groups of undetermined parameters tied by shared null directions."""
    k = len(names)
    groups: list[set[str]] = []
    for loads in undet_dirs:
        members = {names[j] for j in range(k) if abs(loads[j]) > LOADING_TOL} & undetermined
        merged = [g for g in groups if g & members]
        for g in merged:
            groups.remove(g)
            members |= g
        if members:
            groups.append(members)
    return groups


def _group_combinations(
    group: set[str],
    names: list[str],
    undet_dirs: list[np.ndarray],
    C: np.ndarray,
    x: np.ndarray | None,
    weak_rad: float,
    weak_sigma_arcsec: float,
    ins_model: str | None,
    combos: list[dict[str, Any]],
    notes: list[str],
) -> None:
    """The determined combinations of one group of undetermined parameters (appended to
    ``combos``) and the group's note (appended to ``notes``)."""
    k = len(names)
    idx = [j for j in range(k) if names[j] in group]
    gnames = [names[j] for j in idx]
    N = np.array([dv[idx] for dv in undet_dirs if np.any(np.abs(dv[idx]) > LOADING_TOL)])
    _, sv, Vt = np.linalg.svd(N, full_matrices=True)
    rank = int(np.sum(sv > 1e-8 * max(sv.max(), 1e-300)))
    comp = Vt[rank:]
    advice = _advice(group, ins_model)
    if comp.shape[0] == 0:
        notes.append(f"{_names_list(gnames)}: not determined at all by this session; {advice}")
        return
    # only the well-conditioned part is reported as determined: the combinations whose
    # 1-sigma (from C, the parameters' own covariance) exceeds the weak threshold are the
    # weak directions' share of this subspace, and none is divided into the others
    strong, weak_sig = _well_determined(comp, C[np.ix_(idx, idx)], weak_rad)
    texts = []
    ill = 0  # rows not well conditioned (a coefficient above COEFFICIENT_MAX)
    for row in _rref(strong):
        coef = {gnames[t]: float(row[t]) for t in range(len(idx)) if abs(row[t]) > 1e-10}
        c_full = np.zeros(k)
        c_full[idx] = row
        sig = float(np.sqrt(max(c_full @ C @ c_full, 0.0))) / ARCSEC
        val = float(c_full @ x) / ARCSEC if x is not None else None
        if not np.max(np.abs(row)) <= COEFFICIENT_MAX:
            ill += 1
            continue
        if not (
            math.isfinite(sig) and sig <= weak_sigma_arcsec and (val is None or math.isfinite(val))
        ):
            weak_sig.append(sig)
            continue
        expr = _expression(coef)
        combos.append(
            {"expression": expr, "coefficients": coef, "value_arcsec": val, "sigma_arcsec": sig}
        )
        texts.append(
            f"{expr} = {val:.1f} +- {sig:.1f} arcsec"
            if val is not None
            else f"{expr} (+- {sig:.2g} arcsec)"
        )
    weak_text = ""
    if weak_sig:
        m = len(weak_sig)
        top = max(weak_sig)
        top_text = f"{top:.3g} arcsec" if math.isfinite(top) else "unbounded"
        weak_text = (
            f"{m} combination{'s' if m != 1 else ''} of them only weakly (1-sigma up to "
            f"{top_text}, above the {weak_sigma_arcsec:g}-arcsec threshold: the weakly "
            "determined directions)"
        )
    if ill:
        weak_text += (", " if weak_text else "") + (
            f"{ill} combination{'s' if ill != 1 else ''} of them only with coefficients above "
            f"{COEFFICIENT_MAX:g} (not well conditioned, not reported)"
        )
    if not texts:
        what = f"no combination of them is well determined, {weak_text}"
    elif len(texts) > 1:
        what = "only these combinations are determined: " + "; ".join(texts)
    else:
        what = f"only {texts[0]} is determined"
    if texts and weak_text:
        what += f", and {weak_text}"
    notes.append(f"{_names_list(gnames)} cannot be separated by this session; {what}; {advice}")


def _weak_notes(
    weak: list[dict[str, Any]],
    weak_names: list[str],
    sigma_arcsec: dict[str, float | None],
    geometry_weak: set[str],
    outliers: bool,
    noise: dict[str, Any] | None,
    weak_sigma_arcsec: float,
    ins_model: str | None,
) -> list[str]:
    """The notes on the weakly determined directions and the weak parameters."""
    notes: list[str] = []
    for wd in weak:
        if wd["null"]:
            continue
        loads = ", ".join(f"{nm} {v:+.2f}" for nm, v in wd["loadings"].items() if abs(v) >= 0.05)
        ext = wd["sigma_arcsec"]
        # (an extent is None only where the sightings' weights, not the geometry, leave the
        # direction numerically null: the solve will say which sighting dominates)
        ext_text = f"{ext:.3g} arcsec" if ext is not None else "unbounded in double precision"
        text = f"weakly determined direction ({loads}): 1-sigma extent {ext_text}"
        if wd["weak"]:
            text += f", above the {weak_sigma_arcsec:g}-arcsec threshold ({wd['cause']})"
        notes.append(text)
    if weak_names:
        parts = ", ".join(f"{nm} +- {sigma_arcsec[nm]:.3g}" for nm in weak_names)
        geo = [nm for nm in weak_names if nm in geometry_weak]
        if outliers:
            why = _outlier_advice(noise or {})
        elif geo:
            why = "the sightings barely separate them; " + _advice(set(weak_names), ins_model)
        else:
            why = _noise_advice(noise, weak_sigma_arcsec)
        notes.append(
            f"weak (sigma above {weak_sigma_arcsec:g} arcsec; value and sigma shown): {parts} "
            f"arcsec; {why}"
        )
    return notes


def _correlations(
    C: np.ndarray, s: np.ndarray, names: list[str], undetermined: set[str], notes: list[str]
) -> list[list[float | None]]:
    """The correlation matrix (None where undetermined); strong correlations are noted."""
    k = len(names)
    corr: list[list[float | None]] = []
    for a in range(k):
        row_c: list[float | None] = []
        for b in range(k):
            ok = names[a] not in undetermined and names[b] not in undetermined
            ok = ok and s[a] > 0 and s[b] > 0
            row_c.append(float(C[a, b] / (s[a] * s[b])) if ok else None)
        corr.append(row_c)
    for a in range(k):
        for b in range(a + 1, k):
            rho = corr[a][b]
            if rho is not None and abs(rho) >= STRONG_CORRELATION:
                notes.append(
                    f"{names[a]} and {names[b]} are strongly correlated (rho = {rho:+.3f})"
                )
    return corr
