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

from inscal_fg import compare, history
from inscal_fg.simulate import preset, simulate, write_session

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
    from inscal_fg import apply
    from inscal_fg.errors import InputError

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
