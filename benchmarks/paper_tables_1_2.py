"""The paper's Tables 1-2: the elevation error the linear level-error formula leaves.

Paper section 2.3 (b): a star's true local-level elevation is ``E0``; the theodolite reads it in
the deck frame and the reading is carried back to the level frame with the INS-reported
attitude, which is off by an INS level error of size ``dG``, giving ``E1``. The linear formula
of section 2.3 predicts the elevation deviation as
``dG_lin = sqrt(dSa^2 + dPs^2) cos(A_H - A_c) = dSa cos A + dPs sin A``
(``frames.paper_level_elevation_error``); what it leaves is ``dH = (E1 - E0) - dG_lin``.
Table 1 holds the ship at Sa = 15, Ps = 5 deg; Table 2 sways it, Sa = Ps = 15 sin t. The paper
gives dH = 0.12, 0.36, 13.1, 124.8 (Table 1) and 0.12, 0.39, 14.4, 122.4 arcsec (Table 2) for
dG = 30", 5', 30', 1 deg.

The paper leaves open: the star's elevation (we take E = 40 deg, its Table 3 star, and vary it),
the star's azimuth and the direction of the INS error (we scan both and report the maximum, as
its text says "max", and the RMS), whether dG is the error's magnitude or each component, and
what an "INS error" is: offsets added to the reported roll and pitch angles (its simulation of
section 3.3: the ``euler`` model) or a tilt of the INS level frame (the ``level`` model,
``R_reported = Exp(eps) R_true``). Every variant is computed with the exact transformation of
frames.py; see docs/simulator.md for what they show.

Run:  .venv/bin/python benchmarks/paper_tables_1_2.py
Writes benchmarks/results/paper_tables_1_2.csv and .md and prints the table.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import numpy as np
import pandas as pd
from inscal_fg.frames import ARCSEC

from inscal_fg import frames

DEG = np.pi / 180.0
DG_ARCSEC = (30.0, 300.0, 1800.0, 3600.0)
DG_LABEL = {30.0: '30"', 300.0: "5'", 1800.0: "30'", 3600.0: "1 deg"}
PAPER = {
    "table1": dict(zip(DG_ARCSEC, (0.12, 0.36, 13.1, 124.8), strict=True)),
    "table2": dict(zip(DG_ARCSEC, (0.12, 0.39, 14.4, 122.4), strict=True)),
}
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")

# scan grids: star azimuth relative to the heading, direction of the INS error, sway phase
STAR_AZ = np.arange(0.0, 360.0, 3.0) * DEG
ERROR_DIR = np.arange(0.0, 360.0, 7.5) * DEG
SWAY_T = np.arange(0.0, 2.0 * np.pi, np.pi / 18.0)


@dataclass(frozen=True)
class Variant:
    """One reading of what the paper left open."""

    key: str
    ins_error: str = "euler"  # offsets on reported roll/pitch, or "level" (Exp(eps) R_true)
    components: bool = False  # dG is each of dSa, dPs (magnitude sqrt(2) dG) instead of |err|
    el_deg: float = 40.0
    formula_az: str = "true"  # azimuth in the linear formula: the true or the measured one
    sa_is_roll: bool = True  # Sa = 15 deg is the roll (paper: "heng yao"), Ps = 5 the pitch
    error_dir_deg: float | None = None  # a fixed INS error direction instead of the scan
    star_az_deg: float | None = None  # a fixed star azimuth instead of the scan

    def describe(self) -> str:
        ins = "roll/pitch offsets" if self.ins_error == "euler" else "level-frame tilt"
        mag = "dSa = dPs = dG" if self.components else "error size dG"
        parts = [ins, mag, f"E = {self.el_deg:g} deg"]
        if self.formula_az != "true":
            parts.append("formula at the measured azimuth")
        if not self.sa_is_roll:
            parts.append("Sa = pitch, Ps = roll")
        if self.star_az_deg is not None:
            parts.append(f"star A = {self.star_az_deg:g} deg")
        if self.error_dir_deg is not None:
            parts.append(f"error toward {self.error_dir_deg:g} deg")
        return ", ".join(parts)


VARIANTS = (
    Variant("A"),  # the plain reading: euler offsets of size dG, E = 40
    Variant("B", components=True),
    Variant("C", ins_error="level", components=True),
    Variant("D", ins_error="level"),
    Variant("E", el_deg=60.0),
    Variant("F", el_deg=20.0),
    Variant("G", formula_az="measured"),
    Variant("H", sa_is_roll=False),
    Variant("I", components=True, el_deg=60.0),
    Variant("J", star_az_deg=0.0),  # the paper's Table 3 star, A = 0 on heading 0
)


def elevation_error_left(
    dG_rad: float,
    roll_rad: np.ndarray,
    pitch_rad: np.ndarray,
    star_az_rad: np.ndarray,
    error_dir_rad: np.ndarray,
    v: Variant,
) -> np.ndarray:
    """dH = (E1 - E0) - dG_lin (rad), broadcast over the arrays (heading 0, so the star's
    azimuth is also its azimuth from the bow in the level frame).

    The INS error has the size dG and the direction ``A_c`` (error_dir) in the formula's
    sense: ``dSa = dG cos A_c``, ``dPs = dG sin A_c``, and
    ``dG_lin = dSa cos A + dPs sin A``. To first order a positive dSa raises stars at the bow
    (a positive pitch offset, or eps_e) and a positive dPs raises stars to starboard (a
    negative roll offset, or -eps_n): that is the mapping that makes the formula right to first
    order, as the near-zero dH of a small error on a level ship confirms.
    """
    roll, pitch, az, adir = np.broadcast_arrays(roll_rad, pitch_rad, star_az_rad, error_dir_rad)
    roll, pitch, az, adir = (a.ravel() for a in (roll, pitch, az, adir))
    n = az.size
    el = np.full(n, v.el_deg * DEG)
    d_sa, d_ps = dG_rad * np.cos(adir), dG_rad * np.sin(adir)
    heading = np.zeros(n)
    # the exact reading of a perfect theodolite on the truly attituded deck
    theo_az, theo_el, _ = frames.predict_reading(
        az, el, roll, pitch, heading, np.zeros(0), frames.Model("euler", ())
    )
    if v.ins_error == "euler":
        roll_rep, pitch_rep, heading_rep = roll - d_ps, pitch + d_sa, heading
    else:
        eps = np.stack([-d_ps, d_sa, np.zeros(n)], -1)  # (eps_n, eps_e, eps_d)
        R_rep = frames.so3_exp(eps) @ frames.attitude_matrix(roll, pitch, heading)
        roll_rep, pitch_rep, heading_rep = frames.attitude_from_matrix(R_rep)
    # the paper's step: carry the reading into the level frame with the reported attitude
    az1, el1 = frames.reading_to_level(theo_az, theo_el, roll_rep, pitch_rep, heading_rep)
    a_formula = az if v.formula_az == "true" else az1
    dG_lin = frames.paper_level_elevation_error(a_formula, d_sa, d_ps)  # paper section 2.3
    return (el1 - el) - dG_lin


def scan(table: str, v: Variant, dG_arcsec: float) -> tuple[float, float]:
    """(max |dH|, RMS dH) in arcsec over star azimuth, error direction (and sway phase)."""
    big, small = (15.0 * DEG, 5.0 * DEG)
    az = STAR_AZ if v.star_az_deg is None else np.array([v.star_az_deg * DEG])
    adir = ERROR_DIR if v.error_dir_deg is None else np.array([v.error_dir_deg * DEG])
    if v.components:  # dSa = +-dG and dPs = +-dG: size sqrt(2) dG at 45, 135, 225, 315 deg
        adir = np.array([45.0, 135.0, 225.0, 315.0]) * DEG
        dG_arcsec = dG_arcsec * np.sqrt(2.0)
    A, C = np.meshgrid(az, adir, indexing="ij")
    if table == "table1":
        sa, ps = big, small
        dh = elevation_error_left(
            dG_arcsec * ARCSEC, *((sa, ps) if v.sa_is_roll else (ps, sa)), A, C, v
        )
    else:  # Sa = Ps = 15 sin t: roll and pitch sway in phase
        s = 15.0 * DEG * np.sin(SWAY_T)[:, None, None]
        dh = elevation_error_left(dG_arcsec * ARCSEC, s, s, A[None], C[None], v)
    dh = dh / ARCSEC
    return float(np.max(np.abs(dh))), float(np.sqrt(np.mean(dh**2)))


def run() -> pd.DataFrame:
    rows = []
    for table in ("table1", "table2"):
        for v in VARIANTS:
            if table == "table2" and not v.sa_is_roll:
                continue  # Sa = Ps in the sway: nothing to swap
            for dg in DG_ARCSEC:
                mx, rms = scan(table, v, dg)
                rows.append(
                    dict(
                        table=table,
                        variant=v.key,
                        settings=v.describe(),
                        dG_arcsec=dg,
                        paper_dH_arcsec=PAPER[table][dg],
                        dH_max_arcsec=round(mx, 4),
                        dH_rms_arcsec=round(rms, 4),
                    )
                )
    return pd.DataFrame(rows)


def _main_table(df: pd.DataFrame) -> pd.DataFrame:
    """dG | paper | ours (A: max, C: max) for both tables."""
    out = []
    for dg in DG_ARCSEC:
        row = {"dG": DG_LABEL[dg]}
        for table, tag in (("table1", "T1"), ("table2", "T2")):
            sel = df[(df.table == table) & (df.dG_arcsec == dg)].set_index("variant")
            row[f"{tag} paper"] = PAPER[table][dg]
            row[f"{tag} A max"] = sel.loc["A", "dH_max_arcsec"]
            row[f"{tag} A rms"] = sel.loc["A", "dH_rms_arcsec"]
            row[f"{tag} C max"] = sel.loc["C", "dH_max_arcsec"]
        out.append(row)
    return pd.DataFrame(out)


def _markdown(df: pd.DataFrame) -> str:
    def md(t: pd.DataFrame) -> str:
        cols = list(t.columns)
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for _, r in t.iterrows():
            lines.append("| " + " | ".join(f"{r[c]:.3f}" if isinstance(r[c], float) else
                                           str(r[c]) for c in cols) + " |")  # fmt: skip
        return "\n".join(lines)

    wide = df.pivot_table(
        index=["table", "variant", "settings"], columns="dG_arcsec", values="dH_max_arcsec"
    ).reset_index()
    wide.columns = [DG_LABEL.get(c, c) if isinstance(c, float) else c for c in wide.columns]
    text = [
        "# Paper Tables 1-2: elevation error left by the linear level-error formula (arcsec)",
        "",
        "Generated by `benchmarks/paper_tables_1_2.py`; explanation in docs/simulator.md.",
        "Heading 0; scans: star azimuth every 3 deg, INS error direction every 7.5 deg, sway",
        "phase every 10 deg (Table 2). Ship: Table 1 roll 15 deg, pitch 5 deg (Sa = roll);",
        "Table 2 roll = pitch = 15 sin t.",
        "",
        "## Beside the paper (A = roll/pitch offsets of size dG, E = 40 deg;",
        "## C = level-frame tilt, dSa = dPs = dG, E = 40 deg)",
        "",
        md(_main_table(df)),
        "",
        "## Every variant: max |dH| over the scan",
        "",
        md(wide),
        "",
    ]
    return "\n".join(text)


def main() -> int:
    df = run()
    os.makedirs(RESULTS, exist_ok=True)
    df.to_csv(os.path.join(RESULTS, "paper_tables_1_2.csv"), index=False, lineterminator="\n")
    with open(os.path.join(RESULTS, "paper_tables_1_2.md"), "w", encoding="utf-8") as f:
        f.write(_markdown(df))
    pd.set_option("display.width", 140)
    print("Paper Tables 1-2: dH (arcsec) left by the linear formula; ours = exact transformation")
    print(_main_table(df).to_string(index=False))
    print()
    print("variants (max |dH|):")
    wide = df.pivot_table(index=["table", "variant"], columns="dG_arcsec", values="dH_max_arcsec")
    wide.columns = [DG_LABEL[c] for c in wide.columns]
    print(wide.to_string())
    for v in VARIANTS:
        print(f"  {v.key}: {v.describe()}")
    print(f"wrote {os.path.join(RESULTS, 'paper_tables_1_2.csv')} and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
