"""One output pipeline (issue 22): one report template for every run, one calibration writer,
one registry of writers.

The report's numbers are held against the ``--json`` file of the same run (every element with a
``data-json`` path shows the JSON's value as printed), for a two-instrument session and for two
nights without an instrument column; the single session's report is held the same way in
``tests/test_html_report.py``.
"""

from __future__ import annotations

import html.parser
import json
from importlib import resources

import pytest

from inscal_fg import apply, calibration, compare, html_report, simulate

LEVEL9 = "eps_n,eps_e,eps_d,tilt_bow,tilt_stbd,c,b,g,h"


def test_the_package_has_one_report_template():
    names = sorted(p.name for p in resources.files("inscal_fg").joinpath("templates").iterdir())
    assert names == ["report.html.j2"]


class _Collect(html.parser.HTMLParser):
    """Tags, attributes and the text of ``data-json`` elements (as tests/test_html_report.py)."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str]]] = []
        self.cells: list[tuple[str, str]] = []
        self._open: list[list] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if "data-json" in a:
            self._open.append([a["data-json"], ""])

    def handle_data(self, data):
        for item in self._open:
            item[1] += data

    def handle_endtag(self, tag):
        if tag in ("td", "b", "span") and self._open:
            path, text = self._open.pop()
            self.cells.append((path, text.strip()))


def json_at(obj, path: str):
    for part in path.split("."):
        obj = obj[int(part)] if isinstance(obj, list) else obj[part]
    return obj


def shows(text: str, value) -> bool:
    """The page's text is the JSON value as printed (to the decimals shown), or empty / ``-``
    for null."""
    if value is None:
        return text in ("", "-")
    if isinstance(value, str):
        return text == value
    decimals = len(text.split(".")[1]) if "." in text else 0
    return abs(float(text) - float(value)) <= 0.5 * 10.0**-decimals * (1 + 1e-9)


def _cells(page: str) -> tuple[_Collect, dict[str, str]]:
    p = _Collect()
    p.feed(page)
    return p, dict(p.cells)


def _held_against_the_json(page: str, obj: dict) -> _Collect:
    p, _ = _cells(page)
    assert p.cells
    for cell_path, text in p.cells:
        assert shows(text, json_at(obj, cell_path)), (cell_path, text)
    tags = [t for t, _ in p.tags]
    assert "script" not in tags and "link" not in tags
    return p


@pytest.fixture(scope="module")
def two_instruments(tmp_path_factory):
    d = tmp_path_factory.mktemp("two_instruments")
    [(table, truth)] = simulate.simulate_ship("two-instruments", 5, n=150)
    s = d / "ship.csv"
    simulate.write_session(table, truth, str(s))
    out, js, cal = d / "r.html", d / "r.json", d / "cal.json"
    argv = [str(s), "--ins-model", "level", "--params", LEVEL9, "--report", str(out), "--json",
            str(js), "--save-calibration", str(cal), "--quiet"]  # fmt: skip
    assert compare.main(argv) == 0
    return out.read_text(encoding="utf-8"), json.loads(js.read_text()), cal


def test_one_template_renders_a_two_instrument_session(two_instruments):
    page, obj, _ = two_instruments
    p = _held_against_the_json(page, obj)
    ids = {a.get("id") for _, a in p.tags}
    assert {"sessions-table", "instruments-table", "shared-table", "checks-table"} <= ids
    assert "passes-table" not in ids  # the per-pass table is a single session's
    paths = [c for c, _ in p.cells]
    for lab in obj["parameters"]:  # every label once, with its sigma
        assert paths.count(f"parameters.{lab}.value") == 1, lab
    assert "parameters.c@T1.value" in paths and "parameters.c@T2.value" in paths
    imgs = [a for t, a in p.tags if t == "img"]
    assert len(imgs) == 2  # one residual figure per instrument
    rows = [a for t, a in p.tags if t == "tr" and "data-instrument" in a]
    assert [a["data-instrument"] for a in rows] == ["T1", "T2"]


@pytest.fixture(scope="module")
def two_nights(tmp_path_factory):
    d = tmp_path_factory.mktemp("two_nights")
    paths = []
    for seed in (11, 12):
        s = d / f"night{seed}.csv"
        assert simulate.main(["--n", "300", "--seed", str(seed), "--out", str(s)]) == 0
        paths.append(str(s))
    out, js = d / "r.html", d / "r.json"
    argv = [*paths, "--report", str(out), "--json", str(js), "--quiet"]
    assert compare.main(argv) == 0
    return out.read_text(encoding="utf-8"), json.loads(js.read_text())


def test_one_template_renders_two_nights(two_nights):
    page, obj = two_nights
    p = _held_against_the_json(page, obj)
    ids = {a.get("id") for _, a in p.tags}
    assert {"sessions-table", "shared-table", "session-1-table", "session-2-table"} <= ids
    assert "instruments-table" not in ids  # no instrument column
    paths = {c for c, _ in p.cells}
    assert {"sessions.0.sky_rms_arcsec", "sessions.1.sky_rms_arcsec"} <= paths
    assert {"joint.n_sessions", "joint.s0"} <= paths
    assert len([a for t, a in p.tags if t == "img"]) == 2  # one per session


def test_every_method_of_a_joint_run_renders_with_its_groups(two_instruments):
    """A reference method in a joint JSON (params keyed by label, per-group answers under
    ``groups``) shows in the one template without a further edit, each number with its path."""
    _, obj, _ = two_instruments
    obj = json.loads(json.dumps(obj))
    fg = obj["estimators"]["factor_graph"]
    labels = [lab for lab in fg["params"] if "@" in lab]
    obj["estimators"]["kalman_paper"] = {
        "status": "ok",
        "error": None,
        "params": {
            lab: {"value": 1.25 + i, "sigma": 0.5, "determined": True}
            for i, lab in enumerate(labels)
        },
        "rms_arcsec": 3.125,
        "rms_before_arcsec": 40.5,
        "sky_rms_arcsec": 4.25,
        "s0": 1.0625,
        "iterations": None,
        "time_s": 0.5,
        "derived": {"I@T2": {"value": 12.5, "sigma": 1.0, "determined": True}},
        "groups": [
            {
                "session": 1,
                "instrument": "T1",
                "status": "ok",
                "rms_arcsec": 3.0,
                "n_sightings": 150,
            },
            {
                "session": 1,
                "instrument": "T2",
                "status": "diverged",
                "rms_arcsec": 3.25,
                "n_sightings": 150,
                "s0": 1.5,
            },
        ],
    }
    page = html_report.render(obj)
    p = _held_against_the_json(page, obj)
    paths = {c for c, _ in p.cells}
    for lab in labels:
        assert f"estimators.kalman_paper.params.{lab}.value" in paths
        assert f"estimators.factor_graph.params.{lab}.value" in paths
    for i in range(2):
        assert f"estimators.kalman_paper.groups.{i}.rms_arcsec" in paths
        assert f"estimators.kalman_paper.groups.{i}.n_sightings" in paths
    assert "estimators.kalman_paper.rms_arcsec" in paths
    assert "estimators.kalman_paper.groups.1.s0" in paths
    assert "estimators.kalman_paper.derived.I@T2.value" in paths  # its own derived rows
    assert '<span class="badge bad">diverged</span>' in page
    # a method that failed is named with its error, whichever keys it has
    obj["estimators"]["ekf"] = {"status": "failed"}
    assert "failed" in html_report.render(obj)
    assert 'id="groups-kalman_paper"' in page and 'id="estimates-table"' in page


def test_one_calibration_writer_a_single_session_is_the_one_group_case(two_instruments, tmp_path):
    """A single session's calibration file and a joint run's have the same top-level keys (one
    writer, calibration.calibration_dict): the single's ``joint`` is null (its names are its
    labels), the joint's ``tpoint_model`` null; both load with the one reader, and apply reads
    the single one as a single-session file."""
    _, _, joint_cal = two_instruments
    one = tmp_path / "one.json"
    assert compare.main(["--methods", "factor_graph", "--save-calibration", str(one),
                         "--quiet"]) == 0  # fmt: skip
    a, b = calibration.load(one), calibration.load(joint_cal)
    assert list(a) == list(b)  # the same keys, in the same order
    assert a["joint"] is None and isinstance(b["joint"], dict)
    assert b["tpoint_model"] is None and isinstance(a["tpoint_model"], dict)
    assert not calibration.is_joint(a) and calibration.is_joint(b)
    model, x, cov, _, _ = apply.load_calibration(one)
    assert model is not None and list(model.params) == a["params_order"]
    assert cov is not None and x.shape == (len(a["params_order"]),)
    assert a["span"]["t_start_s"] is not None  # one session: its own time scale
    assert b["span"]["t_start_s"] is not None  # one session with two instruments, likewise


# --------------------------------------------------------------------------------------------
# The registry of writers
# --------------------------------------------------------------------------------------------
def _output_options() -> set[tuple[str, str]]:
    """``compare``'s options that name an output file: the ``output`` group's options that
    take a value (the flags beside them, ``--quiet`` and ``--strict``, write nothing)."""
    [group] = [g for g in compare.build_parser()._action_groups if g.title == "output"]
    return {(a.option_strings[0], a.dest) for a in group._group_actions if a.nargs != 0}


def test_every_output_option_of_compare_is_one_registered_writer():
    from inscal_fg import writers

    reg = {(w.option, w.dest) for w in writers.WRITERS}
    assert len(reg) == len(writers.WRITERS)  # one writer per option
    assert len({w.name for w in writers.WRITERS}) == len(writers.WRITERS)
    assert reg == _output_options()
    assert [w.name for w in writers.WRITERS] == [
        "json", "residuals", "plot", "calibration", "tpoint_model", "report",
    ]  # fmt: skip
    assert all(w.doc and callable(w.write) for w in writers.WRITERS)


def test_an_output_is_one_registry_entry(monkeypatch, tmp_path, capsys):
    """A writer added to the registry is checked and written by the one dispatch every kind of
    run calls (the path checks take its option; write_all calls it with the result, its
    warnings printed), and none other runs for an option not given."""
    import argparse

    from inscal_fg import writers

    seen = []

    def names(res, path):
        seen.append((res.numbers["answer"], path))
        (tmp_path / path).write_text("x")
        return ["one warning"]

    extra = writers.Writer("names", "--names", "names", names, "a test output")
    monkeypatch.setattr(writers, "WRITERS", (*writers.WRITERS, extra))
    args = argparse.Namespace(names="out.txt")
    assert writers.requested(args) == {w.option: None for w in writers.WRITERS[:-1]} | {
        "--names": "out.txt"
    }
    writers.write_all(writers.RunResult({"answer": 42}, args))
    assert seen == [(42, "out.txt")]
    assert capsys.readouterr().err == "warning: one warning\n"
