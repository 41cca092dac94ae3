"""Golden answers of today's code: run ``compare`` on fixed sessions, keep the numbers to pin.

    python scripts/make_golden.py            # rewrite every tests/golden/CASE.json
    python scripts/make_golden.py CASE ...   # only these cases
    python scripts/make_golden.py --list     # the cases and what each one runs

Every case makes its session (the bundled example, a simulator preset with a fixed seed, the
MMT INDAT run of ``tests/data``), runs ``python -m inscal_fg.compare SESSION ... --json OUT``
in this process (``inscal_fg.compare.main``, the CLI's own entry) and keeps a small summary of
the JSON (:func:`summarize`): per method every parameter's value, sigma (arcsec) and status,
the determined combinations, the rejected sightings, s0 and the RMS figures, and every model
check's decision. ``tests/test_golden.py`` runs the same cases and compares with the files.
Regenerate only when an answer is meant to change, and say why in the commit message
(tests/golden/README.md).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
GOLDEN_DIR = ROOT / "tests" / "golden"
INDAT = ROOT / "tests" / "data" / "k_and_e.dat"
SEED = 20261222

# A TPOINT model for the INDAT case: seven fitted terms, one '=' fixed term (held at its value),
# one harmonic term; TPOINT's names (docs/terms.md section 5).
MODEL_TEXT = """\
golden-test model for k_and_e.dat
T   80   1.0000    0.000   0.0000
  IA      +1209.0000     1.00000
  IE         -3.0000     1.00000
  CA         -6.0000     1.00000
  NPAE       -3.0000     1.00000
  AN         +2.5000     1.00000
  AW        -10.0000     1.00000
  TF        +21.0000     1.00000
 =TX         -2.7165
  HZCZ2      +0.0000     1.00000
END
"""


@dataclass(frozen=True)
class Case:
    """One golden case: how its session is made and which ``compare`` options it runs."""

    name: str
    what: str
    simulate: list[str] | None = None
    """``inscal_fg.simulate`` arguments (``--out`` and ``--seed`` are added); None: no session
    is simulated (the bundled example, the INDAT file)."""
    sessions: list[str] = field(default_factory=list)
    """Session files, relative to the case's folder (or absolute); empty: compare's default."""
    options: list[str] = field(default_factory=list)
    prepare: Callable[[Path], None] | None = None
    """Called with the case's folder after the simulation (rewrite columns, write a model)."""
    sim_out: str = ""
    """The simulator's ``--out`` when it is not the first session (a session ``prepare``
    makes from it); ship presets append ``-1``, ``-2`` to it."""


def _stars_to_radec(folder: Path) -> None:
    """star.csv -> star_radec.csv: the ``star`` column replaced by the catalogue's ICRS
    position, proper motion and parallax (``ra_deg dec_deg pmra_masyr pmdec_masyr
    parallax_mas``), the same sky for the reader's other path."""
    import pandas as pd

    from inscal_fg import catalog

    t = pd.read_csv(folder / "star.csv")
    stars = {name: catalog.resolve_star(name) for name in t["star"].unique()}
    at = t.columns.get_loc("star")
    for k, col in enumerate(("ra_deg", "dec_deg", "pmra_masyr", "pmdec_masyr", "parallax_mas")):
        t.insert(at + 1 + k, col, [getattr(stars[s], col) for s in t["star"]])
    t = t.drop(columns=["star"])
    t.to_csv(folder / "star_radec.csv", index=False, float_format="%.17g")


def _one_instrument(folder: Path) -> None:
    """cruise.csv -> cruise_T1.csv: the same rows with an ``instrument`` column naming one
    instrument, T1 (second column; every other cell byte for byte as simulated)."""
    lines = (folder / "cruise.csv").read_text().splitlines(keepends=True)
    head, *rows = lines
    first, rest = head.split(",", 1)
    out = [f"{first},instrument,{rest}"]
    for row in rows:
        a, b = row.split(",", 1)
        out.append(f"{a},T1,{b}")
    (folder / "cruise_T1.csv").write_text("".join(out))


def _write_model(folder: Path) -> None:
    (folder / "model.mod").write_text(MODEL_TEXT)


SHORT = ("--set", "pass_duration_s=10")
"""Passes of 10 s (100 sightings at 10 Hz): a small session that still sails every heading."""


def _sim(scenario: str, n: int, *more: str) -> list[str]:
    return ["--scenario", scenario, "--n", str(n), *more]


CASES: list[Case] = [
    Case("example", "the bundled example session, no arguments"),
    Case("paper", "preset paper", _sim("paper", 400, *SHORT), ["paper.csv"]),
    Case(
        "paper-heading", "preset paper-heading", _sim("paper-heading", 400), ["paper-heading.csv"]
    ),
    Case("cruise", "preset cruise (a star session)", _sim("cruise", 400, *SHORT), ["cruise.csv"]),
    Case("outliers", "preset outliers", _sim("outliers", 400, *SHORT), ["outliers.csv"]),
    Case("degenerate", "preset degenerate", _sim("degenerate", 400), ["degenerate.csv"]),
    Case("drift", "preset drift", _sim("drift", 600), ["drift.csv"]),
    Case(
        "two-instruments",
        "preset two-instruments: one session, an instrument column T1/T2 (joint run)",
        _sim("two-instruments", 300),
        ["two-instruments-1.csv"],
    ),
    Case(
        "two-nights",
        "preset two-nights: two session files (joint run of two nights, T1/T2)",
        _sim("two-nights", 300),
        ["two-nights-1.csv", "two-nights-2.csv"],
    ),
    Case(
        "degenerate-level",
        "preset degenerate with --ins-model level (its own truth model)",
        _sim("degenerate", 400),
        ["degenerate.csv"],
        ["--ins-model", "level"],
    ),
    Case(
        "drift-random-walk",
        "preset drift with --random-walk dheading=0.1 (and a prior that separates droll from "
        "tilt_stbd, which a drift solve needs)",
        _sim("drift", 600),
        ["drift.csv"],
        ["--random-walk", "dheading=0.1", "--prior", "tilt_stbd=0+-30"],
    ),
    Case(
        "star",
        "paper geometry on catalogue stars (--set sky=stars): star, utc, lat/lon columns",
        _sim("paper", 400, *SHORT, "--set", "sky=stars"),
        ["star.csv"],
    ),
    Case(
        "star-radec",
        "the star case with ra_deg/dec_deg/pm/parallax columns instead of star names",
        _sim("paper", 400, *SHORT, "--set", "sky=stars"),
        ["star_radec.csv"],
        prepare=_stars_to_radec,
        sim_out="star.csv",
    ),
    Case(
        "indat-model",
        "tests/data/k_and_e.dat (TPOINT INDAT) with --model model.mod (fixed and harmonic term)",
        None,
        [str(INDAT)],
        ["--model", "model.mod", "--azimuth-zero", "south"],
        prepare=_write_model,
    ),
    Case(
        "one-instrument",
        "the cruise session with an instrument column naming one instrument, T1",
        _sim("cruise", 400, *SHORT),
        ["cruise_T1.csv"],
        prepare=_one_instrument,
        sim_out="cruise.csv",
    ),
]
CASE_BY_NAME = {c.name: c for c in CASES}


def _sim_out(case: Case) -> str:
    """The --out of the case's simulation (ship presets write OUT-1.csv, OUT-2.csv, ...)."""
    if case.sim_out:
        return case.sim_out
    first = case.sessions[0]
    return first[: -len("-1.csv")] + ".csv" if first.endswith("-1.csv") else first


def _simulate(case: Case, folder: Path, cache: dict[tuple[str, ...], Path] | None) -> None:
    """The case's simulated session(s) into ``folder``; cases with the same simulator
    arguments share one run when a ``cache`` (arguments -> folder) is given."""
    from inscal_fg import simulate

    argv = (*case.simulate, "--seed", str(SEED), "--out", _sim_out(case))
    if cache is not None and argv in cache:
        for f in cache[argv].iterdir():
            if f.suffix in (".csv", ".json") and not f.name.endswith(".compare.json"):
                shutil.copyfile(f, folder / f.name)
        return
    with contextlib.chdir(folder):
        rc = simulate.main(list(argv))
    if rc != 0:
        raise RuntimeError(f"{case.name}: simulate exited {rc}")
    if cache is not None:
        cache[argv] = folder


def run_case(
    case: Case, folder: Path, cache: dict[tuple[str, ...], Path] | None = None
) -> dict[str, Any]:
    """Make the case's session in ``folder``, run compare on it, return the compare JSON."""
    from inscal_fg import compare

    folder.mkdir(parents=True, exist_ok=True)
    quiet = io.StringIO()
    with contextlib.redirect_stdout(quiet):
        if case.simulate is not None:
            _simulate(case, folder, cache)
    with contextlib.chdir(folder), contextlib.redirect_stdout(quiet):
        if case.prepare is not None:
            case.prepare(folder)
        out = folder / f"{case.name}.compare.json"
        rc = compare.main([*case.sessions, *case.options, "--json", str(out), "--quiet"])
        if rc != 0:
            raise RuntimeError(f"{case.name}: compare exited {rc}")
    return json.loads(out.read_text())


# --------------------------------------------------------------------------------------------
# the summary: only the numbers to pin
# --------------------------------------------------------------------------------------------
def _num(v: Any) -> float | None:
    return None if v is None else float(v)


def _params(block: dict[str, Any]) -> dict[str, Any]:
    return {
        name: {"value": _num(p.get("value")), "sigma": _num(p.get("sigma")), "status": p["status"]}
        for name, p in block.items()
    }


def _combinations(ident: dict[str, Any]) -> list[dict[str, Any]]:
    return [
        {
            "expression": c["expression"],
            "coefficients": {k: float(v) for k, v in c["coefficients"].items()},
            "value_arcsec": _num(c.get("value_arcsec")),
            "sigma_arcsec": _num(c.get("sigma_arcsec")),
        }
        for c in ident.get("determined_combinations") or []
    ]


def _identifiability(ident: dict[str, Any] | None) -> dict[str, Any] | None:
    if not ident:
        return None
    return {
        "status": dict(ident.get("status") or {}),
        "undetermined": list(ident.get("undetermined") or []),
        "weak": list(ident.get("weak") or []),
        "determined_combinations": _combinations(ident),
    }


def _check_items(checks: dict[str, Any]) -> dict[str, Any]:
    items: dict[str, Any] = {}
    for name, item in checks.get("items", {}).items():
        entry: dict[str, Any] = {"status": item["status"]}
        if item.get("groups"):  # joint: one decision per (session, instrument) group
            entry["groups"] = [
                {
                    "session": g.get("session"),
                    "instrument": g.get("instrument"),
                    "status": g["status"],
                }
                for g in item["groups"]
            ]
        items[name] = entry
    return items


def _checks(checks: dict[str, Any]) -> dict[str, Any]:
    return {
        "all_passed": checks.get("all_passed"),
        "failed": list(checks.get("failed") or []),
        "items": _check_items(checks),
    }


FIGURES = ("rms_arcsec", "rms_all_arcsec", "rms_before_arcsec", "sky_rms_arcsec", "s0")


def _single(doc: dict[str, Any]) -> dict[str, Any]:
    methods: dict[str, Any] = {}
    for name, est in doc["estimators"].items():
        methods[name] = {
            "status": est["status"],
            "params": _params(est.get("params") or {}),
            "derived": _params(est.get("derived") or {}),
            "figures": {k: _num(est.get(k)) for k in FIGURES},
            "rejected_count": len(est.get("rejected_rows") or []),
            "rejected_rows": [int(r) for r in est.get("rejected_rows") or []],
        }
    return {
        "schema": "single",
        "rows": doc["session"]["rows"],
        "model": {"ins_model": doc["model"]["ins_model"], "params": doc["model"]["params"]},
        "methods": methods,
        "identifiability": _identifiability(doc.get("identifiability")),
        "checks": _checks(doc["checks"]),
    }


def _joint(doc: dict[str, Any]) -> dict[str, Any]:
    j = doc["joint"]
    sessions = [
        {
            "session": s["session"],
            "n_sightings": s["n_sightings"],
            "n_used": s["n_used"],
            "sky_rms_arcsec": _num(s.get("sky_rms_arcsec")),
            "rejected_count": len(s.get("rejected_rows") or []),
            "rejected_rows": [int(r) for r in s.get("rejected_rows") or []],
        }
        for s in doc["sessions"]
    ]
    return {
        "schema": "joint",
        "model": {"ins_model": doc["model"]["ins_model"], "labels": doc["model"]["labels"]},
        "methods": {
            "factor_graph": {  # the key a single run's summary reads (undetermined: held values)
                "params": _params(doc["estimators"]["factor_graph"]["params"]),
                "derived": _params(doc["estimators"]["factor_graph"].get("derived") or {}),
                "figures": {
                    k: _num(j.get(k))
                    for k in ("s0", "sky_rms_arcsec", "rms_arcsec", "rms_before_arcsec")
                },
                "n_used": j["n_used"],
            },
            **{  # the paper's filter and the EKF on each (session, instrument) group
                name: {
                    "status": est["status"],
                    "params": _params(est.get("params") or {}),
                    "derived": _params(est.get("derived") or {}),
                    "figures": {k: _num(est.get(k)) for k in FIGURES},
                }
                for name, est in doc.get("estimators", {}).items()
                if name != "factor_graph"
            },
        },
        "sessions": sessions,
        "identifiability": _identifiability(doc.get("identifiability")),
        "checks": _checks(doc["checks"]),
    }


def summarize(doc: dict[str, Any]) -> dict[str, Any]:
    """The numbers to pin from one compare JSON (single-session or joint schema)."""
    return _joint(doc) if "joint" in doc else _single(doc)


def _shown(arg: str) -> str:
    """A session argument as the record shows it: a file of the repository by its path in the
    repository (the same in every checkout)."""
    path = Path(arg)
    return path.relative_to(ROOT).as_posix() if path.is_absolute() and ROOT in path.parents else arg


def golden_case(
    case: Case, folder: Path, cache: dict[tuple[str, ...], Path] | None = None
) -> dict[str, Any]:
    """The golden record of a case: what it runs and the summary of its answer."""
    summary = summarize(run_case(case, folder, cache))
    command = ["python -m inscal_fg.compare", *map(_shown, case.sessions), *case.options]
    if case.simulate is not None:
        sim = ["python -m inscal_fg.simulate", *case.simulate, "--seed", str(SEED)]
        summary = {"simulate": " ".join(sim), **summary}
    return {"case": case.name, "what": case.what, "compare": " ".join(command), **summary}


def golden_path(name: str) -> Path:
    return GOLDEN_DIR / f"{name}.json"


def dump(record: dict[str, Any]) -> str:
    return json.dumps(record, indent=1, allow_nan=False) + "\n"


def chosen_cases(argv: list[str] | None, cases: list[Case], doc: str, width: int) -> Any:
    """The command line of a golden script: the cases named (default: all), or None after
    ``--list`` printed them (name padded to ``width``, what it runs)."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("cases", nargs="*", help="case names (default: all)")
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    args = p.parse_args(argv)
    if args.list:
        for c in cases:
            print(f"{c.name:{width}s} {c.what}")
        return None
    by_name = {c.name: c for c in cases}
    unknown = [n for n in args.cases if n not in by_name]
    if unknown:
        p.error(f"unknown case(s) {unknown}; --list shows them")
    return [by_name[n] for n in args.cases] if args.cases else cases


def main(argv: list[str] | None = None) -> int:
    import tempfile

    chosen = chosen_cases(argv, CASES, __doc__, 18)
    if chosen is None:
        return 0
    GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
    cache: dict[tuple[str, ...], Path] = {}
    with tempfile.TemporaryDirectory(prefix="golden-") as tmp:
        for case in chosen:
            record = golden_case(case, Path(tmp) / case.name, cache)
            golden_path(case.name).write_text(dump(record))
            print(f"wrote {golden_path(case.name).relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
