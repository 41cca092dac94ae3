"""The bundled catalogue: every star resolves, binaries warn, places match Hipparcos-2."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from inscal_fg.catalog import UnknownStarError, _key, all_stars, resolve_star

ROOT = Path(__file__).resolve().parents[1]

# Verbatim records of hip2.dat (Hipparcos new reduction, CDS I/311; van Leeuwen 2007), epoch
# J1991.25: HIP Sn So Nc RArad DErad Plx pmRA pmDE e_RA e_DE e_Plx e_pmRA e_pmDE Ntr F2 F1 var ic
# Hpmag ... (the first 20 fields).
HIP2_LINES = """\
 11767   5 0 1  0.6622851337  1.5579531082    7.54    44.48   -11.85   0.09   0.10   0.11   0.11   0.13 127  1.08  2    0.0    0  2.1077
 32349   0 4 1  1.7678185359 -0.2916993748  379.21  -546.01 -1223.07   1.21   1.04   1.58   1.33   1.24  47  0.00  0    0.0    0 -1.0876
 37279  75 4 1  2.0041134442  0.0912372189  284.56  -714.59 -1036.80   0.98   0.55   1.26   2.06   1.15  53 23.91  1    0.0    0  0.4607
 71683  95 3 1  3.8383352142 -1.0617735850  754.81 -3679.25   473.67   3.07   2.46   4.11   3.89   3.24 136 99.00  0    0.0    0  0.1373
 91262   1 0 1  4.8735545728  0.6768909262  130.23   200.94   286.23   0.26   0.28   0.36   0.32   0.40  98 -0.14  0    1.8    0  0.0868
"""  # noqa: E501

MAS = np.pi / (180 * 3600e3)


def test_58_stars_57_numbered_plus_polaris():
    stars = all_stars()
    assert len(stars) == 58
    assert sorted(s.nav for s in stars) == list(range(0, 58))
    assert resolve_star("Polaris").nav == 0
    assert len({s.hip for s in stars}) == 58


@pytest.mark.parametrize("star", all_stars(), ids=lambda s: s.name)
def test_every_star_resolves(star):
    assert resolve_star(star.name) is star
    assert resolve_star(star.name.upper()) is star
    assert resolve_star(f"  {star.name.lower()} ") is star
    assert resolve_star(f"HIP {star.hip}") is star
    assert resolve_star(f"hip{star.hip}") is star
    assert resolve_star(str(star.hip)) is star
    assert resolve_star(star.hip) is star
    for alias in star.aliases:
        assert resolve_star(alias) is star
    assert -90.0 <= star.dec_deg <= 90.0 and 0.0 <= star.ra_deg < 360.0
    assert star.parallax_mas > 0.0
    assert star.hpmag < 3.5  # all navigational stars are bright


def test_no_alias_belongs_to_two_stars():
    seen: dict[str, str] = {}
    for s in all_stars():
        for n in (s.name, *s.aliases):
            assert seen.setdefault(_key(n), s.name) == s.name, n


def test_binary_warning_on_the_three_binaries_only():
    warned = {s.name for s in all_stars() if s.binary_warning}
    assert warned == {"Sirius", "Procyon", "Rigil Kentaurus"}
    w = resolve_star("sirius").binary_warning
    assert "binary" in w and "arcsec" in w
    assert resolve_star("Rigil Kent.").binary_warning is not None


def test_unknown_star_says_what_to_do():
    with pytest.raises(KeyError) as e:
        resolve_star("Siruis")
    assert "did you mean Sirius" in str(e.value) and "ra_deg" in str(e.value)
    with pytest.raises(UnknownStarError, match="HIP 1 is not in the bundled catalogue"):
        resolve_star("HIP 1")
    assert str(e.value).startswith("star 'Siruis'")  # plain message, not KeyError's repr


def _straight_line_j2000(rec: list[str]) -> tuple[float, float]:
    """Independent propagation: the star moves on a straight line in space at constant
    velocity (rv = 0 at J1991.25) for 8.75 Julian years; no light-time refinements."""
    ra, dec = float(rec[4]), float(rec[5])
    plx, pmra, pmdec = float(rec[6]), float(rec[7]), float(rec[8])
    r = 1.0 / (plx * MAS)  # distance in AU
    u = np.array([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    e_ra = np.array([-np.sin(ra), np.cos(ra), 0.0])
    e_dec = np.array([-np.sin(dec) * np.cos(ra), -np.sin(dec) * np.sin(ra), np.cos(dec)])
    v = r * (pmra * MAS * e_ra + pmdec * MAS * e_dec)  # AU per year
    p = r * u + v * 8.75
    return np.degrees(np.arctan2(p[1], p[0])) % 360.0, np.degrees(
        np.arcsin(p[2] / np.linalg.norm(p))
    )


def test_places_are_hip2_carried_to_j2000():
    for line in HIP2_LINES.splitlines():
        rec = line.split()
        star = resolve_star(rec[0])
        ra, dec = _straight_line_j2000(rec)
        d_ra = (star.ra_deg - ra) * np.cos(np.radians(dec)) * 3.6e6  # mas
        d_dec = (star.dec_deg - dec) * 3.6e6
        assert abs(d_ra) < 0.01 and abs(d_dec) < 0.01, (star.name, d_ra, d_dec)
        # and the J1991.25 place differs by the 8.75 years of motion (the test can fail)
        moved = np.hypot(float(rec[7]), float(rec[8])) * 8.75
        d0 = np.hypot(
            (star.ra_deg - np.degrees(float(rec[4]))) * np.cos(float(rec[5])),
            star.dec_deg - np.degrees(float(rec[5])),
        )
        assert d0 * 3.6e6 == pytest.approx(moved, rel=0.02, abs=1.0)


def test_make_catalog_script_reproduces_the_file(tmp_path):
    spec = importlib.util.spec_from_file_location("make_catalog", ROOT / "scripts/make_catalog.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    hip2 = tmp_path / "hip2.dat"
    hip2.write_text(HIP2_LINES)
    recs = mod.read_hip2(hip2, {11767, 32349, 37279, 71683, 91262})
    for hip, rec in recs.items():
        p = mod.propagate_to_j2000(rec)
        s = resolve_star(hip)
        assert p["ra_deg"] == pytest.approx(s.ra_deg, abs=1e-9)
        assert p["dec_deg"] == pytest.approx(s.dec_deg, abs=1e-9)
        assert p["pmra_masyr"] == pytest.approx(s.pmra_masyr, abs=1e-3)
        assert p["parallax_mas"] == pytest.approx(s.parallax_mas, abs=1e-3)
