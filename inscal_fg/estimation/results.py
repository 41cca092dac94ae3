"""The common result of every estimator (factor graph, paper pipeline, EKF, ...).

Values are radians inside (``x``, ``cov``); :meth:`Estimate.params_arcsec` gives the report
form of docs/conventions.md / the compare JSON: ``{NAME: {"value": arcsec, "sigma": arcsec or
None, "status": determined | weak | undetermined}}``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..model.frames import ARCSEC, PARAM_UNITS, Model
from ..model.identifiability import WEAK_SIGMA_ARCSEC, status_of

if TYPE_CHECKING:
    from ..inputs.session import Session

METHOD_LABELS: dict[str, str] = {
    "factor_graph": "factor graph",
    "kalman_paper": "paper KF",
    "ekf": "EKF",
}


def held_values(fixed_arcsec: Any) -> dict[str, dict[str, float]]:
    """The ``info`` entry of an estimate made with held values: ``{"fixed_arcsec": {NAME:
    arcsec}}``, or ``{}`` without any. ``report.fixed_of`` reads it, so the report's residuals
    and the model checks hold the same values (factors.solve, drift.solve_drift and
    kalman_ref.ekf record it)."""
    if not fixed_arcsec:
        return {}
    return {"fixed_arcsec": {str(k): float(v) for k, v in fixed_arcsec.items()}}


@dataclass
class Estimate:
    """One estimator's answer on one session.

    ``x`` (k,) rad in ``model.params`` order; ``cov`` (k, k) rad^2 (already scaled by s0^2 where
    the noise was estimated) or None; ``determined`` (k,) bool, False for a parameter the data
    cannot fix (its sigma is then reported as None); ``history``: estimates after each sighting
    (or batch) for convergence plots, ``{"n": (m,), "x": (m, k), "sigma": (m, k) or None}``;
    ``series``: time-varying parameters, ``{NAME: [{"t_s", "value", "sigma"}, ...]}`` arcsec;
    ``info``: anything else a method wants to report (JSON-serialisable);
    ``weak_sigma_arcsec``: the threshold of the three-way rule (:meth:`status`);
    ``tracks``: for a random-walk solve, what ``apply`` needs to evaluate the parameters and
    their covariance at any time (:func:`inscal_fg.drift.track_blocks`), else None.
    """

    method: str
    model: Model
    x: np.ndarray
    cov: np.ndarray | None = None
    determined: np.ndarray | None = None
    iterations: int = 0
    time_s: float = 0.0
    rms_arcsec: float | None = None
    s0: float | None = None
    sky_rms_arcsec: float | None = None
    rejected_rows: list[int] = field(default_factory=list)
    weights: np.ndarray | None = None
    history: dict[str, Any] | None = None
    series: dict[str, list[dict[str, float]]] = field(default_factory=dict)
    identifiability: dict[str, Any] | None = None
    info: dict[str, Any] = field(default_factory=dict)
    weak_sigma_arcsec: float = WEAK_SIGMA_ARCSEC
    tracks: dict[str, Any] | None = None
    cov_model: np.ndarray | None = None
    """The model-based covariance (rad^2) where ``cov`` is not it: ``compare`` delivers the
    consider covariance of a constant fit under undetected slow walks where its rule fires
    (:func:`inscal_fg.consider.apply`, docs/sigmas_under_drift.md); None: ``cov`` is the
    model-based one."""
    final_model: Any = field(default=None, repr=False, compare=False)
    """The solve's own last model evaluation at ``x`` (:class:`inscal_fg.factors.FinalModel`),
    handed to the model checks and the report so that they need no pass of their own over the
    residuals (:func:`inscal_fg.checks.fit_residuals` takes its Jacobian and releases it);
    never serialised: a pickled or copied estimate leaves it behind (:meth:`__getstate__`)."""

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["final_model"] = None  # 150-200 MB at 10^6 sightings: not sent to other processes
        return state

    def sigma(self) -> np.ndarray | None:
        """1-sigma of each parameter (rad), NaN where undetermined; None without covariance."""
        if self.cov is None:
            return None
        s = np.sqrt(np.clip(np.diag(self.cov), 0.0, None))
        if self.determined is not None:
            s = np.where(self.determined, s, np.nan)
        return s

    def sigma_model(self) -> np.ndarray | None:
        """:meth:`sigma` of the model-based covariance (``cov_model`` where the delivered
        ``cov`` is the consider covariance)."""
        if self.cov_model is None:
            return self.sigma()
        s = np.sqrt(np.clip(np.diag(self.cov_model), 0.0, None))
        if self.determined is not None:
            s = np.where(self.determined, s, np.nan)
        return s

    def status(self) -> list[str]:
        """The three-way status of each parameter (docs/conventions.md section 7):
        ``undetermined`` (``determined`` False: a null direction of the information),
        ``weak`` (determined, sigma above ``weak_sigma_arcsec``) or ``determined``."""
        sig = self.sigma()
        out = []
        for j in range(self.model.k):
            det = True if self.determined is None else bool(self.determined[j])
            s = None if sig is None or not np.isfinite(sig[j]) else float(sig[j] / ARCSEC)
            out.append(status_of(det, s, self.weak_sigma_arcsec))
        return out

    def params_arcsec(self) -> dict[str, dict[str, Any]]:
        """``{NAME: {"value": arcsec, "sigma": arcsec or None, "status": str}}``."""
        sig = self.sigma()
        status = self.status()
        out: dict[str, dict[str, Any]] = {}
        for j, name in enumerate(self.model.params):
            s = None if sig is None or not np.isfinite(sig[j]) else float(sig[j] / ARCSEC)
            out[name] = {"value": float(self.x[j] / ARCSEC), "sigma": s, "status": status[j]}
            if name in PARAM_UNITS:  # latency: its internal value is ms * ARCSEC
                out[name]["unit"] = PARAM_UNITS[name]
        return out


def per_sighting_x(estimate: Estimate, t_s: np.ndarray) -> np.ndarray:
    """The parameter vector (rad) of the estimate at each sighting: ``x`` (k,) for constant
    parameters, (N, k) when some parameters have a time series (linearly interpolated between
    the series entries, held constant beyond them). A filter that recorded what it held at each
    sighting (``info["x_per_sighting_rad"]``, (N, k)) gives exactly that."""
    exact = (estimate.info or {}).get("x_per_sighting_rad")
    if exact is not None and np.shape(exact) == (len(t_s), estimate.model.k):
        return np.asarray(exact, dtype=float)
    names = [n for n in estimate.model.params if estimate.series and n in estimate.series]
    if not names:
        return np.asarray(estimate.x, dtype=float)
    x = np.tile(np.asarray(estimate.x, dtype=float), (len(t_s), 1))
    for name in names:
        pts = estimate.series[name]
        if not pts:
            continue
        ts = np.array([p["t_s"] for p in pts], dtype=float)
        vs = np.array([p["value"] for p in pts], dtype=float) * ARCSEC
        x[:, estimate.model.index(name)] = np.interp(t_s, ts, vs)
    return x


def sky_residuals(
    session: Session, model: Model, x: np.ndarray | None, fixed: dict[str, float] | None = None
) -> np.ndarray:
    """Sky residuals (N, 2) rad of the session under ``model`` at ``x`` (None: all zero, i.e.
    the raw readings against the reference carried through the reported attitude)."""
    if x is None:
        x = np.zeros(model.k)
    r, _ = session.residual_and_jacobian(x, model, fixed=fixed, jacobian=False)
    return r


def kept_mask(session: Session, reference: Estimate | None) -> np.ndarray:
    """True for the sightings the factor graph did not reject (all when it did not run)."""
    if reference is None or not reference.rejected_rows:
        return np.ones(session.n, dtype=bool)
    return ~np.isin(session.row, np.asarray(reference.rejected_rows))


def fixed_of(estimate: Estimate) -> dict[str, float] | None:
    """Held-fixed parameter values (rad) of an estimate: ``info['fixed_arcsec']``, which
    factors.solve, drift.solve_drift and kalman_ref.ekf record when given held values (or an
    ``info['fixed_rad']`` a caller set), None when nothing was held. The report's residuals and
    the model checks evaluate the model with them: without them a fit that held a term at a
    non-zero value would be reported with that term at zero."""
    info = estimate.info or {}
    if info.get("fixed_rad"):
        return {str(k): float(v) for k, v in info["fixed_rad"].items()}
    if info.get("fixed_arcsec"):
        return {str(k): float(v) * ARCSEC for k, v in info["fixed_arcsec"].items()}
    return None
