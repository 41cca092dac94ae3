"""``python -m inscal_fg.history``: five calibrations of simulated nights (one a year, on the
same date), the theodolite's ``tilt_bow`` moved by 1.5 arcsec between the third and the fourth
(and staying there); the history must draw the control chart and flag exactly that term, at
exactly that step.

Independent reference: the simulator's truth (which term changed, and when).
"""

from __future__ import annotations

import json

import matplotlib.image
import pytest
from inscal_fg.simulate import preset, simulate, write_session

from inscal_fg import compare, history

N = 1500
CHANGE_ARCSEC = 1.5  # 7-9 sigma of the difference of two 1500-sighting nights


@pytest.fixture(scope="module")
def five(tmp_path_factory):
    d = tmp_path_factory.mktemp("history")
    base = dict(preset("cruise", ins_model="level").params_arcsec)
    paths = []
    for k in range(5):
        params = dict(base)
        if k >= 3:
            params["tilt_bow"] += CHANGE_ARCSEC
        sc = preset("cruise", ins_model="level", n=N, params_arcsec=params,
                    drift_arcsec_per_sqrt_s={}, utc_start=f"202{k + 1}-03-20T19:30:00")  # fmt: skip
        table, truth = simulate(sc, 100 + k)
        s = d / f"night{k + 1}.csv"
        write_session(table, truth, str(s))
        cal = d / f"cal{k + 1}.json"
        assert compare.main([str(s), "--ins-model", "level", "--methods", "factor_graph",
                             "--quiet", "--save-calibration", str(cal)]) == 0  # fmt: skip
        paths.append(str(cal))
    return d, paths


def test_history_flags_the_changed_term_and_draws_the_chart(five, capsys):
    d, paths = five
    chart, out = d / "chart.png", d / "history.json"
    # given out of order: the history sorts them by the sessions' start
    order = [paths[3], paths[0], paths[4], paths[2], paths[1]]
    assert history.main([*order, "--plot", str(chart), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    h = json.loads(out.read_text())
    assert [c["file"] for c in h["calibrations"]] == paths
    flagged = {n: t["changed_at"] for n, t in h["terms"].items() if t["changed"]}
    assert flagged == {"tilt_bow": [3]}  # the step from the third to the fourth calibration
    step = h["terms"]["tilt_bow"]["steps"][2]
    assert step["difference"] == pytest.approx(CHANGE_ARCSEC, abs=4 * step["sigma_difference"])
    # the baseline is the first three nights; nights 4 and 5 lie outside its limits
    assert h["terms"]["tilt_bow"]["baseline"]["n"] == 3
    assert h["terms"]["tilt_bow"]["out"] == [3, 4]
    assert "changed: tilt_bow from [3] to [4]" in printed
    img = matplotlib.image.imread(chart)
    assert img.shape[0] > 500 and img.shape[1] > 1000
    assert img.std() > 0.05  # something is drawn


def test_history_bad_input(five, tmp_path, capsys):
    _, paths = five
    assert history.main([paths[0]]) == 2  # one file is no history
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert history.main([paths[0], str(bad)]) == 2
    assert history.main([*paths[:2], "--threshold", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("error: ") for e in err)


@pytest.mark.parametrize(
    "key, value",
    [("utc_start", float("nan")), ("utc_start", 3.5), ("utc_end", "yesterday"),
     ("t_start_s", float("inf")), ("created_utc", 20260320)],
)  # fmt: skip
def test_a_calibration_time_that_is_not_a_time_is_bad_input(five, tmp_path, capsys, key, value):
    """Fuzz case 9058 of the joint run with seed 41: a calibration whose span.utc_start was
    NaN (JSON allows it) crashed history's chart (exit 1, "'float' object is not
    subscriptable"). The times are checked when the file is read: one line naming the key,
    exit 2, for history and apply alike."""
    from inscal_fg.errors import InputError

    from inscal_fg import apply

    _, paths = five
    cal = json.loads(open(paths[1]).read())
    if key == "created_utc":
        cal[key] = value
    else:
        cal["span"][key] = value
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(cal))  # NaN and Infinity as Python's json writes them
    plot = tmp_path / "chart.png"
    assert history.main([paths[0], str(bad), "--plot", str(plot), "--quiet"]) == 2
    with pytest.raises(InputError) as info:
        apply.load_calibration(bad)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and key in err[0], err
    assert key in str(info.value) and not plot.exists()


def test_a_sigma_of_0_is_refused_in_one_line_not_a_zero_division(five, tmp_path, capsys):
    """Issue 25: a determined term with a sigma of 0 made history divide by zero (exit 1).
    No fit determines a term exactly, so the reader refuses it, naming the key (exit 2); an
    undetermined term's sigma (unused) may be 0 or null."""
    _, paths = five
    cal = json.loads(open(paths[1]).read())
    cal["params"]["c"]["sigma"] = 0.0
    bad = tmp_path / "zero.json"
    bad.write_text(json.dumps(cal))
    capsys.readouterr()
    assert history.main([paths[0], str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{bad}:params.c.sigma: 0 for a determined term" in err[0], err
    cal["params"]["c"]["determined"] = False
    bad.write_text(json.dumps(cal))
    assert history.main([paths[0], str(bad), "--quiet"]) == 0


def test_tick_labels_show_the_time_of_day_when_calibrations_share_a_date():
    """Issue 25: calibrations of one day all got the same tick label."""
    assert history.tick_labels(["2026-03-20T19:30:00Z", "2027-03-20T19:30:00Z"]) == [
        "2026-03-20",
        "2027-03-20",
    ]
    assert history.tick_labels(
        ["2026-03-20T01:10:00.000Z", "2026-03-20T19:30:00Z", "2026-03-21T02:00:00Z", None]
    ) == ["2026-03-20 01:10", "2026-03-20 19:30", "2026-03-21 02:00", "[4]"]
    assert history.tick_labels(["2026-03-20T19:30:05Z", "2026-03-20T19:30:40Z"]) == [
        "2026-03-20 19:30:05",
        "2026-03-20 19:30:40",
    ]
    # the same instant twice: told apart by the calibration's number
    assert history.tick_labels(["2026-03-20T19:30:05Z"] * 2) == [
        "2026-03-20 19:30:05 [1]",
        "2026-03-20 19:30:05 [2]",
    ]


def test_date_gives_a_calibration_without_utc_its_place(five, tmp_path, capsys):
    """Issue 25: calibrations of sessions without UTC were ordered by the time the file was
    written, with no way to give their date. ``--date CAL.json=WHEN`` gives it; refused for a
    calibration that has its own UTC, for a file not given, and for a WHEN that is no time."""
    _, paths = five

    def undated(k: int, saved: str) -> str:
        cal = json.loads(open(paths[k]).read())
        cal["span"].update(utc_start=None, utc_end=None)
        cal["created_utc"] = saved
        p = tmp_path / f"undated{k}.json"
        p.write_text(json.dumps(cal))
        return str(p)

    # saved in the wrong order: the later night's file was written first
    early = undated(0, "2030-01-02T00:00:00Z")
    late = undated(4, "2030-01-01T00:00:00Z")
    out = tmp_path / "h.json"
    capsys.readouterr()
    assert history.main([early, late, "--json", str(out)]) == 0
    h = json.loads(out.read_text())
    assert [c["file"] for c in h["calibrations"]] == [late, early]  # by save time
    assert {c["when_from"] for c in h["calibrations"]} == {"created_utc"}
    assert "give --date" in capsys.readouterr().out
    dates = ["--date", f"{early}=2021-03-20", "--date", f"{late}=2025-03-20T19:30Z"]
    assert history.main([early, late, "--json", str(out), "--quiet", *dates]) == 0
    h = json.loads(out.read_text())
    assert [c["file"] for c in h["calibrations"]] == [early, late]
    assert [c["when"] for c in h["calibrations"]] == ["2021-03-20", "2025-03-20T19:30Z"]
    assert [c["when_from"] for c in h["calibrations"]] == ["--date", "--date"]
    assert h["terms"]["tilt_bow"]["changed_at"] == [1]
    capsys.readouterr()
    for bad in (
        [paths[0], early, "--date", f"{paths[0]}=2020-01-01"],  # has its own UTC
        [early, late, "--date", f"{tmp_path / 'other.json'}=2020-01-01"],
        [early, late, "--date", f"{early}=yesterday"],
        [early, late, "--date", "2020-01-01"],
        [early, late, "--date", f"{early}=2020-01-01", "--date", f"{early}=2020-01-02"],
    ):
        assert history.main([*bad, "--quiet"]) == 2, bad
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
