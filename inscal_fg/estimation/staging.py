"""The staged estimator shared by the constant-bias solve and the drift smoother.

Both :func:`inscal_fg.factors.solve` (constant parameters) and the drift solver
(:mod:`inscal_fg.drift`, random-walk knots) build a :class:`inscal_fg.factors.Problem` (their
own graph layout) and hand it to :func:`run_stages`, which runs the same stages in the same
order with the same stopping rules:

1. **robust pass** (unless ``robust="none"``): Huber, the noise scale re-estimated from the
   median 2-D sighting norm after each solve until it changes by less than
   ``SCALE_TOLERANCE``; then the redescending kernel if asked (Cauchy, Tukey);
2. **rejection**: sightings beyond ``REJECT_K`` robust sigmas leave the fit;
3. **refit**: least squares on the kept sightings (unless ``refit=False``: the robust weights
   stay);
4. **noise level**: the a-posteriori variance factor ``s0^2 = sum(w r^2) / (n - u)`` over the
   ``n = 2 N_kept`` whitened sky residuals and the ``u`` determined unknowns, with its
   chi-square test (:func:`noise_test`);
5. **noise scale**: when the noise was unknown (nominal whitening) the data are re-whitened
   with the estimated sigma; when the session gave sigmas and ``s0`` is significantly above 1
   (one-sided chi-square test at ``NOISE_TEST_ALPHA``) they are scaled by ``s0`` too, unless
   ``trust_sigmas``. A graph with absolute sigmas besides the sightings' (user priors, the
   random walks' between-factors) is re-solved at the new noise level until ``s0`` settles;
   otherwise the covariance is exactly the old one times ``s0^2``;
6. **covariance**: :func:`joint_covariance` from the final linearization (what the last
   Gauss-Newton step saw), times the stage's ``cov_scale``;
7. **identifiability**: :func:`identify`, the three-way rule of docs/conventions.md section 7,
   on the information at the answer with the final noise level.

When the noise level is unknown the robust scale *is* the noise level, so it goes into the
whitening sigmas (the between-factors of a random walk need the data's absolute sigma); when
the session gives sigmas the robust scale stays a factor of the kernel's threshold.

Units: radians inside.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from ..model.frames import ARCSEC, Model
from ..model.identifiability import analyze
from ..plumbing.errors import EstimationError
from .graph import (
    DEFAULT_ROBUST_K,
    RAYLEIGH_MEDIAN,
    REJECT_K,
    Problem,
    kernel_weight_loss,
    optimize,
    sighting_residuals,
)

SCALE_TOLERANCE: float = 0.02
"""The Huber stage stops when the re-estimated noise scale changes by less than this fraction."""
MAX_SCALE_PASSES: int = 6
NOISE_TEST_ALPHA: float = 0.01
"""One-sided level of the chi-square test "s0 > 1" on session sigmas (1 % false alarms)."""
MAX_NOISE_ITERATIONS: int = 10
NOISE_SETTLED: float = 1e-4
EXACT_FIT_ARCSEC: float = 1e-6
"""A fit whose kept sky residuals have an RMS below this is exact: 1000 times below the
smallest sigma a session may state (0.001 arcsec, docs/conventions.md section 8) and far above
the rounding of the readings (about 1e-10 arcsec for degrees written with 17 digits)."""


def robust_scale(e: np.ndarray, active: np.ndarray) -> float:
    """Robust per-component sigma of whitened residuals e (N, 2): the median 2-D norm divided
    by its Gaussian value sqrt(2 ln 2) (the norm of a 2-D Gaussian is Rayleigh distributed)."""
    return _median_scale(np.hypot(e[:, 0], e[:, 1])[active > 0])


def _median_scale(s: np.ndarray) -> float:
    """:func:`robust_scale` of the 2-D norms ``s`` of the active sightings."""
    med = float(np.median(s)) if s.size else 1.0
    return max(med / RAYLEIGH_MEDIAN, 1e-12)


def noise_test(s0: float, dof: float, alpha: float = NOISE_TEST_ALPHA) -> dict[str, Any]:
    """The chi-square test of the variance factor: ``dof s0^2 ~ chi2(dof)`` when the whitening
    sigmas are right. Returns ``s0``, ``dof``, ``interval_95`` (the 95 % interval of the true
    factor given the observed one: ``s0 sqrt(dof / chi2_{0.975|0.025}(dof))``), ``p_above`` (the
    probability of an s0 at least this large if the sigmas are right), ``above`` / ``below``
    (significant at ``alpha``, one-sided each)."""
    # scipy.special's chi-square functions, the ones scipy.stats.chi2 calls (ppf(p, k) =
    # 2 gammaincinv(k/2, p), sf = chdtrc, cdf = chdtr: the same numbers), imported here and
    # not scipy.stats at module level: importing scipy.stats costs ~0.9 s at start-up
    from scipy import special

    dof = max(float(dof), 1.0)
    q = dof * s0 * s0
    lo = s0 * math.sqrt(dof / (2.0 * special.gammaincinv(dof / 2, 0.975)))
    hi = s0 * math.sqrt(dof / (2.0 * special.gammaincinv(dof / 2, 0.025)))
    p_above = float(special.chdtrc(dof, q))
    p_below = float(special.chdtr(dof, q))
    return {
        "s0": float(s0),
        "dof": float(dof),
        "interval_95": [float(lo), float(hi)],
        "p_above": p_above,
        "above": bool(p_above < alpha),
        "below": bool(p_below < alpha),
        "alpha": alpha,
    }


@dataclass
class StageResult:
    """What :func:`run_stages` leaves: the key values ``v`` (layout order), the final
    linearization ``lin`` (``gtsam.GaussianFactorGraph``, gauge factors last), the per-sighting
    robust ``weights`` and ``rejected`` mask, ``s0`` (variance factor relative to the whitening
    sigmas the data came with), ``dof``, ``noise_level`` (the report of the noise stage, see
    :func:`run_stages`), ``cov_scale`` (multiply a covariance from ``lin`` by it),
    ``info_scale`` (multiply an information from ``lin`` by it; ``data.sky_sigma`` is already
    final, so an information computed anew from the data needs no scale), the solver's
    bookkeeping and plain-words ``warnings``."""

    v: np.ndarray
    lin: gtsam.GaussianFactorGraph
    weights: np.ndarray
    rejected: np.ndarray
    s0: float
    dof: float
    noise_level: dict[str, Any]
    cov_scale: float
    info_scale: float
    robust: dict[str, Any]
    iterations: int = 0
    errors: list[float] = field(default_factory=list)
    stages: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    residual_outliers: int = 0

    @property
    def kept(self) -> np.ndarray:
        return ~self.rejected

    def noise_for_advice(self, robust: str) -> dict[str, Any]:
        """What :func:`identify` needs of the fit to name the cause of a weak direction: the
        kernel ``robust``, the sky sigma and the count of residual outliers."""
        return {
            "robust": robust,
            "sigma_sky_arcsec": self.noise_level["sigma_sky_arcsec"],
            "residual_outliers": self.residual_outliers,
        }


def run_stages(
    problem: Problem,
    v0: np.ndarray,
    *,
    robust: str,
    robust_k: float | None,
    refit: bool,
    noise_source: str,
    n_unknowns: int,
    trust_sigmas: bool = False,
    absolute_factors: bool = False,
    absolute_share: Callable[[Callable[[list[int]], np.ndarray]], float] | None = None,
    max_iterations: int = 100,
    progress: Callable[[str, int, int], None] | None = None,
    ill_posed_hint: str | None = None,
) -> StageResult:
    """Run the stages of the module docstring on ``problem`` from key values ``v0``.

    ``noise_source``: ``"estimated"`` (the data are whitened with a nominal sigma: the noise
    level is estimated and always applied), ``"session"`` (the session's sigma columns) or
    ``"given"`` (a sigma the caller stated): for these two ``s0`` is tested and applied only
    when significantly above 1 and not ``trust_sigmas``. ``n_unknowns``: the number of
    determined unknowns (degrees of freedom are ``2 N_kept - n_unknowns``).
    ``absolute_factors``: the graph has factors with absolute sigmas besides the sightings'
    (user priors, between-factors), so a new noise level needs a re-solve.
    ``absolute_share(joint)``: the share ``tr(F_abs Cov)`` of the unknowns those factors
    determine, given ``joint(keys) -> covariance`` of the current solve: the degrees of freedom
    of the sightings are then ``2 N_kept - (n_unknowns - tr(F_abs Cov))`` (the redundancy of a
    least-squares problem with pseudo-observations, Foerstner's variance-component estimate;
    without it the knots of a random walk would be counted as free unknowns and s0 would come
    out too large).
    ``ill_posed_hint``: appended to an EstimationError of the optimizer (what to do).

    ``problem.data.sky_sigma`` and ``problem.data.active`` are left at their final state (the
    whitening of the answer, the kept sightings). Returns a :class:`StageResult`;
    ``noise_level`` is :func:`noise_test`'s dict plus ``source``, ``applied`` (the covariance
    carries ``s0^2``), ``trusted`` (``--trust-sigmas`` kept the given sigmas) and
    ``sigma_sky_arcsec`` (the median per-component sky sigma the answer was whitened with).
    """
    stager = _Stager(problem, v0, noise_source, max_iterations, progress, ill_posed_hint)
    stager.robust_stages(robust, robust_k, refit)
    return stager.noise_stages(
        robust, refit, noise_source, n_unknowns, trust_sigmas, absolute_factors, absolute_share
    )


class _Stager:
    """The state :func:`run_stages` carries from stage to stage: the problem, the result being
    filled (:class:`StageResult`), the current key values ``v`` and the noise-level factor
    already folded into ``data.sky_sigma``."""

    def __init__(
        self,
        problem: Problem,
        v0: np.ndarray,
        noise_source: str,
        max_iterations: int,
        progress: Callable[[str, int, int], None] | None,
        ill_posed_hint: str | None,
    ) -> None:
        self.problem = problem
        self.data = problem.data
        self.rstate = problem.robust
        self.estimated = noise_source == "estimated"
        self.max_iterations = max_iterations
        self.progress = progress
        self.ill_posed_hint = ill_posed_hint
        self.res = StageResult(
            v=np.asarray(v0, dtype=float),
            lin=None,  # type: ignore[arg-type]
            weights=np.ones(self.data.n),
            rejected=np.zeros(self.data.n, dtype=bool),
            s0=1.0,
            dof=1,
            noise_level={},
            cov_scale=1.0,
            info_scale=1.0,
            robust={},
        )
        self.v = self.res.v
        self.sigma_factor = 1.0  # the noise-level factor already folded into data.sky_sigma
        self.rejected = np.zeros(self.data.n, dtype=bool)
        self._last: list = [None, None, None]  # the last whitened(): v, sky_sigma object, result

    def run(self, stage: str, v_start: np.ndarray, loose: bool = False) -> np.ndarray:
        """One LM solve; ``loose``: a robust stage followed by the least-squares refit only has
        to find the outliers, so it stops at 1 % of the robust noise level."""
        data, res = self.data, self.res
        kw = {}
        if loose:
            sig = 0.01 * self.rstate.scale * float(np.median(data.sky_sigma))
            tol = max(sig, 1e-3 * ARCSEC)
            kw = {"polish_step_rad": max(tol, 0.1 * ARCSEC), "tol_rad": tol}
        try:
            v, it, errs, lin = optimize(
                self.problem, v_start, max_iterations=self.max_iterations,
                progress=self.progress, stage=stage, **kw,
            )  # fmt: skip
        except EstimationError as err:
            if self.ill_posed_hint is None:
                raise
            raise EstimationError(f"{err}; {self.ill_posed_hint}") from None
        res.lin = lin
        res.iterations += it
        res.errors.extend(errs)
        res.stages.append(
            {"stage": stage, "iterations": it, "error_start": errs[0], "error": errs[-1]}
        )
        return v

    def whitened(self, v: np.ndarray) -> np.ndarray:
        """The whitened residuals at v (the last result again when asked at the same v and
        whitening: the noise-level statistics read them several times; not to be modified)."""
        data, last = self.data, self._last
        if last[1] is data.sky_sigma and np.array_equal(last[0], v):
            return last[2]
        e = sighting_residuals(self.problem, v)
        np.divide(e, data.sky_sigma, out=e)  # sighting_residuals returns a copy
        last[:] = [np.array(v, dtype=float), data.sky_sigma, e]
        return e

    def robust_stages(self, robust: str, robust_k: float | None, refit: bool) -> None:
        """Stages 1-3 of the module docstring: the robust pass, the rejection, the refit (or
        plain least squares without a kernel)."""
        data, rstate, res = self.data, self.rstate, self.res
        estimated = self.estimated
        v = self.v
        if robust == "none":
            res.robust = {
                "kernel": "none", "k": None, "scale": None, "reject_k": None, "refit": False
            }  # fmt: skip
            self.v = self.run("least squares", v)
            return
        rstate.kind, rstate.k = "huber", DEFAULT_ROBUST_K["huber"]
        if robust == "huber" and robust_k is not None:
            rstate.k = float(robust_k)
        rstate.scale = 1.0
        scale = robust_scale(self.whitened(v), data.active)
        for _pass in range(MAX_SCALE_PASSES):
            if estimated:  # the robust scale is the noise level: into the whitening sigmas
                data.sky_sigma = data.sky_sigma * scale
                self.sigma_factor *= scale
            else:
                rstate.scale = scale
            v = self.run(f"huber (scale {self.sigma_factor * rstate.scale:.3g})", v, loose=refit)
            new = robust_scale(self.whitened(v), data.active)
            change = abs(new - 1.0) if estimated else abs(new - rstate.scale) / rstate.scale
            scale = new
            if change < SCALE_TOLERANCE:
                break
        if estimated:
            data.sky_sigma = data.sky_sigma * scale
            self.sigma_factor *= scale
        else:
            rstate.scale = scale
        if robust in ("cauchy", "tukey"):
            rstate.kind = robust
            rstate.k = float(robust_k) if robust_k is not None else DEFAULT_ROBUST_K[robust]
            v = self.run(robust, v, loose=refit)
        # 2. rejection beyond REJECT_K robust sigmas (the scale of the final robust answer)
        s = np.hypot(*self.whitened(v).T)
        sc = _median_scale(s[data.active > 0])
        res.weights = kernel_weight_loss(rstate.kind, s / sc, rstate.k)[0]
        self.rejected = s > REJECT_K * sc
        res.robust = {  # the robust noise scale in the units of the original whitening
            "kernel": robust,
            "k": rstate.k,
            "scale": sc * self.sigma_factor,
            "reject_k": REJECT_K,
            "refit": bool(refit),
        }
        rstate.scale = sc
        # 3. refit: least squares on the kept sightings
        if refit:
            data.active = data.active * (~self.rejected)
            rstate.kind = "none"
            v = self.run("least-squares refit", v)
        self.v = v

    def noise_stages(
        self,
        robust: str,
        refit: bool,
        noise_source: str,
        n_unknowns: int,
        trust_sigmas: bool,
        absolute_factors: bool,
        absolute_share: Callable[[Callable[[list[int]], np.ndarray]], float] | None,
    ) -> StageResult:
        """Stages 4-5: the noise level (the variance factor and its test) and the noise scale
        (re-solves at the new noise level when absolute factors are in the graph)."""
        data, res, v = self.data, self.res, self.v
        estimated = self.estimated
        res.rejected = rejected = self.rejected
        kept = (data.active > 0) & ~rejected
        n_kept = int(kept.sum())
        if 2 * n_kept <= n_unknowns:
            raise EstimationError(
                f"only {n_kept} sightings survive outlier rejection for {n_unknowns} unknowns"
            )
        # 4. the noise level: a-posteriori variance factor over the 2 N_kept sky residuals
        keys = list(self.problem.layout.keys)

        def dof_now(v_now: np.ndarray) -> float:
            if absolute_share is None:
                return max(2 * n_kept - int(n_unknowns), 1)
            u = float(n_unknowns) - absolute_share(joint_covariance(res.lin, keys, v_now))
            return max(2.0 * n_kept - u, 1.0)

        def variance_factor(v_now: np.ndarray, dof_v: float) -> float:
            e_now = self.whitened(v_now)
            return math.sqrt(float(np.einsum("ij,ij->i", e_now, e_now) @ eff_w) / dof_v)

        eff_w = res.weights * data.active if (robust != "none" and not refit) else data.active
        dof = dof_now(v)
        s0_rel = variance_factor(v, dof)
        exact_fit(self.whitened(v) * data.sky_sigma, kept, dof, noise_source)
        if robust == "none":  # how many sightings a robust kernel would have rejected
            s = np.hypot(*self.whitened(v).T)
            sc = _median_scale(s[data.active > 0])
            res.residual_outliers = int(np.count_nonzero(s > REJECT_K * sc))
        s0 = s0_rel * self.sigma_factor
        test = noise_test(s0, dof)
        apply = estimated or (test["above"] and not trust_sigmas)
        # 5. the noise scale
        if apply and not s0_rel > 1e-9:  # residuals at rounding level: nothing to scale by
            raise EstimationError(
                f"the residuals are all zero (s0 = {s0_rel:.3g}, {dof} degrees of freedom): the "
                "noise cannot be estimated from them (repeated or too few distinct sightings); "
                "give sigma_az_arcsec and sigma_el_arcsec columns or more sightings"
            )
        if apply:
            data.sky_sigma = data.sky_sigma * s0_rel
            if absolute_factors:
                # the relative weight of data and absolute factors changes: re-solve until the
                # variance factor at the new noise level is 1 (and the redundancy with it)
                s_new = 1.0
                for _ in range(MAX_NOISE_ITERATIONS):
                    v = self.run("least squares at the estimated noise level", v)
                    dof = dof_now(v)
                    s_new = variance_factor(v, dof)
                    data.sky_sigma = data.sky_sigma * s_new
                    s0 *= s_new
                    if abs(s_new - 1.0) < NOISE_SETTLED:
                        break
                # the last solve saw sigma / s_new: its covariance times s_new^2 is that of now
                res.cov_scale = s_new**2
                res.info_scale = 1.0 / s_new**2
                test = noise_test(s0, dof)
            else:  # the information of the solve scales exactly by 1 / s0_rel^2
                res.cov_scale = s0_rel**2
                res.info_scale = 1.0 / s0_rel**2
        if not estimated and test["above"]:
            res.warnings.append(_noise_warning(s0, test, dof, noise_source, apply))
        res.v = v
        res.s0 = s0
        res.dof = dof
        res.noise_level = {
            **test,
            "source": noise_source,
            "applied": bool(apply),
            "trusted": bool(trust_sigmas and not estimated),
            "sigma_sky_arcsec": float(np.median(data.sky_sigma)) / ARCSEC,
        }
        return res


def _near_one(v: float) -> str:
    """Three significant digits, four within 1 % of 1 (1.005 is not "1")."""
    return f"{v:.4g}" if abs(v - 1.0) < 0.01 else f"{v:.3g}"


def _noise_warning(s0: float, test: dict[str, Any], dof: float, source: str, apply: bool) -> str:
    """The plain-words warning of residuals significantly above the given sigmas (on a large
    session a significant s0 can be 1.005, which three digits print as 1: :func:`_near_one`)."""
    lo, hi = (_near_one(v) for v in test["interval_95"])
    what = "session's sigma columns" if source == "session" else "given sigma"
    k = _near_one(s0)
    if apply:
        return (
            f"the residuals are {k} times the {what} (s0 = {k}, 95 % interval "
            f"{lo}-{hi}, {dof:.0f} degrees of freedom): the covariance is scaled by "
            f"s0^2 = {_near_one(s0 * s0)}; --trust-sigmas keeps the given sigmas"
        )
    return (
        f"the residuals are {k} times the {what} (s0 = {k}, 95 % interval "
        f"{lo}-{hi}): the sigmas were kept as given (--trust-sigmas), so the "
        f"reported sigmas are about {k} times too small"
    )


def exact_fit(r: np.ndarray, kept: np.ndarray, dof: float, noise_source: str) -> None:
    """Stop with :class:`EstimationError` when the sky residuals ``r`` (N, 2, rad) of the
    ``kept`` sightings are all zero (RMS below :data:`EXACT_FIT_ARCSEC`): the fit is exact, so
    there is no noise level to estimate, and session sigmas cannot be tested against residuals
    that are not there (``dof s0^2`` would be 0 against chi2(dof)). This is decided on the
    residuals themselves, not on ``s0``: the robust stages fold their scale into the whitening,
    so ``s0`` relative to it can be 1 when every residual is 1e-11 arcsec."""
    n = int(np.count_nonzero(kept))
    rms = math.sqrt(float(np.sum(r[kept] ** 2)) / max(2 * n, 1)) / ARCSEC
    if rms >= EXACT_FIT_ARCSEC:  # NaN passes: the optimizer's own checks name that
        return
    dof_txt = f"{dof:.0f}" if abs(dof - round(dof)) < 1e-9 else f"{dof:.1f}"
    given = {
        "session": ", so the session's sigma columns cannot be tested either",
        "given": ", so the given sigma cannot be tested either",
    }.get(noise_source, "")
    raise EstimationError(
        f"the fit is exact: the residuals are all zero (sky RMS {rms:.2g} arcsec over {n} "
        f"sightings, {dof_txt} degrees of freedom) and no noise level can be estimated from "
        f"them{given}; the sightings repeat one another (or are too few for the unknowns): "
        "give distinct sightings (other stars, times or ship attitudes)"
    )


def joint_covariance(
    lin: gtsam.GaussianFactorGraph, keys: list[int], v: np.ndarray, cov_scale: float = 1.0
) -> Callable[[list[int]], np.ndarray]:
    """``joint(keys) -> covariance`` (rad^2) from ``gtsam.Marginals`` of the final
    linearization at key values ``v`` (layout order ``keys``), times ``cov_scale``.
    EstimationError when the system is indeterminant."""
    vals = gtsam.Values()
    for key, val in zip(keys, v, strict=True):
        vals.insert(key, np.array([float(val)]))
    try:
        marg = gtsam.Marginals(lin, vals)
    except RuntimeError as err:
        C_all = _covariance_scaled_svd(lin, keys)
        if C_all is not None:
            pos = {key: i for i, key in enumerate(keys)}

            def joint_svd(ks: list[int]) -> np.ndarray:
                idx = [pos[k] for k in ks]
                return C_all[np.ix_(idx, idx)] * cov_scale

            return joint_svd
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise EstimationError(
            f"the covariance could not be formed ({first}); a combination of the parameters "
            "is not determined: estimate fewer parameters or add a --prior"
        ) from None

    dense: dict[str, Any] = {}

    def joint(ks: list[int]) -> np.ndarray:
        if len(ks) > DENSE_JOINT_KEYS and len(keys) <= DENSE_MAX_KEYS:  # one dense inverse
            if "C" not in dense:
                dense["C"], dense["pos"] = _dense_covariance(lin, keys)
            if dense["C"] is not None:  # (else: not positive definite in double, Marginals)
                idx = [dense["pos"][k] for k in ks]
                return dense["C"][np.ix_(idx, idx)] * cov_scale
        try:
            if len(ks) == 1:
                C = np.atleast_2d(marg.marginalCovariance(ks[0]))
            else:
                C = marg.jointMarginalCovariance(gtsam.KeyVector(ks)).fullMatrix()
        except RuntimeError as err:
            raise EstimationError(f"the covariance could not be formed: {err}") from None
        return 0.5 * (C + C.T) * cov_scale

    return joint


DENSE_JOINT_KEYS: int = 500
"""A joint covariance of more keys than this is a block of the dense inverse of the whole
information (one Cholesky, ~0.1 s at 2,000 keys), not ``gtsam.Marginals``' joint marginal
(2.8 s at 1,773 keys: a Gauss-Markov process's knots, inscal_fg/estimation/process.py)."""
DENSE_MAX_KEYS: int = 6000
"""...when the whole problem has at most this many keys (290 MB of doubles); a larger one
(a long random-walk session) asks ``gtsam.Marginals`` as before."""


def _dense_covariance(
    lin: gtsam.GaussianFactorGraph, keys: list[int]
) -> tuple[np.ndarray | None, dict[int, int]]:
    """The inverse of the dense information of every key (``keys`` order) and the keys'
    positions; None when its Cholesky fails (the caller then asks ``gtsam.Marginals``)."""
    ordering = gtsam.Ordering()
    for key in keys:
        ordering.push_back(key)
    from scipy.linalg.lapack import dpotrf, dpotri

    H, _ = lin.hessian(ordering)
    c, info = dpotrf(np.asarray(H, dtype=float), lower=1)
    if info == 0:
        c, info = dpotri(c, lower=1)
    pos = {k: i for i, k in enumerate(keys)}
    if info != 0:
        return None, pos
    return np.tril(c) + np.tril(c, -1).T, pos


MAX_SVD_KEYS: int = 2000
"""The column-scaled SVD fallback of :func:`joint_covariance` is dense: up to this many keys."""


def _covariance_scaled_svd(lin: gtsam.GaussianFactorGraph, keys: list[int]) -> np.ndarray | None:
    """The covariance (rad^2, ``keys`` order) of a linearized graph whose Cholesky failed, from
    the SVD of its whitened Jacobian ``A`` with the columns scaled to unit norm
    (``Cov = D V S^-2 V^T D``, ``A D = U S V^T``): the normal equations square the condition
    number, the scaled SVD does not (one sighting with a sigma thousands of times smaller than
    the others' leaves GTSAM's Cholesky an indefinite pivot on a well-posed problem). None when
    the problem is too large for a dense SVD or is singular even so."""
    if len(keys) > MAX_SVD_KEYS:
        return None
    ordering = gtsam.Ordering()
    for key in keys:
        ordering.push_back(key)
    A, _ = lin.jacobian(ordering)
    A = np.asarray(A, dtype=float)
    norms = np.linalg.norm(A, axis=0)
    if A.shape[0] < A.shape[1] or not np.all(norms > 0) or not np.all(np.isfinite(A)):
        return None
    _, sv, Vt = np.linalg.svd(A / norms, full_matrices=False)
    if sv.min() <= A.shape[0] * np.finfo(float).eps * sv.max():
        return None
    W = Vt.T / sv
    C = (W @ W.T) / np.outer(norms, norms)
    return 0.5 * (C + C.T)


def prior_share(layout: Any, priors_rad: dict[str, tuple[float, float]], joint: Callable) -> float:
    """``tr(F_prior Cov)`` of the user priors of a :class:`inscal_fg.factors.ParamLayout`:
    ``sum Var(key) / sigma^2`` over the keys a prior is put on."""
    total = 0.0
    for name, (_, sigma) in priors_rad.items():
        for g in layout.prior_keys[layout.model.index(name)]:
            total += float(joint([layout.keys[g]])[0, 0]) / sigma**2
    return total


def identify(
    information: np.ndarray,
    model: Model,
    *,
    x: np.ndarray | None,
    cov: np.ndarray | None,
    weak_sigma_arcsec: float,
    noise: dict[str, Any] | None = None,
    geometry: np.ndarray | None = None,
    names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The identifiability report of an answer (:func:`inscal_fg.identifiability.analyze`)
    with the three-way rule and the cause of every weak direction. ``noise``: ``robust`` (the
    kernel), ``sigma_sky_arcsec`` and ``residual_outliers`` of the fit, for the advice
    (:meth:`StageResult.noise_for_advice`). ``geometry``: the information the null test is made
    on (sigmas clipped to a robust range), when it differs from ``information``. ``names``: the
    parameters' names when they are not ``model.params`` (a joint solve's qualified names)."""
    return analyze(
        information,
        list(model.params if names is None else names),
        x=x,
        cov=cov,
        weak_sigma_arcsec=weak_sigma_arcsec,
        ins_model=model.ins_model,
        noise=noise,
        geometry=geometry,
    )
