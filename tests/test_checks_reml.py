"""The random-walk REML of the whiteness check: the fast band form against the dense one."""

from __future__ import annotations

import numpy as np
import pytest
from inscal_fg.frames import ARCSEC

from inscal_fg import checks


def _random_segment_stats(rng, P, k, per=20):
    """Sufficient statistics of a random linear model, scaled as the checks' are (residuals in
    units of the noise, parameters in radians, 1 arcsec noise)."""
    A = rng.standard_normal((P, per, k)) / ARCSEC
    z = rng.standard_normal((P, per))
    return checks.SegmentStats(
        M=np.einsum("pni,pnj->pij", A, A),
        v=np.einsum("pni,pn->pi", A, z),
        zz=float(np.sum(z**2)),
        t=np.cumsum(rng.uniform(20.0, 400.0, P)),
        n_res=P * per,
        prior=np.zeros((k, k)),
        params=tuple("abcdefgh"[:k]),
    )


def test_banded_reml_equals_the_dense_factorization():
    # the O(P d^3) band/Schur-complement likelihood against one dense Cholesky of the whole
    # system (reml_dense, the first implementation), over the search's range of intensities
    rng = np.random.default_rng(13)
    for _case in range(12):
        P, k = int(rng.integers(3, 120)), int(rng.integers(2, 8))
        st = _random_segment_stats(rng, P, k)
        if rng.uniform() < 0.5:
            st.prior[0, 0] = 1.0 / (5.0 * ARCSEC) ** 2
        d = int(rng.integers(1, min(k, 4) + 1))
        drift = [int(j) for j in rng.choice(k, d, replace=False)]
        for tau_arcsec in checks.TAU_GRID_ARCSEC[::3]:
            tau = tau_arcsec * ARCSEC * rng.uniform(0.5, 2.0, d)
            ll, s2 = checks.reml(st, drift, tau)
            ll_ref, s2_ref = checks.reml_dense(st, drift, tau)
            assert ll == pytest.approx(ll_ref, rel=1e-9)
            assert s2 == pytest.approx(s2_ref, rel=1e-9)
