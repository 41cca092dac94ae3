"""Star places: the ERFA test vector, astropy's AltAz, the IERS table and the warnings."""

from __future__ import annotations

import erfa
import numpy as np
import pytest
from inscal_fg.astrometry import ARCSEC, MAS, earth_orientation, star_azel

from inscal_fg import astrometry

# ERFA's own test of eraAtco13 (liberfa/erfa src/t_erfa_c.c, t_atco13, revision 2021-01-05)
ATCO13_IN = dict(
    rc=2.71,
    dc=0.174,
    pr=1e-5,  # dRA/dt, rad/yr (not times cos dec)
    pd=5e-6,
    px=0.1,  # arcsec
    rv=55.0,
    utc1=2456384.5,
    utc2=0.969254051,
    dut1=0.1550675,
    elong=-0.527800806,
    phi=-1.2345856,
    hm=2738.0,
    xp=2.47230737e-7,
    yp=1.82640464e-6,
    phpa=731.0,
    tc=12.8,
    rh=0.59,
    wl=0.55,
)
ATCO13_AOB = 0.9251774485485515207e-1
ATCO13_ZOB = 1.407661405256499357


def _atco13_utc() -> np.ndarray:
    # JD 2456384.5 is MJD 56384, 0h UTC; build the instant without ERFA
    mjd0 = np.datetime64("1858-11-17T00:00:00", "ns")
    frac_ns = int(round(ATCO13_IN["utc2"] * 86400e9))
    days = int(ATCO13_IN["utc1"] - 2400000.5)
    return np.array([mjd0 + np.timedelta64(days, "D") + np.timedelta64(frac_ns, "ns")])


def _atco13_through_star_azel(pmra_masyr: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    v = ATCO13_IN
    return star_azel(
        np.degrees(v["rc"]),
        np.degrees(v["dc"]),
        pmra_masyr,
        v["pd"] / MAS,
        v["px"] * 1000.0,
        _atco13_utc(),
        lat_deg=np.degrees(v["phi"]),
        lon_deg=np.degrees(v["elong"]),
        height_m=v["hm"],
        pressure_hpa=v["phpa"],
        temp_c=v["tc"],
        rel_humidity=v["rh"],
        wavelength_um=v["wl"],
        dut1_s=v["dut1"],
        xp_arcsec=v["xp"] / ARCSEC,
        yp_arcsec=v["yp"] / ARCSEC,
        rv_kms=v["rv"],
    )


def test_erfa_atco13_vector_through_star_azel():
    """Our conversion of the inputs (degrees, mu_alpha* in mas/yr, parallax in mas, datetime64
    UTC, arcsec polar motion) reproduces ERFA's published atco13 result."""
    v = ATCO13_IN
    pmra_masyr = v["pr"] * np.cos(v["dc"]) / MAS  # Hipparcos convention: mu_alpha cos(dec)
    az, el, warnings = _atco13_through_star_azel(pmra_masyr)
    assert warnings == []
    assert abs(az[0] - ATCO13_AOB) < 1e-11
    assert abs(el[0] - (np.pi / 2 - ATCO13_ZOB)) < 1e-11


def test_pmra_convention_matters():
    """Feeding dRA/dt where mu_alpha* is expected moves the star by ~0.4 arcsec here: the
    vector test above would catch a wrong conversion."""
    v = ATCO13_IN
    az_ok, el_ok, _ = _atco13_through_star_azel(v["pr"] * np.cos(v["dc"]) / MAS)
    az_bad, el_bad, _ = _atco13_through_star_azel(v["pr"] / MAS)
    moved = np.hypot((az_bad - az_ok) * np.cos(el_ok), el_bad - el_ok)[0] / ARCSEC
    assert moved > 0.1


# --------------------------------------------------------------------------------------------
# astropy, offline, with the same Earth orientation
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def astropy_offline():
    pytest.importorskip("astropy")
    from astropy.utils import iers

    with iers.conf.set_temp("auto_download", False), iers.conf.set_temp("auto_max_age", None):
        table = iers.IERS_A.open(astrometry.iers_finals_path())
        with iers.earth_orientation_table.set(table):
            yield table


def _random_cases(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    t0 = np.datetime64("1995-01-01T00:00:00", "ns").astype(np.int64)
    t1 = np.datetime64("2025-06-01T00:00:00", "ns").astype(np.int64)
    height = rng.uniform(0.0, 3000.0, n)
    return dict(
        ra_deg=rng.uniform(0.0, 360.0, n),
        dec_deg=np.degrees(np.arcsin(rng.uniform(-1.0, 1.0, n))),
        pmra_masyr=rng.uniform(-2000.0, 2000.0, n),
        pmdec_masyr=rng.uniform(-2000.0, 2000.0, n),
        parallax_mas=rng.uniform(1.0, 800.0, n),
        utc=rng.integers(t0, t1, n).astype("datetime64[ns]"),
        lat_deg=rng.uniform(-70.0, 70.0, n),
        lon_deg=rng.uniform(-180.0, 180.0, n),
        height_m=height,
        pressure_hpa=astrometry.isa_pressure_hpa(height) * rng.uniform(0.95, 1.03, n),
        temp_c=rng.uniform(-10.0, 30.0, n),
        rel_humidity=rng.uniform(0.0, 1.0, n),
        wavelength_um=rng.uniform(0.4, 1.0, n),
    )


def test_against_astropy_altaz(astropy_offline):
    """>= 100 random stars, times and sites with refraction: our observed az/el agree with
    astropy's AltAz (which proper-motions with erfa.starpm and transforms along its own path)
    to 0.01 arcsec on the sky, given the same Earth orientation."""
    import astropy.units as u
    from astropy.coordinates import AltAz, Distance, EarthLocation, SkyCoord
    from astropy.time import Time

    rng = np.random.default_rng(20260312)
    c = _random_cases(rng, 400)
    az, el, _ = star_azel(**c)
    keep = np.flatnonzero(np.degrees(el) > 10.0)[:120]  # stars up, refraction meaningful
    assert keep.size >= 100
    c = {k: v[keep] for k, v in c.items()}
    az, el = az[keep], el[keep]
    dut1, xp, yp, _ = earth_orientation(c["utc"])

    t = Time(c["utc"], scale="utc")
    t.delta_ut1_utc = dut1  # polar motion comes from the same finals2000A.all table
    star = SkyCoord(
        ra=c["ra_deg"] * u.deg,
        dec=c["dec_deg"] * u.deg,
        distance=Distance(parallax=c["parallax_mas"] * u.mas),
        pm_ra_cosdec=c["pmra_masyr"] * u.mas / u.yr,
        pm_dec=c["pmdec_masyr"] * u.mas / u.yr,
        radial_velocity=0.0 * u.km / u.s,
        obstime=Time("J2000.0", scale="tt"),
        frame="icrs",
    ).apply_space_motion(new_obstime=t)
    site = EarthLocation.from_geodetic(
        c["lon_deg"] * u.deg, c["lat_deg"] * u.deg, c["height_m"] * u.m
    )
    frame = AltAz(
        obstime=t,
        location=site,
        pressure=c["pressure_hpa"] * u.hPa,
        temperature=c["temp_c"] * u.deg_C,
        relative_humidity=c["rel_humidity"],
        obswl=c["wavelength_um"] * u.micron,
    )
    aa = star.transform_to(frame)
    a_az = aa.az.to_value(u.rad)
    a_el = aa.alt.to_value(u.rad)
    d_az = np.angle(np.exp(1j * (az - a_az))) * np.cos(el) / ARCSEC
    d_el = (el - a_el) / ARCSEC
    sky = np.hypot(d_az, d_el)
    print(f"astropy: worst {sky.max():.5f} rms {np.sqrt(np.mean(sky**2)):.5f} n {sky.size}")
    assert sky.max() < 0.01, f"worst {sky.max():.4f} arcsec, rms {np.sqrt(np.mean(sky**2)):.4f}"


def test_earth_orientation_matches_astropy_table(astropy_offline):
    """Our reading and interpolation of finals2000A.all equals astropy's IERS_A on the same
    file, across leap seconds and into the predictions."""
    from astropy.time import Time

    rng = np.random.default_rng(7)
    t0 = np.datetime64("1980-01-01", "ns").astype(np.int64)
    t1 = np.datetime64("2027-06-01", "ns").astype(np.int64)
    utc = rng.integers(t0, t1, 300).astype("datetime64[ns]")
    leap_edges = np.array(
        ["2016-12-31T23:59:59", "2017-01-01T00:00:01", "2012-06-30T12:00:00"],
        dtype="datetime64[ns]",
    )
    utc = np.concatenate([utc, leap_edges])
    dut1, xp, yp, flags = earth_orientation(utc)
    t = Time(utc, scale="utc")
    a_dut1 = astropy_offline.ut1_utc(t.jd1, t.jd2).value
    a_xp, a_yp = (q.value for q in astropy_offline.pm_xy(t.jd1, t.jd2))
    assert np.max(np.abs(dut1 - a_dut1)) < 1e-6  # s
    assert np.max(np.abs(xp - a_xp)) < 1e-6  # arcsec
    assert np.max(np.abs(yp - a_yp)) < 1e-6
    assert set(flags) <= {"final", "rapid", "predicted"}
    assert (flags == "final").any() and (flags == "predicted").any()


def test_leap_second_jump():
    """UT1 is continuous; UT1-UTC jumps by +1 s at the 2016-12-31 leap second."""
    utc = np.array(["2016-12-31T23:59:59", "2017-01-01T00:00:00"], dtype="datetime64[ns]")
    dut1, _, _, _ = earth_orientation(utc)
    assert dut1[1] - dut1[0] == pytest.approx(1.0, abs=1e-4)


# --------------------------------------------------------------------------------------------
# Warnings and overrides
# --------------------------------------------------------------------------------------------
POLARIS = dict(ra_deg=37.95456, dec_deg=89.26411, pmra_masyr=44.48, pmdec_masyr=-11.86)


def _polaris(utc: list[str], **kw) -> tuple[np.ndarray, np.ndarray, list[str]]:
    kw = {"lat_deg": 45.0, "lon_deg": 10.0, "height_m": 100.0, **kw}
    return star_azel(**POLARIS, parallax_mas=7.54, utc=np.array(utc, dtype="datetime64[ns]"), **kw)


def test_standard_atmosphere_warning_once():
    _, el_std, w = _polaris(["2020-03-01T00:00", "2020-03-01T01:00"])
    weather = [m for m in w if "no weather" in m]
    assert len(weather) == 1 and "ICAO/ISA" in weather[0]
    _, el_given, w = _polaris(
        ["2020-03-01T00:00", "2020-03-01T01:00"],
        pressure_hpa=astrometry.isa_pressure_hpa(100.0),
        temp_c=astrometry.isa_temperature_c(100.0),
        rel_humidity=0.5,
    )
    assert w == []
    np.testing.assert_allclose(el_std, el_given, atol=1e-12)
    _, el_vac, _ = _polaris(["2020-03-01T00:00"], pressure_hpa=0.0, temp_c=10.0, rel_humidity=0)
    refraction_arcsec = (el_given[0] - el_vac[0]) / ARCSEC
    assert 50.0 < refraction_arcsec < 65.0  # about 58 arcsec cot(45 deg) at sea level


def test_predicted_and_outside_warnings_and_overrides():
    weather = dict(pressure_hpa=1000.0, temp_c=10.0, rel_humidity=0.5)
    _, _, w = _polaris(["2027-05-01T00:00"], **weather)
    assert any("predicted part" in m for m in w)
    _, _, w = _polaris(["1970-01-01T00:00", "2035-01-01T00:00"], **weather)
    outside = [m for m in w if "outside the IERS" in m]
    assert len(outside) == 1 and outside[0].startswith("2 sighting(s)")
    _, _, w = _polaris(["2035-01-01T00:00"], dut1_s=0.1, xp_arcsec=0.1, yp_arcsec=0.3, **weather)
    assert not any("IERS" in m for m in w)
    # overrides are used: a 1 s UT1 change turns the sky by ~15 arcsec * cos(lat)-ish
    az0, el0, _ = _polaris(["2020-03-01T00:00"], dut1_s=0.0, **weather)
    az1, el1, _ = _polaris(["2020-03-01T00:00"], dut1_s=0.9, **weather)
    assert np.hypot((az1 - az0) * np.cos(el0), el1 - el0)[0] / ARCSEC > 0.1


def test_below_horizon_is_warned_not_crashed():
    # Polaris from 45 deg south
    az, el, w = _polaris(["2020-03-01T00:00"], lat_deg=-45.0, pressure_hpa=1000.0, temp_c=10.0)
    assert np.isfinite(az).all() and np.isfinite(el).all() and np.degrees(el[0]) < -40
    assert any("below the horizon" in m for m in w)


def test_vectorized_equals_row_by_row():
    rng = np.random.default_rng(3)
    c = _random_cases(rng, 6)
    az, el, _ = star_azel(**c)
    for i in range(6):
        a1, e1, _ = star_azel(**{k: v[i : i + 1] for k, v in c.items()})
        assert a1[0] == pytest.approx(az[i], abs=1e-13)
        assert e1[0] == pytest.approx(el[i], abs=1e-13)
    assert ((az >= 0) & (az < 2 * np.pi)).all()


def test_bad_inputs_raise_value_error():
    with pytest.raises(ValueError, match="ra_deg is not a finite number"):
        star_azel(np.nan, 10.0, 0, 0, 0, np.array(["2020-03-01"], dtype="datetime64[ns]"), 0, 0, 0)
    with pytest.raises(ValueError, match="NaT"):
        star_azel(10.0, 10.0, 0, 0, 0, np.array(["NaT"], dtype="datetime64[ns]"), 0, 0, 0)
    _, _, w = _polaris(["2040-03-01T00:00"], pressure_hpa=1000.0, temp_c=10.0, rel_humidity=0.5)
    assert any("leap-second table" in m for m in w)


# --------------------------------------------------------------------------------------------
# Vectorized places against ERFA's atco13 row by row
# --------------------------------------------------------------------------------------------
def _atco13_cases(n: int, seed: int = 13) -> dict[str, np.ndarray]:
    """n random sightings for atco13: random stars (proper motion, parallax, radial velocity),
    UTC in an hour of each of 200 random nights over a year; a third of them from a ship
    steaming at 30 kn (a 1-Hz track), the rest from random sites; weather changing row by
    row, a quarter without refraction (pressure 0); each star placed at a random observed
    elevation in 5-90 deg (the inverse, erfa.atoc13, gives its catalogue place)."""
    rng = np.random.default_rng(seed)
    ship = n // 3
    utc1 = np.full(n, 2460676.5)  # 2025-01-01
    # 200 nights over the year, rows at random in an hour of each (the grid interpolates)
    nights = rng.uniform(0.0, 365.0, 200)
    utc2 = nights[rng.integers(0, 200, n)] + rng.uniform(0.0, 1.0 / 24.0, n)
    utc2[:ship] = 100.3 + np.arange(ship) / 86400.0  # one row a second
    lat = rng.uniform(-70.0, 70.0, n)
    lon = rng.uniform(-180.0, 180.0, n)
    # the ship: 30 kn (15.43 m/s) on course 40 deg from 20 N, 150 E
    course = np.radians(40.0)
    dist_m = 15.4333 * np.arange(ship)
    lat[:ship] = 20.0 + np.degrees(dist_m * np.cos(course) / 6.371e6)
    lon[:ship] = 150.0 + np.degrees(dist_m * np.sin(course) / (6.371e6 * np.cos(np.radians(20))))
    hm = rng.uniform(0.0, 3000.0, n)
    hm[:ship] = 25.0
    phpa = rng.uniform(600.0, 1050.0, n)
    phpa[rng.random(n) < 0.25] = 0.0  # refraction off
    case = dict(
        dut1=rng.uniform(-0.9, 0.9, n),
        elong=np.radians(lon),
        phi=np.radians(lat),
        hm=hm,
        xp=rng.normal(0.0, 0.3, n) * ARCSEC,
        yp=rng.normal(0.0, 0.3, n) * ARCSEC,
        phpa=phpa,
        tc=rng.uniform(-20.0, 35.0, n),
        rh=rng.uniform(0.0, 1.0, n),
        wl=rng.uniform(0.4, 1.0, n),
        utc1=utc1,
        utc2=utc2,
    )
    az = rng.uniform(0.0, 2 * np.pi, n)
    zd = np.radians(90.0 - rng.uniform(5.0, 90.0, n))
    v = case
    rc, dc = erfa.atoc13(
        "A", az, zd, v["utc1"], v["utc2"], v["dut1"], v["elong"], v["phi"], v["hm"],
        v["xp"], v["yp"], v["phpa"], v["tc"], v["rh"], v["wl"],
    )  # fmt: skip
    case.update(
        rc=rc,
        dc=dc,
        pr=rng.normal(0.0, 200.0, n) * MAS / np.cos(dc),  # up to ~arcsec/yr
        pd=rng.normal(0.0, 200.0, n) * MAS,
        px=rng.uniform(0.0, 0.8, n),  # arcsec (Alpha Cen is 0.75)
        rv=rng.normal(0.0, 40.0, n),
    )
    return case


ATCO13_ARGS = ("rc dc pr pd px rv utc1 utc2 dut1 elong phi hm xp yp phpa tc rh wl").split()


def _sky_mas(az1, zd1, az0, zd0) -> np.ndarray:
    """Angle on the sky (mas) between two observed places (az, zenith distance)."""
    daz = np.angle(np.exp(1j * (np.asarray(az1) - az0)))
    return np.hypot(daz * np.sin(zd0), np.asarray(zd1) - zd0) / MAS


def test_vectorized_places_match_atco13_on_12000_random_cases():
    """Issue 13's accuracy demand: observed_places (the IAU 2006/2000A and Earth-ephemeris part
    interpolated on a 10-min grid, the rest per row) agrees with ERFA's atco13 evaluated in full
    for every row to <= 0.1 mas, with and without refraction, on 12,000 random cases
    (elevations 5-90 deg, a ship at 30 kn among them)."""

    case = _atco13_cases(12000)
    args = [case[k] for k in ATCO13_ARGS]
    aob0, zob0, *_ = erfa.atco13(*args)  # every row in full (ERFA's loop over rows)
    aob, zob = astrometry.observed_places(*args)
    assert np.all((zob0 <= np.radians(85.0 + 1e-6)) & (zob0 >= 0.0))  # elevations 5-90 deg
    sep = _sky_mas(aob, zob, aob0, zob0)
    refracted = case["phpa"] > 0
    assert refracted.sum() > 8000 and (~refracted).sum() > 2500
    assert sep[refracted].max() <= 0.1, sep[refracted].max()
    assert sep[~refracted].max() <= 0.1, sep[~refracted].max()
    ship = slice(0, 4000)
    assert sep[ship].max() <= 0.1
    # a literal Python loop of atco13 calls on a sample gives the same numbers as the ufunc
    for i in range(0, 12000, 1500):
        a1, z1, *_ = erfa.atco13(*(x[i] for x in args))
        assert a1 == aob0[i] and z1 == zob0[i]


def test_vectorized_places_error_grows_with_the_grid_spacing():
    """The interpolation is what the budget says it is: error ~ spacing^2, so a one-day grid
    (144 x 10 min) is far worse than 0.1 mas while the 10-min grid is well inside it (the
    comparison above can fail)."""

    case = _atco13_cases(3000, seed=5)
    args = [case[k] for k in ATCO13_ARGS]
    aob0, zob0, *_ = erfa.atco13(*args)
    fine = _sky_mas(*astrometry.observed_places(*args), aob0, zob0).max()
    coarse_places = astrometry.observed_places(*args, spacing_s=86400.0)
    coarse = _sky_mas(*coarse_places, aob0, zob0).max()
    assert fine <= 0.002
    assert coarse > 0.5
    assert coarse / fine > 1000.0


def test_star_azel_chunks_and_progress():
    """Chunked evaluation gives the same places as one pass (to rounding: which rows share a
    grid interval can change at a chunk boundary); the callback sees every chunk."""
    case = _atco13_cases(2000, seed=7)
    args = [case[k] for k in ATCO13_ARGS]
    seen = []
    a1, z1 = astrometry.observed_places(*args, chunk_rows=300, progress=lambda *p: seen.append(p))
    a2, z2 = astrometry.observed_places(*args)
    assert _sky_mas(a1, z1, a2, z2).max() < 0.001
    assert seen[-1] == ("star places", 2000, 2000) and len(seen) == 7


def test_unique_counts_is_numpys_unique_for_sorted_and_unsorted_values():
    rng = np.random.default_rng(11)
    for values in (
        np.sort(rng.integers(0, 40, 5000)),  # a session's days: in order, the fast path
        rng.integers(0, 40, 5000),  # out of order: numpy's sort
        np.floor(np.sort(rng.uniform(0.0, 50.0, 3000))),  # grid nodes of ordered times
        np.array([7]),
    ):
        want = np.unique(values, return_inverse=True, return_counts=True)
        got = astrometry._unique_counts(values)
        for w, g in zip(want, got, strict=True):
            assert np.array_equal(w.ravel(), g) and w.dtype == g.dtype


def test_observed_places_bits_do_not_depend_on_the_row_order():
    """Rows in time order take the neighbour-comparison path of the grid bookkeeping, shuffled
    rows numpy's sort: in one chunk both give the same bits (each row's place depends only on
    its own arguments and on which rows share its grid interval)."""
    case = _atco13_cases(3000, seed=9)
    args = [case[k] for k in ATCO13_ARGS]
    t = args[ATCO13_ARGS.index("utc1")] + args[ATCO13_ARGS.index("utc2")]
    order = np.argsort(t, kind="stable")
    a_sorted, z_sorted = astrometry.observed_places(*(x[order] for x in args))
    a, z = astrometry.observed_places(*args)
    assert a_sorted.tobytes() == a[order].tobytes() and z_sorted.tobytes() == z[order].tobytes()


def test_earth_orientation_flags_from_the_ranks():
    utc = np.array(
        ["1960-01-01", "1990-06-01T12:00", "2024-03-01", "2027-05-01", "2040-01-01"],
        dtype="datetime64[ns]",
    )
    dut1, xp, yp, flags = earth_orientation(utc)
    d2, x2, y2, rank, outside = astrometry._earth_orientation_ranks(utc)
    assert list(flags) == ["outside", "final", "final", "predicted", "outside"]
    assert np.array_equal(outside, flags == "outside")
    inside = ~outside
    assert np.array_equal(flags[inside], astrometry._EOP_BY_RANK[rank[inside]])
    assert dut1.tobytes() == d2.tobytes() and xp.tobytes() == x2.tobytes()
