"""The one top-level guard of every command line entry point.

``compare``, ``apply``, ``plan``, ``simulate``, ``drift`` and the ``inscal-fg`` dispatcher run
their work through :func:`run`, which turns everything that can end a run into one line on
stderr and a documented exit code (docs/compare.md, "Exit codes"):

====  ==========================================================================================
0     success
2     bad input or an output that cannot be written (:class:`~inscal_fg.errors.InputError`),
      and bad options (argparse's message in one line, with a pointer to ``--help``)
3     the estimate could not be formed (:class:`~inscal_fg.errors.EstimationError`), or the run
      ran out of memory
4     ``--strict``: a model check failed (the outputs are written)
1     anything else: a bug; one line saying so, the traceback only with ``--debug`` or the
      environment variable ``INSCAL_FG_DEBUG=1``
130   interrupted (Ctrl-C); 143 terminated (SIGTERM): one line, no output written
====  ==========================================================================================

Standard output closed by its reader (``| head -1``) ends the run quietly: no traceback, no
message, the status it had (0 when the closed pipe interrupted the table; the file outputs are
still written).

All outputs of a run are written as one unit (:mod:`inscal_fg.outputs`): committed only when
the run ends with 0 or 4, else removed. Warnings that numpy, ERFA or GTSAM send through
Python's :mod:`warnings` are caught and printed as the tool's own ``warning: numerical:`` lines,
one per distinct message (with its count), so no library's multi-line warning reaches the user;
after an error (exit 1, 2, 3) only the error's line is printed (all of them with ``--debug``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import sys
import threading
import traceback
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from .. import __version__
from ..inputs import stdio
from . import outputs
from .errors import EstimationError, InputError

DEBUG_ENV = "INSCAL_FG_DEBUG"
EXIT_OK, EXIT_BUG, EXIT_INPUT, EXIT_ESTIMATION, EXIT_STRICT = 0, 1, 2, 3, 4
EXIT_INTERRUPTED, EXIT_TERMINATED = 130, 143
COMMIT_CODES = (EXIT_OK, EXIT_STRICT)
"""Exit codes after which the run's outputs are written."""


class UsageError(InputError):
    """A bad command line (argparse's complaint), exit code 2."""


class Terminated(BaseException):
    """SIGTERM arrived (raised in the main thread so outputs are cleaned up)."""


def one_line(text: Any) -> str:
    """``text`` with line breaks folded, so a message stays one line."""
    return " ".join(str(text).split())


def debug_wanted(argv: Sequence[str]) -> bool:
    return "--debug" in argv or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


_ARGPARSE_TYPE = re.compile(r"invalid (float|int) value: ('.*')")
"""argparse's wording of an option's bad number (``type=float``), put in the tool's words."""
_KIND = {"float": "a number", "int": "a whole number"}


def prepare(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--debug`` and make the parser's errors one-line :class:`UsageError` s."""
    if "--debug" not in parser._option_string_actions:
        parser.add_argument(
            "--debug",
            action="store_true",
            help=f"show the traceback of an internal error (also: {DEBUG_ENV}=1)",
        )

    def error(message: str) -> None:
        text = _ARGPARSE_TYPE.sub(lambda m: f"{m[2]} is not {_KIND[m[1]]}", one_line(message))
        raise UsageError(f"{parser.prog}: {text}; see {parser.prog} --help")

    parser.error = error  # type: ignore[method-assign]
    return parser


def _bug_line(err: BaseException, debug: bool) -> str:
    first = one_line(err)[:300]
    what = f"{type(err).__name__}: {first}" if first else type(err).__name__
    more = (
        "the traceback is above"
        if debug
        else f"rerun with --debug (or {DEBUG_ENV}=1) for the traceback"
    )
    return (
        f"error: internal error ({what}); this is a bug in inscal_fg {__version__}, please "
        f"report it with the command line; {more}"
    )


@contextlib.contextmanager
def _sigterm_raises():
    """SIGTERM -> :class:`Terminated` in the main thread (so the outputs are rolled back)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        _SIGNALLED.add("SIGTERM")
        raise Terminated()

    def on_int(signum, frame):
        # remembered: an extension module whose import is interrupted turns the
        # KeyboardInterrupt into "ImportError: initialization failed"
        _SIGNALLED.add("SIGINT")
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
        old_int = signal.signal(signal.SIGINT, on_int)
    except (ValueError, OSError):
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)


def _print_warnings(caught: list[warnings.WarningMessage]) -> None:
    counts: dict[str, int] = {}
    for w in caught:
        key = f"{type(w.message).__name__ if isinstance(w.message, Warning) else 'Warning'}: "
        key += one_line(w.message)
        counts[key] = counts.get(key, 0) + 1
    for key, n in counts.items():
        times = f" ({n} times)" if n > 1 else ""
        print(f"warning: numerical: {key}{times}", file=sys.stderr)


_HELD: list[str] = []
"""Warnings of the reading (:func:`hold_warning`), printed once the run goes on."""


def hold_warning(text: str) -> None:
    """Keep a read-time warning (``warning: TEXT``) until the inputs are all accepted
    (:func:`release_warnings`): a run that then ends in an error prints only the error's line.
    Unreleased warnings are printed at the end of a run that succeeds (exit 0 or 4)."""
    _HELD.append(text)


def release_warnings() -> None:
    """Print the held warnings (the inputs are accepted: the run goes on)."""
    while _HELD:
        print(f"warning: {_HELD.pop(0)}", file=sys.stderr)


_DEPTH = threading.local()
_SIGNALLED: set[str] = set()
"""Signals received during the current run (an exception after one is the interruption's)."""


def run(
    parser: argparse.ArgumentParser | None,
    body: Callable[[Any], int | None],
    argv: Sequence[str] | None = None,
) -> int:
    """Parse ``argv`` with ``parser`` and run ``body(args)`` under the guard (no parser:
    ``body(argv)``); returns the exit code and never raises."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug_wanted(argv)
    if parser is not None:
        prepare(parser)
    depth = getattr(_DEPTH, "n", 0)
    _DEPTH.n = depth + 1
    if depth == 0:
        _SIGNALLED.clear()
        _HELD.clear()

        stdio.reset()  # standard input is read afresh by each run (inscal_fg.stdio)
    try:
        with (
            _sigterm_raises() if depth == 0 else contextlib.nullcontext(),
            warnings.catch_warnings(record=True) as caught,
            outputs.transaction() as tx,
        ):
            warnings.simplefilter("always")
            code = _guarded(parser, body, argv, debug, tx)
            if code in COMMIT_CODES or debug:  # after an error, its one line says what matters
                release_warnings()
                _print_warnings(caught)
            _HELD.clear()
            return code
    finally:
        _DEPTH.n = depth


def _silence_stdout() -> None:
    """Standard output's reader has gone (a closed pipe): point file descriptor 1 at the null
    device, so neither a later write nor the interpreter's final flush complains."""
    with contextlib.suppress(OSError, ValueError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _guarded(parser, body, argv, debug, tx) -> int:
    try:
        if parser is None:
            args = argv
        else:
            try:
                args = parser.parse_args(argv)
            except SystemExit as exc:  # --help / --version
                return exc.code if isinstance(exc.code, int) else 0
        code = body(args)
        code = EXIT_OK if code is None else int(code)
        try:
            sys.stdout.flush()  # a closed pipe is found here, not at the interpreter's exit
        except BrokenPipeError:
            _silence_stdout()
        if code in COMMIT_CODES:
            try:
                tx.commit()
            except outputs.StdoutClosed:  # `--json - | head -1`: the reader had enough
                _silence_stdout()
        return code
    except (InputError, EstimationError) as err:
        if debug:
            traceback.print_exc()
        print(f"error: {one_line(err)}", file=sys.stderr)
        return err.exit_code
    except BrokenPipeError:  # the table piped into `head`: the staged outputs are complete
        _silence_stdout()
        try:
            tx.commit()
        except outputs.StdoutClosed:
            pass
        except InputError as err:
            print(f"error: {one_line(err)}", file=sys.stderr)
            return err.exit_code
        return EXIT_OK
    except KeyboardInterrupt:
        tx.rollback()
        print("interrupted (Ctrl-C); no output was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Terminated:
        tx.rollback()
        print("terminated (SIGTERM); no output was written", file=sys.stderr)
        return EXIT_TERMINATED
    except MemoryError:
        tx.rollback()
        print(
            "error: out of memory; give a smaller session, fewer random-walk knots (--knot-s) "
            "or run on a machine with more memory",
            file=sys.stderr,
        )
        return EXIT_ESTIMATION
    except OSError as err:  # reading an input, a device, ...
        if debug:
            traceback.print_exc()
        where = f"{err.filename}: " if getattr(err, "filename", None) else ""
        print(f"error: {where}{one_line(err.strerror or err)}; check the path", file=sys.stderr)
        return EXIT_INPUT
    except SystemExit as exc:  # a body that calls sys.exit
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else EXIT_INPUT)
        if isinstance(exc.code, str):
            print(f"error: {one_line(exc.code)}", file=sys.stderr)
        if code in COMMIT_CODES:
            tx.commit()
        return code
    except Exception as err:
        if debug:
            traceback.print_exc()
        if _SIGNALLED:  # an exception raised by the interruption, not a bug
            tx.rollback()
            what = "interrupted (Ctrl-C)" if "SIGINT" in _SIGNALLED else "terminated (SIGTERM)"
            print(f"{what}; no output was written", file=sys.stderr)
            return EXIT_INTERRUPTED if "SIGINT" in _SIGNALLED else EXIT_TERMINATED
        print(_bug_line(err, debug), file=sys.stderr)
        return EXIT_BUG
