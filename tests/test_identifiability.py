"""The information-matrix analysis on matrices whose null spaces and estimable functions are
known by construction."""

from __future__ import annotations

import json

import numpy as np
import pytest

from inscal_fg.frames import ARCSEC
from inscal_fg.identifiability import analyze, information_from_jacobian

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
