"""A session whose ``instrument`` column names one instrument gives the numbers of the same
file without the column (issue 22: one pipeline): every method's parameters (the factor graph
and the Kalman references, which run on the one group), s0 and RMS figures, the rejected
sightings, the identifiability and every check's decision, labels compared without ``@T1``.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_golden import differences, mg  # noqa: E402

_QUALIFIER = re.compile(r"@T1\b|#1\b")


def _plain(obj: Any) -> Any:
    """Labels without the one instrument's and the one session's qualifier: tilt_bow@T1 ->
    tilt_bow, droll#1 -> droll (in keys and in strings such as a combination's expression)."""
    if isinstance(obj, dict):
        return {_plain(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_plain(v) for v in obj]
    if isinstance(obj, str):
        return _QUALIFIER.sub("", obj)
    return obj


def comparable(summary: dict[str, Any]) -> dict[str, Any]:
    """What must be the same in both runs: every method's parameters (value, sigma, status),
    s0 and the RMS figures both schemas write, the rejected sightings, the identifiability
    (statuses, determined combinations) and every check's decision."""
    s = _plain(summary)
    if s["schema"] == "joint":
        (session,) = s["sessions"]
        rejected = session["rejected_rows"]
    else:
        rejected = s["methods"]["factor_graph"]["rejected_rows"]
    keep = ("s0", "sky_rms_arcsec", "rms_arcsec", "rms_before_arcsec")
    return {
        "methods": {
            name: {"params": m["params"], "figures": {k: m["figures"].get(k) for k in keep}}
            for name, m in s["methods"].items()
        },
        "rejected_rows": rejected,
        "identifiability": {k: s["identifiability"][k] for k in ("status", "undetermined", "weak")}
        | {"determined_combinations": s["identifiability"]["determined_combinations"]},
        "checks": {name: item["status"] for name, item in s["checks"]["items"].items()},
    }


def test_one_named_instrument_gives_the_numbers_of_no_instrument_column(tmp_path):
    cache: dict = {}
    plain = mg.summarize(mg.run_case(mg.CASE_BY_NAME["cruise"], tmp_path / "plain", cache))
    named = mg.summarize(mg.run_case(mg.CASE_BY_NAME["one-instrument"], tmp_path / "named", cache))
    diff = differences(comparable(named), comparable(plain), "one-instrument")
    assert not diff, f"{len(diff)} difference(s) from the run without the column:\n" + "\n".join(
        diff
    )
