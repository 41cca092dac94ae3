"""Golden answers: today's estimates, sigmas, statuses and check decisions, pinned.

Each case of ``scripts/make_golden.py`` (the bundled example, every simulator preset, a level
INS model, a random walk, a star session by name and by ra/dec, a TPOINT INDAT run with a
``.mod`` model, a two-instrument and a two-night joint run, one named instrument) is run again
here with the current code, from the same seeds, and compared with ``tests/golden/CASE.json``:
every number (estimates, sigmas, combinations, s0, RMS; arcsec) to ``ABS_ARCSEC`` absolute,
every status, check decision, rejected row and name exactly. tests/golden/README.md says when
the files may be regenerated.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
ABS_ARCSEC = 1e-6
"""Absolute tolerance of every number (arcsec; the combinations' coefficients: unitless)."""


def _load_make_golden():
    name = "inscal_fg_make_golden"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / "make_golden.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


mg = _load_make_golden()


def differences(got: Any, want: Any, where: str = "") -> list[str]:
    """Every place where ``got`` differs from ``want``: floats beyond ``ABS_ARCSEC``, anything
    else (strings, booleans, ints, None, keys, lengths) not exactly equal."""
    if isinstance(want, dict):
        if not isinstance(got, dict):
            return [f"{where}: {got!r} is not an object"]
        out = [f"{where}.{k}: missing" for k in want if k not in got]
        out += [f"{where}.{k}: not in the golden file" for k in got if k not in want]
        for k in want:
            if k in got:
                out += differences(got[k], want[k], f"{where}.{k}")
        return out
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [f"{where}: {got!r} != {want!r}"]
        out = []
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            out += differences(g, w, f"{where}[{i}]")
        return out
    if isinstance(want, float) and not isinstance(got, bool) and isinstance(got, int | float):
        if math.isfinite(want) and abs(got - want) <= ABS_ARCSEC:
            return []
        return [f"{where}: {got!r} != {want!r} (diff {got - want:.3g})"]
    if type(got) is not type(want) or got != want:
        return [f"{where}: {got!r} != {want!r}"]
    return []


@pytest.fixture(scope="module")
def sim_cache() -> dict:
    """Simulated sessions shared by the cases that simulate the same thing."""
    return {}


@pytest.mark.parametrize("case", mg.CASES, ids=[c.name for c in mg.CASES])
def test_golden(case, tmp_path_factory, sim_cache):
    want = json.loads(mg.golden_path(case.name).read_text())
    got = json.loads(mg.dump(mg.golden_case(case, tmp_path_factory.mktemp(case.name), sim_cache)))
    diff = differences(got, want, case.name)
    assert not diff, f"{len(diff)} difference(s) from tests/golden/{case.name}.json:\n" + "\n".join(
        diff[:40]
    )


def test_every_case_has_a_golden_file():
    files = {p.stem for p in mg.GOLDEN_DIR.glob("*.json")}
    assert files == {c.name for c in mg.CASES}


def test_differences_sees_small_changes():
    """The comparison itself: a change just beyond the tolerance, a status, a key, a None."""
    want = {"a": {"value": 1.0, "sigma": None, "status": "determined"}, "rows": [3, 5]}
    assert differences(want, want) == []
    near = {"a": {"value": 1.0 + 0.9e-6, "sigma": None, "status": "determined"}, "rows": [3, 5]}
    assert differences(near, want) == []
    for bad in (
        {"a": {"value": 1.0 + 1.1e-6, "sigma": None, "status": "determined"}, "rows": [3, 5]},
        {"a": {"value": 1.0, "sigma": 0.0, "status": "determined"}, "rows": [3, 5]},
        {"a": {"value": 1.0, "sigma": None, "status": "weak"}, "rows": [3, 5]},
        {"a": {"value": 1.0, "sigma": None, "status": "determined"}, "rows": [3]},
        {"a": {"value": 1.0, "sigma": None}, "rows": [3, 5]},
        {"a": {"value": None, "sigma": None, "status": "determined"}, "rows": [3, 5]},
    ):
        assert differences(bad, want), bad
