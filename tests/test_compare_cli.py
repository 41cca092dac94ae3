"""The compare command as a user runs it (subprocess, ``sys.executable -m inscal_fg.compare``).

One full run on the bundled example session (every output) is shared by several tests through a
module-scoped fixture; the options run on a small simulated session with the factor graph only,
to keep the file well under a minute. Independent references: the forward model (frames) for
the residual columns, the great-circle separation for the apply round trip, and the published
TPOINT fit of the MMT pointing run tests/data/k_and_e.dat.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from inscal_fg.frames import ARCSEC, DEFAULT_PARAMS, THEODOLITE_PARAMS, reading_to_level
from inscal_fg.session import read_session

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = Path(str(importlib.resources.files("inscal_fg") / "data" / "example_session.csv"))
K_AND_E = ROOT / "tests" / "data" / "k_and_e.dat"
DOC = ROOT / "docs" / "compare.md"


def run(*args: str, module: str = "inscal_fg.compare", cwd: Path | None = None):
    return subprocess.run(
        [sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=cwd
    )


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def sep_arcsec(az1, el1, az2, el2):
    """Great-circle angle (haversine) between directions, rad in, arcsec out."""
    s = np.sin((el2 - el1) / 2) ** 2 + np.cos(el1) * np.cos(el2) * np.sin((az2 - az1) / 2) ** 2
    return 2 * np.arcsin(np.sqrt(s)) / ARCSEC


def assert_one_line_error(r: subprocess.CompletedProcess, code: int = 2) -> str:
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith("warning:")]
    assert len(lines) == 1, r.stderr
    return lines[0]


# --------------------------------------------------------------------------------------------
# The documented JSON shape (docs/compare.md); None in a type tuple means null is allowed
# --------------------------------------------------------------------------------------------
NUM = (int, float)
NUM_OR_NULL = (int, float, type(None))
STR_OR_NULL = (str, type(None))
PARAM_ENTRY = {"value": NUM, "sigma": NUM_OR_NULL, "determined": bool, "status": str}
ESTIMATOR = {
    "status": str,
    "error": STR_OR_NULL,
    "method": STR_OR_NULL,
    "params": {"*": PARAM_ENTRY},
    "derived": dict,
    "rms_arcsec": NUM_OR_NULL,
    "rms_all_arcsec": NUM_OR_NULL,
    "rms_before_arcsec": NUM_OR_NULL,
    "sky_rms_arcsec": NUM_OR_NULL,
    "s0": NUM_OR_NULL,
    "iterations": (int, type(None)),
    "time_s": NUM,
    "rejected_rows": [int],
    "series": {"*": [{"t_s": NUM, "value": NUM, "sigma": NUM_OR_NULL}]},
    "details": dict,
}
SHAPE = {
    "inscal_fg_version": str,
    "command": [str],
    "session": {
        "file": STR_OR_NULL,
        "bundled_example": bool,
        "format": str,
        "rows": int,
        "t_start_s": NUM,
        "t_end_s": NUM,
        "span_s": NUM,
        "utc_start": STR_OR_NULL,
        "utc_end": STR_OR_NULL,
        "warnings": [str],
    },
    "model": {
        "ins_model": str,
        "params": [str],
        "robust": str,
        "priors": {"*": {"value": NUM, "sigma": NUM}},
        "random_walk": {"*": NUM},
        "knot_s": NUM_OR_NULL,
        "auto": dict,
    },
    "estimators": {"*": ESTIMATOR},
    "identifiability": {"weak_directions": [dict], "notes": [str]},
    "checks": {
        "all_passed": bool,
        "failed": [str],
        "summary": str,
        "items": {
            "*": {
                "status": str,
                "statistic": dict,
                "threshold": dict,
                "message": str,
                "advice": STR_OR_NULL,
            }
        },
    },
}
TRUTH_SHAPE = {
    "file": str,
    "ins_model": str,
    "params": {"*": NUM},
    "reference": {"*": NUM},
    "errors": {"*": {"*": NUM}},
    "track_rms_error": {"*": {"*": {"all": NUM, "second_half": NUM_OR_NULL}}},
}


CHECK_DETAILS = {
    "whiteness": {"drifting": [str], "suggested": (dict, type(None)), "alternatives": dict},
    "filter_health": {"diverged": [str], "notes": [str]},
    "outliers": {"rows": [int]},
    "passes": {"pass_ids": [str]},
}
"""Keys beyond the common ones of each check (docs/compare.md, "Model checks")."""


TPOINT_SHAPE = {"azimuth_zero": str, "terms": {"*": {"value": NUM_OR_NULL, "sigma": NUM_OR_NULL}}}


def check_shape(obj, shape, path="$") -> list[str]:
    """Problems of ``obj`` against ``shape``: a type or tuple of types; a list with one item
    shape (every element); a dict of required keys (extra keys allowed) or ``{"*": shape}`` (any
    keys, every value)."""
    problems: list[str] = []
    if isinstance(shape, dict):
        if not isinstance(obj, dict):
            return [f"{path}: expected an object, got {type(obj).__name__}"]
        if "*" in shape:
            for k, v in obj.items():
                problems += check_shape(v, shape["*"], f"{path}.{k}")
        else:
            for k, sub in shape.items():
                if k not in obj:
                    problems.append(f"{path}.{k}: missing")
                else:
                    problems += check_shape(obj[k], sub, f"{path}.{k}")
    elif isinstance(shape, list):
        if not isinstance(obj, list):
            return [f"{path}: expected a list, got {type(obj).__name__}"]
        for i, v in enumerate(obj):
            problems += check_shape(v, shape[0], f"{path}[{i}]")
    else:
        types = shape if isinstance(shape, tuple) else (shape,)
        if isinstance(obj, bool) and bool not in types:
            problems.append(f"{path}: bool where {types} expected")
        elif not isinstance(obj, types):
            problems.append(f"{path}: {type(obj).__name__} where {types} expected")
    return problems


def shape_keys(shape) -> set[str]:
    keys: set[str] = set()
    if isinstance(shape, dict):
        for k, v in shape.items():
            if k != "*":
                keys.add(k)
            keys |= shape_keys(v)
    elif isinstance(shape, list):
        keys |= shape_keys(shape[0])
    return keys


def test_shape_checker_catches_problems():
    good = {"a": 1, "b": [{"c": "x"}], "d": {"k": 1.5}}
    shape = {"a": int, "b": [{"c": str}], "d": {"*": NUM}}
    assert check_shape(good, shape) == []
    assert check_shape({"a": "1", "b": [{"c": "x"}], "d": {}}, shape) == [
        "$.a: str where (<class 'int'>,) expected"
    ]
    assert len(check_shape({"b": [{"c": 2}], "d": {"k": None}}, shape)) == 3


def test_documentation_names_every_json_key():
    text = DOC.read_text()
    keys = shape_keys(SHAPE) | shape_keys(TRUTH_SHAPE) | shape_keys(TPOINT_SHAPE)
    keys |= shape_keys(CHECK_DETAILS) | set(CHECK_DETAILS)
    from inscal_fg.checks import CHECK_ORDER

    keys |= set(CHECK_ORDER) | {"diverged", "passed", "not_applicable"}
    missing = [k for k in keys | {"truth", "tpoint_terms"} if f"`{k}`" not in text]
    assert missing == []


# --------------------------------------------------------------------------------------------
# One full run on the bundled example
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def example(tmp_path_factory):
    out = tmp_path_factory.mktemp("example")
    paths = {
        "json": out / "result.json",
        "residuals": out / "residuals.csv",
        "plots": out / "figures",
        "cal": out / "cal.json",
    }
    before = sha(EXAMPLE)
    r = run(
        "--json", str(paths["json"]),
        "--residuals", str(paths["residuals"]),
        "--plot", str(paths["plots"]),
        "--save-calibration", str(paths["cal"]),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert sha(EXAMPLE) == before  # the input is never modified
    return r, paths, json.loads(paths["json"].read_text())


def test_table_has_every_parameter_method_and_truth(example):
    r, _, obj = example
    out = r.stdout
    for name in DEFAULT_PARAMS["euler"]:
        assert re.search(rf"^{name}\s", out, re.M), name
    header = next(ln for ln in out.splitlines() if ln.startswith("parameter"))
    for label in ("factor graph", "paper KF", "EKF", "truth", "err FG", "err KF", "err EKF"):
        assert label in header
    for text in (
        "residual RMS",
        "before calibration",
        "after factor graph",
        "rejected",
        "run time",
    ):
        assert text in out
    # the table shows the JSON's numbers: the factor graph's h value +- sigma
    h = obj["estimators"]["factor_graph"]["params"]["h"]
    row = next(ln for ln in out.splitlines() if ln.startswith("h "))
    assert f"{h['value']:.2f} +- {h['sigma']:.2f}" in row
    # undetermined parameters are shown as such, with the determined combination
    fg = obj["estimators"]["factor_graph"]["params"]
    for name, ent in fg.items():
        row = next(ln for ln in out.splitlines() if ln.startswith(name + " "))
        assert ("undetermined" in row) == (ent["determined"] is False)
    if any(e["determined"] is False for e in fg.values()):
        for c in obj["identifiability"]["determined_combinations"]:
            assert c["expression"] in out


def test_json_matches_documented_shape(example):
    _, _, obj = example
    assert check_shape(obj, SHAPE) == []
    assert set(obj["estimators"]) == {"factor_graph", "kalman_paper", "ekf"}
    assert "truth" in obj  # the example ships NAME.truth.json
    assert check_shape(obj["truth"], TRUTH_SHAPE) == []
    s = obj["session"]
    assert s["bundled_example"] is True
    assert s["rows"] == read_session(EXAMPLE).n
    assert s["span_s"] == pytest.approx(s["t_end_s"] - s["t_start_s"])
    for ent in obj["estimators"].values():
        assert ent["status"] == "ok"
        assert ent["rms_arcsec"] < ent["rms_before_arcsec"]
    fg = obj["estimators"]["factor_graph"]
    for name, ent in fg["params"].items():
        assert (ent["sigma"] is None) == (ent["determined"] is False), name
    from inscal_fg.checks import CHECK_ORDER

    items = obj["checks"]["items"]
    assert list(items) == list(CHECK_ORDER) + ["resonance"]  # a ship's run
    for name, item in items.items():
        assert item["status"] in ("passed", "failed", "not_applicable"), name
        assert check_shape(item, CHECK_DETAILS.get(name, {})) == [], name
    assert obj["checks"]["failed"] == [n for n, i in items.items() if i["status"] == "failed"]


def test_truth_errors_are_value_minus_truth(example):
    _, _, obj = example
    truth = json.loads((EXAMPLE.with_name("example_session.truth.json")).read_text())
    for method, errs in obj["truth"]["errors"].items():
        params = obj["estimators"][method]["params"]
        assert errs, method
        for name, err in errs.items():
            if name in ("I", "A_c_deg"):  # derived from the tilt pair, checked below
                continue
            assert err == pytest.approx(params[name]["value"] - truth["params"][name], abs=1e-9)
    tb, ts = truth["params"]["tilt_bow"], truth["params"]["tilt_stbd"]
    assert obj["truth"]["reference"]["I"] == pytest.approx(np.hypot(tb, ts), rel=1e-12)
    a_c = np.degrees(np.arctan2(ts, tb)) % 360
    assert obj["truth"]["reference"]["A_c_deg"] == pytest.approx(a_c, rel=1e-12)


def test_residuals_csv_against_independent_geometry(example):
    """Before: the raw reading carried into the level frame with the reported attitude
    (frames.reading_to_level) is as far from the reference as the sky residual says (rotations
    keep angles; the (daz cos el, del) metric agrees to second order). RMS after equals the
    JSON's."""
    _, paths, obj = example
    df = pd.read_csv(paths["residuals"])
    s = read_session(EXAMPLE)
    assert list(df["row"]) == list(s.row)
    for col in ("ref_az_deg", "ref_el_deg", "weight", "rejected", "res_az_after_arcsec"):
        assert col in df.columns
    np.testing.assert_allclose(np.radians(df["ref_az_deg"]), s.ref_az, atol=1e-11)
    az_l, el_l = reading_to_level(s.theo_az, s.theo_el, s.roll, s.pitch, s.heading)
    sep = sep_arcsec(az_l, el_l, s.ref_az, s.ref_el)
    np.testing.assert_allclose(df["res_before_arcsec"], sep, rtol=2e-3, atol=1e-3)
    kept = df["rejected"] == 0
    r = df.loc[kept, ["res_az_after_arcsec", "res_el_after_arcsec"]].to_numpy()
    assert np.sqrt(np.mean(r**2)) == pytest.approx(
        obj["estimators"]["factor_graph"]["rms_arcsec"], rel=1e-9
    )
    assert set(df.loc[~kept, "row"]) == set(obj["estimators"]["factor_graph"]["rejected_rows"])


def test_figures_written(example):
    _, paths, _ = example
    files = sorted(p.name for p in paths["plots"].iterdir())
    assert files == ["convergence.png", "pointing.png", "residuals.png"]  # no series.png:
    # no random walk; pointing.png: TPOINT's residual figures (issue 24)
    for name in files:
        data = (paths["plots"] / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert not [p for p in paths["plots"].iterdir() if p.name.endswith(".tmp")]


def test_saved_calibration_applied_to_its_session_gives_the_references(example, tmp_path):
    """The ship's recalibration use: apply CAL.json to the session it came from; each corrected
    direction lies as far from the star's reference direction as that sighting's fitted sky
    residual, so the corrected directions are the references to within the fitted residuals."""
    _, paths, obj = example
    cal = json.loads(paths["cal"].read_text())
    assert cal["params_order"] == obj["model"]["params"]
    assert cal["source"]["rows"] == obj["session"]["rows"]
    out = tmp_path / "corrected.csv"
    r = run(str(paths["cal"]), str(EXAMPLE), "--out", str(out), module="inscal_fg.apply")
    assert r.returncode == 0, r.stderr
    corr = pd.read_csv(out)
    s = read_session(EXAMPLE)
    sep = sep_arcsec(np.radians(corr["level_az_deg"]), np.radians(corr["level_el_deg"]),
                     s.ref_az, s.ref_el)  # fmt: skip
    res = pd.read_csv(paths["residuals"])
    np.testing.assert_allclose(sep, res["res_after_arcsec"], rtol=2e-3, atol=2e-3)
    kept = res["rejected"] == 0
    rms_sep = np.sqrt(np.mean(sep[kept] ** 2) / 2)  # per component, as rms_arcsec
    assert rms_sep == pytest.approx(obj["estimators"]["factor_graph"]["rms_arcsec"], rel=5e-3)
    assert (corr["level_sigma_el_arcsec"] > 0).all()


# --------------------------------------------------------------------------------------------
# Options, on a small simulated session with the factor graph only
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("small")
    session = d / "s.csv"
    r = run("--scenario", "outliers", "--n", "600", "--seed", "7", "--out", str(session),
            module="inscal_fg.simulate")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return session


def fg_json(session: Path, tmp: Path, *opts: str) -> dict:
    out = tmp / "o.json"
    r = run(str(session), "--methods", "factor_graph", "--quiet", "--json", str(out), *opts)
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""  # --quiet
    return json.loads(out.read_text())


def test_params_prior_and_robust_options(small, tmp_path):
    truth = json.loads(small.with_name("s.truth.json").read_text())
    obj = fg_json(small, tmp_path, "--prior", "tilt_stbd=-15+-0.5", "--robust", "huber")
    fg = obj["estimators"]["factor_graph"]
    assert obj["model"]["priors"] == {"tilt_stbd": {"value": -15.0, "sigma": 0.5}}
    # the prior separates droll from the starboard tilt
    assert fg["params"]["droll"]["determined"] is True
    # droll and tilt_stbd enter as one combination: the data say nothing about tilt_stbd
    # alone, so its sigma is the prior's, and droll's is that plus the combination's sigma
    assert fg["params"]["tilt_stbd"]["sigma"] == pytest.approx(0.5, rel=1e-3)
    assert 0.5 < fg["params"]["droll"]["sigma"] < 0.7
    assert abs(fg["params"]["droll"]["value"] - truth["params"]["droll"]) < 5 * (
        fg["params"]["droll"]["sigma"] + 0.5
    )
    # huber rejects the simulated misidentifications
    outliers = set(truth["outlier_rows"])
    rejected = set(fg["rejected_rows"])
    assert outliers and len(rejected & outliers) >= 0.9 * len(outliers)
    assert len(rejected - outliers) <= 0.02 * obj["session"]["rows"]

    names = "dpitch,dheading,tilt_bow,c,b,g,h"
    obj2 = fg_json(small, tmp_path, "--params", names, "--robust", "none")
    assert list(obj2["estimators"]["factor_graph"]["params"]) == names.split(",")
    assert obj2["model"]["robust"] == "none"
    assert obj2["estimators"]["factor_graph"]["rejected_rows"] == []
    # without the robust kernel the outliers spoil the fit
    assert obj2["estimators"]["factor_graph"]["rms_arcsec"] > 3 * fg["rms_arcsec"]


def test_level_model_tukey_and_truth_option(small, tmp_path):
    other = tmp_path / "elsewhere.json"
    other.write_text(small.with_name("s.truth.json").read_text())
    obj = fg_json(small, tmp_path, "--ins-model", "level", "--robust", "tukey", "--truth",
                  str(other))  # fmt: skip
    assert obj["truth"]["file"] == str(other)
    assert obj["model"]["ins_model"] == "level"
    assert list(obj["estimators"]["factor_graph"]["params"]) == list(DEFAULT_PARAMS["level"])
    assert obj["model"]["robust"] == "tukey"
    # truth is euler: the INS terms have no comparable truth, the theodolite terms do
    errs = obj["truth"]["errors"]["factor_graph"]
    assert "eps_n" not in errs and "h" in errs


def test_random_walk_option(small, tmp_path):
    """--random-walk: the factor graph smooths the parameter over knots (drift module) and the
    EKF gets process noise; both return the track in ``series``. Without a prior the
    droll/tilt_stbd degeneracy is the one solver's gauge tie, as in a constant run (it used to
    stop the smoother with exit 3): both undetermined, their combination determined, the
    walked dheading determined."""
    out = tmp_path / "rw.json"
    rw = ["--random-walk", "dheading=0.05", "--knot-s", "30"]
    figs = tmp_path / "figs"
    r = run(str(small), "--methods", "factor_graph,ekf", "--quiet", "--json", str(out), *rw,
            "--prior", "tilt_stbd=-15+-1", "--plot", str(figs))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (figs / "series.png").read_bytes()[:4] == b"\x89PNG"
    obj = json.loads(out.read_text())
    assert obj["model"]["random_walk"] == {"dheading": 0.05} and obj["model"]["knot_s"] == 30
    t0, t1 = obj["session"]["t_start_s"], obj["session"]["t_end_s"]
    knots = obj["estimators"]["factor_graph"]["series"]["dheading"]  # knots span the session
    assert len(knots) >= (t1 - t0) / 30 and knots[0]["t_s"] <= t0 and knots[-1]["t_s"] >= t1
    ekf = obj["estimators"]["ekf"]["series"]["dheading"]  # one per knot interval with data
    times = [q["t_s"] for q in ekf]
    assert len(times) >= 2 and times == sorted(times) and t0 <= times[0] and times[-1] <= t1
    # truth is the true track at the last sighting; the track error is reported per method
    truth = obj["truth"]  # the simulated INS terms drift: the truth file has their tracks
    assert "dheading" in json.loads(small.with_name("s.truth.json").read_text())["series"]
    assert set(truth["track_rms_error"]) == {"factor_graph", "ekf"}
    fg_err = truth["track_rms_error"]["factor_graph"]["dheading"]["all"]
    assert fg_err < 3 * knots[-1]["sigma"] + 1.0  # the smoother follows the true track
    assert check_shape(obj, SHAPE) == [] and check_shape(truth, TRUTH_SHAPE) == []
    free = tmp_path / "free.json"
    r = run(str(small), "--methods", "factor_graph", "--quiet", "--json", str(free), *rw)
    assert r.returncode == 0, r.stderr
    fg = json.loads(free.read_text())["estimators"]["factor_graph"]["params"]
    assert fg["droll"]["status"] == fg["tilt_stbd"]["status"] == "undetermined"
    assert fg["droll"]["sigma"] is None and fg["dheading"]["status"] == "determined"
    combos = json.loads(free.read_text())["identifiability"]["determined_combinations"]
    assert any(set(c["coefficients"]) >= {"droll", "tilt_stbd"} for c in combos), combos


def test_drift_residuals_rebuilt_from_the_knots(small):
    """The residuals after a random-walk fit are rebuilt here from the reported knots (linear
    interpolation, report.per_sighting_x); they must give the smoother's own RMS."""
    from inscal_fg.frames import Model

    from inscal_fg import compare, report

    s = read_session(small)
    opts = {
        "priors": {"tilt_stbd": (-15.0, 1.0)},
        "robust": "huber",
        "sigma_arcsec": None,
        "random_walk": {"dpitch": 0.05, "dheading": 0.05},
        "knot_s": 30.0,
        "history": False,
    }
    runs = compare.run_methods(s, Model(), ["factor_graph"], opts, compare.Progress(False))
    est = runs["factor_graph"].estimate
    comp = report.Comparison(session=s, model=Model(), runs=runs, random_walk=opts["random_walk"])
    obj = report.build_json(comp)
    assert obj["estimators"]["factor_graph"]["rms_arcsec"] == pytest.approx(
        est.rms_arcsec, rel=1e-9
    )


def test_single_figure_and_cli_entry_point(small, tmp_path, capsys):
    png = tmp_path / "res.png"
    out = tmp_path / "o.json"
    r = run("compare", str(small), "--methods", "factor_graph", "--plot", str(png),
            "--robust", "cauchy", "--json", str(out), module="inscal_fg")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "factor graph" in r.stdout and "robust cauchy" in r.stdout
    assert json.loads(out.read_text())["model"]["robust"] == "cauchy"
    assert png.read_bytes()[:4] == b"\x89PNG" and sorted(tmp_path.iterdir()) == [out, png]
    from inscal_fg.cli import main as cli_main

    assert cli_main(["--help"]) == 0
    usage = capsys.readouterr().out
    assert all(c in usage for c in ("compare", "simulate", "plan", "drift", "apply"))
    assert cli_main(["nonsense"]) == 2 and "unknown command" in capsys.readouterr().err
    # the installed console script (pyproject: inscal-fg = inscal_fg.cli:main)
    script = Path(sys.executable).with_name("inscal-fg")
    r = subprocess.run([str(script), "apply", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "usage: inscal-fg apply" in r.stdout


def test_sort_option(small, tmp_path, capsys):
    """A session out of time order is refused (exit 2) unless --sort."""
    from inscal_fg.compare import main

    lines = small.read_text().splitlines()
    shuffled = tmp_path / "shuffled.csv"
    shuffled.write_text("\n".join([lines[0], *lines[1:][::-1]]) + "\n")
    assert main([str(shuffled), "--methods", "factor_graph", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
    out = tmp_path / "o.json"
    code = main([str(shuffled), "--methods", "factor_graph", "--quiet", "--sort", "--json",
                 str(out)])  # fmt: skip
    assert code == 0
    assert json.loads(out.read_text())["session"]["rows"] == len(lines) - 1


def test_progress_line_on_a_terminal(monkeypatch):
    """The progress display writes to a terminal only, after the delay, and erases itself."""
    import io
    import time

    from inscal_fg import compare

    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(compare, "PROGRESS_AFTER_S", 0.0)
    tty = Tty()
    with compare.Progress(True, tty).step("running factor_graph") as note:
        note("huber", 1, 3)
        time.sleep(0.3)
    text = tty.getvalue()
    assert "running factor_graph (huber 1/3)" in text and text.endswith("\r")
    pipe = io.StringIO()  # not a terminal: nothing
    with compare.Progress(True, pipe).step("x") as note:
        note("huber", 1, 3)
    assert pipe.getvalue() == ""


def test_tpoint_terms_the_file_cannot_determine_have_no_value(tmp_path):
    """Every star at one elevation: g + c secE + b tanE is one constant, so CA and NPAE (and
    IA) are undetermined and must be printed and written as such, not as the pinned values."""
    from dataclasses import replace

    from inscal_fg.tpoint import read_indat, write_indat

    s = read_indat(K_AND_E, azimuth_zero="south")
    el = np.full(s.n, np.radians(45.0))
    rng = np.random.default_rng(7)
    flat = replace(s, ref_el=el, theo_el=el + rng.normal(0, 2 * ARCSEC, s.n))
    path = tmp_path / "flat.dat"
    write_indat(flat, path)
    out = tmp_path / "flat.json"
    r = run(str(path), "--params", "g,h,c,b", "--json", str(out))
    assert r.returncode == 0, r.stderr
    terms = json.loads(out.read_text())["tpoint_terms"]["terms"]
    assert check_shape(terms, TPOINT_SHAPE["terms"]) == []
    for term in ("IA", "CA", "NPAE"):
        assert terms[term] == {"value": None, "sigma": None}
    assert terms["IE"]["value"] is not None
    assert "CA undetermined" in r.stdout and "NPAE undetermined" in r.stdout


def test_tpoint_file_reproduces_the_published_fit(tmp_path):
    """MMT pointing run (TPOINT INDAT, south-based azimuths): the factor graph's eight
    theodolite terms reproduce the published TPOINT fit; auto-detection finds the format."""
    out = tmp_path / "k.json"
    r = run(str(K_AND_E), "--format", "tpoint", "--azimuth-zero", "south", "--json", str(out))
    assert r.returncode == 0, r.stderr
    obj = json.loads(out.read_text())
    assert check_shape(obj, SHAPE) == []  # also with a method that does not apply
    assert "truth" not in obj
    assert obj["session"]["format"] == "tpoint"
    assert list(obj["model"]["params"]) == list(THEODOLITE_PARAMS)
    assert obj["estimators"]["kalman_paper"]["status"] == "not_applicable"
    published = {"g": -1209.2612, "h": 2.9933, "c": 5.9455, "b": 3.4724, "tilt_bow": -2.4950,
                 "tilt_stbd": 10.3347, "tf": 21.4118, "tx": -2.7165}  # fmt: skip
    fg = obj["estimators"]["factor_graph"]["params"]
    for name, value in published.items():
        assert fg[name]["value"] == pytest.approx(value, abs=0.05), name
    # in TPOINT's own names, signs and sigma scaling: its published fit of this run
    assert check_shape(obj["tpoint_terms"], TPOINT_SHAPE) == []
    assert obj["tpoint_terms"]["azimuth_zero"] == "south"
    tpoint = {"IA": (1209.2612, 1.29), "IE": (-2.9933, 0.30), "CA": (-5.9455, 1.87),
              "NPAE": (-3.4724, 1.55), "AN": (2.4950, 0.12), "AW": (-10.3347, 0.12),
              "TF": (21.4118, 0.89), "TX": (-2.7165, 0.28)}  # fmt: skip
    terms = obj["tpoint_terms"]["terms"]
    assert set(terms) == set(tpoint)
    for term, (value, sigma) in tpoint.items():
        assert terms[term]["value"] == pytest.approx(value, abs=0.05), term
        assert terms[term]["sigma"] == pytest.approx(sigma, abs=0.011), term
    assert obj["estimators"]["factor_graph"]["sky_rms_arcsec"] == pytest.approx(0.93, abs=0.01)
    # forcing the CSV reader on an INDAT file is a clean input error
    assert_one_line_error(run(str(K_AND_E), "--format", "csv", "--methods", "factor_graph"))
    # auto-detection (no --format), in this process to save an interpreter start
    from inscal_fg.compare import main

    auto = tmp_path / "auto.json"
    args = [str(K_AND_E), "--azimuth-zero", "south", "--quiet", "--methods", "factor_graph"]
    assert main([*args, "--json", str(auto)]) == 0
    auto_fg = json.loads(auto.read_text())["estimators"]["factor_graph"]["params"]
    assert auto_fg["g"]["value"] == pytest.approx(fg["g"]["value"], abs=1e-9)


# --------------------------------------------------------------------------------------------
# Bad input: exit 2, one line, no traceback, nothing written
# --------------------------------------------------------------------------------------------
def test_bad_inputs(small, tmp_path, capsys):
    """Exit 2 with one line naming the problem, no traceback, nothing written, input intact.
    Four cases as a user runs them (subprocess); the rest through ``compare.main(argv)`` in
    this process (the same code path, without paying an interpreter start per case)."""
    from inscal_fg.compare import main

    good_header = small.read_text().splitlines()[0]
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    header_only = tmp_path / "header.csv"
    header_only.write_text(good_header + "\n")
    garbage = tmp_path / "garbage.csv"
    lines = small.read_text().splitlines()
    cols = lines[1].split(",")
    cols[good_header.split(",").index("theo_el_deg")] = "abc"
    garbage.write_text("\n".join([lines[0], lines[1], ",".join(cols)] + lines[3:20]) + "\n")
    out = tmp_path / "o.json"
    before = sha(small)

    for args in (
        [str(tmp_path / "missing.csv")],
        [str(garbage)],
        [str(small), "--json", str(small)],  # would overwrite the session
    ):
        msg = assert_one_line_error(run(*args, "--methods", "factor_graph"), 2)
        assert msg.startswith("error: "), args
    assert ":3:theo_el_deg" in assert_one_line_error(run(str(garbage)), 2)
    r = run(str(small), "--robust", "magic")  # argparse
    assert r.returncode == 2 and "Traceback" not in r.stderr and "--robust" in r.stderr

    cases = [
        [str(tmp_path)],
        [str(empty)],
        [str(header_only)],
        [str(small), "--params", "droll,nonsense"],
        [str(small), "--params", "eps_n"],  # a level-model name with the euler model
        [str(small), "--prior", "h=oops"],
        [str(small), "--prior", "tf=0+-1"],  # prior on a parameter not estimated
        [str(small), "--knot-s", "60"],
        [str(small), "--random-walk", "dheading"],
        [str(small), "--azimuth-zero", "south"],
        [str(small), "--format", "tpoint"],
        [str(small), "--methods", "magic"],
        [str(small), "--residuals", str(small.with_name("s.truth.json"))],
        [str(small), "--json", str(out), "--residuals", str(out)],
        [str(small), "--json", str(tmp_path / "no" / "such" / "dir.json")],
        [str(small), "--save-calibration", str(out), "--methods", "ekf"],
    ]
    for args in cases:
        capsys.readouterr()
        code = main(args if "--methods" in args else [*args, "--methods", "factor_graph"])
        err = capsys.readouterr().err
        lines = [ln for ln in err.strip().splitlines() if not ln.startswith("warning:")]
        assert code == 2, (args, err)
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, err)
    assert sha(small) == before
    assert not out.exists()


def test_estimation_failure_exit_3(small, tmp_path):
    """Too few sightings for the parameters: the factor graph cannot form an estimate."""
    lines = small.read_text().splitlines()
    few = tmp_path / "few.csv"
    few.write_text("\n".join(lines[:4]) + "\n")
    msg = assert_one_line_error(run(str(few), "--methods", "factor_graph"), 3)
    assert "factor graph" in msg


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    """A write that fails half-way leaves the previous file intact and no temporary file."""
    from inscal_fg.report import atomic_write

    target = tmp_path / "out.json"
    target.write_text("old")

    def half(tmp: str) -> None:
        with open(tmp, "w") as f:
            f.write('{"partial": ')
        raise OSError("disk full")

    with pytest.raises(OSError):
        atomic_write(target, half)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_a_crashing_reference_filter_is_reported_not_fatal(small, tmp_path, monkeypatch, capsys):
    from inscal_fg import compare

    def broken(session, model, opts):
        raise ValueError("matrix went wrong")

    monkeypatch.setitem(compare.RUNNERS, "ekf", broken)
    out = tmp_path / "o.json"
    args = [str(small), "--methods", "factor_graph,ekf", "--json", str(out)]
    assert compare.main(args) == 0
    table = capsys.readouterr().out
    ekf = json.loads(out.read_text())["estimators"]["ekf"]
    assert ekf["status"] == "failed" and "ValueError: matrix went wrong" in ekf["error"]
    assert "EKF: failed: internal error (ValueError" in table


def test_json_to_stdout(small, capsys):
    from inscal_fg.compare import main

    assert main([str(small), "--methods", "factor_graph", "--json", "-"]) == 0
    obj = json.loads(capsys.readouterr().out)  # the JSON alone, no table
    assert check_shape(obj, SHAPE) == []


def _star_session(tmp_path, n: int = 600) -> Path:
    from inscal_fg import simulate

    sc = simulate.preset("cruise", n=n, sky="stars", pass_duration_s=20.0, speed_kn=20.0)
    table, truth = simulate.simulate(sc, seed=3)
    out = tmp_path / "stars.csv"
    simulate.write_session(table, truth, str(out))
    return out


def test_progress_for_reading_and_star_places_unless_quiet(tmp_path, monkeypatch):
    """On a terminal, reading (with the star places) and each estimator show a progress line
    on stderr; --quiet shows none. (PROGRESS_AFTER_S set to 0: every step shows.)"""
    import io

    from inscal_fg import compare

    class Tty(io.StringIO):
        def isatty(self):
            return True

    path = _star_session(tmp_path)
    monkeypatch.setattr(compare, "PROGRESS_AFTER_S", 0.0)
    seen = []
    s = read_session(path, progress=lambda *a: seen.append(a))
    assert s.n > 100 and ("star places", s.n, s.n) in seen and seen[0][0] == "parsing"
    for quiet in (False, True):
        err = Tty()
        monkeypatch.setattr(sys, "stderr", err)
        args = [str(path), "--methods", "factor_graph", "--json", str(tmp_path / f"{quiet}.json")]
        assert compare.main(args + (["--quiet"] if quiet else [])) == 0
        text = err.getvalue()
        if quiet:
            assert "reading the session" not in text and "running" not in text
        else:
            assert "reading the session (" in text and "running factor_graph" in text
