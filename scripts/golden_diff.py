"""Key-by-key differences between two folders of golden JSON outputs (old, new).

    python scripts/golden_diff.py OLD_DIR NEW_DIR [--show] [--allow KEY ...]

For each ``CASE.json`` of NEW_DIR: the keys added (those named by ``--allow`` counted apart, by
default the keys issue 26 added: ``sigma_model``, ``sigma_robust``, ``consider``), the keys
missing and the leaves whose value changed (floats bit for bit); ``--show`` lists them. Used to
check a regeneration of tests/golden/outputs (tests/golden/README.md) changed only what it
should. Exit 1 when any case has a difference besides the allowed added keys.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ALLOWED = ("sigma_model", "sigma_robust", "consider")


def differences(new: Any, old: Any, where: str = "") -> list[tuple[str, str, Any, Any]]:
    """(kind, place, old, new) of every difference: ``added``, ``missing``, ``changed``."""
    out: list[tuple[str, str, Any, Any]] = []
    if isinstance(old, dict) and isinstance(new, dict):
        out += [("missing", f"{where}.{k}", old[k], None) for k in old if k not in new]
        out += [("added", f"{where}.{k}", None, new[k]) for k in new if k not in old]
        for k in old:
            if k in new:
                out += differences(new[k], old[k], f"{where}.{k}")
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for i, (a, b) in enumerate(zip(new, old, strict=True)):
            out += differences(a, b, f"{where}[{i}]")
        return out
    same_nan = isinstance(old, float) and isinstance(new, float) and old != old and new != new
    if type(old) is not type(new) or (old != new and not same_nan):
        out.append(("changed", where, old, new))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path)
    p.add_argument("--show", action="store_true", help="list every difference")
    p.add_argument("--allow", nargs="*", default=list(ALLOWED), help="added keys counted apart")
    args = p.parse_args(argv)
    bad = False
    for f in sorted(args.new.glob("*.json")):
        if not (args.old / f.name).is_file():
            print(f"{f.name}: new case")
            continue
        d = differences(json.loads(f.read_text()), json.loads((args.old / f.name).read_text()))
        allowed = [x for x in d if x[0] == "added" and x[1].rsplit(".", 1)[-1] in args.allow]
        other = [x for x in d if x not in allowed]
        bad |= bool(other)
        print(f"{f.name}: {len(allowed)} allowed added keys, {len(other)} other differences")
        for kind, where, a, b in other if args.show else []:
            print(f"    {kind} {where}: {str(a)[:70]} -> {str(b)[:70]}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
