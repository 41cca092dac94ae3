"""Issue 12's "smaller defects seen in the same trial", each pinned by a test.

In-process calls of the commands (``main(argv)``) keep these to a second or two each.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from inscal_fg.report import pm_text, series_limits

from inscal_fg import compare, plan, simulate

ROOT = Path(__file__).resolve().parents[1]
K_AND_E = ROOT / "tests" / "data" / "k_and_e.dat"


@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    d = tmp_path_factory.mktemp("defects")
    path = d / "s.csv"
    sc = simulate.preset(
        "cruise", n=300, sky="fixed", ref_az_deg=(0.0, 90.0, 180.0, 270.0),
        ref_el_deg=(25.0, 60.0, 40.0, 70.0), pass_duration_s=10.0,
    )  # fmt: skip
    table, _ = simulate.simulate(sc, seed=3)
    table.to_csv(path, index=False)
    return path


def test_a_foreign_truth_file_beside_the_session_is_ignored_with_a_warning(
    small_session, tmp_path, capsys
):
    """A NAME.truth.json of another tool beside the session used to block the run (exit 2)."""
    session = tmp_path / "s.csv"
    session.write_bytes(small_session.read_bytes())
    (tmp_path / "s.truth.json").write_text(json.dumps({"format": "other", "answer": 42}))
    out = tmp_path / "o.json"
    argv = [str(session), "--methods", "factor_graph", "--quiet", "--json", str(out)]
    assert compare.main(argv) == 0
    err = capsys.readouterr().err
    assert "s.truth.json" in err and "ignored" in err and "--no-truth" in err
    assert "truth" not in json.loads(out.read_text())
    # --no-truth: not even looked at
    assert compare.main(argv + ["--no-truth"]) == 0
    assert "truth" not in capsys.readouterr().err
    # an explicit --truth that is not a truth file stays an error
    assert compare.main(argv + ["--truth", str(tmp_path / "s.truth.json")]) == 2
    assert compare.main(argv + ["--truth", str(tmp_path / "s.truth.json"), "--no-truth"]) == 2


def test_no_truth_drops_a_real_truth_file(small_session, tmp_path):
    session = tmp_path / "s.csv"
    session.write_bytes(small_session.read_bytes())
    truth = small_session.with_name("s.truth.json")
    if truth.exists():
        (tmp_path / "s.truth.json").write_bytes(truth.read_bytes())
    out = tmp_path / "o.json"
    argv = [str(session), "--methods", "factor_graph", "--quiet", "--json", str(out)]
    assert compare.main(argv + ["--no-truth"]) == 0
    assert "truth" not in json.loads(out.read_text())


def test_sigmas_print_significant_digits_never_zero():
    assert pm_text(306.8712, 0.0031) == "306.8712 +- 0.0031"
    assert pm_text(12.345, 1.2) == "12.35 +- 1.20"
    assert pm_text(3.0, 0.0099) == "3.0000 +- 0.0099"
    assert pm_text(5.0, None) == "5.00"
    for tiny in (1e-5, 3e-9):
        assert float(pm_text(1.0, tiny).split("+-")[1]) == pytest.approx(tiny, rel=0.05)


def test_series_axis_is_not_set_by_a_filter_start_up_swing():
    """The factor graph's track (with its 2-sigma band) and the truth set the range; an EKF
    starting 3000 arcsec away is clipped, not allowed to flatten every curve."""
    t = np.linspace(0.0, 1000.0, 50)
    fg = np.sin(t / 200.0)
    ekf = fg.copy()
    ekf[:3] = [3000.0, 800.0, -400.0]
    curves = [(0, "factor_graph", t, fg, np.full(50, 0.5)), (2, "ekf", t, ekf, np.full(50, 1.0))]
    lo, hi = series_limits(curves, {"t_s": t.tolist(), "value": (fg + 0.1).tolist()})
    assert -4.0 < lo < -1.0 and 1.0 < hi < 4.0
    # without a factor graph: the 1-99 % range of the curves
    lo2, hi2 = series_limits([(2, "ekf", t, ekf, np.full(50, np.nan))])
    assert hi2 < 3000.0


def test_simulate_utc_start_with_z_gives_no_numpy_warning():
    from inscal_fg.simulate import utc_start_datetime64

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t_z = utc_start_datetime64("2024-05-01T20:00:00Z")
        t_off = utc_start_datetime64("2024-05-01T21:00:00+01:00")
        sc = simulate.preset("cruise", n=20, utc_start="2024-05-01T20:00:00Z")
        table, _ = simulate.simulate(sc, seed=1)
    assert t_z == t_off == np.datetime64("2024-05-01T20:00:00", "us")
    assert str(table["utc"].iloc[0]).startswith("2024-05-01T20:00:00")


def test_plan_roll_period_list_shorter_than_the_preset(capsys):
    """``plan --roll-amp-deg 6 --set roll_period_s=8`` used to fail on the phase list."""
    assert plan.main(["--n", "400", "--roll-amp-deg", "6", "--set", "roll_period_s=8"]) == 0
    assert "predicted sigma" in capsys.readouterr().out
    # a period list of another length without amplitudes for it: a one-line input error
    assert plan.main(["--n", "400", "--set", "roll_period_s=8,9,10,11,12"]) == 2
    assert "--roll-amp-deg" in capsys.readouterr().err


def test_tpoint_header_names_no_ins_model_and_no_invented_span():
    """A TPOINT file has neither an INS nor (without sidereal times on every line) times."""
    from inscal_fg.frames import Model
    from inscal_fg.report import Comparison, MethodRun, format_table
    from inscal_fg.tpoint import read_indat

    from inscal_fg import factors

    s = read_indat(K_AND_E, azimuth_zero="south")
    model = Model("euler", ("tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tf", "tx"))
    est = factors.solve(s, model)
    comp = Comparison(
        session=s, model=model, runs={"factor_graph": MethodRun("factor_graph", estimate=est)},
        session_file=str(K_AND_E), azimuth_zero="south",
    )  # fmt: skip
    head = next(ln for ln in format_table(comp).splitlines() if "inscal_fg compare" in ln)
    assert "INS model" not in head and "fixed mount" in head  # issue 24: was "static mount"
    has_lst = "lst_h" in s.extra.columns and bool(np.isfinite(s.extra["lst_h"]).all())
    assert ("sidereal time" in head) == has_lst
    assert (" s;" in head) == has_lst


def test_repository_docs_stand_on_their_own():
    """No file of the package, its docs or tests names the project's private notes."""
    files = [ROOT / "README.md", *ROOT.glob("docs/*.md"), *ROOT.glob("inscal_fg/*.py")]
    files += [*ROOT.glob("tests/*.py"), *ROOT.glob("benchmarks/*.py")]
    me = Path(__file__).resolve()
    names = ("DESIGN" + ".md", "GTSAM-NOTES" + ".md")
    bad = [str(f) for f in files if f.resolve() != me and any(n in f.read_text() for n in names)]
    assert bad == []
    assert (ROOT / "docs" / "gtsam_notes.md").is_file()


def test_undetermined_without_any_combination_is_said_in_words():
    """ "the factor graph determines only:" must never be followed by nothing."""
    from inscal_fg.frames import ARCSEC, Model
    from inscal_fg.report import Comparison, MethodRun, format_table
    from inscal_fg.results import Estimate
    from inscal_fg.session import Session

    model = Model("euler", ("g", "h"))
    n = 3
    session = Session(
        path=None, row=np.arange(2, 2 + n), t_s=np.arange(n, dtype=float),
        theo_az=np.zeros(n), theo_el=np.full(n, 0.5), roll=np.zeros(n), pitch=np.zeros(n),
        heading=np.zeros(n), ref_az=np.zeros(n), ref_el=np.full(n, 0.5),
    )  # fmt: skip
    ident = {
        "notes": ["g: not determined at all by this session; add a prior"],
        "weak_directions": [],
        "determined_combinations": [],
        "undetermined": ["g"],
    }
    est = Estimate(
        method="factor_graph", model=model, x=np.array([0.0, 1.0 * ARCSEC]),
        cov=np.eye(2) * ARCSEC**2, determined=np.array([False, True]), identifiability=ident,
    )  # fmt: skip
    comp = Comparison(session=session, model=model,
                      runs={"factor_graph": MethodRun("factor_graph", estimate=est)})  # fmt: skip
    text = format_table(comp)
    assert "determines only:" not in text
    assert "no combination of them is determined either" in text


def test_noise_check_uses_the_fractional_dof_of_a_fit_with_a_prior(small_session, tmp_path):
    """With a prior the dof is the redundancy 2N - (unknowns - tr(F_abs Cov)), not a whole
    number (592.98 here): the noise_level check uses it as it is (it
    truncated it: 5991.999999999998 became 5991) and its interval is s0_interval's of it."""
    from types import SimpleNamespace

    from inscal_fg.session import read_session

    from inscal_fg import checks

    js = tmp_path / "p.json"
    assert compare.main([str(small_session), "--prior", "c=0+-1", "--methods",
                         "factor_graph", "--json", str(js), "--quiet"]) == 0  # fmt: skip
    obj = json.loads(js.read_text())
    dof = obj["estimators"]["factor_graph"]["details"]["dof"]
    assert not float(dof).is_integer()
    check = obj["checks"]["items"]["noise_level"]
    assert check["statistic"]["dof"] == dof
    assert check["threshold"]["interval_99"] == pytest.approx(list(checks.s0_interval(1.0, dof)))
    # the same through check_noise alone: 7.5 degrees of freedom are not 7
    est = SimpleNamespace(s0=1.0, info={"dof": 7.5}, rejected_rows=[])
    got = checks.check_noise(read_session(small_session), est)
    assert got.statistic["dof"] == 7.5
    assert got.threshold["interval_99"] == pytest.approx(list(checks.s0_interval(1.0, 7.5)))
    assert got.threshold["interval_99"] != pytest.approx(list(checks.s0_interval(1.0, 7)))


@pytest.mark.parametrize("name", ["missing/fig.png", "fig.xyz", "fig.png"])
def test_a_figure_is_closed_whether_or_not_it_could_be_written(tmp_path, name):
    """Fuzz cases 8166 and 8208 of seed 37: many commands in one process, some with a figure
    path that cannot be written, ended in matplotlib's "More than 20 figures have been opened":
    a refused write skipped the figure's close. ``report._save`` closes it in every case."""
    from inscal_fg.errors import InputError

    from inscal_fg import report

    plt = report._pyplot()
    fig = plt.figure()
    target = tmp_path / name
    if name == "fig.png":
        report._save(fig, target)
        assert target.is_file()
    else:
        with pytest.raises((InputError, OSError)):
            report._save(fig, target)
        assert not target.exists()
    assert not plt.fignum_exists(fig.number)


@pytest.mark.parametrize("value", ["1e308", "1e200", "-1", "0", "nan", "inf"])
def test_weak_sigma_beyond_its_range_is_bad_input_in_every_command(value, tmp_path, capsys):
    """Fuzz case 3923 of seed 71: `plan --n 200 --weak-sigma-arcsec 1e308` (and compare's)
    overflowed where the threshold is squared: exit 1. Now one line, exit 2, in (0, 3.6e5]."""
    from inscal_fg import drift

    session = tmp_path / "s.csv"
    table, truth = simulate.simulate(simulate.preset("paper", n=60), 1)
    simulate.write_session(table, truth, str(session))
    runs = [
        (plan.main, ["--n", "200", "--weak-sigma-arcsec", value]),
        (compare.main, [str(session), "--quiet", "--weak-sigma-arcsec", value]),
        (drift.main, [str(session), "--random-walk", "dheading=0.05",
                      "--prior", "tilt_stbd=0+-5", "--weak-sigma-arcsec", value]),
    ]  # fmt: skip
    for main, argv in runs:
        assert main(argv) == 2, (main, argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --weak-sigma-arcsec"), err


def test_weak_sigma_of_a_plan_file_is_checked(tmp_path, capsys):
    plan_file = tmp_path / "p.json"
    for bad in ('"abc"', "true", "1e308"):
        plan_file.write_text('{"scenario": "paper", "weak_sigma_arcsec": ' + bad + "}")
        assert plan.main(["--file", str(plan_file)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "weak_sigma_arcsec" in err[0], err


def test_noise_warning_shows_an_s0_just_above_one():
    """On a large session a significant s0 can be 1.005: the warning printed '1 times the given
    sigma (s0 = 1, 95 % interval 1-1)' with three digits (the 10-h drift benchmark's session)."""
    from inscal_fg.estimation.staging import _noise_warning

    text = _noise_warning(1.005, {"interval_95": (0.9984, 1.0016)}, 718800, "given", True)
    assert "1.005 times the given sigma" in text and "0.9984-1.002" in text, text
    assert "s0^2 = 1.01" in text
    kept = _noise_warning(1.005, {"interval_95": (0.9984, 1.0016)}, 718800, "session", False)
    assert "about 1.005 times too small" in kept
