"""The common result of every estimator (factor graph, paper pipeline, EKF, ...).

Values are radians inside (``x``, ``cov``); :meth:`Estimate.params_arcsec` gives the report
form of docs/conventions.md / the compare JSON: ``{NAME: {"value": arcsec, "sigma": arcsec or
None, "status": determined | weak | undetermined}}``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .frames import ARCSEC, Model
from .identifiability import WEAK_SIGMA_ARCSEC, status_of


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
        return out
