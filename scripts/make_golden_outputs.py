"""Golden outputs of today's code: the whole ``--json`` object and the whole printed table.

    python scripts/make_golden_outputs.py            # rewrite every tests/golden/outputs/CASE.*
    python scripts/make_golden_outputs.py CASE ...   # only these cases
    python scripts/make_golden_outputs.py --list     # the cases

``scripts/make_golden.py`` pins the numbers of each run (estimates, sigmas, statuses, check
decisions) to 1e-6 arcsec; this script pins everything else a restructuring of the outputs
could change (issue 22: one result builder and one table writer for single and joint runs):
every key of the JSON, in order, with its value exactly (floats by their ``repr``), and the
table on standard output byte for byte. Each case of ``make_golden.CASES`` (plus the extra
cases below) is run through ``inscal_fg.compare.main`` in this process, from the same seeds;
the outputs are written to ``tests/golden/outputs/CASE.json`` and ``CASE.txt`` after masking
what changes from run to run or machine to machine (:func:`mask_json`, :func:`mask_text`):
the run times (``time_s``, the table's ``run time:`` line), the package version, and the
absolute paths of the case's folder and of the repository. ``tests/test_golden_outputs.py``
runs the same cases and compares. Regenerate only when an output is meant to change, and say
why in the commit message (tests/golden/README.md).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import math
import re
import shutil
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUTPUT_DIR = ROOT / "tests" / "golden" / "outputs"


def load_script(stem: str) -> Any:
    """The module of ``scripts/STEM.py`` (the scripts are no package), loaded once."""
    name = f"inscal_fg_{stem}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{stem}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


mg = load_script("make_golden")
gd = load_script("golden_diff")  # the key-by-key differences of two outputs


def _two_indat(folder: Path) -> None:
    """k_and_e.dat copied twice: a joint run of two fixed-mount nights (the same sightings)."""
    for name in ("night1.dat", "night2.dat"):
        shutil.copyfile(mg.INDAT, folder / name)


def _indat_as_csv(folder: Path) -> None:
    """k_and_e.dat's sightings as a CSV without INS columns (a fixed mount read from a CSV:
    attitude zero, real times), t_s 10 s apart."""
    from inscal_fg.tpoint import read_indat

    s = read_indat(mg.INDAT, azimuth_zero="south")
    rows = ["t_s,theo_az_deg,theo_el_deg,ref_az_deg,ref_el_deg"]
    for i in range(s.n):
        cells = (10.0 * i, *(math.degrees(float(a[i])) for a in (s.theo_az, s.theo_el)))
        cells += tuple(math.degrees(float(a[i])) for a in (s.ref_az, s.ref_el))
        rows.append(",".join(repr(float(c)) for c in cells))
    (folder / "fixed.csv").write_text("\n".join(rows) + "\n")


EXTRA: list[Any] = [
    mg.Case(
        "indat-two-nights",
        "tests/data/k_and_e.dat as two nights (a joint fixed-mount run)",
        None,
        ["night1.dat", "night2.dat"],
        ["--azimuth-zero", "south"],
        prepare=_two_indat,
    ),
    mg.Case(
        "two-nights-random-walk",
        "preset two-nights with --random-walk dheading=0.1 (a joint random walk)",
        mg._sim("two-nights", 300),
        ["two-nights-1.csv", "two-nights-2.csv"],
        ["--random-walk", "dheading=0.1"],
    ),
    mg.Case(
        "fixed-csv",
        "k_and_e.dat's sightings as a CSV without INS columns (a fixed mount from a CSV)",
        None,
        ["fixed.csv"],
        prepare=_indat_as_csv,
    ),
    mg.Case(
        "paper-fg-only",
        "preset paper with --methods factor_graph,ekf and a prior (the table's prior line)",
        mg._sim("paper", 400, *mg.SHORT),
        ["paper.csv"],
        ["--methods", "factor_graph,ekf", "--prior", "tilt_stbd=0+-30"],
    ),
]
CASES = [*mg.CASES, *EXTRA]
CASE_BY_NAME = {c.name: c for c in CASES}


def run_case(case: Any, folder: Path, cache: dict | None = None) -> tuple[dict[str, Any], str]:
    """Make the case's session in ``folder``, run compare on it (the table not quieted);
    return its JSON object and the text it printed on standard output."""
    from inscal_fg import compare

    folder.mkdir(parents=True, exist_ok=True)
    quiet = io.StringIO()
    with contextlib.redirect_stdout(quiet):
        if case.simulate is not None:
            mg._simulate(case, folder, cache)
    table = io.StringIO()
    with contextlib.chdir(folder), contextlib.redirect_stdout(table):
        if case.prepare is not None:
            with contextlib.redirect_stdout(quiet):
                case.prepare(folder)
        out = folder / f"{case.name}.compare.json"
        rc = compare.main([*case.sessions, *case.options, "--json", str(out)])
        if rc != 0:
            raise RuntimeError(f"{case.name}: compare exited {rc}")
    return json.loads(out.read_text()), table.getvalue()


VOLATILE_KEYS = ("time_s",)
"""Keys whose values are wall-clock times, masked wherever they are."""


def _mask(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: ("<time>" if k in VOLATILE_KEYS else _mask(x)) for k, x in v.items()}
    if isinstance(v, list):
        return [_mask(x) for x in v]
    return v


def _paths(text: str, folder: Path) -> str:
    return text.replace(str(folder), "<DIR>").replace(str(ROOT), "<ROOT>")


def mask_json(obj: dict[str, Any], folder: Path) -> str:
    """The JSON as text (key order kept, floats by repr) with the volatile parts masked."""
    obj = _mask(obj)
    if "inscal_fg_version" in obj:
        obj["inscal_fg_version"] = "<version>"
    return _paths(json.dumps(obj, indent=1, allow_nan=True), folder) + "\n"


RUN_TIME = re.compile(r"\d+\.\d\d s")


def mask_text(text: str, folder: Path) -> str:
    """The table with the ``run time:`` line's seconds and the paths masked."""
    lines = [
        RUN_TIME.sub("<t> s", ln) if ln.startswith("run time: ") else ln for ln in text.split("\n")
    ]
    return _paths("\n".join(lines), folder)


def outputs(case: Any, folder: Path, cache: dict | None = None) -> tuple[str, str]:
    """The case's masked JSON text and masked table text."""
    obj, table = run_case(case, folder, cache)
    return mask_json(obj, folder), mask_text(table, folder)


def paths_of(name: str) -> tuple[Path, Path]:
    return OUTPUT_DIR / f"{name}.json", OUTPUT_DIR / f"{name}.txt"


def main(argv: list[str] | None = None) -> int:
    import tempfile

    chosen = mg.chosen_cases(argv, CASES, __doc__, 24)
    if chosen is None:
        return 0
    OUTPUT_DIR.mkdir(parents=True, exist_ok=True)
    cache: dict = {}
    with tempfile.TemporaryDirectory(prefix="golden-out-") as tmp:
        for case in chosen:
            js, txt = outputs(case, Path(tmp) / case.name, cache)
            pj, pt = paths_of(case.name)
            pj.write_text(js)
            pt.write_text(txt)
            print(f"wrote {pj.relative_to(ROOT)} and {pt.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
