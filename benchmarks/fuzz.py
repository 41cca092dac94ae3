"""Fuzzing every entry point with hostile inputs and options (issue 16).

Each case is drawn from a seeded generator (case ``i`` of seed ``s`` is always the same case):
an entry point (``compare``, ``apply``, ``plan``, ``simulate``, ``drift``, the ``inscal-fg``
dispatcher), input files made by mutating a valid session CSV, TPOINT file, calibration file,
track log or plan file (hostile cells: empty, NaN, inf, 1e308, 1e-300, other scripts' digits,
``1_0``, quotes, line breaks, a BOM, dropped or doubled columns and rows, shuffled times), and
options drawn from the command's own argparse parser (so every option, also ones added later,
is exercised) with hostile values and output paths (new files, the input itself, a folder, a
missing folder, ``/dev/null``, ``/dev/full``).

A share of the cases (:data:`JOINT_SHARE`, by their own stream, so that every other case is
drawn as before) are joint runs: one or two nights of two instruments
(``simulate_ship("two-nights"|"two-instruments")``, small n) written as session CSVs and mutated
(hostile instrument names: empty, 41 characters, other scripts, ``@``, ``#``, spaces; an
instrument of one row; the column dropped; two rows of one instrument at one time), beside a
TPOINT run or twice, with qualified names (``c@T9``, ``eps_n#0``, ``eps_n#99``, ``c@T1#2``) in
``--params``/``--prior``/``--random-walk``/``--per-session``/``--shared``, ``--truth`` per session,
``--prior-from``/``--previous`` of a mutated joint calibration, ``--prior-instrument``,
``--prior-session``, ``--ins-model auto``, ``--random-walk auto`` and the joint outputs; ``apply``
of a mutated joint calibration with ``--session``/``--instrument``; ``history`` over joint and
single calibrations. ``--family classic`` runs only the earlier kinds (the earlier runs' cases,
byte for byte), ``--family joint`` only the joint ones.

Every case runs the real ``main(argv)`` in-process (stdout/stderr captured) and is checked:

- exit code in {0, 2, 3, 4} (1 = an internal error, anything else a crash);
- no traceback; at most one stderr line that is not a ``warning:`` (and exactly one ``error:``
  line on exit 2 and 3);
- no temporary file left in the case's folder;
- every input byte-identical afterwards, and ``/dev/null`` still a device;
- outputs complete or absent: on exit 0/4 every requested file output exists and parses
  (JSON loads, CSV reads); on exit 2/3 no requested output appeared or changed.

Command line (the benchmark; writes benchmarks/results/fuzz.md and fuzz.csv)::

    python -m benchmarks.fuzz --cases 20000 --seed 1
    python -m benchmarks.fuzz --cases 20000 --seed 21 --family joint --budget-s 570 \
        --name fuzz_joint   # the joint kinds (writes fuzz_joint.md)
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import hashlib
import io
import json
import os
import shutil
import stat
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
K_AND_E = ROOT / "tests" / "data" / "k_and_e.dat"
ALLOWED_CODES = (0, 2, 3, 4)
COMMANDS = (
    "compare",
    "compare",
    "compare",
    "apply",
    "plan",
    "simulate",
    "drift",
    "history",
    "cli",
)

NUMBERS = [
    "0", "-0", "1", "-1", "3", "60", "0.05", "1e-3", "1e-300", "5e-324", "1e300", "1e308",
    "-1e308", "inf", "-inf", "nan", "1e9", "abc", "", " ", "١٢", "１２", "1_0", "0x10", "+-",
    "2300-01-01", "-2021",
]  # fmt: skip
SANE = ["1", "3", "60", "0.05", "10", "0.5", "2"]
"""Ordinary values, drawn 40 % of the time so that many cases run to the end and write."""
CELLS = NUMBERS + [
    '"',
    "a,b",
    "x\ny",
    "\x00",
    "#",
    "None",
    "NaT",
    "1e",
    "--",
    "9" * 400,
]
PARAMS = [
    "droll", "dpitch", "dheading", "eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c",
    "b", "g", "h", "tf", "tx", "I", "bogus", "",
]  # fmt: skip


@dataclass
class Case:
    index: int
    command: str
    argv: list[str]
    inputs: list[str] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)
    kinds: dict[str, str] = field(default_factory=dict)


@dataclass
class Outcome:
    index: int
    command: str
    code: int | None
    seconds: float
    defects: list[str]
    stderr: str
    argv: list[str]


# --------------------------------------------------------------------------------------------
# Valid starting points
# --------------------------------------------------------------------------------------------
def base_session(rng: np.random.Generator, n: int) -> pd.DataFrame:
    """A small consistent session with reference directions (no ERFA): a level ship, readings
    equal to the reference plus noise, over <= 20 s."""
    from inscal_fg import frames

    az = rng.uniform(0, 2 * np.pi, n)
    el = np.radians(rng.uniform(15, 75, n))
    roll = np.radians(rng.normal(0, 3, n))
    pitch = np.radians(rng.normal(0, 2, n))
    head = rng.uniform(0, 2 * np.pi, n)
    x = np.zeros(len(frames.DEFAULT_PARAMS["euler"]))
    model = frames.Model("euler", frames.DEFAULT_PARAMS["euler"])
    r_az, r_el, _ = frames.predict_reading(az, el, roll, pitch, head, x, model)
    noise = np.radians(3 / 3600) * rng.normal(size=(2, n))
    df = pd.DataFrame(
        {
            "t_s": np.sort(rng.uniform(0, 20, n)).round(3) + np.arange(n) * 1e-3,
            "theo_az_deg": np.degrees(r_az + noise[0]) % 360,
            "theo_el_deg": np.degrees(r_el + noise[1]),
            "ins_roll_deg": np.degrees(roll),
            "ins_pitch_deg": np.degrees(pitch),
            "ins_heading_deg": np.degrees(head),
            "ref_az_deg": np.degrees(az),
            "ref_el_deg": np.degrees(el),
        }
    )
    if rng.random() < 0.3:
        df["sigma_az_arcsec"] = 3.0
        df["sigma_el_arcsec"] = 3.0
    if rng.random() < 0.2:
        df["pass_id"] = (np.arange(n) // max(1, n // 3)).astype(str)
    return df


def mutate_table(rng: np.random.Generator, df: pd.DataFrame) -> str:
    """CSV text of ``df`` with a few hostile mutations."""
    df = df.astype(object).copy()
    for _ in range(int(rng.integers(0, 4)) if rng.random() < 0.7 else 0):
        kind = rng.integers(0, 8)
        if kind <= 2 and len(df):  # a hostile cell
            i = int(rng.integers(0, len(df)))
            df.iat[i, int(rng.integers(0, df.shape[1]))] = CELLS[int(rng.integers(len(CELLS)))]
        elif kind == 3 and df.shape[1] > 1:  # drop a column
            df = df.drop(columns=df.columns[int(rng.integers(0, df.shape[1]))])
        elif kind == 4 and len(df):  # double a row
            i = int(rng.integers(0, len(df)))
            df = pd.concat([df.iloc[: i + 1], df.iloc[i:]], ignore_index=True)
        elif kind == 5:  # reverse the time
            df = df.iloc[::-1].reset_index(drop=True)
        elif kind == 6:  # a column scaled (radians for degrees, a unit mistake)
            c = df.columns[int(rng.integers(0, df.shape[1]))]
            with contextlib.suppress(TypeError, ValueError, OverflowError):
                df[c] = (pd.to_numeric(df[c]) * float(rng.choice([1e-2, 1e3, -1]))).astype(object)
        else:  # rename a column
            cols = list(df.columns)
            cols[int(rng.integers(0, len(cols)))] = str(rng.choice(["", "utc", "t_s", "x y"]))
            df.columns = cols
    text = df.to_csv(index=False)
    r = rng.random()
    if r < 0.05:
        text = "\ufeff" + text
    elif r < 0.1:
        text = text.replace(",", ";")
    elif r < 0.13:
        text = text[: int(rng.integers(0, len(text) + 1))]
    return text


def mutate_tpoint(rng: np.random.Generator) -> str:
    lines = K_AND_E.read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(": ALTAZ"))
    head, obs = (
        lines[: start + 2],
        lines[start + 2 : start + 2 + int(rng.integers(1, 40))],
    )
    for _ in range(int(rng.integers(0, 4))):
        kind = rng.integers(0, 6)
        if kind == 0 and obs:  # a token replaced
            i = int(rng.integers(0, len(obs)))
            toks = obs[i].split()
            toks[int(rng.integers(0, len(toks)))] = NUMBERS[int(rng.integers(len(NUMBERS)))]
            obs[i] = " ".join(toks)
        elif kind == 1:  # a site-line field replaced
            toks = head[-1].split()
            toks[int(rng.integers(0, len(toks)))] = NUMBERS[int(rng.integers(len(NUMBERS)))]
            head[-1] = " ".join(toks)
        elif kind == 2 and obs:  # identical observations
            obs = [obs[0]] * int(rng.integers(1, 8))
        elif kind == 3 and obs:  # a sidereal time appended
            i = int(rng.integers(0, len(obs)))
            obs[i] += " " + " ".join(str(int(v)) for v in rng.integers(-2, 70, 3))
        elif kind == 4 and obs:  # elevation 0 or 90
            i = int(rng.integers(0, len(obs)))
            toks = obs[i].split()
            if len(toks) >= 4:
                toks[1] = toks[3] = str(rng.choice(["0", "90", "-90", "0.0"]))
                obs[i] = " ".join(toks)
        else:
            obs.append(str(rng.choice(["END", ";masked 1 2 3 4", ": EQUAT", "garbage"])))
    return "\n".join(head + obs) + "\n"


def calibration_text(rng: np.random.Generator) -> str:
    from inscal_fg.apply import calibration_dict
    from inscal_fg.frames import ARCSEC, DEFAULT_PARAMS, Model
    from inscal_fg.results import Estimate

    model = Model("euler", DEFAULT_PARAMS["euler"])
    A = rng.normal(size=(model.k, model.k))
    cov = (A @ A.T + model.k * np.eye(model.k)) * ARCSEC**2
    x = rng.normal(0, 20, model.k) * ARCSEC
    est = Estimate(method="factor_graph", model=model, x=x, cov=cov, rms_arcsec=1.0, s0=1.0)
    cal = calibration_dict(est, None, 10)
    # a fixed stamp: a case's inputs are a function of its seed alone (the writer stamps the
    # wall clock, so two cases drawn a second apart differed: test_fuzz's mixed-vs-classic test)
    cal["created_utc"] = "2026-01-01T00:00:00Z"
    for _ in range(int(rng.integers(0, 3))):
        kind = rng.integers(0, 6)
        hostile = [None, float("inf"), float("nan"), -1.0, 1e12, "x", [1, 2], {}, True]
        v = hostile[int(rng.integers(len(hostile)))]
        with contextlib.suppress(KeyError, TypeError, IndexError, AttributeError):
            _edit_calibration(rng, cal, model, kind, v)
    text = json.dumps(cal)
    return text if rng.random() > 0.05 else text[: int(rng.integers(0, len(text)))]


def _edit_calibration(rng, cal, model, kind, v) -> None:
    """One hostile edit of a calibration object (kind 0-5, value v)."""
    if kind == 0:
        cal["fixed"] = v
    elif kind == 1:
        cal["params"][str(rng.choice(model.params))]["value"] = v
    elif kind == 2:
        i, j = (int(t) for t in rng.integers(0, model.k, 2))
        cal["covariance_arcsec2"][i][j] = v
    elif kind == 3:
        cal["covariance_arcsec2"] = [[-c for c in r] for r in cal["covariance_arcsec2"]]
    elif kind == 4:
        cal[str(rng.choice(["format", "version", "ins_model", "params_order"]))] = v
    else:
        cal.pop(str(rng.choice(list(cal))), None)


# --------------------------------------------------------------------------------------------
# Options from the parsers
# --------------------------------------------------------------------------------------------
def parser_of(command: str) -> argparse.ArgumentParser:
    """The argparse parser a command's ``main`` builds (caught at the guard)."""
    import importlib

    from inscal_fg import guard

    seen: list[argparse.ArgumentParser] = []
    real = guard.run

    def catch(parser, body, argv=None):
        seen.append(parser)
        return 0

    module = importlib.import_module(f"inscal_fg.{command}")
    own = getattr(module, "run", None) is real  # `from .guard import run` at its top
    guard.run = catch
    if own:
        module.run = catch
    try:
        module.main([])
    finally:
        guard.run = real
        if own:
            module.run = real
    return seen[0]


_PATH_WORDS = (
    "json",
    "csv",
    "out",
    "dir",
    "png",
    "file",
    "cal",
    "html",
    "truth",
    "series",
)


def _is_path(action: argparse.Action) -> bool:
    text = f"{action.dest} {action.metavar or ''}".lower()
    return any(w in text for w in _PATH_WORDS) or action.dest in (
        "plot", "report", "previous", "prior_from", "save_calibration", "residuals",
    )  # fmt: skip


def option_value(rng: np.random.Generator, action: argparse.Action, case_dir: Path, inputs) -> str:
    dest = action.dest
    if action.choices:
        return str(rng.choice(list(action.choices) + ["bogus"]))
    if _is_path(action):
        options = [
            str(case_dir / f"out_{dest}{rng.choice(['.json', '.csv', '.png', '.html', ''])}"),
            str(case_dir / "missing" / "x.json"),
            str(case_dir),
            "/dev/null",
            "/dev/full",
            "",
        ] + list(inputs)
        return str(options[int(rng.integers(len(options)))])
    if dest in ("prior",):
        return f"{rng.choice(PARAMS)}={rng.choice(NUMBERS)}+-{rng.choice(NUMBERS)}"
    if dest in ("random_walk", "param", "drift", "fixed", "prior_inflate"):
        return f"{rng.choice(PARAMS)}={rng.choice(NUMBERS)}"
    if dest == "set":
        from inscal_fg.simulate import Scenario

        names = [f.name for f in Scenario.__dataclass_fields__.values()] + ["bogus"]
        return f"{rng.choice(names)}={rng.choice(NUMBERS)}"
    if dest in ("params",):
        return ",".join(rng.choice(PARAMS, size=int(rng.integers(1, 6))))
    if dest == "methods":
        return ",".join(rng.choice(["factor_graph", "kalman_paper", "ekf", "x"], size=2))
    if dest == "scenario":
        return str(rng.choice(["cruise", "paper", "paper-heading", "degenerate", "nope"]))
    if "headings" in dest or "amp" in dest or dest == "directions":
        return ",".join(rng.choice(NUMBERS, size=int(rng.integers(1, 4))))
    if dest in ("n",):
        return str(rng.choice(["0", "-1", "1", "5", "40", "1e9", "abc"]))
    return str(rng.choice(SANE if rng.random() < 0.4 else NUMBERS))


def draw_options(rng, parser, case_dir: Path, inputs, max_options: int = 4) -> list[str]:
    actions = [a for a in parser._actions if a.option_strings and a.dest not in ("help",)]
    argv: list[str] = []
    for _ in range(int(rng.integers(0, max_options + 1))):
        a = actions[int(rng.integers(len(actions)))]
        flag = a.option_strings[-1]
        if a.nargs == 0:
            argv.append(flag)
        else:
            argv += [flag, option_value(rng, a, case_dir, inputs)]
    return argv


# --------------------------------------------------------------------------------------------
# Joint runs (several sessions, the instrument column, qualified names, joint calibrations)
# --------------------------------------------------------------------------------------------
JOINT_COMMANDS = ("compare+joint", "compare+joint", "compare+joint", "apply+joint", "history+joint")
"""The joint case kinds (``module+joint``): drawn, in the default ``mixed`` family, for the share
:data:`JOINT_SHARE` of the cases chosen by a separate stream ``[seed, index, 14]``; every other
case is drawn exactly as before the joint kinds were added (``--family classic`` draws only those:
the old seeds' cases byte for byte)."""
JOINT_SHARE = 0.3
HOSTILE_INSTRUMENTS = [
    "", "A" * 41, "A" * 40, "Τ1", "T@1", "T#1", "T 1", " T1", "T1 ", "t1", "nan", "1", "T1;T2",
    "é", "-", ".", "T2",
]  # fmt: skip
QUALIFIERS = [
    "", "", "@T1", "@T2", "@T9", "#0", "#1", "#2", "#99", "@T1#2", "@T1#1", "@", "#", "@T1@T2",
    "#-1", "#1.5", "@ T1", "#x", "@T1#99",
]  # fmt: skip
_JOINT_CAL: dict[str, str] = {}


def joint_sessions(rng: np.random.Generator) -> list[pd.DataFrame]:
    """One or two nights of two instruments (simulate_ship, small n), without truth."""
    from inscal_fg.simulate import simulate_ship

    preset = str(rng.choice(["two-nights", "two-instruments"]))
    ship = simulate_ship(preset, int(rng.integers(1, 10**6)), n=int(rng.integers(3, 16)))
    return [df for df, _ in ship], [truth for _, truth in ship]


def joint_calibration_text(rng: np.random.Generator, tmp: Path) -> str:
    """A joint calibration (a two-night, two-instrument run, made once per process), mutated."""
    if "two-nights" not in _JOINT_CAL:
        from inscal_fg.simulate import simulate_ship

        from inscal_fg import compare

        d = Path(tempfile.mkdtemp(prefix="jcal-", dir=tmp))
        names = []
        for k, (df, _) in enumerate(simulate_ship("two-nights", 5, n=12)):
            df.to_csv(d / f"n{k + 1}.csv", index=False)
            names.append(str(d / f"n{k + 1}.csv"))
        for key, extra in (("two-nights", []), ("per-session", ["--per-session", "c,tilt_bow"])):
            with (
                contextlib.redirect_stdout(io.StringIO()),
                contextlib.redirect_stderr(io.StringIO()),
            ):
                out = ["--save-calibration", str(d / f"{key}.json")]
                compare.main(names + ["--methods", "factor_graph", "--quiet"] + out + extra)
            _JOINT_CAL[key] = (d / f"{key}.json").read_text()
        shutil.rmtree(d, ignore_errors=True)
    cal = json.loads(_JOINT_CAL[str(rng.choice(["two-nights", "per-session"]))])
    hostile = [None, float("inf"), float("nan"), -1.0, 1e12, "x", [1, 2], {}, True, 0, "T9", ""]
    for _ in range(int(rng.integers(1, 4)) if rng.random() < 0.5 else 0):
        kind = int(rng.integers(0, 5))
        # a copy: the same [1, 2] inserted twice, once inside itself, made the object circular
        # and crashed json.dumps (the harness, seed 53 of the joint kinds)
        v = copy.deepcopy(hostile[int(rng.integers(len(hostile)))])
        if kind == 0:  # any leaf or branch replaced
            path = _json_path(rng, cal)
            if path:
                _json_at(cal, path[:-1])[path[-1]] = v
        elif kind == 1:  # any key dropped
            path = _json_path(rng, cal)
            if path and isinstance(_json_at(cal, path[:-1]), dict):
                del _json_at(cal, path[:-1])[path[-1]]
        elif kind == 2 and isinstance(cal.get("params"), dict) and cal["params"]:
            labels = list(cal["params"])  # a label renamed (an unknown instrument or session)
            if labels:
                old = str(rng.choice(labels))
                new = old.split("@")[0].split("#")[0] + str(rng.choice(QUALIFIERS))
                cal["params"][new] = cal["params"].pop(old)
        elif kind == 3 and isinstance(cal.get("sessions"), list) and cal["sessions"]:
            s = cal["sessions"]
            cal["sessions"] = s[:1] if rng.random() < 0.5 else s + s[-1:]
        else:  # an instrument renamed in a session's list
            with contextlib.suppress(KeyError, TypeError, IndexError, AttributeError):
                cal["sessions"][0]["instruments"][0] = str(rng.choice(HOSTILE_INSTRUMENTS))
    text = json.dumps(cal, allow_nan=True)
    return text if rng.random() > 0.05 else text[: int(rng.integers(0, len(text)))]


def _json_path(rng, obj) -> list:
    path: list = []
    while isinstance(obj, (dict, list)) and obj and (not path or rng.random() < 0.75):
        key = str(rng.choice(list(obj))) if isinstance(obj, dict) else int(rng.integers(len(obj)))
        path.append(key)
        obj = obj[key]
    return path


def _json_at(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def mutate_instruments(rng: np.random.Generator, df: pd.DataFrame) -> pd.DataFrame:
    """Hostile instrument names and layouts: a renamed instrument (all rows or one), an
    instrument of one row, the column dropped, two rows of one instrument at one time."""
    df = df.copy()
    for _ in range(int(rng.integers(0, 3)) if rng.random() < 0.5 else 0):
        kind = int(rng.integers(0, 5))
        if "instrument" not in df or not len(df):
            break
        df["instrument"] = df["instrument"].astype(object)
        name = str(rng.choice(HOSTILE_INSTRUMENTS))
        if kind == 0:  # one instrument renamed
            df.loc[df["instrument"] == str(rng.choice(["T1", "T2"])), "instrument"] = name
        elif kind == 1:  # one row's instrument renamed
            df.iat[int(rng.integers(len(df))), df.columns.get_loc("instrument")] = name
        elif kind == 2:  # an instrument with one row
            t2 = np.flatnonzero(df["instrument"].to_numpy() == "T2")
            df = df.drop(index=df.index[t2[1:]]).reset_index(drop=True)
        elif kind == 3:
            df = df.drop(columns="instrument")
        else:  # one instrument's two rows at one time
            t1 = np.flatnonzero(df["instrument"].to_numpy() == "T1")
            if len(t1) > 1 and "t_s" in df:
                df.iat[t1[1], df.columns.get_loc("t_s")] = df.iat[t1[0], df.columns.get_loc("t_s")]
    if rng.random() < 0.3:
        df = df.drop(columns=[c for c in ("utc",) if c in df])
    return df


def joint_name(rng: np.random.Generator) -> str:
    return str(rng.choice(PARAMS)) + str(rng.choice(QUALIFIERS))


def joint_option_value(rng, action, case_dir: Path, inputs, cals) -> str:
    """Values for the joint run's options: qualified names, instruments, sessions, files."""
    dest = action.dest
    if dest == "params":
        return ",".join(joint_name(rng) for _ in range(int(rng.integers(1, 7))))
    if dest == "prior":
        return f"{joint_name(rng)}={rng.choice(SANE + NUMBERS[:6])}+-{rng.choice(SANE)}"
    if dest == "random_walk":
        if rng.random() < 0.3:
            return "auto"
        return f"{joint_name(rng)}={rng.choice(['0.05', '1', '0', '-1', 'nan'])}"
    if dest in ("per_session", "shared"):
        return ",".join(joint_name(rng) for _ in range(int(rng.integers(1, 4))))
    if dest == "prior_instrument":
        return str(rng.choice(["T1", "T2", "T9"] + HOSTILE_INSTRUMENTS))
    if dest == "prior_session":
        return str(rng.choice(["1", "2", "0", "99", "none", "-1", "x", ""]))
    if dest in ("prior_from", "previous") and cals and rng.random() < 0.7:
        return str(rng.choice(cals))
    if dest == "truth" and rng.random() < 0.3:
        return str(case_dir / "truth1.json")
    outs = {"save_calibration": ".json", "json": ".json", "residuals": ".csv", "report": ".html",
            "tpoint_model": ".mod", "plot": ".png"}  # fmt: skip
    if dest in outs and rng.random() < 0.7:
        return str(case_dir / f"out_{dest}{outs[dest]}")
    if dest == "methods":
        return str(rng.choice(["factor_graph", "factor_graph,kalman_paper", "ekf"]))
    return option_value(rng, action, case_dir, inputs)


def make_joint_case(rng: np.random.Generator, index: int, case_dir: Path) -> Case:

    command = JOINT_COMMANDS[int(rng.integers(len(JOINT_COMMANDS)))]
    module = command.split("+")[0]
    case = Case(index, command, [])
    sessions, truths = joint_sessions(rng)
    cals = []
    for j in range(int(rng.integers(0, 3)) if module == "compare" else 1):
        cal = case_dir / f"jcal{j}.json"
        cal.write_text(joint_calibration_text(rng, case_dir.parent))
        cals.append(str(cal))
    if module == "compare":
        paths = []
        for k, df in enumerate(sessions):
            p = case_dir / f"night{k + 1}.csv"
            df = mutate_instruments(rng, df)
            if rng.random() < 0.3:
                p.write_text(mutate_table(rng, df))
            else:
                df.to_csv(p, index=False)
            paths.append(str(p))
        r = rng.random()
        if r < 0.15:  # a TPOINT run beside a session with an instrument column
            tp = case_dir / "run.dat"
            tp.write_text(mutate_tpoint(rng))
            paths.insert(int(rng.integers(0, len(paths) + 1)), str(tp))
        elif r < 0.2:  # one session twice
            paths.append(paths[0])
        elif r < 0.35 and len(paths) > 1:  # one night alone (a single session, instrument column)
            paths = paths[1:]
        truth_opts = []
        if rng.random() < 0.4:
            for k, truth in enumerate(truths):
                text = json.dumps(truth, default=str)
                if rng.random() < 0.3:
                    text = text.replace("@T1", str(rng.choice(["@T9", "#1", "@", ""])))
                (case_dir / f"truth{k + 1}.json").write_text(text)
                truth_opts += ["--truth", str(case_dir / f"truth{k + 1}.json")]
            cals.append(str(case_dir / "truth1.json"))  # also a hostile --prior-from/--previous
            if rng.random() < 0.2:
                truth_opts = []
        case.inputs = sorted(set(paths + cals))
        parser = parser_of("compare")
        joint_dests = (
            "params", "prior", "random_walk", "per_session", "shared", "prior_instrument",
            "prior_session", "prior_from", "previous", "truth", "ins_model", "save_calibration",
            "residuals", "report", "tpoint_model", "json", "methods", "plot",
        )  # fmt: skip
        actions = [a for a in parser._actions if a.option_strings and a.dest != "help"]
        favoured = [a for a in actions if a.dest in joint_dests]
        opts: list[str] = []
        for _ in range(int(rng.integers(1, 5))):
            pool = favoured if rng.random() < 0.85 else actions
            a = pool[int(rng.integers(len(pool)))]
            if a.dest == "plot" and rng.random() < 0.7:
                continue  # figures are slow: 30 % of the draws that reach --plot
            if a.nargs == 0:
                opts.append(a.option_strings[-1])
            else:
                opts += [
                    a.option_strings[-1],
                    joint_option_value(rng, a, case_dir, case.inputs, cals),
                ]
        if "--methods" not in opts and rng.random() < 0.8:
            opts += ["--methods", "factor_graph"]
        case.argv = paths + opts + truth_opts
        read = {"--prior-from", "--previous", "--truth"}  # inputs: what the run reads
        given = [v for w, v in zip(case.argv, case.argv[1:], strict=False) if w in read]
        case.inputs = sorted(set(paths) | {p for p in case.inputs if p in given})
    elif module == "apply":
        df = sessions[-1]
        cols = ["theo_az_deg", "theo_el_deg", "ins_roll_deg", "ins_pitch_deg", "ins_heading_deg"]
        if rng.random() < 0.7:
            cols = ["instrument"] + cols
        if rng.random() < 0.5:
            cols = ["t_s"] + cols
        track = case_dir / "track.csv"
        df = mutate_instruments(rng, df[cols])
        track.write_text(mutate_table(rng, df) if rng.random() < 0.3 else df.to_csv(index=False))
        case.inputs = cals + [str(track)]
        opts = ["--out", str(case_dir / "corrected.csv")]
        if rng.random() < 0.6:
            sessions_ = ["1", "2"] * 3 + ["0", "3", "99", "-1", "x", ""]
            opts += ["--session", str(rng.choice(sessions_))]
        if rng.random() < 0.5:
            names = ["T1", "T2"] * 6 + ["T9"] + HOSTILE_INSTRUMENTS
            opts += ["--instrument", str(rng.choice(names))]
        opts += draw_options(rng, parser_of("apply"), case_dir, case.inputs, 1)
        case.argv = [cals[0], str(track)] + opts
    else:  # history over joint (and single) calibrations
        for j in range(int(rng.integers(1, 4))):
            cal = case_dir / f"cal{j}.json"
            cal.write_text(calibration_text(rng) if rng.random() < 0.5 else
                           joint_calibration_text(rng, case_dir.parent))  # fmt: skip
            cals.append(str(cal))
        case.inputs = cals
        opts = draw_options(rng, parser_of("history"), case_dir, case.inputs, 3)
        case.argv = list(cals) + opts
    case.outputs = _requested_outputs(case, case_dir)
    return case


# --------------------------------------------------------------------------------------------
# One case
# --------------------------------------------------------------------------------------------
FAMILIES = ("mixed", "classic", "joint")


def make_case(seed: int, index: int, case_dir: Path, family: str = "mixed") -> Case:
    """Case ``index`` of ``seed`` in ``family``: its files written into ``case_dir``. ``classic``
    draws only the single-session kinds (the cases of the runs before the joint kinds, byte for
    byte), ``joint`` only the joint kinds, ``mixed`` a joint case for :data:`JOINT_SHARE` of the
    indices (chosen by their own stream) and the classic case otherwise."""
    pick = np.random.default_rng([seed, index, 14]).random() < JOINT_SHARE
    if family == "joint" or (family == "mixed" and pick):
        return make_joint_case(np.random.default_rng([seed, index, 15]), index, case_dir)
    rng = np.random.default_rng([seed, index])
    command = COMMANDS[int(rng.integers(len(COMMANDS)))]
    case = Case(index, command, [])
    if command in ("compare", "drift"):
        if command == "compare" and rng.random() < 0.25:
            path = case_dir / "run.dat"
            path.write_text(mutate_tpoint(rng))
        else:
            path = case_dir / "session.csv"
            path.write_text(mutate_table(rng, base_session(rng, int(rng.integers(3, 40)))))
        case.inputs = [str(path)]
        parser = parser_of(command)
        opts = draw_options(rng, parser, case_dir, case.inputs)
        if command == "compare" and rng.random() < 0.6:
            opts += ["--methods", "factor_graph"]
        if command == "compare" and "--plot" not in opts and rng.random() < 0.9:
            opts = [o for o in opts if o != "--plot"]
        if command == "drift" and "--random-walk" not in opts:
            opts += ["--random-walk", f"g={rng.choice(['0.05', '1', '0'])}"]
        case.argv = [str(path)] + opts
    elif command == "apply":
        cal = case_dir / "cal.json"
        cal.write_text(calibration_text(rng))
        track = case_dir / "track.csv"
        cols = [
            "theo_az_deg",
            "theo_el_deg",
            "ins_roll_deg",
            "ins_pitch_deg",
            "ins_heading_deg",
        ]
        track.write_text(mutate_table(rng, base_session(rng, int(rng.integers(1, 30)))[cols]))
        case.inputs = [str(cal), str(track)]
        out = case_dir / "corrected.csv"
        opts = draw_options(rng, parser_of("apply"), case_dir, case.inputs, 2)
        if "--out" not in opts:
            opts += ["--out", str(out)]
        case.argv = [str(cal), str(track)] + opts
    elif command == "history":
        for j in range(int(rng.integers(1, 4))):
            cal = case_dir / f"cal{j}.json"
            cal.write_text(calibration_text(rng))
            case.inputs.append(str(cal))
        opts = draw_options(rng, parser_of("history"), case_dir, case.inputs, 3)
        case.argv = list(case.inputs) + opts
    elif command in ("plan", "simulate"):
        opts = ["--n", str(rng.choice(["20", "50", "200"]))]
        if command == "simulate":
            opts += ["--out", str(case_dir / "sim.csv")]
        if command == "plan" and rng.random() < 0.3:
            f = case_dir / "plan.json"
            doc = {"scenario": str(rng.choice(["cruise", "paper", "x"])), "n": 40}
            if rng.random() < 0.5:
                doc[str(rng.choice(["rate_hz", "slew_s", "priors", "params", "lat_deg"]))] = (
                    rng.choice(NUMBERS).item()
                )
            f.write_text(json.dumps(doc))
            case.inputs = [str(f)]
            opts += ["--file", str(f)]
        opts += draw_options(rng, parser_of(command), case_dir, case.inputs, 4)
        case.argv = opts
    else:  # the dispatcher
        sub = str(rng.choice(["compare", "plan", "apply", "bogus", "--version", "-h", ""]))
        case.argv = [sub] + (["--n", "20"] if sub == "plan" else [])
        case.argv += [str(rng.choice(NUMBERS))] if rng.random() < 0.3 else []
    case.outputs = _requested_outputs(case, case_dir)
    return case


def _requested_outputs(case: Case, case_dir: Path) -> list[str]:
    """The file outputs the command line asks for (the last value of a repeated option)."""
    last: dict[str, str] = {}
    for i, word in enumerate(case.argv[:-1]):
        if word.startswith("--"):
            last[word] = case.argv[i + 1]
    skip = (
        "--file",
        "--truth",
        "--previous",
        "--prior-from",
        "--model",
        "--tpoint-model",
    )
    case.kinds = {
        v: {"--json": "json", "--residuals": "csv", "--series": "csv", "--out": "csv"}.get(w, "")
        for w, v in last.items()
    }
    return [
        v
        for w, v in last.items()
        if w not in skip and v.startswith(str(case_dir)) and v not in case.inputs
    ]


def _snapshot(paths) -> dict[str, str | None]:
    snap: dict[str, str | None] = {}
    for p in paths:
        try:
            snap[p] = hashlib.sha256(Path(p).read_bytes()).hexdigest()
        except OSError:
            snap[p] = None
    return snap


def _text(path: str) -> str:
    try:
        return Path(path).read_text(errors="replace")
    except OSError:
        return ""


def _complete(path: str, kind: str = "") -> bool:
    """The output parses as its kind (by option: json, csv), else is a non-empty file."""
    p = Path(path)
    try:
        if kind == "json":
            json.loads(p.read_text())
        elif kind == "csv":
            pd.read_csv(p)
        else:
            return p.stat().st_size > 0
    except (OSError, ValueError, UnicodeDecodeError, pd.errors.ParserError):
        return False
    return True


def run_case(seed: int, index: int, base_dir: Path, family: str = "mixed") -> Outcome:
    """Run case ``index`` in-process in a fresh folder under ``base_dir`` and check it."""
    import importlib

    case_dir = Path(tempfile.mkdtemp(prefix=f"c{index}-", dir=base_dir))
    try:
        case = make_case(seed, index, case_dir, family)
        before_in = _snapshot(case.inputs)
        before_out = _snapshot(case.outputs)
        name = case.command.split("+")[0]
        module = "inscal_fg.cli" if name == "cli" else f"inscal_fg.{name}"
        main = importlib.import_module(module).main
        out, err = io.StringIO(), io.StringIO()
        t0 = time.perf_counter()
        defects: list[str] = []
        code: int | None
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                code = main(list(case.argv))
        except BaseException as exc:  # noqa: BLE001 - whatever escapes the guard is a defect
            code = None
            defects.append(f"escaped {type(exc).__name__}")
        seconds = time.perf_counter() - t0
        text = err.getvalue()
        defects += check(case, code, text, before_in, before_out, case_dir)
        if "internal error" in out.getvalue():  # a method's crash reported in the table
            defects.append("internal error in the output")
        return Outcome(index, case.command, code, seconds, defects, text, case.argv)
    finally:
        shutil.rmtree(case_dir, ignore_errors=True)


def check(case: Case, code, stderr: str, before_in, before_out, case_dir: Path) -> list[str]:
    from inscal_fg.outputs import TEMP_TAG, leftovers

    defects = []
    if code not in ALLOWED_CODES:
        defects.append(f"exit code {code}")
    if "Traceback" in stderr:
        defects.append("traceback")
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if not ln.startswith("warning:")]
    if len(errors) > 1:
        defects.append("more than one error line")
    if code in (2, 3) and not (len(errors) == 1 and errors[0].startswith("error: ")):
        defects.append("no one-line error")
    if any("numerical:" in ln for ln in lines):
        defects.append("library warning")
    mine = f"{TEMP_TAG}{os.getpid()}-"
    if leftovers(case_dir) or any(mine in n for n in os.listdir(tempfile.gettempdir())):
        defects.append("temporary file left")
    if _snapshot(case.inputs) != before_in:
        defects.append("input changed")
    if not stat.S_ISCHR(os.stat("/dev/null").st_mode):
        defects.append("/dev/null replaced")
    after = _snapshot(case.outputs)
    listing = any(a in case.argv for a in ("--list", "--list-terms", "-h", "--help", "--version"))
    for p in case.outputs:
        if os.path.isdir(p):
            continue
        if code in (0, 4) and not listing and not _complete(p, case.kinds.get(p, "")):
            defects.append(f"output missing or incomplete ({Path(p).name})")
        if code not in (0, 4) and after[p] != before_out[p]:
            defects.append(f"output written on error ({Path(p).name})")
        if case.kinds.get(p) == "json" and os.path.isfile(p) and "internal error" in _text(p):
            defects.append("internal error in the output")
    return defects


# --------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------
def run_many(
    seed: int, cases: int, start: int = 0, progress=None, family: str = "mixed"
) -> list[Outcome]:
    base = Path(tempfile.mkdtemp(prefix="inscal-fuzz-"))
    out = []
    try:
        for i in range(start, start + cases):
            out.append(run_case(seed, i, base, family))
            if progress:
                progress(out[-1])
    finally:
        shutil.rmtree(base, ignore_errors=True)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.fuzz", description=__doc__.split("\n")[0]
    )
    p.add_argument("--cases", type=int, default=20000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--start", type=int, default=0)
    p.add_argument("--budget-s", type=float, default=900.0, help="stop after this wall time")
    p.add_argument("--name", default="fuzz")
    p.add_argument(
        "--family",
        choices=FAMILIES,
        default="mixed",
        help="classic: the single-session kinds only (the cases of the earlier runs); joint: the "
        "joint kinds only; mixed: both",
    )
    p.add_argument(
        "--combine", nargs="+", metavar="NAME", help="sum the runs NAME.csv into --name (no run)"
    )
    args = p.parse_args(argv)
    if args.combine:
        return combine(args.combine, args.name)
    import warnings

    warnings.simplefilter("ignore")  # only inside the harness; each case has its own guard
    t0 = time.perf_counter()
    outcomes: list[Outcome] = []
    base = Path(tempfile.mkdtemp(prefix="inscal-fuzz-"))
    try:
        for i in range(args.start, args.start + args.cases):
            if time.perf_counter() - t0 > args.budget_s:
                break
            outcomes.append(run_case(args.seed, i, base, args.family))
            if len(outcomes) % 500 == 0:
                bad = sum(bool(o.defects) for o in outcomes)
                print(f"{len(outcomes)} cases, {bad} with defects, "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)  # fmt: skip
    finally:
        shutil.rmtree(base, ignore_errors=True)
    wall = time.perf_counter() - t0
    write_results(args, outcomes, wall)
    return 0


def write_results(args, outcomes: list[Outcome], wall_s: float) -> None:
    import platform
    import subprocess

    res = ROOT / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    rows = [
        {
            "case": o.index,
            "command": o.command,
            "exit": o.code,
            "seconds": round(o.seconds, 4),
            "defects": "; ".join(o.defects),
            "argv": " ".join(o.argv),
            "stderr_first": (o.stderr.strip().splitlines() or [""])[0][:200],
        }
        for o in outcomes
    ]
    df = pd.DataFrame(rows)
    df.to_csv(res / f"{args.name}.csv", index=False)
    df[df["defects"] != ""].to_csv(res / f"{args.name}_defects.csv", index=False)
    codes = df.groupby(["command", "exit"], dropna=False).size().unstack(fill_value=0)
    kinds: dict[str, int] = {}
    for o in outcomes:
        for d in o.defects:
            key = d.split(" (")[0]
            kinds[key] = kinds.get(key, 0) + 1
    try:
        commit = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
            text=True,
        ).stdout.strip()  # fmt: skip
    except OSError:
        commit = "?"
    n = len(outcomes)
    lines = [
        "# Fuzz run of every entry point (issue 16)",
        "",
        f"Command: `python -m benchmarks.fuzz --cases {args.cases} --seed {args.seed} "
        f"--start {args.start} --budget-s {args.budget_s:g} --family {args.family}`",
        f"Machine: {platform.machine()}, Python {platform.python_version()}, one process; "
        f"commit {commit}.",
        "",
        f"**{n} cases run** of {args.cases} asked"
        + (" (stopped by the time budget)" if n < args.cases else "")
        + f" in {wall_s:.0f} s ({wall_s / max(n, 1) * 1000:.0f} ms per case); "
        f"**{sum(bool(o.defects) for o in outcomes)} cases with defects**.",
        "",
        "Defects by kind: " + (", ".join(f"{k}: {v}" for k, v in sorted(kinds.items())) or "none"),
        "",
        "Exit codes by command:",
        "",
        _markdown(codes),
        "",
        f"Slowest case: {df['seconds'].max():.2f} s; "
        f"median {df['seconds'].median() * 1000:.0f} ms.",
        f"Defective cases (if any) are listed in `{args.name}_defects.csv`.",
    ]
    (res / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _markdown(table: pd.DataFrame) -> str:
    """A small Markdown table (commands x exit codes) without extra dependencies."""
    cols = [str(c) for c in table.columns]
    out = ["| command | " + " | ".join(f"exit {c}" for c in cols) + " |"]
    out.append("|---|" + "---|" * len(cols))
    for idx, row in table.iterrows():
        out.append(f"| {idx} | " + " | ".join(str(int(v)) for v in row.to_numpy()) + " |")
    return "\n".join(out)


def combine(names: list[str], name: str) -> int:
    """One summary (NAME.md) of several runs' per-case CSVs (runs split to fit a time limit)."""
    res = ROOT / "benchmarks" / "results"
    df = pd.concat([pd.read_csv(res / f"{n}.csv") for n in names], ignore_index=True)
    df["defects"] = [d if isinstance(d, str) else "" for d in df["defects"]]
    if df["case"].duplicated().any():
        raise SystemExit("the runs overlap (the same case twice); combine disjoint --start ranges")
    n_bad = int((df["defects"] != "").sum())
    kinds: dict[str, int] = {}
    for text in df["defects"]:
        for d in filter(None, (t.strip() for t in text.split(";"))):
            kinds[d.split(" (")[0]] = kinds.get(d.split(" (")[0], 0) + 1
    codes = df.groupby(["command", "exit"], dropna=False).size().unstack(fill_value=0)
    lines = [
        "# Fuzz run of every entry point (issue 16): all parts",
        "",
        f"Parts: {', '.join(f'`{n}.md`' for n in names)} (each run under 10 minutes); "
        f"combined with `python -m benchmarks.fuzz --combine {' '.join(names)} --name {name}`.",
        "",
        f"**{len(df)} cases** (cases {int(df['case'].min())}-{int(df['case'].max())}), "
        f"**{n_bad} with defects**; {df['seconds'].sum():.0f} s of case time "
        f"({df['seconds'].mean() * 1000:.0f} ms per case, slowest {df['seconds'].max():.2f} s).",
        "",
        "Defects by kind: " + (", ".join(f"{k}: {v}" for k, v in sorted(kinds.items())) or "none"),
        "",
        "Exit codes by command:",
        "",
        _markdown(codes),
        "",
    ]
    (res / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
