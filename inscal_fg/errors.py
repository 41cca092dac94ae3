"""Errors meant for people: one line, naming where the problem is and what to do.

``InputError`` (bad input: exit code 2) and ``EstimationError`` (the estimate could not be
formed: exit code 3). The CLIs catch them and print ``str(err)`` alone, without a traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input. The message is one line: ``FILE:ROW:COLUMN: what is wrong; what to do``."""

    exit_code = 2


class EstimationError(RuntimeError):
    """The estimate could not be formed (divergence, NaN, no usable sightings); says why."""

    exit_code = 3


def located(file: str | None, row: int | None, column: str | None, what: str, fix: str) -> str:
    """Format ``FILE:ROW:COLUMN: what; fix`` leaving out the parts that are unknown."""
    where = ":".join(str(p) for p in (file, row, column) if p is not None)
    return f"{where}: {what}; {fix}" if where else f"{what}; {fix}"
