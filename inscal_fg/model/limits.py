"""Physically meaningful ranges of inputs and resource bounds, checked before any work.

The ranges are stated in docs/conventions.md ("Ranges and bounds"). A value outside its range
is a one-line :class:`~inscal_fg.errors.InputError` naming where it came from and what to give;
a resource bound is checked *before* anything is allocated, and its message says the bound and
how to change it.

Why these numbers: a theodolite's noise below 0.001 arcsec or above 10 degrees is no
theodolite (and 1/sigma^2 of 1e-300 overflows every information matrix); a calibration term
beyond 10 degrees is a wrong sign or unit (the error model is first order in c, b, tf, tx); a
prior wider than 100 degrees constrains nothing; knot and row bounds keep the factor graph
inside memory and inside GTSAM's recursion depth (a chain of about 70,000 variables overflows
the default 8 MB stack in GTSAM's elimination: measured, see docs/conventions.md).
"""

from __future__ import annotations

import math
import os

from ..plumbing.errors import EstimationError, InputError

SIGMA_ARCSEC = (1e-3, 3.6e4)
"""1-sigma noise of a sighting (per sky component), arcsec: 0.001 arcsec to 10 degrees."""
PARAM_ARCSEC = 3.6e4
"""Largest |value| of a calibration parameter (arcsec): 10 degrees."""
PRIOR_SIGMA_ARCSEC = (1e-3, 3.6e5)
"""1-sigma of a prior (arcsec): 0.001 arcsec (a hard constraint) to 100 degrees (none)."""
WEAK_SIGMA_ARCSEC_MAX = 3.6e5
"""Largest ``--weak-sigma-arcsec`` (the sigma above which a determined term is called weak):
100 degrees, the largest prior sigma; beyond it nothing is weak and its square overflows."""
RANDOM_WALK_Q = (1e-6, 100.0)
"""Random-walk intensity q (arcsec / sqrt(s))."""
KNOT_S = (1e-3, 1e8)
"""Knot spacing of random walks (s)."""
ANGLE_DEG = 36000.0
"""Largest |azimuth|, |heading|, |right ascension| or |longitude| (deg) read (wrapped into
[0, 360)): 100 turns, where a double still resolves 1e-8 arcsec; beyond it the value is a unit or
column error, and at 1e17 deg wrapping has no significant digit left."""
T_S = 1e10
"""Largest |t_s| (s): about 300 years."""
UTC_YEARS = (1800, 2200)
"""Years of a UTC time accepted (pandas' nanosecond times hold 1677-2262 only)."""

MAX_KNOTS_ENV = "INSCAL_FG_MAX_KNOTS"
DEFAULT_MAX_KNOTS = 20_000
"""Random-walk knot variables of one solve (all walks together)."""
MAX_ROWS_ENV = "INSCAL_FG_MAX_ROWS"
DEFAULT_MAX_ROWS = 5_000_000
"""Sightings of one session (file rows, simulated or planned sightings)."""
MAX_JOINT_KNOTS_ENV = "INSCAL_FG_MAX_JOINT_KNOTS"
DEFAULT_MAX_JOINT_KNOTS = 3_000
"""Random-walk knot variables of one joint solve (several sessions or instruments): its null test,
identifiability and covariance are dense over every key (memory keys^2, time keys^3: 1,716
keys took 33 s and 540 MB; 20,000 would take hours and tens of GB)."""
GTSAM_CHAIN_LIMIT = 60_000
"""Knot variables beyond which GTSAM's recursive elimination of the chain overflows the
default 8 MB stack (measured: 70,000 pass, 90,000 crash); INSCAL_FG_MAX_KNOTS cannot exceed it."""


def _env_bound(name: str, default: int) -> int:
    text = os.environ.get(name, "").strip()
    if not text:
        return default
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"{name}={text!r}: give a whole number") from None
    if value < 1:
        raise InputError(f"{name}={text!r}: give a positive whole number")
    return value


def max_knots() -> int:
    return min(_env_bound(MAX_KNOTS_ENV, DEFAULT_MAX_KNOTS), GTSAM_CHAIN_LIMIT)


def max_joint_knots() -> int:
    return min(_env_bound(MAX_JOINT_KNOTS_ENV, DEFAULT_MAX_JOINT_KNOTS), GTSAM_CHAIN_LIMIT)


def max_rows() -> int:
    return _env_bound(MAX_ROWS_ENV, DEFAULT_MAX_ROWS)


def fmt_range(lo: float, hi: float) -> str:
    return f"[{lo:g}, {hi:g}]"


def check_range(
    value: float, lo: float, hi: float, where: str, what: str, *, low_open: bool = False
) -> float:
    """``value`` as float when finite and in [lo, hi] (``(lo, hi]`` with ``low_open``), else a
    one-line InputError ``WHERE: VALUE is outside [LO, HI]; give WHAT``."""
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where}: {value!r} is not a number; give {what}") from None
    ok = math.isfinite(v) and (lo < v if low_open else lo <= v) and v <= hi
    if not ok:
        span = f"({lo:g}, {hi:g}]" if low_open else fmt_range(lo, hi)
        raise InputError(f"{where}: {v:g} is outside {span}; give {what}")
    return v


def check_sigma_arcsec(value: float, where: str) -> float:
    return check_range(value, *SIGMA_ARCSEC, where, "the 1-sigma noise in arcsec")


def check_prior(name: str, value: float, sigma: float, where: str) -> tuple[float, float]:
    """A prior ``NAME = VALUE +- SIGMA`` (arcsec) within the ranges above."""
    v = check_range(
        value, -PARAM_ARCSEC, PARAM_ARCSEC, f"{where} {name}: value", "a value in arcsec"
    )
    lo, hi = PRIOR_SIGMA_ARCSEC
    try:
        s = float(sigma)
    except (TypeError, ValueError):
        s = math.nan
    if not (math.isfinite(s) and s > 0):
        raise InputError(f"{where} {name}: sigma {sigma!r} must be a positive number of arcsec")
    if s < lo:
        raise InputError(
            f"{where} {name}: sigma {s:g} arcsec is below {lo:g}; a tighter prior is a fixed "
            f"value: give sigma >= {lo:g} (or hold the parameter fixed)"
        )
    if s > hi:
        raise InputError(
            f"{where} {name}: sigma {s:g} arcsec is above {hi:g}: such a prior constrains "
            "nothing; drop it or give a smaller sigma"
        )
    return v, s


def check_random_walk(name: str, q: float, where: str = "--random-walk") -> float:
    return check_range(
        q, *RANDOM_WALK_Q, f"{where} {name}", "a positive intensity in arcsec per sqrt(second)"
    )


def check_knots(
    span_s: float, knot_s: float, n_walks: int, over: str | None = None, joint: bool = False
) -> int:
    """Number of knot intervals of a random walk over ``span_s`` with spacing ``knot_s``;
    InputError before anything is allocated when the knot variables of ``n_walks`` walks would
    exceed :func:`max_knots` (``joint``: :func:`max_joint_knots`). ``over``: the words for the
    span (default "the session's S s"; the joint solve passes each walk's mean span)."""
    check_range(knot_s, *KNOT_S, "--knot-s", "a positive knot spacing in seconds, e.g. --knot-s 60")
    intervals = float(span_s) / float(knot_s)
    if not math.isfinite(intervals):
        intervals = math.inf
    total = (intervals + 1.0) * max(1, n_walks)
    bound = max_joint_knots() if joint else max_knots()
    if total > bound:
        need = float(span_s) * max(1, n_walks) / max(1, bound - max(1, n_walks))
        where = over or f"the session's {span_s:.6g} s"
        what = "knot variables" + (" of a joint solve (dense over every knot)" if joint else "")
        raise InputError(
            f"--knot-s {knot_s:g}: {total:.3g} random-walk knots over {where} exceed the bound "
            f"of {bound} {what}; give --knot-s {_round_up(need)} or more (or raise the bound "
            f"with {MAX_JOINT_KNOTS_ENV if joint else MAX_KNOTS_ENV}, at most {GTSAM_CHAIN_LIMIT})"
        )
    return max(1, math.ceil(intervals - 1e-9))


def check_walk_unknowns(
    n_sightings: int,
    n_constants: int,
    knots_per_walk: list[int],
    knot_s: float,
    span_s: float,
) -> None:
    """EstimationError (exit 3) when the ``2 n_sightings`` residuals do not exceed the
    unknowns of a random-walk solve: ``n_constants`` constant keys plus every knot of every
    walk (``knots_per_walk``; walks over ``span_s`` seconds each, the longest). The staged
    estimator refuses such a solve (``2 N_kept <= u``, :func:`inscal_fg.staging.run_stages`);
    this is the same rule, decided from the counts alone before any graph, Values or matrix is
    built (it used to be decided after the robust stages: 555 s and 8.5 GB for 198 sightings
    and 19,709 unknowns)."""
    n_walks = len(knots_per_walk)
    unknowns = int(n_constants) + int(sum(knots_per_walk))
    residuals = 2 * int(n_sightings)
    if not n_walks or residuals > unknowns:
        return
    avail = (residuals - n_constants) / n_walks  # knots per walk must stay below this
    if avail > 2.0:
        intervals = max(1, math.ceil(avail) - 2)  # knots = intervals + 1 < avail
        fix = (
            f"give --knot-s {_round_up(span_s / intervals)} or more (at most "
            f"{intervals + 1} knots per walk), make fewer parameters random walks, or add "
            "sightings"
        )
    else:
        fix = "make fewer parameters random walks (each needs 2 knots at least) or add sightings"
    raise EstimationError(
        f"{n_sightings:,} sightings give {residuals:,} residuals for {unknowns:,} unknowns "
        f"({sum(knots_per_walk):,} knots of {n_walks} random walk(s) every {knot_s:g} s and "
        f"{n_constants} constant(s)): the random-walk solve cannot be formed; {fix}"
    )


def _round_up(x: float) -> str:
    if x <= 0 or not math.isfinite(x):
        return "60"
    e = 10 ** math.floor(math.log10(x))
    for m in (1, 2, 5, 10):
        if m * e >= x:
            return f"{m * e:g}"
    return f"{x:g}"


def check_rows(n: int, where: str) -> None:
    bound = max_rows()
    if n > bound:
        raise InputError(
            f"{where}: {n} sightings exceed the bound of {bound}; split the session, or raise "
            f"the bound with {MAX_ROWS_ENV}=N if the machine has the memory (about 2 kB per "
            "sighting)"
        )


MAX_INPUT_BYTES_ENV = "INSCAL_FG_MAX_INPUT_BYTES"
DEFAULT_MAX_INPUT_BYTES = 4 * 1024**3
"""Largest input file read (bytes): 4 GiB."""


def check_weak_sigma(value: object, where: str = "--weak-sigma-arcsec") -> float:
    """``value`` as the weak-sigma threshold (arcsec): a number in (0, WEAK_SIGMA_ARCSEC_MAX],
    else a one-line InputError naming ``where`` (1e308 overflowed where it is squared)."""
    if isinstance(value, bool):
        raise InputError(f"{where}: {value!r} is not a number; give a number of arcsec, e.g. 60")
    return check_range(value, 0.0, WEAK_SIGMA_ARCSEC_MAX, where,
                       "a positive number of arcsec, e.g. 60", low_open=True)  # fmt: skip
