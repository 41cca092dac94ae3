"""The registry of model checks (inscal_fg/diagnostics/check_registry.py, docs/architecture.md
"Checks: one registry"): a check is one registered entry. A toy check put into the registry
(and nowhere else) appears in the JSON of a single-session run and of a two-instrument run,
in its order, judged, scoped and in the summary line and ``--strict``'s exit status."""

from __future__ import annotations

import json

import numpy as np
import pytest
from inscal_fg.compare import main

from inscal_fg import check_registry, checks
from inscal_fg import simulate as sim


def _toy_rows(bad_rows: set[int]):
    """A toy check: fails when a kept sighting of the fit (or group) is on one of the file rows
    ``bad_rows`` (what a real check would find by itself); reads the group's residuals and its
    session (a :class:`inscal_fg.check_registry.Fit`)."""

    def run(fit: check_registry.Fit) -> checks.Check:
        rows = sorted(int(r) for r in fit.fr.row if int(r) in bad_rows)
        stat = {"count": len(rows), "kept": int(fit.fr.z.shape[0]), "sightings": fit.session.n}
        thr = {"count_max": 0}
        if rows:
            return checks.Check(
                "toy", "failed", stat, thr, f"toy rows {rows}", "drop them", {"rows": rows}
            )
        return checks.Check("toy", "passed", stat, thr, "no toy row", None, {"rows": []})

    return run


@pytest.fixture
def toy(monkeypatch):
    """Register the toy check (order 45: after filter_health, before outliers), monkeypatched
    into the registry only; returns a setter of the rows it fails on."""
    bad: set[int] = set()
    entry = check_registry.CheckEntry(
        "toy", 45, "a toy check (tests/test_check_registry.py)", _toy_rows(bad)
    )
    monkeypatch.setitem(check_registry.CHECKS, "toy", entry)
    return bad


def _order_with_toy() -> list[str]:
    order = list(checks.CHECK_ORDER) + ["resonance"]  # a ship's run: the resonance check too
    order.insert(order.index("outliers"), "toy")
    return order


def test_the_built_in_entries_are_the_check_order_and_name_their_docs():
    """The registry holds every check of the JSON's items: those of every run in CHECK_ORDER,
    then those of some runs only (``applies``: the ship runs' resonance, the fixed mounts'
    sky_structure), each with a
    doc pointing at the section that documents it."""
    names = [e.name for e in check_registry.entries() if e.applies is None]
    assert names == list(checks.CHECK_ORDER)
    some = [e.name for e in check_registry.entries() if e.applies is not None]
    assert some == ["resonance", "sky_structure"]
    for e in check_registry.entries():
        assert "docs/compare.md#model-checks" in e.doc and "\n" not in e.doc


@pytest.mark.parametrize("failing", [True, False])
def test_a_registered_toy_check_is_in_a_single_run(tmp_path, capsys, toy, failing):
    """Single session: the toy is in ``items`` in its order, judges the factor graph, and,
    failing, is in ``failed``, ``failed_delivered``, the summary line (the table's first line,
    with its message listed) and exit 4 under --strict; passing, the run's verdict is what it
    was (all passed)."""
    table, truth = sim.simulate(sim.preset("cruise", n=600), 1)
    csv = str(tmp_path / "cruise.csv")
    sim.write_session(table, truth, csv)
    if failing:
        toy.update({7, 11})
    out = tmp_path / "one.json"
    rc = main([csv, "--json", str(out), "--strict"])
    table_out = capsys.readouterr().out
    ch = json.loads(out.read_text())["checks"]
    assert table_out.splitlines()[0] == ch["summary"]
    assert list(ch["items"]) == _order_with_toy()
    item = ch["items"]["toy"]
    assert item["judges"] == ["factor_graph"] and item["scope"] == "delivered"
    assert item["statistic"]["sightings"] == 600
    if failing:
        assert rc == 4
        assert item["status"] == "failed" and item["rows"] == [7, 11]
        assert ch["failed"] == ["toy"] and ch["failed_delivered"] == ["toy"]
        assert ch["summary"] == "checks: FAILED toy"
        assert not ch["all_passed"]
        assert "toy: toy rows [7, 11]" in table_out
    else:
        assert rc == 0
        assert item["status"] == "passed"
        assert ch["summary"] == "checks: all passed" and ch["all_passed"]


def test_a_registered_toy_check_is_per_group_in_a_two_instrument_run(tmp_path, toy):
    """Two instruments, one session: the same function runs on each (session, instrument)
    group; it fails on T2's group only (the rows given are T2's), and the run says so in
    ``failed_at``, ``failed_delivered``, the item's message and ``groups`` and the summary
    line (``toy (T2)``), with exit 4 under --strict."""
    table, truth = sim.simulate_ship("two-instruments", 3, n=300)[0]
    csv = str(tmp_path / "ship.csv")
    sim.write_session(table, truth, csv)
    inst = table["instrument"].to_numpy()
    t2_rows = [int(r) + 2 for r in np.flatnonzero(inst == "T2")[[5, 50]]]  # file rows (header 1)
    toy.update(t2_rows)
    out = tmp_path / "two.json"
    rc = main([csv, "--methods", "factor_graph", "--json", str(out), "--strict", "--quiet"])
    assert rc == 4
    ch = json.loads(out.read_text())["checks"]
    assert list(ch["items"]) == _order_with_toy()
    item = ch["items"]["toy"]
    assert item["status"] == "failed" and item["judges"] == ["factor_graph"]
    assert item["scope"] == "delivered"
    groups = {(g["session"], g["instrument"]): g for g in item["groups"]}
    assert set(groups) == {(1, "T1"), (1, "T2")}
    assert groups[(1, "T1")]["status"] == "passed"
    assert groups[(1, "T2")]["status"] == "failed" and groups[(1, "T2")]["rows"] == t2_rows
    assert groups[(1, "T1")]["statistic"]["sightings"] == int(np.sum(inst == "T1"))
    assert item["message"] == f"T2: toy rows {t2_rows}"
    assert {"check": "toy", "session": 1, "instrument": "T2"} in ch["failed_at"]
    assert "toy" in ch["failed"] and "toy" in ch["failed_delivered"]
    assert "toy (T2)" in ch["summary"]
    assert "toy" not in ch["failed_references"]


def test_the_advice_rules_are_the_same_in_both_kinds_of_run():
    """The cross-check advice is one rule table: a failed whiteness group beside a failed
    INS-model group of the same place gets the rerun advice; a model-dependent INS answer
    does not give it; the whole run's record stands in where the group has none."""
    wh = checks.Check("whiteness", "failed", advice="fit the drift")
    ins = checks.Check("ins_model", "failed", {"other_model": "euler"})
    check_registry.apply_advice({"whiteness": (None, [(wh, 0, None)]),
                                 "ins_model": (None, [(ins, 0, None)])})  # fmt: skip
    assert wh.advice.startswith("the INS model check fails too: rerun with --ins-model euler")
    assert wh.advice.endswith("; fit the drift")
    dep = checks.Check("ins_model", "failed", {"other_model": "euler", "model_dependent": []})
    wh2 = checks.Check("whiteness", "failed", advice="x")
    check_registry.apply_advice({"whiteness": (None, [(wh2, 0, None)]),
                                 "ins_model": (None, [(dep, 0, None)])})  # fmt: skip
    assert wh2.advice == "x"
    fh = checks.Check("filter_health", "failed", advice="use the factor graph")
    noise_top = checks.Check("noise_level", "failed", {"s0": 2.5})
    check_registry.apply_advice({"noise_level": (noise_top, []),
                                 "filter_health": (None, [(fh, 1, "T2")])})  # fmt: skip
    assert fh.advice.startswith("the filters use the session's sigma columns, which the "
                                "noise-level check finds 2.50 times too small")  # fmt: skip
