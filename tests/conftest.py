"""Every result JSON a test produces follows inscal_fg/data/result.schema.json.

``compare`` writes its result object through one writer (:func:`inscal_fg.report.write_result`,
``--json FILE`` and ``--json -``, one session or a joint run), which validates it against the
schema when ``INSCAL_FG_CHECK_SCHEMA`` is set. This file sets it, before any test runs, to a log
file of this test process: runs in this process and in the subprocesses the CLI tests start
(which inherit the environment) then validate what they write, exit 1 on a violation (nothing
written), and append the violation to the log. A test during which the log grew fails, even when
it did not look at the exit code or never read the JSON. A test that means to produce a
violation requests ``result_schema_guard`` and calls its ``accept()``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

SCHEMA_ENV = "INSCAL_FG_CHECK_SCHEMA"  # inscal_fg.report.CHECK_SCHEMA_ENV (not imported here:
# importing the package in every test would hide what a test of lazy imports measures)

_fd, _log = tempfile.mkstemp(prefix="inscal_fg_schema_", suffix=".log")
os.close(_fd)
SCHEMA_LOG = Path(_log)
os.environ[SCHEMA_ENV] = str(SCHEMA_LOG)


class SchemaGuard:
    """The violations written to the log during one test."""

    def __init__(self, log: Path) -> None:
        self.log = log
        self.start = log.stat().st_size

    def new(self) -> list[str]:
        with open(self.log, encoding="utf-8") as f:
            f.seek(self.start)
            return [ln for ln in f.read().splitlines() if ln]

    def accept(self) -> list[str]:
        """The violations so far, taken as expected (they no longer fail the test)."""
        got = self.new()
        self.start = self.log.stat().st_size
        return got


@pytest.fixture(autouse=True)
def result_schema_guard():
    os.environ[SCHEMA_ENV] = str(SCHEMA_LOG)  # a test that cleared the environment gets it back
    guard = SchemaGuard(SCHEMA_LOG)
    yield guard
    bad = guard.new()
    if bad:
        pytest.fail(
            "a result JSON written during this test does not follow the schema:\n  "
            + "\n  ".join(bad),
            pytrace=False,
        )


def pytest_unconfigure(config):
    SCHEMA_LOG.unlink(missing_ok=True)
