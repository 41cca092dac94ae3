"""A pointing engineer's workflow on fixed mounts (issue 24): the mount kind, sessions whose
times are indices and their sky check, masks, the star listing and TPOINT's figures.

Data: the MMT run tests/data/k_and_e.dat (80 stars, no sidereal times: index times), the
AuxTel runs of ../shared/validation/auxtel (skipped when absent, as tests/test_tpoint_models.py)
with TPOINT's published models, and simulated fixed-mount sessions
(benchmarks/sky_check_false_alarms.py).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from inscal_fg.checks import fit_residuals
from inscal_fg.compare import main as compare_main
from inscal_fg.frames import THEODOLITE_PARAMS, Model

from inscal_fg import factors, sky_checks, tpoint

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_tpoint_models import AUXTEL, PUBLISHED, _published  # noqa: E402

from benchmarks.sky_check_false_alarms import fixed_mount_session  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
KE = DATA / "k_and_e.dat"
INS_WORDS = ("INS", "ins_model", "deck-theodolite")


def _run(capsys, argv):
    rc = compare_main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _ke(tmp_path, capsys, *extra):
    js = tmp_path / "r.json"
    rc, out, err = _run(capsys, [KE, "--azimuth-zero", "south", "--methods", "factor_graph",
                                 "--json", js, *extra])  # fmt: skip
    return rc, out, err, (json.loads(js.read_text()) if js.is_file() else None)


# --------------------------------------------------------------------------------------------
# the mount kind and the index times
# --------------------------------------------------------------------------------------------
def test_indat_session_is_a_fixed_mount_with_index_times():
    s = tpoint.read_indat(KE, azimuth_zero="south")
    assert (s.mount, s.times, s.index_times) == ("fixed", "index", True)
    assert s.subset(np.arange(10)).index_times  # a subset keeps it
    assert list(s.extra["indat_record"][:3]) == [1, 2, 3]


def test_fixed_mount_json_table_and_checks(tmp_path, capsys):
    rc, out, err, obj = _ke(tmp_path, capsys)
    assert rc == 0, err
    assert obj["mount"] == "fixed" and obj["sessions"][0]["mount"] == "fixed"
    assert obj["sessions"][0]["times"] == "index"
    items = obj["checks"]["items"]
    assert items["whiteness"]["status"] == "not_applicable"  # no test over indices
    assert items["passes"]["status"] == "not_applicable"
    assert items["sky_structure"]["status"] == "passed"
    assert obj["checks"]["all_passed"] and out.startswith("checks: all passed")
    assert "fixed mount" in out and "INS model" not in out and "random-walk" not in out
    text = json.dumps(obj["checks"])
    assert "--random-walk" not in text and "INS" not in text


def test_ship_session_is_a_ship_and_keeps_its_checks(tmp_path, capsys):
    js = tmp_path / "r.json"
    rc, out, err = _run(capsys, ["--methods", "factor_graph", "--json", js])  # the example
    assert rc == 0, err
    obj = json.loads(js.read_text())
    assert obj["mount"] == "ship" and obj["sessions"][0]["times"] == "seconds"
    assert "sky_structure" not in obj["checks"]["items"] and "INS model" in " ".join(out.split())


@pytest.mark.parametrize("extra", [["--random-walk", "h=0.2"], ["--random-walk", "auto"],
                                   ["--random-walk", "auto", "k2"]])  # fmt: skip
def test_random_walk_on_index_times_is_refused_in_one_line(tmp_path, capsys, extra):
    argv = [KE, "--azimuth-zero", "south"]
    if extra[-1] == "k2":  # a joint run of two copies of the night
        (tmp_path / "k2.dat").write_bytes(KE.read_bytes())
        argv.insert(1, tmp_path / "k2.dat")
        extra = extra[:-1]
    rc, out, err = _run(capsys, argv + extra)
    lines = err.strip().splitlines()
    assert rc == 2 and out == "" and len(lines) == 1
    assert lines[0].startswith("error: ") and "--random-walk" in lines[0]
    assert "observation indices" in lines[0]


def test_joint_fixed_mount_run_gets_the_sky_check(tmp_path, capsys):
    k2 = tmp_path / "k2.dat"
    k2.write_bytes(KE.read_bytes())
    js = tmp_path / "j.json"
    rc, out, err = _run(capsys, [KE, k2, "--azimuth-zero", "south", "--json", js])
    assert rc == 0, err
    obj = json.loads(js.read_text())
    items = obj["checks"]["items"]
    assert obj["mount"] == "fixed" and [s["mount"] for s in obj["sessions"]] == ["fixed"] * 2
    assert items["whiteness"]["status"] == "not_applicable"
    assert items["sky_structure"]["status"] == "passed"
    assert [g["session"] for g in items["sky_structure"]["groups"]] == [1, 2]
    assert obj["checks"]["all_passed"] and "random-walk" not in out
    assert "fixed mount" in out and re.search(r"\bINS\b", out) is None


def test_joint_fixed_mount_report_lists_every_sessions_stars(tmp_path, capsys):
    """A joint fixed-mount run's report has the star listing, as a single run's: every record
    of every session, numbered by session, the same rows as ``--list-stars`` prints."""
    k2 = tmp_path / "k2.dat"
    k2.write_bytes(KE.read_bytes())
    page = tmp_path / "j.html"
    rc, out, err = _run(capsys, [KE, k2, "--azimuth-zero", "south", "--report", page,
                                 "--list-stars"])  # fmt: skip
    assert rc == 0, err
    html = page.read_text()
    rows = re.findall(r'data-record="(\d+)" data-session="(\d+)"', html)
    assert len(rows) == 160 and {s for _, s in rows} == {"1", "2"}
    assert rows[0] == ("1", "1") and rows[-1] == ("80", "2")
    flagged_page = html.count('<tr class="flagged"')
    flagged_text = re.search(r"(\d+) stars, (\d+) flagged", out)
    assert flagged_text and int(flagged_text.group(1)) == 160
    assert flagged_page == int(flagged_text.group(2))


# --------------------------------------------------------------------------------------------
# the sky check
# --------------------------------------------------------------------------------------------
def _sky(seed, extra=None, params=THEODOLITE_PARAMS):
    s, _ = fixed_mount_session(seed, extra=extra)
    est = factors.solve(s, Model("euler", tuple(params)))
    return sky_checks.check_sky(s, fit_residuals(s, est), est.model.params)


@pytest.mark.parametrize("term", ["HESA2", "HSCA3", "HECA"])
def test_sky_check_names_a_missing_harmonic(term):
    c = _sky(3, {term: 3.0})
    assert c.status == "failed" and c.details["terms"][0] == term, c.message
    assert term in c.advice and "--params" in c.advice
    # with the term in the model it passes again
    assert _sky(3, {term: 3.0}, THEODOLITE_PARAMS + (term,)).status == "passed"


def test_sky_check_false_alarms_are_rare():
    """40 seeded right-model sessions (the benchmark's 1000: 0.4 %): at most 2 fail, where a
    check at its 0.5 % family level fails on 2 or fewer of 40 with probability 0.9999."""
    failed = [seed for seed in range(24000, 24040) if _sky(seed).failed]
    assert len(failed) <= 2, failed


def test_sky_check_leaves_out_terms_the_model_already_spans():
    c = _sky(5)
    assert "HECE" in c.details["not_tested"]  # dE = cos E: the model's tf
    assert "HECE2" in c.details["not_tested"]  # over 15-85 deg: h, tf and tx span it
    assert c.statistic["tested"] + len(c.details["not_tested"]) == 24


# --------------------------------------------------------------------------------------------
# the AuxTel runs: TPOINT's models pass, the basic one is told which term to add
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", sorted(PUBLISHED))
def test_auxtel_runs_with_tpoint_models(tmp_path, capsys, key):
    data, mod = _published(key)
    if not (AUXTEL / data).is_file():
        pytest.skip("validation data absent")
    mfile, js = tmp_path / "m.mod", tmp_path / "r.json"
    tpoint.write_model(mfile, mod)
    rc, out, err = _run(capsys, [AUXTEL / data, "--model", mfile, "--methods", "factor_graph",
                                 "--json", js])  # fmt: skip
    assert rc == 0, err
    obj = json.loads(js.read_text())
    assert "random-walk" not in out and "--random-walk" not in json.dumps(obj["checks"])
    if key == "20220406_basic":  # TPOINT's basic model: the sky check names HESA3, which
        sky = obj["checks"]["items"]["sky_structure"]  # TPOINT's FAUTO model has
        assert sky["status"] == "failed" and "HESA3" in sky["terms"]
    else:
        assert obj["checks"]["all_passed"], obj["checks"]["summary"]


# --------------------------------------------------------------------------------------------
# masks
# --------------------------------------------------------------------------------------------
def _with_masked_line(tmp_path, record):
    lines = KE.read_text().splitlines(keepends=True)
    first = next(i for i, ln in enumerate(lines) if ln[:1].isdigit())
    lines[first + record - 1] = "; " + lines[first + record - 1]
    p = tmp_path / "masked.dat"
    p.write_text("".join(lines))
    return p


def test_mask_and_unmask(tmp_path, capsys):
    outs = ["--save-calibration", tmp_path / "c.json", "--save-tpoint-model", tmp_path / "o.mod"]
    rc, out, err, obj = _ke(tmp_path, capsys, "--mask", "3,17", *outs)
    assert rc == 0, err
    assert obj["masks"] == {"masked": [3, 17], "unmasked": [], "file_masked": [],
                            "records_used": 78}  # fmt: skip
    assert obj["session"]["rows"] == 78
    cal = json.loads((tmp_path / "c.json").read_text())
    assert cal["mount"] == "fixed" and cal["masks"]["masked"] == [3, 17]
    assert not any(w in " ".join(cal["notes"]) for w in INS_WORDS[:1])
    mod = tpoint.read_model(tmp_path / "o.mod")
    assert mod.n_obs == 78 and "(masked: 3,17)" in mod.caption
    # a file's own ';' line keeps its record number, and --unmask brings it back
    p = _with_masked_line(tmp_path, 5)
    s = tpoint.read_indat(p)
    assert s.n == 79 and 5 not in list(s.extra["indat_record"])
    js = tmp_path / "u.json"
    rc, out, err = _run(capsys, [p, "--unmask", "5", "--mask", "6", "--json", js, "--quiet"])
    assert rc == 0, err
    m = json.loads(js.read_text())["masks"]
    assert m == {"masked": [6], "unmasked": [5], "file_masked": [], "records_used": 79}


@pytest.mark.parametrize(
    "args, what",
    [
        (["--mask", "0"], "'0' is not a record number"),
        (["--mask", "3,x"], "'x' is not a record number"),
        (["--mask", "81"], "no record 81 (the file has records 1-80)"),
        (["--unmask", "4"], "record 4 is not masked in the file"),
        (["--mask", "4", "--unmask", "4"], "given in both"),
    ],
)
def test_bad_record_numbers_one_line_exit_2(tmp_path, capsys, args, what):
    rc, out, err = _run(capsys, [KE, *args])
    lines = err.strip().splitlines()
    assert rc == 2 and out == "" and len(lines) == 1 and what in lines[0], err


def test_csv_mask_is_the_data_row(tmp_path, capsys):
    js = tmp_path / "r.json"
    rc, out, err = _run(
        capsys, ["--mask", "1", "--methods", "factor_graph", "--json", js, "--quiet"]
    )  # fmt: skip  (the bundled example)
    assert rc == 0, err
    obj = json.loads(js.read_text())
    assert obj["masks"]["masked"] == [1] and obj["session"]["rows"] == 2999


def test_model_header_star_count_warning(tmp_path, capsys):
    mfile = tmp_path / "m.mod"
    mfile.write_text("ke\nT   16   1.0    0.000   0.0000\n  IA  0.0 0.1\n  IE  0.0 0.1\nEND\n")
    rc, out, err, _ = _ke(tmp_path, capsys, "--model", mfile, "--robust", "none")
    warn = [ln for ln in err.splitlines() if "header counts" in ln]
    assert rc == 0 and len(warn) == 1
    assert "16 stars, this fit uses 80 records" in warn[0] and "64 more" in warn[0]
    rc, out, err, _ = _ke(tmp_path, capsys, "--model", mfile, "--mask",
                          ",".join(str(i) for i in range(17, 81)), "--robust", "none")  # fmt: skip
    assert rc == 0 and "header counts" not in err


def test_model_header_star_count_warning_in_a_joint_run(tmp_path, capsys):
    """Two nights with one night's .mod: no warning when its header counts one session's
    records (or all), one line naming each session's count when it counts neither."""
    k2 = tmp_path / "k2.dat"
    k2.write_bytes(KE.read_bytes())
    for count, warned in ((16, True), (80, False), (160, False)):
        mfile = tmp_path / f"m{count}.mod"
        mfile.write_text(
            f"ke\nT   {count}   1.0    0.000   0.0000\n  IA  0.0 0.1\n  IE  0.0 0.1\nEND\n"
        )
        rc, out, err = _run(capsys, [KE, k2, "--azimuth-zero", "south", "--model", mfile,
                                     "--robust", "none", "--methods", "factor_graph"])  # fmt: skip
        warn = [ln for ln in err.splitlines() if "header counts" in ln]
        assert rc == 0 and len(warn) == int(warned), err
        if warned:
            assert "16 stars, this fit uses 160 records (session 1 80, session 2 80)" in warn[0]
            assert "144 more" in warn[0]


# --------------------------------------------------------------------------------------------
# the star listing and the figures
# --------------------------------------------------------------------------------------------
def test_list_stars(tmp_path, capsys):
    rc, out, err, obj = _ke(tmp_path, capsys, "--list-stars", "--mask", "2")
    assert rc == 0, err
    listing = out[out.index("stars (residuals") :].splitlines()
    rows = [ln for ln in listing[3:-1] if ln.strip()[:1].isdigit()]
    assert len(rows) == 79 and rows[0].split()[0] == "1" and rows[1].split()[0] == "3"
    flagged = sum(ln.endswith(" *") for ln in rows)
    assert listing[-1] == f"79 stars, {flagged} flagged beyond 3 sigma" and flagged <= 1
    # an outlier of 30 arcsec is flagged (kept by --robust none)
    lines = KE.read_text().splitlines(keepends=True)
    first = next(i for i, ln in enumerate(lines) if ln[:1].isdigit())
    f = lines[first + 9].split()
    f[1] = f"{float(f[1]) + 30 / 3600:.10f}"
    lines[first + 9] = " ".join(f) + "\n"
    p = tmp_path / "out.dat"
    p.write_text("".join(lines))
    rc, out, err = _run(capsys, [p, "--azimuth-zero", "south", "--robust", "none",
                                 "--methods", "factor_graph", "--list-stars"])  # fmt: skip
    flagged = [ln for ln in out.splitlines() if ln.endswith(" *")]
    assert [ln.split()[0] for ln in flagged] == ["10"]


def test_plot_folder_and_report_have_the_pointing_figure(tmp_path, capsys):
    rc, out, err, _ = _ke(tmp_path, capsys, "--plot", tmp_path / "figs", "--report",
                          tmp_path / "r.html")  # fmt: skip
    assert rc == 0, err
    png = (tmp_path / "figs" / "pointing.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 30_000
    page = (tmp_path / "r.html").read_text()
    assert 'id="fig-pointing"' in page and 'id="stars-table"' in page
    assert page.count('<tr class="') >= 80


# --------------------------------------------------------------------------------------------
# a CSV session without INS columns is a fixed mount
# --------------------------------------------------------------------------------------------
CSV_COLUMNS = ("t_s", "theo_az_deg", "theo_el_deg", "ref_az_deg", "ref_el_deg")


def _fixed_csv(path: Path, s, rows: slice = slice(None), extra: dict | None = None) -> Path:
    """The simulated fixed-mount session ``s`` as a CSV file with no INS column."""
    cols = {
        "t_s": s.t_s,
        "theo_az_deg": np.degrees(s.theo_az),
        "theo_el_deg": np.degrees(s.theo_el),
        "ref_az_deg": np.degrees(s.ref_az),
        "ref_el_deg": np.degrees(s.ref_el),
        **(extra or {}),
    }
    idx = np.arange(s.n)[rows]
    lines = [",".join(cols)] + [",".join(repr(float(cols[c][i])) for c in cols) for i in idx]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_csv_without_ins_columns_is_a_fixed_mount_fitted_as_the_session(tmp_path, capsys):
    """The same sightings as the in-memory fixed-mount session give the same fit from a CSV
    without INS columns (attitude read as zero), and every output says fixed mount: the mount
    of the session and of the JSON, the table's header without INS words, the mount's terms
    by default (THEODOLITE_PARAMS), and the checks that apply to a mount with real times."""
    from inscal_fg.session import read_session

    s, _ = fixed_mount_session(5, n=120)
    csv = _fixed_csv(tmp_path / "fixed.csv", s)
    got = read_session(csv)
    assert (got.mount, got.no_ins, got.times) == ("fixed", True, "seconds")
    assert got.subset(np.arange(5)).mount == "fixed"  # a subset keeps it
    assert not np.any(got.roll) and not np.any(got.pitch) and not np.any(got.heading)
    assert got.warnings == []  # an all-zero heading is no "radians by mistake"
    model = Model("euler", THEODOLITE_PARAMS)
    want = factors.solve(s, model)
    js = tmp_path / "r.json"
    rc, out, err = _run(capsys, [csv, "--methods", "factor_graph", "--json", js])
    assert rc == 0, err
    obj = json.loads(js.read_text())
    assert obj["mount"] == "fixed" and obj["sessions"][0]["mount"] == "fixed"
    assert obj["model"]["params"] == list(THEODOLITE_PARAMS)
    fg = obj["estimators"]["factor_graph"]["params"]
    for j, p in enumerate(THEODOLITE_PARAMS):
        assert fg[p]["value"] == pytest.approx(want.x[j] / factors.ARCSEC, abs=1e-6)
    assert "fixed mount" in out and not any(w in out for w in INS_WORDS)
    assert obj["checks"]["items"]["ins_model"]["status"] == "not_applicable"
    assert obj["checks"]["items"]["whiteness"]["status"] != "not_applicable"  # real times


def test_joint_run_of_two_csv_fixed_mount_nights(tmp_path, capsys):
    """Two CSV nights of one fixed mount: a joint run of a fixed mount, the mount's terms."""
    s, _ = fixed_mount_session(5, n=120)
    a = _fixed_csv(tmp_path / "n1.csv", s, slice(0, 60))
    b = _fixed_csv(tmp_path / "n2.csv", s, slice(60, None))
    js = tmp_path / "j.json"
    rc, out, err = _run(capsys, [a, b, "--methods", "factor_graph", "--json", js])
    assert rc == 0, err
    obj = json.loads(js.read_text())
    assert obj["mount"] == "fixed" and [e["mount"] for e in obj["sessions"]] == ["fixed"] * 2
    assert obj["model"]["params"] == list(THEODOLITE_PARAMS) and "fixed mount" in out


@pytest.mark.parametrize("kind", ["one INS column", "rates without INS"])
def test_partial_ins_columns_are_refused_in_one_line(tmp_path, capsys, kind):
    """All three INS columns or none: one or two of them, or rate columns without them, is
    one line naming the file, row 1 and the column, exit 2."""
    s, _ = fixed_mount_session(5, n=40)
    if kind == "one INS column":
        extra, col = {"ins_roll_deg": np.zeros(s.n)}, "ins_pitch_deg"
    else:
        rates = ("ins_roll_rate_dps", "ins_pitch_rate_dps", "ins_heading_rate_dps")
        extra, col = {c: np.zeros(s.n) for c in rates}, rates[0]
    csv = _fixed_csv(tmp_path / "p.csv", s, extra=extra)
    rc, out, err = _run(capsys, [csv, "--json", tmp_path / "r.json"])
    lines = err.strip().splitlines()
    assert rc == 2 and out == "" and len(lines) == 1 and not (tmp_path / "r.json").exists()
    assert lines[0].startswith(f"error: {csv}:1:{col}: ")
