"""Structure on the sky: the model check of a fixed mount (issue 24).

A fixed mount (a telescope or a theodolite on the ground: a TPOINT INDAT run, no INS columns)
has no attitude, and an INDAT run without time stamps has no times: its ``t_s`` is the
observation's index. The checks that look for structure in time (the whiteness check's lag-1
and random-walk tests, the INS time delay, the pass offsets, whose passes are cut at time gaps)
then test nothing real, and their random-walk advice cannot be followed (a walk over indices
needs more unknowns than an INDAT run has sightings). Such a session's structure check looks at
the sky instead: **``sky_structure``**.

**The test.** For each candidate term of TPOINT's harmonic grammar (:mod:`inscal_fg.terms`)
in the low harmonics -- the result ``S`` (an azimuth shift on the sky, dA cos E) or ``E``
(elevation), times the sine or cosine of k A or k E, k = 1, 2, 3: ``HSSA``, ``HSCA2``,
``HESE3``, ... 24 terms, the sin/cos(k A), sin/cos(k E) regressors of each residual component
-- that the model does not already have, its column (the term's first-order effect on the two
sky residuals, whitened like the residuals) is made orthogonal to the fit's whitened Jacobian,
and the residuals are regressed on it: the reduction of the residual sum of squares ``R``
gives ``F = R / ((S - R) / (dof - 1))`` (``S`` the sum of squared normalized residuals, ``dof
= 2N - k``), F(1, dof - 1) under a right model. A candidate whose column is all but a
combination of the model's (less than :data:`MIN_NEW_FRACTION` of its length left after the
projection: e.g. ``HECE`` is ``TF``) is not tested and is listed as such. The level is the
checks' family level :data:`inscal_fg.checks.ALPHA` (0.5 %) with a Bonferroni correction over
the candidates tested (each at ALPHA / m). The test is forward: the most significant candidate
is taken into the design and the rest are tested again (at the same ALPHA / m), so one
missing term does not bring its correlated neighbours into the advice; at most
:data:`MAX_TERMS` are named.

The advice names the terms to add in TPOINT's names (``--params`` accepts them, or a
``--model`` file); the term table (``python -m inscal_fg.compare --list-terms``) says what each
is. Measured false alarms: docs/stars_and_tpoint.md, "Fixed mounts" (100 simulated sessions
whose model is right).
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from ..inputs.session import Session
from ..model.terms import Angles, lookup
from . import checks as ck

NAME = "sky_structure"
"""The check's name (the JSON's ``checks.items.sky_structure``; fixed mounts only)."""
HARMONICS: tuple[int, ...] = (1, 2, 3)
"""The multipliers k of the candidate harmonics."""
MIN_NEW_FRACTION: float = 0.1
"""A candidate column keeps less than this share of its (whitened) length after the fitted
terms are projected out (R^2 above 0.99): it duplicates the model, it is not tested."""
MAX_TERMS: int = 5
"""At most this many terms are named by the forward test."""
NOT_IN_TIME = (
    "the session's times are observation indices (a TPOINT INDAT run without time stamps): "
    "no test in time; the sky_structure check looks at the sky instead"
)
IN_TIME = ("whiteness", "passes")
"""The checks that test structure in time (the INS delay rides in whiteness)."""


def candidates() -> list[str]:
    """The 24 candidate names: ``H`` + result (S, E) + S/C + coordinate (A, E) + k."""
    out = []
    for result in "SE":
        for coord in "AE":
            for func in "SC":
                for k in HARMONICS:
                    out.append(f"H{result}{func}{coord}{'' if k == 1 else k}")
    return out


def _base(label: str) -> str:
    """A joint run's label (``g#2``, ``tilt_bow@T1``) as its term name."""
    return re.split(r"[#@/:]", str(label))[0]


def fdist_sf(f: float, d1: float, d2: float) -> float:
    """P(F(d1, d2) > f) (scipy's incomplete beta, imported here: only fixed mounts need it)."""
    from scipy.special import fdtrc

    return float(fdtrc(d1, d2, max(f, 0.0)))


def _f_critical(alpha: float, d2: float) -> float:
    """The F(1, d2) quantile exceeded with probability ``alpha``."""
    from scipy.special import fdtri

    return float(fdtri(1.0, d2, 1.0 - alpha))


def sky_columns(session: Session, idx: np.ndarray, w: np.ndarray, names: list[str]) -> np.ndarray:
    """(n, 2, m): each term's first-order change of the sky residuals (azimuth times cos E,
    elevation) at the sightings ``idx``, divided by their whitening sigmas ``w`` (n, 2)."""
    az = np.asarray(session.theo_az)[idx]
    el = np.asarray(session.theo_el)[idx]
    t = Angles(az, el)
    out = np.zeros((idx.size, 2, len(names)))
    for j, name in enumerate(names):
        fa, fe = lookup(name).basis(t)
        out[:, 0, j] = np.broadcast_to(fa, az.shape) * t.cos_e
        out[:, 1, j] = np.broadcast_to(fe, az.shape)
    return out / w[..., None]


def check_sky(session: Session, fr: ck.FitResiduals, params: list[str] | tuple) -> ck.Check:
    """The ``sky_structure`` check of a constant fit's residuals (module docstring)."""
    if fr.A is None:
        return ck.Check(NAME, "not_applicable", message="a time-varying fit: no sky test")
    have = {_base(p) for p in params}
    names = [nm for nm in candidates() if nm not in have and lookup(nm).name not in have]
    n = fr.z.shape[0]
    k = fr.A.shape[2]
    A = fr.A.reshape(-1, k)
    z = fr.z.reshape(-1)
    if A.size:  # an orthonormal basis of the fitted terms' columns (their rank: the gauge)
        U, sv, _ = np.linalg.svd(A, full_matrices=False)
        Q = U[:, : int(np.sum(sv > 1e-10 * sv[0]))] if sv.size and sv[0] > 0 else U[:, :0]
    else:
        Q = np.zeros((z.size, 0))
    dof = 2 * n - Q.shape[1]
    if dof < 3:
        return ck.Check(NAME, "not_applicable", message="too few sightings for a sky test")
    C = sky_columns(session, fr.idx, fr.sky_sigma * fr.s0, names).reshape(-1, len(names))
    Cp = C - Q @ (Q.T @ C)
    zp = z - Q @ (Q.T @ z)
    length = np.linalg.norm(C, axis=0)
    keep = np.linalg.norm(Cp, axis=0) > MIN_NEW_FRACTION * np.maximum(length, 1e-300)
    tested = [nm for nm, ok in zip(names, keep, strict=True) if ok]
    duplicates = [nm for nm, ok in zip(names, keep, strict=True) if not ok]
    m = len(tested)
    if m == 0:
        return ck.Check(NAME, "not_applicable", message="no harmonic term left to test")
    Cp = Cp[:, keep]
    scale = length[keep] ** 2
    level = ck.ALPHA / m
    chosen: list[int] = []
    first: dict[str, float] = {}
    steps: list[dict[str, Any]] = []
    for _round in range(MAX_TERMS):
        d2 = dof - len(chosen) - 1
        if d2 < 1:
            break
        S = float(zp @ zp)
        norms = np.einsum("ij,ij->j", Cp, Cp)
        ok = norms > 1e-12 * np.maximum(scale, 1e-300)
        ok[chosen] = False
        red = np.where(ok, (Cp.T @ zp) ** 2 / np.where(ok, norms, 1.0), 0.0)
        F = red / np.maximum((S - red) / d2, 1e-300)
        if not first:
            first = {nm: float(f) for nm, f in zip(tested, F, strict=True)}
        j = int(np.argmax(F))
        p = fdist_sf(float(F[j]), 1.0, float(d2))
        if p >= level:
            break
        chosen.append(j)
        steps.append({"term": tested[j], "F": float(F[j]), "p": p, "dof": [1, int(d2)]})
        u = Cp[:, j] / math.sqrt(float(norms[j]))  # take it into the design, test the rest
        zp = zp - u * float(u @ zp)
        Cp = Cp - np.outer(u, u @ Cp)
    terms_found = [tested[j] for j in chosen]
    worst = max(first, key=first.get)
    crit = _f_critical(level, float(dof - 1))
    stat = {"max_F": first[worst], "max_term": worst, "tested": m, "dof": [1, int(dof - 1)]}
    thr = {"F_max": crit, "family_alpha": ck.ALPHA, "per_test_alpha": level}
    details = {
        "terms": terms_found,
        "steps": steps,
        "F": first,
        "not_tested": duplicates,
        "candidates": "H{S,E}{S,C}{A,E}k, k = 1-3",
    }
    if terms_found:
        listed = ", ".join(terms_found)
        return ck.Check(
            NAME,
            "failed",
            stat,
            thr,
            f"the residuals follow the sky: {listed} (F {steps[0]['F']:.1f}, critical "
            f"{crit:.1f} at {ck.ALPHA:g} over {m} terms)",
            f"add {listed} to the model (--params ...,{','.join(terms_found)}, or a --model "
            "file; --list-terms says what each is), or look for a bad star (--list-stars)",
            details,
        )
    return ck.Check(
        NAME,
        "passed",
        stat,
        thr,
        f"no structure on the sky (largest F {first[worst]:.1f} for {worst}, critical "
        f"{crit:.1f}; {m} harmonic terms tested)",
        None,
        details,
    )


FIXED_INS = ck.Check(
    "ins_model", "not_applicable", message="a fixed mount: no attitude model to choose"
)
"""The attitude-model check of a fixed mount (its message names no INS)."""


def not_in_time(name: str) -> ck.Check:
    """A time-based check of a session whose times are indices: not applicable."""
    return ck.Check(name, "not_applicable", message=NOT_IN_TIME)


def fixed_ins(check: ck.Check, mount: str) -> ck.Check:
    """The attitude-model check of a fixed mount (``mount``) when it is not applicable: its
    message names no INS (:data:`FIXED_INS`); any other check as it is."""
    if mount == "fixed" and check.name == "ins_model" and check.status == "not_applicable":
        return ck.Check("ins_model", "not_applicable", message=FIXED_INS.message)
    return check
