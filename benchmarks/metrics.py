"""Accuracy measures of the benchmark studies: Cramér-Rao bound at the truth, RMSE, efficiency,
coverage of the reported intervals and NEES.

Conventions: parameter vectors are radians in ``model.params`` order (frames.py); everything a
study writes is arcseconds. The noise of a sighting is that of its sky residual (frames.py:
``(daz cos(obs_el), del)``): an azimuth *reading* sigma ``sigma_az`` is ``sigma_az cos(el)`` on
the sky.
"""

from __future__ import annotations

import numpy as np
from inscal_fg.frames import Model


def sky_sigmas(
    obs_el: np.ndarray,
    sigma_az: np.ndarray | float | None,
    sigma_el: np.ndarray | float | None,
    sigma_sky: float | None = None,
) -> np.ndarray:
    """Per-residual sky sigmas (N, 2) in rad: ``(sigma_az cos(obs_el), sigma_el)``, or
    ``sigma_sky`` on both components when the reading sigmas are not given."""
    obs_el = np.asarray(obs_el, dtype=float)
    n = obs_el.shape[0]
    if sigma_az is None or sigma_el is None:
        if sigma_sky is None:
            raise ValueError("give the reading sigmas or a sky sigma")
        return np.full((n, 2), float(sigma_sky))
    s_az = np.broadcast_to(np.asarray(sigma_az, dtype=float), (n,)) * np.cos(obs_el)
    s_el = np.broadcast_to(np.asarray(sigma_el, dtype=float), (n,))
    return np.stack([s_az, s_el], -1)


def fisher_information(
    session: object,
    model: Model,
    x_true: np.ndarray,
    sigmas: np.ndarray,
    fixed: dict[str, float] | None = None,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Fisher information ``F = J^T W J`` (k, k), rad^-2, of a session's sky residuals at the
    true parameters: ``J`` is frames.residual_and_jacobian's exact Jacobian, ``W`` the inverse
    variances ``1 / sigmas**2`` (N, 2). ``x_true`` is (k,) or per sighting (N, k). ``mask``
    (N,) bool keeps only some sightings (the inliers of an outlier scenario)."""
    s = session
    sel = slice(None) if mask is None else np.asarray(mask, dtype=bool)
    x_true = np.asarray(x_true, dtype=float)
    if x_true.ndim == 2:  # per-sighting values (time-varying truth)
        x_true = x_true[sel]
    _, J = s.residual_and_jacobian(x_true, model, fixed=fixed, rows=sel)
    Jw = J / np.asarray(sigmas)[sel][..., None]
    Jw = Jw.reshape(-1, model.k)
    return Jw.T @ Jw


def crlb(
    information: np.ndarray, rel_tol: float = 1e-10, loading_tol: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Cramér-Rao bound (covariance, rad^2) and the determined mask from an information matrix.

    The information is first scaled to unit diagonal; eigen-directions whose eigenvalue is
    below ``rel_tol`` times the largest are null directions. A parameter loading any null
    direction by more than ``loading_tol`` is undetermined (its bound is +inf); the bound of
    the others is the pseudo-inverse on the determined subspace (= the inverse when F is
    regular).
    """
    F = np.asarray(information, dtype=float)
    d = np.sqrt(np.clip(np.diag(F), 0.0, None))
    d_safe = np.where(d > 0, d, 1.0)
    C = F / np.outer(d_safe, d_safe)
    w, V = np.linalg.eigh(C)
    null = w < rel_tol * max(w.max(), 0.0)
    determined = (d > 0) & (np.abs(V[:, null]).max(axis=1, initial=0.0) <= loading_tol)
    w_inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, w))
    cov = (V * w_inv) @ V.T / np.outer(d_safe, d_safe)
    cov = np.where(np.outer(determined, determined), cov, np.nan)
    cov[np.diag_indices_from(cov)] = np.where(determined, np.diag(cov), np.inf)
    return cov, determined


def nees(err: np.ndarray, cov: np.ndarray) -> float:
    """Normalized estimation error squared ``e^T P^-1 e`` (a chi^2 with k degrees of freedom
    when the reported covariance ``P`` is right)."""
    err = np.asarray(err, dtype=float)
    return float(err @ np.linalg.solve(np.asarray(cov, dtype=float), err))


def error_summary(err: np.ndarray, sigma: np.ndarray | None = None) -> dict[str, float]:
    """Statistics of one parameter's errors over trials (any unit, NaN trials dropped).

    ``rmse``, ``bias`` (mean), ``std`` (ddof=1), ``n``; with the reported sigmas also
    ``sigma_rms`` (sqrt of the mean reported variance), ``sigma_ratio`` = sigma_rms / std
    (1 when the reported sigmas match the spread), and the coverage of the 1- and 2-sigma
    intervals ``cover1``, ``cover2`` (0.683 and 0.954 for Gaussian errors and right sigmas).
    """
    err = np.asarray(err, dtype=float)
    ok = np.isfinite(err)
    if sigma is not None:
        sigma = np.asarray(sigma, dtype=float)
        ok &= np.isfinite(sigma)
    e = err[ok]
    out = {
        "n": float(e.size),
        "rmse": float(np.sqrt(np.mean(e * e))) if e.size else np.nan,
        "bias": float(np.mean(e)) if e.size else np.nan,
        "std": float(np.std(e, ddof=1)) if e.size > 1 else np.nan,
    }
    if sigma is not None:
        s = sigma[ok]
        out["sigma_rms"] = float(np.sqrt(np.mean(s * s))) if e.size else np.nan
        out["sigma_ratio"] = out["sigma_rms"] / out["std"] if e.size > 1 else np.nan
        out["cover1"] = float(np.mean(np.abs(e) <= s)) if e.size else np.nan
        out["cover2"] = float(np.mean(np.abs(e) <= 2.0 * s)) if e.size else np.nan
    return out


def random_walk_bound(
    session: object,
    model: Model,
    x_true: np.ndarray,
    sigmas: np.ndarray,
    walks: dict[str, float],
    knot_s: float,
    fixed: dict[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """Posterior (Bayesian) Cramér-Rao bound of random-walk parameter tracks.

    The walks ``{NAME: q}`` (q in rad/sqrt(s)) are discretized at knots every ``knot_s``
    seconds from the first sighting, linearly interpolated in between; the other parameters of
    ``model`` are constants with a flat prior, and so is each walk's first knot. The Bayesian
    information is the data's ``sum_i A_i^T J_i^T W J_i A_i`` (``J_i`` frames' exact Jacobian at
    the true per-sighting parameters ``x_true`` (N, k), ``A_i`` the interpolation onto the two
    knots around ``t_i``) plus the walks' increments ``p_j+1 - p_j ~ N(0, q^2 dt)``; its inverse
    bounds the covariance of any estimator of the knots and the constants.

    Returns ``{"t_knots" (M,), "cov" (full, rad^2, knots of each walk then the constants),
    "sigma_track" (N, n_walks) rad: the bound of each walk at each sighting time (interpolated
    with the knot covariances), "sigma_const" (n_const,) rad, "walks", "constants"}``.
    """
    s = session
    t = np.asarray(s.t_s, dtype=float)
    names_w = [n for n in model.params if n in walks]
    names_c = [n for n in model.params if n not in walks]
    iw = [model.index(n) for n in names_w]
    ic = [model.index(n) for n in names_c]
    t0 = t.min()
    m = int(np.ceil((t.max() - t0) / knot_s)) + 1
    m = max(m, 2)
    t_knots = t0 + knot_s * np.arange(m)
    u = (t - t0) / knot_s
    j = np.minimum(np.floor(u).astype(int), m - 2)
    w = u - j
    _, J = s.residual_and_jacobian(x_true, model, fixed=fixed)
    Jw = J / np.asarray(sigmas)[..., None]  # (N, 2, k) whitened
    nw, nc = len(iw), len(ic)
    dim = nw * m + nc

    def widx(a: int, knot: np.ndarray) -> np.ndarray:
        return a * m + knot

    F = np.zeros((dim, dim))
    # data: the Jacobian of sighting i with respect to [knot j of each walk, knot j+1, consts]
    cols = []
    for a in range(nw):
        cols.append((widx(a, j), (1.0 - w)[:, None] * Jw[:, :, iw[a]]))
        cols.append((widx(a, j + 1), w[:, None] * Jw[:, :, iw[a]]))
    for b in range(nc):
        cols.append((np.full(t.shape, nw * m + b), Jw[:, :, ic[b]]))
    for idx_a, col_a in cols:
        for idx_b, col_b in cols:
            np.add.at(F, (idx_a, idx_b), np.einsum("ni,ni->n", col_a, col_b))
    # random-walk increments
    dt = np.diff(t_knots)
    for a, name in enumerate(names_w):
        info = 1.0 / (walks[name] ** 2 * dt)
        k0 = widx(a, np.arange(m - 1))
        np.add.at(F, (k0, k0), info)
        np.add.at(F, (k0 + 1, k0 + 1), info)
        np.add.at(F, (k0, k0 + 1), -info)
        np.add.at(F, (k0 + 1, k0), -info)
    cov = np.linalg.inv(F)
    sig_track = np.empty((t.size, nw))
    for a in range(nw):
        ka, kb = widx(a, j), widx(a, j + 1)
        var = (1 - w) ** 2 * cov[ka, ka] + 2 * w * (1 - w) * cov[ka, kb] + w**2 * cov[kb, kb]
        sig_track[:, a] = np.sqrt(np.clip(var, 0.0, None))
    sig_const = np.sqrt(np.diag(cov)[nw * m :])
    return {
        "t_knots": t_knots,
        "cov": cov,
        "sigma_track": sig_track,
        "sigma_const": sig_const,
        "walks": names_w,
        "constants": names_c,
    }
