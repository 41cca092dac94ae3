"""``--residuals`` and ``--plot`` of a joint run (docs/joint.md): one row per sighting of every
session with its session, instrument and file row, and a residual figure per session and
instrument."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..inputs.session import Session
from ..model.frames import ARCSEC
from .report import IMAGE_SUFFIXES, _pyplot, _save, sighting_columns

RESIDUAL_COLUMNS = (
    "session", "file", "instrument", "row", "t_s", "ref_az_deg", "ref_el_deg", "theo_az_deg",
    "theo_el_deg", "res_az_before_arcsec", "res_el_before_arcsec", "res_az_after_arcsec",
    "res_el_after_arcsec", "res_before_arcsec", "res_after_arcsec", "weight", "used", "rejected",
)  # fmt: skip
"""The joint residual CSV's columns (then ``utc``, ``star``, ``pass_id`` when every session
has them)."""


def residual_table(est: Any, sessions: list[Session], paths: list[str]) -> pd.DataFrame:
    """One row per sighting, the sessions in command-line order, each in its file's order:
    the single session's columns (docs/compare.md) plus ``session`` (number), ``file``,
    ``instrument`` (empty without the column) and ``used`` (1 when the answer uses it)."""
    from ..diagnostics.joint_checks import instruments_of

    plan = est.plan
    insts = instruments_of(list(sessions))
    parts = []
    for m, s in enumerate(sessions):
        a, b = plan.offsets[m], plan.offsets[m + 1]
        r0, _ = s.residual_and_jacobian(np.zeros(plan.model.k), plan.model, jacobian=False)
        r0 = r0 / ARCSEC
        r1 = np.asarray(est.residuals_rad[a:b]) / ARCSEC
        rejected = np.isin(s.row, np.asarray(est.sessions[m]["rejected_rows"], dtype=int))
        df = pd.DataFrame(
            {
                "session": m + 1,
                "file": paths[m],
                "instrument": ["" if i is None else str(i) for i in insts[m]],
                **sighting_columns(s, r0, r1),
                "weight": np.asarray(est.weights[a:b], dtype=float),
                "used": np.asarray(est.kept[a:b], dtype=int),
                "rejected": rejected.astype(int),
            }
        )
        if all(x.utc is not None for x in sessions):
            df["utc"] = pd.to_datetime(np.asarray(s.utc)).strftime("%Y-%m-%dT%H:%M:%S.%f")
        if all(x.star is not None for x in sessions):
            df["star"] = s.star
        if all(x.pass_id is not None for x in sessions):
            df["pass_id"] = s.pass_id
        parts.append(df)
    return pd.concat(parts, ignore_index=True)


def write_figure(target: str | os.PathLike, df: pd.DataFrame, checks: dict | None) -> Path:
    """``--plot`` in a joint run: a file with an image suffix, or a folder (created) that gets
    ``residuals.png``. One row of panels per session and instrument: the sky residuals after
    the joint calibration (azimuth x cos E and elevation) against time and against the deck
    elevation, rejected sightings as red crosses (clipped to the panel and marked), the failed
    checks of that session or instrument in the row's title."""

    target = Path(target)
    if target.suffix.lower() not in IMAGE_SUFFIXES:
        target.mkdir(parents=True, exist_ok=True)
        target = target / "residuals.png"
    plt = _pyplot()
    keys = list(dict.fromkeys(zip(df["session"], df["instrument"], strict=True)))
    fig, axes = plt.subplots(
        len(keys), 3, figsize=(14, 2.6 * len(keys) + 0.8), squeeze=False, sharey="row"
    )
    failed = {}
    for w in (checks or {}).get("failed_at", []):
        failed.setdefault((w["session"], w["instrument"]), []).append(w["check"])
    for i, (m, inst) in enumerate(keys):
        d = df[(df["session"] == m) & (df["instrument"] == inst)]
        used = d["used"].to_numpy().astype(bool)
        y_all = np.concatenate([d["res_az_after_arcsec"][used], d["res_el_after_arcsec"][used]])
        lim = 4.0 * float(np.percentile(np.abs(y_all), 95)) if y_all.size else 1.0
        lim = lim if np.isfinite(lim) and lim > 0 else 1.0
        bad = failed.get((m, inst or None), []) + failed.get((m, None), [])
        title = (
            f"session {m}"
            + (f" {inst}" if inst else "")
            + (f"  -- checks failed: {', '.join(dict.fromkeys(bad))}" if bad else "")
        )
        panels = [
            (d["t_s"], "res_az_after_arcsec", "time (s)", "az x cos(el)"),
            (d["t_s"], "res_el_after_arcsec", "time (s)", "elevation"),
            (d["theo_el_deg"], "res_el_after_arcsec", "deck elevation (deg)", "elevation"),
        ]
        for j, (x, col, xname, yname) in enumerate(panels):
            ax = axes[i, j]
            y = d[col].to_numpy(dtype=float)
            ax.plot(x[used], y[used], ".", ms=2, color="C0", rasterized=True)
            if (~used).any():
                ax.plot(x[~used], np.clip(y[~used], -lim, lim), "x", color="red", ms=4,
                        label="rejected (clipped)")  # fmt: skip
                ax.legend(loc="upper right", fontsize=7)
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_ylim(-lim, lim)
            rms = float(np.sqrt(np.mean(y[used] ** 2))) if used.any() else float("nan")
            ax.set_title(f"{yname}, RMS {rms:.2f} arcsec", fontsize=8)
            ax.set_xlabel(xname, fontsize=8)
            if j == 0:
                ax.set_ylabel(title + "\nresidual (arcsec)", fontsize=8)
    fig.suptitle("Sky residuals after the joint calibration, per session and instrument")
    fig.tight_layout()
    _save(fig, target)
    return target
