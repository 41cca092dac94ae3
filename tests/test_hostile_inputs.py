"""Issue 16's reproducers, one test each: no input crashes the tool, hangs it or is silently
accepted as nonsense. Every case runs the real entry point (in-process, ``main(argv)``) and
checks the exit code, that stderr is one ``error:`` line naming what the user wrote, and that
no traceback or library warning reaches the user. The GTSAM stack overflow runs in a
subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from inscal_fg.frames import ARCSEC, Model
from inscal_fg.results import Estimate

from inscal_fg import apply, compare, plan

ROOT = Path(__file__).resolve().parents[1]
K_AND_E = ROOT / "tests" / "data" / "k_and_e.dat"
SITE = "+31 41 19.6 2021 8 21 13.0 741 2608.0 0.75"
OBS = "192.3860283 77.3468410111111 -167.2778909 77.3475476"


def _table(n: int = 60, seed: int = 3, span_s: float = 120.0) -> pd.DataFrame:
    """A small session with reference directions (no ERFA needed): readings = reference."""
    rng = np.random.default_rng(seed)
    return pd.DataFrame(
        {
            "t_s": np.linspace(0.0, span_s, n),
            "theo_az_deg": rng.uniform(0, 360, n),
            "theo_el_deg": rng.uniform(20, 70, n),
            "ins_roll_deg": rng.normal(0, 3, n),
            "ins_pitch_deg": rng.normal(0, 2, n),
            "ins_heading_deg": rng.uniform(0, 360, n),
            "ref_az_deg": rng.uniform(0, 360, n),
            "ref_el_deg": rng.uniform(20, 70, n),
        }
    )


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("hostile")


def _csv(folder: Path, name: str, df: pd.DataFrame) -> str:
    p = folder / name
    df.to_csv(p, index=False)
    return str(p)


def _error(capsys, code: int, rc: int) -> str:
    err = capsys.readouterr().err
    assert rc == code, err
    assert "Traceback" not in err and "numerical" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and len(err.strip().splitlines()) <= 2, err
    return lines[0]


# ---- 1. tiny or huge numbers that used to pass validation ----------------------------------
def test_tiny_sigma_in_a_session_is_refused_with_its_row(folder, capsys):
    df = _table()
    df["sigma_az_arcsec"] = 3.0
    df["sigma_el_arcsec"] = 3.0
    df.loc[5, "sigma_el_arcsec"] = 1e-300
    path = _csv(folder, "sig.csv", df)
    msg = _error(capsys, 2, compare.main([path, "--quiet"]))
    assert ":7:sigma_el_arcsec: 1e-300 is outside [0.001, 36000]" in msg


def _dominated_session(folder: Path, name: str, columns: str, sigma: float = 3.0) -> str:
    """A simulated 200-sighting cruise session with sigma columns ``sigma``; the sighting in file
    row 7 has the ``columns`` (comma-separated; "": none, the reference) at 1e-3 arcsec."""
    from inscal_fg.simulate import preset, simulate, write_session

    table, truth = simulate(preset("cruise", n=200, drift_arcsec_per_sqrt_s={}), 5)
    table["sigma_az_arcsec"] = sigma
    table["sigma_el_arcsec"] = sigma
    for column in filter(None, columns.split(",")):
        table.loc[5, column] = 1e-3
    path = folder / name
    write_session(table, truth, str(path), force=True)
    return str(path)


def _factor_graph_run(folder: Path, path: str) -> tuple[int, dict]:
    out = folder / (Path(path).stem + ".json")
    rc = compare.main([path, "--quiet", "--methods", "factor_graph", "--json", str(out)])
    return rc, json.loads(out.read_text())["estimators"]["factor_graph"]


@pytest.mark.parametrize("column", ["sigma_el_arcsec", "sigma_az_arcsec"])
def test_one_tiny_sigma_among_200_is_solved_not_called_undetermined(folder, capsys, column):
    """Issue 16 class 1: one sighting at 1e-3 arcsec among 200 at 3 arcsec gave exit 3 "a
    combination is not determined" (sigma_el) or every parameter undetermined (sigma_az): the
    null test saw the weights, not the geometry, and Cholesky lost the weak directions. What
    is undetermined depends on the geometry only: the same as without the tiny sigma."""
    rc_ref, ref = _factor_graph_run(folder, _dominated_session(folder, "ref.csv", ""))
    rc, fg = _factor_graph_run(folder, _dominated_session(folder, f"{column}.csv", column))
    err = capsys.readouterr().err
    assert rc_ref == 0 and rc == 0, err
    assert "Traceback" not in err and "not determined" not in err, err
    status = {k: v["status"] for k, v in fg["params"].items()}
    assert status == {k: v["status"] for k, v in ref["params"].items()}
    assert [k for k, v in status.items() if v == "undetermined"] == ["droll", "tilt_stbd"]
    for v in fg["params"].values():
        assert v["status"] == "undetermined" or 0 < v["sigma"] < 1e3


def test_a_sigma_that_swamps_double_precision_is_named_with_its_row(folder, capsys):
    """Where the weight ratio (1e-3 against 1000 arcsec on both components: ~1e12) leaves even
    QR singular, the message says which sighting's sigma dominates, not "not determined".
    (At 300 arcsec, ~1e11, QR was singular only with tilt_stbd as the gauge; with droll held,
    factors.gauge_order, it solves, every term weak with sigmas of 1e3-2e4 arcsec.)"""
    path = _dominated_session(folder, "swamp.csv", "sigma_az_arcsec,sigma_el_arcsec", 1000.0)
    msg = _error(capsys, 3, compare.main([path, "--quiet", "--methods", "factor_graph"]))
    assert "swamp.csv:7:sigma_az_arcsec: 0.001 dominates the fit" in msg
    assert "not determined" not in msg


@pytest.mark.parametrize(
    "prior, says", [("h=0+-1e-300", "below 0.001"), ("c=1+-1e300", "constrains nothing")]
)
def test_extreme_prior_sigmas_are_refused(folder, capsys, prior, says):
    path = _csv(folder, "ok.csv", _table())
    msg = _error(capsys, 2, compare.main([path, "--quiet", "--prior", prior]))
    assert msg.startswith(f"error: --prior {prior.split('=')[0]}: sigma") and says in msg


def test_prior_value_beyond_ten_degrees_is_refused(folder, capsys):
    path = _csv(folder, "ok.csv", _table())
    msg = _error(capsys, 2, compare.main([path, "--quiet", "--prior", "g=1e9+-1"]))
    assert "--prior g: value: 1e+09 is outside [-36000, 36000]" in msg


def test_tpoint_at_elevation_zero_with_a_random_walk_is_not_a_bug(folder, capsys):
    # sidereal times on the lines: a random walk needs times (on index times it is refused)
    obs = [f"{a} 0.0 {a + 0.01} 0.0 1 {i} 0" for i, a in enumerate(range(0, 360, 9))]
    lines = ["caption", ": ALTAZ", SITE] + obs
    path = folder / "el0.dat"
    path.write_text("\n".join(lines) + "\n")
    rc = compare.main([str(path), "--quiet", "--random-walk", "g=0.05"])
    msg = _error(capsys, 3, rc)
    # the one solver's words, as for constants: the file's first bad row, the horizon
    assert "el0.dat:4: non-finite residual" in msg and "horizon" in msg


@pytest.mark.parametrize("methods", ["factor_graph", "ekf", "kalman_paper,ekf"])
def test_one_sighting_at_the_horizon_with_a_cot_e_term_is_named_by_every_method(
    folder, capsys, methods
):
    """Fuzz case 4356 of seed 37: a TPOINT run with one sighting at elevation 0 and the default
    terms (tx: cot E, infinite there). The factor graph refused it with a message that said
    only "the zenith"; the EKF ran on an infinite row, printed numpy's warnings and reported a
    6444-arcsec RMS as "ok". Both now name the row and the horizon, exit 3, no warning."""
    obs = [
        f"{a:.4f} {e:.4f} {a + 0.01:.4f} {e:.4f}"
        for a, e in zip(
            range(5, 360, 30), [20, 35, 50, 65, 80, 30, 45, 60, 75, 25, 40, 55], strict=True
        )
    ]
    lines = ["caption", ": ALTAZ", SITE] + obs[:6] + ["136.5575 0 136.5675 0"] + obs[6:]
    path = folder / "horizon.dat"
    path.write_text("\n".join(lines) + "\n")
    rc = compare.main([str(path), "--quiet", "--methods", methods])
    msg = _error(capsys, 3, rc)
    assert "rows 10:" in msg and "horizon" in msg and "cot E" in msg, msg  # line 10 of the file


# ---- 2. random-walk knots are bounded before anything is allocated --------------------------
@pytest.mark.parametrize("knot", ["1e-9", "5e-324", "0", "-1", "inf", "nan"])
def test_absurd_knot_spacings_are_refused(folder, capsys, knot):
    path = _csv(folder, "ok.csv", _table())
    rc = compare.main([path, "--quiet", "--random-walk", "g=0.05", "--knot-s", knot])
    assert "--knot-s" in _error(capsys, 2, rc)


def test_a_time_jump_of_1e9_s_is_refused_by_the_knot_bound_not_memory(folder, capsys):
    df = _table()
    df.loc[30:, "t_s"] += 1e9
    path = _csv(folder, "jump.csv", df)
    rc = compare.main([path, "--quiet", "--methods", "factor_graph", "--random-walk", "g=0.05"])
    msg = _error(capsys, 2, rc)
    assert "exceed the bound of 20000 knot variables" in msg and "INSCAL_FG_MAX_KNOTS" in msg


def test_the_knot_spacing_that_crashed_gtsam_is_refused_in_a_subprocess(folder):
    """--knot-s 1e-3 on a 2-minute session (120,000 knots) overflowed the C stack inside
    GTSAM's recursive elimination of the knot chain (segfault, exit -11). The knot bound
    refuses it before a variable is made."""
    path = _csv(folder, "two_min.csv", _table(span_s=120.0))
    r = subprocess.run(
        [sys.executable, "-m", "inscal_fg.compare", path, "--quiet", "--methods",
         "factor_graph", "--random-walk", "g=0.05", "--knot-s", "1e-3"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, (r.returncode, r.stderr)
    errors = [ln for ln in r.stderr.splitlines() if not ln.startswith("warning:")]
    assert len(errors) == 1 and "--knot-s 0.01 or more" in errors[0], r.stderr


def test_the_knot_bound_can_be_raised_but_not_past_the_stack_limit(monkeypatch):
    from inscal_fg import limits

    monkeypatch.setenv(limits.MAX_KNOTS_ENV, "1000000")
    assert limits.max_knots() == limits.GTSAM_CHAIN_LIMIT
    monkeypatch.setenv(limits.MAX_KNOTS_ENV, "lots")
    with pytest.raises(limits.InputError, match="whole number"):
        limits.max_knots()


# ---- 3. plan -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv, says",
    [
        (["--seed", "-1"], "--seed -1"),
        (["--rate-hz", "inf"], "rate_hz = inf"),
        (["--pass-s", "inf"], "pass_duration_s = inf"),
        (["--duration-s", "inf"], "--duration-s: inf"),
        (["--duration-s", "1e12"], "--duration-s: 1e+12"),
        (["--slew-s", "nan"], "slew_s = nan"),
        (["--set", "utc_start=yesterday"], "utc_start = 'yesterday'"),
        (["--sigma-arcsec", "1e-300"], "--sigma-arcsec: 1e-300"),
        (["--prior", "c=1+-1e-300"], "--prior c: sigma"),
        (["--set", "sky=fixed", "--set", "ref_el_deg=95"], "ref_el_deg = 95 is outside"),
        (["--headings", "a,b"], "--headings:"),
        (["--n", "100000000"], "INSCAL_FG_MAX_ROWS"),
        # fuzz cases 1325 and 13413 of the classic run with seed 43 (exit 1, KeyError)
        (["--n", "200", "--set", "ins_model=+-"], "--set ins_model=+-: not an INS model"),
        (["--n", "200", "--set", "ins_model=1"], "use one of euler, level"),
    ],
)
def test_plan_refuses_nonsense_in_one_line(capsys, argv, says):
    msg = _error(capsys, 2, plan.main(argv))
    assert says in msg
    assert "2:ref_el_deg" not in msg  # no row or column the user never wrote


def test_plan_never_overwrites_its_own_input_and_leaves_no_temp_file(tmp_path, capsys):
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"scenario": "paper-heading", "n": 200}))
    before = p.read_bytes()
    msg = _error(capsys, 2, plan.main(["--file", str(p), "--json", str(p)]))
    assert "would overwrite the input" in msg and p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["plan.json"]


# ---- 4. apply: a calibration file's values are checked ---------------------------------------
def _cal(tmp_path: Path, edit) -> tuple[str, str]:
    model = Model("euler", ("droll", "dpitch", "dheading", "h", "g"))
    cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0]) * ARCSEC**2
    est = Estimate(
        method="factor_graph", model=model, x=np.zeros(5), cov=cov, rms_arcsec=1.0, s0=1.0
    )
    cal = apply.calibration_dict(est, None, 10)
    edit(cal)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(cal))  # Infinity/NaN written as Python's json does
    track = tmp_path / "t.csv"
    _table(5)[list(apply.TRACK_COLUMNS)].to_csv(track, index=False)
    return str(path), str(track)


def _neg(cal):
    cal["covariance_arcsec2"] = [[-v for v in r] for r in cal["covariance_arcsec2"]]


@pytest.mark.parametrize(
    "edit, says",
    [
        (lambda c: c.update(fixed=[1, 2]), "fixed: a list is not an object"),
        (lambda c: c["covariance_arcsec2"][0].__setitem__(0, float("inf")), "not finite"),
        (lambda c: c["covariance_arcsec2"][1].__setitem__(1, float("nan")), "not finite"),
        (_neg, "variance of droll < 0"),
        (lambda c: c["params"]["h"].update(value=1e12), "params.h.value: 1e+12 arcsec is beyond"),
    ],
)
def test_apply_refuses_a_calibration_with_nonsense_values(tmp_path, capsys, edit, says):
    cal, track = _cal(tmp_path, edit)
    out = tmp_path / "out.csv"
    msg = _error(capsys, 2, apply.main([cal, track, "--out", str(out)]))
    assert says in msg and not out.exists()


# ---- 5, 6: library warnings and the EKF's internal errors -----------------------------------
def test_five_identical_tpoint_observations_print_no_library_warning(folder, capsys):
    path = folder / "five.dat"
    path.write_text("\n".join(["caption", ": ALTAZ", SITE] + [OBS] * 5) + "\n")
    rc = compare.main([str(path), "--quiet"])
    err = capsys.readouterr().err
    assert rc in (0, 2, 3) and "RuntimeWarning" not in err and "Traceback" not in err, err
    assert "internal error" not in err


# ---- 7. UTC years outside pandas' range ------------------------------------------------------
def test_a_utc_year_outside_the_range_is_refused_not_wrapped(folder, capsys):
    df = _table(5).drop(columns="t_s")
    df.insert(0, "utc", pd.date_range("2026-01-01", periods=5, freq="s").strftime("%FT%T"))
    df.loc[3, "utc"] = "2300-01-01T00:00:00"
    path = _csv(folder, "y2300.csv", df)
    msg = _error(capsys, 2, compare.main([path, "--quiet"]))
    assert ":5:utc: 2300 is outside [1800, 2200]" in msg


# ---- 9. nonsense that used to be accepted ---------------------------------------------------
@pytest.mark.parametrize(
    "site, says",
    [
        ("+31 41 19.6 2021 8 21 -500 741 2608 0.75", "temperature (C) -500"),
        ("+31 41 19.6 2021 8 21 13 741 1e12 0.75", "height (m) 1e+12"),
        ("+31 41 19.6 2021 8 21 13 741 2608 0.75 -1", "wavelength (um) -1"),
        ("+31 41 19.6 -2021 8 21 13 741 2608 0.75", "year -2021"),
    ],
)
def test_tpoint_site_line_nonsense_is_refused(folder, capsys, site, says):
    path = folder / "site.dat"
    path.write_text("\n".join(["caption", ": ALTAZ", site] + [OBS] * 3) + "\n")
    msg = _error(capsys, 2, compare.main([str(path), "--quiet"]))
    assert f"site.dat:3: {says}" in msg


def test_tpoint_sidereal_time_25h_is_refused(folder, capsys):
    path = folder / "lst.dat"
    path.write_text("\n".join(["caption", ": ALTAZ", SITE, OBS + " 25 00 00", OBS]) + "\n")
    assert "sidereal time '25 00 00'" in _error(capsys, 2, compare.main([str(path), "--quiet"]))


@pytest.mark.parametrize("column", ["theo_az_deg", "ins_heading_deg", "ref_az_deg"])
def test_angles_of_1e308_are_refused(folder, capsys, column):
    df = _table(10)
    df.loc[3, column] = 1e308
    path = _csv(folder, f"big_{column}.csv", df)
    msg = _error(capsys, 2, compare.main([path, "--quiet"]))
    assert f":5:{column}: 1e+308 is outside [-36000, 36000]" in msg


@pytest.mark.parametrize("digits", ["\u0661\u0662", "\uff11\uff12"])  # Arabic-Indic, fullwidth
def test_digits_of_other_scripts_are_not_numbers(folder, capsys, digits):
    df = _table(10).astype({"theo_az_deg": str})
    df.loc[3, "theo_az_deg"] = digits
    path = folder / "digits.csv"
    df.to_csv(path, index=False, encoding="utf-8")
    msg = _error(capsys, 2, compare.main([str(path), "--quiet"]))
    assert ":5:theo_az_deg:" in msg and "is not a number" in msg


def test_tpoint_digits_of_other_scripts_are_not_numbers(folder, capsys):
    path = folder / "digits.dat"
    path.write_text("\n".join(["caption", ": ALTAZ", SITE, OBS, "١٩٢ 77.3 -167.2 77.3"]) + "\n")
    assert "digits.dat:5:" in _error(capsys, 2, compare.main([str(path), "--quiet"]))


# ---- 8, 10, 11 are in tests/test_guard.py (outputs, Ctrl-C, argparse) and test_kill.py ------


# ---- found by the fuzz suite -----------------------------------------------------------------
def test_an_empty_session_path_is_bad_input(capsys):
    assert "empty path" in _error(capsys, 2, compare.main(["", "--quiet"]))


def test_drift_fixed_values_are_checked(folder, capsys):
    from inscal_fg import drift

    path = _csv(folder, "ok.csv", _table())
    for fixed, says in (("I=1e9", "--fixed I: unknown parameter"), ("g=1e308", "--fixed g")):
        rc = drift.main([path, "--random-walk", "h=0.05", "--fixed", fixed])
        assert says in _error(capsys, 2, rc)


def test_ctrl_c_while_the_modules_load_is_one_line(folder):
    """SIGINT right after start (still importing numpy, GTSAM, ...) of python -m."""
    import os
    import signal
    import time

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen(
        [sys.executable, "-m", "inscal_fg.compare", "--quiet"],
        stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and err.strip() == "interrupted (Ctrl-C); no output was written"


def test_an_unknown_star_in_a_scenario_is_bad_input(tmp_path, capsys):
    from inscal_fg import simulate

    rc = simulate.main(["--n", "20", "--out", str(tmp_path / "s.csv"), "--set", "stars=1e9"])
    assert "stars: star '1e9' is not in the bundled catalogue" in _error(capsys, 2, rc)
    assert list(tmp_path.iterdir()) == []


def test_a_figure_with_a_non_image_suffix_is_bad_input(tmp_path, capsys):
    """Found by the fuzz benchmark (case 14594): history --plot OUT.html."""
    from inscal_fg import history

    cal, _ = _cal(tmp_path, lambda c: None)
    out = tmp_path / "chart.html"
    rc = history.main([cal, cal, "--quiet", "--plot", str(out)])
    assert "a figure cannot be a .html file" in _error(capsys, 2, rc) and not out.exists()
