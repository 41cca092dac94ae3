"""What the accuracy studies share: sessions from the simulator, the estimators under test
behind one calling convention, and the truth they are scored against.

Every method is called as ``METHODS[name](session, case) -> Estimate`` where ``case`` holds the
scenario's model and truth. The methods (see benchmarks/README.md):

``fg``              factor graph (inscal_fg.factors.solve), Gaussian (no robust kernel), with
                    the covariance compare delivers (inscal_fg.consider.deliver, rule auto:
                    the consider covariance where a walk's likelihood ratio passes)
``fg_huber``        factor graph, Huber kernel per sighting (the same delivered covariance)
``kalman_paper``    the paper's pipeline (2-state filter per pass, section 2.3 relation)
``kalman_paper_rts`` the same with filterpy's RTS smoother (the paper's filter at its best)
``ekf``             error-state EKF over the same parameters and exact model (given the true
                    noise sigma, which spares it its pilot run for s0; the others estimate it)
``iekf``            the same EKF with the iterated update (re-linearized at each posterior):
                    the classical filter at its best on the joint fit, where a broad prior
                    makes the plain EKF's first linearizations poor
``scipy``           scipy.optimize.least_squares (trf, analytic Jacobian, tolerances 1e-12):
                    the exact least-squares minimum, the yardstick of the factor graph

The paper's pipeline assumes a calibrated theodolite: it is always given the true theodolite
terms. A case with ``theodolite_known`` gives every method the same knowledge (the theodolite
terms held at their true values, only the INS offsets estimated), so the comparison is on equal
information; a case without it is the joint calibration only the factor graph, the EKF and
scipy can do.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC, INS_PARAMS, THEODOLITE_PARAMS, Model
from inscal_fg.results import Estimate
from inscal_fg.session import Session

DEG = np.pi / 180.0


@dataclass
class Case:
    """One simulated session's context: the model the estimators fit, the truth (simulator's
    truth dict), and the per-sighting true parameters ``x_true`` (N, k) rad."""

    scenario: str
    seed: int
    model: Model
    truth: dict[str, Any]
    x_true: np.ndarray
    fixed_arcsec: dict[str, float] = field(default_factory=dict)
    """Parameters held at known values (arcsec) by every method, e.g. a calibrated theodolite."""

    @property
    def x_mean(self) -> np.ndarray:
        """The constant each constant-bias method should find: the truth's mean (rad)."""
        return np.array([self.truth["params"].get(n, 0.0) * ARCSEC for n in self.model.params])

    @property
    def theodolite_arcsec(self) -> dict[str, float]:
        """The true theodolite terms (arcsec)."""
        return {n: float(self.truth["params"].get(n, 0.0)) for n in THEODOLITE_PARAMS}

    @property
    def fixed_rad(self) -> dict[str, float]:
        return {n: v * ARCSEC for n, v in self.fixed_arcsec.items()}


def session_from_table(df: pd.DataFrame) -> Session:
    """A :class:`Session` straight from a simulator table with ``ref_az_deg ref_el_deg``
    columns (simulate with ``write_ref=True``): only a change of units, no astrometry."""

    def col(name: str) -> np.ndarray:
        return df[name].to_numpy(dtype=float)

    return Session(
        path=None,
        row=np.arange(len(df)) + 2,
        t_s=col("t_s"),
        theo_az=col("theo_az_deg") * DEG,
        theo_el=col("theo_el_deg") * DEG,
        roll=col("ins_roll_deg") * DEG,
        pitch=col("ins_pitch_deg") * DEG,
        heading=col("ins_heading_deg") * DEG,
        ref_az=col("ref_az_deg") * DEG,
        ref_el=col("ref_el_deg") * DEG,
        pass_id=df["pass_id"].to_numpy() if "pass_id" in df else None,
    )


def simulate_session(scenario: str, seed: int, **overrides: Any) -> tuple[Session, dict]:
    """Simulate preset ``scenario`` with ``seed`` (and simulator overrides): (session, truth)."""
    from inscal_fg import simulate as sim

    table, truth = sim.simulate(sim.preset(scenario, write_ref=True, **overrides), seed)
    return session_from_table(table), truth


def make_case(session: Session, truth: dict, model: Model, theodolite_known: bool = False) -> Case:
    """The :class:`Case` of fitting ``model`` to a simulated session; ``theodolite_known`` holds
    every theodolite term not in the model at its true value (for all methods)."""
    from inscal_fg import simulate as sim

    x_true = sim.truth_x(truth, model, session.t_s)
    fixed = {}
    if theodolite_known:
        fixed = {
            n: float(truth["params"].get(n, 0.0))
            for n in THEODOLITE_PARAMS
            if n not in model.params
        }
    return Case(str(truth["scenario"]), int(truth["seed"]), model, truth, x_true, fixed)


def inlier_mask(session: Session, case: Case) -> np.ndarray:
    """True for the sightings that are not simulated outliers."""
    bad = set(case.truth.get("outlier_rows", []))
    return np.array([r not in bad for r in session.row], dtype=bool)


# --------------------------------------------------------------------------------------------
# The methods under test
# --------------------------------------------------------------------------------------------
def _fg(session: Session, case: Case, robust: str) -> Estimate:
    """The factor graph as compare delivers it: the constant fit, then the consider covariance
    of its ``auto`` rule on the fit's residuals (inscal_fg.consider.deliver and apply, the
    functions compare calls after the model checks; the model-based one in ``cov_model``)."""
    from inscal_fg import checks, consider, factors

    est = factors.solve(session, case.model, robust=robust, fixed=case.fixed_arcsec or None)
    if session.mount != "fixed" and not session.index_times and not est.series:
        consider.apply(est, consider.deliver(checks.fit_residuals(session, est), "auto"))
    return est


def _paper(session: Session, case: Case, implementation: str) -> Estimate:
    from inscal_fg import kalman_ref

    return kalman_ref.paper_pipeline(
        session,
        case.model.ins_model,
        theodolite_arcsec=case.fixed_arcsec or case.theodolite_arcsec,
        implementation=implementation,
        estimate_heading=INS_PARAMS[case.model.ins_model][2] in case.model.params,
    )


def _ekf(session: Session, case: Case, iterated: bool = False) -> Estimate:
    from inscal_fg import kalman_ref

    return kalman_ref.ekf(
        session,
        case.model,
        sigma_arcsec=float(case.truth["sigma_arcsec"]),
        fixed_arcsec=case.fixed_arcsec or None,
        iterated=iterated,
    )


def _scipy(session: Session, case: Case) -> Estimate:
    """scipy on the case's model; in the euler model droll and tilt_stbd enter only as one
    combination, so tilt_stbd is held at 0 (a gauge: every other parameter's least-squares
    value is unchanged) and both are reported undetermined."""
    from .baselines import scipy_solve

    fixed = {n: v * ARCSEC for n, v in case.fixed_arcsec.items()}
    model = case.model
    gauge = model.ins_model == "euler" and {"droll", "tilt_stbd"} <= set(model.params)
    if gauge:
        model = Model(model.ins_model, tuple(n for n in model.params if n != "tilt_stbd"))
        fixed["tilt_stbd"] = 0.0
    est = scipy_solve(session, model, fixed=fixed or None, tol=1e-12)
    if gauge:
        est.determined = np.array([n != "droll" for n in model.params])
    return est


METHODS: dict[str, Callable[[Session, Case], Estimate]] = {
    "fg": lambda s, c: _fg(s, c, "none"),
    "fg_huber": lambda s, c: _fg(s, c, "huber"),
    "kalman_paper": lambda s, c: _paper(s, c, "scalar"),
    "kalman_paper_rts": lambda s, c: _paper(s, c, "rts"),
    "ekf": _ekf,
    "iekf": lambda s, c: _ekf(s, c, iterated=True),
    "scipy": _scipy,
}


def estimate_in_model(est: Estimate, model: Model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(value rad, sigma rad, determined) of ``est`` in ``model.params`` order; NaN and False
    for parameters the method does not estimate (the paper's pipeline has only the INS ones)."""
    x = np.full(model.k, np.nan)
    sig = np.full(model.k, np.nan)
    det = np.zeros(model.k, dtype=bool)
    s = est.sigma()
    for j, name in enumerate(model.params):
        if name in est.model.params:
            i = est.model.index(name)
            x[j] = est.x[i]
            det[j] = True if est.determined is None else bool(est.determined[i])
            if s is not None:
                sig[j] = s[i]
    return x, sig, det


def covariance_in_model(est: Estimate, model: Model) -> np.ndarray | None:
    """``est.cov`` rearranged to ``model.params`` (NaN where the method has no such parameter)."""
    if est.cov is None:
        return None
    idx = [est.model.index(n) if n in est.model.params else -1 for n in model.params]
    C = np.full((model.k, model.k), np.nan)
    for a, ia in enumerate(idx):
        for b, ib in enumerate(idx):
            if ia >= 0 and ib >= 0:
                C[a, b] = est.cov[ia, ib]
    return C
