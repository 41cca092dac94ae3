"""Model checks: is the model behind an estimate good enough to believe its numbers?

A layer over the estimates (their residuals, the session's passes, s0 and the filters'
innovation statistics): nothing here changes an estimate. Each check returns a :class:`Check`
with its name, ``status`` (``passed``, ``failed`` or ``not_applicable``), the statistic, the
threshold or band it is held against, a one-line message and, when it fails, plain advice.
The compare command runs them by default (docs/compare.md, "Model checks"), each as one entry of
the registry (inscal_fg/diagnostics/check_registry.py), which also runs them in a joint run.

The checks and their tests (z = sky residual / (sigma * s0), the residual in units of the noise
the fit itself found; N kept sightings, 2N residuals, k parameters):

* ``noise_level``: s0 with its chi-square interval, s0^2 dof ~ chi2(dof). With the session's
  sigma columns it fails when s0 is above the interval's upper end (one-sided 0.5 %) and above
  :data:`NOISE_MATERIAL` (the sigmas are too small by a factor that matters).
* ``whiteness``: structure in time. (a) Within passes: the lag-1 autocorrelation of z between
  consecutive sightings of one pass, r1 sqrt(n_pairs) ~ N(0, 1) (Box and Jenkins 1976, the
  large-sample variance 1/n of a white series' autocorrelation). (b) Across passes: for each
  parameter, the restricted (REML) likelihood of the constant fit against the same fit with that
  parameter a random walk over the pass sequence (one value per pass, increments of variance
  q^2 dt between pass centres), maximized over q; the likelihood-ratio statistic is referred to
  the boundary mixture 1/2 chi2_0 + 1/2 chi2_1 (Self and Liang 1987). Parameters are added
  forward (largest statistic first, each tested given the walks already found), and the
  maximum-likelihood Q of the accepted set is the suggested ``--random-walk NAME=Q``.
  The likelihood is that of the model linearized at the estimate (exact for the linear-Gaussian
  model: Harville 1977, J. Am. Stat. Assoc. 72, 320, eq. for the REML criterion).
* ``ins_model``: the other INS model (euler <-> level, same number of parameters) fitted to the
  same kept sightings; it fails when it lowers chi^2 (in units of this fit's s0^2) by more than
  :data:`INS_MODEL_DELTA` (equal parameter counts: the AIC difference; 10 is "decisive").
* ``filter_health``: the EKF's and the paper filter's normalized innovation squared (NIS,
  y^T S^-1 y, chi2 with m = 2 resp. 1 degrees of freedom for a consistent filter; Bar-Shalom, Li
  and Kirubarajan 2001, sec. 5.4): the mean over the second half of the sightings against its
  chi-square band; and the EKF's estimate at the half and three-quarter marks against its end
  value, in units of the sigma it claimed there. Far outside the band (mean NIS beyond
  :data:`DIVERGED_NIS_FACTOR` times or below its inverse) or moving more than
  :data:`DIVERGED_MOVE` claimed sigmas: the filter is ``diverged``.
* ``outliers``: kept sightings whose |z|^2 ~ chi2_2 exceeds the Bonferroni bound at family
  level :data:`ALPHA` over the kept set.
* ``passes``: passes whose mean residual n_p |mean z|^2 ~ chi2_2 exceeds the Bonferroni bound
  over the passes, listed by pass_id.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

import numpy as np

from ..estimation import drift, factors
from ..estimation.factors import NOMINAL_SIGMA_ARCSEC, SightingData, information_and_geometry
from ..estimation.kalman_ref import split_passes
from ..estimation.results import METHOD_LABELS, Estimate, fixed_of, per_sighting_x, sky_residuals
from ..inputs.session import Session
from ..model.frames import ARCSEC, INS_PARAMS, LATENCY, Model
from ..model.identifiability import analyze
from ..plumbing.errors import EstimationError


# --------------------------------------------------------------------------------------------
# Distribution quantiles (no scipy: importing scipy.stats would double the compare run's time)
# --------------------------------------------------------------------------------------------
def norm_isf(p: float) -> float:
    """Upper-tail quantile of N(0, 1) (``statistics.NormalDist``, Wichura's AS241)."""
    return NormalDist().inv_cdf(1.0 - p) if p > 1e-300 else 38.5


def chi2_isf(p: float, dof: float) -> float:
    """Upper-tail quantile of chi2(dof): exact for 1 and 2 degrees of freedom, otherwise the
    Wilson-Hilferty cube-root approximation (Wilson and Hilferty 1931; relative error below
    1e-3 from 200 degrees of freedom down to p = 1e-4, 2e-3 at 30 degrees of freedom and
    p = 0.01: checked against scipy in the tests; the checks use it on 2N residuals or NIS
    sums, thousands of degrees of freedom)."""
    if dof == 2:
        return -2.0 * math.log(p)
    if dof == 1:
        return norm_isf(0.5 * p) ** 2
    z = norm_isf(p)
    c = 2.0 / (9.0 * dof)
    return float(dof * max(1.0 - c + z * math.sqrt(c), 0.0) ** 3)


def chi2_ppf(p: float, dof: float) -> float:
    """Lower-tail quantile of chi2(dof) (as :func:`chi2_isf`)."""
    if dof == 2:
        return -2.0 * math.log1p(-p)
    if dof == 1:
        return norm_isf(0.5 * (1.0 - p)) ** 2
    return chi2_isf(1.0 - p, dof)


def _golden_max(f, lo: float, hi: float, tol: float = 0.02) -> tuple[float, float]:
    """Maximize a unimodal ``f`` on [lo, hi] by golden-section search: (x, f(x))."""
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    return (c, fc) if fc > fd else (d, fd)


ALPHA: float = 0.005
"""Family false-alarm level of each check's test (each check may run a few tests: their sum
stays below the 2 % per check the benchmarks measure against)."""
NOISE_MATERIAL: float = 1.1
"""With session sigmas, s0 must exceed its chi-square interval and this factor to fail."""
INS_MODEL_DELTA: float = 10.0
"""Chi-square improvement (units of s0^2) the other INS model needs to be recommended."""
INS_MODEL_TIE: float = 4.0
"""The other INS model explains the data as well as this one when its chi-square is higher by
at most this much (and not lower by more than :data:`INS_MODEL_DELTA`): an AIC difference
below 4 leaves it substantial support (Burnham and Anderson 2002, Model Selection and
Multimodel Inference, sec. 2.6)."""
INS_MODEL_SPLIT_Z: float = 3.0
"""When the two INS models fit equally well (:data:`INS_MODEL_TIE`), a term both estimate
whose two answers differ by more than this many of their combined sigmas sqrt(s1^2 + s2^2) (or
that only this model determines, through an ill-conditioned direction) depends on a choice the
data cannot make: the ``ins_model`` check fails."""
DRIFT_TIE: float = 10.0
"""Likelihood-ratio statistics within this of the best are a tie (the data cannot say which
parameter drifts): an INS parameter is preferred and the others are listed."""
DRIFT_ALPHA: float = 0.5 * ALPHA
"""Family level of the random-walk likelihood-ratio tests across passes (Bonferroni: each of
the k parameters is tested at DRIFT_ALPHA / k); the within-pass lag-1 test takes the other half
of the whiteness check's ALPHA."""
DIVERGED_NIS_FACTOR: float = 25.0
"""A mean NIS this many times its expectation (5x the innovations' claimed sigma) or below its
inverse: diverged, not just inconsistent."""
DIVERGED_MOVE: float = 6.0
"""An estimate moving by more than this many of its own claimed sigmas (scaled by the
filter's NIS) between the half mark and the end: diverged."""
MAX_SEGMENTS: int = 200
"""Passes are merged into at most this many time segments for the random-walk test."""
CHECK_ORDER: tuple[str, ...] = (
    "noise_level",
    "whiteness",
    "ins_model",
    "filter_health",
    "outliers",
    "passes",
)
_OTHER_INS = {"euler": "level", "level": "euler"}
INS_ALL = frozenset(INS_PARAMS["euler"]) | frozenset(INS_PARAMS["level"])
_INS_EQUIVALENT = dict(zip(INS_PARAMS["euler"], INS_PARAMS["level"], strict=True)) | dict(
    zip(INS_PARAMS["level"], INS_PARAMS["euler"], strict=True)
)


@dataclass
class Check:
    """One check's verdict (the JSON's ``checks.items.<name>``; docs/compare.md)."""

    name: str
    status: str  # "passed" | "failed" | "not_applicable"
    statistic: dict[str, Any] = field(default_factory=dict)
    threshold: dict[str, Any] = field(default_factory=dict)
    message: str = ""
    advice: str | None = None
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def failed(self) -> bool:
        return self.status == "failed"

    def as_dict(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "statistic": self.statistic,
            "threshold": self.threshold,
            "message": self.message,
            "advice": self.advice,
            **self.details,
        }


# --------------------------------------------------------------------------------------------
# The residuals the checks work on
# --------------------------------------------------------------------------------------------
@dataclass
class FitResiduals:
    """The kept sightings of an estimate, their normalized residuals z (n, 2), whitened
    Jacobian (n, 2, k) (None for a time-varying fit), pass labels and times."""

    est: Estimate
    idx: np.ndarray  # session indices of the kept sightings, time order
    z: np.ndarray
    A: np.ndarray | None
    sky_sigma: np.ndarray  # (n, 2) rad: the whitening sigma before s0
    s0: float
    labels: np.ndarray  # pass label (0..P-1) of each kept sighting
    pass_names: list[str]
    t_s: np.ndarray
    row: np.ndarray
    memo: dict = field(default_factory=dict, init=False, repr=False, compare=False)


def sky_sigma_of(session: Session) -> tuple[np.ndarray, bool]:
    """Per-sighting sky sigma (N, 2) rad: the session's columns (azimuth times cos E) or 1 arcsec
    (the factor graph's nominal unit), and whether the session gave them."""
    sig = session.sky_sigma_rad()
    if sig is not None:
        return sig.astype(float), True
    return np.full((session.n, 2), ARCSEC), False


def pass_labels(session: Session) -> tuple[np.ndarray, list[str]]:
    """Pass label of each sighting (0..P-1) and each pass's name: its pass_id when the session
    has one, else ``#N (rows A-B)``."""

    labels = split_passes(session)
    if not labels.size:
        return labels, []
    P = int(labels.max()) + 1
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(P))
    ends = np.searchsorted(labels[order], np.arange(P), side="right") - 1
    first, last = order[starts], order[ends]
    if session.pass_id is not None:
        ids = np.asarray(session.pass_id)
        return labels, [str(ids[i]) for i in first]
    rows = np.asarray(session.row)
    return labels, [
        f"#{p + 1} (rows {int(rows[a])}-{int(rows[b])})"
        for p, (a, b) in enumerate(zip(first, last, strict=True))
    ]


def label_index(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(labels, return_inverse=True)`` (the sorted distinct labels and each row's
    index into them) without sorting when the labels are small non-negative integers (pass
    labels: a bincount, 30x faster at 10^6 rows)."""
    lab = np.asarray(labels)
    if lab.size and lab.dtype.kind in "iu" and lab.min() >= 0 and lab.max() < 2 * lab.size + 16:
        present = np.bincount(lab) > 0
        lut = np.cumsum(present) - 1
        return np.flatnonzero(present), lut[lab]
    uniq, inv = np.unique(lab, return_inverse=True)
    return uniq, inv.reshape(-1)


def sums_by_label(X: np.ndarray, lab: np.ndarray, P: int) -> np.ndarray:
    """``S[p] = sum of the rows X[i] (n, m) with lab[i] == p`` (P, m): one product with a vector
    of ones per run of equal labels (rows in time order come in a few long runs), else
    ``np.add.at``."""
    n = lab.size
    out = np.zeros((P, X.shape[1]))
    if n == 0:
        return out
    cut = np.flatnonzero(lab[1:] != lab[:-1]) + 1
    if 64 * (cut.size + 1) > n:
        np.add.at(out, lab, X)
        return out
    bounds = np.concatenate([[0], cut, [n]])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        out[lab[a]] += np.ones(b - a) @ X[a:b]
    return out


CHUNK_ROWS: int = 5000
"""Sightings per model evaluation in the checks' passes over the residuals: the frames
Jacobian of 10^6 sightings costs 2.6 s in one call and 0.46 s in 5000-row chunks (the
temporaries stay in cache; measured on the 10^6-sighting star session)."""


def kept_in_time_order(session: Session, est: Estimate) -> np.ndarray:
    """Session indices of ``est``'s kept sightings (not in ``rejected_rows``), in time order
    (stable: equal times keep the session's order)."""
    kept = ~np.isin(session.row, np.asarray(est.rejected_rows, dtype=int))
    idx = np.flatnonzero(kept)
    t = np.asarray(session.t_s)[idx]
    if t.size < 2 or bool(np.all(t[1:] >= t[:-1])):  # already in time order: the same indices
        return idx
    return idx[np.argsort(t, kind="stable")]


def model_chunks(
    session: Session,
    idx: np.ndarray,
    model: Model,
    x: np.ndarray,
    fixed: dict[str, float] | None = None,
    jacobian: bool = True,
    chunk: int = CHUNK_ROWS,
):
    """:meth:`Session.residual_and_jacobian` of the sightings ``idx`` in chunks of ``chunk``:
    yields ``(slice into idx, r (c, 2), J (c, 2, k) or None)`` (each row's numbers are those of
    one call over all rows: the model is evaluated row by row)."""
    for a in range(0, idx.size, chunk):
        rows = idx[a : a + chunk]
        r, J = session.residual_and_jacobian(x, model, fixed=fixed, jacobian=jacobian, rows=rows)
        yield slice(a, a + rows.size), r, J


def fit_residuals(session: Session, est: Estimate, labels=None, names=None) -> FitResiduals:
    """:class:`FitResiduals` of the factor graph's estimate (or any constant estimate) on its
    kept sightings."""
    idx = kept_in_time_order(session, est)
    if labels is None:
        labels, names = pass_labels(session)
    x = per_sighting_x(est, session.t_s)
    constant = np.ndim(x) == 1
    sig, _ = sky_sigma_of(session)
    sig = sig[idx]
    fm = getattr(est, "final_model", None)
    if constant and fm is not None and fm.J is not None and fm.serves(session, x, fixed_of(est)):
        # the solve's own last evaluation at x (factors.FinalModel): no pass of frames; its
        # Jacobian taken once, then released (150 MB at 10^6 sightings)
        r, J = fm.rows(idx)
        fm.J = None
    elif constant:  # chunked (CHUNK_ROWS): the same numbers as one call, 5x faster at 1e6
        r = np.empty((idx.size, 2))
        J = np.empty((idx.size, 2, est.model.k))
        for sl, rc, Jc in model_chunks(session, idx, est.model, np.asarray(x), fixed_of(est)):
            r[sl] = rc
            J[sl] = Jc
    else:  # a time-varying fit: residuals at each sighting's own parameters, no Jacobian
        r = sky_residuals(session, est.model, np.asarray(x), fixed_of(est))[idx]
        J = None
    dof = max(2 * idx.size - est.model.k, 1)
    s0 = est.s0 if est.s0 else math.sqrt(float(np.sum((r / sig) ** 2)) / dof)
    if not (s0 > 0):
        s0 = 1.0
    w = sig * s0
    z = r / w
    A = None
    if J is not None:  # in place: the Jacobian of 10^6 sightings is 200 MB
        J /= w[..., None]
        A = J
    return FitResiduals(
        est=est,
        idx=idx,
        z=z,
        A=A,
        sky_sigma=sig,
        s0=float(s0),
        labels=np.asarray(labels)[idx],
        pass_names=list(names or []),
        t_s=np.asarray(session.t_s)[idx],
        row=np.asarray(session.row)[idx],
    )


# --------------------------------------------------------------------------------------------
# Noise level
# --------------------------------------------------------------------------------------------
def s0_interval(s0: float, dof: float, level: float = 0.99) -> tuple[float, float]:
    """The two-sided ``level`` interval of s0 for a true factor of 1: s0^2 dof ~ chi2(dof)
    (``dof`` may be fractional: the redundancy of a fit with priors or random walks)."""
    a = 0.5 * (1.0 - level)
    return (
        math.sqrt(chi2_ppf(a, dof) / dof),
        math.sqrt(chi2_isf(a, dof) / dof),
    )


def check_noise(session: Session, est: Estimate) -> Check:
    """s0 against its chi-square interval; with session sigmas, too small sigmas fail."""
    info = est.info or {}
    s0 = est.s0
    # the estimator's dof as it is: with priors or random walks it is the redundancy
    # 2N - (unknowns - share of the absolute factors), fractional (staging.run_stages,
    # docs/conventions.md); truncating it moved the interval (5991.999999999998 became 5991)
    dof = float(info.get("dof") or max(2 * (session.n - len(est.rejected_rows)) - est.model.k, 1))
    if s0 is None or not math.isfinite(s0):
        return Check("noise_level", "not_applicable", message="the estimate has no s0")
    if not s0 > 0:  # staging.exact_fit stops the estimators on this; a caller's s0 may be 0
        return Check(
            "noise_level",
            "not_applicable",
            {"s0": s0},
            message="the fit is exact: the residuals are all zero, so no noise level can be "
            "estimated from them (s0 = 0)",
        )
    lo, hi = s0_interval(1.0, dof)
    _, given = sky_sigma_of(session)
    stat = {"s0": s0, "dof": int(dof) if dof.is_integer() else dof}
    thr = {"interval_99": [lo, hi], "material_factor": NOISE_MATERIAL}
    if not given:
        sky = info.get("sigma_sky_arcsec")
        if sky is not None:
            stat["sigma_sky_arcsec"] = sky
        stat["sigma_sky_interval_arcsec"] = (
            None if sky is None else [sky / hi, sky / lo]
        )  # the noise level's 99 % interval
        return Check(
            "noise_level",
            "passed",
            stat,
            thr,
            message=(
                "noise estimated from the residuals"
                + (f": {sky:.3g} arcsec per sky component" if sky is not None else "")
                + f" (99 % interval {sky / hi:.3g}-{sky / lo:.3g})"
                if sky is not None
                else "noise estimated from the residuals"
            ),
        )
    # the estimator's own noise report (``info["noise_level"]``: ``applied`` when it scaled the
    # covariance by s0^2; not applied above 1 means --trust-sigmas kept the given sigmas)
    nl = info.get("noise_level") if isinstance(info.get("noise_level"), dict) else {}
    scaled = bool(nl.get("applied"))
    trusted = bool(nl.get("trusted")) or (bool(nl) and not scaled)
    if nl.get("interval_95"):  # the estimator's interval of the true factor given this s0
        stat["factor_interval_95"] = list(nl["interval_95"])
    if s0 > hi and s0 > NOISE_MATERIAL:
        if trusted:
            what = "the covariance keeps the session's sigmas (--trust-sigmas): they are optimistic"
        elif scaled:
            what = f"the covariance is scaled by s0^2 (sigmas x {s0:.2f})"
        else:
            what = f"the reported sigmas are {s0:.2f} times too small"
        return Check(
            "noise_level",
            "failed",
            stat,
            thr,
            message=(
                f"s0 = {s0:.2f}, above the 99 % range of s0 for right sigmas ({lo:.3f}-"
                f"{hi:.3f}): the session's sigma columns understate the noise by a factor "
                f"{s0:.2f}; {what}"
            ),
            advice=(
                f"multiply sigma_az_arcsec and sigma_el_arcsec by {s0:.2f} (or drop them and let "
                "the noise be estimated); also check the fit (whiteness, INS model) in case the "
                "excess is a model error, not noise"
            ),
        )
    note = ""
    if s0 < lo:
        note = f"; below its interval: the sigma columns are pessimistic by {1 / s0:.2f}"
    return Check(
        "noise_level",
        "passed",
        stat,
        thr,
        message=f"s0 = {s0:.3f} with the session's sigmas (99 % interval {lo:.3f}-{hi:.3f}){note}",
    )


# --------------------------------------------------------------------------------------------
# Whiteness and drift
# --------------------------------------------------------------------------------------------
def lag1_autocorrelation(fr: FitResiduals) -> tuple[float, int]:
    """Lag-1 autocorrelation of z between consecutive kept sightings of the same pass (both
    components pooled) and the number of pairs."""
    same = fr.labels[1:] == fr.labels[:-1]
    if not same.any():
        return 0.0, 0
    # each pass's own mean removed first: an offset between passes (drift, a bad pass) is the
    # other tests' business; this one sees structure within a pass (a bias of -1/n_p per pass,
    # conservative for the one-sided test)
    lab = label_index(fr.labels)[1]
    cnt = np.bincount(lab)
    mean = np.stack([np.bincount(lab, fr.z[:, c]) / cnt for c in range(2)], -1)
    w = fr.z - mean[lab]
    a, b = w[:-1][same], w[1:][same]
    den = float(np.sum(w**2))
    n_pairs = int(2 * same.sum())
    return float(np.sum(a * b)) / den * (w.size / n_pairs) if den > 0 else 0.0, n_pairs


@dataclass
class SegmentStats:
    """Sufficient statistics of the linearized fit per time segment: M_p = A_p^T A_p (P, k, k),
    v_p = A_p^T z_p (P, k), z^T z, the segment centre times (P,), the residual count and the
    prior information (k, k) of the fit (not to be changed once :func:`reml` has used them:
    its intensity-free parts are cached in ``band_cache``)."""

    M: np.ndarray
    v: np.ndarray
    zz: float
    t: np.ndarray
    n_res: int
    prior: np.ndarray
    params: tuple[str, ...]
    band_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)


def segments_of(labels: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, int]:
    """The segment (0..P-1) of each residual row: passes ordered by their mean time and merged
    into at most :data:`MAX_SEGMENTS` consecutive groups of equal pass counts; and P."""
    order, inv = label_index(labels)
    if not order.size:
        return np.zeros(0, dtype=int), 0
    t_pass = np.bincount(inv, t_s) / np.bincount(inv)
    rank = np.argsort(t_pass, kind="stable")
    n_p = order.size
    seg_of_pass = np.empty(n_p, dtype=int)
    seg_of_pass[rank] = (np.arange(n_p) * min(n_p, MAX_SEGMENTS)) // n_p
    seg = seg_of_pass[inv.reshape(-1)]
    return seg, int(seg.max()) + 1


def segment_sums_bincount(
    A: np.ndarray, z: np.ndarray, seg: np.ndarray, P: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-segment ``M_p = A_p^T A_p`` (P, k, k) and ``v_p = A_p^T z_p`` (P, k) of rows A (n, 2,
    k), z (n, 2) by bincount over every row's outer product (any order of the rows; the
    reference of :func:`segment_sums`)."""
    k = A.shape[2]
    M = np.zeros((P, k, k))
    v = np.zeros((P, k))
    kk = np.arange(k * k)
    for start in range(0, seg.size, 20000):  # per-segment sums by bincount (np.add.at: 10x slower)
        sl = slice(start, start + 20000)
        Ac = A[sl]
        s = seg[sl, None]
        AA = np.einsum("nai,naj->nij", Ac, Ac).reshape(-1, k * k)
        M += np.bincount((s * k * k + kk).ravel(), AA.ravel(), P * k * k).reshape(P, k, k)
        Az = np.einsum("nai,na->ni", Ac, z[sl])
        v += np.bincount((s * k + kk[:k]).ravel(), Az.ravel(), P * k).reshape(P, k)
    return M, v


def segment_sums(
    A: np.ndarray, z: np.ndarray, seg: np.ndarray, P: int
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`segment_sums_bincount` by one matrix product per run of rows of the same segment
    (rows in time order come in a few long runs: 10x faster at 10^6 rows); many short runs
    fall back to the bincount."""
    n = seg.size
    k = A.shape[2]
    if n == 0:
        return np.zeros((P, k, k)), np.zeros((P, k))
    cut = np.flatnonzero(seg[1:] != seg[:-1]) + 1
    if 64 * (cut.size + 1) > n:
        return segment_sums_bincount(A, z, seg, P)
    M = np.zeros((P, k, k))
    v = np.zeros((P, k))
    bounds = np.concatenate([[0], cut, [n]])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        Ar = A[a:b].reshape(-1, k)
        p = seg[a]
        M[p] += Ar.T @ Ar
        v[p] += Ar.T @ z[a:b].reshape(-1)
    return M, v


def segment_stats(
    fr: FitResiduals, prior: np.ndarray | None = None, labels: np.ndarray | None = None
) -> SegmentStats | None:
    """Per-pass sufficient statistics (passes merged into at most :data:`MAX_SEGMENTS`
    consecutive groups); None with fewer than 3 segments, no Jacobian, or no more residuals
    than parameters (no degree of freedom for the profiled noise level sigma^2 = RSS / (n - k):
    in a joint run one session's view may see more labels than it has residuals). ``labels``:
    pass labels of ``fr``'s rows other than ``fr.labels``."""
    if fr.A is None:
        return None
    k = fr.A.shape[2]
    if fr.z.size <= k:
        return None
    seg, P = segments_of(fr.labels if labels is None else labels, fr.t_s)
    if P < 3:
        return None
    got = fr.memo.get("segment_stats")  # the same segments again (whiteness, INS model)
    if prior is None and got is not None and np.array_equal(got[0], seg):
        return got[1]
    M, v = segment_sums(fr.A, fr.z, seg, P)
    t = np.bincount(seg, fr.t_s, P) / np.bincount(seg, minlength=P)
    st = SegmentStats(
        M=M,
        v=v,
        zz=float(np.sum(fr.z**2)),
        t=t,
        n_res=int(fr.z.size),
        prior=np.zeros((k, k)) if prior is None else prior,
        params=tuple(fr.est.model.params),
    )
    if prior is None:
        fr.memo["segment_stats"] = (seg, st)
    return st


def reml_dense(st: SegmentStats, drift: list[int], tau: np.ndarray) -> tuple[float, float]:
    """:func:`reml` by one dense Cholesky factorization of the whole (g + d P)-square system
    (the first implementation, O((d P)^3): kept as the tests' independent reference)."""
    P, k = st.v.shape
    glob = [j for j in range(k) if j not in drift]
    g, d = len(glob), len(drift)
    m = g + d * P
    C = np.zeros((m, m))
    b = np.zeros(m)
    Msum = st.M.sum(0) + st.prior
    C[:g, :g] = Msum[np.ix_(glob, glob)]
    b[:g] = st.v.sum(0)[glob]
    dt = np.maximum(np.diff(st.t), 1e-3)
    logw = 0.0
    for a, ja in enumerate(drift):
        sa = slice(g + a * P, g + (a + 1) * P)
        C[:g, sa] = st.M[:, glob, ja].T
        C[sa, :g] = st.M[:, ja, glob]
        b[sa] = st.v[:, ja]
        for c, jc in enumerate(drift):
            sc = slice(g + c * P, g + (c + 1) * P)
            C[sa, sc] += np.diag(st.M[:, ja, jc])
        w = 1.0 / (tau[a] ** 2 * dt)
        ii = np.arange(g + a * P, g + (a + 1) * P)
        C[ii[:-1], ii[:-1]] += w
        C[ii[1:], ii[1:]] += w
        C[ii[:-1], ii[1:]] -= w
        C[ii[1:], ii[:-1]] -= w
        logw += float(np.sum(np.log(w)))
    ridge = 1e-9 * float(np.max(np.diag(Msum)))
    C[np.diag_indices(m)] += ridge
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return -math.inf, math.nan
    logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
    rss = st.zz - float(np.sum(np.linalg.solve(L, b) ** 2))  # b^T C^-1 b = |L^-1 b|^2
    dof = st.n_res - k
    rss = max(rss, 1e-300)
    return -0.5 * (dof * math.log(rss) + logdet - logw), rss / dof


def _band_layout(st: SegmentStats, drift: list[int]) -> tuple:
    """The parts of :func:`reml`'s system that do not depend on the intensities (cached on
    ``st`` per walk set): the constant parameters, D's band without the walks' Laplacian (LAPACK
    lower band storage ab[i, j] = D[j + i, j], j = p d + a), the right-hand sides [B, b_D],
    A = H_gg + ridge, b_A, the ridge and the segment spacings."""
    key = tuple(drift)
    cache = st.band_cache
    if key in cache:
        return cache[key]
    P, k = st.v.shape
    glob = [j for j in range(k) if j not in drift]
    g, d = len(glob), len(drift)
    Msum = st.M.sum(0) + st.prior
    ridge = 1e-9 * float(np.max(np.diag(Msum)))
    dt = np.maximum(np.diff(st.t), 1e-3)
    Mdd = st.M[:, drift][:, :, drift]  # (P, d, d)
    ab = np.zeros((d + 1, P * d))
    for i in range(d):
        band = np.zeros((P, d))
        band[:, : d - i] = np.diagonal(Mdd, offset=-i, axis1=1, axis2=2)  # M_p[a + i, a]
        ab[i] = band.ravel()
    ab[0] += ridge
    rhs = np.empty((P * d, g + 1), order="F")
    rhs[:, :g] = st.M[:, drift][:, :, glob].reshape(P * d, g)  # B
    rhs[:, g] = st.v[:, drift].ravel()  # b_D
    A = Msum[np.ix_(glob, glob)] + ridge * np.eye(g)
    b_A = st.v.sum(0)[glob]
    cache[key] = (glob, ab, rhs, A, b_A, ridge, dt)
    return cache[key]


def arrow_solve(
    ab: np.ndarray, rhs: np.ndarray, A: np.ndarray, b_A: np.ndarray
) -> tuple[float, float] | None:
    """``(log |C|, b^T C^-1 b)`` of the arrow matrix C = [[A, B^T], [B, D]], b = [b_A, b_D],
    whose block D is banded (LAPACK lower band storage ``ab``, ab[i, j] = D[j + i, j]) and
    ``rhs = [B, b_D]`` (Fortran order): D by band Cholesky (dpbtrf, dpbtrs), then the Schur
    complement S = A - B^T D^-1 B of the g constants (|C| = |D| |S|, b^T C^-1 b = b_D^T D^-1
    b_D + r^T S^-1 r, r = b_A - B^T D^-1 b_D; Golub and Van Loan 2013, secs. 4.3 and 3.2).
    None when C is not positive definite. :func:`reml` (random walks over passes) and
    :mod:`inscal_fg.process_auto` (Gauss-Markov processes over knots) both use it."""
    from scipy.linalg.lapack import dpbtrf, dpbtrs

    g = A.shape[0]
    cb, info = dpbtrf(ab, lower=1)
    if info != 0:
        return None
    logdet = 2.0 * float(np.sum(np.log(cb[0])))
    X, info = dpbtrs(cb, rhs, lower=1)
    quad = float(rhs[:, g] @ X[:, g])
    if g:
        S = A - rhs[:, :g].T @ X[:, :g]
        r = b_A - rhs[:, :g].T @ X[:, g]
        try:
            Ls = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            return None
        logdet += 2.0 * float(np.sum(np.log(np.diag(Ls))))
        y = np.linalg.solve(Ls, r)
        quad += float(y @ y)
    return logdet, quad


def reml(st: SegmentStats, drift: list[int], tau: np.ndarray) -> tuple[float, float]:
    """Restricted log-likelihood (up to a constant) of the linearized fit with parameters
    ``drift`` random walks over the segments (increment variance sigma^2 tau^2 dt, tau in
    rad/sqrt(s) per unit noise), sigma^2 profiled out; and the profiled sigma^2.

    With theta = (constant parameters, one value per segment of each walk), H = Z^T Z,
    b = Z^T z, Lambda the walks' precision (path Laplacians, weights 1 / (tau^2 dt)):
    l = -1/2 [(n - k) log RSS + log|H + Lambda| - log pdet Lambda], RSS = z^T z - b^T (H +
    Lambda)^-1 b (pdet of a path Laplacian: P prod(w), the matrix-tree theorem; the common
    log P terms are dropped here and in :func:`reml_constant`).

    Computed in O(P d^3) rather than by a dense factorization (:func:`reml_dense`, the same
    numbers): with the walk values ordered by segment (segment p's d values together),
    C = H + Lambda is an arrow matrix [[A, B^T], [B, D]] whose walk block D is banded with
    half-bandwidth d (within a segment the d walks couple through M_p; a walk couples only to
    itself in the next segment, -w). Block elimination (the Schur complement S = A - B^T D^-1 B
    of the g constant parameters): |C| = |D| |S|, b^T C^-1 b = b_D^T D^-1 b_D + r^T S^-1 r with
    r = b_A - B^T D^-1 b_D (Golub and Van Loan 2013, sec. 4.3 band Cholesky; sec. 3.2 block
    elimination); D is factorized by LAPACK's band Cholesky (dpbtrf, solved by dpbtrs):
    :func:`arrow_solve`."""
    P, k = st.v.shape
    d = len(drift)
    glob, ab0, rhs, A, b_A, ridge, dt = _band_layout(st, drift)
    w = 1.0 / (np.asarray(tau, dtype=float)[:d, None] ** 2 * dt[None, :])  # (d, P - 1)
    logw = float(np.sum(np.log(w)))
    ab = ab0.copy()
    lap = np.zeros((P, d))
    lap[:-1] += w.T
    lap[1:] += w.T
    ab[0] += lap.ravel()
    ab[d, : (P - 1) * d] = -w.T.ravel()
    got = arrow_solve(ab, rhs, A, b_A)
    if got is None:
        return -math.inf, math.nan
    logdet, quad = got
    dof = st.n_res - k
    rss = max(st.zz - quad, 1e-300)
    return -0.5 * (dof * math.log(rss) + logdet - logw), rss / dof


def reml_constant(st: SegmentStats) -> tuple[float, float]:
    """:func:`reml` of the constant fit (tau -> 0): -1/2 [(n - k) log RSS0 + log|H0|] (with
    the per-walk -log P of the limit dropped as in :func:`reml`)."""
    k = st.v.shape[1]
    H = st.M.sum(0) + st.prior
    H = H + 1e-9 * float(np.max(np.diag(H))) * np.eye(k)
    b = st.v.sum(0)
    L = np.linalg.cholesky(H)
    logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
    rss = max(st.zz - float(b @ np.linalg.solve(H, b)), 1e-300)
    dof = st.n_res - k
    return -0.5 * (dof * math.log(rss) + logdet), rss / dof


TAU_GRID_ARCSEC = np.geomspace(1e-4, 10.0, 11)
"""Random-walk intensities (arcsec/sqrt(s) per unit noise) of the coarse search."""


def _best_tau(st: SegmentStats, drift: list[int], tau: np.ndarray, a: int) -> tuple[float, float]:
    """Maximize :func:`reml` over ``tau[a]`` (others held): (tau, log-likelihood)."""

    def f(log_tau: float) -> float:
        t = tau.copy()
        t[a] = math.exp(log_tau)
        return -reml(st, drift, t)[0]

    grid = np.log(TAU_GRID_ARCSEC * ARCSEC)
    vals = [f(v) for v in grid]
    i = int(np.argmin(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    x, fx = _golden_max(lambda v: -f(v), float(lo), float(hi), tol=0.05)
    if -fx < vals[i]:
        return math.exp(x), fx
    return math.exp(grid[i]), -vals[i]


_DRIFT_MEMO: dict[bytes, dict[str, Any]] = {}


def _stats_key(st: SegmentStats, candidates: list[int]) -> bytes:
    """A digest of everything :func:`drift_search` reads (bitwise: equal keys, equal inputs)."""

    h = hashlib.sha256()
    for a in (st.M, st.v, st.t, st.prior, np.array([st.zz, st.n_res], dtype=float)):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    h.update(repr((st.params, list(candidates))).encode())
    return h.digest()


def drift_search(st: SegmentStats, candidates: list[int]) -> dict[str, Any]:
    """Forward selection of random-walk parameters by the REML likelihood-ratio test:
    ``{"tests": {NAME: LR of the first round}, "drifting": [j...], "tau": [...],
    "sigma2": ..., "lr": ...}``. The search on bitwise the same statistics is done once (the
    whiteness check and the INS-model comparison with drift both search the fit's residuals):
    the result of the last few searches is kept."""
    key = _stats_key(st, candidates)
    if key not in _DRIFT_MEMO:
        if len(_DRIFT_MEMO) >= 4:
            _DRIFT_MEMO.pop(next(iter(_DRIFT_MEMO)))
        _DRIFT_MEMO[key] = _drift_search(st, candidates)

    return copy.deepcopy(_DRIFT_MEMO[key])


def _drift_search(st: SegmentStats, candidates: list[int]) -> dict[str, Any]:
    """:func:`drift_search` itself."""
    l0, s2_0 = reml_constant(st)
    # the statistic is 1/2 chi2_0 + 1/2 chi2_1 under the null: P(LR > c) = P(chi2_1 > c) / 2
    crit = chi2_isf(2 * DRIFT_ALPHA / max(len(candidates), 1), 1)
    drift: list[int] = []
    tau = np.zeros(0)
    l_cur = l0
    first: dict[str, float] = {}
    rounds = 0
    ties: dict[str, list[str]] = {}
    while rounds < 4:
        rounds += 1
        tried = []
        for j in candidates:
            if j in drift or (rounds > 1 and first.get(st.params[j], 0.0) < 1.0):
                continue  # after the first round: only parameters with some evidence
            t_try = np.append(tau, TAU_GRID_ARCSEC[0] * ARCSEC)
            t_best, l_best = _best_tau(st, drift + [j], t_try, len(drift))
            lr = 2.0 * (l_best - l_cur)
            if rounds == 1:
                first[st.params[j]] = lr
            tried.append((lr, j, t_best))
        if not tried:
            break
        tried.sort(key=lambda e: -e[0])
        best = tried[0]
        if best[0] <= crit:
            break
        # candidates the data cannot tell apart from the best (within DRIFT_TIE): an INS
        # parameter among them is named (INS biases are the ones known to drift), the others
        # listed as alternatives
        tie = [e for e in tried if e[0] >= best[0] - DRIFT_TIE]
        ins = [e for e in tie if st.params[e[1]] in INS_ALL]
        if ins:
            best = ins[0]
        ties[st.params[best[1]]] = [st.params[e[1]] for e in tie if e is not best]
        drift.append(best[1])
        tau = np.append(tau, best[2])
        for _sweep in range(2):  # re-fit the intensities jointly (coordinate ascent)
            for a in range(len(drift)):
                tau[a], l_cur = _best_tau(st, drift, tau, a)
    # a walk whose intensity the joint fit drove to the bottom of the range is no walk: drop it
    keep = [a for a in range(len(drift)) if tau[a] > 3.0 * TAU_GRID_ARCSEC[0] * ARCSEC]
    if len(keep) < len(drift):
        drift, tau = [drift[a] for a in keep], tau[keep]
        l_cur = reml(st, drift, tau)[0] if drift else l0
    s2 = reml(st, drift, tau)[1] if drift else s2_0
    return {
        "tests": first,
        "critical": crit,
        "drifting": drift,
        "tau": tau,
        "sigma2": s2,
        "lr": 2.0 * (l_cur - l0),
        "ties": {st.params[j]: ties.get(st.params[j], []) for j in drift},
    }


NICE_KNOT_S = (1, 2, 5, 10, 15, 20, 30, 60, 90, 120, 180, 300, 600, 900, 1800, 3600)


def nice_knot_s(spacing_s: float) -> float:
    """A round knot spacing near the median spacing of the segment centres."""
    for v in NICE_KNOT_S:
        if v >= 0.8 * spacing_s:
            return float(v)
    return float(round(spacing_s, -2))


def knot_s_within_budget(
    est: Estimate, random_walk_arcsec: dict[str, float], knot_s: float
) -> float:
    """``--random-walk auto``'s knot spacing after a first smoother solve ``est`` at ``knot_s``:
    ``knot_s`` if every walk's Brownian bridge between knots, RMS ``q sqrt(knot_s / 6)``, is
    within ``drift.INTERPOLATION_WARN_RATIO`` times its median knot sigma (the error budget of
    docs/drift.md, the same test as the solve's warning), else the longest round spacing that
    is. Between knots the smoother's line leaves the bridge out, so the sightings see it as
    correlated noise the sigmas do not count: coarse knots make the sigmas optimistic."""

    q_rad = {n: q * ARCSEC for n, q in random_walk_arcsec.items()}
    limits = drift.knot_budget_s(q_rad, est.series)
    limit = min(limits.values(), default=knot_s)
    if limit >= knot_s:
        return float(knot_s)
    return float(max([v for v in NICE_KNOT_S if v <= limit], default=1))


def _equivalent_groups(st: SegmentStats, idx: list[int]) -> dict[int, list[int]]:
    """For each parameter, the others whose information column is the same up to sign (an
    exactly unobservable pair such as droll and tilt_stbd: a walk on one is a walk on both)."""
    H = st.M.sum(0)
    d = np.sqrt(np.clip(np.diag(H), 1e-300, None))
    R = H / np.outer(d, d)
    return {j: [i for i in idx if i != j and abs(R[i, j]) > 0.9999] for j in idx}


def suggest_random_walk(
    fr: FitResiduals, model: Model, random_walk: dict[str, float] | None = None
) -> dict[str, Any] | None:
    """The REML drift search on a constant fit: ``{"random_walk": {NAME: q_arcsec},
    "knot_s", "tests", "lr", "critical", "aliases"}`` or None where it cannot run."""
    st = segment_stats(fr)
    if st is None:
        return None
    cand = [j for j, p in enumerate(model.params) if not (random_walk and p in random_walk)]
    res = drift_search(st, cand)
    sigma = math.sqrt(res["sigma2"])
    rw = {
        model.params[j]: float(res["tau"][a] * sigma / ARCSEC)
        for a, j in enumerate(res["drifting"])
    }
    groups = _equivalent_groups(st, list(range(model.k)))
    aliases = {model.params[j]: [model.params[i] for i in groups[j]] for j in res["drifting"]}
    alternatives = {
        p: [q for q in alt if q not in aliases.get(p, [])] for p, alt in res["ties"].items()
    }
    spacing = float(np.median(np.diff(st.t))) if st.t.size > 1 else 60.0
    return {
        "random_walk": rw,
        "knot_s": nice_knot_s(spacing),
        "tests": res["tests"],
        "lr": res["lr"],
        "critical": res["critical"],
        "aliases": aliases,
        "alternatives": alternatives,
        "segments": int(st.t.size),
    }


def check_whiteness(
    fr: FitResiduals,
    model: Model,
    random_walk: dict[str, float],
    lag1_fr: FitResiduals | None = None,
) -> Check:
    """Lag-1 autocorrelation within passes and the random-walk test across them. ``lag1_fr``:
    the residuals the lag-1 test pairs, when they are not ``fr`` (a joint run pairs only
    sightings of one instrument, ordered instrument by instrument:
    inscal_fg/diagnostics/joint_checks.py)."""
    r1, n_pairs = lag1_autocorrelation(fr if lag1_fr is None else lag1_fr)
    z1 = r1 * math.sqrt(n_pairs) if n_pairs else 0.0
    z_crit = norm_isf(ALPHA / 2)
    stat: dict[str, Any] = {"lag1_autocorrelation": r1, "lag1_z": z1, "pairs": n_pairs}
    thr: dict[str, Any] = {"lag1_z_max": z_crit}
    problems: list[str] = []
    advice: list[str] = []
    details: dict[str, Any] = {"drifting": [], "suggested": None, "alternatives": {}}
    if z1 > z_crit:
        problems.append(
            f"residuals of consecutive sightings are correlated (lag-1 autocorrelation "
            f"{r1:.3f}, {z1:.1f} sigma)"
        )
        advice.append(
            "structure within passes: a wrong INS model, unmodelled ship flexure or a time "
            "offset between the INS and the theodolite"
        )
    sug = None if (fr.A is None or random_walk) else suggest_random_walk(fr, model)
    if sug is not None:
        stat["random_walk_lr"] = sug["lr"]
        stat["random_walk_tests"] = sug["tests"]
        stat["segments"] = sug["segments"]
        thr["random_walk_lr_critical"] = sug["critical"]
        if sug["random_walk"]:
            details["drifting"] = list(sug["random_walk"])
            details["suggested"] = {"random_walk": sug["random_walk"], "knot_s": sug["knot_s"]}
            names = []
            for p in sug["random_walk"]:
                al = sug["aliases"].get(p) or []
                alt = sug["alternatives"].get(p) or []
                txt = p + (f" (or {'/'.join(al)}: the session cannot tell)" if al else "")
                if alt:
                    txt += f" (or possibly {'/'.join(alt)}: nearly as likely)"
                names.append(txt)
            details["alternatives"] = sug["alternatives"]
            problems.append(
                "a constant fit is rejected: " + ", ".join(names) + " drift over the session "
                f"(likelihood ratio {sug['lr']:.1f} against a random walk, critical "
                f"{sug['critical']:.1f} per parameter)"
            )
            flags = " ".join(f"--random-walk {p}={q:.2g}" for p, q in sug["random_walk"].items())
            prior_hint = ""
            for p, al in sug["aliases"].items():
                if al and p in sug["random_walk"] and not (random_walk or {}).get(al[0]):
                    prior_hint = (
                        f"; {p} and {al[0]} enter as one rotation, so the smoother needs a prior "
                        f"on one of them (e.g. --prior {al[0]}=0+-5, or its dockside value)"
                    )
                    break
            advice.append(
                f"fit the drift: {flags} --knot-s {sug['knot_s']:g} (Q estimated from the data "
                f"by maximum likelihood), or --random-walk auto{prior_hint}"
            )
    elif random_walk:
        details["note"] = "the fit already has random walks; only the within-pass test ran"
    if problems:
        return Check(
            "whiteness",
            "failed",
            stat,
            thr,
            "; ".join(problems),
            "; ".join(advice),
            details,
        )
    return Check(
        "whiteness",
        "passed",
        stat,
        thr,
        "no structure in time"
        + (
            f" (lag-1 {r1:.3f}; no parameter drifts: likelihood ratios below {sug['critical']:.1f})"
            if sug is not None
            else f" (lag-1 {r1:.3f})"
        ),
        None,
        details,
    )


# --------------------------------------------------------------------------------------------
# INS time delay (issue 23): residuals that follow the attitude rates
# --------------------------------------------------------------------------------------------
LATENCY_STEP_MS = 1e-3
"""Step (ms) of the central difference that gives the residuals' latency partial."""
LATENCY_MIN_INFO_MS = 1000.0
"""The test is not applicable when the session would give the delay a sigma above this (ms):
the ship hardly moves, so no delay shows."""


def check_latency(session: Session, fr: FitResiduals, model: Model) -> Check:
    """The score test of a delay left out of the model: the regression of the normalized
    residuals on the latency partial (d r / d latency, the attitude partials times the
    rates), after projecting out the fitted parameters' columns. Under a right model the
    statistic ``z = a_perp . z_res / |a_perp|`` is standard normal; it fails beyond the
    two-sided ``ALPHA`` quantile. Not applicable when latency is in the model, for a static
    mount (no INS), a time-varying fit, or a session without rates (a calm ship)."""

    def na(why: str) -> Check:
        return Check("latency", "not_applicable", message=why)

    if LATENCY in model.params:
        return na("latency is estimated")
    if session.mount == "fixed":
        return na("a static mount: no INS, no delay")
    if fr.A is None:
        return na("a time-varying fit: the delay test needs a constant fit")
    if fr.idx.size < 2 or session.rate_info()["n_without"] == session.n:
        return na("no attitude rates (passes too short)")
    x = per_sighting_x(fr.est, session.t_s)
    held = dict(fixed_of(fr.est) or {})
    if held.get(LATENCY):
        return na("latency is held at a value")
    step = LATENCY_STEP_MS * ARCSEC
    w = fr.sky_sigma * fr.s0
    a = np.zeros((fr.idx.size, 2))
    for sign in (1.0, -1.0):  # central difference: the residuals at +-step
        held_l = {**held, LATENCY: sign * step}
        for sl, r, _ in model_chunks(session, fr.idx, model, np.asarray(x), held_l, False):
            a[sl] += sign * r / (2.0 * step)
    a = (a / w).ravel()
    A = fr.A.reshape(-1, model.k)
    z = fr.z.ravel()
    Aa = A.T @ a
    b = np.linalg.pinv(A.T @ A, rcond=1e-12) @ Aa
    info = float(a @ a - b @ Aa)  # |a_perp|^2, whitened, per (ms * ARCSEC)^2
    sigma_ms = 1.0 / (math.sqrt(info) * ARCSEC) if info > 0 else math.inf
    if not sigma_ms < LATENCY_MIN_INFO_MS:
        return na(
            f"the ship hardly moves: a delay would have a sigma of {sigma_ms:.3g} ms, "
            "no delay shows in the residuals"
        )
    # r(L) ~ r + a L: the least-squares delay is -a_perp.z / |a_perp|^2
    score = -float(a @ z - b @ (A.T @ z))
    zstat = score / math.sqrt(info)
    delay_ms = score / info / ARCSEC
    z_crit = norm_isf(ALPHA / 2)
    stat = {"z": zstat, "delay_ms": delay_ms, "sigma_ms": sigma_ms}
    thr = {"z_max": z_crit}
    if abs(zstat) > z_crit:
        return Check(
            "latency",
            "failed",
            stat,
            thr,
            f"the residuals follow the attitude rates ({zstat:.1f} sigma): an INS time delay of "
            f"about {delay_ms:.3g} +- {sigma_ms:.2g} ms",
            "add latency to --params (the INS-to-theodolite time delay, docs/conventions.md)",
        )
    return Check(
        "latency",
        "passed",
        stat,
        thr,
        f"no INS time delay shows ({delay_ms:.3g} +- {sigma_ms:.2g} ms, {zstat:.1f} sigma)",
    )


def merge_latency(wh: Check, lat: Check) -> None:
    """Carry the latency test into the whiteness check (the check list and its golden
    decisions stay as they are): its verdict under ``details.latency``; when it fails, the
    whiteness check fails with its message first and its advice before any other (a delay
    looks like structure within passes and is no drift)."""
    wh.details["latency"] = lat.as_dict()
    if not lat.failed:
        return
    wh.statistic["latency_z"] = lat.statistic["z"]
    wh.threshold["latency_z_max"] = lat.threshold["z_max"]
    if wh.failed:
        wh.message = f"{lat.message}; {wh.message}"
        wh.advice = lat.advice + ("; then " + wh.advice if wh.advice else "")
    else:
        wh.status, wh.message, wh.advice = "failed", lat.message, lat.advice


# --------------------------------------------------------------------------------------------
# INS model
# --------------------------------------------------------------------------------------------
def other_ins_model(model: Model) -> Model | None:
    """The same parameter set under the other INS model (None without INS parameters)."""
    if not any(p in INS_PARAMS[model.ins_model] for p in model.params):
        return None
    other = _OTHER_INS[model.ins_model]
    names = tuple(_INS_EQUIVALENT.get(p, p) for p in model.params)
    return Model(other, names)


def chi2_of(session: Session, model: Model, x: np.ndarray, idx: np.ndarray, s0: float) -> float:
    """sum of ((residual / sky sigma) / s0)^2 over the sightings ``idx``."""
    sig, _ = sky_sigma_of(session)
    r, _ = session.subset(idx).residual_and_jacobian(x, model, jacobian=False)
    return float(np.sum((r / (sig[idx] * s0)) ** 2))


OTHER_FIT_MAX_STEPS: int = 8
"""Gauss-Newton steps of :func:`fit_other_model`'s shortcut before it gives up (then the full
factor-graph solve runs)."""
OTHER_FIT_SAMPLE: int = 20000
"""On more than 4 times as many sightings the shortcut's first step is taken on a strided sample
of about this many (1/50 of a pass at 10^6): it brings the start from the other model's
equivalent values (tens of arcsec off) to within the sample's noise of the answer, so that two
passes over all sightings follow instead of three."""
OTHER_FIT_LAST_STEP_RAD: float = 1e-3 * ARCSEC
"""A Gauss-Newton step of at most this size is the shortcut's last: taken, with the statistics
at the point before it moved linearly (the step after it would be ~ (step / rad)^2 smaller,
1e-17 rad: Gauss-Newton converges quadratically where the residuals are this close to linear)."""


def _gauge_pins(session: Session, kept: np.ndarray, model: Model, x0: np.ndarray) -> list[int]:
    """The parameters :func:`inscal_fg.factors.solve` would hold with gauge priors (one per
    exactly unobservable direction) on the sightings ``kept`` (session order) from ``x0``: the
    same strided sample of about 10,000 sightings, the same null test on the geometry and the
    solver's own choice of parameters (:func:`inscal_fg.factors.gauge_pins`)."""

    sample = kept[:: max(1, kept.size // 10000)]
    data = SightingData.from_session(
        session.subset(sample), NOMINAL_SIGMA_ARCSEC * ARCSEC, model=model
    )
    F0, G0 = information_and_geometry(data, model, x0, None)
    return factors.gauge_pins(analyze(F0, model.params, geometry=G0), list(model.params))


def other_fit_gauss_newton(
    session: Session,
    idx: np.ndarray,
    model: Model,
    x0: np.ndarray,
    sig: np.ndarray,
    seg: np.ndarray,
    P: int,
    pinned: list[int],
) -> dict[str, Any] | None:
    """Least squares of ``model`` on the sightings ``idx`` (whitened by ``sig`` (n, 2)) by
    Gauss-Newton from ``x0``, the parameters ``pinned`` held (the factor graph's gauge): the
    answer ``x`` and, at it, the per-segment sums ``M`` (P, k, k), ``v`` (P, k) of the
    whitened residuals and Jacobian (segments ``seg`` of the rows), ``zz`` and the ``steps``
    taken (passes over all sightings; with many sightings a first step on a sample,
    :data:`OTHER_FIT_SAMPLE`). Each step is one chunked residual+Jacobian pass; the last one (below
    :data:`OTHER_FIT_LAST_STEP_RAD`) updates the sums linearly (``v + M dx``, ``zz + 2 g.dx +
    dx.H.dx``) instead of another pass. None when a step raises the cost or the steps do not
    converge: the caller then runs the full solve."""
    k = model.k
    free = np.array([j for j in range(k) if j not in pinned], dtype=int)
    stride = idx.size // OTHER_FIT_SAMPLE

    def sample_pass(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sample = np.arange(0, idx.size, stride)
        H = np.zeros((k, k))
        g = np.zeros(k)
        for sl, r, J in model_chunks(session, idx[sample], model, x):
            w = sig[sample[sl]]
            A = (J / w[..., None]).reshape(-1, k)
            H += A.T @ A
            g += A.T @ (r / w).reshape(-1)
        return H, g

    def full_pass(x: np.ndarray):
        M = np.zeros((P, k, k))
        v = np.zeros((P, k))
        zz = 0.0
        for sl, r, J in model_chunks(session, idx, model, x):
            w = sig[sl]
            z = r / w
            J /= w[..., None]
            Mc, vc = segment_sums(J, z, seg[sl], P)
            M += Mc
            v += vc
            zz += float(np.sum(z**2))
        return M.sum(0), v.sum(0), zz, (M, v)

    out = gauss_newton_steps(x0, free, full_pass, sample_pass if stride >= 4 else None)
    if out is None:
        return None
    x, dx, H, g, zz, (M, v), steps = out
    v = v + M @ dx
    # a sum of squares: the linear update of an exact fit can round below 0 (-2e-14)
    zz = max(zz + 2.0 * float(g @ dx) + float(dx @ H @ dx), 0.0)
    return {"x": x + dx, "M": M, "v": v, "zz": zz, "steps": steps}


def gauss_newton_steps(
    x0: np.ndarray,
    free: np.ndarray,
    full_pass: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, float, Any]],
    sample_pass: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
):
    """The Gauss-Newton loop of the other INS model's fits (a single run's,
    :func:`other_fit_gauss_newton`, and a joint run's over its labels,
    :func:`inscal_fg.joint_checks.other_model_gauss_newton`), the parameters outside ``free``
    held: a first step on a sample when ``sample_pass(x) -> (H, g)`` is given (only the later
    steps must be exact), then ``full_pass(x) -> (H, g, zz, sums)`` until a step is below
    :data:`OTHER_FIT_LAST_STEP_RAD`. Returns ``(x, dx, H, g, zz, sums, steps)`` at that last
    pass (the caller updates its sums linearly by ``dx``), or None when a step raises the cost,
    the system is singular or not finite, or the steps do not converge (the caller then runs
    the full solve)."""
    x = np.asarray(x0, dtype=float).copy()
    if sample_pass is not None:
        H, g = sample_pass(x)
        try:
            dx = np.linalg.solve(H[np.ix_(free, free)], -g[free])
        except np.linalg.LinAlgError:
            dx = np.zeros(free.size)
        if np.all(np.isfinite(dx)):
            x[free] += dx
    zz_prev = math.inf
    for step in range(OTHER_FIT_MAX_STEPS):
        H, g, zz, sums = full_pass(x)
        if not math.isfinite(zz) or zz > zz_prev * (1.0 + 1e-9):
            return None
        dx = np.zeros(x.size)
        try:
            dx[free] = -np.linalg.solve(H[np.ix_(free, free)], g[free])
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(dx)):
            return None
        if float(np.max(np.abs(dx), initial=0.0)) <= OTHER_FIT_LAST_STEP_RAD:
            return x, dx, H, g, zz, sums, step + 1
        x = x + dx
        zz_prev = zz
    return None


def fit_other_model(
    session: Session,
    est: Estimate,
    priors: dict[str, tuple[float, float]] | None = None,
    *,
    fr: FitResiduals | None = None,
    labels: np.ndarray | None = None,
    full: bool = False,
) -> dict[str, Any] | None:
    """The other INS model fitted (least squares) to the kept sightings of ``est``:
    ``{"model", "estimate", "chi2_this", "chi2_other", "delta", "n", "method"}``.

    ``method`` ``"gauss-newton"`` (the default where it applies: no prior on the other model's
    parameters): :func:`other_fit_gauss_newton` from the fitted point, the same least-squares
    answer as the factor graph's (both iterate to a Gauss-Newton step below 1e-3 arcsec, with
    the same gauge; tests/test_checks_fast.py holds them equal), and ``segment_stats`` (the
    other fit's :class:`SegmentStats` at its answer on the segments of ``labels``, pass labels
    of ``fr``'s rows) for :func:`drift_likelihoods` without another pass. ``"factor_graph"``
    (``full``, priors, or when Gauss-Newton does not converge): :func:`inscal_fg.factors.solve`
    with ``robust="none"``. ``fr``: this fit's :func:`fit_residuals` (its chi-square is then
    not evaluated again)."""

    other = other_ins_model(est.model)
    if other is None:
        return None
    kept = np.flatnonzero(~np.isin(session.row, np.asarray(est.rejected_rows, dtype=int)))
    pri = {n: v for n, v in (priors or {}).items() if n in other.params}
    x0 = np.array([est.x[est.model.index(_INS_EQUIVALENT.get(p, p))] for p in other.params])
    s0 = est.s0 or 1.0
    gn = None
    if not (full or pri):
        idx = fr.idx if fr is not None else kept_in_time_order(session, est)
        sig = fr.sky_sigma if fr is not None else sky_sigma_of(session)[0][idx]
        lab = labels if labels is not None else (fr.labels if fr is not None else None)
        if lab is not None:
            seg, P = segments_of(lab, np.asarray(session.t_s)[idx])
        else:
            seg, P = np.zeros(idx.size, dtype=int), 1
        gn = other_fit_gauss_newton(
            session, idx, other, x0, sig, seg, max(P, 1), _gauge_pins(session, kept, other, x0)
        )
    out: dict[str, Any] = {"model": other, "n": int(kept.size)}
    if gn is not None:
        e2 = Estimate(
            method="factor_graph", model=other, x=gn["x"], iterations=gn["steps"],
            s0=est.s0, info={"fit": "gauss-newton (model check)"},
        )  # fmt: skip
        c_other = gn["zz"] / s0**2
        if lab is not None and P >= 3:
            dof = max(2 * idx.size - other.k, 1)
            s0_fr = est.s0 if est.s0 else math.sqrt(gn["zz"] / dof)
            if not (s0_fr > 0):
                s0_fr = 1.0
            f2 = s0_fr**-2
            t_s = np.asarray(session.t_s)[idx]
            out["segment_stats"] = SegmentStats(
                M=gn["M"] * f2,
                v=gn["v"] * f2,
                zz=gn["zz"] * f2,
                t=np.bincount(seg, t_s, P) / np.bincount(seg, minlength=P),
                n_res=int(2 * idx.size),
                prior=np.zeros((other.k, other.k)),
                params=tuple(other.params),
            )
        out["method"] = "gauss-newton"
        out["information"] = gn["M"].sum(0)  # whitened by the sky sigmas (s0 = 1)
    else:
        sub = session.subset(kept)
        try:
            e2 = factors.solve(sub, other, priors=pri or None, robust="none", x0=x0)
        except (EstimationError, RuntimeError):
            return None
        c_other = chi2_of(session, other, e2.x, kept, s0)
        out["method"] = "factor_graph"
    if fr is not None and not fixed_of(est) and fr.s0 == s0 and fr.idx.size == kept.size:
        c_this = float(np.sum(fr.z**2))  # chi2_of's sum, on the residuals already at hand
    else:
        c_this = chi2_of(session, est.model, est.x, kept, s0)
    out.update(estimate=e2, chi2_this=c_this, chi2_other=c_other, delta=c_this - c_other)
    return out


def drift_likelihoods(
    session: Session,
    est: Estimate,
    other: Estimate,
    *,
    fr: FitResiduals | None = None,
    labels: np.ndarray | None = None,
    other_stats: SegmentStats | None = None,
) -> dict[str, Any] | None:
    """Both INS models with their drift: the maximized restricted log-likelihood of each
    constant fit's residuals with its own random walks (:func:`drift_search`, on the kept
    sightings, both normalized by ``est``'s s0), minus one per walk (AIC's penalty for each
    intensity): ``{"this", "other", "walks_this", "walks_other"}``. An approximation: the two
    models' fixed effects differ, so their REML criteria differ also by the log-determinants
    of their information (a few units for equal parameter counts).

    The passes are those of the kept sightings alone (:func:`pass_labels` of the kept subset).
    Shortcuts, each equal to the computation it replaces: ``fr`` (this fit's
    :func:`fit_residuals`) with ``labels`` (the kept subset's pass labels of its rows) gives
    this fit's statistics without another pass (the same as the whiteness check's when the
    segments are the same); ``other_stats`` the other fit's (:func:`fit_other_model`)."""

    kept = np.flatnonzero(~np.isin(session.row, np.asarray(est.rejected_rows, dtype=int)))
    sub = None
    out: dict[str, Any] = {}
    for key, e in (("this", est), ("other", other)):
        st = None
        if key == "this" and fr is not None and labels is not None:
            st = segment_stats(fr, labels=labels)
        elif key == "other" and other_stats is not None:
            st = other_stats
        else:
            if sub is None:
                sub = session.subset(kept)
                lab_sub, names = pass_labels(sub)
            e = dataclasses.replace(e, s0=est.s0, rejected_rows=[])
            st = segment_stats(fit_residuals(sub, e, lab_sub, names))
        if st is None:
            return None
        res = drift_search(st, list(range(e.model.k)))
        l0, _ = reml_constant(st)
        out[key] = l0 + 0.5 * res["lr"] - len(res["drifting"])
        out["walks_" + key] = [e.model.params[j] for j in res["drifting"]]
    return out


def kept_pass_labels(session: Session, est: Estimate, fr: FitResiduals) -> np.ndarray:
    """The pass labels of ``fr``'s rows when the passes are split on the kept sightings alone
    (:func:`pass_labels` of the kept subset, as :func:`drift_likelihoods` splits them): with
    nothing rejected, or a ``pass_id`` column, the same partition as ``fr.labels``."""
    if not est.rejected_rows or session.pass_id is not None:
        return fr.labels
    kept = np.flatnonzero(~np.isin(session.row, np.asarray(est.rejected_rows, dtype=int)))
    lab_sub, _ = pass_labels(session.subset(kept))
    return np.asarray(lab_sub)[np.searchsorted(kept, fr.idx)]


def ins_choice_text(chosen: str, this: str, other: str, delta: float, where: str = "") -> str:
    """``--ins-model auto``'s choice in words: ``delta`` is chi-square of ``this`` (the model
    fitted first) minus that of ``other``; a drop of more than :data:`INS_MODEL_DELTA` switches.
    Said right for either sign ("raises by 34.1", not "lowers by -34.1")."""
    if delta > 0:
        change = f"lowers chi-square by {_one_decimal(delta)}{where}"
    elif delta < 0:
        change = f"raises chi-square by {_one_decimal(-delta)}{where}"
    else:
        change = f"leaves chi-square unchanged{where}"
    rule = (
        f"a drop of more than {INS_MODEL_DELTA:g} switches"
        if chosen != this
        else f"only a drop of more than {INS_MODEL_DELTA:g} would switch"
    )
    return f"{chosen} (the {other} model {change}; {rule})"


def to_ins_model(names: list[str], ins_model: str) -> list[str]:
    """Parameter names with the other INS model's names replaced by their equivalents in
    ``ins_model`` (droll/dpitch/dheading <-> eps_n/eps_e/eps_d, the mapping of
    :func:`other_ins_model`); other names as given."""
    other = set(INS_PARAMS[_OTHER_INS[ins_model]])
    return [_INS_EQUIVALENT[n] if n in other else n for n in names]


def model_dependence(est: Estimate, res: dict[str, Any]) -> list[dict[str, Any]]:
    """The terms (not INS: those the two models share by name) that this fit determines and
    whose answer depends on the INS model: the other model's fit (:func:`fit_other_model`'s
    ``res``) leaves it undetermined, or its value differs by more than
    :data:`INS_MODEL_SPLIT_Z` combined sigmas. Each: ``{"name", "value", "sigma",
    "value_other", "sigma_other" (None: undetermined there), "z" (None likewise)}``, arcsec,
    largest difference first. A term undetermined under the other model counts only when this
    fit determines it through an ill-conditioned or weak direction of its information."""
    e2, other = res["estimate"], res["model"]
    s0 = est.s0 or 1.0
    if est.cov is None or est.determined is None:
        return []
    sig = est.sigma() / ARCSEC
    if e2.cov is not None and e2.determined is not None:
        sig2 = {n: (float(e2.sigma()[j]) / ARCSEC if e2.determined[j] else None)
                for j, n in enumerate(other.params)}  # fmt: skip
    elif res.get("information") is not None:
        try:
            sig2 = analyze(np.asarray(res["information"]) / s0**2, other.params)["sigma_arcsec"]
        except Exception:  # an information the analysis cannot read: no verdict on it
            return []
    else:
        return []
    # terms this fit separates only through an ill-conditioned (or weak) direction: where the
    # other model cannot separate them at all, this fit's answer rests on its INS model alone
    # (a term the other model never separates, as euler's droll and tilt_stbd, but that this
    # one determines well, from turns and roll, is not model-dependent in that sense)
    ill = set()
    for wd in (est.identifiability or {}).get("weak_directions", []):
        if not wd.get("null"):
            ill |= {n for n, a in wd.get("loadings", {}).items() if abs(a) >= 0.1}
    out = []
    for j, name in enumerate(est.model.params):
        if name in INS_ALL or name not in other.params or not est.determined[j]:
            continue
        if not math.isfinite(float(sig[j])):
            continue
        j2 = other.index(name)
        v1, v2 = float(est.x[j]) / ARCSEC, float(e2.x[j2]) / ARCSEC
        s2 = sig2.get(name)
        if s2 is None or not math.isfinite(s2):
            if name not in ill:
                continue
            out.append({"name": name, "value": v1, "sigma": float(sig[j]), "value_other": None,
                        "sigma_other": None, "z": None})  # fmt: skip
            continue
        z = abs(v1 - v2) / max(math.hypot(float(sig[j]), s2), 1e-12)
        if z > INS_MODEL_SPLIT_Z:
            out.append({"name": name, "value": v1, "sigma": float(sig[j]), "value_other": v2,
                        "sigma_other": s2, "z": z})  # fmt: skip
    out.sort(key=lambda d: -(math.inf if d["z"] is None else d["z"]))
    return out


def dependence_text(dep: list[dict[str, Any]], this: str, other: str) -> tuple[str, str]:
    """The message and the advice of a model-dependent answer (:func:`model_dependence`)."""

    def one(d: dict[str, Any]) -> str:
        there = (
            f"undetermined under {other}"
            if d["value_other"] is None
            else f"{d['value_other']:.1f} +- {d['sigma_other']:.1f} under {other}"
        )
        return f"{d['name']} {d['value']:.1f} +- {d['sigma']:.1f} under {this}, {there}"

    names = [d["name"] for d in dep]
    first = dep[0]
    if first["value_other"] is None:
        size = f"SIGMA well below its {first['sigma']:.1f} arcsec sigma here"
    else:
        size = f"SIGMA well below {abs(first['value'] - first['value_other']):.1f} arcsec"
    msg = (
        f"{this} and {other} fit equally well, and the answer depends on the choice: "
        + "; ".join(one(d) for d in dep[:3])
        + ("; ..." if len(dep) > 3 else "")
    )
    adv = (
        f"do not take {', '.join(names)} from this fit as determined: a prior separates the "
        f"two models, --prior {first['name']}=VALUE+-SIGMA ({size}) from a previous "
        "calibration or a survey (or --prior-from CAL.json); or sight stars on other headings "
        "and with more roll and pitch, which tell the INS models apart"
    )
    return msg, adv


def _one_decimal(v: float) -> str:
    """``f"{v:.1f}"`` without a sign on zero: the two models' chi-square difference on a
    session where they coincide is rounding noise of either sign (shown as 0.0, not -0.0)."""
    return f"{(round(v, 1) + 0.0) if abs(v) < 0.05 else v:.1f}"


def check_ins_model(
    session: Session,
    est: Estimate,
    priors: dict[str, tuple[float, float]] | None = None,
    drifting: bool = False,
    *,
    fr: FitResiduals | None = None,
) -> Check:
    """Does the other INS model fit significantly better? With ``drifting`` (the whiteness
    check found random walks) both models are compared with their drift
    (:func:`drift_likelihoods`): a drifting bias makes either constant model look wrong.
    ``fr``: ``est``'s :func:`fit_residuals`, shared (no second pass over this fit)."""
    if est.series:
        return Check("ins_model", "not_applicable", message="not tested on a fit with random walks")
    if fr is not None and fr.A is None:
        fr = None
    labels = None if fr is None else kept_pass_labels(session, est, fr)
    res = fit_other_model(session, est, priors, fr=fr, labels=labels)
    if res is None:
        return Check(
            "ins_model",
            "not_applicable",
            message="no INS parameters estimated (or the other model could not be fitted)",
        )
    this, other = est.model.ins_model, res["model"].ins_model
    n2 = 2 * res["n"]
    rms_this = math.sqrt(res["chi2_this"] / n2)
    rms_other = math.sqrt(res["chi2_other"] / n2)
    stat = {
        "model": this,
        "other_model": other,
        "chi2": res["chi2_this"],
        "chi2_other": res["chi2_other"],
        "delta_chi2": res["delta"],
        "rms_ratio_other": rms_other / rms_this if rms_this > 0 else None,
    }
    thr = {"delta_chi2_max": INS_MODEL_DELTA}
    delta = res["delta"]
    with_drift = ""
    if drifting:
        dl = drift_likelihoods(
            session, est, res["estimate"], fr=fr, labels=labels,
            other_stats=res.get("segment_stats"),
        )  # fmt: skip
        if dl is not None:
            delta = 2.0 * (dl["other"] - dl["this"])
            stat["with_drift"] = {
                "delta_2loglik": delta,
                "walks": dl["walks_this"],
                "walks_other": dl["walks_other"],
            }
            with_drift = " with each model's drift fitted (2 x log-likelihood ratio)"
    if delta > INS_MODEL_DELTA:
        r_this = (est.rms_arcsec or 0.0) if est.rms_arcsec else None
        r_other = None if r_this is None else r_this * rms_other / rms_this
        rms_txt = f" (residual RMS {r_this:.2f} -> {r_other:.2f} arcsec)" if r_this else ""
        return Check(
            "ins_model",
            "failed",
            stat,
            thr,
            f"the {other} INS model fits significantly better than {this}: chi-square lower "
            f"by {_one_decimal(res['delta'])} (s0^2 units) with as many parameters{rms_txt}"
            + (f"; {_one_decimal(delta)}{with_drift}" if with_drift else ""),
            f"rerun with --ins-model {other} (or --ins-model auto)",
        )
    dep = model_dependence(est, res) if -INS_MODEL_TIE <= delta <= INS_MODEL_DELTA else []
    thr["split_z_max"] = INS_MODEL_SPLIT_Z
    thr["tie_delta_chi2"] = INS_MODEL_TIE
    if dep:
        stat["model_dependent"] = dep
        msg, adv = dependence_text(dep, this, other)
        return Check(
            "ins_model",
            "failed",
            stat,
            thr,
            msg
            + f" (chi-square difference {_one_decimal(res['delta'])}"
            + (f"; {_one_decimal(delta)}{with_drift}" if with_drift else "")
            + ")",
            adv,
        )
    return Check(
        "ins_model",
        "passed",
        stat,
        thr,
        f"{this} fits as well as or better than {other} (chi-square difference "
        f"{_one_decimal(res['delta'])}"
        + (f"; {_one_decimal(delta)}{with_drift}" if with_drift else "")
        + ")",
    )


# --------------------------------------------------------------------------------------------
# Filter health
# --------------------------------------------------------------------------------------------
def nis_band(m_dof: int, n: int, alpha: float = ALPHA) -> tuple[float, float]:
    """Two-sided band of the mean NIS of ``n`` innovations of ``m_dof`` components each:
    sum ~ chi2(n m)."""
    a = 0.5 * alpha
    return (
        chi2_ppf(a, n * m_dof) / n,
        chi2_isf(a, n * m_dof) / n,
    )


def filter_health(est: Estimate) -> dict[str, Any] | None:
    """The NIS and movement statistics of a filter's estimate (None without NIS)."""
    info = est.info or {}
    nis = info.get("nis_last_half")
    if nis is None:
        return None
    mean = float(nis["mean"])
    n = int(nis["n"])
    m = int(nis["dof"])
    lo, hi = nis_band(m, n)
    out: dict[str, Any] = {
        "mean_nis_last_half": mean,
        "n": n,
        "dof_per_innovation": m,
        "band": [lo, hi],
        "diverged_band": [m / DIVERGED_NIS_FACTOR, m * DIVERGED_NIS_FACTOR],
        "max_move_sigma": None,
    }
    h = est.history
    det = est.determined if est.determined is not None else np.ones(est.model.k, bool)
    if h is not None and h.get("sigma") is not None and len(h["n"]) > 4 and not est.series:
        xs, sg = np.asarray(h["x"]), np.asarray(h["sigma"])
        scale = math.sqrt(max(mean / m, 1.0))  # sigmas as the innovations say they are
        worst = 0.0
        for frac in (0.5, 0.75):
            i = int(frac * (len(h["n"]) - 1))
            var = sg[i] ** 2 - sg[-1] ** 2
            ok = det & np.isfinite(var) & (var > 0)
            if ok.any():
                mv = np.abs(xs[-1] - xs[i])[ok] / (np.sqrt(var[ok]) * scale)
                worst = max(worst, float(np.max(mv)))
        out["max_move_sigma"] = worst
    # a filter whose measurement noise is a fixed setting (the paper's Sr) rather than the
    # session's noise level is pessimistic by design when the data are better than Sr: only
    # innovations larger than it claims count against it
    fixed = bool(nis.get("fixed_noise"))
    low_div = -math.inf if fixed else m / DIVERGED_NIS_FACTOR
    diverged = not (low_div <= mean <= m * DIVERGED_NIS_FACTOR) or (
        out["max_move_sigma"] is not None and out["max_move_sigma"] > DIVERGED_MOVE
    )
    # innovations smaller than claimed (a broad prior on weakly observed directions, or the
    # paper's fixed Sr) make the filter's sigmas pessimistic, which is safe: noted, not failed
    out["inconsistent"] = bool(mean > hi)
    out["pessimistic"] = bool(mean < lo)
    out["fixed_noise"] = fixed
    out["diverged"] = bool(diverged)
    return out


def inconsistent_advice(runs: dict[str, Any], names: list[str]) -> str:
    """The advice for filters whose innovations are outside their band (not diverged): a filter
    with sigmas (the EKF) is told its sigmas are not to be trusted; one without (the paper's
    pipeline reports values only) that its fixed noise setting or its model does not describe
    the session, so that its values are a reference only."""
    with_sigma = [n for n in names if getattr(runs[n].estimate, "cov", None) is not None]
    without = [n for n in names if n not in with_sigma]
    parts = []
    if with_sigma:
        who = " and ".join(METHOD_LABELS.get(n, n) for n in with_sigma)
        parts.append(
            f"the {who}'s sigmas are not to be trusted: check the noise level and the model "
            "(the other checks)"
        )
    if without:
        who = " and ".join(METHOD_LABELS.get(n, n) for n in without)
        parts.append(
            f"the {who} reports no sigmas; its innovations are larger than its fixed "
            "measurement sigma allows (outliers it cannot reject, drift or a wrong model: see "
            "the other checks), so its values are a reference only, not an estimate to use"
        )
    return "; ".join(parts)


def check_filters(runs: dict[str, Any]) -> Check:
    """NIS and movement of every filter that ran (``runs``: the compare MethodRuns)."""
    stat: dict[str, Any] = {}
    bad: list[str] = []
    diverged: list[str] = []
    inconsistent: list[str] = []
    for name, run in runs.items():
        est = getattr(run, "estimate", None)
        if name == "factor_graph" or est is None:
            continue
        h = filter_health(est)
        if h is None:
            continue
        stat[name] = h
        label = METHOD_LABELS.get(name, name)
        if h["diverged"]:
            diverged.append(name)
            mv = h["max_move_sigma"]
            bad.append(
                f"{label} diverged: mean NIS {h['mean_nis_last_half']:.3g} over the second "
                f"half (expected {h['dof_per_innovation']}, band {h['band'][0]:.3g}-"
                f"{h['band'][1]:.3g})"
                + (f", its estimate moved {mv:.1f} sigma after the half mark" if mv else "")
            )
        elif h["inconsistent"]:
            inconsistent.append(name)
            bad.append(
                f"{label}: mean NIS {h['mean_nis_last_half']:.3g} over the second half outside "
                f"its band {h['band'][0]:.3g}-{h['band'][1]:.3g} (its covariance does not "
                "describe its errors)"
            )
    thr = {
        "alpha": ALPHA,
        "diverged_nis_factor": DIVERGED_NIS_FACTOR,
        "diverged_move_sigma": DIVERGED_MOVE,
    }
    notes = [
        f"{METHOD_LABELS.get(n, n)}: mean NIS {h['mean_nis_last_half']:.3g}, below its band "
        + (
            "(its fixed measurement sigma, the paper's Sr, exceeds this session's noise)"
            if h.get("fixed_noise")
            else "(its sigmas are pessimistic)"
        )
        for n, h in stat.items()
        if h.get("pessimistic")
    ]
    if not stat:
        return Check(
            "filter_health", "not_applicable", {}, thr, "no filter with innovation statistics ran"
        )
    failed_methods = [n for n in stat if n in diverged or n in inconsistent]
    details = {"diverged": diverged, "notes": notes, "failed_methods": failed_methods}
    if bad:
        if diverged:
            advice = (
                "do not use the diverged filter's numbers; the factor graph (with its robust "
                "kernel) is the estimate to use. A filter diverges on outliers it cannot reject, "
                "a wrong noise level or a wrong model: see the other checks"
            )
        else:
            advice = inconsistent_advice(runs, inconsistent)
        return Check("filter_health", "failed", stat, thr, "; ".join(bad), advice, details)
    return Check(
        "filter_health",
        "passed",
        stat,
        thr,
        "filters consistent (NIS within band)" + ("; " + "; ".join(notes) if notes else ""),
        None,
        details,
    )


# --------------------------------------------------------------------------------------------
# Outliers and passes
# --------------------------------------------------------------------------------------------
def check_outliers(fr: FitResiduals, robust: str, family_n: int | None = None) -> Check:
    """Kept sightings beyond the Bonferroni bound of |z|^2 ~ chi2_2 (over ``family_n``
    sightings when given: a joint run tests each session and instrument at the bound of all)."""
    n = fr.z.shape[0]
    u = np.sum(fr.z**2, axis=1)
    crit = chi2_isf(ALPHA / max(n if family_n is None else family_n, 1), 2)
    bad = np.flatnonzero(u > crit)
    stat = {"max_z": float(math.sqrt(u.max())) if n else None, "count": int(bad.size)}
    thr = {"z_max": math.sqrt(crit), "family_alpha": ALPHA}
    rows = [int(r) for r in fr.row[bad]]
    details = {"rows": rows}
    if bad.size:
        shown = ", ".join(str(r) for r in rows[:10]) + (", ..." if len(rows) > 10 else "")
        adv = (
            "run with a robust kernel (--robust huber, the default, or tukey) to down-weight "
            "and reject them"
            if robust == "none"
            else "check those sightings (a misidentified star, a bad time stamp) and remove "
            "them, or use --robust tukey"
        )
        return Check(
            "outliers",
            "failed",
            stat,
            thr,
            f"{bad.size} kept sighting(s) beyond {math.sqrt(crit):.2f} sigma (largest "
            f"{stat['max_z']:.1f}): rows {shown}",
            adv,
            details,
        )
    return Check(
        "outliers",
        "passed",
        stat,
        thr,
        f"no kept sighting beyond {math.sqrt(crit):.2f} sigma",
        None,
        details,
    )


def pass_offset_tests(fr: FitResiduals, crit: float, max_rounds: int = 20) -> tuple[list, list]:
    """Score tests of a per-pass offset (2-D, azimuth and elevation on the sky), forward: the
    worst pass beyond ``crit`` is taken as offset (its two indicator columns join the design)
    and the rest are tested again. For pass p with residual sum s_p = sum z_i and Jacobian sum
    G_p = sum A_i (2 x k) the statistic is s_p^T (n_p I - G_p H^-1 G_p^T)^-1 s_p ~ chi2_2 under
    the null (H the design's information), the leverage of the fit taken out -- without it,
    one bad pass drags the others' means. Returns (statistic of every pass in the first round,
    flagged pass labels in order)."""
    labels, lab = label_index(fr.labels)
    P = labels.size
    n_p = np.bincount(lab, minlength=P).astype(float)
    s = np.stack([np.bincount(lab, fr.z[:, c], minlength=P) for c in range(2)], -1)  # (P, 2)
    if fr.A is None:  # a time-varying fit: plain means
        T = np.sum(s**2, axis=1) / n_p
        return list(T), [int(labels[i]) for i in np.flatnonzero(T > crit)]
    k = fr.A.shape[2]
    # per-pass Jacobian sums over runs of rows of one pass (np.add.at over every row: 0.2 s
    # at 10^6 sightings) and the information by one matrix product
    G = sums_by_label(fr.A.reshape(fr.A.shape[0], -1), lab, P).reshape(P, 2, k)
    A2 = fr.A.reshape(-1, k)
    H0 = A2.T @ A2
    H0 = H0 + 1e-9 * float(np.max(np.diag(H0))) * np.eye(k)
    flagged: list[int] = []
    first = None
    for _round in range(max_rounds):
        f = len(flagged)
        # design: A plus the indicator columns of the flagged passes (2 each)
        H = np.zeros((k + 2 * f, k + 2 * f))
        H[:k, :k] = H0
        rhs = np.zeros(k + 2 * f)  # X^T z: zero for A (z is the LS residual), s_q for flagged
        for a, q in enumerate(flagged):
            sl = slice(k + 2 * a, k + 2 * a + 2)
            H[:k, sl] = G[q].T
            H[sl, :k] = G[q]
            H[sl, sl] = n_p[q] * np.eye(2)
            rhs[sl] = s[q]
        Hi = np.linalg.inv(H)
        coef = Hi @ rhs
        # every pass at once: a pass not flagged loads only the A block of the design
        sp = s - np.einsum("pai,i->pa", G, coef[:k])  # residual sums after the flagged offsets
        V = n_p[:, None, None] * np.eye(2) - np.einsum("pai,ij,pbj->pab", G, Hi[:k, :k], G)
        det = V[:, 0, 0] * V[:, 1, 1] - V[:, 0, 1] * V[:, 1, 0]
        ok = det > 1e-12 * np.maximum(n_p, 1.0) ** 2
        Vi_sp = (
            np.stack(
                [
                    V[:, 1, 1] * sp[:, 0] - V[:, 0, 1] * sp[:, 1],
                    V[:, 0, 0] * sp[:, 1] - V[:, 1, 0] * sp[:, 0],
                ],
                -1,
            )
            / np.where(ok, det, 1.0)[:, None]
        )
        T = np.where(ok, np.sum(sp * Vi_sp, axis=1), 0.0)
        T[flagged] = 0.0
        if first is None:
            first = list(T)
        worst = int(np.argmax(T))
        if T[worst] <= crit:
            break
        flagged.append(worst)
    return first or [], [int(labels[q]) for q in flagged]


def check_passes(
    fr: FitResiduals, drifting: bool = False, family_passes: int | None = None
) -> Check:
    """Passes whose mean residual is inconsistent with the rest (:func:`pass_offset_tests`,
    Bonferroni over the passes at family level :data:`ALPHA`; over ``family_passes`` when
    given: a joint run tests each session and instrument at the bound of all their passes)."""
    labels = label_index(fr.labels)[0]
    if labels.size < 3:
        return Check("passes", "not_applicable", message="fewer than three passes")
    crit = chi2_isf(ALPHA / max(labels.size, family_passes or 0), 2)
    T, bad = pass_offset_tests(fr, crit)
    names = [fr.pass_names[p] if p < len(fr.pass_names) else str(p) for p in bad]
    stat = {"max_statistic": float(max(T)), "passes": int(labels.size), "count": len(names)}
    thr = {"statistic_max": crit, "family_alpha": ALPHA}
    adv = (
        "the drift found by the whiteness check explains pass offsets: fit it first"
        if drifting
        else "check those passes (a misidentified star, a wrong catalogue entry, a time "
        "offset) and drop them if they are wrong"
    )
    return passes_verdict(names, stat, thr, adv)


def passes_verdict(
    names: list[str], stat: dict[str, Any], thr: dict[str, Any], advice: str
) -> Check:
    """The ``passes`` check of a single run or of one joint group: failed, naming the first ten
    of the passes ``names`` found inconsistent (with ``advice``), or passed when there is none."""
    details = {"pass_ids": names}
    if names:
        shown = ", ".join(names[:10]) + (", ..." if len(names) > 10 else "")
        return Check(
            "passes",
            "failed",
            stat,
            thr,
            f"{len(names)} pass(es) with a mean residual inconsistent with the rest: {shown}",
            advice,
            details,
        )
    return Check("passes", "passed", stat, thr, "pass means consistent", None, details)


# --------------------------------------------------------------------------------------------
# The verdict over the checks (both kinds of run; the checks themselves are run from the registry,
# inscal_fg/diagnostics/check_registry.py, in the order of its entries)
# --------------------------------------------------------------------------------------------
REFERENCE_CHECKS: set[str] = {"filter_health"}
"""The checks that judge the Kalman references (the filters in their ``statistic``), not the
factor graph's fit; a registry entry with ``judges="references"`` adds its name."""


def judged_methods(check: Check) -> list[str]:
    """The estimates a check tests: the filters with innovation statistics for a check of
    :data:`REFERENCE_CHECKS` (``filter_health``), the factor graph's for the others (none when
    not applicable)."""
    if check.name in REFERENCE_CHECKS:
        return list(check.statistic)
    return [] if check.status == "not_applicable" else ["factor_graph"]


def failed_methods(check: Check) -> list[str]:
    """The estimates a failed check finds wanting (empty when it did not fail)."""
    if not check.failed:
        return []
    if check.name in REFERENCE_CHECKS:
        return list(check.details.get("failed_methods", check.statistic))
    return judged_methods(check)


def scope_of(methods: list[str], delivered: str | None) -> str | None:
    """``delivered``, ``references`` or ``delivered and references``: whose estimates
    ``methods`` (a check's tested ones) are, against the ``delivered`` estimate's method."""
    if not methods:
        return None
    mine = delivered in methods
    other = any(m != delivered for m in methods)
    return "delivered and references" if mine and other else ("delivered" if mine else "references")


def place_text(session: int | None, instrument: Any, n_sessions: int) -> str:
    """Where a record is, in words: ``""`` for the whole run (a single run's every record),
    ``session 2``, ``T1``, ``session 2 T1`` (the session named when there are several, or
    when there is no instrument)."""
    if session is None and instrument is None:
        return ""
    parts = []
    if n_sessions > 1 or instrument is None:
        parts.append(f"session {session or 1}")
    if instrument is not None:
        parts.append(str(instrument))
    return " ".join(parts)


def verdict(
    records: list[tuple[str, str, list[dict[str, Any]]]],
    delivered: str | None,
    n_sessions: int = 1,
) -> dict[str, Any]:
    """What a run's checks say, written once for both kinds of run. ``records``: each check's
    ``(name, status, places)`` in the items' order, ``places`` where it failed
    (``{"session", "instrument", "methods"}``: a number and a name, None for the whole run,
    and the estimates it found wanting there; a single run's failed check has one place, None
    and None). Returns ``failed`` (names), ``failed_at`` (``{check, session, instrument}`` of
    every failure on the ``delivered`` estimate), ``failed_references_at`` (``{check, session,
    instrument, methods}``: failures on a reference beside it), ``failed_delivered`` and
    ``failed_references`` (names: the first decide ``--strict``, the second
    ``--strict-references``) and ``summary`` (the table's first line: ``checks: all passed``,
    ``checks: FAILED whiteness (session 2), outliers``, and when a reference fails ``;
    references: FAILED filter_health (paper KF: T1)``)."""
    failed = [name for name, status, _ in records if status == "failed"]
    mine: list[dict[str, Any]] = []
    theirs: list[dict[str, Any]] = []
    for name, _, places in records:
        for p in places:
            where = {"check": name, "session": p["session"], "instrument": p["instrument"]}
            if delivered in p["methods"]:
                mine.append(where)
            others = [m for m in p["methods"] if m != delivered]
            if others:
                theirs.append({**where, "methods": others})
    return {
        "failed": failed,
        "failed_at": mine,
        "failed_references_at": theirs,
        "failed_delivered": list(dict.fromkeys(w["check"] for w in mine)),
        "failed_references": list(dict.fromkeys(w["check"] for w in theirs)),
        "summary": _summary(bool(failed), mine, theirs, delivered, n_sessions),
    }


def _summary(any_failed: bool, mine: list, theirs: list, delivered: str | None, n: int) -> str:
    """:func:`verdict`'s ``summary``."""
    if not any_failed:
        return "checks: all passed"
    parts = []
    for w in mine:
        where = place_text(w["session"], w["instrument"], n)
        parts.append(w["check"] + (f" ({where})" if where else ""))
    refs = []
    for w in theirs:
        where = place_text(w["session"], w["instrument"], n)
        labels = ", ".join(METHOD_LABELS.get(m, m) for m in w["methods"])
        refs.append(f"{w['check']} ({labels}" + (f": {where})" if where else ")"))
    label = METHOD_LABELS.get(delivered or "", delivered or "none")
    head = (
        "checks: FAILED " + ", ".join(parts)
        if parts
        else f"checks: all passed on the delivered estimate ({label})"
    )
    return head + ("; references: FAILED " + ", ".join(refs) if refs else "")


def _single_records(checks: list[Check]) -> list[tuple[str, str, list[dict[str, Any]]]]:
    """:func:`verdict`'s records of a single run: each check failed (or not) in one place, the
    whole run."""
    return [
        (c.name, c.status, [{"session": None, "instrument": None, "methods": failed_methods(c)}])
        for c in checks
    ]


def checks_json(checks: list[Check], delivered: str | None = "factor_graph") -> dict[str, Any]:
    """The JSON's ``checks`` object: ``all_passed``, ``failed`` (names, every estimate's),
    ``summary`` (the table's first line) and ``items`` (each check by name, with ``judges``:
    the estimates it tests, and ``scope``); ``delivered`` (the method of the estimate the run
    delivers: the factor graph's, else the first method with an answer), ``failed_delivered``
    (the checks that fail on it: they decide ``--strict``'s exit 4) and ``failed_references``
    (those that fail on a reference, the paper KF or the EKF beside it: reported, counted only
    with ``--strict-references``). The joint run's (inscal_fg/diagnostics/check_registry.py)
    adds where each failed, from the same :func:`verdict`."""
    v = verdict(_single_records(checks), delivered)
    items = {}
    for c in checks:
        judges = judged_methods(c)
        items[c.name] = {**c.as_dict(), "judges": judges, "scope": scope_of(judges, delivered)}
    return {
        "all_passed": not v["failed"],
        "failed": v["failed"],
        "summary": v["summary"],
        "items": items,
        "delivered": delivered,
        "failed_delivered": v["failed_delivered"],
        "failed_references": v["failed_references"],
    }


def summary_line(checks: list[Check], delivered: str | None = "factor_graph") -> str:
    """``checks: all passed``, ``checks: FAILED NAMES`` (the delivered estimate's), and when a
    reference fails: ``; references: FAILED filter_health (paper KF)`` (:func:`verdict`)."""
    return verdict(_single_records(checks), delivered)["summary"]
