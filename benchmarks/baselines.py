"""What a user would pick instead of the factor graph: ``scipy.optimize.least_squares`` (trf,
analytic Jacobian from frames.py) on exactly the same model and data.

Kept in the benchmarks because it is a yardstick, not a product: the factor graph's own
agreement test against scipy lives with the factor graph.
"""

from __future__ import annotations

import time

import numpy as np
from inscal_fg.frames import Model
from inscal_fg.results import Estimate
from scipy.optimize import least_squares

from inscal_fg import frames


def scipy_solve(
    session: object,
    model: Model,
    *,
    x0: np.ndarray | None = None,
    fixed: dict[str, float] | None = None,
    loss: str = "linear",
    f_scale: float = 1.0,
    tol: float = 1e-8,
    x_scale: float | str = 1.0,
) -> Estimate:
    """Weighted least squares of the sky residuals with ``least_squares(method="trf")`` and
    frames.residual_and_jacobian's analytic Jacobian.

    Weights: the session's per-sighting sigmas if it has them (azimuth reading sigma times
    cos(el) on the sky), else unit weights and the a-posteriori variance factor
    ``s0^2 = sum(r^2) / (2N - k)`` scales the covariance ``(J^T W J)^+`` (docs/conventions.md;
    pseudo-inverse).
    ``loss``/``f_scale``: scipy's robust loss on the whitened residuals (f_scale in sigmas).
    ``tol`` (ftol = xtol = gtol) and ``x_scale`` default to scipy's own defaults: what a user
    gets who picks least_squares.
    Returns an :class:`Estimate` named ``"scipy_trf"`` (``time_s`` is the solve alone).
    """
    s = session
    n = s.n
    k = model.k
    if s.sigma_az is not None and s.sigma_el is not None:
        w = 1.0 / np.stack([s.sigma_az * np.cos(s.theo_el), s.sigma_el], -1)
        known_sigma = True
    else:
        w = np.ones((n, 2))
        known_sigma = False
    args = (s.theo_az, s.theo_el, s.ref_az, s.ref_el, s.roll, s.pitch, s.heading)

    def fun(x: np.ndarray) -> np.ndarray:
        r, _ = frames.residual_and_jacobian(*args, x, model, fixed=fixed, jacobian=False)
        return (r * w).ravel()

    def jac(x: np.ndarray) -> np.ndarray:
        _, J = frames.residual_and_jacobian(*args, x, model, fixed=fixed)
        return (J * w[..., None]).reshape(-1, k)

    x_start = np.zeros(k) if x0 is None else np.asarray(x0, dtype=float)
    t0 = time.perf_counter()
    sol = least_squares(
        fun,
        x_start,
        jac=jac,
        method="trf",
        loss=loss,
        f_scale=f_scale,
        x_scale=x_scale,
        ftol=tol,
        xtol=tol,
        gtol=tol,
    )
    elapsed = time.perf_counter() - t0
    J = sol.jac
    info = J.T @ J
    r = sol.fun
    s0 = 1.0 if known_sigma else float(np.sqrt(r @ r / max(2 * n - k, 1)))
    # the pseudo-inverse: right for every estimable parameter even when the information is
    # singular (the euler model's droll / tilt_stbd); the null direction is left to the caller
    cov = np.linalg.pinv(info, rcond=1e-13, hermitian=True) * s0**2
    return Estimate(
        method="scipy_trf",
        model=model,
        x=sol.x,
        cov=cov,
        iterations=int(sol.nfev),
        time_s=elapsed,
        s0=s0,
        info={"status": int(sol.status), "njev": int(sol.njev or 0)},
    )
