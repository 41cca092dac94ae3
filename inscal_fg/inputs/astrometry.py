"""Star places: the observed local-level azimuth/elevation of a catalogue star, offline.

:func:`star_azel` carries an ICRS catalogue place (epoch J2000.0, with proper motion and
parallax) to the *observed* azimuth and elevation at a site and UTC instant with ERFA's
``atco13``: space motion, parallax, light deflection, annual and diurnal aberration,
precession-nutation (IAU 2006/2000A), Earth rotation with UT1, polar motion, and refraction
(ERFA's ``refco`` model, driven by pressure, temperature, humidity and wavelength).
Azimuth is measured from North toward East in [0, 2 pi) and elevation above the horizon, as in
the project's local-level frame (docs/conventions.md); radians out.

Earth orientation (UT1-UTC, polar motion x_p, y_p) comes from the IERS ``finals2000A.all``
table shipped by the ``astropy-iers-data`` package, read here directly (astropy is not
imported): Bulletin B (final) values where the table has them, Bulletin A (rapid service and
predictions) elsewhere, linearly interpolated in UTC MJD; UT1-UTC is interpolated as UT1-TAI so
that leap seconds do not corrupt it. :func:`earth_orientation` exposes it.

Where no weather is given, the standard atmosphere of :data:`STANDARD_ATMOSPHERE` is assumed,
with one warning saying so.

>>> import numpy as np
>>> from inscal_fg.astrometry import star_azel
>>> from inscal_fg.catalog import resolve_star
>>> s = resolve_star("Vega")
>>> utc = np.array(["2024-06-01T08:00:00"], dtype="datetime64[ns]")
>>> az, el, warnings = star_azel(s.ra_deg, s.dec_deg, s.pmra_masyr, s.pmdec_masyr,
...     s.parallax_mas, utc, lat_deg=31.69, lon_deg=-110.88, height_m=2608.0,
...     pressure_hpa=741.0, temp_c=13.0, rel_humidity=0.3)
>>> print(f"{np.degrees(az[0]):.3f} {np.degrees(el[0]):.3f}")
60.895 72.217
"""

from __future__ import annotations

import functools
import importlib.resources
import warnings as _warnings
from dataclasses import dataclass

import erfa
import numpy as np

ARCSEC = np.pi / (180.0 * 3600.0)
MAS = ARCSEC / 1000.0

STANDARD_ATMOSPHERE = (
    "ICAO/ISA standard atmosphere at the site height (1013.25 hPa and 15 C at sea level, "
    "lapse rate 6.5 K/km: p = 1013.25 (1 - 2.25577e-5 h)^5.25588 hPa, T = 15 - 0.0065 h C), "
    "relative humidity 50 %, wavelength 0.55 um"
)
"""The weather assumed for refraction where the session gives none."""

DEFAULT_REL_HUMIDITY = 0.5
DEFAULT_WAVELENGTH_UM = 0.55

LOW_ELEVATION_DEG = 5.0
"""Below this observed elevation the refraction model (ERFA refco) is unreliable."""
BELOW_HORIZON_DEG = -1.0
"""Below this, the star cannot have been sighted: a wrong time, site or star."""


# --------------------------------------------------------------------------------------------
# Time
# --------------------------------------------------------------------------------------------
def _as_datetime64(utc) -> np.ndarray:
    return np.atleast_1d(np.asarray(utc, dtype="datetime64[ns]"))


_NS_PER_DAY = 86_400_000_000_000
_MJD_1970 = 40587  # MJD of 1970-01-01, datetime64's epoch


def _days_and_ns(utc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whole UTC days since 1970-01-01 and nanoseconds into the day."""
    ns = _as_datetime64(utc).astype(np.int64)
    days = ns // _NS_PER_DAY
    return days, ns - days * _NS_PER_DAY


def _unique_days(days: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(days, return_inverse=True)`` of a 1-D array."""
    unique, inverse, _ = _unique_counts(days)
    return unique, inverse


def _unique_counts(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(values, return_inverse=True, return_counts=True)`` of a 1-D array without
    NaN; for values in order (a session's times), found by one comparison of neighbours
    instead of a sort: the same three arrays."""
    flat = values.ravel()
    if flat.size and np.all(flat[1:] >= flat[:-1]):
        new = np.empty(flat.size, dtype=bool)
        new[0] = True
        np.not_equal(flat[1:], flat[:-1], out=new[1:])
        starts = np.flatnonzero(new)
        counts = np.diff(starts, append=flat.size)
        return flat[starts], np.cumsum(new) - 1, counts
    unique, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    return unique, inverse.ravel(), counts


def _calendar(days: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Year, month, day of days since 1970-01-01 (proleptic Gregorian, as datetime64)."""
    d = days.astype("datetime64[D]")
    m = d.astype("datetime64[M]")
    year = m.astype("datetime64[Y]").astype(np.int64) + 1970
    return year, m.astype(np.int64) % 12 + 1, (d - m.astype("datetime64[D]")).astype(np.int64) + 1


def utc_to_jd(utc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ERFA's two-part quasi Julian date of UTC from a datetime64 array: what ``erfa.dtf2d``
    gives (JD of 0h of the day; the time of day over the day's length, 86401 s on a day that
    ends with a leap second), with the day length worked out once per distinct day."""
    days, ns = _days_and_ns(utc)
    unique_days, inverse = _unique_days(days)
    y, m, d = _calendar(unique_days)
    y2, m2, d2 = _calendar(unique_days + 1)
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", erfa.ErfaWarning)  # "dubious year": reported later
        dat0 = erfa.dat(y, m, d, 0.0)
        dat12 = erfa.dat(y, m, d, 0.5)
        dat24 = erfa.dat(y2, m2, d2, 0.0)
    dleap = dat24 - (2.0 * dat12 - dat0)  # the sudden change at the day's end (dtf2d's)
    day_s = (86400.0 + dleap)[inverse.reshape(days.shape)]
    d1 = 2400000.5 + (_MJD_1970 + days).astype(float)
    return d1, (ns / 1e9) / day_s


def _utc_mjd(utc: np.ndarray) -> np.ndarray:
    """UTC as a plain MJD (days of 86400 s since 1858-11-17), for table interpolation."""
    t = _as_datetime64(utc)
    return (t - np.datetime64("1858-11-17T00:00:00", "ns")).astype(np.int64) / 86400e9


# --------------------------------------------------------------------------------------------
# Earth orientation from IERS finals2000A.all
# --------------------------------------------------------------------------------------------
EOP_FINAL, EOP_RAPID, EOP_PREDICTED, EOP_OUTSIDE, EOP_OVERRIDE = (
    "final",
    "rapid",
    "predicted",
    "outside",
    "override",
)


@dataclass(frozen=True)
class _EopTable:
    path: str
    mjd: np.ndarray
    ut1_tai_s: np.ndarray
    xp_arcsec: np.ndarray
    yp_arcsec: np.ndarray
    status: np.ndarray  # EOP_FINAL / EOP_RAPID / EOP_PREDICTED per row


def iers_finals_path() -> str:
    """Path of ``finals2000A.all`` in the installed ``astropy-iers-data`` package."""
    return str(importlib.resources.files("astropy_iers_data").joinpath("data", "finals2000A.all"))


def _field(line: str, a: int, b: int) -> float:
    """Columns a..b (1-based, inclusive, as in the IERS ReadMe) as float, NaN if blank."""
    s = line[a - 1 : b].strip()
    return float(s) if s else np.nan


def _eop_table(path: str | None = None) -> _EopTable:
    """The IERS table at ``path`` (default: :func:`iers_finals_path`), parsed once."""
    return _eop_table_at(path or iers_finals_path())


@functools.lru_cache(maxsize=4)
def _eop_table_at(path: str) -> _EopTable:
    """Parse finals2000A.all (byte layout of ReadMe.finals2000A): MJD 8-15, PM flag 17,
    PM-x A 19-27, PM-y A 38-46, UT1 flag 58, UT1-UTC A 59-68, PM-x B 135-144, PM-y B 145-154,
    UT1-UTC B 155-165."""
    with open(path, "rb") as f:
        lines = [ln.rstrip(b"\r\n") for ln in f if len(ln.rstrip(b"\r\n")) >= 68]
    width = 188
    grid = np.frombuffer(b"".join(ln[:width].ljust(width) for ln in lines), dtype=np.uint8)
    grid = grid.reshape(-1, width)

    def field(a: int, b: int) -> np.ndarray:
        """Columns a..b (1-based, inclusive, as in the IERS ReadMe) as float, NaN if blank."""
        cells = np.ascontiguousarray(grid[:, a - 1 : b])
        blank = (cells == ord(" ")).all(axis=1)
        cells[blank, -3:] = np.frombuffer(b"nan", dtype=np.uint8)
        return cells.view(f"S{b - a + 1}").ravel().astype(float)

    ut1_a = field(59, 68)
    keep = ~np.isnan(ut1_a)  # future rows have no values
    grid, ut1_a = grid[keep], ut1_a[keep]
    ut1_b, xb, yb = field(155, 165), field(135, 144), field(145, 154)
    have_b = ~(np.isnan(xb) | np.isnan(yb))
    mjd = field(8, 15)
    dut = np.where(np.isnan(ut1_b), ut1_a, ut1_b)
    xp = np.where(have_b, xb, field(19, 27))
    yp = np.where(have_b, yb, field(38, 46))
    final = have_b & ~np.isnan(ut1_b)
    predicted = (grid[:, 16] == ord("P")) | (grid[:, 57] == ord("P"))
    st = np.where(final, EOP_FINAL, np.where(predicted, EOP_PREDICTED, EOP_RAPID))
    mjd_a = np.array(mjd)
    # TAI-UTC at 0h UTC of each row's day; UT1-TAI is continuous across leap seconds
    d1 = 2400000.5 + np.floor(mjd_a)
    iy, im, iday, _ = erfa.jd2cal(d1, 0.0)
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", erfa.ErfaWarning)
        dat = erfa.dat(iy, im, iday, 0.0)
    return _EopTable(
        path=path,
        mjd=mjd_a,
        ut1_tai_s=np.array(dut) - dat,
        xp_arcsec=np.array(xp),
        yp_arcsec=np.array(yp),
        status=np.asarray(st, dtype="<U9"),
    )


def _tai_utc(utc: np.ndarray) -> np.ndarray:
    """TAI-UTC (s) at each instant (``erfa.dat``): once per distinct day from 1972 (whole
    leap seconds, constant over a day), per instant before (the drifting 1960s offsets)."""
    days, ns = _days_and_ns(utc)
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", erfa.ErfaWarning)
        unique_days, inverse = _unique_days(days)
        out = np.asarray(erfa.dat(*_calendar(unique_days), 0.0), dtype=float)[inverse]
        early = np.flatnonzero(days < 730)  # before 1972-01-01
        if early.size:
            out[early] = erfa.dat(*_calendar(days[early]), ns[early] / _NS_PER_DAY)
    return out.reshape(days.shape)


def earth_orientation(
    utc: np.ndarray, table_path: str | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """UT1-UTC (s), polar motion x_p, y_p (arcsec) at each UTC instant, and a flag per instant.

    Linear interpolation in UTC MJD between the daily rows of IERS ``finals2000A.all`` (the
    ``astropy-iers-data`` copy unless ``table_path`` is given); Bulletin B where available,
    else Bulletin A. Flags: ``"final"`` (Bulletin B), ``"rapid"`` (Bulletin A measured),
    ``"predicted"`` (Bulletin A prediction: UT1 good to ~ms a few weeks ahead, worse later),
    ``"outside"`` (before or after the table: the end value is held, which is wrong by up to
    a second of UT1 far outside; the caller should warn).
    """
    dut1, xp, yp, rank, outside = _earth_orientation_ranks(utc, table_path)
    flags = _EOP_BY_RANK[rank]
    flags[outside] = EOP_OUTSIDE
    return dut1, xp, yp, flags


_EOP_BY_RANK = np.array([EOP_FINAL, EOP_RAPID, EOP_PREDICTED], dtype="<U9")
"""The table's statuses, best first: an instant's rank is the worse of its two rows'."""


def _earth_orientation_ranks(
    utc: np.ndarray, table_path: str | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`earth_orientation` with the flags as (index into :data:`_EOP_BY_RANK` per
    instant, outside the table per instant): no text array of N flags."""
    tab = _eop_table(table_path)
    mjd = _utc_mjd(utc)
    i = np.searchsorted(tab.mjd, mjd, side="right")
    i1 = np.clip(i, 1, tab.mjd.size - 1)
    i0 = i1 - 1
    w = (mjd - tab.mjd[i0]) / (tab.mjd[i1] - tab.mjd[i0])
    outside = (i == 0) | (mjd > tab.mjd[-1])
    w = np.where(outside, np.where(i == 0, 0.0, 1.0), np.clip(w, 0.0, 1.0))

    def lerp(col: np.ndarray) -> np.ndarray:
        return col[i0] + w * (col[i1] - col[i0])

    dut1 = lerp(tab.ut1_tai_s) + _tai_utc(utc)
    xp, yp = lerp(tab.xp_arcsec), lerp(tab.yp_arcsec)
    # an instant takes the worse status of the two rows it is interpolated between
    rank = (tab.status[:, None] == _EOP_BY_RANK[None, :]).argmax(axis=1).astype(np.int8)
    return dut1, xp, yp, np.maximum(rank[i0], rank[i1]), outside


# --------------------------------------------------------------------------------------------
# Weather
# --------------------------------------------------------------------------------------------
def isa_pressure_hpa(height_m: np.ndarray) -> np.ndarray:
    """ICAO standard-atmosphere pressure (hPa) at a height above sea level (m), troposphere."""
    return 1013.25 * (1.0 - 2.25577e-5 * np.asarray(height_m, dtype=float)) ** 5.25588


def isa_temperature_c(height_m: np.ndarray) -> np.ndarray:
    """ICAO standard-atmosphere temperature (C) at a height (m): 15 C - 6.5 K/km."""
    return 15.0 - 0.0065 * np.asarray(height_m, dtype=float)


def _column(value, n: int) -> np.ndarray:
    if value is None:
        return np.full(n, np.nan)
    return np.broadcast_to(np.asarray(value, dtype=float), (n,)).astype(float)


def _view(value, n: int) -> np.ndarray:
    """``value`` as N floats, read only (broadcast, no copy where it is already floats)."""
    return np.broadcast_to(np.asarray(value, dtype=float), (n,))


def _zero_nan(value, n: int) -> np.ndarray:
    """``np.nan_to_num(_column(value, n))`` (a new array), without the NaN column first."""
    return np.zeros(n) if value is None else np.nan_to_num(_view(value, n))


def _rows_text(mask: np.ndarray, limit: int = 5) -> str:
    idx = np.flatnonzero(mask)
    shown = ", ".join(str(i) for i in idx[:limit])
    return f"{idx.size} sighting(s) (index {shown}{', ...' if idx.size > limit else ''})"


# --------------------------------------------------------------------------------------------
# Vectorized observed places: atco13's result, the slowly varying part computed on a time grid
# --------------------------------------------------------------------------------------------
NODE_SPACING_S = 600.0
"""Spacing (TT seconds) of the grid on which the slowly varying part of ERFA's astrometry
context is computed and between which it is interpolated linearly (docs/stars_and_tpoint.md,
"Star places at speed", has the error budget that sets it)."""

CHUNK_ROWS = 65536
"""Rows per vectorized pass (ERFA's astrometry context is 248 bytes a row: 16 MB a chunk)."""

_DJ00 = 2451545.0  # J2000.0 as a Julian date (ERFA's DJ00)


def _grid_terms(k: np.ndarray, spacing_d: float) -> np.ndarray:
    """The expensive, slowly varying part of ``erfa.apco13`` at the grid nodes ``k`` (TT =
    J2000.0 + k spacing_d days; k need not be whole), one row per node: CIP X, Y and CIO
    locator s (IAU 2006/2000A: ``pnm06a``, ``bpn2xy``, ``s06``), the Earth's barycentric
    position and velocity and heliocentric position (``epv00``; au, au/day), as apco13."""
    tt2 = k.astype(float) * spacing_d
    pvh, pvb = erfa.epv00(_DJ00, tt2)
    x, y = erfa.bpn2xy(erfa.pnm06a(_DJ00, tt2))
    s = erfa.s06(_DJ00, tt2, x, y)
    return np.column_stack([x, y, s, pvb["p"], pvb["v"], pvh["p"]])


def observed_places(
    rc, dc, pr, pd, px, rv, utc1, utc2, dut1, elong, phi, hm, xp, yp, phpa, tc, rh, wl,
    *, spacing_s: float = NODE_SPACING_S, chunk_rows: int = CHUNK_ROWS, progress=None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Observed azimuth and zenith distance (rad) of ``erfa.atco13`` for N rows at once.

    Arguments are atco13's (radians, dRA/dt, arcsec parallax, km/s, two-part UTC Julian date,
    UT1-UTC in s, metres, polar motion in radians, hPa, C, fraction, um), each a scalar or an
    (N,) array. ``erfa.apco13`` builds, per row, the astrometry context that ``atciq`` and
    ``atioq`` use; its cost is the IAU 2006/2000A precession-nutation (``pnm06a``, ~6 us) and
    the Earth's ephemeris (``epv00``, ~4 us), which vary slowly. Here those two are computed
    on a grid of TT nodes ``spacing_s`` apart and interpolated linearly to each row's TT (the
    error budget in docs/stars_and_tpoint.md; a row with fewer than two others in its grid
    interval, where two node evaluations would cost more than its own, is computed at its own
    instant, which is apco13 exactly); everything else apco13 does is done per row,
    exactly as apco13 does it: UTC -> TAI -> TT and UT1 (``utctai``, ``taitt``, ``utcut1``),
    the Earth rotation angle (``era00``), the TIO locator (``sp00``), the refraction constants
    from that row's weather (``refco``), and the context itself from that row's site and
    polar motion (``apco``: site position and diurnal aberration, polar motion, light
    deflection, annual aberration). Then ``atciq`` + ``atioq``, as atco13 ends.

    ``progress(stage, done, total)`` is called after each chunk of ``chunk_rows`` rows.
    ERFA's warnings (dubious year) pass through :mod:`warnings` as atco13's would.
    """
    given = (rc, dc, pr, pd, px, rv, utc1, utc2, dut1, elong, phi, hm, xp, yp, phpa, tc, rh, wl)
    arrays = [np.asarray(a, dtype=float) for a in given]
    n = int(np.broadcast_shapes(*(a.shape for a in arrays), (1,))[0])
    arrays = [np.broadcast_to(a, (n,)) for a in arrays]
    (rc, dc, pr, pd, px, rv, utc1, utc2, dut1, elong, phi, hm, xp, yp, phpa, tc, rh, wl) = arrays
    spacing_d = float(spacing_s) / 86400.0
    aob = np.empty(n)
    zob = np.empty(n)
    for a in range(0, n, chunk_rows):
        b = min(a + chunk_rows, n)
        sl = slice(a, b)
        tai1, tai2 = erfa.utctai(utc1[sl], utc2[sl])
        tt1, tt2 = erfa.taitt(tai1, tai2)
        ut11, ut12 = erfa.utcut1(utc1[sl], utc2[sl], dut1[sl])
        # the slowly varying part: interpolated between grid nodes
        f = ((tt1 - _DJ00) + tt2) / spacing_d
        k0 = np.floor(f)
        nodes, i0, count = _unique_counts(k0)
        dense = count[i0] >= 3  # two node evaluations shared by three rows or more
        terms = np.empty((b - a, 12))
        every = bool(dense.all())
        if every or dense.any():
            used = nodes[count >= 3]
            grid = np.unique(np.concatenate([used, used + 1.0]))
            g = _grid_terms(grid, spacing_d)
            dg = g[1:] - g[:-1]  # per interval: the rows' g[j0 + 1] - g[j0], once
            rows = slice(None) if every else dense  # (all rows: no copies by a mask)
            j0 = np.searchsorted(grid, k0[rows])  # grid[j0] = k0, grid[j0 + 1] = k0 + 1
            w = (f[rows] - k0[rows])[:, None]
            terms[rows] = g[j0] + w * dg[j0]
        if not every:  # rows alone in their interval: their own instant (apco13 exactly)
            terms[~dense] = _grid_terms(f[~dense], spacing_d)
        ebpv = np.empty(b - a, dtype=erfa.dt_pv)
        ebpv["p"], ebpv["v"] = terms[:, 3:6], terms[:, 6:9]
        # the per-row part, exactly as apco13
        theta = erfa.era00(ut11, ut12)
        sp = erfa.sp00(tt1, tt2)
        refa, refb = erfa.refco(phpa[sl], tc[sl], rh[sl], wl[sl])
        astrom = erfa.apco(
            tt1, tt2, ebpv, terms[:, 9:12], terms[:, 0], terms[:, 1], terms[:, 2], theta,
            elong[sl], phi[sl], hm[sl], xp[sl], yp[sl], sp, refa, refb,
        )  # fmt: skip
        ri, di = erfa.atciq(rc[sl], dc[sl], pr[sl], pd[sl], px[sl], rv[sl], astrom)
        aob[sl], zob[sl], _, _, _ = erfa.atioq(ri, di, astrom)
        if progress is not None:
            progress("star places", b, n)
    return aob, zob


# --------------------------------------------------------------------------------------------
# The star place
# --------------------------------------------------------------------------------------------
def star_azel(
    ra_deg,
    dec_deg,
    pmra_masyr,
    pmdec_masyr,
    parallax_mas,
    utc,
    lat_deg,
    lon_deg,
    height_m,
    pressure_hpa=None,
    temp_c=None,
    rel_humidity=None,
    wavelength_um=None,
    dut1_s=None,
    xp_arcsec=None,
    yp_arcsec=None,
    rv_kms=None,
    progress=None,
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Observed azimuth and elevation (rad) of stars, vectorized over N sightings.

    Parameters (scalars or (N,) arrays, broadcast together)
    ----------
    ra_deg, dec_deg : ICRS place at epoch J2000.0 (deg).
    pmra_masyr : proper motion in RA as mu_alpha* = dRA/dt cos(dec) (mas/yr), the Hipparcos and
        Gaia convention; converted here to the dRA/dt (rad/yr) that ``erfa.atco13`` wants.
    pmdec_masyr : dDec/dt (mas/yr). parallax_mas : (mas). NaN proper motion or parallax is 0.
    utc : (N,) ``datetime64[ns]`` UTC instants.
    lat_deg, lon_deg, height_m : geodetic (WGS84) latitude, longitude (east positive), height
        above the ellipsoid (m).
    pressure_hpa, temp_c, rel_humidity (fraction 0-1; values above 1 are taken as percent),
    wavelength_um : weather for refraction; None or NaN pressure, temperature or humidity
        entries take :data:`STANDARD_ATMOSPHERE` (one warning); the wavelength defaults to
        0.55 um (visual) without a warning. ``pressure_hpa = 0`` turns refraction off.
    dut1_s, xp_arcsec, yp_arcsec : Earth orientation overrides; None or NaN entries come from
        :func:`earth_orientation`.
    rv_kms : radial velocity (km/s, positive receding); default 0.
    progress : optional ``progress(stage, done, total)`` callback (see :func:`observed_places`).

    Returns
    -------
    az_rad in [0, 2 pi) from North toward East, el_rad (observed: refraction included), and a
    list of warnings for people (weather assumed, Earth orientation predicted or outside the
    IERS table, star below or near the horizon, ERFA's dubious-date notices).
    """
    utc = _as_datetime64(utc)
    n = np.broadcast_shapes(
        utc.shape, *(np.shape(v) for v in (ra_deg, dec_deg, lat_deg, lon_deg, height_m))
    )[0]
    utc = np.broadcast_to(utc, (n,))
    warnings: list[str] = []

    if np.isnat(utc).any():
        raise ValueError(f"utc missing (NaT) for {_rows_text(np.isnat(utc))}")
    for label, value in (
        ("ra_deg", ra_deg),
        ("dec_deg", dec_deg),
        ("lat_deg", lat_deg),
        ("lon_deg", lon_deg),
        ("height_m", height_m),
    ):
        bad = ~np.isfinite(_view(value, n))
        if bad.any():
            raise ValueError(f"{label} is not a finite number for {_rows_text(bad)}")
    ra, dec = np.radians(_view(ra_deg, n)), np.radians(_view(dec_deg, n))
    cos_dec = np.maximum(np.cos(dec), 1e-12)
    pmra = _zero_nan(pmra_masyr, n)
    pr = pmra * MAS / cos_dec  # mu_alpha* -> dRA/dt (rad/yr), as atco13 wants
    del pmra, cos_dec  # (N-row temporaries: on a 10^6-row session each is 8 MB)
    pd = _zero_nan(pmdec_masyr, n) * MAS
    px = _zero_nan(parallax_mas, n) / 1000.0  # arcsec
    rv = _zero_nan(rv_kms, n)
    phi, elong = np.radians(_view(lat_deg, n)), np.radians(_view(lon_deg, n))
    hm = _view(height_m, n)

    # weather: fill what is missing with the standard atmosphere, say so once
    phpa, tc = _column(pressure_hpa, n), _column(temp_c, n)
    rh, wl = _column(rel_humidity, n), _column(wavelength_um, n)
    assumed = []
    for label, arr, fill in (
        ("pressure", phpa, isa_pressure_hpa),
        ("temperature", tc, isa_temperature_c),
        ("relative humidity", rh, lambda hm: np.full(n, DEFAULT_REL_HUMIDITY)),
    ):
        miss = np.isnan(arr)
        if miss.any():
            arr[miss] = fill(hm)[miss]
            assumed.append(f"{label} ({miss.sum()} of {n})")
    if assumed:
        warnings.append(
            "no weather for refraction: assumed "
            + ", ".join(assumed)
            + " from the "
            + STANDARD_ATMOSPHERE
            + "; give pressure_hpa temp_c rel_humidity for arcsecond elevations"
        )
    wl = np.where(np.isnan(wl), DEFAULT_WAVELENGTH_UM, wl)  # visual light unless told
    if (rh > 1.0).any():
        warnings.append("rel_humidity above 1 taken as percent; give it as a fraction 0-1")
        rh = np.where(rh > 1.0, rh / 100.0, rh)

    # Earth orientation: table, then per-row overrides
    dut1_t, xp_t, yp_t, rank, outside_t = _earth_orientation_ranks(utc)
    if dut1_s is None and xp_arcsec is None and yp_arcsec is None:  # (the usual session)
        dut1, xp, yp, from_table = dut1_t, xp_t, yp_t, np.ones(n, dtype=bool)
    else:
        dut1, xp, yp = _column(dut1_s, n), _column(xp_arcsec, n), _column(yp_arcsec, n)
        from_table = np.isnan(dut1) | np.isnan(xp) | np.isnan(yp)
        dut1 = np.where(np.isnan(dut1), dut1_t, dut1)
        xp = np.where(np.isnan(xp), xp_t, xp)
        yp = np.where(np.isnan(yp), yp_t, yp)
    tab = _eop_table()
    t_first = np.datetime64("1858-11-17", "D") + int(tab.mjd[0])
    t_last = np.datetime64("1858-11-17", "D") + int(tab.mjd[-1])
    outside = from_table & outside_t
    if outside.any():
        warnings.append(
            f"{_rows_text(outside)} outside the IERS Earth-orientation table "
            f"({t_first} to {t_last}, {tab.path}): its end values were held, so UT1 and "
            "polar motion may be wrong by up to a second of time; give dut1_s xp_arcsec "
            "yp_arcsec, or update astropy-iers-data"
        )
    predicted = from_table & ~outside_t & (rank == 2)  # EOP_PREDICTED
    if predicted.any():
        warnings.append(
            f"{_rows_text(predicted)} in the predicted part of the IERS table (from the file "
            f"of astropy-iers-data): UT1-UTC is a prediction (ms-level errors, growing with "
            "time); update astropy-iers-data later, or give dut1_s xp_arcsec yp_arcsec"
        )

    utc1, utc2 = utc_to_jd(utc)
    xp_rad, yp_rad = xp * ARCSEC, yp * ARCSEC
    del xp, yp, xp_t, yp_t, dut1_t
    with _warnings.catch_warnings(record=True) as caught:
        _warnings.simplefilter("always", erfa.ErfaWarning)
        aob, zob = observed_places(
            ra, dec, pr, pd, px, rv, utc1, utc2, dut1, elong, phi, hm,
            xp_rad, yp_rad, phpa, tc, rh, wl, progress=progress,
        )  # fmt: skip
    for message in dict.fromkeys(str(w.message) for w in caught):
        if "dubious year" in message:
            warnings.append(
                "some sightings are dated beyond ERFA's leap-second table (or before 1960): "
                "UTC-TAI there is a guess; update pyerfa, or check the dates"
            )
        else:
            warnings.append(f"ERFA: {message}")
    az = np.mod(np.asarray(aob, dtype=float), 2.0 * np.pi)
    el = np.pi / 2.0 - np.asarray(zob, dtype=float)

    el_deg = np.degrees(el)
    below = el_deg < BELOW_HORIZON_DEG
    if below.any():
        warnings.append(
            f"{_rows_text(below)} with the star below the horizon (elevation < "
            f"{BELOW_HORIZON_DEG:g} deg): it cannot have been sighted; check the time (UTC), "
            "the site (lat/lon, east positive) and the star"
        )
    low = (el_deg < LOW_ELEVATION_DEG) & ~below
    if low.any():
        warnings.append(
            f"{_rows_text(low)} below {LOW_ELEVATION_DEG:g} deg elevation: refraction there "
            "is uncertain by many arcseconds; consider leaving them out"
        )
    return az, el, warnings
