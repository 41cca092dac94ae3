"""The fuzz suite (benchmarks/fuzz.py) in CI: 250 seeded hostile cases over every entry point
(session CSVs, TPOINT files, calibration files, track logs, plan files and every option of
every command's parser; a share of them joint runs: several sessions, instrument columns,
qualified names, joint calibration files), each checked for: exit code in {0, 2, 3, 4}, one
stderr line per error, no traceback, no library warning, no temporary file left, inputs
byte-identical, outputs complete or absent. The long run (>= 20,000 cases) is the benchmark
``python -m benchmarks.fuzz``; its counts are in benchmarks/results/fuzz.md."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import fuzz  # noqa: E402

CASES = 250
BATCHES = 5


@pytest.mark.parametrize("batch", range(BATCHES))
def test_hostile_cases_have_no_defects(batch, tmp_path):
    per = CASES // BATCHES
    defects = []
    for i in range(batch * per, (batch + 1) * per):
        o = fuzz.run_case(seed=7, index=i, base_dir=tmp_path)
        if o.defects:
            defects.append(f"case {i} {o.command} {o.argv}: {o.defects} | {o.stderr.strip()}")
    assert not defects, "\n".join(defects)


def test_cases_are_reproducible_and_cover_every_command(tmp_path):
    a = fuzz.make_case(7, 11, Path(tempfile.mkdtemp(dir=tmp_path)))
    b = fuzz.make_case(7, 11, Path(tempfile.mkdtemp(dir=tmp_path)))
    assert a.command == b.command and len(a.argv) == len(b.argv)
    commands = {
        fuzz.make_case(7, i, Path(tempfile.mkdtemp(dir=tmp_path))).command for i in range(CASES)
    }
    assert commands == set(fuzz.COMMANDS) | set(fuzz.JOINT_COMMANDS)


def test_cases_that_are_not_joint_are_drawn_as_before_the_joint_kinds(tmp_path):
    """The joint kinds take their own indices (their own stream): every other case of the
    mixed family is the classic case (the draws of the runs before them), byte for byte."""
    joint = 0
    for i in range(40):
        d1, d2 = Path(tempfile.mkdtemp(dir=tmp_path)), Path(tempfile.mkdtemp(dir=tmp_path))
        mixed, classic = fuzz.make_case(7, i, d1, "mixed"), fuzz.make_case(7, i, d2, "classic")
        if "+joint" in mixed.command:
            joint += 1
            continue
        assert [w.replace(str(d1), "") for w in mixed.argv] == [
            w.replace(str(d2), "") for w in classic.argv
        ]
        for p, q in zip(mixed.inputs, classic.inputs, strict=True):
            assert Path(p).read_bytes() == Path(q).read_bytes()
    assert 5 <= joint <= 20  # JOINT_SHARE = 0.3 of 40


def test_the_checker_catches_what_it_claims(tmp_path):
    """The checks are not vacuous: a traceback, a second error line, a changed input, a
    partial output and a bad exit code are each reported."""
    inp = tmp_path / "in.csv"
    inp.write_text("a\n")
    out = tmp_path / "o.json"
    case = fuzz.Case(0, "compare", ["x", "--json", str(out)], [str(inp)], [str(out)])
    case.kinds = {str(out): "json"}
    before_in, before_out = fuzz._snapshot(case.inputs), fuzz._snapshot(case.outputs)
    inp.write_text("b\n")
    out.write_text("{half")
    d = fuzz.check(
        case,
        1,
        "Traceback (most recent call last):\nerror: a\nerror: b\n",
        before_in,
        before_out,
        tmp_path,
    )
    assert {"exit code 1", "traceback", "more than one error line", "input changed"} <= set(d)
    d = fuzz.check(case, 0, "", before_in, before_out, tmp_path)
    assert "output missing or incomplete (o.json)" in d
    d = fuzz.check(case, 2, "error: x\n", before_in, before_out, tmp_path)
    assert "output written on error (o.json)" in d
