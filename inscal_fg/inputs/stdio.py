"""A session read from standard input: the path ``-``.

``compare -``, ``drift -`` and ``apply CAL.json -`` read the session (or the theodolite log)
from standard input. It is read fully, once, before anything is parsed (bounded as a file is:
``INSCAL_FG_MAX_INPUT_BYTES``, :func:`check_input_file`), and then parsed by
the very reader a file goes through, under the name ``<stdin>`` (:data:`STDIN_NAME`), which
errors and warnings give as their file name (``<stdin>:12:theo_az_deg: ...``). Only one input of
a run can be standard input. Outputs named ``-`` go to standard output (:mod:`inscal_fg.outputs`).
"""

from __future__ import annotations

import os
import stat
import sys

from ..model.limits import DEFAULT_MAX_INPUT_BYTES, MAX_INPUT_BYTES_ENV, _env_bound
from ..plumbing.errors import InputError

STDIN = "-"
"""The path that means standard input."""
STDIN_NAME = "<stdin>"
"""The name standard input goes by once read (in messages, the JSON's ``session.file``)."""

_DATA: dict[str, bytes] = {}
"""The bytes read from standard input in this process (read once)."""


def take(what: str = "session") -> str:
    """Read standard input fully (once per process) and return :data:`STDIN_NAME`, the name
    the readers then find its bytes under (:func:`is_stdin`, :func:`data`)."""
    if STDIN_NAME in _DATA:
        return STDIN_NAME
    bound = _env_bound(MAX_INPUT_BYTES_ENV, DEFAULT_MAX_INPUT_BYTES)
    stream = getattr(sys.stdin, "buffer", None)
    if sys.stdin is None or stream is None or sys.stdin.closed:
        raise InputError(f"{STDIN_NAME}: standard input is closed; give the {what} file's path")
    try:
        chunks, size = [], 0
        while size <= bound:
            block = stream.read(min(1 << 20, bound + 1 - size))
            if not block:
                break
            chunks.append(block)
            size += len(block)
    except OSError as err:
        raise InputError(
            f"{STDIN_NAME}: cannot read standard input ({err.strerror or err}); give the {what} "
            "file's path"
        ) from None
    if size > bound:
        raise InputError(
            f"{STDIN_NAME}: more than {bound} bytes on standard input exceed the bound for an "
            f"{what}; split it, or raise the bound with {MAX_INPUT_BYTES_ENV}=N"
        )
    _DATA[STDIN_NAME] = b"".join(chunks)
    return STDIN_NAME


def resolve(path: str | os.PathLike | None, what: str = "session") -> str | None:
    """``path``, or :data:`STDIN_NAME` (standard input read) when it is ``-``."""
    if path is None:
        return None
    p = os.fspath(path)
    return take(what) if p == STDIN else p


def is_stdin(path: str | os.PathLike | None) -> bool:
    """True when ``path`` is the name of standard input read by :func:`take` in this run."""
    return path is not None and os.fspath(path) == STDIN_NAME and STDIN_NAME in _DATA


def data() -> bytes:
    """The bytes of standard input (after :func:`take`)."""
    return _DATA[STDIN_NAME]


def reset() -> None:
    """Forget standard input (a new run in the same process: tests)."""
    _DATA.clear()


def check_input_file(path: str | os.PathLike, what: str = "input") -> None:
    """An input must be a regular file of bounded size: a device (``/dev/zero``, ``/dev/full``)
    or a pipe would be read without end. One-line InputError otherwise (a missing file is left
    to the reader's own message)."""
    where = os.fspath(path)
    if is_stdin(where):  # read already, within the same bound (inscal_fg.stdio)
        return
    try:
        st = os.stat(where)
    except OSError:
        return
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{where}: is a folder; give the {what} file")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(
            f"{where}: not a regular file (a device or a pipe); save the {what} to a file and "
            "give its path"
        )
    bound = _env_bound(MAX_INPUT_BYTES_ENV, DEFAULT_MAX_INPUT_BYTES)
    if st.st_size > bound:
        raise InputError(
            f"{where}: {st.st_size} bytes exceed the bound of {bound} for an {what}; split it, "
            f"or raise the bound with {MAX_INPUT_BYTES_ENV}=N"
        )
