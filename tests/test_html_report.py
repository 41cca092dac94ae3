"""The HTML report (``compare --report``), read as a reader's browser reads it.

The main test starts a real headless Chromium (the system package; skipped with the reason
where none is installed) over the DevTools protocol, loads the report of the bundled example
session from disk, takes a screenshot and a PDF, and checks: no console error, no request
beyond the file itself and its embedded ``data:`` figures, every figure decoded, nothing wider
than the page when printed, and every number the page shows equal to the JSON of the same run.
The independent reference for the numbers is the ``--json`` file written by that run; the
browser's DOM (not our template) says what the page shows.
"""

from __future__ import annotations

import html
import html.parser
import json
import re

import pytest
from inscal_fg.browser import Chromium, find_chromium

from inscal_fg import compare, html_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def example_report(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    out, js = d / "report.html", d / "result.json"
    assert compare.main(["--report", str(out), "--json", str(js), "--quiet"]) == 0
    return out, json.loads(js.read_text())


def json_at(obj, path: str):
    """The JSON value at a ``data-json`` path (list items by index:
    ``identifiability.correlation.0.1``)."""
    for part in path.split("."):
        obj = obj[int(part)] if isinstance(obj, list) else obj[part]
    return obj


class _Collect(html.parser.HTMLParser):
    """Tags, attributes and the text of ``data-json`` elements of an HTML file."""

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


def shows(text: str, value) -> bool:
    """Whether the page's ``text`` is the JSON ``value`` as printed: the same number to the
    decimals shown (rounding: within half a unit of the last digit), the same string, or an
    empty / ``-`` cell for null."""
    if value is None:
        return text in ("", "-")
    if isinstance(value, str):
        return text == value
    if isinstance(value, bool):
        return text == str(value).lower()
    decimals = len(text.split(".")[1]) if "." in text else 0
    return abs(float(text) - float(value)) <= 0.5 * 10.0**-decimals * (1 + 1e-9)


def test_report_is_one_self_contained_file(example_report):
    path, numbers = example_report
    p = _Collect()
    p.feed(path.read_text(encoding="utf-8"))
    tags = [t for t, _ in p.tags]
    assert "script" not in tags and "link" not in tags and "iframe" not in tags
    imgs = [a for t, a in p.tags if t == "img"]
    assert len(imgs) == 4  # residuals, convergence, pointing, sky map (no drift tracks)
    assert all(a["src"].startswith("data:image/png;base64,") for a in imgs)
    for t, a in p.tags:  # nothing that would be fetched
        for key in ("src", "href"):
            assert key not in a or a[key].startswith(("data:", "#")), (t, a)
    # every number shown equals the JSON's, as printed
    assert len(p.cells) > 40
    for cell_path, text in p.cells:
        assert shows(text, json_at(numbers, cell_path)), (cell_path, text)
    page = path.read_text()
    if "checks" in numbers:  # the model checks (their own key): one row per check, its status
        assert "checks-table" in {a.get("id") for _, a in p.tags}
        for c in numbers["checks"]["items"].values():
            assert f'<span class="badge {html_report.status_class(c["status"])}">' in page
            assert c["message"] in html.unescape(page)
    assert " ".join(["python", "-m", "inscal_fg.compare", "--report"]) in page  # the command
    assert numbers["inscal_fg_version"] in page


@pytest.mark.skipif(
    find_chromium() is None,
    reason="no Chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)",
)
def test_report_in_headless_chromium(example_report, tmp_path):
    path, numbers = example_report
    with Chromium() as browser:
        page = browser.open(path.resolve().as_uri(), width=1200, height=900)
        shot = page.screenshot(tmp_path / "report.png")
        assert shot.startswith(PNG_MAGIC) and len(shot) > 100_000
        assert page.console_errors() == []
        urls = page.requests()
        assert urls[0] == path.resolve().as_uri()
        assert all(u.startswith("data:image/png;base64,") for u in urls[1:])
        images = page.evaluate(
            "Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth,"
            " i.naturalHeight])"
        )
        assert len(images) == 4  # residuals, convergence, pointing (TPOINT's), sky map
        for alt, complete, w, h in images:
            assert complete and w > 300 and h > 300, alt
        cells = page.evaluate(
            "Array.from(document.querySelectorAll('[data-json]'))"
            ".map(e => [e.dataset.json, e.textContent.trim()])"
        )
        assert len(cells) > 40
        for cell_path, text in cells:
            assert shows(text, json_at(numbers, cell_path)), (cell_path, text)
        # the factor graph's estimates are among them, one per determined parameter
        fg = numbers["estimators"]["factor_graph"]["params"]
        shown = {c for c, _ in cells}
        for name, e in fg.items():
            assert (f"estimators.factor_graph.params.{name}.value" in shown) == e["determined"]
        # printed: nothing wider than an A4 page's printable width (210 mm less the style
        # sheet's 2 x 12 mm margins = 186 mm = 703 CSS px), and a PDF comes out
        page.set_viewport(703, 1000, media="print")
        assert page.evaluate("document.documentElement.clientWidth") == 703
        overflow = page.evaluate(
            "Array.from(document.querySelectorAll('img, table, pre, dl')).filter(e =>"
            " e.getBoundingClientRect().right > document.documentElement.clientWidth + 1)"
            ".length"
        )
        assert overflow == 0
        pdf = page.pdf()
        assert pdf.startswith(b"%PDF-") and len(pdf) > 100_000


@pytest.mark.skipif(
    find_chromium() is None,
    reason="no Chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)",
)
def test_fixed_mount_report_carries_no_ins_word(tmp_path):
    """A fixed mount (the MMT INDAT run): the page the browser shows names no INS, its title
    says pointing model, and it lists every star and shows TPOINT's residual figure (issue 24)."""
    from pathlib import Path

    ke = Path(__file__).resolve().parent / "data" / "k_and_e.dat"
    out, js = tmp_path / "ke.html", tmp_path / "ke.json"
    argv = [str(ke), "--azimuth-zero", "south", "--report", str(out), "--json", str(js)]
    assert compare.main(argv + ["--quiet"]) == 0
    numbers = json.loads(js.read_text())
    with Chromium() as browser:
        page = browser.open(out.resolve().as_uri(), width=1200, height=900)
        assert page.console_errors() == []
        text = page.evaluate("document.body.innerText")
        title = page.evaluate("document.title")
        assert title == "Pointing model report: k_and_e.dat"
        assert re.findall(r"\bINS\b|deck-theodolite|ins[ _]model", text, re.IGNORECASE) == []
        assert "fixed" in page.evaluate("document.querySelector('[data-json=mount]').textContent")
        rows = page.evaluate("document.querySelectorAll('#stars-table tbody tr').length")
        assert rows == numbers["session"]["rows"] == 80
        alts = page.evaluate("Array.from(document.images).map(i => i.alt)")
        assert "Pointing residuals" in alts
        assert page.evaluate("document.getElementById('passes')") is None  # no passes in time


@pytest.mark.skipif(
    find_chromium() is None,
    reason="no Chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)",
)
def test_term_selection_steps_in_the_report(tmp_path):
    """``--select-terms --cross-validate`` on the MMT INDAT run: the page the browser shows has
    a Term selection section with one row per step of the JSON's ``term_selection.steps``
    (action, term, outcome as the JSON says), the chosen terms, and every number shown there
    equal to the JSON's; the cross-validation line too. The generic "Further results" no
    longer repeats the two keys."""
    from pathlib import Path

    ke = Path(__file__).resolve().parent / "data" / "k_and_e.dat"
    out, js = tmp_path / "ke.html", tmp_path / "ke.json"
    argv = [str(ke), "--azimuth-zero", "south", "--select-terms", "--cross-validate",
            "--methods", "factor_graph", "--report", str(out), "--json", str(js)]  # fmt: skip
    assert compare.main(argv + ["--quiet"]) == 0
    numbers = json.loads(js.read_text())
    ts = numbers["term_selection"]
    with Chromium() as browser:
        page = browser.open(out.resolve().as_uri(), width=1200, height=900)
        assert page.console_errors() == []
        rows = page.evaluate(
            "Array.from(document.querySelectorAll('#term-selection-steps tbody tr'))"
            ".map(r => Array.from(r.cells).map(c => c.textContent.trim()))"
        )
        assert len(rows) == len(ts["steps"]) >= 2
        for row, st in zip(rows, ts["steps"], strict=True):
            assert row[0] == str(st["step"]) and row[1] == st["action"]
            assert row[2] == (st["term"] or "-") and row[6] == st["outcome"]
            assert row[7] == str(st["search"])
        chosen = page.evaluate("document.getElementById('ts-chosen').textContent")
        assert chosen == " ".join(ts["chosen"])
        cells = page.evaluate(
            "Array.from(document.querySelectorAll('#term-selection [data-json]'))"
            ".map(e => [e.dataset.json, e.textContent.trim()])"
        )
        assert len(cells) == 2 * len(ts["steps"]) + 4
        for cell_path, text in cells:
            assert shows(text, json_at(numbers, cell_path)), (cell_path, text)
        more = page.evaluate("(document.getElementById('more') || {}).textContent || ''")
        assert "term_selection" not in more and "cross_validation" not in more


def test_report_renders_what_later_json_keys_hold(example_report):
    """The ``checks`` block and a per-parameter ``status`` (other helpers' keys) are rendered
    generically, with pass/fail badges."""
    _, numbers = example_report
    numbers = json.loads(json.dumps(numbers))
    numbers["checks"] = {
        "summary": "2 checks: 1 pass, 1 fail",
        "noise": {"status": "pass", "s0": 1.02},
        "whiteness": {"status": "fail", "detail": "residuals drift with time"},
    }
    numbers["estimators"]["factor_graph"]["params"]["g"]["status"] = "weak"
    numbers["something_new"] = {"answer": 42.0}

    text = (
        html_report.environment()
        .get_template("report.html.j2")
        .render(**_context_without_figures(numbers))
    )
    assert '<span class="badge good">pass</span>' in text
    assert '<span class="badge bad">fail</span>' in text
    assert "residuals drift with time" in text
    assert '<span class="badge warn">weak</span>' in text
    assert "something_new" in text and "42.000" in text


def _context_without_figures(numbers):
    ests = numbers["estimators"]
    fg = ests["factor_graph"]
    ident = numbers["identifiability"]
    return {
        "title": "t",
        "session_name": "s",
        "n": numbers,
        "methods": [m for m, e in ests.items() if e["status"] == "ok"],
        "failed": {},
        "fg": fg,
        "params": numbers["model"]["params"],
        "derived": list(fg["derived"]),
        "correlation": ident["correlation"],
        "corr_names": ident["params"],
        "passes": [],
        "figures": [],
        "checks": numbers["checks"],
        "other": {"something_new": numbers["something_new"]},
        "command": "python -m inscal_fg.compare",
        "version": "0",
        "created_utc": "now",
        "arcsec": 1.0,
    }


def test_report_with_previous_and_drift_tracks(tmp_path):
    """A drifting session: the drift figure is embedded, and a previous calibration gives the
    comparison table."""
    s = tmp_path / "s.csv"
    from inscal_fg import simulate

    assert simulate.main(["--scenario", "outliers", "--n", "600", "--seed", "7", "--out",
                          str(s)]) == 0  # fmt: skip
    cal = tmp_path / "cal.json"
    common = ["--methods", "factor_graph", "--quiet", "--prior", "tilt_stbd=0+-5"]
    assert compare.main([str(s), *common, "--save-calibration", str(cal)]) == 0
    out = tmp_path / "r.html"
    assert compare.main([str(s), *common, "--random-walk", "dheading=0.05", "--previous",
                         str(cal), "--report", str(out)]) == 0  # fmt: skip
    p = _Collect()
    p.feed(out.read_text())
    ids = {a.get("id") for _, a in p.tags}
    assert {"fig-drift", "previous-table", "passes-table", "fig-sky"} <= ids
    assert any(c.startswith("previous.terms.dheading") for c, _ in p.cells)


# --------------------------------------------------------------------------------------------
# The report of a joint run (two simulated nights, two instruments; docs/joint.md)
# --------------------------------------------------------------------------------------------
LEVEL9 = "eps_n,eps_e,eps_d,tilt_bow,tilt_stbd,c,b,g,h"


@pytest.fixture(scope="module")
def joint_report(tmp_path_factory):
    from inscal_fg import simulate as sim

    d = tmp_path_factory.mktemp("joint_report")
    paths = []
    for m, (table, truth) in enumerate(sim.simulate_ship("two-nights", 3, n=150)):
        p = d / f"night{m + 1}.csv"
        sim.write_session(table, truth, str(p))
        paths.append(str(p))
    out, js, res = d / "joint.html", d / "joint.json", d / "res.csv"
    argv = [*paths, "--ins-model", "level", "--params", LEVEL9, "--report", str(out), "--json",
            str(js), "--residuals", str(res), "--quiet"]  # fmt: skip
    assert compare.main(argv) == 0
    return out, json.loads(js.read_text()), res, paths


def json_item(obj, path: str):
    """``json_at`` with list items by index (``sessions.0.sky_rms_arcsec``)."""
    for part in path.split("."):
        obj = obj[int(part)] if isinstance(obj, list) else obj[part]
    return obj


def test_joint_report_shows_the_joint_json(joint_report):
    """Every number the joint report shows with a JSON path equals the joint JSON's (parsed
    from the HTML, held against the --json file of the same run); each label's value and sigma
    once (shared terms once, each session's under it), truth and error too; the per-session and
    instrument sky RMS equal the --residuals CSV's; the checks with their session / instrument
    groups; four embedded residual figures and nothing fetched."""
    import numpy as np
    import pandas as pd

    path, obj, res, _ = joint_report
    page = path.read_text(encoding="utf-8")
    p = _Collect()
    p.feed(page)
    tags = [t for t, _ in p.tags]
    assert "script" not in tags and "link" not in tags and "iframe" not in tags
    for t, a in p.tags:
        for key in ("src", "href"):
            assert key not in a or a[key].startswith(("data:", "#")), (t, a)
    imgs = [a for t, a in p.tags if t == "img"]
    assert len(imgs) == 4  # 2 sessions x 2 instruments
    assert all(a["src"].startswith("data:image/png;base64,") for a in imgs)
    import base64

    for a in imgs:
        assert base64.b64decode(a["src"].split(",", 1)[1]).startswith(PNG_MAGIC)
    # the numbers
    paths = [c for c, _ in p.cells]
    assert len(p.cells) > 100
    for cell_path, text in p.cells:
        assert shows(text, json_item(obj, cell_path)), (cell_path, text)
    for lab in obj["parameters"]:
        for key in ("value", "sigma", "truth", "error"):
            assert paths.count(f"parameters.{lab}.{key}") == 1, (lab, key)
    n_corr = len(obj["identifiability"]["params"]) ** 2
    assert sum(c.startswith("identifiability.correlation.") for c in paths) == n_corr
    for key in ("n_sessions", "n_sightings", "n_used", "s0", "sky_rms_arcsec"):
        assert f"joint.{key}" in paths
    assert {f"sessions.{i}.sky_rms_arcsec" for i in range(2)} <= set(paths)
    # the shared terms before the per-session ones, each session's own terms in its table
    assert page.index('id="shared-table"') < page.index('id="session-1-table"')
    one = page[page.index('id="session-1-table"') : page.index('id="session-2-table"')]
    assert 'data-param="eps_n#1"' in one and 'data-param="eps_n#2"' not in one
    assert 'data-param="c@T1"' not in one
    # per session and instrument sky RMS, against the residual CSV of the same run
    df = pd.read_csv(res)
    rows = [a for t, a in p.tags if t == "tr" and "data-instrument" in a]
    shown = re.findall(r'data-residuals="sky_rms_arcsec">([^<]+)<', page)
    assert len(rows) == len(shown) == 4
    for a, text in zip(rows, shown, strict=True):
        d = df[df["session"] == int(a["data-session"])]
        d = d[d["instrument"] == a["data-instrument"]]
        r = d.loc[d["used"] == 1, "res_after_arcsec"].to_numpy()
        assert shows(text, float(np.sqrt(np.mean(r**2)))), a
    # checks: each with its groups' session / instrument and status
    text = html.unescape(page)
    for c in obj["checks"]["items"].values():
        assert c["message"] in text
        for g in c["groups"]:
            assert g["message"] in text
    assert obj["checks"]["summary"] in text
    for note in obj["identifiability"]["notes"]:
        assert html.unescape(note) in text
    assert "python -m inscal_fg.compare" in page and obj["inscal_fg_version"] in page


@pytest.mark.skipif(
    find_chromium() is None,
    reason="no Chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)",
)
def test_joint_report_in_headless_chromium(joint_report):
    path, obj, _, _ = joint_report
    with Chromium() as browser:
        page = browser.open(path.resolve().as_uri(), width=1200, height=900)
        assert page.console_errors() == []
        urls = page.requests()
        assert urls[0] == path.resolve().as_uri()
        assert all(u.startswith("data:image/png;base64,") for u in urls[1:])
        images = page.evaluate(
            "Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth,"
            " i.naturalHeight])"
        )
        assert len(images) == 4
        for alt, complete, w, h in images:
            assert complete and w > 300 and h > 100, alt
        cells = page.evaluate(
            "Array.from(document.querySelectorAll('[data-json]'))"
            ".map(e => [e.dataset.json, e.textContent.trim()])"
        )
        assert len(cells) > 100
        for cell_path, text in cells:
            assert shows(text, json_item(obj, cell_path)), (cell_path, text)
        pdf = page.pdf()
        assert pdf.startswith(b"%PDF-")


def test_joint_report_all_or_none(joint_report, tmp_path, capsys):
    """A report that cannot be written: exit 2, one line, and no other output of the run."""
    _, _, _, paths = joint_report
    js = tmp_path / "j.json"
    argv = [*paths, "--ins-model", "level", "--params", LEVEL9, "--json", str(js), "--report",
            str(tmp_path / "missing" / "r.html"), "--quiet"]  # fmt: skip
    assert compare.main(argv) == 2
    err = capsys.readouterr().err
    assert "r.html" in err and "Traceback" not in err
    assert not js.exists()
    assert sorted(f.name for f in tmp_path.iterdir()) == []


@pytest.mark.parametrize("methods", ["kalman_paper,ekf", "ekf"])
def test_report_without_the_factor_graph(tmp_path, capsys, methods):
    """Fuzz cases 7683 and 19178 of the classic run with seed 59: --report with --methods that
    leave out the factor graph crashed the template (exit 1): the JSON's identifiability block of
    such a run has no determined combinations nor undetermined list. The report is written and
    shows each method's RMS from the JSON."""
    out, js = tmp_path / "r.html", tmp_path / "r.json"
    rc = compare.main(["--methods", methods, "--report", str(out), "--json", str(js), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    obj = json.loads(js.read_text())
    assert "determined_combinations" not in obj["identifiability"]  # the case this covers
    p = _Collect()
    p.feed(out.read_text(encoding="utf-8"))
    cells = dict(p.cells)
    for m in methods.split(","):  # each method's RMS shown, equal to the JSON's as printed
        key = f"estimators.{m}.rms_arcsec"
        assert key in cells and shows(cells[key], obj["estimators"][m]["rms_arcsec"]), m
    for cell_path, text in p.cells:
        assert shows(text, json_at(obj, cell_path)), (cell_path, text)
