"""Term selection by evidence and the cross-validated sky RMS (``compare --select-terms``,
``compare --cross-validate``; docs/term_selection.md).

**Folds.** The sightings are grouped by star: all sightings of one star (the session's ``star``
column; across the sessions of a joint run a star is one group by its name) are in one fold;
a sighting without a star name (an INDAT record: one record is one star) is its own group.
The groups, in order of first appearance, are dealt to ``k`` folds (default
:data:`DEFAULT_K` = 5) after a permutation by ``numpy.random.default_rng(seed)`` (default
:data:`DEFAULT_SEED`): group ``perm[i]`` goes to fold ``i mod k``. The assignment depends on
the sightings only, never on the model, so two models are compared on the same folds.

**The cross-validated sky RMS.** For each fold the model is fitted (weighted least squares,
Gauss-Newton on :func:`inscal_fg.frames.residual_and_jacobian`, the one measurement model) to
the other folds' sightings, and the held-out sightings' sky residuals are taken at that fit;
the CV RMS is ``sqrt(sum r^2 / N)`` over every held-out residual (both components, N
sightings): TPOINT's sky-RMS convention, the same as the run's ``sky_rms_arcsec``.

**The stepwise search** (:func:`select_terms`). It starts from the *forced* terms (the run's
terms that are not candidates: the INS terms of a ship) and alternates

* a forward step: every candidate not in the model is tried; the one with the largest F
  statistic of the extra sum of squares, ``F = (RSS_S - RSS_S+t) / (RSS_S+t / (n - p))`` with
  ``n`` = 2N residuals and ``p`` the terms of the larger model, is taken when its p-value
  (F(1, n - p)) is below ``alpha / M`` (``M`` the tests a step makes, :func:`n_step_tests`:
  the candidates and their sine/cosine pairs; a Bonferroni bound, so that the chance of
  letting in one spurious term in a step is at most ``alpha``, default
  :data:`DEFAULT_ALPHA` = 0.05), when it **lowers the cross-validated sky RMS**, and when the
  identifiability rule (:func:`inscal_fg.identifiability.analyze`, the three-way rule) finds
  no term newly undetermined or weak and no term loading a direction ill-conditioned by the
  geometry that loads none in the smaller model nor in the run's own model
  (:meth:`_Search._new_inseparable`: a pair the geometry cannot separate is refused); if the
  best is refused the next best is tried;
* backward steps: a term of the model whose p-value of removal rises above ``alpha / M``, or
  whose removal no longer raises the CV RMS, is dropped (the least significant first: the
  largest p-value), until none is.

* when nothing enters, an exchange: a term of the model replaced by a candidate when the
  model with the candidate instead has a lower RSS and CV RMS, the candidate is significant in
  it (at level / K, K the terms that may leave) and nothing new is inseparable (two nearly
  alike terms, c and b, where the backward steps kept the wrong one).

* when nothing enters and no exchange is made, the alias block (:data:`ALIAS_BLOCK`, c b tf
  tx: near aliases on a fixed mount's sky) judged together: every subset of it with the rest
  of the model fitted exactly; of those with a lower CV RMS, every alias term significant and
  nothing new inseparable, the one-standard-error rule's choice is taken.

Beside each candidate alone, a one-factor harmonic's sine/cosine pair (:func:`harmonic_partner`)
is tried as one candidate of two degrees of freedom (F(2, n - p)).
It stops when no candidate enters, no exchange is made and the alias block is settled, or when
a step would return to a term set already visited. The search is made twice, from the run's
model and from the forced terms alone, and the simplest end within one standard error of the
lower CV error is taken (:func:`_choose`, :func:`cv_difference`). Then, from the runner-up
of each of their forward steps (the next unit of the step's ranking that passes the step's
tests, :meth:`_Search._alternative`), a further search is made from the model that runner-up
makes instead (up to ``branches``, :data:`DEFAULT_BRANCHES`): the paths that deviate from the
greedy ones at one step; the choice is then among every search's end. A candidate that is the same
function as a forced term or an earlier candidate is left out (:func:`distinct_candidates`).
The candidates of a forward step are ranked by their F test on the model linearized at the
current fit (one Gauss-Newton step); every test that decides (the F tests, the CV RMS, the
identifiability rule) is made on converged fits (the linearized model alone can be misled
where two terms are nearly the same function: a ship's roll offset and the tilt).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..inputs.session import Session
from ..model import identifiability
from ..model.frames import ARCSEC, THEODOLITE_PARAMS, Model
from ..model.terms import TPOINT_FIXED_TERMS, harmonic_name, harmonic_spec, lookup

DEFAULT_K = 5
"""Folds of the cross-validation (over stars)."""
DEFAULT_SEED = 24
"""Seed of the fold assignment (numpy.random.default_rng)."""
DEFAULT_ALPHA = 0.05
"""Family-wise level of one step: a term enters (and stays) while its F-test p-value is below
DEFAULT_ALPHA / (number of candidates)."""
MAX_PASSES = 3
"""Searches of a run at most: the search is repeated on the sightings the chosen model's fit
keeps until they are the ones it searched on (a robust fit of a poorer model may keep an
outlier a better one rejects)."""
ALIAS_BLOCK = ("c", "b", "tf", "tx")
"""The basic terms nearly alike on a fixed mount's sky (sec E and tan E; beside the index
terms, cos E and cot E in elevation): :meth:`_Search.settle_aliases` judges them together."""
MAX_GN = 20
"""Gauss-Newton iterations of a converged fit (it stops earlier at a step below 1e-6 arcsec)."""


def _harmonics(order: int, coord: str = "A", results: str = "SE") -> tuple[str, ...]:
    """Harmonics of one coordinate up to ``order``: for each multiplier 1..order, each result
    letter of ``results`` (S: azimuth shift on the sky, A: azimuth, E: elevation), sine then
    cosine (TPOINT's names; A is TPOINT's south-based A')."""
    out = []
    for k in range(1, order + 1):
        for result in results:
            for func in ("S", "C"):
                out.append(f"H{result}{func}{coord}" + ("" if k == 1 else str(k)))
    return tuple(out)


FAMILIES: dict[str, tuple[str, ...]] = {
    "basic": THEODOLITE_PARAMS,
    "tilt": ("tilt_bow", "tilt_stbd"),
    "tpoint_fixed": tuple(t.name for t in TPOINT_FIXED_TERMS),
    "low_harmonics": _harmonics(3),
}
"""Candidate families: ``basic`` the eight basic terms (tilt_bow tilt_stbd c b g h tf tx),
``tpoint_fixed`` TPOINT's further fixed alt-az terms (NRX NRY ACES ACEC ECES ECEC CRX CRY),
``low_harmonics`` the azimuth harmonics of orders 1-3 on the sky and in elevation (HSSA HSCA
HESA HECA HSSA2 HSCA2 HESA2 HECA2 HSSA3 HSCA3 HESA3 HECA3). Generated families (N = 1..9):
``harmonicsN`` the same up to order N, ``azimuth_harmonicsN`` the azimuth harmonics with
TPOINT's HA result too (HASA HACA ...), ``elevation_harmonicsN`` the elevation harmonics
(HSSE HSCE HESE HECE ... up to multiplier N), ``mixed_harmonicsN`` TPOINT's two-factor
harmonics of azimuth and elevation on the sky and in elevation (HSSASE HESACE ... HECAnCEn,
4 N^2 of each result, :func:`_mixed_harmonics`)."""


def _mixed_harmonics(order: int, results: str = "SE") -> tuple[str, ...]:
    """Two-factor harmonics of azimuth and elevation up to ``order`` in each: for each result
    letter of ``results``, ``H{result}{S|C}A{n}{S|C}E{m}``, n, m = 1..order (TPOINT's names,
    e.g. HESACE, HSCA2CE3), ordered by n + m, then n."""
    out = []
    for total in range(2, 2 * order + 1):
        for n in range(max(1, total - order), min(order, total - 1) + 1):
            m = total - n
            for result in results:
                for fa in ("S", "C"):
                    for fe in ("S", "C"):
                        a = "" if n == 1 else str(n)
                        e = "" if m == 1 else str(m)
                        out.append(f"H{result}{fa}A{a}{fe}E{e}")
    return tuple(out)


_GENERATED = {
    "mixed_harmonics": lambda n: _mixed_harmonics(n),
    "harmonics": lambda n: _harmonics(n),
    "azimuth_harmonics": lambda n: _harmonics(n, "A", "SAE"),
    "elevation_harmonics": lambda n: _harmonics(n, "E", "SE"),
}
DEFAULT_CANDIDATES = "basic,low_harmonics"
DEFAULT_BRANCHES = 20
"""Searches at most that deviate from the two searches' paths at one forward step (the
runner-up of that step in place of the unit taken; :func:`select_terms`): a bound on the cost,
not reached on the benchmark's runs (15 on the AuxTel 2022-04-06 run with the wide set)."""


_PAIRABLE = re.compile(r"H([SAEZ])([SC])([AE])(\d*)")


def harmonic_partner(name: str) -> str | None:
    """The other half of a one-factor harmonic's sine/cosine pair (``HESA2`` <-> ``HECA2``:
    the same result, coordinate and order), None for any other term. The forward step tries
    the pair as one candidate of two degrees of freedom (a harmonic of unknown phase, as
    TPOINT's FAUTO adds them) beside each half alone."""
    m = _PAIRABLE.fullmatch(name)
    if not m:
        return None
    return f"H{m[1]}{'C' if m[2] == 'S' else 'S'}{m[3]}{m[4]}"


def harmonic_pairs(cands: Sequence[str]) -> list[list[str]]:
    """The sine/cosine pairs (:func:`harmonic_partner`) whose halves are both in ``cands``,
    each once, the sine's name first in sort order."""
    have = set(cands)
    return [[t, u] for t in cands if (u := harmonic_partner(t)) in have and t < u]


def n_step_tests(cands: Sequence[str], pairs: bool = True) -> int:
    """M of the Bonferroni level alpha / M: the tests a forward step makes, one per candidate
    and, with ``pairs``, one per sine/cosine pair of candidates (each a test the step may
    take; the chance that the best of M null tests passes at alpha / M is at most alpha)."""
    return len(cands) + (len(harmonic_pairs(cands)) if pairs else 0)


def parse_candidates(text: str | None) -> list[str]:
    """The candidate terms of ``--select-terms``: a comma list of term names (the term table,
    TPOINT's harmonic grammar) and families (:data:`FAMILIES`); None or '' the default.
    Raises ``ValueError`` naming the item that is neither."""
    items = [i.strip() for i in (text or DEFAULT_CANDIDATES).replace(" ", ",").split(",")]
    out: list[str] = []
    for item in (i for i in items if i):
        m = re.fullmatch(
            r"(harmonics|azimuth_harmonics|elevation_harmonics|mixed_harmonics)([1-9])", item
        )
        if item in FAMILIES or m:
            names = FAMILIES[item] if item in FAMILIES else _GENERATED[m.group(1)](int(m.group(2)))
        else:
            try:
                term = lookup(item)
            except ValueError as err:
                raise ValueError(
                    f"{item!r} is neither a term nor a family ({', '.join(FAMILIES)}, harmonicsN, "
                    f"azimuth_harmonicsN, elevation_harmonicsN, mixed_harmonicsN): {err}"
                ) from None
            name = term.name
            if term.harmonic:
                name = harmonic_name(harmonic_spec(name))
            names = (name,)
        out += [n for n in names if n not in out]
    if not out:
        raise ValueError("no candidate terms")
    return out


# --------------------------------------------------------------------------------------------
# The data of a search: the kept sightings of one or several sessions of one instrument
# --------------------------------------------------------------------------------------------
@dataclass
class Data:
    """The sightings a search or a cross-validation uses: ``sessions`` (each restricted to its
    kept sightings), the INS model, the held values (arcsec), the names estimated per session
    (one column per session; the others are shared), the whitening sigma of each residual
    (``sigma`` (2N,) rad: the session's sigma columns, else 1 arcsec: the scale is estimated)
    and each sighting's star group."""

    sessions: list[Session]
    ins_model: str = "euler"
    fixed: dict[str, float] = field(default_factory=dict)
    per_session: tuple[str, ...] = ()
    sigma: np.ndarray = field(default=None)  # type: ignore[assignment]
    group: np.ndarray = field(default=None)  # type: ignore[assignment]
    folds: np.ndarray | None = None
    """Each sighting's fold, when assigned on a larger set (the run's every sighting) than
    these; else :func:`assign_folds` of ``group`` with the search's ``k`` and seed."""

    def __post_init__(self) -> None:
        sig = []
        for s in self.sessions:
            own = s.sky_sigma_rad()
            sig.append(np.full((s.n, 2), ARCSEC) if own is None else own)
        self.sigma = np.concatenate(sig).reshape(-1) if sig else np.zeros(0)
        if self.group is None:
            self.group = star_groups(self.sessions)
        self._fixed_rad = {k: v * ARCSEC for k, v in self.fixed.items()} or None

    @property
    def n(self) -> int:
        return int(sum(s.n for s in self.sessions))

    def labels(self, names: Sequence[str]) -> list[str]:
        """The columns of a term set: a per-session name once per session (``NAME#m``)."""
        out = []
        several = len(self.sessions) > 1
        for n in names:
            if n in self.per_session and several:
                out += [f"{n}#{m + 1}" for m in range(len(self.sessions))]
            else:
                out.append(n)
        return out

    def linearize(
        self, names: Sequence[str], x: dict[str, float]
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Whitened residuals (2N,) and Jacobian (2N, L) of the term set ``names`` at the
        label values ``x`` (rad; a missing label is 0), and the labels."""
        labels = self.labels(names)
        col = {lab: j for j, lab in enumerate(labels)}
        model = Model(self.ins_model, tuple(names))
        rs, Js = [], []
        for m, s in enumerate(self.sessions):
            idx = []
            for n in names:
                lab = f"{n}#{m + 1}" if n in self.per_session and len(self.sessions) > 1 else n
                idx.append(col[lab])
            xm = np.array([x.get(labels[j], 0.0) for j in idx], dtype=float)
            r, J = s.residual_and_jacobian(xm, model, self._fixed_rad)
            Jm = np.zeros((s.n * 2, len(labels)))
            Jm[:, idx] = J.reshape(s.n * 2, len(names))
            rs.append(r.reshape(-1))
            Js.append(Jm)
        r = np.concatenate(rs) / self.sigma
        J = np.concatenate(Js) / self.sigma[:, None]
        return r, J, labels

    def residuals(self, names: Sequence[str], x: dict[str, float]) -> np.ndarray:
        """Unwhitened sky residuals (N, 2) rad of the term set at ``x``."""
        model = Model(self.ins_model, tuple(names))
        out = []
        for m, s in enumerate(self.sessions):
            xm = np.array(
                [
                    x.get(
                        f"{n}#{m + 1}" if n in self.per_session and len(self.sessions) > 1 else n,
                        0.0,
                    )
                    for n in names
                ],
                dtype=float,
            )
            r, _ = s.residual_and_jacobian(xm, model, self._fixed_rad, jacobian=False)
            out.append(r)
        return np.concatenate(out) if out else np.zeros((0, 2))


def star_groups(sessions: Sequence[Session]) -> np.ndarray:
    """Each sighting's star group (N,) int, in order of first appearance: one group per star
    name across the sessions, one per sighting without a name."""
    keys: dict[Any, int] = {}
    out = []
    for m, s in enumerate(sessions):
        names = s.star if s.star is not None else [None] * s.n
        for i, name in enumerate(names):
            named = name is not None and not (isinstance(name, float) and math.isnan(name))
            key = ("star", str(name)) if named and str(name).strip() else (m, i)
            out.append(keys.setdefault(key, len(keys)))
    return np.asarray(out, dtype=int)


def assign_folds(group: np.ndarray, k: int = DEFAULT_K, seed: int = DEFAULT_SEED) -> np.ndarray:
    """Each sighting's fold (N,) in 0..k-1: the star groups permuted by the seeded generator
    and dealt in turn (every sighting of a star in one fold). Fewer groups than ``k``: each
    group its own fold (leave one star out)."""
    group = np.asarray(group, dtype=int)
    n_groups = int(group.max()) + 1 if group.size else 0
    perm = np.random.default_rng(seed).permutation(n_groups)
    fold_of_group = np.empty(n_groups, dtype=int)
    fold_of_group[perm] = np.arange(n_groups) % max(1, min(k, n_groups))
    return fold_of_group[group]


# --------------------------------------------------------------------------------------------
# Fits
# --------------------------------------------------------------------------------------------
@dataclass
class Fit:
    """A converged weighted least-squares fit of a term set: label values (rad), the whitened
    residual sum of squares, the sky RMS (arcsec, sqrt(sum r^2 / N)), the degrees of freedom."""

    names: list[str]
    x: dict[str, float]
    rss: float
    sky_rms_arcsec: float
    dof: int
    J: np.ndarray | None = None


def _lstsq(J: np.ndarray, b: np.ndarray) -> np.ndarray:
    if J.shape[1] == 0:
        return np.zeros(0)
    return np.linalg.lstsq(J, b, rcond=None)[0]


def _rows(mask: np.ndarray | None) -> slice | np.ndarray:
    """Residual rows (2 per sighting) of a sighting mask."""
    return slice(None) if mask is None else np.repeat(np.asarray(mask, dtype=bool), 2)


def fit(
    data: Data,
    names: Sequence[str],
    x0: dict[str, float] | None = None,
    mask: np.ndarray | None = None,
    iterations: int = MAX_GN,
) -> Fit:
    """Weighted least squares of ``names`` on the sightings of ``mask`` (all by default):
    Gauss-Newton from ``x0`` until the step is below 1e-6 arcsec."""
    names = list(names)
    x = dict(x0 or {})
    rows = _rows(mask)
    r, J, labels = data.linearize(names, x)
    for _ in range(iterations):
        step = _lstsq(J[rows], -r[rows])
        for lab, d in zip(labels, step, strict=True):
            x[lab] = x.get(lab, 0.0) + float(d)
        r, J, labels = data.linearize(names, x)
        if step.size == 0 or float(np.max(np.abs(step))) < 1e-6 * ARCSEC:
            break
    x = {lab: x.get(lab, 0.0) for lab in labels}
    return _summary(data, names, x, r, J, mask)


def _summary(
    data: Data, names: list[str], x: dict[str, float], r: np.ndarray, J: np.ndarray, mask
) -> Fit:
    rows = _rows(mask)
    rw = r[rows]
    n_sight = int(np.sum(mask)) if mask is not None else data.n
    sky = data.residuals(names, x)
    if mask is not None:
        sky = sky[np.asarray(mask, dtype=bool)]
    sky_rms = math.sqrt(float(np.sum(sky**2)) / max(n_sight, 1)) / ARCSEC
    return Fit(names, x, float(rw @ rw), sky_rms, 2 * n_sight - J.shape[1], J[rows])


def cross_validated_rms(
    data: Data,
    names: Sequence[str],
    folds: np.ndarray,
    x0: dict[str, float] | None = None,
    iterations: int = MAX_GN,
) -> float:
    """The cross-validated sky RMS (arcsec) of the term set: each fold predicted by the fit to
    the others (module docstring)."""
    err = cross_validated_errors(data, names, folds, x0, iterations)
    return math.sqrt(float(np.sum(err)) / max(data.n, 1)) / ARCSEC


def cross_validated_errors(
    data: Data,
    names: Sequence[str],
    folds: np.ndarray,
    x0: dict[str, float] | None = None,
    iterations: int = MAX_GN,
) -> np.ndarray:
    """Each sighting's held-out squared sky residual (N,) rad^2 (both components), predicted by
    the fit to the other folds: the terms of the CV RMS."""
    names = list(names)
    err = np.zeros(data.n)
    for f in np.unique(folds):
        train = folds != f
        ft = fit(data, names, x0, train, iterations)
        sky = data.residuals(names, ft.x)[~train]
        err[~train] = np.sum(sky**2, axis=1)
    return err


def cv_difference(
    err_new: np.ndarray, err_old: np.ndarray, group: np.ndarray
) -> tuple[float, float]:
    """The change of the CV mean squared sky residual per sighting (new minus old) and its
    standard error, from the paired held-out errors of two models on the same folds, the
    pairs summed by star group (a star's sightings are held out together): ``(delta, se)``
    rad^2. One group: se is infinite."""
    d = np.asarray(err_new) - np.asarray(err_old)
    _, inv = np.unique(group, return_inverse=True)
    dg = np.bincount(inv, weights=d)
    n = max(d.size, 1)
    se = math.sqrt(dg.size) * float(np.std(dg, ddof=1)) / n if dg.size > 1 else math.inf
    return float(np.sum(d)) / n, se


# --------------------------------------------------------------------------------------------
# The linearized evaluation of a candidate set (inside the search)
# --------------------------------------------------------------------------------------------
class _Linear:
    """The model with every term of ``names`` linearized at ``x``: for a subset S (others
    zero) ``r = b + J_S y``, ``b = r0 - J x``."""

    def __init__(self, data: Data, names: list[str], x: dict[str, float], folds: np.ndarray):
        self.data = data
        r0, J, labels = data.linearize(names, x)
        self.J = J
        self.labels = labels
        xv = np.array([x.get(lab, 0.0) for lab in labels])
        self.b = r0 - J @ xv
        self.names = names
        self.rows_fold = np.repeat(folds, 2)
        self.folds = np.unique(folds)
        w = 1.0 / data.sigma  # whitened -> unwhitened residuals (rad)
        self.unw = 1.0 / w
        self.cols = {
            n: [j for j, lab in enumerate(labels) if lab.split("#")[0] == n] for n in names
        }

    def _cols(self, subset: Sequence[str]) -> list[int]:
        return [j for n in subset for j in self.cols[n]]

    def rss(self, subset: Sequence[str]) -> tuple[float, np.ndarray]:
        c = self._cols(subset)
        y = _lstsq(self.J[:, c], -self.b)
        res = self.b + self.J[:, c] @ y
        return float(res @ res), self.J[:, c]

    def cv(self, subset: Sequence[str]) -> float:
        c = self._cols(subset)
        Jc = self.J[:, c]
        total = 0.0
        for f in self.folds:
            train = self.rows_fold != f
            y = _lstsq(Jc[train], -self.b[train])
            res = (self.b[~train] + Jc[~train] @ y) * self.unw[~train]
            total += float(res @ res)
        return math.sqrt(total / max(self.data.n, 1)) / ARCSEC


def _p_value(rss_small: float, rss_big: float, n: int, p_big: int, dfn: int = 1) -> float:
    """p-value of the F test of ``dfn`` extra columns (F(dfn, n - p_big))."""
    from scipy import special

    dfd = n - p_big
    if dfd <= 0 or rss_big <= 0.0:
        return 0.0 if rss_small > rss_big else 1.0
    F = max(rss_small - rss_big, 0.0) / dfn / (rss_big / dfd)
    return float(special.fdtrc(dfn, dfd, F))


def _problems(
    J: np.ndarray, labels: list[str], rss: float, dof: int, weak: float
) -> tuple[set[str], set[str]]:
    """The labels the identifiability rule does not call determined at this geometry and noise,
    and those loading a direction the geometry leaves ill-conditioned."""
    if J.shape[1] == 0:
        return set(), set()
    F = J.T @ J
    s02 = rss / max(dof, 1)
    info = F / max(s02, 1e-300) / ARCSEC**2  # whitened in units of 1 arcsec: rad^-2
    ident = identifiability.analyze(info, labels, weak_sigma_arcsec=weak)
    status = {n for n, st in ident["status"].items() if st != "determined"}
    directions: set[str] = set()
    for d in ident["weak_directions"]:
        if d["null"] or d["eigenvalue_normalized"] < identifiability.WEAK_RCOND:
            directions |= {n for n, v in d["loadings"].items() if abs(v) >= 0.05}
    return status, directions


# --------------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------------
@dataclass
class Selection:
    """What :func:`select_terms` found: the chosen names (forced first, then the candidates in
    the order they entered), its fit, its CV RMS, the steps (JSON records) and the settings."""

    names: list[str]
    fit: Fit
    cv_rms_arcsec: float
    steps: list[dict[str, Any]]
    settings: dict[str, Any]


def select_terms(
    data: Data,
    candidates: Sequence[str],
    forced: Sequence[str] = (),
    start: Sequence[str] = (),
    *,
    alpha: float = DEFAULT_ALPHA,
    k: int = DEFAULT_K,
    seed: int = DEFAULT_SEED,
    weak_sigma_arcsec: float = identifiability.WEAK_SIGMA_ARCSEC,
    max_steps: int = 60,
    settle: bool = True,
    pairs: bool = True,
    two_starts: bool = True,
    one_se: bool = True,
    branches: int = DEFAULT_BRANCHES,
) -> Selection:
    """The stepwise search of the module docstring from ``forced`` + ``start`` (the candidates
    the run's model already has); ``forced`` terms are always in the model and never tested.
    Each round drops what no longer earns its place (backward), then adds the best candidate
    that does (forward); it ends when nothing enters."""
    forced = list(dict.fromkeys(forced))
    cands = [c for c in dict.fromkeys(candidates) if c not in forced]
    cands, duplicates = distinct_candidates(data, forced, cands)
    folds = data.folds if data.folds is not None else assign_folds(data.group, k, seed)
    n_tests = n_step_tests(cands, pairs)
    level = alpha / max(n_tests, 1)
    starts = [forced + [c for c in dict.fromkeys(start) if c in cands]]
    if two_starts and set(starts[0]) != set(forced):
        starts.append(list(forced))
    searches: list[_Search] = []

    def one(names: list[str], branching: bool) -> _Search:
        search = _Search(data, forced, level, folds, weak_sigma_arcsec, pairs)
        search.one_se = one_se
        search.branching = branching
        if searches:  # the same fits, CV errors and identifiability answers: share them
            search.cache, search.errors = searches[0].cache, searches[0].errors
            search.problems = searches[0].problems
        _run(search, names, cands, max_steps, settle, starts[0])
        searches.append(search)
        return search

    for names in starts:
        one(names, branches > 0)
    # the searches that deviate from a path at one forward step (the runner-up entering in
    # place of the unit taken), each then stepwise as before: a discrepancy of one
    seen = {frozenset(sr.steps[0]["params"]) for sr in searches}
    alts = []
    for i, sr in enumerate(list(searches)):
        for alt in sr.alternatives:
            if frozenset(alt["names"]) not in seen:
                seen.add(frozenset(alt["names"]))
                alts.append((i, alt))
    offsets = np.cumsum([0] + [len(sr.steps) for sr in searches]).tolist()
    branch_of: dict[int, dict[str, Any]] = {}
    for i, alt in alts[:branches]:
        branch_of[len(searches)] = {
            "search": i + 1,
            "step": int(offsets[i] + alt["step"]),
            "term": alt["term"],
            "in_place_of": alt["in_place_of"],
        }
        one(alt["names"], False)
    search, chosen, summary = _choose(searches)
    for i, b in branch_of.items():
        summary[i]["branch_of"] = b
    settings = {
        "alpha": alpha,
        "level": search.level,
        "k_folds": int(len(np.unique(folds))),
        "seed": seed,
        "n_candidates": len(cands),
        "n_tests": n_tests,
        "n_sightings": data.n,
        "n_stars": int(np.unique(data.group).size),
        "harmonic_pairs": bool(pairs),
        "alias_block": [t for t in ALIAS_BLOCK if t in cands] if settle else [],
        "one_se": bool(one_se),
        "duplicates": duplicates,
        "searches": summary,
        "chosen_search": chosen + 1,
        "branches": int(branches),
    }
    steps = []
    for i, sr in enumerate(searches):
        for st in sr.steps:
            steps.append({**st, "step": len(steps), "search": i + 1})
    cur = search.exact(search.current)
    return Selection(list(search.current), cur[0], cur[1], steps, settings)


def distinct_candidates(
    data: Data, forced: Sequence[str], cands: Sequence[str], tol: float = 1e-9
) -> tuple[list[str], dict[str, str]]:
    """The candidates without those that are the same function on these sightings as a forced
    term or an earlier candidate (Jacobian columns at zero parallel to within ``tol``: HSCE is
    g, cos E in azimuth on the sky; HSSE is b, sin E; HECE is tf, cos E in elevation), and the
    map of each one left out to the term it duplicates. A duplicate is no further test (it
    does not count in M) and cannot enter under another name: of two names of one term the
    earlier (the basic terms, TPOINT's usual names) is kept."""
    names = list(forced) + [c for c in cands if c not in forced]
    if data.n == 0 or not cands:
        return list(cands), {}
    _, J, labels = data.linearize(names, {})
    col = {n: [j for j, lab in enumerate(labels) if lab.split("#")[0] == n] for n in names}
    kept: list[str] = list(forced)
    out, dup = [], {}
    for c in cands:
        twin = None
        if len(col[c]) == 1:
            a = J[:, col[c][0]]
            for e in kept:
                if len(col[e]) != 1:
                    continue
                b = J[:, col[e][0]]
                den = float(np.linalg.norm(a) * np.linalg.norm(b))
                if den > 0 and abs(float(a @ b)) / den > 1.0 - tol:
                    twin = e
                    break
        if twin is None:
            kept.append(c)
            out.append(c)
        else:
            dup[c] = twin
    return out, dup


def _run(
    search: _Search, start: list[str], cands: list[str], max_steps: int, settle: bool, run_model
):
    """One stepwise search from ``start``: rounds of backward, forward, exchange and the alias
    block until none changes the model (``run_model``: the run's own model, whose
    ill-conditioned directions are not new)."""
    search.begin(start, run_model)
    for _ in range(max_steps):
        search.backward()
        if (
            not search.forward(cands)
            and not search.exchange(cands)
            and not (settle and search.settle_aliases(cands))
        ):
            break


def _choose(searches: list[_Search]) -> tuple[_Search, int, list[dict[str, Any]]]:
    """The search whose model is taken, its index, and each search's summary. Of the models
    the searches end at, the one with the lowest CV RMS is the best; the one taken is the
    simplest (fewest terms; of equal size the lower CV RMS to 9 digits, then the earlier
    search) whose CV mean squared residual is within one standard error of the best's (the
    one-standard-error rule, :meth:`_Search.better_by_se`; off: the best)."""
    ends = [(sr.exact(sr.current)[1], len(sr.current), i) for i, sr in enumerate(searches)]
    best = min(ends)[2]
    ok = [e for e in ends if e[2] == best or not searches[0].better_by_se(
        searches[best].current, searches[e[2]].current)]  # fmt: skip
    chosen = min(ok, key=lambda e: (e[1], _tie(e[0]), e[2]))[2]
    summary = []
    for sr in searches:
        f, cv = sr.exact(sr.current)
        summary.append({
            "start": list(sr.steps[0]["params"]), "chosen": list(sr.current),
            "sky_rms_arcsec": f.sky_rms_arcsec, "cross_validated_rms_arcsec": cv,
            "n_steps": len(sr.steps),
        })  # fmt: skip
    return searches[chosen], chosen, summary


class _Search:
    """The state of a stepwise search: the current term set, the exact fits and CV RMS of the
    sets evaluated (cached by set), the sets visited and the steps."""

    def __init__(
        self, data: Data, forced: list[str], level: float, folds, weak: float, pairs: bool = True
    ):
        self.data, self.forced, self.level, self.folds, self.weak = data, forced, level, folds, weak
        self.pairs = pairs
        self.n_res = 2 * data.n
        self.cache: dict[frozenset, tuple[Fit, float]] = {}
        self.errors: dict[frozenset, np.ndarray] = {}
        self.one_se = True
        self.visited: set[frozenset] = set()
        self.steps: list[dict[str, Any]] = []
        self.current: list[str] = []
        self.start_problems: set[str] = set()
        self.problems: dict[frozenset, tuple[set[str], set[str]]] = {}
        self.branching = False
        self.alternatives: list[dict[str, Any]] = []

    def exact(self, names: list[str], x0: dict[str, float] | None = None) -> tuple[Fit, float]:
        """The converged fit and the CV RMS (converged fold fits) of a term set."""
        key = frozenset(names)
        if key not in self.cache:
            f = fit(self.data, names, x0)
            err = cross_validated_errors(self.data, names, self.folds, f.x)
            self.errors[key] = err
            self.cache[key] = (f, math.sqrt(float(np.sum(err)) / max(self.data.n, 1)) / ARCSEC)
        return self.cache[key]

    def better_by_se(self, names: list[str], than: list[str] | None = None) -> bool:
        """Whether the CV mean squared residual of ``names`` is below that of ``than`` (the
        current model) by more than one standard error of the paired difference
        (:func:`cv_difference`): the test of the one-standard-error rule (Breiman et al.
        1984; Hastie, Tibshirani & Friedman 2009, sec. 7.10), which takes the simplest of
        several models unless a larger one predicts better by more than that (the alias
        block's subsets, the searches' ends). Off (``one_se`` False): any drop."""
        than = self.current if than is None else than
        self.exact(names)
        self.exact(than)
        delta, se = cv_difference(
            self.errors[frozenset(names)], self.errors[frozenset(than)], self.data.group
        )
        return delta < (-se if self.one_se else 0.0)

    def begin(self, names: list[str], run_model: list[str] | None = None) -> None:
        self.current = list(names)
        f, cv = self.exact(self.current)
        self.visited.add(frozenset(names))
        self.steps.append(_record(0, "start", None, f, cv, None, None, "kept"))
        self.start_problems = self._problems(self.current if run_model is None else run_model)[1]

    def _x0(self, names: list[str]) -> dict[str, float]:
        x = self.exact(self.current)[0].x
        keep = set(self.data.labels(names))
        return {lab: v for lab, v in x.items() if lab in keep}

    def _test(self, small: list[str], big: list[str]) -> tuple[float, float | None]:
        """The F test of the terms of ``big`` not in ``small`` (exact fits): (p, F)."""
        fs, fb = self.exact(small, self._x0(small))[0], self.exact(big, self._x0(big))[0]
        p_big = fb.J.shape[1]
        dfn = max(p_big - fs.J.shape[1], 1)
        return (
            _p_value(fs.rss, fb.rss, self.n_res, p_big, dfn),
            _f_stat(fs.rss, fb.rss, self.n_res, p_big, dfn),
        )

    def _problems(self, names: list[str]) -> tuple[set[str], set[str]]:
        key = frozenset(names)
        if key not in self.problems:
            f = self.exact(names, self._x0(names))[0]
            self.problems[key] = _problems(f.J, self.data.labels(names), f.rss, f.dof, self.weak)
        return self.problems[key]

    def _new_inseparable(self, names: list[str], than: list[str] | None = None) -> set[str]:
        """The terms of ``names`` the geometry cannot separate that the search may not move to
        (empty: it may): a term the three-way rule does not call determined that is
        determined in the current model, or a term loading an ill-conditioned direction
        (normalized eigenvalue below WEAK_RCOND) that loads none in the current model nor in
        the run's own model, the start (:attr:`start_problems`). A direction the run's model
        already had is not new: the search may return to it (c b g on a fixed mount's 15-85
        deg sky, TPOINT's basic CA NPAE IA: normalized eigenvalue about 6e-4), whatever the
        path (dropping c from the collinear start must not bar it for good)."""
        status, directions = self._problems(names)
        cur_status, cur_dirs = self._problems(self.current if than is None else than)
        return (status - cur_status) | (directions - cur_dirs - self.start_problems)

    def _move(self, action: str, term: str, names: list[str], p, F, replaces=None) -> None:
        self.current = list(names)
        self.visited.add(frozenset(names))
        f, cv = self.exact(names)
        outcome = "kept" if replaces is None else f"kept, in place of {replaces}"
        self.steps.append(_record(len(self.steps), action, term, f, cv, p, F, outcome))

    def forward(self, cands: list[str]) -> bool:
        """One forward step: the candidates ranked by their F test on the model linearized at
        the current fit; each in turn, while that test passes, is fitted exactly and taken
        when its exact test passes, it lowers the CV RMS and the identifiability rule finds
        nothing new inseparable (else the next is tried). False when none enters."""
        rest = [c for c in cands if c not in self.current]
        if not rest:
            return False
        cur_fit, cur_cv = self.exact(self.current)
        lin = _Linear(self.data, self.current + rest, cur_fit.x, self.folds)
        rss_cur, J_cur = lin.rss(self.current)
        units: list[list[str]] = [[t] for t in rest]
        if self.pairs:
            units += harmonic_pairs(rest)
        ranked = []
        for unit in units:
            rss_t, J_t = lin.rss(self.current + unit)
            dfn = max(J_t.shape[1] - J_cur.shape[1], 1)
            p_t = _p_value(rss_cur, rss_t, self.n_res, J_t.shape[1], dfn)
            ranked.append((_tie(p_t), _tie(rss_t), len(ranked), unit))
        ranked.sort(key=lambda q: q[:3])  # equal to 9 digits: the earlier candidate first
        ranked = [(p_t, rss_t, unit) for p_t, rss_t, _, unit in ranked]
        for rank, (p_lin, _, unit) in enumerate(ranked):
            if p_lin >= self.level:
                return False  # the rest are less significant still
            t = " ".join(unit)
            names = self.current + unit
            if frozenset(names) in self.visited:
                continue
            p, F = self._test(self.current, names)
            cv_t = self.exact(names)[1]
            why = None
            if p >= self.level:
                why = "refused: not significant when fitted exactly"
            elif new_bad := self._new_inseparable(names):
                why = "refused: the geometry cannot separate " + " ".join(sorted(new_bad))
            elif not cv_t < cur_cv:
                why = "refused: the cross-validated RMS does not drop"
            if why is not None:
                self.steps.append(_refused(len(self.steps), t, self.exact(names), p, F, why))
                continue
            before = list(self.current)
            self._move("add", t, names, p, F)
            if self.branching:
                self._alternative(ranked[rank + 1 :], cur_cv, before, t)
            return True
        return False

    def _alternative(self, ranked, cur_cv: float, before: list[str], taken: str) -> None:
        """The runner-up of the forward step just made: the next unit of its ranking that
        passes the same three tests (exact F test at the level, a lower CV RMS than the model
        before the step, nothing new inseparable), kept in :attr:`alternatives` with the model
        it makes instead (none recorded as a step of this search). :func:`select_terms` runs a
        search from it (``branches``): the path that deviates from this one at this step."""
        for p_lin, _, unit in ranked:
            if p_lin >= self.level:
                return
            names = before + unit
            if frozenset(names) in self.visited or set(unit) & set(taken.split()):
                continue  # a unit sharing a term with the one taken is no other choice
            p, _F = self._test(before, names)
            if p >= self.level or self._new_inseparable(names, before):
                continue
            if not self.exact(names)[1] < cur_cv:
                continue
            self.alternatives.append({"names": names, "step": len(self.steps) - 1,
                                      "term": " ".join(unit), "in_place_of": taken})  # fmt: skip
            return

    def exchange(self, cands: list[str], tries: int = 5) -> bool:
        """One exchange: a term of the model replaced by a candidate when the model with the
        candidate instead fits better (lower RSS), the candidate is significant in it, its CV
        RMS is lower and the identifiability rule finds nothing new inseparable (two nearly
        alike terms, e.g. c and b, where the backward steps kept the wrong one). The pairs are
        ranked on the linearized model; the best ``tries`` are fitted exactly.

        The candidate's test is at ``level / K``, K the terms of the model that may leave: an
        exchange chooses the best of the M candidates for each of K terms, K M tests where a
        forward step makes M (Bonferroni over what the step tried; at ``level`` a null
        harmonic took a weak true tilt's place in the simulated runs)."""
        rest = [c for c in cands if c not in self.current]
        mine = [u for u in self.current if u not in self.forced]
        if not rest or not mine:
            return False
        cur_fit, cur_cv = self.exact(self.current)
        lin = _Linear(self.data, self.current + rest, cur_fit.x, self.folds)
        rss_cur, _ = lin.rss(self.current)
        pairs = []
        for u in mine:
            for t in rest:
                names = [n for n in self.current if n != u] + [t]
                rss, _ = lin.rss(names)
                if rss < rss_cur and frozenset(names) not in self.visited:
                    pairs.append((rss, u, t, names))
        pairs.sort(key=lambda q: q[0])
        for _, u, t, names in pairs[:tries]:
            f, cv = self.exact(names, self._x0(names))
            if not (f.rss < cur_fit.rss and cv < cur_cv):
                continue
            p, F = self._test([n for n in names if n != t], names)
            if p >= self.level / len(mine):
                continue
            if self._new_inseparable(names):
                continue
            self._move("swap", t, names, p, F, replaces=u)
            return True
        return False

    def settle_aliases(self, cands: list[str]) -> bool:
        """The near aliases of a fixed mount's geometry (:data:`ALIAS_BLOCK`: c and b, sec E
        and tan E; tf and tx beside the index terms), judged together: every subset of those
        of them that are candidates, with the rest of the model, is fitted exactly, and the
        model takes the subset with the lowest CV RMS among those whose every alias term is
        significant in it (the F test of its removal at the level) and with nothing new
        inseparable. One at a time (forward, backward, exchange) the search can keep the wrong
        one of a pair, or one where the evidence is for both. False when the current subset is
        the best."""
        block = [t for t in ALIAS_BLOCK if t in cands and t not in self.forced]
        if len(block) < 2:
            return False
        rest = [n for n in self.current if n not in block]
        have = [n for n in self.current if n in block]
        cur_cv = self.exact(self.current)[1]
        pool = []
        for mask in range(1 << len(block)):
            sub = [t for i, t in enumerate(block) if mask >> i & 1]
            names = rest + sub
            if set(sub) == set(have) or frozenset(names) in self.visited:
                continue
            cv = self.exact(names, self._x0(names))[1]
            if not cv < cur_cv:
                continue
            if any(self._test([n for n in names if n != t], names)[0] >= self.level for t in sub):
                continue
            if self._new_inseparable(names):
                continue
            pool.append((cv, sub, names))
        if not pool:
            return False
        best = self._one_se_choice(pool + [(cur_cv, have, list(self.current))])
        if best[2] == self.current:
            return False
        _, sub, names = best
        added = [t for t in sub if t not in have]
        gone = [t for t in have if t not in sub]
        if added:
            p, F = self._test([n for n in names if n not in added], names)
            self._move("swap", " ".join(added), names, p, F, replaces=" ".join(gone) or None)
            if not gone:
                self.steps[-1]["action"] = "add"
        else:
            p, F = self._test(names, self.current)
            self._move("drop", " ".join(gone), names, p, F)
        return True

    def _one_se_choice(self, pool: list[tuple[float, list[str], list[str]]]):
        """Of ``(cv, subset, names)`` entries, the one-standard-error rule's: the fewest
        subset terms (then the lowest CV RMS) among those whose CV mean squared residual is
        within one standard error of the lowest's; off (``one_se`` False): the lowest."""
        best = min(pool, key=lambda e: e[0])
        if not self.one_se:
            return best
        ok = [e for e in pool if e is best or not self.better_by_se(best[2], e[2])]
        return min(ok, key=lambda e: (len(e[1]), e[0]))

    def backward(self) -> None:
        """Drop, one at a time, each term whose removal is not significant (p >= level) or
        does not raise the CV RMS: the least significant first (the largest p-value; the
        lowest CV RMS without it on a tie)."""
        while True:
            cur_cv = self.exact(self.current)[1]
            drops = []
            for u in (n for n in self.current if n not in self.forced):
                without = [n for n in self.current if n != u]
                if frozenset(without) in self.visited:
                    continue
                p, F = self._test(without, self.current)
                cv_u = self.exact(without)[1]
                if p >= self.level or cv_u <= cur_cv:
                    drops.append((cv_u, p, u, without, F))
            if not drops:
                return
            drops.sort(key=lambda q: (-q[1], q[0]))
            _, p, u, without, F = drops[0]
            self._move("drop", u, without, p, F)


def _tie(v: float) -> float:
    """``v`` to 9 significant digits: two candidates that are the same function (an exact
    alias: ``HSCE`` and ``g``, cos E in azimuth on the sky) fit equally up to round-off, and
    the tie goes to the earlier in the candidate list (the basic terms, TPOINT's names)."""
    return float(f"{v:.9e}")


def _f_stat(rss_small: float, rss_big: float, n: int, p_big: int, dfn: int = 1) -> float | None:
    dfd = n - p_big
    if dfd <= 0 or rss_big <= 0.0:
        return None
    return float(max(rss_small - rss_big, 0.0) / dfn / (rss_big / dfd))


def _record(i, action, term, f: Fit, cv, p, F, outcome) -> dict[str, Any]:
    return {
        "step": i,
        "action": action,
        "term": term,
        "params": list(f.names),
        "sky_rms_arcsec": f.sky_rms_arcsec,
        "cross_validated_rms_arcsec": cv,
        "p_value": p,
        "F": F,
        "outcome": outcome,
    }


def _refused(i, term, exact: tuple[Fit, float], p, F, outcome) -> dict[str, Any]:
    """A refused candidate's step: the numbers of the model with it (not kept)."""
    return _record(i, "add", term, exact[0], exact[1], p, F, outcome)


# --------------------------------------------------------------------------------------------
# What the command line asks
# --------------------------------------------------------------------------------------------
def forced_terms(model_params: Sequence[str], candidates: Sequence[str]) -> list[str]:
    """The forced terms of a search: the run's parameters that are not candidates (the INS
    terms, latency, and any term of ``--params`` left out of the candidate list)."""
    return [n for n in model_params if n not in candidates]


def selection_block(
    sel: Selection, candidates: Sequence[str], forced: Sequence[str], start: Sequence[str]
) -> dict:
    """The JSON's ``term_selection`` object."""
    return {
        "candidates": list(candidates),
        "forced": list(forced),
        "start": list(start),
        "criterion": (
            f"F test of the extra sum of squares at p < alpha/M = {sel.settings['level']:.3g} "
            f"(alpha {sel.settings['alpha']:g}, M = {sel.settings['n_tests']} tests a step: "
            f"{sel.settings['n_candidates']} candidates"
            + (
                f" and {sel.settings['n_tests'] - sel.settings['n_candidates']} sine/cosine pairs"
                if sel.settings["n_tests"] > sel.settings["n_candidates"]
                else ""
            )
            + ") "
            f"and a lower {sel.settings['k_folds']}-fold cross-validated sky RMS (folds by star, "
            f"seed {sel.settings['seed']}); no term the identifiability rule finds inseparable"
            + (
                "; sine/cosine harmonic pairs tried as one candidate"
                if sel.settings.get("harmonic_pairs")
                else ""
            )
            + (
                f"; {' '.join(sel.settings['alias_block'])} judged together"
                if sel.settings.get("alias_block")
                else ""
            )
            + (
                "; searched from the run's model and from the forced terms"
                if len(sel.settings["searches"]) > 1
                else ""
            )
            + (
                f", and from {n_branch} runner{'s' if n_branch > 1 else ''}-up of their "
                "forward steps"
                if (n_branch := sum(1 for e in sel.settings["searches"] if "branch_of" in e))
                else ""
            )
            + ("; one-standard-error rule between sizes" if sel.settings["one_se"] else "")
        ),
        **sel.settings,
        "steps": sel.steps,
        "chosen": list(sel.names),
        "sky_rms_arcsec": sel.fit.sky_rms_arcsec,
        "cross_validated_rms_arcsec": sel.cv_rms_arcsec,
    }


def cross_validation_block(
    data: Data,
    names: Sequence[str],
    x0: dict[str, float] | None,
    k: int = DEFAULT_K,
    seed: int = DEFAULT_SEED,
) -> dict:
    """The JSON's ``cross_validation`` object: the CV sky RMS of the term set beside its
    in-sample sky RMS (the same sightings, the same least squares)."""
    folds = data.folds if data.folds is not None else assign_folds(data.group, k, seed)
    full = fit(data, names, x0)
    return {
        "params": list(names),
        "k_folds": int(len(np.unique(folds))),
        "seed": seed,
        "folds_by": "star",
        "n_sightings": data.n,
        "n_stars": int(np.unique(data.group).size),
        "sky_rms_arcsec": full.sky_rms_arcsec,
        "cross_validated_rms_arcsec": cross_validated_rms(data, names, folds, full.x),
    }


def run_data(
    sessions: Sequence[Session],
    kept: Sequence[np.ndarray],
    ins_model: str,
    fixed: dict[str, float] | None,
    per_session: Sequence[str] = (),
    k: int = DEFAULT_K,
    seed: int = DEFAULT_SEED,
) -> Data:
    """A run's kept sightings as a search's :class:`Data`, the folds assigned on every sighting
    of the run (so that a star has its fold whatever a fit rejected)."""
    group = star_groups(sessions)
    folds = assign_folds(group, k, seed)
    keep = np.concatenate([np.asarray(m, dtype=bool) for m in kept])
    subs = [s.subset(np.asarray(m, dtype=bool)) for s, m in zip(sessions, kept, strict=True)]
    return Data(
        subs, ins_model, dict(fixed or {}), tuple(per_session), group=group[keep], folds=folds[keep]
    )


def search_run(
    data: Data,
    params: Sequence[str],
    candidates: Sequence[str],
    *,
    k: int = DEFAULT_K,
    seed: int = DEFAULT_SEED,
    weak_sigma_arcsec: float = identifiability.WEAK_SIGMA_ARCSEC,
    alpha: float = DEFAULT_ALPHA,
    settle: bool = True,
    pairs: bool = True,
    two_starts: bool = True,
    one_se: bool = True,
    branches: int = DEFAULT_BRANCHES,
) -> tuple[list[str], dict[str, Any]]:
    """``--select-terms`` on a run: the run's parameters that are candidates are the start, the
    others forced; a term the run holds at a value (a ``--model`` file's ``=`` term) is no
    candidate. Returns the chosen names and the ``term_selection`` object."""
    candidates = [c for c in candidates if c not in data.fixed]  # a held term stays held
    forced = [n for n in params if n not in candidates]
    start = [n for n in params if n in candidates]
    sel = select_terms(
        data,
        candidates,
        forced,
        start,
        alpha=alpha,
        k=k,
        seed=seed,
        weak_sigma_arcsec=weak_sigma_arcsec,
        settle=settle,
        pairs=pairs,
        two_starts=two_starts,
        one_se=one_se,
        branches=branches,
    )
    return sel.names, selection_block(sel, candidates, forced, start)


def fixed_mount_session(
    rng: np.random.Generator,
    n_stars: int,
    true_arcsec: dict[str, float],
    noise_arcsec: float = 1.0,
    el_deg: tuple[float, float] = (15.0, 85.0),
) -> Session:
    """A simulated fixed-mount run (an INDAT-like session: no INS attitude, one sighting per
    star): star directions uniform in azimuth and in sin(elevation) over ``el_deg``, the
    readings of :func:`inscal_fg.frames.predict_reading` with the terms ``true_arcsec``, plus
    Gaussian noise of ``noise_arcsec`` on the sky in each component."""
    from ..model.frames import predict_reading

    az = rng.uniform(0.0, 2 * np.pi, n_stars)
    lo, hi = np.sin(np.radians(el_deg[0])), np.sin(np.radians(el_deg[1]))
    el = np.arcsin(rng.uniform(lo, hi, n_stars))
    zero = np.zeros(n_stars)
    names = tuple(true_arcsec)
    model = Model("euler", names)
    x = np.array([true_arcsec[n] for n in names]) * ARCSEC
    paz, pel, _ = predict_reading(az, el, zero, zero, zero, x, model, None, False)
    noise = rng.normal(0.0, noise_arcsec * ARCSEC, (n_stars, 2))
    theo_el = pel + noise[:, 1]
    theo_az = np.mod(paz + noise[:, 0] / np.cos(el), 2 * np.pi)
    return Session(
        path=None,
        row=np.arange(1, n_stars + 1),
        t_s=np.arange(n_stars, dtype=float),
        theo_az=theo_az,
        theo_el=theo_el,
        roll=zero,
        pitch=zero.copy(),
        heading=zero.copy(),
        ref_az=az,
        ref_el=el,
        source_format="tpoint",
    )


def format_lines(obj: dict[str, Any]) -> str:
    """The table's lines of ``term_selection`` and ``cross_validation`` (when present)."""
    lines = []
    ts = obj.get("term_selection")
    if ts:
        lines.append("")
        lines.append(f"term selection ({ts['n_candidates']} candidates; {ts['criterion']}):")
        lines.append(
            f"  {'step':>4} {'':6} {'term':<10} {'sky RMS':>8} {'CV RMS':>8} {'p':>9}  outcome"
        )
        searches = ts.get("searches") or []
        shown = None
        for s in ts["steps"]:
            if len(searches) > 1 and s.get("search") != shown:
                shown = s.get("search")
                start = searches[shown - 1]["start"]
                b = searches[shown - 1].get("branch_of")
                if b:
                    lines.append(
                        f"  search {shown}, search {b['search']} with {b['term']} in place of "
                        f"{b['in_place_of']} at step {b['step']} ({' '.join(start)}):"
                    )
                else:
                    lines.append(
                        f"  search {shown}, from "
                        + ("the forced terms" if shown > 1 else "the run's model")
                        + f" ({' '.join(start) or 'none'}):"
                    )
            sky = "" if s["sky_rms_arcsec"] is None else f"{s['sky_rms_arcsec']:.3f}"
            cv = (
                ""
                if s["cross_validated_rms_arcsec"] is None
                else (f"{s['cross_validated_rms_arcsec']:.3f}")
            )
            p = "" if s["p_value"] is None else f"{s['p_value']:.2e}"
            lines.append(
                f"  {s['step']:>4} {s['action']:<6} {s['term'] or '-':<10} {sky:>8} "
                f"{cv:>8} {p:>9}  {s['outcome']}"
            )
        which = f" (search {ts['chosen_search']})" if len(searches) > 1 else ""
        lines.append(f"  chosen{which}: {' '.join(ts['chosen']) or '(none)'}")
        lines.append(
            f"  sky RMS {ts['sky_rms_arcsec']:.3f} arcsec in sample, "
            f"{ts['cross_validated_rms_arcsec']:.3f} cross-validated "
            f"({ts['k_folds']} folds by star)"
        )
    cv = obj.get("cross_validation")
    if cv:
        lines.append("")
        lines.append(
            f"cross-validation ({cv['k_folds']} folds by star, seed {cv['seed']}, "
            f"{cv['n_stars']} stars): sky RMS {cv['sky_rms_arcsec']:.3f} arcsec in sample, "
            f"{cv['cross_validated_rms_arcsec']:.3f} cross-validated"
        )
    return "\n".join(lines) + ("\n" if lines else "")


__all__ = [
    "DEFAULT_ALPHA",
    "DEFAULT_CANDIDATES",
    "DEFAULT_K",
    "DEFAULT_SEED",
    "FAMILIES",
    "Data",
    "Fit",
    "Selection",
    "assign_folds",
    "cross_validated_errors",
    "cross_validated_rms",
    "cross_validation_block",
    "cv_difference",
    "distinct_candidates",
    "fit",
    "format_lines",
    "harmonic_pairs",
    "n_step_tests",
    "parse_candidates",
    "select_terms",
    "selection_block",
    "star_groups",
]
