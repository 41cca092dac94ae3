"""The theodolite's reading terms: one table, and everything else generated from it.

Each term is declared once (:data:`TERMS`): its name, the reading it corrects, its basis
function of the instrument-frame azimuth and elevation and that function's derivative, its
TPOINT name and sign, and a one-line meaning. The forward model and its Jacobian
(:func:`inscal_fg.frames.predict_reading`), its inverse, the TPOINT mapping
(:func:`tpoint_sign`, :mod:`inscal_fg.tpoint`), the table in ``docs/terms.md`` and the CLI's
``--list-terms`` are all generated from the table; a name that is neither in the table nor a
harmonic term of TPOINT's grammar is an error.

**Convention of a basis.** A term with coefficient ``x`` changes the theodolite reading by
``x * basis(A, E)``::

    A_read = A_T + sum_j x_j fA_j(A_T, E_T)        E_read = E_T + sum_j x_j fE_j(A_T, E_T)

where ``(A_T, E_T)`` is the star's direction in the instrument frame (after the exact tilt
rotation), the azimuth ``A`` measured from North (a deck theodolite: from the bow) toward East
(starboard). ``tilt_bow`` and ``tilt_stbd`` are in the table too, with their first-order basis,
but the forward model applies them as the exact rotation (``exact=True``).

**TPOINT's convention** (P. T. Wallace, TPOINT / TCSpk routines ``tptPterms.c``,
``tptPtermg.c``, ``tptPtappl.c``, 2000): internally azimuth is zero due **south**, 90 deg due
east (``A' = 180 deg - A``), and a term's coefficient ``c`` is defined by
``observed (star) = raw (encoder) + c * (pA, pE)``. For an azimuth read north-based (TPOINT's
external convention) that gives ``fA(A) = pA(180 deg - A)`` and ``fE(A) = -pE(180 deg - A)``;
the table's ``tpoint_sign`` is then ``value = sign * TPOINT coefficient`` (``g = IA``,
``h = -IE``, ...). Terms that exist only in TPOINT keep TPOINT's name and sign (+1).

**Harmonic terms** (``tptPtermg.c``): ``H`` + a result letter + one or two factors; a factor is
``S`` or ``C`` (sine, cosine), a coordinate ``A`` (TPOINT's south-based azimuth), ``E``
(elevation) or ``Z`` (zenith distance 90 deg - E), and an optional multiplier (2-999, digits);
two factors multiply. Result letters: ``A`` dA = f; ``S`` dA cos E = f (a shift on the sky);
``E`` dE = f; ``Z`` dZ = f, i.e. dE = -f. Examples: ``HASA2`` dA' = c sin 2A', ``HECE3``
dE = c cos 3E, ``HSCA5CE8`` dA' cos E = c cos 5A' cos 8E. The names are TPOINT's own
(``tptPtermg`` reads at most 8 characters: one factor with a 1-3 digit multiplier, or two
factors whose multipliers have 2 digits between them); :func:`lookup` parses them and
:func:`harmonic_name` writes them back.

Everything here is radians; a basis is dimensionless (a coefficient in radians gives a reading
change in radians).
"""

from __future__ import annotations

import functools
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "Angles",
    "Term",
    "TERMS",
    "TILT_TERMS",
    "BASIC_TERMS",
    "HarmonicSpec",
    "lookup",
    "is_term",
    "harmonic_spec",
    "harmonic_name",
    "tpoint_sign",
    "from_tpoint",
    "to_tpoint",
    "markdown_table",
    "term_list_text",
]


# --------------------------------------------------------------------------------------------
# The instrument-frame direction and its trigonometric functions, each computed once
# --------------------------------------------------------------------------------------------
class Angles:
    """Instrument-frame azimuth ``az`` (from North / the bow) and elevation ``el`` (rad) of N
    sightings; the trigonometric functions a basis needs are computed on first use and kept.
    ``sin_e``/``cos_e`` may be passed in when the caller has them."""

    def __init__(
        self,
        az: np.ndarray | float,
        el: np.ndarray | float,
        sin_e: np.ndarray | None = None,
        cos_e: np.ndarray | None = None,
    ) -> None:
        self.az = az
        self.el = el
        self._cache: dict[str, np.ndarray] = {}
        if sin_e is not None:
            self._cache["sin_e"] = sin_e
        if cos_e is not None:
            self._cache["cos_e"] = cos_e

    def _get(self, key: str, make: Callable[[], np.ndarray]) -> np.ndarray:
        v = self._cache.get(key)
        if v is None:
            v = self._cache[key] = make()
        return v

    @property
    def sin_e(self) -> np.ndarray:
        return self._get("sin_e", lambda: np.sin(self.el))

    @property
    def cos_e(self) -> np.ndarray:
        return self._get("cos_e", lambda: np.cos(self.el))

    @property
    def sec_e(self) -> np.ndarray:
        return self._get("sec_e", lambda: 1.0 / self.cos_e)

    @property
    def tan_e(self) -> np.ndarray:
        return self._get("tan_e", lambda: self.sin_e * self.sec_e)

    @property
    def cot_e(self) -> np.ndarray:
        return self._get("cot_e", lambda: 1.0 / self.tan_e)

    @property
    def sin_a(self) -> np.ndarray:
        return self._get("sin_a", lambda: np.sin(self.az))

    @property
    def cos_a(self) -> np.ndarray:
        return self._get("cos_a", lambda: np.cos(self.az))

    @property
    def sin_amine(self) -> np.ndarray:
        """sin(A - E), for TPOINT's coude terms."""
        return self._get("sin_amine", lambda: np.sin(self.az - self.el))

    @property
    def cos_amine(self) -> np.ndarray:
        return self._get("cos_amine", lambda: np.cos(self.az - self.el))


Basis = Callable[[Angles], tuple]
"""``basis(t) -> (fA, fE)``; a component that is identically zero is the float ``0.0``."""
Derivative = Callable[[Angles], tuple]
"""``derivative(t) -> (dfA/dA, dfA/dE, dfE/dA, dfE/dE)``, zeros as ``0.0``."""


@dataclass(frozen=True)
class Term:
    """One reading term (see the module docstring for the convention of ``basis``)."""

    name: str
    reads: str  # "az", "el" or "az el": the reading(s) it changes
    basis: Basis
    derivative: Derivative
    tpoint: str | None  # TPOINT's name (None: TPOINT has no such term)
    tpoint_sign: float  # value = tpoint_sign * TPOINT coefficient, azimuth read north-based
    meaning: str
    formula: str  # the reading model, as text (docs, --list-terms)
    tpoint_formula: str = ""  # TPOINT's own definition (south-based A', observed = raw + corr.)
    exact: bool = False  # applied by the exact tilt rotation, the basis is its first order
    aliases: tuple[str, ...] = ()  # further TPOINT names read as this term
    harmonic: bool = field(default=False, compare=False)


_Z = 0.0


def _const_az(t: Angles) -> tuple:
    return 1.0, _Z


def _const_el(t: Angles) -> tuple:
    return _Z, 1.0


def _zero_derivative(t: Angles) -> tuple:
    return _Z, _Z, _Z, _Z


TILT_TERMS: tuple[Term, ...] = (
    Term(
        "tilt_bow",
        "az el",
        lambda t: (t.sin_a * t.tan_e, t.cos_a),
        lambda t: (t.cos_a * t.tan_e, t.sin_a * t.sec_e**2, -t.sin_a, _Z),
        "AN",
        1.0,
        "vertical axis leaning toward the bow (north): I cos A_c, exact rotation",
        "u_B = Exp((tilt_stbd, -tilt_bow, 0)) u_T; first order A += tilt_bow sin A tan E, "
        "E += tilt_bow cos A",
        "dA' = +AN sin A' tan E, dE = +AN cos A'",
        exact=True,
    ),
    Term(
        "tilt_stbd",
        "az el",
        lambda t: (-t.cos_a * t.tan_e, t.sin_a),
        lambda t: (t.sin_a * t.tan_e, -t.cos_a * t.sec_e**2, t.cos_a, _Z),
        "AW",
        -1.0,
        "vertical axis leaning toward starboard (east): I sin A_c, exact rotation",
        "first order A -= tilt_stbd cos A tan E, E += tilt_stbd sin A",
        "dA' = -AW cos A' tan E, dE = +AW sin A'",
        exact=True,
    ),
)

BASIC_TERMS: tuple[Term, ...] = (
    Term(
        "g",
        "az",
        _const_az,
        _zero_derivative,
        "IA",
        1.0,
        "azimuth zero (index) error",
        "A_read += g",
        "dA' = +IA",
    ),
    Term(
        "c",
        "az",
        lambda t: (t.sec_e, _Z),
        lambda t: (_Z, t.sec_e * t.tan_e, _Z, _Z),
        "CA",
        1.0,
        "collimation: line of sight not perpendicular to the horizontal axis",
        "A_read += c sec E",
        "dA' = +CA sec E",
    ),
    Term(
        "b",
        "az",
        lambda t: (t.tan_e, _Z),
        lambda t: (_Z, t.sec_e * t.sec_e, _Z, _Z),
        "NPAE",
        1.0,
        "horizontal axis not perpendicular to the vertical axis",
        "A_read += b tan E",
        "dA' = +NPAE tan E",
    ),
    Term(
        "h",
        "el",
        _const_el,
        _zero_derivative,
        "IE",
        -1.0,
        "elevation zero (index) error",
        "E_read += h",
        "dE = +IE",
    ),
    Term(
        "tf",
        "el",
        lambda t: (_Z, t.cos_e),
        lambda t: (_Z, _Z, _Z, -t.sin_e),
        "TF",
        1.0,
        "tube flexure, sagging as cos E",
        "E_read += tf cos E",
        "dE = -TF cos E",
    ),
    Term(
        "tx",
        "el",
        lambda t: (_Z, t.cot_e),
        lambda t: (_Z, _Z, _Z, -1.0 / (t.sin_e * t.sin_e)),
        "TX",
        1.0,
        "tube flexure as cot E (avoid at low elevation)",
        "E_read += tx cot E",
        "dE = -TX cot E",
        aliases=("TX10",),
    ),
)

# TPOINT's further fixed altazimuth terms (tptPterms.c), in the project's convention: with
# A' = 180 deg - A, sin A' = sin A and cos A' = -cos A; A' + E = 180 deg - (A - E).
TPOINT_FIXED_TERMS: tuple[Term, ...] = (
    Term(
        "NRX",
        "az el",
        lambda t: (1.0, t.sin_e),
        lambda t: (_Z, _Z, _Z, t.cos_e),
        "NRX",
        1.0,
        "Nasmyth rotator displacement, vertical",
        "A_read += NRX, E_read += NRX sin E",
        "dA' = +NRX, dE = -NRX sin E",
    ),
    Term(
        "NRY",
        "az el",
        lambda t: (t.tan_e, -t.cos_e),
        lambda t: (_Z, t.sec_e * t.sec_e, _Z, t.sin_e),
        "NRY",
        1.0,
        "Nasmyth rotator displacement, horizontal",
        "A_read += NRY tan E, E_read -= NRY cos E",
        "dA' = +NRY tan E, dE = +NRY cos E",
    ),
    Term(
        "ACES",
        "az",
        lambda t: (t.sin_a, _Z),
        lambda t: (t.cos_a, _Z, _Z, _Z),
        "ACES",
        1.0,
        "azimuth circle centring error, sine component",
        "A_read += ACES sin A",
        "dA' = +ACES sin A'",
    ),
    Term(
        "ACEC",
        "az",
        lambda t: (-t.cos_a, _Z),
        lambda t: (t.sin_a, _Z, _Z, _Z),
        "ACEC",
        1.0,
        "azimuth circle centring error, cosine component",
        "A_read -= ACEC cos A",
        "dA' = +ACEC cos A'",
    ),
    Term(
        "ECES",
        "el",
        lambda t: (_Z, -t.sin_e),
        lambda t: (_Z, _Z, _Z, -t.cos_e),
        "ECES",
        1.0,
        "elevation circle centring error, sine component",
        "E_read -= ECES sin E",
        "dE = +ECES sin E",
    ),
    Term(
        "ECEC",
        "el",
        lambda t: (_Z, -t.cos_e),
        lambda t: (_Z, _Z, _Z, t.sin_e),
        "ECEC",
        1.0,
        "elevation circle centring error, cosine component",
        "E_read -= ECEC cos E",
        "dE = +ECEC cos E",
    ),
    Term(
        "CRX",
        "az el",
        lambda t: (-t.cos_amine * t.sec_e, t.sin_amine),
        lambda t: (
            t.sin_amine * t.sec_e,
            -(t.sin_amine + t.cos_amine * t.tan_e) * t.sec_e,
            t.cos_amine,
            -t.cos_amine,
        ),
        "CRX",
        1.0,
        "altazimuth coude displacement, north-south",
        "A_read -= CRX cos(A - E) sec E, E_read += CRX sin(A - E)",
        "dA' = +CRX cos(A' + E) sec E, dE = -CRX sin(A' + E)",
    ),
    Term(
        "CRY",
        "az el",
        lambda t: (t.sin_amine * t.sec_e, t.cos_amine),
        lambda t: (
            t.cos_amine * t.sec_e,
            (-t.cos_amine + t.sin_amine * t.tan_e) * t.sec_e,
            -t.sin_amine,
            t.sin_amine,
        ),
        "CRY",
        1.0,
        "altazimuth coude displacement, east-west",
        "A_read += CRY sin(A - E) sec E, E_read += CRY cos(A - E)",
        "dA' = +CRY sin(A' + E) sec E, dE = +CRY cos(A' + E)",
    ),
)

TERMS: dict[str, Term] = {t.name: t for t in TILT_TERMS + BASIC_TERMS + TPOINT_FIXED_TERMS}
"""Every declared term by name (harmonic terms are generated by :func:`lookup`)."""

READING_TERM_NAMES: tuple[str, ...] = tuple(t.name for t in TERMS.values() if not t.exact)
"""The declared reading terms (not the tilt), in table order."""


# --------------------------------------------------------------------------------------------
# The harmonic grammar
# --------------------------------------------------------------------------------------------
_RESULTS = {
    "A": "azimuth",
    "S": "azimuth shift on the sky",
    "E": "elevation",
    "Z": "zenith distance",
}
_COORDS = {"A": "A'", "E": "E", "Z": "Z"}
_FACTOR = re.compile(r"([SC])([A-Z])(\d*)")
_NOT_ALTAZ_RESULTS = "HXDULPNWV"
_NOT_ALTAZ_COORDS = {"H": "hour angle", "D": "declination", "Q": "parallactic angle"}


@dataclass(frozen=True)
class HarmonicSpec:
    """A harmonic term: result letter and factors ``((func, coord, multiplier), ...)``."""

    result: str
    factors: tuple[tuple[str, str, int], ...]


def harmonic_name(spec: HarmonicSpec) -> str:
    """The canonical TPOINT name of a harmonic term (multiplier 1 not written)."""
    parts = ["H", spec.result]
    for func, coord, mult in spec.factors:
        parts.append(func + coord + ("" if mult == 1 else str(mult)))
    return "".join(parts)


def harmonic_spec(name: str) -> HarmonicSpec:
    """Parse a harmonic term name (TPOINT's grammar, alt-az coordinates only).

    Raises ``ValueError`` saying what is wrong with the name."""
    if len(name) < 4 or name[0] != "H":
        raise ValueError(f"{name!r} is not a harmonic term (H + result + factors, e.g. HASA2)")
    result = name[1]
    if result not in _RESULTS:
        what = (
            "an equatorial or rotator result letter"
            if result in _NOT_ALTAZ_RESULTS
            else "not a result letter"
        )
        raise ValueError(
            f"harmonic term {name!r}: {result!r} is {what}; alt-az harmonic terms take A "
            "(azimuth), S (azimuth shift on the sky), E (elevation) or Z (zenith distance)"
        )
    rest = name[2:]
    factors = []
    pos = 0
    while pos < len(rest):
        m = _FACTOR.match(rest, pos)
        if m is None:
            raise ValueError(
                f"harmonic term {name!r}: cannot read a factor at {rest[pos:]!r}; a factor is S or "
                "C, a coordinate A, E or Z, and an optional multiplier (e.g. SA2, CE)"
            )
        func, coord, digits = m.groups()
        if coord in _NOT_ALTAZ_COORDS:
            raise ValueError(
                f"harmonic term {name!r}: coordinate {coord} ({_NOT_ALTAZ_COORDS[coord]}) belongs "
                "to equatorial mounts; this tool models alt-az instruments (A, E, Z)"
            )
        if coord not in _COORDS:
            raise ValueError(f"harmonic term {name!r}: {coord!r} is not a coordinate (A, E, Z)")
        if digits.startswith("0"):
            raise ValueError(f"harmonic term {name!r}: multiplier {digits!r} (write 2-999)")
        if digits == "1":
            canon = name[: 2 + pos] + func + coord + rest[m.end() :]
            raise ValueError(f"harmonic term {name!r}: write {canon} (multiplier 1 is implied)")
        factors.append((func, coord, int(digits) if digits else 1))
        pos = m.end()
    if not 1 <= len(factors) <= 2:
        raise ValueError(f"harmonic term {name!r}: give one or two factors")
    digits = [len(str(f[2])) if f[2] != 1 else 0 for f in factors]
    if len(factors) == 2 and (sum(digits) > 2 or len(name) > 8):
        raise ValueError(
            f"harmonic term {name!r}: TPOINT's two-factor names have at most 8 characters and "
            "2 multiplier digits in all (e.g. HSCA5CE8, HECE12SA)"
        )
    if len(factors) == 1 and digits[0] > 3:
        raise ValueError(f"harmonic term {name!r}: a multiplier has at most 3 digits")
    return HarmonicSpec(result, tuple(factors))


def _harmonic_term(name: str, spec: HarmonicSpec) -> Term:
    """The Term of a parsed harmonic name, in the project's convention (module docstring):
    TPOINT's A' = pi - A, so d(A')/dA = -1; Z = pi/2 - E."""
    factors = spec.factors

    def args(t: Angles) -> list[tuple[str, np.ndarray, float, float]]:
        out = []
        for func, coord, k in factors:
            if coord == "A":
                w, dwa, dwe = k * (np.pi - t.az), -float(k), 0.0
            elif coord == "E":
                w, dwa, dwe = k * t.el, 0.0, float(k)
            else:  # Z = 90 deg - E
                w, dwa, dwe = k * (0.5 * np.pi - t.el), 0.0, -float(k)
            out.append((func, w, dwa, dwe))
        return out

    def value_and_gradient(t: Angles) -> tuple:
        f, fa, fe = 1.0, 0.0, 0.0
        for func, w, dwa, dwe in args(t):
            s, c = np.sin(w), np.cos(w)
            v, dv = (s, c) if func == "S" else (c, -s)
            # product rule: (f v)' = f' v + f v'
            fa, fe = fa * v + f * dv * dwa, fe * v + f * dv * dwe
            f = f * v
        return f, fa, fe

    result = spec.result

    def basis(t: Angles) -> tuple:
        f, _, _ = value_and_gradient(t)
        if result == "A":
            return f, _Z  # dA' = f  ->  dA_read = +f
        if result == "S":
            return f * t.sec_e, _Z  # dA' cos E = f
        if result == "E":
            return _Z, -f  # dE = f  ->  dE_read = -f
        return _Z, f  # Z: dE = -f  ->  dE_read = +f

    def derivative(t: Angles) -> tuple:
        f, fa, fe = value_and_gradient(t)
        if result == "A":
            return fa, fe, _Z, _Z
        if result == "S":
            return fa * t.sec_e, (fe + f * t.tan_e) * t.sec_e, _Z, _Z
        if result == "E":
            return _Z, _Z, -fa, -fe
        return _Z, _Z, fa, fe

    def text(func: str, coord: str, k: int) -> str:
        trig = "sin" if func == "S" else "cos"
        return f"{trig} {'' if k == 1 else k}{_COORDS[coord]}"

    product = " ".join(text(*f) for f in factors)
    tp = {
        "A": f"dA' = +{name} {product}",
        "S": f"dA' cos E = +{name} {product}",
        "E": f"dE = +{name} {product}",
        "Z": f"dE = -{name} {product}",
    }[result]
    reads = "az" if result in "AS" else "el"
    mine = {
        "A": f"A_read += {name} {product}",
        "S": f"A_read += {name} {product} sec E",
        "E": f"E_read -= {name} {product}",
        "Z": f"E_read += {name} {product}",
    }[result]
    return Term(
        name,
        reads,
        basis,
        derivative,
        name,
        1.0,
        f"harmonic: {_RESULTS[result]} as {product}",
        mine + " (A' = 180 deg - A, Z = 90 deg - E)",
        tp,
        harmonic=True,
    )


# --------------------------------------------------------------------------------------------
# Lookup
# --------------------------------------------------------------------------------------------
_TPOINT_TO_NAME: dict[str, str] = {}
for _t in TERMS.values():
    if _t.tpoint:
        _TPOINT_TO_NAME[_t.tpoint] = _t.name
    for _a in _t.aliases:
        _TPOINT_TO_NAME[_a] = _t.name


def _unknown(name: str) -> str:
    if name in _TPOINT_TO_NAME and _TPOINT_TO_NAME[name] != name:
        mine = TERMS[_TPOINT_TO_NAME[name]]
        rel = "" if mine.tpoint_sign > 0 else "-"
        return (
            f"{name!r} is TPOINT's name for {mine.name!r} ({mine.name} = {rel}{mine.tpoint} with "
            f"a north-based azimuth); use {mine.name}"
        )
    low = {n.lower(): n for n in TERMS}
    if name.lower() in low:
        return f"unknown term {name!r}; did you mean {low[name.lower()]!r}? (names are exact)"
    return (
        f"unknown term {name!r}; known: {' '.join(TERMS)} and TPOINT's harmonic terms "
        "(H + A|S|E|Z + one or two factors S|C + A|E|Z [+ multiplier], e.g. HASA2 HECE3 HSCA5CE8)"
    )


@functools.lru_cache(maxsize=4096)
def _lookup(name: str) -> Term | str:
    t = TERMS.get(name)
    if t is not None:
        return t
    if name.startswith("H") and name not in _TPOINT_TO_NAME and name.isupper():
        try:
            spec = harmonic_spec(name)
        except ValueError as err:
            return str(err)
        return _harmonic_term(name, spec)
    return _unknown(name)


def lookup(name: str) -> Term:
    """The term of that name: declared, or generated from TPOINT's harmonic grammar.
    Raises ``ValueError`` for anything else (saying what to write instead)."""
    t = _lookup(name)
    if isinstance(t, str):
        raise ValueError(t)
    return t


def is_term(name: str) -> bool:
    """True if ``name`` is a theodolite term (a tilt component or a reading term)."""
    return not isinstance(_lookup(name), str)


# --------------------------------------------------------------------------------------------
# TPOINT mapping
# --------------------------------------------------------------------------------------------
_SIGN_PROBE = None


def _probe_angles() -> Angles:
    global _SIGN_PROBE
    if _SIGN_PROBE is None:
        rng = np.random.default_rng(20261216)
        _SIGN_PROBE = (rng.uniform(0.0, 2 * np.pi, 16), rng.uniform(0.2, 1.3, 16))
    return Angles(*_SIGN_PROBE)


@functools.lru_cache(maxsize=4096)
def _south_factor(name: str) -> float | None:
    """How a term's coefficient changes when a file whose azimuth is south-based is read with
    ``azimuth_zero="south"`` (A = 180 deg - A_file): TPOINT, reading the file as north-based,
    sees A' = A, so its term has the basis ``(-pA(A), -pE(A))`` = ``(-fA(pi - A), fE(pi - A))``
    in ours. Returns s with that basis = s * ours, or None if it is no multiple of ours (a term
    whose azimuth and elevation parts reflect differently, e.g. NRX, CRX)."""
    term = lookup(name)
    t = _probe_angles()
    fa, fe = (np.broadcast_to(np.asarray(v, float), t.az.shape) for v in term.basis(t))
    r = Angles(np.pi - t.az, t.el)
    ga, ge = (np.broadcast_to(np.asarray(v, float), t.az.shape) for v in term.basis(r))
    south = np.concatenate([-ga, ge])
    ours = np.concatenate([fa, fe])
    for s in (1.0, -1.0):
        if np.allclose(south, s * ours, rtol=1e-12, atol=1e-12):
            return s
    return None


def tpoint_sign(name: str, azimuth_zero: str = "north") -> float | None:
    """``value = sign * TPOINT coefficient`` for the term ``name`` when the session's azimuth
    was read from a file with the given azimuth zero (``north``: TPOINT's own convention;
    ``south``: a south-based file read with ``--azimuth-zero south``). None when the term has
    no TPOINT name, or (south) when TPOINT's term is not a multiple of ours."""
    term = lookup(name)
    if term.tpoint is None:
        return None
    if azimuth_zero == "north":
        return term.tpoint_sign
    if azimuth_zero != "south":
        raise ValueError(f"azimuth_zero must be 'north' or 'south', not {azimuth_zero!r}")
    s = _south_factor(name)
    return None if s is None else s * term.tpoint_sign


def from_tpoint(tpoint_name: str) -> str:
    """The project's parameter name of a TPOINT term name (``IA`` -> ``g``, ``TX10`` -> ``tx``,
    ``HASA2`` -> ``HASA2``). Raises ``ValueError`` for a name TPOINT's alt-az model does not
    have here."""
    if tpoint_name in _TPOINT_TO_NAME:
        return _TPOINT_TO_NAME[tpoint_name]
    if tpoint_name.startswith("H"):
        spec = harmonic_spec(tpoint_name)  # raises with the reason
        canon = harmonic_name(spec)
        if canon != tpoint_name:
            raise ValueError(f"harmonic term {tpoint_name!r}: write {canon}")
        return canon
    raise ValueError(
        f"TPOINT term {tpoint_name!r} is not an alt-az term known here; known: "
        f"{' '.join(sorted(_TPOINT_TO_NAME))} and the harmonic terms (H...)"
    )


def to_tpoint(name: str) -> str | None:
    """TPOINT's name of a project term (None: TPOINT has none)."""
    return lookup(name).tpoint


# --------------------------------------------------------------------------------------------
# Generated documentation
# --------------------------------------------------------------------------------------------
def _sign_text(term: Term) -> str:
    if term.tpoint is None:
        return ""
    if term.name == term.tpoint:
        return term.tpoint
    rel = "" if term.tpoint_sign > 0 else "-"
    return f"{term.name} = {rel}{term.tpoint}" + (
        f" (also {', '.join(term.aliases)})" if term.aliases else ""
    )


def markdown_table(names: Sequence[str] | None = None) -> str:
    """The docs table of the terms (every declared term by default)."""
    rows = [
        "| name | reads | reading model (ours: A from North/bow) | TPOINT | TPOINT's definition "
        "(A' = 180° − A) | meaning |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name in names or list(TERMS):
        t = lookup(name)
        rows.append(
            f"| `{t.name}` | {t.reads} | {t.formula} | {_sign_text(t)} | {t.tpoint_formula} "
            f"| {t.meaning} |"
        )
    return "\n".join(rows) + "\n"


def term_list_text() -> str:
    """The CLI's ``--list-terms`` text."""
    lines = ["theodolite terms (values in arcsec; TPOINT sign for a north-based azimuth):"]
    for t in TERMS.values():
        tp = _sign_text(t) or "-"
        lines.append(f"  {t.name:<10} {t.reads:<6} {tp:<22} {t.meaning}")
    lines.append(
        "  H...       az|el  TPOINT's harmonic terms: H + A|S|E|Z + one or two factors "
        "S|C + A|E|Z [+ multiplier], e.g. HASA2 HECE3 HSSE5 HZCZ4 HESACE HSCA5CE8"
    )
    lines.append("  (A, S: azimuth, azimuth shift on the sky; E, Z: elevation, zenith distance)")
    return "\n".join(lines) + "\n"


DOCS_BEGIN, DOCS_END = "<!-- TERMS:BEGIN -->\n", "<!-- TERMS:END -->"


def write_docs_table(path: str) -> None:
    """Replace the table between ``DOCS_BEGIN`` and ``DOCS_END`` in a Markdown file."""

    text = Path(path).read_text()
    i, j = text.index(DOCS_BEGIN) + len(DOCS_BEGIN), text.index(DOCS_END)
    Path(path).write_text(text[:i] + markdown_table() + text[j:])


def _main(argv: Sequence[str] | None = None) -> None:
    """``python -m inscal_fg.terms``: print the table; ``--docs FILE.md``: rewrite it there."""

    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["--docs"] and len(args) == 2:
        write_docs_table(args[1])
    else:
        print(markdown_table(), end="")


if __name__ == "__main__":
    _main()
