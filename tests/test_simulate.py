"""Tests of the simulator: truth reproduces the readings, noise is what was asked, files are
deterministic and safe, and the ship/INS conventions agree with an independent rotation library
(scipy.spatial.transform) rather than with frames.py itself."""

from __future__ import annotations

import importlib.util
import json
import time

import numpy as np
import pytest
from inscal_fg.errors import InputError
from inscal_fg.frames import ARCSEC
from inscal_fg.session import read_session
from scipy.spatial.transform import Rotation

from inscal_fg import frames
from inscal_fg import simulate as sim

HAVE_ASTROMETRY = importlib.util.find_spec("inscal_fg.astrometry") is not None
needs_stars = pytest.mark.skipif(not HAVE_ASTROMETRY, reason="inscal_fg.astrometry not there yet")

THEO = {"tilt_bow": 25.0, "tilt_stbd": -18.0, "c": 9.0, "b": -6.0, "g": 35.0, "h": -14.0}


def _sky_residual_at_truth(session, truth) -> np.ndarray:
    """Sky residuals (arcsec, (N, 2)) of a read session predicted with frames at the truth."""
    model = frames.Model(
        truth["ins_model"], frames.INS_PARAMS[truth["ins_model"]] + frames.THEODOLITE_PARAMS
    )
    x = sim.truth_x(truth, model, session.t_s)
    r, _ = frames.residual_and_jacobian(
        session.theo_az,
        session.theo_el,
        session.ref_az,
        session.ref_el,
        session.roll,
        session.pitch,
        session.heading,
        x,
        model,
        jacobian=False,
    )
    return r / ARCSEC


def _write_and_read(tmp_path, table, truth, name="s.csv"):
    out = tmp_path / name
    sim.write_session(table, truth, str(out))
    return read_session(out), sim.read_truth(sim.truth_path(str(out)))


# ------------------------------------------------------------------------------------------
# truth reproduces the readings
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "name, overrides",
    [
        ("paper", {}),
        ("paper-heading", {"params_arcsec": {"dheading": 7.0, **THEO, "tf": 4.0, "tx": -3.0}}),
        (
            "paper",
            {
                "ins_model": "level",
                "params_arcsec": {"eps_n": 40.0, "eps_e": -60.0, "eps_d": 90.0, **THEO},
                "drift_arcsec_per_sqrt_s": {"eps_n": 0.2, "eps_d": 0.1},
                "schuler_amp_arcsec": 8.0,
            },
        ),
    ],
)
def test_read_back_residual_is_zero_without_noise(tmp_path, name, overrides):
    sc = sim.preset(name, sigma_arcsec=0.0, n=1200, **overrides)
    table, truth = sim.simulate(sc, seed=3)
    session, truth = _write_and_read(tmp_path, table, truth)
    r = _sky_residual_at_truth(session, truth)
    assert session.n == 1200
    assert np.max(np.abs(r)) < 1e-9


@pytest.mark.parametrize("sigma", [0.5, 10.0])
def test_read_back_residual_rms_equals_sigma(tmp_path, sigma):
    sc = sim.preset("paper", sigma_arcsec=sigma, params_arcsec={"droll": 50, "dpitch": 100, **THEO})
    table, truth = sim.simulate(sc, seed=11)
    session, truth = _write_and_read(tmp_path, table, truth)
    r = _sky_residual_at_truth(session, truth)
    rms_az, rms_el = np.sqrt(np.mean(r**2, axis=0))
    # 3000 sightings: the RMS of each component is known to ~1.3% (1 sigma)
    assert abs(rms_az / sigma - 1.0) < 0.05
    assert abs(rms_el / sigma - 1.0) < 0.05
    assert abs(np.mean(r[:, 0])) < 4 * sigma / np.sqrt(len(r))  # no bias


@needs_stars
@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_star_session_reader_reproduces_the_reference(tmp_path, ins_model):
    sc = sim.preset("cruise", sigma_arcsec=0.0, n=800, ins_model=ins_model, params_arcsec=THEO)
    if ins_model == "level":
        sc = sim.preset(
            "cruise",
            sigma_arcsec=0.0,
            n=800,
            ins_model="level",
            params_arcsec={"eps_n": 30.0, "eps_e": -20.0, "eps_d": 50.0, **THEO},
            drift_arcsec_per_sqrt_s={"eps_n": 0.05},
        )
    table, truth = sim.simulate(sc, seed=5)
    assert "ref_az_deg" not in table.columns  # a ship logs the star, not its reference
    session, truth = _write_and_read(tmp_path, table, truth)
    r = _sky_residual_at_truth(session, truth)
    assert np.max(np.abs(r)) < 1e-9
    assert len(set(table["star"])) >= 3


@needs_stars
def test_star_session_noise_and_write_ref(tmp_path):
    table, truth = sim.simulate(sim.preset("cruise", write_ref=True), seed=2)
    session, truth = _write_and_read(tmp_path, table, truth)
    # the written reference is the one the reader computes from the star
    assert np.max(np.abs(frames.wrap_pi(np.deg2rad(table.ref_az_deg) - session.ref_az))) < 1e-12
    r = _sky_residual_at_truth(session, truth)
    assert abs(np.sqrt(np.mean(r**2)) / truth["sigma_arcsec"] - 1.0) < 0.05
    # the GPS position moves with the ship (15 kn for several minutes)
    assert np.ptp(table.lat_deg) + np.ptp(table.lon_deg) > 0.01


# ------------------------------------------------------------------------------------------
# conventions against an independent rotation library
# ------------------------------------------------------------------------------------------
def _ned(az_deg, el_deg):
    a, e = np.deg2rad(az_deg), np.deg2rad(el_deg)
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)], -1)


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_reported_attitude_maps_reading_to_reference_scipy(ins_model):
    """No theodolite error, no noise: the reading is the deck direction of the star. The true
    attitude rebuilt with scipy from the REPORTED attitude and the true INS error (euler:
    subtract the offsets; level: R_true = Exp(-eps) R_reported) must carry it onto the
    reference; and the true roll/pitch are the scenario's sinusoids."""
    ins = {"euler": {"droll": 300.0, "dpitch": -500.0, "dheading": 800.0},
           "level": {"eps_n": 300.0, "eps_e": -500.0, "eps_d": 800.0}}[ins_model]  # fmt: skip
    sc = sim.preset("paper", sigma_arcsec=0.0, ins_model=ins_model, params_arcsec=ins)
    table, truth = sim.simulate(sc, seed=1)
    p = {k: v / 3600.0 for k, v in ins.items()}  # degrees
    rep = table[["ins_heading_deg", "ins_pitch_deg", "ins_roll_deg"]].to_numpy()
    R_rep = Rotation.from_euler("ZYX", rep, degrees=True)  # R_LB = Rz(psi) Ry(theta) Rx(phi)
    if ins_model == "euler":
        true = rep - np.array([p["dheading"], p["dpitch"], p["droll"]])
        R_true = Rotation.from_euler("ZYX", true, degrees=True)
    else:
        eps = np.deg2rad([p["eps_n"], p["eps_e"], p["eps_d"]])
        R_true = Rotation.from_rotvec(-eps) * R_rep
    u_L = R_true.apply(_ned(table.theo_az_deg, table.theo_el_deg))
    err = np.linalg.norm(u_L - _ned(table.ref_az_deg, table.ref_el_deg), axis=1)
    assert np.max(err) < 1e-12
    ypr = R_true.as_euler("ZYX", degrees=True)
    t = table.t_s.to_numpy()
    np.testing.assert_allclose(ypr[:, 2], 8.0 * np.sin(2 * np.pi * t / 10.0), atol=1e-9)
    np.testing.assert_allclose(ypr[:, 1], 20.0 * np.sin(2 * np.pi * t / 6.0), atol=1e-9)
    headings = np.mod(np.round(ypr[:, 0], 9), 360.0)
    for q, h in zip(range(1, 5), (0.0, 90.0, 180.0, 270.0), strict=True):
        assert np.allclose(headings[table.pass_id == q], h, atol=1e-9)


def test_noise_is_white_and_azimuth_scaled_by_sec_e():
    """The azimuth angle noise is sigma / cos(E), so the sky residual is isotropic; the
    noise does not depend on the other settings (own random stream)."""
    base = sim.preset("paper", n=3000, sigma_arcsec=0.0)
    noisy = sim.preset("paper", n=3000, sigma_arcsec=5.0)
    t0, _ = sim.simulate(base, seed=8)
    t1, _ = sim.simulate(noisy, seed=8)
    d_az = frames.wrap_pi(np.deg2rad(t1.theo_az_deg - t0.theo_az_deg)) / ARCSEC
    d_el = np.deg2rad(t1.theo_el_deg - t0.theo_el_deg) / ARCSEC
    cos_e = np.cos(np.deg2rad(t0.theo_el_deg))
    assert abs(np.std(d_az * cos_e) / 5.0 - 1) < 0.05
    assert abs(np.std(d_el) / 5.0 - 1) < 0.05
    # the azimuth angle itself is wider by sec E (E ~ 20-60 deg here)
    assert np.std(d_az) > 1.1 * np.std(d_az * cos_e)
    lag1 = np.corrcoef(d_el[:-1], d_el[1:])[0, 1]
    assert abs(lag1) < 4 / np.sqrt(len(d_el))


# ------------------------------------------------------------------------------------------
# errors: drift, Schuler, outliers, dropouts
# ------------------------------------------------------------------------------------------
def test_random_walk_increments_have_the_asked_intensity():
    q = 0.3  # arcsec / sqrt(s)
    sc = sim.preset("paper", n=36000, drift_arcsec_per_sqrt_s={"droll": q}, drift_knot_s=0.5)
    _, truth = sim.simulate(sc, seed=4)
    s = truth["series"]["droll"]
    t, v = np.asarray(s["t_s"]), np.asarray(s["value"])
    assert v[0] == pytest.approx(50.0)  # starts at the constant bias
    inc = np.diff(v) / np.sqrt(np.diff(t))
    assert abs(np.std(inc) / q - 1) < 0.05  # ~ 5000 knots: std known to 1%
    assert "dpitch" not in truth["series"]
    assert truth["params"]["droll"] == pytest.approx(
        np.mean(sim.truth_values(truth, np.linspace(0, t[-1], 10))["droll"]), abs=np.ptp(v)
    )


def test_schuler_oscillation_has_84_4_minute_period():
    sc = sim.preset(
        "paper", n=6000, rate_hz=1.0, pass_duration_s=6000.0, schuler_amp_arcsec=6.0, drift_knot_s=5
    )
    _, truth = sim.simulate(sc, seed=9)
    t = np.asarray(truth["series"]["droll"]["t_s"])
    roll = np.asarray(truth["series"]["droll"]["value"]) - 50.0
    pitch = np.asarray(truth["series"]["dpitch"]["value"]) - 100.0
    assert np.max(np.hypot(roll, pitch)) == pytest.approx(6.0, rel=1e-9)  # quadrature
    one = t <= sim.SCHULER_PERIOD_S
    w = 2 * np.pi / (84.4 * 60.0)
    # project onto sin/cos of the Schuler frequency over one whole period: all power there
    a = 2 * np.mean(roll[one] * np.sin(w * t[one]))
    b = 2 * np.mean(roll[one] * np.cos(w * t[one]))
    assert np.hypot(a, b) == pytest.approx(6.0, rel=0.01)


def test_outliers_are_recorded_by_file_row(tmp_path):
    sc = sim.preset("paper", outlier_fraction=0.05, sigma_arcsec=1.0, n=3000)
    table, truth = sim.simulate(sc, seed=12)
    session, truth = _write_and_read(tmp_path, table, truth)
    miss = np.hypot(*_sky_residual_at_truth(session, truth).T)
    rows = np.asarray(truth["outlier_rows"])
    is_out = np.isin(session.row, rows)
    assert 0.03 < is_out.mean() < 0.07
    assert np.min(miss[is_out]) > 0.09 * 3600  # 0.1-1 deg off (less a little noise)
    assert np.max(miss[is_out]) < 1.01 * 3600
    assert np.max(miss[~is_out]) < 6.0  # the rest is 1-arcsec noise


def test_dropouts_remove_rows_and_keep_truth_consistent(tmp_path):
    sc = sim.preset("paper", dropout_fraction=0.2, sigma_arcsec=0.0, n=3000)
    table, truth = sim.simulate(sc, seed=6)
    assert truth["n_sightings"] == len(table)
    assert 0.17 < 1 - len(table) / 3000 < 0.23
    assert truth["dropped"]["random"] == 3000 - len(table)
    assert np.all(np.diff(table.t_s) > 0)
    session, truth = _write_and_read(tmp_path, table, truth)
    assert np.max(np.abs(_sky_residual_at_truth(session, truth))) < 1e-9
    for p in truth["passes"]:  # pass rows point into the file
        assert session.pass_id[session.row == p["first_row"]][0] == str(p["pass_id"])


# ------------------------------------------------------------------------------------------
# determinism, files, CLI
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper", "paper-heading"])
def test_same_seed_same_bytes(name):
    sc = sim.preset(name, outlier_fraction=0.02, dropout_fraction=0.01, schuler_amp_arcsec=2.0)
    a = sim.simulate(sc, seed=21)
    b = sim.simulate(sc, seed=21)
    c = sim.simulate(sc, seed=22)
    assert sim.session_csv_text(a[0]) == sim.session_csv_text(b[0])
    assert sim.truth_json_text(a[1]) == sim.truth_json_text(b[1])
    assert sim.session_csv_text(a[0]) != sim.session_csv_text(c[0])


def test_cli_writes_both_files_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "run.csv"
    argv = ["--scenario", "paper", "--out", str(out), "--seed", "3", "--n", "400"]
    assert sim.main(argv) == 0
    truth_file = tmp_path / "run.truth.json"
    csv1, json1 = out.read_bytes(), truth_file.read_bytes()
    truth = json.loads(json1)
    assert truth["scenario"] == "paper" and truth["seed"] == 3 and truth["n_sightings"] == 400
    assert truth["params"]["droll"] == 50.0 and truth["ins_model"] == "euler"
    assert "droll" not in csv1.decode().splitlines()[0]  # truth never in the session
    # a second run with another seed must not touch the files
    assert sim.main(argv[:-3] + ["4", "--n", "400"]) == 2
    assert "exists" in capsys.readouterr().err
    assert out.read_bytes() == csv1 and truth_file.read_bytes() == json1
    # also refused when only the truth file exists
    out.unlink()
    assert sim.main(argv) == 2 and not out.exists()
    # --force rewrites, same seed -> same bytes
    assert sim.main(argv + ["--force"]) == 0
    assert out.read_bytes() == csv1 and truth_file.read_bytes() == json1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_cli_overrides(tmp_path):
    out = tmp_path / "o.csv"
    argv = [
        "--scenario", "paper", "--out", str(out), "--seed", "1", "--n", "300",
        "--rate-hz", "20", "--sigma-arcsec", "2.5", "--ins-model", "level",
        "--param", "eps_n=12", "--param", "g=30", "--drift", "eps_e=0.1",
        "--set", "heading_deg=10,100,190", "--set", "write_sigma=true",
    ]  # fmt: skip
    assert sim.main(argv) == 0
    truth = sim.read_truth(sim.truth_path(str(out)))
    assert truth["ins_model"] == "level" and truth["sigma_arcsec"] == 2.5
    # the preset's euler values move to the equivalent level axes (dpitch -> eps_e)
    assert truth["params_constant"]["eps_n"] == 12 and "droll" not in truth["params"]
    assert truth["params_constant"]["eps_e"] == 100.0
    assert truth["params"]["g"] == 30 and "eps_e" in truth["series"]
    assert [p["heading_deg"] for p in truth["passes"]] == [10.0]  # 300 sightings = one pass
    assert truth["settings"]["rate_hz"] == 20.0
    session = read_session(out)
    assert session.sigma_el is not None
    assert np.allclose(np.diff(session.t_s), 0.05)


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--scenario", "nope"], "unknown scenario"),
        (["--set", "bogus=1"], "unknown setting"),
        (["--set", "n=abc"], "n=abc: give a whole number"),
        (["--param", "droll"], "NAME=NUMBER"),
        (["--param", "eps_n=3"], "unknown params name"),
        (["--set", "outlier_fraction=1.5"], "outlier_fraction"),
    ],
)
def test_cli_bad_settings_are_one_line_errors(tmp_path, capsys, argv, fragment):
    out = tmp_path / "x.csv"
    assert sim.main(["--scenario", "paper", "--out", str(out)] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and "\n" not in err
    assert not out.exists()


def test_scenario_validation():
    with pytest.raises(InputError, match="differ in length"):
        sim.preset("paper", roll_amp_deg=(1.0, 2.0))
    with pytest.raises(InputError, match="euler"):
        sim.preset("paper", ins_model="tilted")


def test_presets_are_cheap_and_large_runs_vectorized():
    for name in ("paper", "paper-heading"):
        t0 = time.process_time()
        sim.simulate(sim.preset(name), seed=0)
        assert time.process_time() - t0 < 1.0
    t0 = time.process_time()
    table, _ = sim.simulate(sim.preset("paper", n=200_000), seed=0)
    assert len(table) == 200_000
    assert time.process_time() - t0 < 3.0  # ~0.3 s; 1e6 sightings take ~1.5 s


@needs_stars
@pytest.mark.parametrize("name", ["cruise", "outliers", "degenerate", "drift"])
def test_star_presets(name):
    t0 = time.process_time()
    table, truth = sim.simulate(sim.preset(name), seed=0)
    assert time.process_time() - t0 < 3.0
    assert truth["scenario"] == name and len(table) == truth["n_sightings"]
    if name == "degenerate":
        assert len({p["heading_deg"] for p in truth["passes"]}) == 1
        assert truth["ins_model"] == "level"
        # a calm sea: the reported attitude is constant (the true one is level, heading 45)
        assert np.ptp(table.ins_roll_deg) < 1e-9 and np.ptp(table.ins_pitch_deg) < 1e-9
        # the GPS track: 15 kn on course 45 deg
        lat = np.deg2rad(table.lat_deg.to_numpy())
        dn = (lat[-1] - lat[0]) * sim.EARTH_RADIUS_M
        de = np.deg2rad(table.lon_deg.iloc[-1] - table.lon_deg.iloc[0]) * sim.EARTH_RADIUS_M
        de *= np.cos(lat.mean())
        run_m = 15.0 * 1852.0 / 3600.0 * (table.t_s.iloc[-1] - table.t_s.iloc[0])
        assert np.hypot(dn, de) == pytest.approx(run_m, rel=1e-3)
        assert np.rad2deg(np.arctan2(de, dn)) == pytest.approx(45.0, abs=0.05)
    if name == "drift":
        assert truth["passes"][-1]["t_start_s"] > 3000.0
        assert set(truth["series"]) == {"droll", "dpitch", "dheading"}
    if name == "outliers":
        assert 0.03 < len(truth["outlier_rows"]) / len(table) < 0.07


# ------------------------------------------------------------------------------------------
# the paper's Tables 1-2 benchmark: its exact transformation against spherical trigonometry
# ------------------------------------------------------------------------------------------
def test_paper_tables_level_tilt_matches_spherical_trigonometry():
    """A level-frame tilt of size m toward A_c moves the zenith by m, so exactly
    sin E1 = sin E cos m + cos E sin m cos(A - A_c), whatever the ship's attitude; the
    benchmark's dH must be that minus the linear m cos(A - A_c)."""
    pt = pytest.importorskip("benchmarks.paper_tables_1_2")
    rng = np.random.default_rng(17)
    n = 2000
    m = np.deg2rad(rng.uniform(0.001, 1.5))
    roll, pitch = np.deg2rad(rng.uniform(-20, 20, (2, n)))
    az, adir = rng.uniform(0, 2 * np.pi, (2, n))
    for el_deg in (20.0, 40.0, 70.0):
        v = pt.Variant("x", ins_error="level", el_deg=el_deg)
        dh = pt.elevation_error_left(m, roll, pitch, az, adir, v)
        e = np.deg2rad(el_deg)
        e1 = np.arcsin(np.sin(e) * np.cos(m) + np.cos(e) * np.sin(m) * np.cos(az - adir))
        np.testing.assert_allclose(dh, e1 - e - m * np.cos(az - adir), atol=1e-13)
    # the worst case over azimuth is -m^2/2 tan E to leading order (A - A_c = 90 deg)
    v = pt.Variant("x", ins_error="level", el_deg=40.0)
    small = 300.0 * ARCSEC
    dh = pt.elevation_error_left(small, 0.1, 0.05, np.pi / 2, 0.0, v)
    assert dh[0] == pytest.approx(-0.5 * small**2 * np.tan(np.deg2rad(40.0)), rel=1e-3)


def test_paper_tables_euler_offsets_on_a_level_ship_are_second_order():
    """With the ship level, roll/pitch offsets are a level tilt: dH shrinks 4x when the error
    halves; on a pitched ship the tilted roll axis adds a first-order term
    dG (1 - cos pitch) (the source of the paper's 1-degree figures, see docs/simulator.md)."""
    pt = pytest.importorskip("benchmarks.paper_tables_1_2")
    v = pt.Variant("x")
    az = np.deg2rad(np.arange(0, 360, 5.0))
    big = [np.max(np.abs(pt.elevation_error_left(d * ARCSEC, 0.0, 0.0, az, 1.0, v)))
           for d in (1800.0, 900.0)]  # fmt: skip
    assert big[0] / big[1] == pytest.approx(4.0, rel=0.01)
    d = 30.0 * ARCSEC
    pitched = pt.elevation_error_left(d, 0.0, np.deg2rad(15.0), np.pi / 2, np.pi / 2, v)
    assert abs(pitched[0]) == pytest.approx(d * (1 - np.cos(np.deg2rad(15.0))), rel=1e-3)


@needs_stars
def test_star_list_turn_and_no_weather(tmp_path):
    """A named star list is used in turn, a turning ship's heading grows at the turn rate, and
    without weather columns the reader and the simulator agree on the (unrefracted) reference."""
    sc = sim.preset(
        "cruise",
        n=600,
        sigma_arcsec=0.0,
        stars=("Vega", "Arcturus", "Altair"),
        min_el_deg=5.0,
        max_el_deg=85.0,
        heading_profile="turn",
        heading_deg=(10.0,),
        turn_rate_deg_s=0.5,
        yaw_amp_deg=0.0,
        pressure_hpa=None,
        temp_c=None,
        rel_humidity=None,
        wavelength_um=None,
        utc_start="2026-06-01T14:00:00",  # Vega, Arcturus and Altair up at 20 N, 120 E
    )
    table, truth = sim.simulate(sc, seed=1)
    assert "pressure_hpa" not in table.columns
    assert [p["star"] for p in truth["passes"][:3]] == ["Vega", "Arcturus", "Altair"]
    t = np.asarray([p["t_start_s"] for p in truth["passes"]])
    h = np.asarray([p["heading_deg"] for p in truth["passes"]])
    np.testing.assert_allclose(h, np.mod(10.0 + 0.5 * t, 360.0), atol=1e-9)
    session, truth = _write_and_read(tmp_path, table, truth)
    assert np.max(np.abs(_sky_residual_at_truth(session, truth))) < 1e-9


def test_random_scenarios_are_reproduced_by_their_truth():
    """Random settings (both INS models, errors up to 1 degree, drift, every heading profile,
    several fixed directions): noise off, the truth predicts every reading to 1e-9 arcsec."""
    from inscal_fg.session import session_from_frame

    rng = np.random.default_rng(2024)
    for _ in range(6):
        model = str(rng.choice(["euler", "level"]))
        names = frames.INS_PARAMS[model] + frames.THEODOLITE_PARAMS
        params = {n: float(rng.uniform(-3600, 3600)) for n in names}
        k = int(rng.integers(1, 5))
        sc = sim.Scenario(
            n=int(rng.integers(200, 800)),
            rate_hz=float(rng.uniform(10, 25)),
            pass_duration_s=float(rng.uniform(5, 30)),
            slew_s=float(rng.uniform(0, 20)),
            ref_az_deg=tuple(rng.uniform(0, 360, k)),
            ref_el_deg=tuple(rng.uniform(15, 75, k)),
            heading_profile=str(rng.choice(["constant", "turn", "steps"])),
            heading_deg=tuple(rng.uniform(0, 360, 3)),
            turn_rate_deg_s=float(rng.uniform(-1, 1)),
            roll_amp_deg=(float(rng.uniform(0, 15)),),
            roll_period_s=(float(rng.uniform(6, 10)),),
            roll_phase_deg=(float(rng.uniform(0, 360)),),
            yaw_amp_deg=float(rng.uniform(0, 2)),
            ins_model=model,
            params_arcsec=params,
            drift_arcsec_per_sqrt_s={names[0]: 0.5, "g": 0.2},
            schuler_amp_arcsec=float(rng.uniform(0, 10)),
            sigma_arcsec=0.0,
        )
        table, truth = sim.simulate(sc, seed=int(rng.integers(1 << 30)))
        r = _sky_residual_at_truth(session_from_frame(table), truth)
        assert np.max(np.abs(r)) < 1e-9, sc


def test_module_entry_point(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "m.csv"
    cmd = [sys.executable, "-m", "inscal_fg.simulate", "--scenario", "paper-heading",
           "--out", str(out), "--seed", "5"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.exists() and (tmp_path / "m.truth.json").exists()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_whole_pass_outliers(tmp_path):
    """A pass that tracked the wrong star: every sighting of it is off by the same 0.1-1 deg
    (to the ship's motion), all its rows are listed, the other passes are clean."""
    sc = sim.preset("paper", n=3000, pass_duration_s=2.0, outlier_pass_fraction=0.25)
    table, truth = sim.simulate(sc, seed=3)
    session, truth = _write_and_read(tmp_path, table, truth)
    miss = np.hypot(*_sky_residual_at_truth(session, truth).T)
    is_out = np.isin(session.row, truth["outlier_rows"])
    pid = session.pass_id.astype(int)
    bad = np.unique(pid[is_out])
    assert 0.1 < bad.size / np.unique(pid).size < 0.4  # 150 passes: +-4 sigma
    assert np.all(is_out == np.isin(pid, bad))  # whole passes
    for p in bad:
        m = miss[pid == p]
        assert 0.09 * 3600 < m.min() and m.max() < 1.01 * 3600
        assert np.ptp(m) < 0.1 * m.mean() + 50.0  # one offset per pass
    assert np.max(miss[~is_out]) < 60.0  # 10-arcsec noise
