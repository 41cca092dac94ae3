"""The INS time delay in joint runs (issue 23): one ``latency`` per INS and session, as the INS
terms (``latency#1``, ``latency#2``; one value with ``--shared latency``), never per
instrument."""

from __future__ import annotations

import json

import numpy as np
import pytest
from inscal_fg.frames import Model
from inscal_fg.session import session_from_frame

from inscal_fg import compare, joint
from inscal_fg import simulate as sim

PARAMS = "dpitch,dheading,tilt_bow,tilt_stbd,c,b,g,h,latency"


def _night(tmp_path, seed, latency_ms):
    table, truth = sim.simulate(sim.preset("latency", n=800, params_arcsec={
        **sim.preset("latency").params_arcsec, "latency": latency_ms}), seed)  # fmt: skip
    path = tmp_path / f"night{seed}.csv"
    sim.write_session(table, truth, str(path))
    return str(path)


def test_two_nights_fit_one_delay_each(tmp_path, capsys):
    a, b = _night(tmp_path, 1, 5.0), _night(tmp_path, 2, 15.0)
    out = tmp_path / "j.json"
    rc = compare.main([a, b, "--params", PARAMS, "--methods", "factor_graph",
                       "--json", str(out)])  # fmt: skip
    assert rc == 0
    obj = json.loads(out.read_text())
    labels = [k for k in obj["parameters"] if k.startswith("latency")]
    assert labels == ["latency#1", "latency#2"]
    for label, true in (("latency#1", 5.0), ("latency#2", 15.0)):
        p = obj["parameters"][label]
        assert p["session"] == int(label[-1]) and abs(p["value"] - true) < 4 * p["sigma"] + 0.05
    assert "latency#2 ms" in capsys.readouterr().out  # the table's session block, in ms
    out = tmp_path / "s.json"  # --shared latency: one delay for both nights
    rc = compare.main([a, b, "--params", PARAMS, "--methods", "factor_graph", "--quiet",
                       "--shared", "latency", "--json", str(out)])  # fmt: skip
    assert rc == 0
    obj = json.loads(out.read_text())
    assert [k for k in obj["parameters"] if k.startswith("latency")] == ["latency"]
    assert obj["parameters"]["latency"]["session"] is None


def test_one_delay_for_two_instruments_on_one_ins():
    ((t, tr),) = sim.simulate_ship("two-instruments", 5, n=300)
    s = session_from_frame(t, path="inst.csv")
    model = Model("euler", ("dpitch", "dheading", "tilt_bow", "c", "h", "latency"))
    plan = joint.plan_params([s], model)
    assert "latency" in plan.names and not any("latency@" in n for n in plan.names)
    assert [n for n in plan.names if n.startswith("tilt_bow")] == ["tilt_bow@T1", "tilt_bow@T2"]
    with pytest.raises(Exception) as err:  # an instrument's own delay: refused in one line
        joint.plan_params([s], model, qualified_params=["latency@T1"])
    assert "qualify a theodolite term" in str(err.value)
    assert np.all(plan.copy[model.index("latency")] == plan.names.index("latency"))
