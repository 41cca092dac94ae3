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

import pytest

from inscal_fg import compare, html_report
from inscal_fg.browser import Chromium, find_chromium

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def example_report(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    out, js = d / "report.html", d / "result.json"
    assert compare.main(["--report", str(out), "--json", str(js), "--quiet"]) == 0
    return out, json.loads(js.read_text())


def json_at(obj, path: str):
    for part in path.split("."):
        obj = obj[part]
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
    assert len(imgs) == 3  # residuals, convergence, sky map (no random walk: no drift tracks)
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
        assert len(images) == 3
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
