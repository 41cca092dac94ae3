"""The information-matrix analysis on matrices whose null spaces and estimable functions are
known by construction."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from inscal_fg.frames import ARCSEC
from inscal_fg.identifiability import analyze, geometry_sigma, information_from_jacobian

NAMES = ("a", "b", "c", "d")


def _design(rng, n=200, k=4):
    return rng.normal(size=(n, k)) / ARCSEC  # whitened Jacobian rows, sigma = 1 arcsec


def test_information_from_jacobian_is_jtj():
    rng = np.random.default_rng(0)
    J = rng.normal(size=(30, 2, 3))
    A = J.reshape(60, 3)
    np.testing.assert_allclose(information_from_jacobian(J), A.T @ A, rtol=1e-14)


def test_full_rank_has_no_undetermined_and_correct_correlation():
    rng = np.random.default_rng(1)
    A = _design(rng)
    F = A.T @ A
    res = analyze(F, NAMES)
    assert res["undetermined"] == [] and res["determined_combinations"] == []
    C = np.linalg.inv(F)
    s = np.sqrt(np.diag(C))
    np.testing.assert_allclose(np.array(res["correlation"], float), C / np.outer(s, s), atol=1e-12)
    Dn = np.diag(1.0 / np.sqrt(np.diag(F)))
    assert res["condition_number"] == pytest.approx(np.linalg.cond(Dn @ F @ Dn), rel=1e-8)
    json.dumps(res, allow_nan=False)


def test_duplicated_column_gives_the_sum_as_determined():
    """Columns a and b identical: the data see only a + b; the null direction is (1, -1)."""
    rng = np.random.default_rng(2)
    A = _design(rng)
    A[:, 1] = A[:, 0]
    F = A.T @ A
    x = np.array([10.0, 4.0, -3.0, 2.0]) * ARCSEC
    # covariance of a gauge-fixed solution: pin b with a strong prior
    P = np.zeros((4, 4))
    P[1, 1] = 1e12 / ARCSEC**2
    cov = np.linalg.inv(F + P)
    res = analyze(F, NAMES, x=x, cov=cov)
    assert res["undetermined"] == ["a", "b"]
    (w,) = [w for w in res["weak_directions"] if w["null"]]
    assert w["loadings"]["a"] == pytest.approx(1.0) and w["loadings"]["b"] == pytest.approx(-1.0)
    (combo,) = res["determined_combinations"]
    assert combo["expression"] == "a + b"
    assert combo["value_arcsec"] == pytest.approx(14.0, rel=1e-12)
    # sigma of a + b: from the reduced problem with a single column for the sum
    B = np.column_stack([A[:, 0], A[:, 2], A[:, 3]])
    sig_sum = np.sqrt(np.linalg.inv(B.T @ B)[0, 0]) / ARCSEC
    assert combo["sigma_arcsec"] == pytest.approx(sig_sum, rel=1e-6)
    # the same from the pseudo-inverse (no covariance given): gauge independence
    res2 = analyze(F, NAMES, x=x)
    assert res2["determined_combinations"][0]["sigma_arcsec"] == pytest.approx(sig_sum, rel=1e-6)
    corr = res["correlation"]
    assert corr[0][2] is None and corr[2][3] is not None
    assert any(n.startswith("a and b cannot be separated by this session; only a + b = 14.0 +- ")
               for n in res["notes"])  # fmt: skip


def test_ratio_two_is_rounded_for_display_and_exact_in_numbers():
    """Column b = 2 x column a: the data see a + 2 b."""
    rng = np.random.default_rng(3)
    A = _design(rng)
    A[:, 1] = 2.0 * A[:, 0]
    F = A.T @ A
    x = np.array([1.0, 2.0, 0.0, 0.0]) * ARCSEC
    res = analyze(F, NAMES, x=x)
    (combo,) = res["determined_combinations"]
    assert combo["expression"] == "a + 2 b"
    assert combo["coefficients"]["b"] == pytest.approx(2.0, rel=1e-9)
    assert combo["value_arcsec"] == pytest.approx(5.0, rel=1e-9)


def test_parameter_without_any_information():
    rng = np.random.default_rng(4)
    A = _design(rng)
    A[:, 3] = 0.0
    res = analyze(A.T @ A, NAMES)
    assert res["undetermined"] == ["d"]
    assert res["determined_combinations"] == []
    assert any(n.startswith("d: not determined at all") for n in res["notes"])


def test_a_large_sigma_is_weak_never_undetermined():
    """Columns a and b nearly equal: the difference direction has a finite, large sigma. The
    three-way rule: above the threshold a and b are *weak* (value and sigma kept, cause
    geometry: an ill-conditioned direction), never undetermined -- only a null direction is."""
    rng = np.random.default_rng(5)
    A = _design(rng, n=400)
    A[:, 1] = A[:, 0] + 1e-3 * rng.normal(size=400) / ARCSEC
    F = A.T @ A
    sig_b = np.sqrt(np.linalg.inv(F)[1, 1]) / ARCSEC  # about 50 arcsec
    loose = analyze(F, NAMES, weak_sigma_arcsec=10 * sig_b)
    tight = analyze(F, NAMES, weak_sigma_arcsec=0.1 * sig_b)
    assert loose["undetermined"] == [] and loose["weak"] == []
    (w,) = loose["weak_directions"]
    assert not w["null"] and not w["undetermined"] and not w["weak"]
    assert w["sigma_arcsec"] == pytest.approx(sig_b, rel=0.01)
    assert any(n.startswith("weakly determined direction") for n in loose["notes"])
    assert tight["undetermined"] == []
    assert tight["weak"] == ["a", "b"]
    assert tight["status"] == {"a": "weak", "b": "weak", "c": "determined", "d": "determined"}
    assert tight["sigma_arcsec"]["b"] == pytest.approx(sig_b, rel=1e-6)
    (w,) = tight["weak_directions"]
    assert w["weak"] and w["cause"] == "geometry"
    assert any(n.startswith("weak (sigma above") and "barely separate" in n for n in tight["notes"])
    # the old keyword is the same threshold
    assert analyze(F, NAMES, undetermined_sigma_arcsec=0.1 * sig_b)["weak"] == ["a", "b"]


def test_noise_not_geometry_when_the_directions_are_well_conditioned():
    """A well-conditioned design whose noise is large: weak with cause noise (or outliers
    with --robust none and sightings beyond 5 robust sigmas), never "wider elevation range"."""
    rng = np.random.default_rng(9)
    A = _design(rng, n=50)
    F = A.T @ A / 200.0**2  # 200-arcsec noise: sigmas of tens of arcsec
    sig = np.sqrt(np.diag(np.linalg.inv(F))) / ARCSEC
    thr = 0.5 * float(sig.min())
    res = analyze(F, NAMES, weak_sigma_arcsec=thr, noise={"sigma_sky_arcsec": 200.0})
    assert res["undetermined"] == [] and res["weak"] == list(NAMES)
    assert all(w["cause"] == "noise" for w in res["weak_directions"] if w["weak"])
    (note,) = [n for n in res["notes"] if n.startswith("weak (")]
    assert "the geometry separates them" in note and "elevation range" not in note
    out = analyze(
        F, NAMES, weak_sigma_arcsec=thr,
        noise={"robust": "none", "residual_outliers": 3, "sigma_sky_arcsec": 200.0},
    )  # fmt: skip
    (note,) = [n for n in out["notes"] if n.startswith("weak (")]
    assert "not geometry" in note and "--robust huber" in note
    assert all(w["cause"] == "outliers" for w in out["weak_directions"] if w["weak"])


def test_priors_resolve_a_null_direction():
    rng = np.random.default_rng(6)
    A = _design(rng)
    A[:, 1] = A[:, 0]
    F = A.T @ A
    P = np.diag([0.0, 1.0 / (2.0 * ARCSEC) ** 2, 0.0, 0.0])
    res = analyze(F + P, NAMES)
    assert res["undetermined"] == []


def _dominated_design():
    """200 two-component sightings at sigma 3 arcsec: a = b exactly (a null direction), d = c
    up to 1e-3 (weak, normalized eigenvalue ~3e-7 with equal weights), and the sighting at
    index 5 with an elevation sigma of 1e-3 arcsec (weight 9e6 times the others')."""
    rng = np.random.default_rng(12)
    J = rng.normal(size=(200, 2, 4))
    J[:, :, 1] = J[:, :, 0]
    J[:, :, 3] = J[:, :, 2] + 1e-3 * rng.normal(size=(200, 2))
    sig = np.full((200, 2), 3.0 * ARCSEC)
    sig[5, 1] = 1e-3 * ARCSEC
    return J, sig


def test_geometry_sigma_clips_to_a_factor_three_of_the_median():
    _, sig = _dominated_design()
    sig[7, 0] = 1e3 * ARCSEC
    g = geometry_sigma(sig)
    assert g[5, 1] == pytest.approx(1.0 * ARCSEC) and g[7, 0] == pytest.approx(9.0 * ARCSEC)
    keep = np.ones(sig.shape, bool)
    keep[5, 1] = keep[7, 0] = False
    assert np.array_equal(g[keep], sig[keep])
    inactive = np.ones(200)
    inactive[:150] = 0.0  # the median is over the active sightings only
    sig[:150] = 100.0 * ARCSEC
    assert geometry_sigma(sig, inactive)[0, 0] == pytest.approx(9.0 * ARCSEC)


def test_one_dominant_sighting_does_not_make_a_weak_direction_null():
    """Issue 16: the weighted information's normalized eigenvalues are compressed by the one
    dominant sighting, the weak (c, d) direction falls to ~5e-11 < 1e-9 and used to be called
    undetermined. On the geometry (sigmas clipped to a robust range) only the exact a = b null
    remains; the weak direction's extent still comes from the real information."""
    J, sig = _dominated_design()
    F = information_from_jacobian(J / sig[..., None])
    G = information_from_jacobian(J / geometry_sigma(sig)[..., None])
    old = analyze(F, NAMES)
    assert old["undetermined"] == ["a", "b", "c", "d"]  # the defect, without the geometry
    res = analyze(F, NAMES, geometry=G)
    assert res["undetermined"] == ["a", "b"]
    (null,) = [w for w in res["weak_directions"] if w["null"]]
    assert null["loadings"]["a"] == pytest.approx(1.0) and null["loadings"]["b"] == pytest.approx(
        -1.0
    )
    # equal weights agree on what is null
    Fe = information_from_jacobian(J / (3.0 * ARCSEC))
    assert analyze(Fe, NAMES)["undetermined"] == ["a", "b"]
    # c and d are determined (weak or not): their sigmas equal those of a reduced problem with
    # one column for a + b, an independent computation on the weighted information
    assert res["status"]["c"] != "undetermined" and res["status"]["d"] != "undetermined"
    B = np.concatenate([J[:, :, :1], J[:, :, 2:]], axis=2)  # a + b, c, d
    Cr = np.linalg.inv(information_from_jacobian(B / sig[..., None]))
    for j, nm in ((1, "c"), (2, "d")):
        assert res["sigma_arcsec"][nm] == pytest.approx(math.sqrt(Cr[j, j]) / ARCSEC, rel=1e-4)
    (cd,) = [w for w in res["weak_directions"] if not w["null"]]
    assert set(cd["loadings"]) == {"c", "d"} and cd["sigma_arcsec"] is not None
    json.dumps(res, allow_nan=False)


def test_geometry_equal_to_the_information_changes_nothing():
    rng = np.random.default_rng(13)
    A = _design(rng)
    A[:, 1] = A[:, 0]
    F = A.T @ A
    x = np.array([10.0, 4.0, -3.0, 2.0]) * ARCSEC
    a, b = analyze(F, NAMES, x=x), analyze(F, NAMES, x=x, geometry=F)
    assert a["undetermined"] == b["undetermined"] == ["a", "b"]
    assert a["notes"] == b["notes"] and a["status"] == b["status"]
    assert (
        a["determined_combinations"][0]["expression"]
        == b["determined_combinations"][0]["expression"]
    )
    for wa, wb in zip(a["weak_directions"], b["weak_directions"], strict=True):
        assert wa["null"] == wb["null"]
        assert wa["eigenvalue_normalized"] == pytest.approx(wb["eigenvalue_normalized"], abs=1e-12)


# --- determined combinations of a degenerate session (constant heading) ---------------------

DEGENERATE_SEED = 20261222  # the golden case's (scripts/make_golden.py)


def _degenerate(ins_model="euler", perturb=0.0):
    """The golden ``degenerate`` session (400 sightings, heading constant), optionally with
    ``perturb`` deg * cos(row) added to every theo_az_deg (a last-bit change of the input)."""
    from inscal_fg.frames import Model
    from inscal_fg.session import session_from_frame
    from inscal_fg.simulate import preset, simulate

    from inscal_fg import factors

    table, _ = simulate(preset("degenerate", n=400), DEGENERATE_SEED)
    if perturb:
        table = table.copy()
        table["theo_az_deg"] = table["theo_az_deg"] + perturb * np.cos(np.arange(len(table)))
    return factors.solve(session_from_frame(table), Model(ins_model))


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_degenerate_combinations_are_well_conditioned(ins_model):
    """Heading constant: every parameter loads a null direction. The determined combinations
    used to be an echelon form pivoted on round-off residues (coefficients up to 1e9, values up
    to 1e12 arcsec, sigmas 6e11 arcsec). Now: coefficients of order 1, finite values, sigmas
    below the weak threshold, and the weak remainder said in the note."""
    est = _degenerate(ins_model)
    ident = est.identifiability
    combos = ident["determined_combinations"]
    assert len(combos) == 4  # 5 determined dimensions, one of them weak (a ~600-arcsec extent)
    for c in combos:
        assert max(abs(v) for v in c["coefficients"].values()) <= 1e3, c
        assert math.isfinite(c["value_arcsec"]) and abs(c["value_arcsec"]) < 1e3, c
        assert 0 < c["sigma_arcsec"] <= ident["weak_sigma_arcsec"], c
        # value and sigma: the estimate and the parameters' own covariance
        v = np.array([c["coefficients"].get(n, 0.0) for n in est.model.params])
        assert c["sigma_arcsec"] == pytest.approx(math.sqrt(v @ est.cov @ v) / ARCSEC, rel=1e-9)
        assert c["value_arcsec"] == pytest.approx(v @ est.x / ARCSEC, rel=1e-9, abs=1e-9)
    note = " ".join(ident["notes"])
    assert "1 combination of them only weakly" in note
    # the truth of the level run (the simulator's model): c + 1.5 b + 9.5 h is determined
    if ins_model == "level":
        (cb,) = [c for c in combos if c["expression"] == "c + 1.5 b + 9.5 h"]
        truth = 8.0 + cb["coefficients"]["b"] * -5.0 + cb["coefficients"]["h"] * -12.0
        assert abs(cb["value_arcsec"] - truth) < 3 * cb["sigma_arcsec"]


@pytest.mark.parametrize("ins_model", ["euler", "level"])
def test_degenerate_combinations_survive_a_last_bit_change_of_the_input(ins_model):
    """1e-13 deg * cos(row) on theo_az_deg: the same combinations (expressions exactly;
    coefficients, values and sigmas to 1e-6 relative; measured: 5e-13, 1.1e-10 arcsec,
    9e-11 relative)."""
    a = _degenerate(ins_model)
    b = _degenerate(ins_model, perturb=1e-13)
    ca = a.identifiability["determined_combinations"]
    cb = b.identifiability["determined_combinations"]
    assert [c["expression"] for c in ca] == [c["expression"] for c in cb]
    for x, y in zip(ca, cb, strict=True):
        assert x["coefficients"].keys() == y["coefficients"].keys()
        for n, v in x["coefficients"].items():
            assert y["coefficients"][n] == pytest.approx(v, rel=1e-6, abs=1e-9), n
        assert y["value_arcsec"] == pytest.approx(x["value_arcsec"], rel=1e-6, abs=1e-6)
        assert y["sigma_arcsec"] == pytest.approx(x["sigma_arcsec"], rel=1e-6)


def test_bundled_example_combination_unchanged():
    """The well-posed cases keep their combination: the example's droll - tilt_stbd."""
    import importlib.resources

    from inscal_fg.frames import Model
    from inscal_fg.session import read_session

    from inscal_fg import factors

    res = importlib.resources.files("inscal_fg") / "data" / "example_session.csv"
    with importlib.resources.as_file(res) as path:
        est = factors.solve(read_session(path), Model("euler"))
    (c,) = est.identifiability["determined_combinations"]
    assert c["expression"] == "droll - tilt_stbd"
    # (the figures of tests/golden/example.json, before this change)
    want = {"droll": 1.0, "tilt_stbd": -1.000000003379254}
    assert c["coefficients"] == pytest.approx(want, rel=1e-12)
    assert c["value_arcsec"] == pytest.approx(54.9725584452406, abs=1e-6)
    assert c["sigma_arcsec"] == pytest.approx(0.06779751817360612, abs=1e-6)


def test_rref_does_not_pivot_on_a_round_off_residue():
    """span{a + c, 1e-8 b + d}: left to right, b's entry after eliminating a is 1e-8, and
    dividing by it made d's coefficient 1e8. The pivot is now d (b's residual is below a tenth
    of the largest), coefficients of order 1; whichever basis of the subspace is given."""
    from inscal_fg.identifiability import _rref

    M = np.array([[1.0, 0.0, 1.0, 0.0], [0.0, 1e-8, 0.0, 1.0]])
    M /= np.linalg.norm(M, axis=1, keepdims=True)
    want = np.array([[1.0, 0.0, 1.0, 0.0], [0.0, 1e-8, 0.0, 1.0]])
    for t in (0.0, 0.3, 2.0):
        rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        np.testing.assert_allclose(_rref(rot @ M), want, rtol=1e-9, atol=1e-12)


def test_rref_ties_go_in_model_order():
    """a - b and c - d: equal residuals (to round-off) on a and b: the pivot is a."""
    from inscal_fg.identifiability import _rref

    M = np.array([[1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]]) / math.sqrt(2.0)
    rot = np.array([[0.6, -0.8], [0.8, 0.6]])
    np.testing.assert_allclose(
        _rref(rot @ M), [[1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]], atol=1e-12
    )


def test_a_weak_combination_of_undetermined_parameters_is_not_called_determined():
    """a and b always together (null a - b), and a + b nearly collinear with c: a + b is
    determined in theory but its sigma is hundreds of arcsec. It is counted as weak in the
    note (the weak direction gives its extent), not listed as a determined combination."""
    rng = np.random.default_rng(7)
    A = _design(rng, n=200, k=3)
    A[:, 1] = A[:, 0]
    A[:, 2] = 2.0 * A[:, 0] + 3e-4 * rng.normal(size=200) / ARCSEC
    F = A.T @ A
    P = np.zeros((3, 3))
    P[1, 1] = 1e12 / ARCSEC**2  # the gauge: b held
    res = analyze(F, ("a", "b", "c"), x=np.zeros(3), cov=np.linalg.inv(F + P))
    assert res["undetermined"] == ["a", "b"]
    assert res["determined_combinations"] == []
    (note,) = [n for n in res["notes"] if "cannot be separated" in n]
    assert "no combination of them is well determined, 1 combination of them only weakly" in note
    (weak,) = [w for w in res["weak_directions"] if w["weak"]]
    assert weak["sigma_arcsec"] > 60
    # with a threshold above that sigma it is determined again, its sigma the covariance's
    loose = analyze(
        F, ("a", "b", "c"), x=np.zeros(3), cov=np.linalg.inv(F + P), weak_sigma_arcsec=1e6
    )
    (c,) = loose["determined_combinations"]
    assert c["expression"] == "a + b" and 60 < c["sigma_arcsec"] < 1e6
