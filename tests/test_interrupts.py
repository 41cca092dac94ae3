"""Ctrl-C and kill -9 on a large run (subprocesses): Ctrl-C is exit 130 with one line and no
output; after a kill -9 no output is partial (each is absent, the old file, or complete), and
the temporary files a kill leaves are removed by the next run that writes the same outputs
(documented in docs/compare.md, "Outputs")."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inscal_fg.outputs import leftovers  # noqa: E402

from benchmarks import fuzz  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ROWS = 8_000


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    d = tmp_path_factory.mktemp("big")
    path = d / "big.csv"
    fuzz.base_session(np.random.default_rng(5), ROWS).to_csv(path, index=False)
    return path


def _start(session: Path, out_dir: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "inscal_fg.compare", str(session), "--methods", "factor_graph",
         "--quiet", "--json", str(out_dir / "o.json"), "--residuals", str(out_dir / "r.csv")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip


def _complete_or_absent(out_dir: Path) -> None:
    j, r = out_dir / "o.json", out_dir / "r.csv"
    if j.exists():
        json.loads(j.read_text())
    if r.exists():
        assert r.read_text().count("\n") == ROWS + 1  # header + one line per sighting
    assert j.exists() == r.exists(), "one output of the run without the other"


@pytest.fixture(scope="module")
def total_s(big, tmp_path_factory):
    """Wall time of one full run (the kills below happen at fractions of it)."""
    d = tmp_path_factory.mktemp("full")
    t0 = time.perf_counter()
    p = _start(big, d)
    p.communicate(timeout=300)
    assert p.returncode == 0
    _complete_or_absent(d)
    return time.perf_counter() - t0


def test_ctrl_c_exits_130_with_one_line_and_writes_nothing(big, total_s, tmp_path):
    t0 = time.perf_counter()
    p = _start(big, tmp_path)
    time.sleep(0.25 * total_s)  # loading, reading or solving: Ctrl-C is one line in each
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, (p.returncode, err, time.perf_counter() - t0)
    assert err.strip().splitlines() == ["interrupted (Ctrl-C); no output was written"], err
    assert sorted(x.name for x in tmp_path.iterdir()) == []


def test_kill_9_never_leaves_a_partial_output_and_the_next_run_cleans_up(big, total_s, tmp_path):
    total = total_s
    for fraction in (0.4, 0.8, 0.95):
        p = _start(big, tmp_path)
        time.sleep(total * fraction)
        p.kill()  # SIGKILL: nothing can be caught
        p.communicate(timeout=60)
        _complete_or_absent(tmp_path)
    # the next run writing the same outputs removes what killed runs left behind
    p = _start(big, tmp_path)
    p.communicate(timeout=300)
    assert p.returncode == 0
    _complete_or_absent(tmp_path)
    assert leftovers(tmp_path) == []
