"""inscal_fg.apply: saved calibrations applied to theodolite logs.

Independent references: the forward model (frames.predict_reading) for the correction, and a
seeded Monte Carlo over the calibration covariance for the propagated sigma.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from inscal_fg.apply import (
    OUTPUT_COLUMNS,
    apply_calibration,
    calibration_dict,
    correct_with_sigma,
    load_calibration,
    read_track,
    save_calibration,
)
from inscal_fg.errors import InputError
from inscal_fg.frames import ARCSEC, Model, correct_reading, predict_reading, wrap_pi
from inscal_fg.results import Estimate

TRUE_ARCSEC = {
    "droll": 40.0,
    "dpitch": -75.0,
    "dheading": 30.0,
    "tilt_bow": 12.0,
    "tilt_stbd": -8.0,
    "c": 15.0,
    "b": -6.0,
    "g": 45.0,
    "h": -20.0,
}


def _separation_arcsec(az1, el1, az2, el2):
    """Great-circle angle between directions (rad in, arcsec out), haversine form."""
    s = np.sin((el2 - el1) / 2) ** 2 + np.cos(el1) * np.cos(el2) * np.sin((az2 - az1) / 2) ** 2
    return 2 * np.arcsin(np.sqrt(s)) / ARCSEC


def _track(seed: int, n: int = 400, model: Model | None = None):
    """A noiseless log: true directions, reported attitude, and the readings they produce."""
    model = model or Model("euler")
    rng = np.random.default_rng(seed)
    ref_az = rng.uniform(0, 2 * np.pi, n)
    ref_el = np.radians(rng.uniform(10, 75, n))
    roll = np.radians(8 * np.sin(np.linspace(0, 30, n)))
    pitch = np.radians(3 * np.cos(np.linspace(0, 47, n)))
    heading = rng.uniform(0, 2 * np.pi, n)
    x = np.array([TRUE_ARCSEC.get(p, 0.0) for p in model.params]) * ARCSEC
    az, el, _ = predict_reading(ref_az, ref_el, roll, pitch, heading, x, model)
    df = pd.DataFrame(
        {
            "label": [f"obj{i}" for i in range(n)],
            "theo_az_deg": np.degrees(az),
            "theo_el_deg": np.degrees(el),
            "ins_roll_deg": np.degrees(roll),
            "ins_pitch_deg": np.degrees(pitch),
            "ins_heading_deg": np.degrees(heading),
            "range_km": rng.uniform(1, 900, n),
        }
    )
    return df, ref_az, ref_el, x, model


def _calibration(model: Model, x: np.ndarray, sigma_arcsec: float = 0.5, seed: int = 1):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(model.k, model.k))
    corr = A @ A.T + model.k * np.eye(model.k)
    d = 1 / np.sqrt(np.diag(corr))
    cov = (corr * np.outer(d, d)) * (sigma_arcsec * ARCSEC) ** 2
    est = Estimate(method="factor_graph", model=model, x=x, cov=cov, rms_arcsec=1.0, s0=1.0)
    return calibration_dict(est, None, 123)


def test_apply_recovers_true_directions_exactly(tmp_path):
    """Calibration = truth, readings noiseless: the corrected directions are the references."""
    df, ref_az, ref_el, x, model = _track(seed=11)
    track = tmp_path / "track.csv"
    df.to_csv(track, index=False, float_format="%.15g")
    cal = tmp_path / "cal.json"
    save_calibration(cal, _calibration(model, x))
    out, warnings = apply_calibration(cal, track)
    assert warnings == []
    sep = _separation_arcsec(
        np.radians(out["level_az_deg"]), np.radians(out["level_el_deg"]), ref_az, ref_el
    )
    assert sep.max() < 1e-6
    # the calibration matters: without it the error is tens of arcsec
    sep0 = _separation_arcsec(
        np.radians(df["theo_az_deg"]), np.radians(df["theo_el_deg"]), ref_az, ref_el
    )
    assert np.median(sep0) > 20


def test_level_model_round_trip(tmp_path):
    model = Model("level", ("eps_n", "eps_e", "eps_d", "tilt_bow", "c", "h"))
    df, ref_az, ref_el, _, _ = _track(seed=5, model=model)
    x = np.array([30.0, -50.0, 20.0, 12.0, 15.0, -20.0]) * ARCSEC
    az, el, _ = predict_reading(
        ref_az,
        ref_el,
        np.radians(df["ins_roll_deg"]),
        np.radians(df["ins_pitch_deg"]),
        np.radians(df["ins_heading_deg"]),
        x,
        model,
    )
    df["theo_az_deg"], df["theo_el_deg"] = np.degrees(az), np.degrees(el)
    track = tmp_path / "track.csv"
    df.to_csv(track, index=False, float_format="%.15g")
    cal = tmp_path / "cal.json"
    save_calibration(cal, _calibration(model, x))
    out, _ = apply_calibration(cal, track)
    sep = _separation_arcsec(
        np.radians(out["level_az_deg"]), np.radians(out["level_el_deg"]), ref_az, ref_el
    )
    assert sep.max() < 1e-6


def test_propagated_sigma_matches_monte_carlo():
    """J cov J^T (central differences) against the spread of corrections over seeded draws of
    the parameters from the calibration covariance."""
    df, _, _, x, model = _track(seed=3, n=40)
    cal = _calibration(model, x, sigma_arcsec=3.0, seed=7)
    cov = np.array(cal["covariance_arcsec2"]) * ARCSEC**2
    args = [
        np.radians(df[c].to_numpy())
        for c in ("theo_az_deg", "theo_el_deg", "ins_roll_deg", "ins_pitch_deg", "ins_heading_deg")
    ]
    az, el, C = correct_with_sigma(*args, model, x, cov)
    rng = np.random.default_rng(2024)
    draws = rng.multivariate_normal(x, cov, size=2000)
    az_d = np.empty((len(draws), len(az)))
    el_d = np.empty_like(az_d)
    for i, xd in enumerate(draws):
        az_d[i], el_d[i] = correct_reading(*args, xd, model)
    s_az_mc = np.std(wrap_pi(az_d - az), axis=0, ddof=1)
    s_el_mc = np.std(el_d - el, axis=0, ddof=1)
    # 2000 draws: the sample std has a relative spread of 1/sqrt(2*2000) = 1.6%
    np.testing.assert_allclose(np.sqrt(C[:, 0, 0]), s_az_mc, rtol=0.06)
    np.testing.assert_allclose(np.sqrt(C[:, 1, 1]), s_el_mc, rtol=0.06)
    rho_mc = np.array(
        [np.corrcoef(wrap_pi(az_d[:, i] - az[i]), el_d[:, i])[0, 1] for i in range(len(az))]
    )
    rho = C[:, 0, 1] / np.sqrt(C[:, 0, 0] * C[:, 1, 1])
    np.testing.assert_allclose(rho, rho_mc, atol=0.06)


def test_calibration_file_round_trip(tmp_path):
    df, _, _, x, model = _track(seed=2, n=5)
    cal = _calibration(model, x)
    path = tmp_path / "cal.json"
    save_calibration(path, cal)
    raw = json.loads(path.read_text())
    for key in (
        "format",
        "version",
        "created_utc",
        "method",
        "source",
        "ins_model",
        "params_order",
        "units",
        "params",
        "covariance_arcsec2",
        "fixed",
        "rms_arcsec",
        "s0",
        "notes",
    ):
        assert key in raw
    assert raw["units"] == {"params": "arcsec", "covariance": "arcsec^2"}
    m2, x2, cov2, fixed, _ = load_calibration(path)
    assert m2 == model
    np.testing.assert_allclose(x2, x, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(cov2, np.array(cal["covariance_arcsec2"]) * ARCSEC**2, rtol=1e-12)
    assert fixed == {}


def test_undetermined_parameter_warns_and_keeps_the_gauge_covariance(tmp_path):
    df, _, _, x, model = _track(seed=4, n=20)
    cal = _calibration(model, x)
    full = np.array(cal["covariance_arcsec2"])
    cal["params"]["droll"]["determined"] = False
    cal["params"]["droll"]["sigma"] = None
    cal["covariance_arcsec2"][0][0] = None  # a non-finite entry becomes 0, the rest is kept
    path = tmp_path / "cal.json"
    save_calibration(path, cal)
    _, _, cov, _, _ = load_calibration(path)
    assert cov[0, 0] == 0
    np.testing.assert_allclose(cov[1:, :] / ARCSEC**2, full[1:, :], rtol=1e-12)
    track = tmp_path / "t.csv"
    df.to_csv(track, index=False)
    out, warnings = apply_calibration(path, track)
    assert len(warnings) == 1 and "droll" in warnings[0]
    assert np.all(np.isfinite(out["level_sigma_el_arcsec"]))


def _bad(tmp_path, text: str) -> str:
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError) as info:
        read_track(p)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(str(p))
    return msg


HEADER = "theo_az_deg,theo_el_deg,ins_roll_deg,ins_pitch_deg,ins_heading_deg\n"


def test_track_errors_name_file_row_column(tmp_path):
    assert ":1:ins_heading_deg:" in _bad(
        tmp_path, "theo_az_deg,theo_el_deg,ins_roll_deg,ins_pitch_deg\n1,2,3,4\n"
    )
    assert ":3:theo_el_deg:" in _bad(tmp_path, HEADER + "10,20,0,0,0\n10,abc,0,0,0\n")
    assert ":2:theo_el_deg:" in _bad(tmp_path, HEADER + "10,95,0,0,0\n")
    assert ":2:ins_roll_deg:" in _bad(tmp_path, HEADER + "10,20,75,0,0\n")
    assert ":2:ins_pitch_deg:" in _bad(tmp_path, HEADER + "10,20,0,,0\n")
    # rows as an editor shows them: comment and blank lines count
    assert ":4:theo_el_deg:" in _bad(tmp_path, "# tracked rocket\n\n" + HEADER + "10,abc,0,0,0\n")
    assert "empty" in _bad(tmp_path, "")
    assert ":2:" in _bad(tmp_path, HEADER)
    assert "level_az_deg" in _bad(tmp_path, HEADER.strip() + ",level_az_deg\n1,2,3,4,5,6\n")


def test_track_semicolons_and_extra_columns(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("time;" + HEADER.strip().replace(",", ";") + ";note\n12:00;10;20;1;-2;90;ok\n")
    df, v = read_track(p)
    assert list(df.columns) == ["time", *HEADER.strip().split(","), "note"]
    assert df["note"].tolist() == ["ok"] and df["time"].tolist() == ["12:00"]
    np.testing.assert_allclose(v["ins_pitch_deg"], np.radians([-2.0]))


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "inscal_fg.apply", *args], capture_output=True, text=True
    )


def test_apply_cli(tmp_path):
    """As a user runs it: columns carried through unchanged, the input never touched, bad
    input exit 2 with one line and no traceback."""
    df, ref_az, ref_el, x, model = _track(seed=8, n=50)
    track = tmp_path / "track.csv"
    df.to_csv(track, index=False, float_format="%.15g")
    before = track.read_bytes()
    cal = tmp_path / "cal.json"
    save_calibration(cal, _calibration(model, x))
    out = tmp_path / "corrected.csv"
    r = _run(str(cal), str(track), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert track.read_bytes() == before
    got = pd.read_csv(out)
    assert list(got.columns) == list(df.columns) + list(OUTPUT_COLUMNS)
    assert list(got["label"]) == list(df["label"])
    np.testing.assert_allclose(got["range_km"], df["range_km"], rtol=1e-9)
    sep = _separation_arcsec(
        np.radians(got["level_az_deg"]), np.radians(got["level_el_deg"]), ref_az, ref_el
    )
    assert sep.max() < 1e-6
    assert (got["level_sigma_el_arcsec"] > 0).all()

    r = _run(str(cal), str(track), "--out", str(track))
    assert r.returncode == 2 and "overwrite an input" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert track.read_bytes() == before


def test_apply_bad_input_exit_2(tmp_path, capsys):
    """Through ``apply.main(argv)`` in this process (the CLI's code path): one line, exit 2."""
    from inscal_fg.apply import main

    df, _, _, x, model = _track(seed=9, n=5)
    track = tmp_path / "track.csv"
    df.to_csv(track, index=False)
    cal = tmp_path / "cal.json"
    save_calibration(cal, _calibration(model, x))
    bad_cal = tmp_path / "bad.json"
    bad_cal.write_text("{not json")
    old = tmp_path / "old.json"
    old.write_text(json.dumps({**_calibration(model, x), "version": 99}))
    out = tmp_path / "out.csv"
    for args in (
        [str(bad_cal), str(track), "--out", str(out)],
        [str(old), str(track), "--out", str(out)],
        [str(tmp_path / "missing.json"), str(track), "--out", str(out)],
        [str(cal), str(tmp_path / "missing.csv"), "--out", str(out)],
        [str(track), str(track), "--out", str(out)],  # a CSV given as the calibration
        [str(cal), str(track), "--out", str(cal)],
    ):
        capsys.readouterr()
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert not out.exists()
    capsys.readouterr()
    assert main([str(cal), str(track)]) == 2  # --out missing: argparse, in one line
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--out" in err and "--help" in err, err


# --------------------------------------------------------------------------------------------
# Time-varying (random-walk) calibrations
# --------------------------------------------------------------------------------------------
RW_PARAMS = "droll,dpitch,dheading,tilt_bow,c,b,g,h"
RW_SPECS = ["droll=0.1", "dpitch=0.1", "dheading=0.1"]


@pytest.fixture(scope="module")
def drift_calibration(tmp_path_factory):
    """A drifting session (random-walk INS errors, 0.1 arcsec/sqrt(s), about 20 min, fixed sky
    with reference columns), calibrated with random walks and saved."""
    from inscal_fg import compare, simulate

    d = tmp_path_factory.mktemp("rw")
    sc = simulate.preset(
        "drift", sky="fixed", ref_az_deg=(0.0, 90.0, 180.0, 270.0),
        ref_el_deg=(40.0, 30.0, 50.0, 35.0), n=2400, rate_hz=2.0, drift_knot_s=5.0,
        schuler_amp_arcsec=0.0,
    )  # fmt: skip
    table, _ = simulate.simulate(sc, seed=5)
    path = d / "drift.csv"
    table.to_csv(path, index=False)
    cal, js = d / "cal.json", d / "out.json"
    argv = [str(path), "--methods", "factor_graph", "--params", RW_PARAMS, "--quiet",
            "--knot-s", "30", "--save-calibration", str(cal), "--json", str(js)]  # fmt: skip
    for spec in RW_SPECS:
        argv += ["--random-walk", spec]
    assert compare.main(argv) == 0
    return path, cal, json.loads(js.read_text())


def _sky_rms_against_reference(corrected: pd.DataFrame, mask=None) -> float:
    def col(name):  # apply carries the input columns through as text
        return np.radians(corrected[name].astype(float).to_numpy())

    az, el = col("level_az_deg"), col("level_el_deg")
    raz, rel = col("ref_az_deg"), col("ref_el_deg")
    sep = _separation_arcsec(az, el, raz, rel)
    sep = sep if mask is None else sep[mask]
    return float(np.sqrt(np.mean(sep**2) / 2))  # per sky component, as rms_arcsec


def test_random_walk_calibration_reproduces_references_over_the_whole_span(drift_calibration):
    """Must show (issue 12): apply on a random-walk calibration gives back the session's
    reference directions with RMS within 1.2 times the fitted residuals, over the whole span
    and in its first 30 % (where the last knot alone, the old behaviour, is far off)."""
    path, cal_path, obj = drift_calibration
    cal = json.loads(cal_path.read_text())
    tr = cal["tracks"]
    assert tr["block_labels"][-6:] == [
        "droll[j]", "droll[j+1]", "dpitch[j]", "dpitch[j+1]", "dheading[j]", "dheading[j+1]"
    ]  # fmt: skip
    assert len(tr["interval_state_arcsec"]) == tr["n_knots"] - 1
    fitted = obj["estimators"]["factor_graph"]["rms_arcsec"]
    out, warnings = apply_calibration(cal_path, path)
    t = out["t_s"].astype(float).to_numpy()
    early = t < t.min() + 0.3 * (t.max() - t.min())
    rms_all = _sky_rms_against_reference(out)
    rms_early = _sky_rms_against_reference(out, early)
    print(f"fitted {fitted:.3f}, applied {rms_all:.3f} (first 30 %: {rms_early:.3f}) arcsec")
    assert rms_all <= 1.2 * fitted
    assert rms_early <= 1.2 * fitted
    # the constant calibration at the last knot (what apply did before): much worse early on
    model, x_end, cov_end, fixed, _ = load_calibration(cal_path)
    _, v = read_track(path)
    az, el = correct_reading(
        v["theo_az_deg"],
        v["theo_el_deg"],
        v["ins_roll_deg"],
        v["ins_pitch_deg"],
        v["ins_heading_deg"],
        x_end,
        model,
        fixed,
    )
    stale = pd.DataFrame(
        {
            "level_az_deg": np.degrees(az),
            "level_el_deg": np.degrees(el),
            "ref_az_deg": out["ref_az_deg"],
            "ref_el_deg": out["ref_el_deg"],
        }
    )
    rms_stale = _sky_rms_against_reference(stale, early)
    print(f"last knot for every row (before): first 30 % {rms_stale:.3f} arcsec")
    assert rms_stale > 2.0 * rms_early
    # the row sigma follows the track's: between knots, from the joint covariance of the two
    assert (out["level_sigma_el_arcsec"] > 0).all() and warnings == []


def test_random_walk_calibration_refuses_rows_outside_the_span_unless_extrapolate(
    drift_calibration, tmp_path
):
    from inscal_fg.apply import track_state

    path, cal_path, _ = drift_calibration
    cal = json.loads(cal_path.read_text())
    tr = cal["tracks"]
    df = pd.read_csv(path)
    late = df.iloc[[0, len(df) - 1]].copy()
    late["t_s"] = [tr["t_start_s"] + 10.0, tr["t_end_s"] + 600.0]
    log = tmp_path / "late.csv"
    late.to_csv(log, index=False)
    with pytest.raises(InputError, match=r"late.csv:3:t_s: .*outside the calibrated span.*"
                       r"--extrapolate"):  # fmt: skip
        apply_calibration(cal_path, log)
    out, warnings = apply_calibration(cal_path, log, extrapolate=True)
    assert len(out) == 2 and "extrapolated" in warnings[0]
    # the random walk's variance grows by q^2 dt beyond the last knot, exactly
    model = Model("euler", tuple(RW_PARAMS.split(",")))
    t_knot = tr["knot_t0_s"] + tr["knot_s"] * (tr["n_knots"] - 1)
    _, c0, _ = track_state(tr, model, np.array([t_knot]), True)
    _, c1, out_mask = track_state(tr, model, np.array([t_knot + 900.0]), True)
    for name in ("droll", "dpitch", "dheading"):
        j = model.index(name)
        grow = (c1[0, j, j] - c0[0, j, j]) / ARCSEC**2
        assert grow == pytest.approx(0.1**2 * 900.0, rel=1e-9)
    assert out_mask.all()
    # a log without time cannot use a random-walk calibration
    late.drop(columns=["t_s", "utc"], errors="ignore").to_csv(log, index=False)
    with pytest.raises(InputError, match="needs its time"):
        apply_calibration(cal_path, log)


def test_a_bad_row_is_named_by_its_file_line_with_comment_lines(tmp_path):
    """A row the correction cannot handle is named as an editor numbers it (comment and blank
    lines counted), not as index + 2."""
    model = Model("euler", ("tx",))
    est = Estimate(method="factor_graph", model=model, x=np.array([50.0 * ARCSEC]))
    cal = tmp_path / "cal.json"
    save_calibration(cal, calibration_dict(est, None, 10))
    log = tmp_path / "log.csv"
    log.write_text(
        "# a comment line\n"
        "theo_az_deg,theo_el_deg,ins_roll_deg,ins_pitch_deg,ins_heading_deg\n"
        "\n"
        "10,40,0,0,0\n"
        "# another\n"
        "20,0,0,0,0\n"
    )
    with pytest.raises(Exception, match=r"log.csv:6: the correction is not finite"):
        apply_calibration(cal, log)


def test_random_walk_sigma_between_knots_adds_the_brownian_bridge(drift_calibration):
    """Between knots the true walk is not the straight line: the row variance is the knots'
    interpolation A C A^T plus q^2 knot_s w (1 - w) (zero at the knots, largest mid-way)."""
    from inscal_fg.apply import track_state

    _, cal_path, _ = drift_calibration
    tr = json.loads(cal_path.read_text())["tracks"]
    model = Model("euler", tuple(RW_PARAMS.split(",")))
    labels = list(tr["block_labels"])
    Cb = np.asarray(tr["interval_covariance_arcsec2"], dtype=float)
    dk, j = float(tr["knot_s"]), 1
    t_j = tr["knot_t0_s"] + dk * j
    for w in (0.0, 0.25, 0.5):
        _, cov, _ = track_state(tr, model, np.array([t_j + w * dk]))
        for name in ("droll", "dpitch", "dheading"):
            a, b = labels.index(f"{name}[j]"), labels.index(f"{name}[j+1]")
            C = Cb[j]
            interp = (1 - w) ** 2 * C[a, a] + 2 * w * (1 - w) * C[a, b] + w**2 * C[b, b]
            q = tr["random_walk_arcsec_per_sqrt_s"][name]
            p = model.index(name)
            assert cov[0, p, p] / ARCSEC**2 == pytest.approx(
                interp + q**2 * dk * w * (1 - w), rel=1e-9
            )


def test_a_covariance_of_1e300_is_refused_not_propagated(tmp_path, capsys):
    """Issue 25: a covariance of 1e300 arcsec^2 made apply print sigmas of 4.4e150 arcsec
    with exit 0; a fixed unknown or malformed term gave exit 1. Both: one line, exit 2, the
    key named, nothing written."""
    from inscal_fg.apply import main

    df, _, _, x, model = _track(seed=3, n=5)
    track = tmp_path / "track.csv"
    df.to_csv(track, index=False)
    out = tmp_path / "out.csv"
    for key, edit in (
        ("covariance_arcsec2[2][2]", lambda c: c["covariance_arcsec2"][2].__setitem__(2, 1e300)),
        ("fixed.HXXX", lambda c: c.update(fixed={"HXXX": 1.0})),
        ("fixed.tilt", lambda c: c.update(fixed={"tilt": 1.0})),
    ):
        cal = _calibration(model, x)
        edit(cal)
        path = tmp_path / "cal.json"
        path.write_text(json.dumps(cal))
        capsys.readouterr()
        assert main([str(path), str(track), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: {path}:{key}:"), err
        assert not out.exists()


def test_the_writer_refuses_what_the_reader_would_refuse(tmp_path):
    """--save-calibration runs the reader's checks first: a file this version writes is one
    it reads; an answer it would refuse (a sigma beyond 180 deg) is exit 3, nothing written."""
    from inscal_fg.errors import EstimationError

    _, _, _, x, model = _track(seed=3, n=5)
    cal = _calibration(model, x)
    path = tmp_path / "cal.json"
    save_calibration(path, cal)
    assert load_calibration(path)[4] == json.loads(path.read_text())
    cal["params"]["g"]["sigma"] = 1e7
    with pytest.raises(EstimationError, match="params.g.sigma: 1e"):
        save_calibration(tmp_path / "huge.json", cal)
    assert not (tmp_path / "huge.json").exists()
