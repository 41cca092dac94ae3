"""Regenerate docs/report_screenshot.png: the report of the bundled example session as headless
Chromium shows it (the top of the page, 1200 px wide).

    python scripts/report_screenshot.py [OUT.png]

Needs Chromium on PATH (Debian: apt-get install chromium).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from inscal_fg.browser import Chromium

from inscal_fg import compare

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else ROOT / "docs" / "report_screenshot.png"
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.html"
        rc = compare.main(["--report", str(report), "--quiet"])
        if rc != 0:
            return rc
        with Chromium() as browser:
            page = browser.open(report.as_uri(), width=1200, height=1750)
            page.screenshot(out, full_page=False)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
