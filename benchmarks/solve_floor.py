"""Why the constant solve needs two Jacobian passes and one residual pass (issue 13's 3x target).

On the 10^6-sighting star session of ``benchmarks/star_sessions.py`` (same simulator settings,
same seed), this measures, against the converged least-squares answer x* of
:func:`inscal_fg.factors.solve` (no robust kernel):

* ``passes``: the frames evaluations the solve makes, counted by its chunk caches (passes with
  the Jacobian, passes without), and where it starts (the warm start's offset from x*);
* ``confirm``: one exact Gauss-Newton step from the warm start, then the Gauss-Newton step at
  that point -- the step the second Jacobian pass computes, which has to be below
  ``final_step_rad`` (1e-4 arcsec) for the solve to stop there;
* ``cold``: the same from the start values (zero): where one exact step from zero lands and the
  confirming step there; a step that size needs a third Jacobian pass;
* ``corrected``: the first step from zero corrected by a subsample's own non-linearity (the
  subsample's answer minus its own Gauss-Newton step from zero: the full data's residuals at
  zero would then come free with the first Jacobian pass), for several subsample sizes;
* ``chord``: Gauss-Newton iterated with the Jacobian of the warm start kept (residual passes
  only): where it converges.

All steps are made in numpy on frames' residuals and Jacobians in 5000-row chunks (the solve's
whitening by the session's sigmas), with the solve's gauge: the parameter pinned on each exact
null direction (the largest loading, as ``factors._gauge_factors``) held at its start value.
Offsets are the largest absolute parameter difference (arcsec). Run::

    python -m benchmarks.solve_floor [--data-dir D]   # D: star_sessions' session files, if kept
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from benchmarks import runner
from benchmarks.star_sessions import make_session

N = 1_000_000
SEED = 13
SUBSAMPLES = (10_000, 20_000, 40_000)
CHUNK = 5000


def _normal_equations(data, model, x, free, chunk=CHUNK):
    """(N, g) of the whitened least-squares problem at x over the free parameters."""
    k = model.k
    N_ = np.zeros((k, k))
    g = np.zeros(k)
    for a in range(0, data.n, chunk):
        sl = slice(a, min(a + chunk, data.n))
        r, J = data.residual_and_jacobian(x, model, None, True, sl)
        w = data.active[sl, None] / data.sky_sigma[sl]
        A = (J * w[:, :, None]).reshape(-1, k)
        e = (r * w).reshape(-1)
        N_ += A.T @ A
        g += A.T @ e
    return N_[np.ix_(free, free)], g[free]


def _gradient_with(data, model, x, J_of, free, chunk=CHUNK):
    """The gradient at x with the chunks' Jacobians ``J_of[a]`` (kept from another point)."""
    g = np.zeros(model.k)
    for a in range(0, data.n, chunk):
        sl = slice(a, min(a + chunk, data.n))
        r, _ = data.residual_and_jacobian(x, model, None, False, sl)
        w = data.active[sl, None] / data.sky_sigma[sl]
        g += (J_of[a] * (w * w)[:, :, None]).reshape(-1, model.k).T @ r.reshape(-1)
    return g[free]


def _step(data, model, x, free):
    N_, g = _normal_equations(data, model, x, free)
    out = np.array(x, dtype=float)
    out[free] -= np.linalg.solve(N_, g)
    return out


def _off(x, ref) -> float:
    from inscal_fg.frames import ARCSEC

    return float(np.max(np.abs(np.asarray(x) - ref))) / ARCSEC


def measure(path: str) -> list[dict]:
    from inscal_fg.frames import ARCSEC, DEFAULT_PARAMS, Model
    from inscal_fg.session import read_session

    from inscal_fg import factors

    session = read_session(path)
    model = Model("euler", DEFAULT_PARAMS["euler"])
    rows: list[dict] = []
    seen: list = []
    build = factors.build_graph

    def keep(*a, **kw):
        problem = build(*a, **kw)
        seen.append(problem)
        return problem

    factors.build_graph = keep
    try:
        t0 = time.perf_counter()
        est = factors.solve(session, model, robust="none")
        t_solve = time.perf_counter() - t0
    finally:
        factors.build_graph = build
    full = seen[0]  # the full problem (built before the warm start's subsample solve)
    n_chunks = len(full.chunks)
    xs = est.x
    ws = est.info["warm_start"]
    rows.append(dict(
        case="passes", detail="the solve's frames evaluations (chunk calls / chunks)",
        jacobian_passes=full.evaluation.jacobian_calls / n_chunks,
        residual_passes=(full.evaluation.model_calls - full.evaluation.jacobian_calls) / n_chunks,
        offset_arcsec=ws["start_offset_arcsec"], solve_s=t_solve,
    ))  # fmt: skip
    pinned = []
    for wd in est.identifiability["weak_directions"]:
        if wd["null"]:
            load = wd["loadings"]
            pinned.append(model.index(max(load, key=lambda nm: abs(load[nm]))))
    free = np.array([j for j in range(model.k) if j not in pinned], dtype=int)
    data = factors.SightingData.from_session(session, factors.NOMINAL_SIGMA_ARCSEC * ARCSEC)
    x0 = np.zeros(model.k)
    xs_gauge = np.array(xs, dtype=float)
    xs_gauge[pinned] = x0[pinned]  # the gauge holds the pinned values at the start

    # confirm: warm start -> one exact step -> the confirming step there
    stride = max(1, session.n // factors.WARM_START_ROWS)
    xw = factors.solve(session.subset(np.arange(0, session.n, stride)), model, robust="none").x
    xw[pinned] = x0[pinned]
    x1 = _step(data, model, xw, free)
    x2 = _step(data, model, x1, free)
    rows.append(dict(case="confirm", detail=f"from the warm start ({stride}-th sightings)",
                     offset_arcsec=_off(xw, xs_gauge), step1_arcsec=_off(x1, xw),
                     step2_arcsec=_off(x2, x1), after_arcsec=_off(x2, xs_gauge)))  # fmt: skip
    # cold: from zero
    c1 = _step(data, model, x0, free)
    c2 = _step(data, model, c1, free)
    rows.append(dict(case="cold", detail="from the start values (zero)",
                     offset_arcsec=_off(x0, xs_gauge), step1_arcsec=_off(c1, x0),
                     step2_arcsec=_off(c2, c1), after_arcsec=_off(c1, xs_gauge)))  # fmt: skip
    # corrected: the first step from zero plus a subsample's own non-linearity
    for m in SUBSAMPLES:
        st = max(1, session.n // m)
        sub_s = session.subset(np.arange(0, session.n, st))
        sub = factors.SightingData.from_session(sub_s, factors.NOMINAL_SIGMA_ARCSEC * ARCSEC)
        xsub = factors.solve(sub_s, model, robust="none").x
        xsub[pinned] = x0[pinned]
        s1 = _step(sub, model, x0, free)
        xc = c1 + (xsub - s1)
        xc2 = _step(data, model, xc, free)
        rows.append(dict(case="corrected", detail=f"subsample of {sub.n:,} sightings",
                         offset_arcsec=_off(xc, xs_gauge), step2_arcsec=_off(xc2, xc),
                         after_arcsec=_off(xc2, xs_gauge)))  # fmt: skip
    # chord: the warm start's Jacobian kept
    J_of = {}
    for a in range(0, data.n, CHUNK):
        sl = slice(a, min(a + CHUNK, data.n))
        J_of[a] = data.residual_and_jacobian(xw, model, None, True, sl)[1]
    N_w, _ = _normal_equations(data, model, xw, free)
    xk = np.array(xw, dtype=float)
    last = np.nan
    for _ in range(6):
        d = np.linalg.solve(N_w, _gradient_with(data, model, xk, J_of, free))
        xk[free] -= d
        last = float(np.max(np.abs(d))) / ARCSEC
    rows.append(dict(case="chord", detail="6 steps with the warm start's Jacobian",
                     offset_arcsec=_off(xk, xs_gauge), step2_arcsec=last,
                     after_arcsec=_off(xk, xs_gauge)))  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.solve_floor", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="where star_sessions keeps its session files (made there if absent)",
    )
    p.add_argument("--out", type=Path, default=runner.RESULTS_DIR)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.data_dir or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        rows = measure(str(make_session(N, SEED, folder)))
    frame = pd.DataFrame(rows)
    cols = ["case", "detail", "jacobian_passes", "residual_passes", "offset_arcsec",
            "step1_arcsec", "step2_arcsec", "after_arcsec", "solve_s"]  # fmt: skip
    frame = frame[[c for c in cols if c in frame.columns]]
    print(runner.markdown_table(frame))
    notes = [
        "`offset_arcsec`: the start's largest parameter difference from the converged answer "
        "(the solve's own, with its gauge); `step1_arcsec`: the first exact Gauss-Newton step; "
        "`step2_arcsec`: the step after it (the one a confirming Jacobian pass computes; the "
        "solve stops after it only when it is below final_step_rad = 1e-4 arcsec; for `chord` "
        "the last step with the old Jacobian); `after_arcsec`: where the last step lands.",
        "",
        "Reading: from the warm start the confirming step is far below 1e-4 arcsec (two Jacobian "
        "passes); from zero it is not (a third pass, though the residuals at the start values "
        "would come free); the subsample corrections of the first step from zero are not "
        "reliably below it either; the chord (residual passes only, old Jacobian) converges "
        "away from the least-squares answer by more than the solve's 1e-8-arcsec tolerance. "
        "Where a correction does land below 1e-4 arcsec (one subsample size in this run), the "
        "solve would trade its residual pass at the start values for a larger subsample solve: "
        "two Jacobian passes and the rest of the solve (1.3 passes, benchmarks/star_sessions.py) "
        "would still exceed 3x one pass.",
    ]
    paths = runner.write_results(
        "solve_floor", frame, frame, title="Constant solve: the passes it needs (issue 13)",
        out_dir=args.out, notes=notes, elapsed_s=time.perf_counter() - t0,
    )  # fmt: skip
    print(f"wrote {paths['csv']} and {paths['md']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
