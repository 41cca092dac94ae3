"""Every option of ``compare`` is honoured or refused, in every kind of run (issue 22).

The walk: for each option of ``compare.build_parser()`` (read from the parser, so a new option
without an entry in :data:`PROBES` fails :func:`test_every_option_has_a_probe`) and each kind of
run -- one session, one session whose ``instrument`` column names two theodolites, two session
files -- the option is run with an example value and either

- honoured: its probe sees the effect (a file written, a key in the JSON, a changed value, a
  line in the output), compared where needed with the same kind's run without the option; or
- refused: exit 2, one ``error:`` line naming the option, nothing written.

The sessions are small simulations (300 sightings per session, sigma columns of 1 arcsec for
3 arcsec of noise, so ``--trust-sigmas`` changes the sigmas and the noise check fails for
``--strict``); runs are in-process and cached, so a probe can compare with another run.
docs/compare.md has the table this test proves (option x kind of run: works / refused).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from inscal_fg.frames import INS_PARAMS

from inscal_fg import apply, compare, joint
from inscal_fg import simulate as sim

KINDS = ("one", "instruments", "sessions")
"""One session; one session with an instrument column (T1, T2); two session files (two
nights of T1 and T2)."""
HERE = Path(__file__).parent
INDAT = HERE / "data" / "k_and_e.dat"
MODEL_TERMS = ("g", "h", "c", "tilt_bow", "tilt_stbd")  # IA IE CA AN AW (NPAE held at zero)
MODEL_TEXT = """\
option walk model
T   300   3.0    0.000   0.0000
  IA        +0.0000     0.00000
  IE        +0.0000     0.00000
  CA        +0.0000     0.00000
 =NPAE      +0.0000
  AN        +0.0000     0.00000
  AW        +0.0000     0.00000
END
"""


@dataclass
class Run:
    rc: int
    out: str
    err: str
    obj: dict[str, Any] | None
    json_path: Path | None


class Lab:
    """The sessions of each kind and the runs made on them (cached by kind, options and
    sessions: a probe may compare with the run without its option)."""

    def __init__(self, d: Path) -> None:
        self.d = d

        def sig(t: pd.DataFrame) -> pd.DataFrame:
            t = t.copy()
            t["sigma_az_arcsec"] = 1.0
            t["sigma_el_arcsec"] = 1.0
            t.loc[10, "theo_el_deg"] += 600.0 / 3600.0  # an outlier: --robust none keeps it
            return t

        table, truth = sim.simulate(sim.preset("cruise", n=300), 5)
        sim.write_session(sig(table), truth, str(d / "one.csv"))
        ((t, tr),) = sim.simulate_ship("two-instruments", 5, n=150)
        sim.write_session(sig(t), tr, str(d / "inst.csv"))
        for m, (t, tr) in enumerate(sim.simulate_ship("two-nights", 3, n=150)):
            sim.write_session(sig(t), tr, str(d / f"night{m + 1}.csv"))
        self.files = {
            "one": [d / "one.csv"],
            "instruments": [d / "inst.csv"],
            "sessions": [d / "night1.csv", d / "night2.csv"],
        }
        self.shuffled: dict[str, list[str]] = {}
        self.alt_truth: dict[str, list[str]] = {}
        for kind, paths in self.files.items():
            for p in paths:  # rows 1 and 3 swapped: time not increasing without --sort
                t = pd.read_csv(p)
                t.iloc[[0, 2]] = t.iloc[[2, 0]].to_numpy()
                q = p.with_name(p.stem + "-shuffled.csv")
                t.to_csv(q, index=False)
                self.shuffled.setdefault(kind, []).append(str(q))
                tr = json.loads(p.with_suffix(".truth.json").read_text())
                key = "c" if "c" in tr["params"] else "c@T1"
                tr["params"][key] += 100.0
                a = p.with_name(p.stem + ".alt.json")
                a.write_text(json.dumps(tr))
                self.alt_truth.setdefault(kind, []).append(str(a))
        shutil.copy(INDAT, d / "k2.dat")
        self.indat = {"one": [str(INDAT)], "sessions": [str(INDAT), str(d / "k2.dat")]}
        self.mod = d / "walk.mod"
        self.mod.write_text(MODEL_TEXT)
        self.runs: dict[tuple, Run] = {}

    def path(self, kind: str, name: str) -> str:
        return str(self.d / f"{kind}-{name}")

    def run(self, kind: str, args: list[str], sessions: list[str] | None = None) -> Run:
        files = [str(p) for p in (sessions or self.files[kind])]
        key = (kind, tuple(args), tuple(files))
        if key not in self.runs:
            jp = None
            argv = files + list(args)
            if "--json" not in args:
                jp = self.d / f"{kind}-{hashlib.sha1(repr(key).encode()).hexdigest()[:12]}.json"
                argv += ["--json", str(jp)]
            out, err = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                rc = compare.main(argv)
            obj = json.loads(jp.read_text()) if jp is not None and jp.exists() else None
            self.runs[key] = Run(rc, out.getvalue(), err.getvalue(), obj, jp)
        return self.runs[key]

    def base(self, kind: str) -> Run:
        """The kind's run without options (the comparison of most probes)."""
        r = self.run(kind, [])
        assert r.rc == 0, r.err
        return r

    def outputs(self, kind: str) -> Run:
        """The kind's run with every output option (their probes look at the files)."""
        args = [a for opt, p in PROBES.items() if p.group == "outputs" for a in p.args(self, kind)]
        r = self.run(kind, args)
        assert r.rc == 0, r.err
        return r

    def cal(self, kind: str) -> str:
        self.outputs(kind)
        return self.path(kind, "cal.json")

    def prior_cal(self, kind: str) -> str:
        """A calibration that differs from the kind's own: the --prior probe's (c = 1000)."""
        r = self.run(kind, PROBES["--prior"].args(self, kind))
        assert r.rc == 0, r.err
        return self.path(kind, "prior.cal.json")


# --------------------------------------------------------------------------------------------
# what the JSON says, in a one-session and a joint run alike
# --------------------------------------------------------------------------------------------
def params(obj: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The factor graph's parameter records by label (``c``, ``c@T1``, ``dheading#2``)."""
    if "joint" in obj:
        return obj["parameters"]
    return obj["estimators"]["factor_graph"]["params"]


def labels_of(obj: dict[str, Any], base: str) -> list[str]:
    return [lab for lab in params(obj) if joint.split_label(lab)[0] == base]


def bases(obj: dict[str, Any]) -> list[str]:
    return list(dict.fromkeys(joint.split_label(lab)[0] for lab in params(obj)))


def value(obj: dict[str, Any], label: str) -> float:
    return params(obj)[label]["value"]


def sigma(obj: dict[str, Any], label: str) -> float:
    return params(obj)[label]["sigma"]


def first_c(obj: dict[str, Any]) -> str:
    return labels_of(obj, "c")[0]


def series(obj: dict[str, Any], base: str) -> list[dict[str, float]]:
    """The random-walk track of the first label of ``base``."""
    if "joint" in obj:
        return obj["parameters"][labels_of(obj, base)[0]]["random_walk"]["series"]
    return obj["estimators"]["factor_graph"]["series"][base]


def truth_of(obj: dict[str, Any], label: str) -> float | None:
    if "joint" in obj:
        return obj["parameters"][label].get("truth")
    return (obj.get("truth") or {}).get("params", {}).get(label)


def has_truth(obj: dict[str, Any]) -> bool:
    if "joint" in obj:
        return any("truth" in p for p in obj["parameters"].values())
    return bool(obj.get("truth"))


# --------------------------------------------------------------------------------------------
# the table: option -> (example arguments, probe, kinds where it is refused)
# --------------------------------------------------------------------------------------------
Args = Callable[[Lab, str], list[str]]
Check = Callable[[Lab, str, Run], None]


def fixed(*words: str) -> Args:
    return lambda lab, kind: list(words)


@dataclass
class Probe:
    args: Args
    check: Check
    refused: frozenset[str] = field(default_factory=frozenset)
    """Kinds of run that refuse the option (exit 2, one line naming it)."""
    group: str | None = None
    """``outputs``: given together in one run (:meth:`Lab.outputs`)."""
    sessions: Callable[[Lab, str], list[str] | None] | None = None
    """Other session files for the probe (e.g. TPOINT files), else the kind's."""


def _ok(r: Run) -> None:
    assert r.rc == 0, r.err


def _check_help(lab: Lab, kind: str, r: Run) -> None:
    assert r.rc == 0 and r.out.startswith("usage:") and "--model" in r.out


def _check_list_terms(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert "NPAE" in r.out and r.obj is None  # the term list, and no run after it


def _check_params(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert bases(r.obj) == ["dpitch", "dheading", "c", "h"]


def _check_model(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert bases(r.obj) == list(INS_PARAMS["euler"]) + list(MODEL_TERMS)
    if kind != "one":  # the file's terms for each instrument
        assert set(labels_of(r.obj, "c")) == {"c@T1", "c@T2"}


def _check_ins_model(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert r.obj["model"]["ins_model"] == "level" and "eps_n" in bases(r.obj)


def _check_prior(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert labels_of(r.obj, "c")
    for lab_c in labels_of(r.obj, "c"):
        assert value(r.obj, lab_c) == pytest.approx(1000.0, abs=0.05)


def rejected(obj: dict[str, Any]) -> list[int]:
    if "joint" in obj:
        return [row for s in obj["sessions"] for row in s["rejected_rows"]]
    return obj["estimators"]["factor_graph"]["rejected_rows"]


def _both(a: dict[str, Any], b: dict[str, Any], label: str) -> bool:
    return value(a, label) is not None and value(b, label) is not None


def _check_robust(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    b = lab.base(kind).obj
    diff = max(abs(value(r.obj, q) - value(b, q)) for q in params(b) if _both(r.obj, b, q))
    assert 12 in rejected(b) and not rejected(r.obj)  # the outlier (file row 12) kept
    assert diff > 0.01


def _check_random_walk(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert len(series(r.obj, "dheading")) >= 2  # a track (knots), not one value


def _check_knot_s(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    t = [p["t_s"] for p in series(r.obj, "dheading")]
    assert t[1] - t[0] == pytest.approx(4.0)


def _check_process(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert r.obj["model"]["process"]["tilt_bow"]["kind"] == "gm1"
    for label in labels_of(r.obj, "tilt_bow"):  # every copy: a constant plus its track
        rec = r.obj["parameters"][label]["process"]  # one session and joint alike
        assert rec["process"]["tau_s"] == 30.0 and len(rec["series"]) >= 2
        if params(r.obj)[label]["status"] != "undetermined":
            assert rec["constant"]["value"] == pytest.approx(value(r.obj, label))
    base = lab.base(kind).obj  # the constant's sigma counts the process: not below the plain fit's
    q = labels_of(r.obj, "tilt_bow")[0]
    assert sigma(r.obj, q) > sigma(base, q)


def _check_consider(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)  # a stated walk of dheading: every sigma counts it, the model-based one is kept
    rec = r.obj["model"]["consider"]
    assert rec["rule"] == "stated" and rec["delivered"] and set(rec["walks"].values()) == {1.0}
    assert {r["name"] for lab, r in r.obj["parameters"].items() if lab in rec["walks"]} == {
        "dheading"
    }  # every copy of the term (one per session in a joint run), each walking on its own
    base = lab.base(kind).obj
    for name, p in r.obj["parameters"].items():
        if p["sigma"] is not None:
            assert p["sigma_model"] == base["parameters"][name]["sigma_model"]
            assert p["sigma"] == p["sigma_robust"] >= p["sigma_model"]
    assert rec["changed"]  # {NAME: consider / model-based sigma}, those above 1 %
    for name, ratio in rec["changed"].items():
        p = r.obj["parameters"][name]
        assert ratio > 1.01 and p["sigma"] == pytest.approx(ratio * p["sigma_model"], rel=1e-12)
    assert "sigma: consider covariance taken (stated walk" in r.out and "dheading" in r.out


def _check_per_session(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert {"c@T1#1", "c@T1#2"} <= set(params(r.obj))


def _check_shared(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert "dheading" in params(r.obj) and "dheading#1" not in params(r.obj)
    assert "dpitch#1" in params(lab.base(kind).obj) and "dheading" not in params(lab.base(kind).obj)


def _check_trust_sigmas(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    b = lab.base(kind).obj
    q = first_c(b)
    assert abs(sigma(r.obj, q) / sigma(b, q) - 1.0) > 0.1


def _check_weak_sigma(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    status = [p["status"] for p in params(r.obj).values()]
    assert "determined" not in status and "weak" in status
    assert "determined" in [p["status"] for p in params(lab.base(kind).obj).values()]


def _check_methods(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert set(r.obj["estimators"]) == {"factor_graph", "ekf"}


def _check_format(lab: Lab, kind: str, r: Run) -> None:
    assert r.rc == 2 and "ALTAZ" in r.err  # the CSV went to the TPOINT reader


def _check_azimuth_zero(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    north = lab.run(kind, [], lab.indat[kind])
    _ok(north)
    b = north.obj  # the tilts change sign with the azimuth's direction
    assert max(abs(value(r.obj, q) - value(b, q)) for q in params(b) if _both(r.obj, b, q)) > 1.0


def _check_sort(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert lab.run(kind, [], lab.shuffled[kind]).rc == 2  # without --sort: refused


def _check_truth(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    b = lab.base(kind).obj
    q = first_c(b)
    assert truth_of(r.obj, q) == pytest.approx(truth_of(b, q) + 100.0)


def _check_no_truth(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert has_truth(lab.base(kind).obj) and not has_truth(r.obj)


def _check_prior_from(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    b = lab.base(kind).obj
    q = first_c(b)
    assert "prior_from" in r.obj and sigma(r.obj, q) < 0.9 * sigma(b, q)


def _check_prior_inflate(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    plain = lab.run(kind, ["--prior-from", lab.cal(kind)]).obj
    q = first_c(plain)
    assert r.obj["prior_from"]["inflate"] == 100.0 and sigma(r.obj, q) > 1.05 * sigma(plain, q)


def _prior_mean(obj: dict[str, Any], label: str) -> float:
    pf = obj["prior_from"]
    return pf["mean_arcsec"][pf["params"].index(label)]


def _cal_value(path: str, label: str) -> float:
    return json.loads(Path(path).read_text())["params"][label]["value"]


def _args_prior_instrument(lab: Lab, kind: str) -> list[str]:
    other = "instruments" if kind == "one" else "one"  # a joint file into one, and back
    return ["--prior-from", lab.cal(other), "--prior-instrument", "T2"]


def _check_prior_instrument(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    if kind == "one":  # T2's terms of the two-instrument calibration
        assert _prior_mean(r.obj, "c") == pytest.approx(_cal_value(lab.cal("instruments"), "c@T2"))
    else:  # the one-instrument calibration is T2's
        assert "c@T2" in r.obj["prior_from"]["params"]
        assert "c@T1" not in r.obj["prior_from"]["params"]


def _check_prior_session(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert _prior_mean(r.obj, "dpitch") == pytest.approx(
        _cal_value(lab.cal("sessions"), "dpitch#2")
    )


def _verdicts(obj: dict[str, Any]) -> list[str]:
    return [t["verdict"] for t in obj["previous"]["terms"].values()]


def _check_previous(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert "changed" in _verdicts(r.obj)  # c: 1000 there, about 10 here


def _check_change_threshold(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert r.obj["previous"]["threshold_sigma"] == 1e9 and "changed" not in _verdicts(r.obj)


def _check_json_stdout(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert "checks" in json.loads(r.out)


def _file_check(name: str) -> Check:
    def check(lab: Lab, kind: str, r: Run) -> None:
        _ok(r)
        if name == "json":
            assert r.obj is not None and "checks" in r.obj
            return
        p = Path(lab.path(kind, name))
        got = list(p.parent.glob(p.stem + "*" + p.suffix)) if name.endswith(".mod") else [p]
        assert got and all(g.is_file() and g.stat().st_size > 0 for g in got), name

    return check


def _check_strict(lab: Lab, kind: str, r: Run) -> None:
    b = lab.base(kind)
    assert b.rc == 0 and b.obj["checks"]["failed"]  # the noise check fails (sigmas 1, noise 3)
    assert r.rc == compare.STRICT_EXIT


def _check_strict_references(lab: Lab, kind: str, r: Run) -> None:
    b = lab.base(kind)
    assert r.rc == compare.STRICT_EXIT  # it includes --strict (the delivered checks fail here)
    if b.obj["checks"].get("failed_references"):  # and the references' failures are counted
        assert "reference checks failed" in r.err
    # (a reference failing alone, with the delivered checks passing: tests/test_strict.py)


def _check_select_terms(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    chosen = r.obj["term_selection"]["chosen"]
    assert chosen and "term selection (" in r.out
    assert (sorted(params(r.obj)) if "joint" in r.obj else r.obj["model"]["params"]) == (
        sorted(chosen) if "joint" in r.obj else chosen
    )  # the chosen model is the run's (one label per term: the nights share it)


def _check_cross_validate(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    cv = r.obj["cross_validation"]
    assert (
        cv["cross_validated_rms_arcsec"] > cv["sky_rms_arcsec"] > 0 and "cross-validated" in r.out
    )


def _check_cv_folds(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert r.obj["cross_validation"]["k_folds"] == 3


def _check_quiet(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert r.out == "" and lab.base(kind).out.strip()


def _masks_of(obj: dict[str, Any]) -> list[dict[str, Any]]:
    return [s["masks"] for s in obj["sessions"]]


def _check_mask(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert all(m["masked"] == [11] for m in _masks_of(r.obj))  # record 11: file row 12
    assert 12 in rejected(lab.base(kind).obj) and 12 not in rejected(r.obj)  # the outlier


def _masked_indat(lab: Lab, kind: str) -> list[str]:
    """The INDAT run(s) with record 3 masked in the file (a ';' line)."""
    out = []
    for p in lab.indat[kind]:
        q = lab.d / (Path(p).stem + "-masked.dat")  # beside the lab's files, never in data/
        if not q.is_file():
            lines = Path(p).read_text().splitlines(keepends=True)
            first = next(i for i, ln in enumerate(lines) if ln[:1].isdigit())  # record 1
            lines[first + 2] = "; " + lines[first + 2]
            q.write_text("".join(lines))
        out.append(str(q))
    return out


def _check_unmask(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert all(m["unmasked"] == [3] and m["records_used"] == 80 for m in _masks_of(r.obj))
    plain = lab.run(kind, [], _masked_indat(lab, kind))
    assert all(m["file_masked"] == [3] and m["records_used"] == 79 for m in _masks_of(plain.obj))


def _check_list_stars(lab: Lab, kind: str, r: Run) -> None:
    _ok(r)
    assert "stars (residuals in units of the fit's sigma" in r.out
    assert "stars (" not in lab.base(kind).out


JOINT = frozenset({"instruments", "sessions"})
ONE_SESSION = frozenset({"one", "instruments"})
RW = ("--random-walk", "dheading=0.05", "--prior", "tilt_stbd=0+-5")

PROBES: dict[str, Probe] = {
    "-h": Probe(fixed("--help"), _check_help),
    "--params": Probe(fixed("--params", "dpitch,dheading,c,h"), _check_params),
    "--model": Probe(lambda lab, kind: ["--model", str(lab.mod)], _check_model),
    "--list-terms": Probe(fixed("--list-terms"), _check_list_terms),
    "--select-terms": Probe(
        fixed("--select-terms"),
        _check_select_terms,
        frozenset({"instruments"}),  # one term set per instrument is not there yet
        sessions=lambda lab, kind: lab.indat.get(kind),  # fixed mounts: a night, two nights
    ),
    "--cross-validate": Probe(
        fixed("--cross-validate"),
        _check_cross_validate,
        frozenset({"instruments"}),
        sessions=lambda lab, kind: lab.indat.get(kind),
    ),
    "--cv-folds": Probe(
        fixed("--cross-validate", "--cv-folds", "3"),
        _check_cv_folds,
        frozenset({"instruments"}),
        sessions=lambda lab, kind: lab.indat.get(kind),
    ),
    "--ins-model": Probe(fixed("--ins-model", "level"), _check_ins_model),
    "--prior": Probe(
        lambda lab, kind: [
            "--prior",
            "c=1000+-0.001",
            "--save-calibration",
            lab.path(kind, "prior.cal.json"),
        ],
        _check_prior,
    ),  # fmt: skip
    "--robust": Probe(fixed("--robust", "none"), _check_robust),
    "--random-walk": Probe(fixed(*RW), _check_random_walk),
    "--knot-s": Probe(fixed(*RW, "--knot-s", "4"), _check_knot_s),
    "--process": Probe(fixed("--process", "tilt_bow=gm1:tau_s=30,sigma_arcsec=3"), _check_process),
    "--consider": Probe(fixed("--consider", "dheading=1"), _check_consider),
    "--per-session": Probe(fixed("--per-session", "c"), _check_per_session, ONE_SESSION),
    "--shared": Probe(fixed("--shared", "dheading"), _check_shared, ONE_SESSION),
    "--trust-sigmas": Probe(fixed("--trust-sigmas"), _check_trust_sigmas),
    "--weak-sigma-arcsec": Probe(fixed("--weak-sigma-arcsec", "0.001"), _check_weak_sigma),
    "--methods": Probe(fixed("--methods", "factor_graph,ekf"), _check_methods),
    "--format": Probe(fixed("--format", "tpoint"), _check_format),
    "--azimuth-zero": Probe(
        fixed("--azimuth-zero", "south"),
        _check_azimuth_zero,
        frozenset({"instruments"}),  # a CSV (an instrument column needs one): TPOINT only
        sessions=lambda lab, kind: lab.indat.get(kind),
    ),
    "--sort": Probe(fixed("--sort"), _check_sort, sessions=lambda lab, kind: lab.shuffled[kind]),
    "--mask": Probe(fixed("--mask", "11"), _check_mask),
    "--unmask": Probe(
        fixed("--unmask", "3"),
        _check_unmask,
        frozenset({"instruments"}),  # a CSV has no masked records: nothing to unmask
        sessions=lambda lab, kind: _masked_indat(lab, kind) if kind in lab.indat else None,
    ),
    "--list-stars": Probe(fixed("--list-stars"), _check_list_stars),
    "--truth": Probe(
        lambda lab, kind: [w for t in lab.alt_truth[kind] for w in ("--truth", t)], _check_truth
    ),
    "--no-truth": Probe(fixed("--no-truth"), _check_no_truth),
    "--prior-from": Probe(lambda lab, kind: ["--prior-from", lab.cal(kind)], _check_prior_from),
    "--prior-inflate": Probe(
        lambda lab, kind: ["--prior-from", lab.cal(kind), "--prior-inflate", "100"],
        _check_prior_inflate,
    ),
    "--prior-instrument": Probe(_args_prior_instrument, _check_prior_instrument),
    "--prior-session": Probe(
        lambda lab, kind: [
            "--prior-from",
            lab.cal("sessions"),
            "--prior-instrument",
            "T1",
            "--prior-session",
            "2",
        ],
        _check_prior_session,
        JOINT,
    ),  # fmt: skip
    "--previous": Probe(lambda lab, kind: ["--previous", lab.prior_cal(kind)], _check_previous),
    "--change-threshold": Probe(
        lambda lab, kind: ["--previous", lab.prior_cal(kind), "--change-threshold", "1e9"],
        _check_change_threshold,
    ),
    "--json": Probe(fixed("--json", "-"), _check_json_stdout),
    "--residuals": Probe(
        lambda lab, kind: ["--residuals", lab.path(kind, "res.csv")],
        _file_check("res.csv"),
        group="outputs",
    ),
    "--plot": Probe(
        lambda lab, kind: ["--plot", lab.path(kind, "plot.png")],
        _file_check("plot.png"),
        group="outputs",
    ),
    "--save-calibration": Probe(
        lambda lab, kind: ["--save-calibration", lab.path(kind, "cal.json")],
        _file_check("cal.json"),
        group="outputs",
    ),
    "--report": Probe(
        lambda lab, kind: ["--report", lab.path(kind, "report.html")],
        _file_check("report.html"),
        group="outputs",
    ),
    "--save-tpoint-model": Probe(
        lambda lab, kind: ["--save-tpoint-model", lab.path(kind, "model.mod")],
        _file_check("model.mod"),
        group="outputs",
    ),
    "--strict": Probe(fixed("--strict"), _check_strict),
    "--strict-references": Probe(fixed("--strict-references"), _check_strict_references),
    "--quiet": Probe(fixed("--quiet"), _check_quiet),
}
"""Every option of ``compare``, keyed by its first spelling: its example arguments (which may
name files the lab makes), its probe and the kinds of run that refuse it."""


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Lab:
    return Lab(tmp_path_factory.mktemp("options"))


def _options() -> dict[str, list[str]]:
    return {
        a.option_strings[0]: list(a.option_strings)
        for a in compare.build_parser()._actions
        if a.option_strings
    }


def test_every_option_has_a_probe():
    """A new option of compare needs its entry in PROBES (and a line in docs/compare.md's
    table): no option is silently ignored in some kind of run."""
    parser = compare.build_parser()
    assert [a.dest for a in parser._actions if not a.option_strings] == [
        "session",
        "more_sessions",
    ]  # the positionals are the kinds of run
    missing = sorted(set(_options()) - set(PROBES))
    assert not missing, f"options without a probe in tests/test_options.py: {missing}"
    assert not sorted(set(PROBES) - set(_options()))


def test_the_docs_table_lists_every_option():
    text = (HERE.parent / "docs" / "compare.md").read_text(encoding="utf-8")
    table = text[text.index("<!-- option table -->") :]
    for opt, probe in PROBES.items():
        row = next((ln for ln in table.splitlines() if ln.startswith(f"| `{opt}")), None)
        assert row is not None, f"docs/compare.md: no row for {opt}"
        cells = [c.strip() for c in row.strip("|").split("|")][1:4]
        want = ["refused" if kind in probe.refused else "works" for kind in KINDS]
        assert [c.split()[0] for c in cells] == want, (opt, cells)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("opt", list(PROBES))
def test_option_is_honoured_or_refused(lab, opt, kind):
    probe = PROBES[opt]
    if probe.group == "outputs":
        r = lab.outputs(kind)
    else:
        sessions = probe.sessions(lab, kind) if probe.sessions else None
        r = lab.run(kind, probe.args(lab, kind), sessions)
    if kind in probe.refused:
        errors = [ln for ln in r.err.splitlines() if ln.startswith("error:")]
        assert r.rc == 2 and len(errors) == 1, r.err
        assert any(s in errors[0] for s in _options()[opt]), errors[0]
        assert r.obj is None and r.out == ""  # nothing written
        return
    probe.check(lab, kind, r)


def test_model_file_fits_its_terms_for_each_instrument(lab):
    """--model on a two-instrument session: the file's terms for T1 and for T2 (the INS terms
    once), the terms a --model run on each instrument's rows alone fits, with close values."""
    both = lab.run("instruments", ["--model", str(lab.mod)])
    assert both.rc == 0, both.err
    labels = list(params(both.obj))
    table = pd.read_csv(lab.files["instruments"][0])
    for inst in ("T1", "T2"):
        p = lab.d / f"only-{inst}.csv"
        table[table["instrument"] == inst].drop(columns="instrument").to_csv(p, index=False)
        alone = lab.run("one", ["--model", str(lab.mod), "--methods", "factor_graph"], [str(p)])
        assert alone.rc == 0, alone.err
        mine = [joint.split_label(q)[0] for q in labels if joint.split_label(q)[1] == inst]
        ins = [q for q in labels if joint.split_label(q)[1] is None]
        assert ins + mine == bases(alone.obj)  # the same terms, in the file's order
        for name in MODEL_TERMS:  # the same sightings of this instrument: close values
            v, s = value(alone.obj, name), sigma(alone.obj, name)
            if s is not None and np.isfinite(s):
                assert abs(value(both.obj, f"{name}@{inst}") - v) < 3.0 * s, name


def test_model_file_holds_its_fixed_terms_in_a_joint_run(lab):
    """--model with a term held at a value (=NPAE +5): a joint run holds it for every
    instrument, as one session does: an instrument column naming one instrument gives the
    numbers of the same rows without the column (to 1e-6 arcsec), which the held value moves;
    on two instruments the calibration's ``fixed`` and each instrument's TPOINT file carry it."""
    no_aw = MODEL_TEXT.replace("  AW        +0.0000     0.00000\n", "")  # droll, no tilt_stbd
    held, zero = lab.d / "held.mod", lab.d / "zero.mod"
    held.write_text(no_aw.replace("=NPAE      +0.0000", "=NPAE      +5.0000"))
    zero.write_text(no_aw)
    table = pd.read_csv(lab.files["instruments"][0])
    t1 = table[table["instrument"] == "T1"]
    col, plain = lab.d / "t1-column.csv", lab.d / "t1-plain.csv"
    t1.to_csv(col, index=False)
    t1.drop(columns="instrument").to_csv(plain, index=False)
    fg = ["--methods", "factor_graph"]
    cal0 = lab.path("one", "held0.cal.json")
    one = lab.run("one", ["--model", str(held), *fg, "--save-calibration", cal0], [str(plain)])
    cal1 = lab.path("one", "held.cal.json")
    column = lab.run("instruments", ["--model", str(held), "--save-calibration", cal1], [str(col)])
    unheld = lab.run("one", ["--model", str(zero), *fg], [str(plain)])
    for r in (one, column, unheld):
        assert r.rc == 0, r.err
    assert "joint" in column.obj and "b" not in bases(column.obj)
    moved = 0.0
    for name, rec in params(one.obj).items():
        got = params(column.obj)[name if name in params(column.obj) else f"{name}@T1"]
        assert got["value"] == pytest.approx(rec["value"], abs=1e-6), name
        assert got["sigma"] == pytest.approx(rec["sigma"], rel=1e-6), name
        moved = max(moved, abs(rec["value"] - params(unheld.obj)[name]["value"]))
    assert moved > 0.5  # holding NPAE at 5 rather than 0 changes the fit
    assert json.loads(Path(cal1).read_text())["fixed"] == {"b": 5.0}
    want, _ = apply.apply_calibration(cal0, str(plain))  # apply holds it too
    got, _ = apply.apply_calibration(cal1, str(col))
    for c in ("level_az_deg", "level_el_deg"):
        np.testing.assert_allclose(got[c], want[c], rtol=0, atol=1e-9)
    cal, out = lab.path("instruments", "held2.cal.json"), lab.path("instruments", "held.mod")
    both = lab.run("instruments", ["--model", str(held), "--save-calibration", cal,
                                   "--save-tpoint-model", out])  # fmt: skip
    assert both.rc == 0, both.err
    assert json.loads(Path(cal).read_text())["fixed"] == {"b": 5.0}
    for inst in ("T1", "T2"):
        text = Path(out).with_name(f"instruments-held-{inst}.mod").read_text()
        assert "=NPAE       +5.0000" in text, text


def test_joint_runs_take_methods_factor_graph(lab):
    """--methods factor_graph (the joint factor graph without the references) is accepted there."""
    r = lab.run("instruments", ["--methods", "factor_graph"])
    assert r.rc == 0, r.err
    assert r.obj["parameters"] == lab.base("instruments").obj["parameters"]
