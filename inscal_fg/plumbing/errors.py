"""Errors meant for people: one line, naming where the problem is and what to do.

``InputError`` (bad input: exit code 2) and ``EstimationError`` (the estimate could not be
formed: exit code 3). The CLIs catch them and print ``str(err)`` alone, without a traceback.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable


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


_PYTHON_WORDING = (
    (re.compile(r"could not convert string to float: (.*)$"), r"\1 is not a number"),
    (re.compile(r"invalid literal for int\(\) with base \d+: (.*)$"), r"\1 is not a whole number"),
    (
        re.compile(
            r"(?:float|int)\(\) argument must be a string or a (?:real )?number, not '(\w+)'"
        ),
        r"a \1 where a number belongs",
    ),  # fmt: skip
    (re.compile(r"'(\w+)' object is not (?:iterable|subscriptable)"), r"a \1 where a list belongs"),
    (
        re.compile(r"(?:cannot|can't) convert float (?:NaN|infinity) to integer"),
        "not a finite number",
    ),  # fmt: skip
)


def plain(err: BaseException) -> str:
    """The message of a Python exception met while reading a file, in the tool's words:
    ``could not convert string to float: 'abc'`` -> ``'abc' is not a number``, a
    ``KeyError('x')`` -> ``no 'x'``; any other message as it is, on one line."""
    if isinstance(err, KeyError) and err.args:
        return f"no {err.args[0]!r}"
    text = " ".join(str(err).split())
    for pattern, repl in _PYTHON_WORDING:
        text = pattern.sub(repl, text)
    return text


MAX_SHOWN = 60
"""Most characters of a piece of the user's text (a cell, a column name) shown in a message."""


def printable(text: object) -> str:
    """``text`` with every character that is not printable (control characters, line breaks,
    NUL, format characters such as U+202E, unassigned code points) shown as its escape
    (``\\x07``, ``\\n``, ``\\u202e``): a message stays one line and prints nothing raw on a
    terminal."""
    text = str(text)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)


def shortened(text: object, limit: int = MAX_SHOWN) -> str:
    """:func:`printable` of ``text``, at most ``limit`` characters of it shown: a longer text is
    cut with ``...`` and its length said, ``'abc...' (100000 characters)`` for a quoted one."""
    text = str(text)
    if len(text) <= limit:
        return printable(text)
    return f"{printable(text[: max(limit - 3, 1)])}... ({len(text)} characters)"


def quoted(text: object, limit: int = MAX_SHOWN) -> str:
    """The user's ``text`` in quotes for a one-line message: ``repr`` of it (non-printable
    characters escaped), at most ``limit`` characters of it shown, then ``...`` and its length
    (``'EEEE...' (100000 characters)``)."""
    text = str(text)
    if len(text) <= limit:
        return repr(text)
    head = repr(text[: max(limit - 3, 1)])
    return f"{head[:-1]}...{head[-1]} ({len(text)} characters)"


def name_values(
    items: Iterable[str],
    option: str,
    *,
    example: str,
    unit: str = "arcsec",
    placeholder: str = "NUMBER",
    positive: bool = False,
) -> dict[str, float]:
    """``["NAME=NUMBER", ...]`` of a repeatable command-line option -> ``{NAME: NUMBER}``.

    One-line InputError for a malformed item (no ``=``, no name, not a finite number, or not
    positive where ``positive``) and for a name given twice."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        try:
            v = float(value)
        except ValueError:
            v = math.nan
        if not sep or not name or not math.isfinite(v) or (positive and v <= 0):
            kind = "a positive number" if positive else "a number"
            raise InputError(
                f"{option} {item!r}: expected NAME={placeholder} with {placeholder} {kind} in "
                f"{unit}, e.g. {option} {example}"
            )
        if name in out:
            raise InputError(f"{option}: {name} given twice; give it once")
        out[name] = v
    return out
