"""``--process NAME=gm2:auto``: the hyperparameters by restricted maximum likelihood
(inscal_fg/diagnostics/process_auto.py, issue 23), and the registered resonance check."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from inscal_fg.checks import fit_residuals
from inscal_fg.frames import Model
from inscal_fg.session import session_from_frame

from inscal_fg import compare, factors, resonance
from inscal_fg import process as pr
from inscal_fg import process_auto as pa
from inscal_fg import simulate as sim

PARAMS = ("dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h")


def _session(n: int, seed: int, white: bool = False):
    sc = sim.preset("flexure", n=n)
    if white:
        import dataclasses

        sc = dataclasses.replace(sc, process=())
    table, truth = sim.simulate(sc, seed)
    return sc, table, truth, session_from_frame(table, path=f"flex-{seed}.csv")


@pytest.fixture(scope="module")
def flex():
    sc, table, truth, s = _session(800, 11)
    model = Model("euler", PARAMS)
    return sc, truth, s, model, factors.solve(s, model)


@pytest.mark.parametrize(
    "text", ["c=gm2:zeta=0.2,omega_n=1.5,sigma_arcsec=2", "c=gm1:tau_s=4,sigma_arcsec=3"]
)
def test_chain_precision_is_the_information_of_the_chain_factors(text):
    spec = pr.parse_process([text])["c"]
    tk = np.array([0.0, 0.25, 0.5, 0.75, 1.3, 1.55, 2.0])  # unequal steps too
    blocks = pr.chain_blocks(spec, tk, 2e-5)
    s, K = spec.states, tk.size
    R = np.zeros((K * s, K * s))  # the stacked whitened blocks: square, block bidiagonal
    R[:s, :s] = blocks[0]
    for r, B in enumerate(blocks[1:]):
        R[(r + 1) * s : (r + 2) * s, r * s : (r + 2) * s] = B
    L, logdet = pr.chain_precision(spec, tk, 2e-5)
    assert np.allclose(L, R.T @ R, rtol=1e-10, atol=1e-12 * np.abs(L).max())
    assert logdet == pytest.approx(np.linalg.slogdet(R.T @ R)[1], rel=1e-10)


def test_the_banded_likelihood_is_the_dense_one(flex):
    """The arrow/band solve (checks.arrow_solve) against one dense factorization of the same
    system, with a gm2 and a gm1 process on different knot grids."""
    _, _, s, _, est = flex
    fr = fit_residuals(s, est)
    proc = pr.parse_process(
        ["tilt_bow=gm2:zeta=0.3,period_s=8,sigma_arcsec=4", "tilt_stbd=gm1:tau_s=3,sigma_arcsec=2"]
    )
    block = pa.Block(fr.A, fr.z, fr.t_s, {"tilt_bow": [1], "tilt_stbd": [2]})
    dk, states = {"tilt_bow": 0.5, "tilt_stbd": 0.37}, {"tilt_bow": 2, "tilt_stbd": 1}
    design = pa._design(block, dk, states)
    cur = {n: pa._internal(p, {}) for n, p in proc.items()}
    s2 = 0.7
    got = pa.loglik([design], cur, s2)
    D, chains = pa._chain_columns(block, dk, states)
    n, _, k = fr.A.shape
    X = np.hstack([fr.A.reshape(2 * n, k), D.toarray()])
    C = X.T @ X
    C[np.arange(k), np.arange(k)] += 1e-9 * np.max(np.diag(C[:k, :k]))
    logdet_prior = 0.0
    for name, off, tk, _ in chains:
        L, lg = pr.chain_precision(cur[name], tk, cur[name].sigma_arcsec / math.sqrt(s2))
        C[k + off : k + off + L.shape[0], k + off : k + off + L.shape[0]] += L
        logdet_prior += lg
    z = fr.z.reshape(-1)
    c = X.T @ z
    rss = z @ z - c @ np.linalg.solve(C, c)
    want = -0.5 * ((2 * n - k) * math.log(s2) + np.linalg.slogdet(C)[1] - logdet_prior + rss / s2)
    assert got == pytest.approx(want, abs=1e-6)
    # a vanishing process is the constant model (sigma^2 at the constant fit's maximum)
    l0, s2_0 = pa.loglik_constant([design])
    tiny = {n: pa._with(p, "sigma_arcsec", 1e-7) for n, p in cur.items()}
    assert pa.loglik([design], tiny, s2_0) == pytest.approx(l0, abs=1e-3)


def test_auto_recovers_the_hyperparameters(flex):
    """gm2:auto on both tilts of a seeded flexure session (truth zeta 0.3, period 8 s, sigma 4
    arcsec): every fitted value within a factor 2, every 95 % interval holding the truth, the
    evidence against constants overwhelming; the knot grid the fit used is the process's."""
    sc, truth, s, model, est = flex
    fitted, rec = pa.auto_single(
        s, est, pr.parse_process(["tilt_bow=gm2:auto", "tilt_stbd=gm2:auto"], allow_auto=True)
    )
    assert rec["names"] == ["tilt_bow", "tilt_stbd"] and "tilt_bow gm2: zeta" in rec["text"]
    for name, spec in fitted.items():
        fit = spec.fit
        assert fit["free"] == ["zeta", "period_s", "sigma_arcsec"] and fit["converged"]
        assert fit["lr_vs_constant"] > 100.0
        for key in fit["free"]:
            true = truth["process"][name][key]
            assert 0.5 < fit["values"][key] / true < 2.0, (name, key, fit["values"][key])
            lo, hi = fit["interval_95"][key]
            assert lo < true < hi, (name, key, lo, hi)
            assert fit["sigma_ln"][key] > 0
        assert spec.period_s == pytest.approx(fit["values"]["period_s"])
        assert spec.sigma_arcsec == pytest.approx(fit["values"]["sigma_arcsec"])
        assert spec.knot_s is not None and spec.to_json()["fitted"] is True


def test_auto_with_a_fixed_period_and_gm1(flex):
    _, _, s, _, est = flex
    fitted, _ = pa.auto_single(
        s, est, pr.parse_process(["tilt_bow=gm2:auto,period_s=8",
                                  "tilt_stbd=gm1:tau_s=auto,sigma_arcsec=3"], allow_auto=True)
    )  # fmt: skip
    assert fitted["tilt_bow"].fit["free"] == ["zeta", "sigma_arcsec"]
    assert fitted["tilt_bow"].period_s == pytest.approx(8.0)
    assert fitted["tilt_stbd"].fit["free"] == ["tau_s"]
    assert fitted["tilt_stbd"].sigma_arcsec == 3.0


def test_parse_auto_forms_and_refusals():
    got = pr.parse_process(["a=gm2:auto", "b=gm2:auto,period_s=8", "c=gm1:tau_s=auto,"
                            "sigma_arcsec=3", "d=gm2:zeta=auto,omega_n=1,sigma_arcsec=2"],
                           allow_auto=True)  # fmt: skip
    assert got["a"].auto == ("zeta", "period_s", "sigma_arcsec")
    assert got["b"].auto == ("zeta", "sigma_arcsec") and got["b"].period_s == pytest.approx(8)
    assert got["c"].auto == ("tau_s",) and got["c"].sigma_arcsec == 3.0
    assert got["d"].auto == ("zeta",) and got["d"].omega_n == pytest.approx(1.0)
    for text, words in (
        ("a=gm2:knot_s=auto,zeta=0.1", "knot_s=auto: only"),
        ("a=gm2:auto,zeta=0.1,period_s=8,sigma_arcsec=2", "nothing to fit"),
        ("a=gm2:auto,period_s=8,omega_n=1", "period_s=S or omega_n"),
        ("a=gm1:auto,zeta=0.1", "not a gm1 setting"),
    ):
        with pytest.raises(pr.InputError) as err:
            pr.parse_process([text], allow_auto=True)
        assert words in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(pr.InputError) as err:  # the simulator needs them given
        pr.parse_process(["a=gm2:auto"])
    assert "fitted by compare only" in str(err.value)


def _write(tmp_path, n, seed, name):
    sc = sim.preset("flexure", n=n)
    table, truth = sim.simulate(sc, seed)
    path = tmp_path / name
    sim.write_session(table, truth, str(path))
    return str(path)


def test_compare_auto_single_and_joint(tmp_path, monkeypatch, capsys):
    """One session and two nights: the fitted settings in model.process (schema-checked),
    model.auto.process and the table; the refusal of what cannot work."""
    monkeypatch.setenv("INSCAL_FG_CHECK_SCHEMA", "1")
    a, b = _write(tmp_path, 500, 3, "a.csv"), _write(tmp_path, 500, 4, "b.csv")
    opts = ["--params", "dheading,tilt_bow,tilt_stbd,c,g,h", "--methods", "factor_graph",
            "--process", "tilt_bow=gm2:auto,period_s=8", "--process",
            "tilt_stbd=gm2:zeta=0.3,period_s=8,sigma_arcsec=4"]  # fmt: skip
    for files, name in (([a], "one.json"), ([a, b], "two.json")):
        out = tmp_path / name
        rc = compare.main(files + opts + ["--json", str(out)])
        text = capsys.readouterr().out
        assert rc == 0 and "process auto: tilt_bow gm2: zeta" in text, text
        obj = json.loads(out.read_text())
        proc = obj["model"]["process"]
        assert proc["tilt_bow"]["fitted"] is True and proc["tilt_stbd"]["fitted"] is False
        fit = proc["tilt_bow"]["fit"]
        assert fit["free"] == ["zeta", "sigma_arcsec"] and proc["tilt_bow"]["period_s"] == 8.0
        assert 1.0 < fit["values"]["sigma_arcsec"] < 16.0  # truth 4 arcsec
        assert obj["model"]["auto"]["process"]["names"] == ["tilt_bow"]
    short = _write(tmp_path, 300, 5, "short.csv")  # 30 s: no periodogram to start the period
    rc = compare.main([short, "--process", "tilt_bow=gm2:auto", "--json", str(tmp_path / "x.json")])
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert rc == 2 and len(errors) == 1 and "give period_s=S" in errors[0], err
    assert not (tmp_path / "x.json").exists()


def test_resonance_check_names_flexure_and_stays_silent_on_white(flex):
    _, _, s, model, est = flex
    c = resonance.check_resonance(fit_residuals(s, est), model.params)
    assert c.status == "failed" and 5.0 < c.statistic["period_s"] < 16.0  # zeta 0.3: broad
    assert "--process tilt_bow=gm2:auto --process tilt_stbd=gm2:auto" in c.advice
    assert resonance.check_resonance(fit_residuals(s, est), model.params, True).advice.startswith(
        "fit the INS time delay first"
    )
    _, _, _, w = _session(800, 11, white=True)
    cw = resonance.check_resonance(fit_residuals(w, factors.solve(w, model)), model.params)
    assert cw.status == "passed" and cw.statistic["false_alarm"] > resonance.LEVEL


def test_resonance_is_a_registered_check_of_single_and_joint_runs(tmp_path, capsys):
    a, b = _write(tmp_path, 800, 6, "a.csv"), _write(tmp_path, 800, 7, "b.csv")
    opts = ["--params", ",".join(PARAMS), "--methods", "factor_graph", "--quiet"]
    out = tmp_path / "one.json"
    assert compare.main([a] + opts + ["--json", str(out)]) == 0
    item = json.loads(out.read_text())["checks"]["items"]["resonance"]
    assert item["status"] == "failed" and "gm2:auto" in item["advice"]
    out = tmp_path / "two.json"
    assert compare.main([a, b] + opts + ["--json", str(out)]) == 0
    ch = json.loads(out.read_text())["checks"]
    groups = ch["items"]["resonance"]["groups"]
    assert [g["session"] for g in groups] == [1, 2]
    assert all(g["status"] == "failed" for g in groups) and "resonance" in ch["failed"]
    capsys.readouterr()


def test_resonance_passes_on_a_process_fit(tmp_path, capsys):
    """Declared as processes at the truth's settings, the oscillation is modelled: the
    registered check passes on the process fit's residuals."""
    a = _write(tmp_path, 800, 6, "a.csv")
    out = tmp_path / "p.json"
    gm = "gm2:zeta=0.3,period_s=8,sigma_arcsec=4"
    rc = compare.main([a, "--params", ",".join(PARAMS), "--methods", "factor_graph", "--quiet",
                       "--process", f"tilt_bow={gm}", "--process", f"tilt_stbd={gm}",
                       "--json", str(out)])  # fmt: skip
    assert rc == 0
    assert json.loads(out.read_text())["checks"]["items"]["resonance"]["status"] == "passed"
    capsys.readouterr()
