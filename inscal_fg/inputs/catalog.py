"""The bundled star catalogue: the 57 navigational stars and Polaris from Hipparcos-2.

The data file ``inscal_fg/data/navstars_hip2.csv`` is made by ``scripts/make_catalog.py`` from
the Hipparcos new reduction (van Leeuwen 2007, CDS I/311, ``hip2.dat``), with the positions
carried from the catalogue epoch J1991.25 to **J2000.0** by ``erfa.pmsafe``. Positions are ICRS;
``pmra_masyr`` is mu_alpha* = dRA/dt cos(dec) in mas/yr, as Hipparcos and Gaia publish it;
``parallax_mas`` in mas. These are exactly the inputs :func:`inscal_fg.astrometry.star_azel`
takes.

Names resolve case-insensitively and ignore spaces and punctuation (``"rigil kent."``,
``"Rigil Kentaurus"``, ``"alpha Cen"``), and HIP numbers resolve as ``"HIP 32349"``,
``"hip32349"`` or ``"32349"``:

>>> from inscal_fg.catalog import resolve_star
>>> s = resolve_star("vega")
>>> s.hip, round(s.ra_deg, 4), round(s.dec_deg, 4)
(91262, 279.2347, 38.7837)
>>> resolve_star("HIP 32349").name, resolve_star("HIP 32349").binary_warning is not None
('Sirius', True)

Sirius, Procyon and Rigil Kentaurus are binaries whose Hipparcos place (a linear fit to the
photocentre over 1990-1993) is off by arcseconds today; their ``binary_warning`` says so, and
the session reader puts it among the session's warnings when one is used.
"""

from __future__ import annotations

import csv
import difflib
import functools
import importlib.resources
import re
from dataclasses import dataclass

from ..plumbing.errors import quoted, shortened

CATALOG_FILE = "navstars_hip2.csv"

_BINARY_TEXT = {
    32349: "Sirius is a visual binary (Sirius B, 50-year orbit)",
    37279: "Procyon is an astrometric binary (Procyon B, 41-year orbit)",
    71683: "Rigil Kentaurus (alpha Cen A) is a visual binary with alpha Cen B (80-year orbit)",
}


@dataclass(frozen=True)
class CatalogStar:
    """One catalogue star: ICRS place at epoch J2000.0 and its space motion.

    ``pmra_masyr`` is mu_alpha* (dRA/dt times cos dec), ``pmdec_masyr`` is dDec/dt, both mas/yr;
    ``parallax_mas`` in mas. ``binary_warning`` is a sentence for the user, or None.
    ``nav`` is the Nautical Almanac's number (1-57; 0 for Polaris)."""

    name: str
    hip: int
    ra_deg: float
    dec_deg: float
    pmra_masyr: float
    pmdec_masyr: float
    parallax_mas: float
    binary_warning: str | None = None
    nav: int | None = None
    hpmag: float | None = None
    aliases: tuple[str, ...] = ()


def _key(name: str) -> str:
    """Lower case, letters and digits only: ``"Al Na'ir"`` -> ``"alnair"``."""
    return re.sub(r"[^0-9a-z]", "", name.lower())


def _binary_sentence(hip: int) -> str:
    return (
        f"{_BINARY_TEXT[hip]}: its Hipparcos position and linear proper motion do not follow "
        "the orbital motion, so its catalogue place today is off by 1-6 arcsec; use it only for "
        "coarse work, or give ra_deg/dec_deg from an orbit-corrected source"
    )


@functools.lru_cache(maxsize=1)
def _load() -> tuple[tuple[CatalogStar, ...], dict[str, CatalogStar], dict[int, CatalogStar]]:
    text = importlib.resources.files("inscal_fg").joinpath("data", CATALOG_FILE).read_text()
    rows = csv.DictReader(line for line in text.splitlines() if not line.startswith("#"))
    stars = []
    for r in rows:
        hip = int(r["hip"])
        stars.append(
            CatalogStar(
                name=r["name"],
                hip=hip,
                ra_deg=float(r["ra_deg"]),
                dec_deg=float(r["dec_deg"]),
                pmra_masyr=float(r["pmra_masyr"]),
                pmdec_masyr=float(r["pmdec_masyr"]),
                parallax_mas=float(r["parallax_mas"]),
                binary_warning=_binary_sentence(hip) if r["binary"] == "1" else None,
                nav=int(r["nav"]),
                hpmag=float(r["hpmag"]),
                aliases=tuple(a for a in r["aliases"].split("|") if a),
            )
        )
    by_name: dict[str, CatalogStar] = {}
    for s in stars:
        for n in (s.name, *s.aliases):
            by_name.setdefault(_key(n), s)
    return tuple(stars), by_name, {s.hip: s for s in stars}


class UnknownStarError(KeyError):
    """A star name or HIP number that the bundled catalogue does not hold (a ``KeyError``
    whose ``str()`` is the plain message)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def all_stars() -> list[CatalogStar]:
    """Every star of the bundled catalogue, in Nautical Almanac order (Polaris last)."""
    return list(_load()[0])


def resolve_star(name_or_hip: str | int) -> CatalogStar:
    """The catalogue star of a name (case-insensitive, spaces and punctuation ignored) or a HIP
    number (``"HIP 32349"``, ``"32349"`` or the int). Raises :class:`UnknownStarError` (a
    ``KeyError``) naming close matches when the star is not in the catalogue."""
    stars, by_name, by_hip = _load()
    text = str(name_or_hip).strip()
    m = re.fullmatch(r"(?:hip)?\s*0*(\d+)", text, flags=re.IGNORECASE)
    if m:
        digits = m.group(1)  # (int() of more than 4,300 digits raises: no HIP number is long)
        hip = int(digits) if len(digits) <= 12 else None
        if hip in by_hip:
            return by_hip[hip]
        number = digits if hip is not None else shortened(digits)
        raise UnknownStarError(
            f"HIP {number} is not in the bundled catalogue (the 57 navigational stars and "
            "Polaris); give ra_deg/dec_deg (and pmra_masyr pmdec_masyr parallax_mas) for it"
        )
    star = by_name.get(_key(text))
    if star is not None:
        return star
    close = []
    if len(text) <= 100:  # (a name of 100,000 characters resembles none)
        close = difflib.get_close_matches(_key(text), list(by_name), n=3, cutoff=0.6)
    names = sorted({by_name[c].name for c in close})
    hint = f"did you mean {', '.join(names)}? " if names else ""
    raise UnknownStarError(
        f"star {quoted(text)} is not in the bundled catalogue (the 57 navigational stars and "
        f"Polaris); {hint}give a catalogue name, a HIP number, or ra_deg/dec_deg columns"
    )
