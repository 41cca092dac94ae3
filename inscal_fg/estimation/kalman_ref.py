"""The 2003 paper's Kalman-filter pipeline (the reference), and an error-state EKF.

Two classical estimators live here, both on :class:`inscal_fg.session.Session` data and both
returning :class:`inscal_fg.results.Estimate`:

* :func:`paper_pipeline` -- the paper's method (Guo, Zhu, Li, Li 2003, sections 2.3 and 3), step
  by step, with its equation numbers beside the lines:

  1. each theodolite reading is carried into the local level frame with the INS-*reported*
     attitude (the theodolite taken as calibrated; known theodolite terms may be passed and are
     removed first), giving the measured star az/el; deviation = measured - reference;
  2. per star pass, a 2-state Kalman filter (eq. (7)-(19)) on the elevation deviation, state
     ``[angle, rate]``, ``F = [[1, T], [0, 1]]``, ``H = [1, 0]``, random-acceleration process
     noise ``Q = Sw^2 [[T^4/4, T^3/2], [T^3/2, T^2]]``, ``R = Sr^2``, ``X0 = 0``, ``P0 = I``;
  3. the filtered deviations averaged per pass, and the INS level offsets solved by least
     squares over passes at two or more azimuths from section 2.3's linear relation
     ``dE = dSa cos A + dPs sin A`` (eq. (5)-(6): ``dG = sqrt(dSa^2 + dPs^2) cos(A - A_c)``);
     then, with the level corrected, the same filter on the azimuth deviation gives the heading
     offset.

* :func:`ekf` -- what an engineer would build today without a factor graph: an error-state
  extended Kalman filter whose state is the chosen parameter vector itself (``frames.Model``),
  with the exact measurement model of ``frames.residual_and_jacobian``, one sighting (a 2-D sky
  residual) at a time, Joseph-form covariance update, optional random-walk process noise per
  parameter and an optional iterated update (IEKF).

Units. Radians inside, as everywhere in the package, with two documented exceptions at the
paper's edge: the paper's 2-state filter works in **degrees** (its Sw, Sr are given in degrees),
so :func:`paper_filter_scalar`, :func:`paper_filter_filterpy` and :func:`paper_smoother_rts`
take and return degrees (state ``[deg, deg/s]``, ``P`` in ``deg^2``, ``deg^2/s``, ``deg^2/s^2``).
The paper's ``P0 = I`` therefore means ``1 deg^2`` -- a prior sigma of 1 degree (3600 arcsec) on
a deviation of about 100 arcsec. Had the paper meant ``I rad^2`` the prior would be 57 degrees,
and ``I arcsec^2`` would be a strong prior pulling toward zero. This is the ``p0_unit``
parameter ("deg" by default), because it changes how fast the filter converges.

Kalman glossary (filterpy's symbols): ``x`` state, ``P`` its covariance, ``F`` transition,
``Q`` process noise, ``H`` measurement matrix, ``R`` measurement noise, ``K`` gain, ``y``
innovation, ``S`` innovation covariance.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..inputs.session import Session
from ..model import frames
from ..model.frames import ARCSEC, INS_PARAMS, THEODOLITE_PARAMS, Model
from ..model.identifiability import analyze
from ..model.priors import check_priors
from ..plumbing.errors import EstimationError, InputError
from .results import Estimate, held_values

DEG = np.pi / 180.0
"""One degree in radians."""

# paper section 3.3: "dynamic noise 0.082 deg, observation noise 0.027 deg" (level, Table 3)
PAPER_LEVEL_SW_DEG = 0.082
PAPER_LEVEL_SR_DEG = 0.027
# paper section 3.3: "dynamic noise 0.0015 deg, observation noise 0.082 deg" (heading, Table 4)
PAPER_HEADING_SW_DEG = 0.0015
PAPER_HEADING_SR_DEG = 0.082

_UNIT_IN_DEG = {"deg": 1.0, "rad": 180.0 / np.pi, "arcmin": 1.0 / 60.0, "arcsec": 1.0 / 3600.0}


# --------------------------------------------------------------------------------------------
# Step 2: the paper's 2-state filter, three implementations of one model
# --------------------------------------------------------------------------------------------
def paper_transition(dt_s: float) -> np.ndarray:
    """Paper eq. (13): ``Phi = [[1, T], [0, 1]]`` for a step of ``T = dt_s`` seconds."""
    return np.array([[1.0, dt_s], [0.0, 1.0]])


def paper_process_noise(dt_s: float, sw: float) -> np.ndarray:
    """The paper's random-acceleration process noise (section 3.2, after eq. (13)).

    ``Gamma = [T^2/2, T]^T``, ``Q = Gamma Sw^2 Gamma^T``:
    ``q11 = Sw^2 T^4 / 4``, ``q12 = Sw^2 T^3 / 2``, ``q22 = Sw^2 T^2``. ``sw`` is the standard
    deviation of the per-step random acceleration (units of the state per s^2); the result is
    in (state units)^2. This is filterpy's ``Q_discrete_white_noise(2, dt, sw**2)``.
    """
    T = float(dt_s)
    s2 = float(sw) ** 2
    q11 = 0.25 * s2 * T**4
    q12 = 0.5 * s2 * T**3
    q22 = s2 * T**2
    return np.array([[q11, q12], [q12, q22]])


def _p0_matrix(p0_unit: str | np.ndarray) -> np.ndarray:
    """Paper eq. (19) ``P0 = I`` in the chosen unit, expressed in degrees^2 (2x2)."""
    if isinstance(p0_unit, str):
        if p0_unit not in _UNIT_IN_DEG:
            raise ValueError(f"p0_unit must be one of {sorted(_UNIT_IN_DEG)}, not {p0_unit!r}")
        return np.eye(2) * _UNIT_IN_DEG[p0_unit] ** 2
    p0 = np.asarray(p0_unit, dtype=float)
    if p0.shape != (2, 2):
        raise ValueError("P0 given as an array must be 2x2 (deg^2)")
    return p0.copy()


def _steps(z: np.ndarray, dt_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(z, dtype=float).ravel()
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), z.shape).astype(float)
    if np.any(dt < 0) or not np.all(np.isfinite(dt)):
        raise ValueError("time steps must be finite and >= 0")
    return z, dt


def paper_filter_scalar(
    z_deg: np.ndarray,
    dt_s: np.ndarray | float,
    sw_deg: float,
    sr_deg: float,
    p0_unit: str | np.ndarray = "deg",
    x0: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's 2-state filter written out as its scalar recursion, eq. (13)-(18).

    ``z_deg`` (n,) are the deviations (deg) of one pass; ``dt_s`` (n,) or scalar is the step
    ``T`` *into* each sighting (the first one predicts from ``X0, P0``, eq. (19), over
    ``dt_s[0]``). Every step predicts, then updates (the paper's Fig. 2 order).

    Returns the filtered states (n, 2) ``[angle deg, rate deg/s]`` and covariances (n, 2, 2).
    """
    z, dt = _steps(z_deg, dt_s)
    P0 = _p0_matrix(p0_unit)
    R = float(sr_deg) ** 2  # R_k = S_R * S_R
    s2 = float(sw_deg) ** 2
    x1, x2 = float(x0[0]), float(x0[1])  # eq. (19): X0 = 0
    p11, p12, p22 = float(P0[0, 0]), float(P0[0, 1]), float(P0[1, 1])  # eq. (19): P0 = I
    xs = np.empty((z.size, 2))
    Ps = np.empty((z.size, 2, 2))
    for k in range(z.size):
        T = float(dt[k])
        q11 = 0.25 * s2 * T**4  # q11 = Sw^2 T^4 / 4
        q12 = 0.5 * s2 * T**3  # q12 = Sw^2 T^3 / 2
        q22 = s2 * T * T  # q22 = Sw^2 T^2
        # prior state: x1 = x1 + T x2, x2 = x2  (eq. (13), X_k/k-1 = Phi X_k-1)
        x1p = x1 + T * x2
        x2p = x2
        # prior covariance (eq. (9) written out)
        P1_11 = p11 + 2.0 * T * p12 + T * T * p22 + q11
        P1_12 = p12 + T * p22 + q12
        P1_22 = p22 + q22
        # optimal gain, eq. (11) with H = [1, 0]: K1 = P11 / (P11 + R), K2 = P12 / (P11 + R)
        s = P1_11 + R
        K1 = P1_11 / s
        K2 = P1_12 / s
        # posterior covariance, eq. (14)-(15)
        p11 = (1.0 - K1) * P1_11
        p12 = (1.0 - K1) * P1_12
        p22 = P1_22 - K2 * P1_12
        # posterior state, eq. (16)-(17)
        innov = z[k] - x1p
        x1 = x1p + K1 * innov
        x2 = x2p + K2 * innov
        # eq. (18): the posterior becomes the next step's X0, P0
        xs[k, 0] = x1
        xs[k, 1] = x2
        Ps[k, 0, 0] = p11
        Ps[k, 0, 1] = Ps[k, 1, 0] = p12
        Ps[k, 1, 1] = p22
    return xs, Ps


def _filterpy_kf(sr_deg: float, p0_unit: str | np.ndarray, x0: tuple[float, float]):
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.array([float(x0[0]), float(x0[1])])  # eq. (19)
    kf.P = _p0_matrix(p0_unit)  # eq. (19)
    kf.H = np.array([[1.0, 0.0]])  # eq. (13)
    kf.R = np.array([[float(sr_deg) ** 2]])
    return kf


def paper_filter_filterpy(
    z_deg: np.ndarray,
    dt_s: np.ndarray | float,
    sw_deg: float,
    sr_deg: float,
    p0_unit: str | np.ndarray = "deg",
    x0: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """The same filter as :func:`paper_filter_scalar` through ``filterpy.kalman.KalmanFilter``
    (``batch_filter``: predict, then update, at every step), with ``Q`` from
    ``filterpy.common.Q_discrete_white_noise(2, T, Sw^2)``. Same arguments, same returns."""
    from filterpy.common import Q_discrete_white_noise

    z, dt = _steps(z_deg, dt_s)
    kf = _filterpy_kf(sr_deg, p0_unit, x0)
    Fs = [paper_transition(T) for T in dt]
    Qs = [Q_discrete_white_noise(dim=2, dt=float(T), var=float(sw_deg) ** 2) for T in dt]
    xs, Ps, _, _ = kf.batch_filter(z, Fs=Fs, Qs=Qs)
    return np.asarray(xs, dtype=float).reshape(z.size, 2), np.asarray(Ps, dtype=float)


def paper_smoother_rts(
    z_deg: np.ndarray,
    dt_s: np.ndarray | float,
    sw_deg: float,
    sr_deg: float,
    p0_unit: str | np.ndarray = "deg",
    x0: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's filter given the benefit of smoothing: filterpy's forward filter followed by
    ``filterpy.kalman.rts_smoother`` on the same model. Returns smoothed states (n, 2) and
    covariances (n, 2, 2), degrees as in :func:`paper_filter_scalar`.

    filterpy's smoother uses ``Fs[k], Qs[k]`` for the step from k to k+1, whereas the forward
    filter used them for the step into k; the lists are shifted accordingly.
    """
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import rts_smoother

    z, dt = _steps(z_deg, dt_s)
    xs, Ps = paper_filter_filterpy(z, dt, sw_deg, sr_deg, p0_unit, x0)
    nxt = np.append(dt[1:], dt[-1:]) if dt.size else dt
    Fs = [paper_transition(T) for T in nxt]
    Qs = [Q_discrete_white_noise(dim=2, dt=float(T), var=float(sw_deg) ** 2) for T in nxt]
    xsm, Psm, _, _ = rts_smoother(xs, Ps, Fs, Qs)
    return np.asarray(xsm, dtype=float), np.asarray(Psm, dtype=float)


_FILTERS = {
    "scalar": paper_filter_scalar,
    "filterpy": paper_filter_filterpy,
    "rts": paper_smoother_rts,
}


def paper_nis(
    z_deg: np.ndarray,
    dt_s: np.ndarray | float,
    sw_deg: float,
    sr_deg: float,
    xs: np.ndarray,
    Ps: np.ndarray,
    p0_unit: str | np.ndarray = "deg",
    x0: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Normalized innovation squared of each step of the paper's filter, from its filtered
    states ``xs`` (n, 2) and covariances ``Ps`` (n, 2, 2) (:func:`paper_filter_scalar`):
    ``nu^2 / S`` with the innovation ``nu = z_k - (x1 + T x2)`` of the prior (eq. (13)) and
    ``S = P11_prior + R`` (eq. (9), (11)); chi2 with 1 degree of freedom for a consistent
    filter."""
    z, dt = _steps(z_deg, dt_s)
    P0 = _p0_matrix(p0_unit)
    x_prev = np.vstack([np.asarray(x0, dtype=float)[None, :], xs[:-1]])
    P_prev = np.concatenate([P0[None], Ps[:-1]], 0)
    s2 = float(sw_deg) ** 2
    x1p = x_prev[:, 0] + dt * x_prev[:, 1]
    p11 = P_prev[:, 0, 0] + 2.0 * dt * P_prev[:, 0, 1] + dt * dt * P_prev[:, 1, 1]
    S = p11 + 0.25 * s2 * dt**4 + float(sr_deg) ** 2
    return (z - x1p) ** 2 / S


# --------------------------------------------------------------------------------------------
# Passes and the first-order relations of section 2.3, taken from frames
# --------------------------------------------------------------------------------------------
def split_passes(session: Session, gap_s: float | None = None, jump_deg: float = 1.0) -> np.ndarray:
    """Pass label (N,) int, 0..P-1 in order of first appearance, for each sighting.

    ``Session.pass_id`` when the session has it. Otherwise a new pass starts where the star
    changes (``Session.star``), where the time step exceeds ``gap_s`` (default: 5 times the
    median step), or where the reference direction or the star's deck azimuth
    (``ref_az - heading``) jumps by more than ``jump_deg`` between consecutive sightings (another
    star, or a step change of heading between runs).
    """
    n = session.n
    if session.pass_id is not None:
        _, first, inverse = np.unique(
            np.asarray(session.pass_id).astype(str), return_index=True, return_inverse=True
        )
        order = np.argsort(np.argsort(first))
        return order[inverse].astype(int)
    if n == 0:
        return np.zeros(0, dtype=int)
    new = np.zeros(n, dtype=bool)
    new[0] = True
    dt = np.diff(session.t_s)
    if gap_s is None:
        pos = dt[dt > 0]
        gap_s = 5.0 * float(np.median(pos)) if pos.size else np.inf
    new[1:] |= (dt > gap_s) | (dt < 0)
    if session.star is not None:
        s = np.asarray(session.star).astype(str)
        new[1:] |= s[1:] != s[:-1]
    u = frames.azel_to_vector(session.ref_az, session.ref_el)
    cosang = np.clip(np.einsum("ij,ij->i", u[1:], u[:-1]), -1.0, 1.0)
    new[1:] |= np.arccos(cosang) > jump_deg * DEG
    deck_az = session.ref_az - session.heading
    new[1:] |= np.abs(frames.wrap_pi(np.diff(deck_az))) > jump_deg * DEG
    return np.cumsum(new) - 1


def level_relation_matrix(ins_model: str, el_rad: float = 40.0 * DEG) -> np.ndarray:
    """The 2x2 matrix ``M`` with ``(dSa, dPs) = M (level params)`` of section 2.3, from frames.

    To first order, with the ship level, an INS level error shows as an elevation deviation
    ``dE = dSa cos A + dPs sin A`` (eq. (5)-(6)) of a star at azimuth ``A`` -- the star's deck
    azimuth for the ``euler`` model (offsets of the reported roll, pitch), its geographic
    azimuth for the ``level`` model (a rotation of the level frame). ``M``'s rows are
    ``d(E_measured)/d(params)`` at ``A = 0`` and ``A = 90 deg``, taken from
    ``frames.predict_reading``'s Jacobian (level ship, heading 0, so the deck reading's elevation
    is the measured elevation). Expect ``dSa = dpitch, dPs = -droll`` (euler) and
    ``dSa = eps_e, dPs = -eps_n`` (level).
    """
    names = INS_PARAMS[ins_model][:2]
    model = Model(ins_model, names)
    z2 = np.zeros(2)
    _, _, J = frames.predict_reading(
        np.array([0.0, 0.5 * np.pi]), np.full(2, el_rad), z2, z2, z2, np.zeros(2), model,
        jacobian=True,
    )  # fmt: skip
    return J[:, 1, :].copy()


def heading_relation(ins_model: str, el_rad: float = 40.0 * DEG) -> float:
    """``d(A_measured)/d(heading param)`` with the ship level, from frames (expect +1): the
    measured azimuth moves by the heading offset (euler ``dheading``, level ``eps_d``)."""
    name = INS_PARAMS[ins_model][2]
    _, _, J = frames.predict_reading(
        np.zeros(1), np.full(1, el_rad), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1),
        Model(ins_model, (name,)), jacobian=True,
    )  # fmt: skip
    return float(J[0, 0, 0])


def measured_level_direction(
    session: Session,
    ins_model: str = "euler",
    correction_arcsec: Mapping[str, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Paper step 1: the measured star az/el (rad) in the local level frame.

    Each reading is carried into the level frame with the INS-reported attitude
    (``frames.reading_to_level``). ``correction_arcsec`` -- known theodolite terms and/or INS
    offsets already estimated -- are removed first with ``frames.correct_reading``.
    """
    corr = {k: float(v) for k, v in (correction_arcsec or {}).items()}
    s = session
    if not corr:
        return frames.reading_to_level(s.theo_az, s.theo_el, s.roll, s.pitch, s.heading)
    model = Model(ins_model, tuple(corr))
    x = frames.params_vector(model, corr)
    return frames.correct_reading(s.theo_az, s.theo_el, s.roll, s.pitch, s.heading, x, model)


# --------------------------------------------------------------------------------------------
# The paper's pipeline
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChannelSettings:
    """One channel of the paper's filter: Sw (process, deg/s^2 per step), Sr (measurement,
    deg) and the unit of ``P0 = I``."""

    sw_deg: float
    sr_deg: float
    p0_unit: str = "deg"


def _filter_passes(
    z_rad: np.ndarray,
    t_s: np.ndarray,
    labels: np.ndarray,
    settings: ChannelSettings,
    implementation: str,
    nis: np.ndarray | None = None,
) -> np.ndarray:
    """Run the 2-state filter on each pass of a deviation series; filtered angle (rad) (N,).
    ``nis`` (N,), if given, receives each step's normalized innovation squared
    (:func:`paper_nis`; the forward filter's, also for ``rts``)."""
    out = np.empty_like(z_rad)
    run = _FILTERS[implementation]
    for p in range(int(labels.max()) + 1 if labels.size else 0):
        idx = np.flatnonzero(labels == p)
        t = t_s[idx]
        dt = np.diff(t)
        if np.any(dt < 0):
            raise InputError(
                f"star pass {p + 1} (sighting {int(idx[np.argmax(dt < 0) + 1]) + 1}): time goes "
                "backwards within the pass; the paper's filter needs each pass in time order: "
                "sort the session by time"
            )
        first = float(np.median(dt)) if dt.size else 0.0
        dt = np.concatenate([[first], dt])
        zd = z_rad[idx] / DEG
        xs, _ = run(zd, dt, settings.sw_deg, settings.sr_deg, settings.p0_unit)
        out[idx] = xs[:, 0] * DEG
        if nis is not None:
            xf, Pf = (
                (xs, _)
                if implementation != "rts"
                else paper_filter_filterpy(
                    zd, dt, settings.sw_deg, settings.sr_deg, settings.p0_unit
                )
            )
            nis[idx] = paper_nis(zd, dt, settings.sw_deg, settings.sr_deg, xf, Pf, settings.p0_unit)
    return out


def _eval_points(n: int, history_points: int) -> np.ndarray:
    """1-based sighting counts at which the history is evaluated (all when n is small)."""
    if n <= history_points:
        return np.arange(1, n + 1)
    return np.unique(np.linspace(1, n, history_points).round().astype(int))


def _partial_pass_means(
    values: np.ndarray, labels: np.ndarray, counts: np.ndarray, burn_in: int
) -> tuple[np.ndarray, np.ndarray]:
    """For each pass p and each count m (sightings 0..m-1 seen): mean of ``values`` (N, c)
    over the pass's seen sightings after its first ``burn_in``; (P, M, c) means, (P, M) sizes."""
    P = int(labels.max()) + 1
    means = np.full((P, counts.size, values.shape[1]), np.nan)
    sizes = np.zeros((P, counts.size), dtype=int)
    for p in range(P):
        idx = np.flatnonzero(labels == p)[burn_in:]
        if idx.size == 0:
            continue
        cs = np.cumsum(values[idx], axis=0)
        seen = np.searchsorted(idx, counts, side="left")  # sightings of p with index < m
        ok = seen > 0
        means[p, ok] = cs[seen[ok] - 1] / seen[ok][:, None]
        sizes[p] = seen
    return means, sizes


def _solve_level(rows: np.ndarray, y: np.ndarray, valid: np.ndarray, cond_max: float) -> tuple:
    """Least squares over passes of ``y_p = rows_p . (dSa, dPs)``, batched over the leading axis.

    ``rows`` (M, P, 2), ``y`` (M, P), ``valid`` (M, P). Returns (M, 2) solutions (NaN where the
    passes do not span two azimuths) and the (M,) condition numbers.
    """
    w = valid.astype(float)
    r = np.where(valid[..., None], rows, 0.0)
    yy = np.where(valid, y, 0.0)
    N = np.einsum("mp,mpi,mpj->mij", w, r, r)
    b = np.einsum("mp,mpi,mp->mi", w, r, yy)
    ev = np.linalg.eigvalsh(N)
    cond = np.where(ev[:, 0] > 0, ev[:, 1] / np.where(ev[:, 0] > 0, ev[:, 0], 1.0), np.inf)
    ok = cond < cond_max
    sol = np.full((N.shape[0], 2), np.nan)
    if np.any(ok):
        sol[ok] = np.linalg.solve(N[ok], b[ok][..., None])[..., 0]
    return sol, cond


def paper_pipeline(
    session: Session,
    ins_model: str = "euler",
    theodolite_arcsec: Mapping[str, float] | None = None,
    level: ChannelSettings | None = None,
    heading: ChannelSettings | None = None,
    p0_unit: str | None = None,
    implementation: str = "scalar",
    estimate_heading: bool = True,
    level_arcsec: Mapping[str, float] | None = None,
    burn_in: int = 0,
    gap_s: float | None = None,
    jump_deg: float = 1.0,
    cond_max: float = 1e6,
    history_points: int = 2000,
) -> Estimate:
    """The paper's method on a session: INS level offsets, then the heading offset.

    Parameters
    ----------
    session : the sightings (``pass_id`` used when present, else :func:`split_passes`).
    ins_model : ``euler`` -> estimates ``droll dpitch dheading``; ``level`` ->
        ``eps_n eps_e eps_d``.
    theodolite_arcsec : known theodolite terms ``{NAME: arcsec}`` (``THEODOLITE_PARAMS``),
        removed before step 1 -- the paper assumes the theodolite calibrated.
    level, heading : the filter settings of each channel; default the paper's (level
        Sw = 0.082 deg, Sr = 0.027 deg; heading Sw = 0.0015 deg, Sr = 0.082 deg), P0 = I deg^2.
    p0_unit : overrides both channels' unit of ``P0 = I`` ("deg", "rad", "arcmin", "arcsec").
    implementation : "scalar" (eq. (14)-(18) written out), "filterpy" (same numbers), or "rts"
        (filterpy's forward filter + RTS smoother: the paper's filter given smoothing).
    estimate_heading : also run the azimuth channel (the paper's second calibration).
    level_arcsec : known INS level offsets ``{droll, dpitch}`` (or ``{eps_n, eps_e}``), e.g.
        from an earlier level calibration: the level stage is skipped and these are used to
        correct the level before the heading stage -- the paper's order ("with the first
        calibration's result correct the INS level, then calibrate the heading"). They are
        returned as given, marked not determined by this session.
    burn_in : sightings at the start of each pass left out of its mean (the paper: 0).
    gap_s, jump_deg : how passes are found without ``pass_id`` (:func:`split_passes`).
    cond_max : largest condition number of the passes' 2x2 normal matrix accepted as "two or
        more azimuths".
    history_points : the history is evaluated after every sighting up to this many sightings,
        else at this many evenly spaced counts.

    Returns
    -------
    Estimate with method "kalman_paper" (or "kalman_paper_rts"), ``cov`` None (the paper gives
    no covariance: its filter's P describes the deviation's track, not the offsets), ``history``
    ``{"n", "x"}`` (level from the passes seen so far; heading from the second stage, run with
    the final level correction), ``info`` with the per-pass results and the settings used.
    """
    t_start = time.perf_counter()
    if implementation not in _FILTERS:
        raise ValueError(f"implementation must be one of {sorted(_FILTERS)}")
    if session.n < 2:
        raise EstimationError("the paper's pipeline needs at least two sightings")
    level, heading = _channel_settings(level, heading, p0_unit)
    theo = _known_theodolite(theodolite_arcsec)
    names = INS_PARAMS[ins_model]
    model = Model(ins_model, names)
    labels = split_passes(session, gap_s=gap_s, jump_deg=jump_deg)
    s = session
    lv = _level_stage(
        s, ins_model, theo, labels, level, implementation, burn_in, cond_max, history_points,
        level_arcsec,
    )  # fmt: skip
    x, determined = lv.x, lv.determined
    # heading: step 1 again with the level corrected, then the azimuth channel
    head_hist = np.full(lv.counts.size, np.nan)
    dA = dA_f = nis_heading = None
    if estimate_heading:
        corr = dict(theo)
        if determined[0] or level_arcsec is not None:
            corr.update({names[0]: x[0] / ARCSEC, names[1]: x[1] / ARCSEC})
        dA, dA_f, nis_heading, head_hist = _heading_stage(
            s, ins_model, corr, labels, heading, implementation, lv.counts, burn_in
        )
        x[2] = head_hist[-1]
    else:
        determined[2] = False
    history_x = np.column_stack([lv.level_hist, head_hist])

    passes = _pass_report(s, labels, burn_in, lv.A, ins_model, lv.dE, lv.dE_f, dA, dA_f)
    rms, sky_rms = _fit_rms(s, model, x, theo)
    d_sa, d_ps = lv.sapd[-1]
    info: dict[str, Any] = {
        "passes": passes,
        "dSa_arcsec": float(d_sa / ARCSEC),
        "dPs_arcsec": float(d_ps / ARCSEC),
        "level_tilt_arcsec": float(np.hypot(d_sa, d_ps) / ARCSEC),  # sqrt(dSa^2 + dPs^2)
        "level_tilt_azimuth_deg": float(frames.wrap_2pi(np.arctan2(d_ps, d_sa)) / DEG),  # A_c
        "level_condition": float(lv.cond[-1]),
        "relation_matrix": lv.M.tolist(),
        "settings": {
            "level": vars(level),
            "heading": vars(heading),
            "implementation": implementation,
            "burn_in": burn_in,
            "theodolite_arcsec": theo,
            "level_arcsec_given": None if level_arcsec is None else dict(level_arcsec),
            "P0": "I in " + level.p0_unit + "^2 (state [angle, rate] in deg, deg/s)",
        },
        "warnings": lv.warnings,
    }
    info.update(_innovation_info(lv.nis_level, nis_heading, s.n))
    return Estimate(
        method="kalman_paper_rts" if implementation == "rts" else "kalman_paper",
        model=model,
        x=x,
        cov=None,
        determined=determined,
        iterations=0,
        time_s=time.perf_counter() - t_start,
        rms_arcsec=rms,
        sky_rms_arcsec=sky_rms,
        history={"n": lv.counts, "x": history_x, "sigma": None},
        info=info,
    )


def _channel_settings(
    level: ChannelSettings | None, heading: ChannelSettings | None, p0_unit: str | None
) -> tuple[ChannelSettings, ChannelSettings]:
    """The two channels' settings: the paper's unless given, ``p0_unit`` overriding both."""
    level = level or ChannelSettings(PAPER_LEVEL_SW_DEG, PAPER_LEVEL_SR_DEG)
    heading = heading or ChannelSettings(PAPER_HEADING_SW_DEG, PAPER_HEADING_SR_DEG)
    if p0_unit is not None:
        level = ChannelSettings(level.sw_deg, level.sr_deg, p0_unit)
        heading = ChannelSettings(heading.sw_deg, heading.sr_deg, p0_unit)
    return level, heading


def _known_theodolite(theodolite_arcsec: Mapping[str, float] | None) -> dict[str, float]:
    """The known theodolite terms (arcsec), names checked."""
    theo = {k: float(v) for k, v in (theodolite_arcsec or {}).items()}
    for name in theo:
        if name not in THEODOLITE_PARAMS:
            raise InputError(
                f"unknown theodolite term {name!r}; known: {' '.join(THEODOLITE_PARAMS)}"
            )
    return theo


@dataclass
class _LevelStage:
    """What the level stage of :func:`paper_pipeline` leaves: the elevation deviations (raw
    ``dE``, filtered ``dE_f``, their ``nis_level``), the deck (or geographic) azimuths ``A``,
    the relation matrix ``M``, the history's sighting ``counts``, ``(dSa, dPs)`` per count
    (``sapd``) with the normal matrix's condition ``cond``, the level parameters' history
    ``level_hist``, the answer so far ``x`` (heading 0) and ``determined``, and warnings."""

    dE: np.ndarray
    dE_f: np.ndarray
    nis_level: np.ndarray
    A: np.ndarray
    M: np.ndarray
    counts: np.ndarray
    sapd: np.ndarray
    cond: np.ndarray
    level_hist: np.ndarray
    x: np.ndarray
    determined: np.ndarray
    warnings: list[str]


def _level_stage(
    s: Session,
    ins_model: str,
    theo: dict[str, float],
    labels: np.ndarray,
    level: ChannelSettings,
    implementation: str,
    burn_in: int,
    cond_max: float,
    history_points: int,
    level_arcsec: Mapping[str, float] | None,
) -> _LevelStage:
    """Steps 1-3 of the paper on the elevation channel: the INS level offsets."""
    names = INS_PARAMS[ins_model]
    P = int(labels.max()) + 1
    # step 1: measured direction in the level frame; deviation = measured - reference
    az1, el1 = measured_level_direction(s, ins_model, theo)
    dE = el1 - s.ref_el  # paper 2.3: dE = E1 - E0
    # step 2: the 2-state filter, eq. (7)-(19), per pass on the elevation deviation
    nis_level = np.empty(s.n)
    dE_f = _filter_passes(dE, s.t_s, labels, level, implementation, nis_level)
    # step 3: section 2.3, dE = dSa cos A + dPs sin A (eq. (5)-(6)), least squares over passes
    A = s.ref_az - s.heading if ins_model == "euler" else s.ref_az
    M = level_relation_matrix(ins_model, float(np.mean(s.ref_el)))
    counts = _eval_points(s.n, history_points)
    if counts[-1] != s.n:
        counts = np.append(counts, s.n)
    vals = np.stack([dE_f, np.cos(A), np.sin(A), dE], -1)
    means, sizes = _partial_pass_means(vals, labels, counts, burn_in)  # (P, M, 4)
    rows = np.moveaxis(means[..., 1:3], 0, 1)  # (M, P, 2)
    y = np.moveaxis(means[..., 0], 0, 1)  # (M, P)
    valid = np.moveaxis(sizes > 0, 0, 1)
    sapd, cond = _solve_level(rows, y, valid, cond_max)  # (M, 2): (dSa, dPs)
    Minv = np.linalg.inv(M)
    level_hist = sapd @ Minv.T  # (level params) = M^-1 (dSa, dPs)
    x = np.zeros(3)
    determined = np.ones(3, dtype=bool)
    warnings: list[str] = []
    if level_arcsec is not None:
        unknown = set(level_arcsec) - set(names[:2])
        if unknown:
            raise InputError(
                f"level_arcsec takes {names[0]} and {names[1]} for the {ins_model} model, "
                f"not {' '.join(sorted(unknown))}"
            )
        given = np.array([float(level_arcsec.get(nm, 0.0)) * ARCSEC for nm in names[:2]])
        level_hist = np.broadcast_to(given, level_hist.shape).copy()
        x[:2] = given
        determined[:2] = False
    elif np.all(np.isfinite(level_hist[-1])):
        x[:2] = level_hist[-1]
    else:
        determined[:2] = False
        warnings.append(
            f"the level needs star passes at two or more azimuths (deck azimuths for the "
            f"euler model); these {P} pass(es) do not span them (condition {cond[-1]:.3g}): "
            f"{names[0]}, {names[1]} left at 0"
        )
    return _LevelStage(
        dE, dE_f, nis_level, A, M, counts, sapd, cond, level_hist, x, determined, warnings
    )


def _heading_stage(
    s: Session,
    ins_model: str,
    corr: dict[str, float],
    labels: np.ndarray,
    heading: ChannelSettings,
    implementation: str,
    counts: np.ndarray,
    burn_in: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The paper's second calibration: step 1 with the level corrected (``corr``: the known
    terms, arcsec), the azimuth channel's filter, the heading offset's history. Returns the raw
    and filtered azimuth deviations, their NIS and the heading's history (rad)."""
    j_head = heading_relation(ins_model, float(np.mean(s.ref_el)))
    az2, _ = measured_level_direction(s, ins_model, corr)
    dA = frames.wrap_pi(az2 - s.ref_az)  # azimuth deviation (an angle, not times cos E)
    nis_heading = np.empty(s.n)
    dA_f = _filter_passes(dA, s.t_s, labels, heading, implementation, nis_heading)
    hm, hs = _partial_pass_means(dA_f[:, None], labels, counts, burn_in)
    seen = hs > 0
    head_hist = np.nansum(np.where(seen, hm[..., 0], 0.0), 0) / np.maximum(seen.sum(0), 1)
    head_hist = np.where(seen.sum(0) > 0, head_hist / j_head, np.nan)
    return dA, dA_f, nis_heading, head_hist


def _pass_report(
    s: Session,
    labels: np.ndarray,
    burn_in: int,
    A: np.ndarray,
    ins_model: str,
    dE: np.ndarray,
    dE_f: np.ndarray,
    dA: np.ndarray | None,
    dA_f: np.ndarray | None,
) -> list[dict[str, Any]]:
    """One record per pass: its sightings, times, mean azimuth and elevation, mean raw and
    filtered deviations (arcsec)."""
    passes: list[dict[str, Any]] = []
    for p in range(int(labels.max()) + 1):
        idx = np.flatnonzero(labels == p)
        use = idx[burn_in:]
        if use.size == 0:
            use = idx
        a_mean = np.arctan2(np.mean(np.sin(A[use])), np.mean(np.cos(A[use])))
        rec: dict[str, Any] = {
            "pass": p,
            "label": None if s.pass_id is None else str(np.asarray(s.pass_id)[idx[0]]),
            "n": int(idx.size),
            "first_row": int(s.row[idx[0]]),
            "t0_s": float(s.t_s[idx[0]]),
            "t1_s": float(s.t_s[idx[-1]]),
            "azimuth_deg": float(frames.wrap_2pi(a_mean) / DEG),
            "azimuth_kind": "deck" if ins_model == "euler" else "geographic",
            "elevation_deg": float(np.mean(s.ref_el[idx]) / DEG),
            "mean_filtered_dE_arcsec": float(np.mean(dE_f[use]) / ARCSEC),
            "mean_raw_dE_arcsec": float(np.mean(dE[use]) / ARCSEC),
        }
        if dA_f is not None:
            rec["mean_filtered_dA_arcsec"] = float(np.mean(dA_f[use]) / ARCSEC)
            rec["mean_raw_dA_arcsec"] = float(np.mean(dA[use]) / ARCSEC)
        passes.append(rec)
    return passes


def _innovation_info(
    nis_level: np.ndarray, nis_heading: np.ndarray | None, n: int
) -> dict[str, Any]:
    """The filter's innovation statistics (both channels; the second half of the sightings)."""
    half = slice(n // 2, None)
    nis_all = [nis_level[half]] + ([] if nis_heading is None else [nis_heading[half]])
    nis_sum = np.sum(nis_all, axis=0)
    return {
        "nis_last_half": {
            "mean": float(np.mean(nis_sum)),
            "n": int(nis_sum.size),
            "dof": len(nis_all),
            "fixed_noise": True,  # the paper's Sr, not the session's noise level
        },
        "mean_nis": float(np.mean(nis_level + (0.0 if nis_heading is None else nis_heading))),
    }


def _fit_rms(
    session: Session, model: Model, x: np.ndarray, fixed_arcsec: Mapping[str, float] | None
) -> tuple[float, float]:
    """(RMS over the 2N sky residual components, sky RMS sqrt(sum r^2 / N)) in arcsec at x."""
    s = session
    fixed = {k: v * ARCSEC for k, v in (fixed_arcsec or {}).items()}
    r, _ = s.residual_and_jacobian(x, model, fixed=fixed, jacobian=False)
    ss = float(np.sum(r * r))
    return float(np.sqrt(ss / r.size) / ARCSEC), float(np.sqrt(ss / s.n) / ARCSEC)


# --------------------------------------------------------------------------------------------
# The error-state extended Kalman filter
# --------------------------------------------------------------------------------------------
def _relinearize_thresholds(P: np.ndarray, relinearize: float) -> np.ndarray:
    """Per-parameter move (state units) that triggers a re-linearization: ``relinearize``, or a
    tenth of the parameter's current sigma where that is larger (a poorly determined parameter,
    e.g. along an unobservable direction, may wander without changing the fit), but never more
    than ``10 relinearize``. The linearization error of a move d is of order d^2: 10 arcsec
    leaves ~5e-4 arcsec, 1 arcsec ~5e-6 arcsec."""
    sd = np.sqrt(np.clip(np.diag(P), 0.0, None))
    return np.clip(0.1 * sd, relinearize, 10.0 * relinearize)


def kalman_sequential(
    measure,
    n: int,
    x0: np.ndarray,
    P0: np.ndarray,
    R_diag: np.ndarray,
    q_rate: np.ndarray | None = None,
    dt_s: np.ndarray | None = None,
    relinearize: float = 0.0,
    block: int = 256,
    iterated: bool = False,
    max_iterations: int = 5,
    tol: float = 1e-12,
) -> dict[str, Any]:
    """Sequential (extended) Kalman filter over ``n`` 2-D measurements, the EKF's engine.

    ``measure(idx, x) -> (r (m, 2), J (m, 2, k))`` gives the residuals ``r = z - h(x)`` of the
    measurements ``idx`` and their Jacobian ``J = dr/dx = -H``. The state is constant apart from
    an optional random walk: before measurement i, ``P += diag(q_rate) dt_s[i]`` (``F = I``).
    Update (per measurement, 2-D): ``y = r(x)``, ``S = H P H^T + R``, ``K = P H^T S^-1``,
    ``x <- x + K y``, Joseph form ``P <- (I - K H) P (I - K H)^T + K R K^T``.

    Linearization: ``r`` and ``J`` are evaluated for a block of measurements at once at the
    current estimate ``x_lin``; within the block ``r_i(x) = r_i(x_lin) + J_i (x - x_lin)`` (first
    order), and the block is re-evaluated at the current ``x`` as soon as ``max |x - x_lin|``
    exceeds ``relinearize``. ``relinearize = 0`` is the textbook EKF (every measurement
    linearized at the current estimate); the error of a tolerance d is of order d^2 (second
    order), e.g. 1e-11 arcsec for d = 0.1 arcsec (the move allowed grows to a tenth of the
    parameter's sigma for poorly determined ones, see :func:`_relinearize_thresholds`).
    ``iterated`` runs the iterated EKF update (Gauss-Newton on each measurement, re-evaluating
    ``measure`` at each iterate) wherever an update moves the estimate beyond the
    re-linearization thresholds -- at every measurement when ``relinearize = 0``; elsewhere
    the block's linearization already holds to second order.

    Returns ``{"x", "P", "x_hist" (n, k), "var_hist" (n, k), "innovations" (n, 2),
    "nis" (n,) = y^T S^-1 y, "post_residuals" (n, 2), "evaluations"}``.
    """
    k = x0.size
    x = np.array(x0, dtype=float)
    P = np.array(P0, dtype=float)
    eye = np.eye(k)
    R_diag = np.asarray(R_diag, dtype=float)
    track = _FilterTrack.empty(n, k)
    rw, q_rw, dt = _random_walk_terms(q_rate, dt_s, n)
    evaluations = 0
    i = 0
    size = 1 if relinearize <= 0 else 8
    while i < n:
        m = min(size, n - i)
        r_blk, J_blk = measure(np.arange(i, i + m), x)
        evaluations += 1
        x_lin = x.copy()
        thr = _relinearize_thresholds(P, relinearize)
        done = 0
        for j in range(m):
            ii = i + j
            if rw is not None:
                P[rw, rw] += q_rw * dt[ii]  # random walk: P <- P + Q, Q = q^2 dt
            Rm = R_diag[ii]
            Jj = J_blk[j]
            y = r_blk[j] + Jj @ (x - x_lin)  # innovation at the current estimate
            K, Si = _kalman_gain(P, Jj, Rm)
            x_prior = x
            x = x_prior + K @ y
            if iterated and np.any(np.abs(x - x_lin) > thr):
                # the update left the linearization's reach: iterate it (IEKF)
                x, Jj, K, Si, extra = _iterated_update(
                    measure, ii, x_prior, (x, Jj, K, Si), P, Rm, max_iterations, tol
                )
                evaluations += extra
            A = eye + K @ Jj  # I - K H
            P = A @ P @ A.T + (K * Rm) @ K.T  # Joseph form
            track.record(ii, y, Si, x, x_prior, Jj, P)
            done = j + 1
            if relinearize > 0 and np.any(np.abs(x - x_lin) > thr):
                break
        i += done
        if relinearize > 0:
            # grow the block while the linearization holds, shrink it when it does not
            size = min(2 * size, 1024) if done == m else max(8, 2 * done)
    return track.result(x, P, evaluations)


@dataclass
class _FilterTrack:
    """What a filter held after each of its ``n`` sightings: the returns of
    :func:`kalman_sequential` and :func:`kalman_information_blocks` besides the final state."""

    x_hist: np.ndarray  # (n, k) estimate after the sighting
    var_hist: np.ndarray  # (n, k) diagonal of its covariance
    innov: np.ndarray  # (n, 2) innovation y at the estimate before the sighting
    nis: np.ndarray  # (n,) y^T S^-1 y
    post: np.ndarray  # (n, 2) the sighting's residual after its update

    @classmethod
    def empty(cls, n: int, k: int) -> _FilterTrack:
        """Uninitialized arrays for n sightings of a k-parameter state (each row is written
        once, when its sighting is processed)."""
        return cls(
            np.empty((n, k)), np.empty((n, k)), np.empty((n, 2)), np.empty(n), np.empty((n, 2))
        )

    def record(
        self,
        ii: int,
        y: np.ndarray,
        Si: np.ndarray,
        x: np.ndarray,
        x_prior: np.ndarray,
        Jj: np.ndarray,
        P: np.ndarray,
    ) -> None:
        """Row ii of one sequential update: innovation y with S^-1 = Si, estimate x prior ->
        x (first-order post-fit residual along the Jacobian Jj) and covariance P after it."""
        self.innov[ii] = y
        self.nis[ii] = y @ Si @ y
        self.post[ii] = y + Jj @ (x - x_prior)
        self.x_hist[ii] = x
        self.var_hist[ii] = np.diag(P)

    def result(self, x: np.ndarray, P: np.ndarray, evaluations: int) -> dict[str, Any]:
        """The filter's return dict (see :func:`kalman_sequential`)."""
        return {
            "x": x,
            "P": P,
            "x_hist": self.x_hist,
            "var_hist": self.var_hist,
            "innovations": self.innov,
            "nis": self.nis,
            "post_residuals": self.post,
            "evaluations": evaluations,
        }


def _random_walk_terms(
    q_rate: np.ndarray | None, dt_s: np.ndarray | None, n: int
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(indices of the random-walk parameters, their q^2 rates, time steps) for the process
    noise ``P[rw, rw] += q_rw dt``, or three Nones when no parameter walks (``F = I``, no Q:
    the filter then skips the process step altogether)."""
    if q_rate is None or not np.any(np.asarray(q_rate) > 0):
        return None, None, None
    rw = np.flatnonzero(np.asarray(q_rate) > 0)
    q_rw = np.asarray(q_rate, dtype=float)[rw]
    dt = np.zeros(n) if dt_s is None else np.asarray(dt_s, dtype=float)
    return rw, q_rw, dt


def _kalman_gain(P: np.ndarray, Jj: np.ndarray, Rm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, S^-1) of one 2-D measurement with Jacobian ``Jj = -H`` and noise variances ``Rm``:
    ``S = H P H^T + R``, ``K = P H^T S^-1``, S inverted in closed form (2 x 2)."""
    PJt = P @ Jj.T  # (k, 2); H = -J so P H^T = -P J^T
    S = Jj @ PJt
    S[0, 0] += Rm[0]
    S[1, 1] += Rm[1]
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    Si = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
    return -PJt @ Si, Si


def _iterated_update(
    measure,
    ii: int,
    x_prior: np.ndarray,
    first: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    P: np.ndarray,
    Rm: np.ndarray,
    max_iterations: int,
    tol: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """The iterated EKF update of sighting ``ii`` from its first update ``first = (x, J, K,
    S^-1)``: Gauss-Newton on that one measurement, each iterate linearized exactly at itself,
    until a step is below ``tol`` (at most ``max_iterations - 1`` more evaluations). Returns
    (x, the Jacobian, gain and S^-1 of the last iterate -- the covariance update uses them --,
    evaluations made); with no iteration allowed, ``first`` as given."""
    evaluations = 0
    xi, Jj, K, Si = first
    for _ in range(max_iterations - 1):
        r_i, J_i = measure(np.array([ii]), xi)
        evaluations += 1
        Jj = J_i[0]
        PJt = P @ Jj.T
        S = Jj @ PJt
        S[0, 0] += Rm[0]
        S[1, 1] += Rm[1]
        Si = np.linalg.inv(S)
        K = -PJt @ Si
        # IEKF: x+ = x- + K (r(xi) + J (x- - xi))   [H = -J]
        x_new = x_prior + K @ (r_i[0] + Jj @ (x_prior - xi))
        step = np.max(np.abs(x_new - xi))
        xi = x_new
        if step <= tol:
            break
    return xi, Jj, K, Si, evaluations


def kalman_information_blocks(
    measure,
    n: int,
    x0: np.ndarray,
    P0: np.ndarray,
    R_diag: np.ndarray,
    relinearize: float,
    block: int = 1024,
) -> dict[str, Any]:
    """The same filter as :func:`kalman_sequential` for constant parameters (no process noise),
    vectorized over each linearization block in information form.

    Within a block linearized at ``x_lin`` (the estimate at its start, covariance ``P_s``), the
    Kalman filter after sighting i of the block is exactly recursive least squares:
    ``Lambda_i = P_s^-1 + sum_{j<=i} J_j^T R_j^-1 J_j``, ``x_i = x_lin - Lambda_i^-1
    sum_{j<=i} J_j^T R_j^-1 r_j(x_lin)``, ``P_i = Lambda_i^-1`` -- cumulative sums and one
    batched solve instead of a Python loop. The block ends at the first sighting after which
    the estimate has moved by more than the thresholds of :func:`_relinearize_thresholds`, and
    the next block is linearized there, as in :func:`kalman_sequential`. Same returns.
    """
    k = x0.size
    x = np.array(x0, dtype=float)
    P = np.array(P0, dtype=float)
    R_diag = np.asarray(R_diag, dtype=float)
    track = _FilterTrack.empty(n, k)
    evaluations = 0
    i = 0
    size = 8
    while i < n:
        m = min(size, n - i)
        r, J = measure(np.arange(i, i + m), x)
        evaluations += 1
        Ri = 1.0 / R_diag[i : i + m]  # (m, 2)
        JtRi = np.swapaxes(J, 1, 2) * Ri[:, None, :]  # (m, k, 2)
        Lam = np.linalg.inv(0.5 * (P + P.T)) + np.cumsum(JtRi @ J, axis=0)  # (m, k, k)
        g = np.cumsum(np.einsum("mka,ma->mk", JtRi, r), axis=0)
        Ps = np.linalg.inv(Lam)
        xs = x - np.einsum("mij,mj->mi", Ps, g)
        moved = np.any(np.abs(xs - x) > _relinearize_thresholds(P, relinearize), axis=1)
        done = int(np.argmax(moved)) + 1 if moved.any() else m
        # innovation of sighting j at the estimate before it, and its covariance S
        x_before = np.concatenate([x[None], xs[: done - 1]])
        P_before = np.concatenate([P[None], Ps[: done - 1]])
        Jd = J[:done]
        y = r[:done] + np.einsum("mai,mi->ma", Jd, x_before - x)
        S = Jd @ P_before @ np.swapaxes(Jd, 1, 2)
        S[:, 0, 0] += R_diag[i : i + done, 0]
        S[:, 1, 1] += R_diag[i : i + done, 1]
        sl = slice(i, i + done)
        track.innov[sl] = y
        track.nis[sl] = np.einsum("ma,ma->m", y, np.linalg.solve(S, y[..., None])[..., 0])
        track.post[sl] = r[:done] + np.einsum("mai,mi->ma", Jd, xs[:done] - x)
        track.x_hist[sl] = xs[:done]
        track.var_hist[sl] = np.diagonal(Ps[:done], axis1=1, axis2=2)
        x = xs[done - 1].copy()
        P = Ps[done - 1].copy()
        i += done
        size = min(2 * size, block) if done == m else max(8, 2 * done)
    return track.result(x, P, evaluations)


def _parse_priors(
    model: Model, priors: Mapping[str, tuple[float, float]] | None, broad_arcsec: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x0 rad, sigma0 rad, from_user bool) in model order; the priors are checked as every
    estimator checks them (:func:`inscal_fg.priors.check_priors`)."""

    x0 = np.zeros(model.k)
    s0 = np.full(model.k, broad_arcsec * ARCSEC)
    user = np.zeros(model.k, dtype=bool)
    for name, (value, sigma) in check_priors(model, priors).items():
        j = model.index(name)
        x0[j], s0[j], user[j] = value, sigma, True
    return x0, s0, user


def ekf(
    session: Session,
    model: Model | None = None,
    priors: Mapping[str, tuple[float, float]] | None = None,
    prior_sigma_arcsec: float = 3600.0,
    sigma_arcsec: float | None = None,
    random_walk: Mapping[str, float] | None = None,
    fixed_arcsec: Mapping[str, float] | None = None,
    iterated: bool = False,
    relinearize_arcsec: float = 1.0,
    knot_s: float | None = None,
    engine: str = "auto",
    weak_sigma_arcsec: float = 60.0,
) -> Estimate:
    """Error-state EKF: the state is the parameter vector of ``model`` itself.

    Parameters
    ----------
    session : the sightings, processed in file order, one 2-D sky residual at a time
        (``frames.residual_and_jacobian``: azimuth residual times cos E, elevation residual).
    model : ``frames.Model`` (default: the euler model's usual parameter set).
    priors : ``{NAME: (value_arcsec, sigma_arcsec)}``; other parameters start at 0 with
        ``prior_sigma_arcsec`` (broad: 1 degree).
    sigma_arcsec : reading noise (both axes, on the sky). Otherwise the session's
        ``sigma_az`` (times cos E) and ``sigma_el``; otherwise estimated: a pilot run at
        1 arcsec gives s0 from its a-posteriori residuals, ``sum r^2 / (2N - k)``; with user
        priors or random walks the filter is run again with sigma = s0, otherwise (where the
        noise level only scales the covariance) the pilot's covariance is scaled by s0^2.
    random_walk : ``{NAME: q}`` arcsec per sqrt(second): that parameter is a random walk,
        ``Q = q^2 dt`` with dt from ``Session.t_s``, and its track is returned in ``series``.
    fixed_arcsec : values of parameters held fixed (not estimated), e.g. a known theodolite.
    iterated : iterated EKF update (an update that moves the estimate beyond the
        re-linearization thresholds is iterated, each iterate linearized at itself).
    relinearize_arcsec : re-linearize the block of pending sightings when the estimate has
        moved by more than this since the last linearization (for a poorly determined
        parameter: a tenth of its sigma, at most 10 times this); 0: at every sighting.
    knot_s : thin ``series`` to the last sighting of every ``knot_s`` interval (default: every
        sighting).
    engine : "sequential" (:func:`kalman_sequential`: per sighting, Joseph form; needed for
        random walks and the iterated update), "information" (:func:`kalman_information_blocks`:
        the same filter vectorized per linearization block, constant parameters only), or
        "auto" (information where it applies).
    weak_sigma_arcsec : the three-way rule's threshold (docs/conventions.md section 7): a
        parameter on a null direction of the data's information (+ user priors) is
        undetermined; a determined one whose sigma exceeds this is weak.

    Returns
    -------
    Estimate, method "ekf": ``x``, ``cov`` (the filter's final covariance; with random walks,
    that of the final time), ``history`` ``{"n", "x", "sigma"}`` after each sighting, ``series``
    for random-walk parameters, ``info`` (noise used, innovation statistics, evaluations).
    """
    t_start = time.perf_counter()
    model = model or Model()
    s = session
    if s.n == 0:
        raise EstimationError("the EKF needs at least one sighting")
    x0, sig0, user = _parse_priors(model, priors, prior_sigma_arcsec)
    P0 = np.diag(sig0**2)
    fixed = {k: float(v) * ARCSEC for k, v in (fixed_arcsec or {}).items()}
    q_rate = _random_walk_rates(model, random_walk)
    dt = _time_steps(s, q_rate)
    with np.errstate(divide="ignore", invalid="ignore"):  # the same refusal as the factor graph's
        r_start, _ = s.residual_and_jacobian(x0, model, fixed=fixed, jacobian=False)
    frames.check_finite_residuals(r_start, s.row, "the EKF: ")

    def measure(idx: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return s.residual_and_jacobian(x, model, fixed=fixed, rows=idx)

    engine = _ekf_engine(engine, relinearize_arcsec, iterated, q_rate)
    run = _ekf_runner(engine, measure, s.n, x0, P0, q_rate, dt, relinearize_arcsec, iterated)
    out, R_diag, sigma_source = _ekf_noise(run, s, model.k, sigma_arcsec, bool(priors), q_rate)

    x = out["x"]
    P = 0.5 * (out["P"] + out["P"].T)
    ident, determined, weak_directions = _ekf_identifiability(
        measure, s.n, x, model, R_diag, sig0, user, weak_sigma_arcsec
    )
    sigma_hist = np.sqrt(np.clip(out["var_hist"], 0.0, None))
    series = _ekf_series(s, model, q_rate, out["x_hist"], sigma_hist, knot_s)
    rms, sky_rms = _fit_rms(s, model, x, fixed_arcsec)
    info = {
        "sigma_source": sigma_source,
        "noise_sigma_arcsec": float(np.sqrt(np.mean(R_diag)) / ARCSEC),
        **_nis_info(out["nis"]),
        "evaluations": int(out["evaluations"]),
        "engine": engine,
        "weak_directions": weak_directions,
        "iterated": bool(iterated),
        "relinearize_arcsec": float(relinearize_arcsec),
        "random_walk": {k: float(v) for k, v in (random_walk or {}).items()},
        "priors": {k: list(v) for k, v in (priors or {}).items()},
        "prior_sigma_arcsec": float(prior_sigma_arcsec),
        **held_values(fixed_arcsec),
    }
    return Estimate(
        method="ekf",
        model=model,
        x=x,
        cov=P,
        determined=determined,
        weak_sigma_arcsec=float(weak_sigma_arcsec),
        iterations=int(out["evaluations"]),
        time_s=time.perf_counter() - t_start,
        rms_arcsec=rms,
        sky_rms_arcsec=sky_rms,
        history={"n": np.arange(1, s.n + 1), "x": out["x_hist"], "sigma": sigma_hist},
        series=series,
        info=info,
    )


def _random_walk_rates(model: Model, random_walk: Mapping[str, float] | None) -> np.ndarray:
    """Per-parameter process-noise rate ``q^2`` (rad^2/s, model order; 0 = constant) from
    ``{NAME: q arcsec/sqrt(s)}``: ``Q = q^2 dt``. Refuses a walk on a parameter that is not
    estimated or a negative intensity (InputError)."""
    q_rate = np.zeros(model.k)
    for name, q in (random_walk or {}).items():
        if name not in model.params:
            raise InputError(
                f"random walk on {name!r}, which is not estimated; "
                f"estimated: {' '.join(model.params)}"
            )
        if q < 0:
            raise InputError(f"random-walk intensity of {name!r} must be >= 0, got {q}")
        q_rate[model.index(name)] = (q * ARCSEC) ** 2  # Q = q^2 dt
    return q_rate


def _time_steps(s: Session, q_rate: np.ndarray) -> np.ndarray:
    """Time from the previous sighting (s, the first 0; backwards steps clipped to 0) for the
    random walk's ``Q = q^2 dt``; with a random walk, time going backwards is refused with
    the row to fix (InputError), as the walk needs the sightings in time order."""
    dt = np.concatenate([[0.0], np.diff(s.t_s)])
    if np.any(q_rate > 0) and np.any(dt < 0):
        i = int(np.argmax(dt < 0))
        raise InputError(
            f"{s.path or 'session'}:{int(s.row[i])}:t_s: time goes backwards; a random walk "
            "needs the sightings in time order: sort the session by time"
        )
    return np.clip(dt, 0.0, None)


def _ekf_engine(engine: str, relinearize_arcsec: float, iterated: bool, q_rate: np.ndarray) -> str:
    """The filter engine :func:`ekf` runs: ``engine`` checked, or for "auto" the information
    engine where it applies (constant parameters, blocks, no iterated update) -- it is the
    same filter, vectorized -- and the sequential one otherwise."""
    if engine == "auto":
        fast = relinearize_arcsec > 0 and not iterated and not np.any(q_rate > 0)
        engine = "information" if fast else "sequential"
    if engine not in ("sequential", "information"):
        raise ValueError(f"engine must be auto, sequential or information, not {engine!r}")
    if engine == "information" and (iterated or np.any(q_rate > 0) or relinearize_arcsec <= 0):
        raise ValueError("the information engine is for constant parameters, not iterated")
    return engine


def _ekf_runner(
    engine: str,
    measure,
    n: int,
    x0: np.ndarray,
    P0: np.ndarray,
    q_rate: np.ndarray,
    dt: np.ndarray,
    relinearize_arcsec: float,
    iterated: bool,
):
    """``run(R_diag) -> filter returns``: one pass of the chosen engine over the n sightings
    from (x0, P0) at the noise variances R_diag (the noise estimation may run it twice)."""

    def run(R_diag: np.ndarray) -> dict[str, Any]:
        if engine == "information":
            return kalman_information_blocks(
                measure, n, x0, P0, R_diag, relinearize=relinearize_arcsec * ARCSEC
            )
        return kalman_sequential(
            measure, n, x0, P0, R_diag, q_rate, dt,
            relinearize=relinearize_arcsec * ARCSEC, iterated=iterated, tol=1e-4 * ARCSEC,
        )  # fmt: skip

    return run


def _nis_info(nis: np.ndarray) -> dict[str, Any]:
    """The EKF's consistency figures from its normalized innovations squared (2 degrees of
    freedom each: a consistent filter has a mean of 2); the last half, after the broad start
    has been forgotten, is the one the filter-health check reads."""
    n = nis.size
    return {
        "mean_nis": float(np.mean(nis)),  # expect 2 for a consistent filter
        "mean_nis_last_half": float(np.mean(nis[n // 2 :])),
        "nis_last_half": {
            "mean": float(np.mean(nis[n // 2 :])),
            "n": int(n - n // 2),
            "dof": 2,
        },
    }


def _ekf_noise(
    run: Any,
    s: Session,
    k: int,
    sigma_arcsec: float | None,
    has_priors: bool,
    q_rate: np.ndarray,
) -> tuple[dict[str, Any], np.ndarray, str]:
    """The EKF's run at its noise level: ``sigma_arcsec``, else the session's sigma columns,
    else estimated from a pilot run (:func:`ekf`'s docstring). Returns the run's output, the
    per-sighting variances ``R_diag`` (N, 2, rad^2) and where the noise came from."""
    sky = s.sky_sigma_rad()
    if sigma_arcsec is not None:
        R_diag = np.full((s.n, 2), (sigma_arcsec * ARCSEC) ** 2)
        sigma_source = "argument"
        out = run(R_diag)
    elif sky is not None:
        R_diag = sky**2
        sigma_source = "session"
        out = run(R_diag)
    else:
        pilot = run(np.full((s.n, 2), ARCSEC**2))
        dof = max(2 * s.n - k, 1)
        s0_arcsec = float(np.sqrt(np.sum(pilot["post_residuals"] ** 2) / dof) / ARCSEC)
        if not (s0_arcsec > 0):
            raise EstimationError("the EKF's residuals are all zero: give sigma_arcsec")
        R_diag = np.full((s.n, 2), (s0_arcsec * ARCSEC) ** 2)
        sigma_source = f"estimated from a pilot run: s0 = {s0_arcsec:.4g} arcsec"
        if has_priors or np.any(q_rate > 0):
            out = run(R_diag)  # the noise level changes the answer: run again
        else:
            # Constant parameters from the broad default prior: a noise level scaled by s0
            # leaves the estimate as it is and scales the covariance by s0^2 (up to the prior's
            # weight, (sigma / prior sigma)^2 / N of the data's).
            c = s0_arcsec**2
            out = dict(pilot, P=pilot["P"] * c, var_hist=pilot["var_hist"] * c)
            out["nis"] = pilot["nis"] / c
            sigma_source += " (covariance of the pilot run scaled by s0^2)"
    return out, R_diag, sigma_source


def _ekf_identifiability(
    measure: Any,
    n: int,
    x: np.ndarray,
    model: Model,
    R_diag: np.ndarray,
    sig0: np.ndarray,
    user: np.ndarray,
    weak_sigma_arcsec: float,
) -> tuple[dict[str, Any], np.ndarray, list[dict[str, Any]]]:
    """Which parameters did the data fix? The three-way rule of every estimator
    (docs/conventions.md section 7): the information of all sightings at the final estimate
    plus the user's priors (not the broad start-up prior); a parameter loading a null
    direction of it is undetermined, whatever the noise level. (The filter's own P is no
    guide there: an EKF re-linearized along an unobservable direction gains spurious
    information -- the known EKF inconsistency.) A large sigma makes a parameter weak.
    Returns the analysis, the determined mask and the directions where the data know less
    than the broad start-up prior (kept for reports)."""
    F = np.zeros((model.k, model.k))
    for start in range(0, n, 50_000):  # in chunks: bounded memory for long sessions
        idx = np.arange(start, min(start + 50_000, n))
        _, J_c = measure(idx, x)
        F += np.einsum("nai,na,naj->ij", J_c, 1.0 / R_diag[idx], J_c)
    P_user = np.diag(np.where(user, 1.0 / sig0**2, 0.0))
    ident = analyze(F + P_user, model.params, weak_sigma_arcsec=weak_sigma_arcsec)
    determined = np.array([nm not in ident["undetermined"] for nm in model.params])
    # the directions where the data know less than the broad start-up prior (kept for reports)
    ev, V = np.linalg.eigh(sig0[:, None] * F * sig0[None, :])
    weak = ev < 1.0
    weak_directions = [
        {
            "information_over_prior": float(ev[j]),
            "loadings": {name: float(V[i, j]) for i, name in enumerate(model.params)},
        }
        for j in np.flatnonzero(weak)
    ]
    return ident, determined, weak_directions


def _ekf_series(
    s: Session,
    model: Model,
    q_rate: np.ndarray,
    x_hist: np.ndarray,
    sigma_hist: np.ndarray,
    knot_s: float | None,
) -> dict[str, list[dict[str, float]]]:
    """The random-walk parameters' tracks (arcsec), thinned to one sighting per ``knot_s``."""
    series: dict[str, list[dict[str, float]]] = {}
    if np.any(q_rate > 0):
        keep = np.arange(s.n)
        if knot_s is not None and knot_s > 0:
            knot = np.floor((s.t_s - s.t_s[0]) / knot_s).astype(np.int64)
            keep = np.flatnonzero(np.append(knot[1:] != knot[:-1], True))
        for j in np.flatnonzero(q_rate > 0):
            series[model.params[j]] = [
                {
                    "t_s": float(s.t_s[i]),
                    "value": float(x_hist[i, j] / ARCSEC),
                    "sigma": float(sigma_hist[i, j] / ARCSEC),
                }
                for i in keep
            ]
    return series
