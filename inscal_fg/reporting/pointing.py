"""What a pointing engineer looks at (issue 24): the per-star listing and TPOINT's residual
figures.

* **The star listing** (``--list-stars``, and a section of the HTML report of a fixed mount or
  of a run with ``--list-stars``): one line per sighting -- its record (an INDAT file's record
  number, a CSV's data row: :mod:`inscal_fg.inputs.masks`), star (when the session names it),
  azimuth and elevation of the reference (deg), and the sky residuals (azimuth times cos E,
  elevation) before and after the fit in units of the fit's sigma (the per-sighting sky sigma
  times s0, the noise the fit itself found: the ``z`` of the model checks), with the after
  residual in arcsec too; ``*`` flags a sighting whose |z| after the fit exceeds
  :data:`FLAG_SIGMA` in either component, ``rejected`` one the robust fit left out.
* **The residual figures** (``pointing.png`` in a ``--plot`` folder, and in the report): the
  residuals after the fit as a vector map on the sky (a polar azimuth/elevation plot, North up,
  zenith at the centre, one arrow per star: its azimuth x cos E and elevation residual,
  scaled), against azimuth, against elevation, and the scatter of the two components.

matplotlib is imported inside the figure's function only (``report._pyplot``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..inputs.masks import record_numbers
from .report import _pyplot, _save, residual_table, sky_grid

FLAG_SIGMA: float = 3.0
"""A star whose residual after the fit exceeds this many of the fit's sigmas is flagged."""


def star_rows(comp: Any) -> list[dict[str, Any]]:
    """The listing's rows of a single run (a :class:`~inscal_fg.report.Comparison`)."""
    est = comp.primary
    s0 = float(est.s0) if est is not None and est.s0 else 1.0
    return session_star_rows(comp.session, residual_table(comp), s0)


def joint_star_rows(df: Any, sessions: list, s0: float) -> list[dict[str, Any]]:
    """The listing's rows of a joint run: every session's (its number in ``session``), from
    the joint residual table (:func:`inscal_fg.joint_outputs.residual_table`) at the joint s0."""
    out = []
    for m, s in enumerate(sessions):
        part = df[df["session"] == m + 1].reset_index(drop=True)
        for r in session_star_rows(s, part, s0 if s0 else 1.0):
            out.append({"session": m + 1, **r})
    return out


def session_star_rows(s: Any, df: Any, s0: float) -> list[dict[str, Any]]:
    """The rows of one session from its residual table ``df`` (the session's order) and the
    fit's noise factor ``s0``."""
    from ..diagnostics.checks import sky_sigma_of  # the checks' whitening (layer above)

    sig = sky_sigma_of(s)[0] * s0 / (np.pi / 180.0 / 3600.0)  # arcsec, (n, 2)
    rec = record_numbers(s)
    names = np.asarray(s.star).astype(str) if s.star is not None else None
    before = df[["res_az_before_arcsec", "res_el_before_arcsec"]].to_numpy(dtype=float)
    after = df[["res_az_after_arcsec", "res_el_after_arcsec"]].to_numpy(dtype=float)
    zb, za = before / sig, after / sig
    left_out = (
        df["rejected"].to_numpy().astype(bool)
        if "used" not in df
        else ~df["used"].to_numpy().astype(bool)
    )
    rows = []
    for i in range(s.n):
        z = [float(za[i, 0]), float(za[i, 1])]
        rows.append(
            {
                "record": int(rec[i]),
                "row": int(s.row[i]),
                "star": None if names is None else str(names[i]),
                "az_deg": float(np.degrees(s.ref_az[i])),
                "el_deg": float(np.degrees(s.ref_el[i])),
                "before_sigma": [float(zb[i, 0]), float(zb[i, 1])],
                "after_sigma": z,
                "after_arcsec": [float(after[i, 0]), float(after[i, 1])],
                "rejected": bool(left_out[i]),
                "flag": bool(max(abs(z[0]), abs(z[1])) > FLAG_SIGMA),
            }
        )
    return rows


def star_list_text(rows: list[dict[str, Any]]) -> str:
    """The listing as text (``--list-stars``)."""
    if not rows:
        return ""
    star_w = max([4] + [len(r["star"] or "") for r in rows])
    head = (
        f"{'record':>6} {'star':<{star_w}} {'az':>8} {'el':>7}  {'before/sigma':>17}  "
        f"{'after/sigma':>15}  {'after (arcsec)':>15}"
    )
    sub = (
        f"{'':>6} {'':<{star_w}} {'(deg)':>8} {'(deg)':>7}  {'dA cosE':>8} {'dE':>8}  "
        f"{'dA cosE':>7} {'dE':>7}  {'dA cosE':>7} {'dE':>7}"
    )
    joint = any("session" in r for r in rows)
    lines = [
        f"stars (residuals in units of the fit's sigma; * beyond {FLAG_SIGMA:g} sigma):",
        ("session " if joint else "") + head,
        ("        " if joint else "") + sub,
    ]
    for r in rows:
        b, a, x = r["before_sigma"], r["after_sigma"], r["after_arcsec"]
        mark = " rejected" if r["rejected"] else (" *" if r["flag"] else "")
        lines.append(
            (f"{r['session']:>7} " if joint else "")
            + f"{r['record']:>6} {(r['star'] or '-'):<{star_w}} {r['az_deg']:>8.3f} "
            f"{r['el_deg']:>7.3f}  {b[0]:>8.1f} {b[1]:>8.1f}  {a[0]:>7.2f} {a[1]:>7.2f}  "
            f"{x[0]:>7.2f} {x[1]:>7.2f}{mark}"
        )
    n_flag = sum(r["flag"] and not r["rejected"] for r in rows)
    lines.append(f"{len(rows)} stars, {n_flag} flagged beyond {FLAG_SIGMA:g} sigma")
    return "\n".join(lines) + "\n"


def figure_pointing(df: Any, path: Path, title: str) -> None:
    """TPOINT's residual figures of a residual table (:func:`inscal_fg.report.residual_table`
    or a joint run's): the vector map on the sky, the residuals against azimuth and against
    elevation, and the scatter of the two components; left-out sightings as red crosses."""
    plt = _pyplot()
    used = (
        ~df["rejected"].to_numpy().astype(bool)
        if "rejected" in df
        else df["used"].to_numpy().astype(bool)
    )
    az = df["ref_az_deg"].to_numpy(dtype=float)
    el = df["ref_el_deg"].to_numpy(dtype=float)
    da = df["res_az_after_arcsec"].to_numpy(dtype=float)
    de = df["res_el_after_arcsec"].to_numpy(dtype=float)
    fig = plt.figure(figsize=(12, 10))
    ax = fig.add_subplot(2, 2, 1, projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)
    r = 90.0 - el
    size = float(np.nanmax(np.hypot(da[used], de[used]))) if used.any() else 1.0
    size = size if np.isfinite(size) and size > 0 else 1.0
    k = 12.0 / size  # the largest arrow 12 deg long
    # arrows in the local east/north-up frame of the polar plot: azimuth along theta, the
    # elevation residual towards the zenith (smaller r)
    th = np.radians(az)
    x0, y0 = r * np.sin(th), r * np.cos(th)
    ex, ey = np.cos(th), -np.sin(th)  # increasing azimuth (east at north)
    nx, ny = -np.sin(th), -np.cos(th)  # increasing elevation: towards the centre
    dx = k * (da * ex + de * nx)
    dy = k * (da * ey + de * ny)
    x1, y1 = x0 + dx, y0 + dy
    r1, th1 = np.hypot(x1, y1), np.arctan2(x1, y1)
    for i in np.flatnonzero(used):
        ax.annotate(
            "",
            xy=(th1[i], r1[i]),
            xytext=(th[i], r[i]),
            arrowprops={"arrowstyle": "->", "color": "C0", "lw": 0.8},
        )
    ax.plot(th[used], r[used], ".", ms=3, color="k")
    if (~used).any():
        ax.plot(th[~used], r[~used], "x", ms=5, color="red", label="left out")
        ax.legend(loc="lower left", fontsize=8)
    sky_grid(ax)
    ax.set_title(f"residuals on the sky (largest arrow {size:.2f} arcsec)", fontsize=9)
    panels = [
        (2, az, "azimuth (deg)"),
        (3, el, "elevation (deg)"),
    ]
    for pos, x, name in panels:
        a = fig.add_subplot(2, 2, pos)
        a.plot(x[used], da[used], "o", ms=3, color="C0", label="dA cos E")
        a.plot(x[used], de[used], "s", ms=3, color="C1", label="dE")
        if (~used).any():
            a.plot(x[~used], np.zeros(int((~used).sum())), "x", color="red", ms=5)
        a.axhline(0.0, color="k", lw=0.5)
        a.set_xlabel(name)
        a.set_ylabel("residual after the fit (arcsec)")
        a.legend(fontsize=8)
    a = fig.add_subplot(2, 2, 4)
    a.plot(da[used], de[used], "o", ms=3, color="C0")
    lim = 1.1 * size
    a.set_xlim(-lim, lim)
    a.set_ylim(-lim, lim)
    a.set_aspect("equal")
    a.axhline(0.0, color="k", lw=0.5)
    a.axvline(0.0, color="k", lw=0.5)
    a.set_xlabel("dA cos E (arcsec)")
    a.set_ylabel("dE (arcsec)")
    a.set_title("scatter of the two components", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
