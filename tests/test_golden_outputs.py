"""Golden outputs: the whole JSON object and the whole printed table of each golden case.

Every case of ``scripts/make_golden_outputs.py`` (the cases of ``scripts/make_golden.py``: the
bundled example, the presets, a random walk, star sessions, the MMT INDAT run with a ``.mod``
model, a two-instrument and a two-night joint run, one named instrument; plus a fixed mount
from a CSV, a joint run of two fixed-mount nights, a joint random walk and a run of two methods
with a prior) is run again here and its ``--json`` object and its table compared with
``tests/golden/outputs/CASE.json`` and ``CASE.txt`` exactly: every key and every value (floats
bit for bit; the order of an object's keys is not compared, see :func:`json_differences`),
every byte of the table; only the run times, the version and the absolute paths are masked.
It pins what a restructuring of the outputs (issue 22: one result builder and one table
writer) must keep (tests/golden/README.md says when the files may be regenerated).
"""

from __future__ import annotations

import difflib
import importlib.util
import json
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    name = "inscal_fg_make_golden_outputs"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / "make_golden_outputs.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


mgo = _load()


def _diff(got: str, want: str, what: str) -> str:
    lines = list(
        difflib.unified_diff(
            want.splitlines(), got.splitlines(), f"golden {what}", f"now {what}", lineterm="", n=1
        )
    )
    return "\n".join(lines[:60])


def json_differences(got: Any, want: Any, where: str = "") -> list[str]:
    """Every place where ``got`` differs from ``want``: a key missing or added, a value not
    exactly equal (floats bit for bit, ``1`` is not ``1.0`` nor ``true``), a list of another
    length or order (scripts/golden_diff.py's comparison, which checks a regeneration too).
    The order of an object's keys is not compared: JSON objects are unordered, and the one
    result builder writes both kinds of run in one order (tests/golden/README.md)."""
    out = []
    for kind, place, old, new in mgo.gd.differences(got, want, where):
        changed = f"{str(new)[:200]} != {str(old)[:200]}"
        out.append(f"{place}: {changed if kind == 'changed' else kind}")
    return out


@pytest.fixture(scope="module")
def sim_cache() -> dict:
    return {}


@pytest.mark.parametrize("case", mgo.CASES, ids=[c.name for c in mgo.CASES])
def test_golden_outputs(case, tmp_path_factory, sim_cache):
    pj, pt = mgo.paths_of(case.name)
    got_json, got_text = mgo.outputs(case, tmp_path_factory.mktemp(case.name), sim_cache)
    want_json, want_text = pj.read_text(), pt.read_text()
    diff = json_differences(json.loads(got_json), json.loads(want_json), case.name)
    assert not diff, f"{case.name}: the JSON changed:\n" + "\n".join(diff[:40])
    assert got_text == want_text, f"{case.name}: the table changed:\n" + _diff(
        got_text, want_text, pt.name
    )


def test_every_case_has_its_two_files():
    names = {p.stem for p in mgo.OUTPUT_DIR.iterdir()}
    assert names == {c.name for c in mgo.CASES}
    for c in mgo.CASES:
        pj, pt = mgo.paths_of(c.name)
        assert pt.read_text().strip(), c.name  # every case printed a table
        assert "estimators" in json.loads(pj.read_text()), c.name


def test_json_differences_sees_every_change_but_key_order():
    want = {"a": {"v": 1.0, "s": None, "ok": True}, "rows": [3, 5]}
    assert json_differences({"rows": [3, 5], "a": {"ok": True, "s": None, "v": 1.0}}, want) == []
    for bad in (
        {"a": {"v": 1.0 + 2**-52, "s": None, "ok": True}, "rows": [3, 5]},
        {"a": {"v": 1, "s": None, "ok": True}, "rows": [3, 5]},
        {"a": {"v": 1.0, "s": None, "ok": 1}, "rows": [3, 5]},
        {"a": {"v": 1.0, "s": 0.0, "ok": True}, "rows": [3, 5]},
        {"a": {"v": 1.0, "s": None, "ok": True}, "rows": [5, 3]},
        {"a": {"v": 1.0, "s": None}, "rows": [3, 5]},
        {"a": {"v": 1.0, "s": None, "ok": True, "new": 0}, "rows": [3, 5]},
    ):
        assert json_differences(bad, want), bad


def test_the_masks_keep_what_they_must():
    """Only run times, the version and paths are masked: a changed number, key order or
    table line is still seen."""
    folder = Path("/tmp/some/case")
    obj = {"inscal_fg_version": "1.2", "a": {"time_s": 0.5, "value": 1.0}, "file": str(folder)}
    text = mgo.mask_json(obj, folder)
    assert json.loads(text) == {
        "inscal_fg_version": "<version>",
        "a": {"time_s": "<time>", "value": 1.0},
        "file": "<DIR>",
    }
    assert mgo.mask_json({"a": {"value": 1.0 + 1e-15}}, folder) != mgo.mask_json(
        {"a": {"value": 1.0}}, folder
    )
    assert mgo.mask_json({"b": 1, "a": 2}, folder) != mgo.mask_json({"a": 2, "b": 1}, folder)
    table = "x 1.23 s\nrun time: factor graph 0.12 s, EKF 3.40 s\n"
    assert mgo.mask_text(table, folder) == "x 1.23 s\nrun time: factor graph <t> s, EKF <t> s\n"
