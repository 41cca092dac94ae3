"""Writing outputs: every file of a run as one unit (all or none), never over an input.

Each output is first written completely to a hidden temporary file beside it
(``.NAME.inscal-PID-XXXX.tmp``, same folder, so the final rename is atomic on one file system).
Inside a :func:`transaction` (every command line entry point opens one, see
:mod:`inscal_fg.guard`) nothing is renamed until the run has succeeded: on an error, an
interruption (Ctrl-C, SIGTERM) or a bug every temporary file is removed and no output of the
run appears, and an output that existed before is left as it was. Outside a transaction,
:func:`atomic_write` commits at once (one file, atomically).

Rules every write follows:

- an output path that names an input of the run (:func:`protect`) is refused;
- an existing output that is not a regular file (a device such as ``/dev/null`` or
  ``/dev/stdout``, a named pipe) is written *into*, never replaced by a regular file; a
  symbolic link is followed, so the link stays and its target is replaced;
- a folder, a missing parent folder, a full disk or a permission problem is a one-line
  :class:`~inscal_fg.errors.InputError` naming the user's path (never the temporary file);
- ``-`` is standard output (:data:`STDOUT`), and so is any path that names the file or pipe
  that standard output already is (``/dev/stdout``, ``/proc/self/fd/1``): the output is staged
  like any other and copied into file descriptor 1 when the run commits (so an error still
  writes nothing); only one output of a run may go there (:func:`check_paths`); a reader that
  goes away (``| head -1``) ends the copy quietly (:class:`StdoutClosed`);
- an empty output path is refused (:func:`check_paths`, and :meth:`Transaction.stage`);
- a ``kill -9`` cannot be caught: its temporary files stay behind, and the next run that
  writes the same output removes those of processes that no longer exist. (A kill in the
  microseconds between the final renames can leave one new output beside an old one; each
  file is complete.)
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import json
import math
import os
import re
import shutil
import stat
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

TEMP_TAG = ".inscal-"
"""Temporary files are ``.NAME.inscal-PID-RANDOM.tmp`` beside the output ``NAME``."""


STDOUT = "-"
"""The output path that means standard output (and the session path that means standard input,
:mod:`inscal_fg.stdio`)."""


class StdoutClosed(Exception):
    """Standard output was closed by its reader (a broken pipe) while an output was copied into
    it: not an error of the run (:mod:`inscal_fg.guard` ends it quietly, exit status kept)."""


class OutputError(InputError, OSError):
    """An output cannot be written (exit code 2); the message names the user's path. Also an
    ``OSError``, so callers that catch the file system's errors still catch it."""


def _why(err: OSError) -> str:
    if err.errno == errno.ENOSPC:
        return "no space left on the device"
    if err.errno == errno.EDQUOT:
        return "disk quota exceeded"
    return (err.strerror or str(err)).lower()


def _fail(user: str, err: OSError, fix: str) -> OutputError:
    return OutputError(f"{user}: cannot write the output ({_why(err)}); nothing was written; {fix}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def clean_stale(folder: str | os.PathLike, name: str) -> list[str]:
    """Remove the temporary files of output ``name`` in ``folder`` left by processes that no
    longer run (a ``kill -9`` in the middle of a write); returns the removed paths."""
    pattern = re.compile(re.escape(f".{name}{TEMP_TAG}") + r"(\d+)-[^/]*\.tmp$")
    removed = []
    try:
        entries = os.listdir(folder)
    except OSError:
        return removed
    for entry in entries:
        m = pattern.match(entry)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            p = os.path.join(folder, entry)
            with contextlib.suppress(OSError):
                os.unlink(p)
                removed.append(p)
    return removed


def _same_file(a: str, b: str) -> bool:
    """The same file by identity (device and inode: a hard or symbolic link, ``./a``), else the
    same resolved path (a file that does not exist yet)."""
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return os.path.realpath(a) == os.path.realpath(b)


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """:func:`_same_file` for callers outside this module (``-`` is never a file)."""
    a, b = os.fspath(a), os.fspath(b)
    if STDOUT in (a, b):
        return a == b
    return _same_file(a, b)


def to_stdout(path: str | os.PathLike | None) -> bool:
    """True when writing ``path`` writes standard output: ``-``, or a path whose file is the one
    file descriptor 1 already is (``/dev/stdout`` when stdout is a pipe, a terminal or a file)."""
    if path is None:
        return False
    p = os.fspath(path)
    if p == STDOUT:
        return True
    if not p:
        return False
    try:
        a, b = os.stat(p), os.fstat(1)
    except (OSError, ValueError):
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def check_paths(
    options: dict[str, str | os.PathLike | None],
    *,
    no_stdout: tuple[str, ...] = (),
) -> None:
    """Refuse, before any work, an output option given an empty path, a ``-`` (standard output)
    for an option in ``no_stdout`` (figures: binary; a device path such as ``/dev/stdout`` is
    written into, as asked), and more than one output going to standard output; one-line
    :class:`OutputError` s naming the options."""
    going = []
    for opt, p in options.items():
        if p is None:
            continue
        text = os.fspath(p)
        if not text.strip():
            raise OutputError(f"{opt}: the output path is empty; give a file name (or - for "
                              "standard output)")  # fmt: skip
        if to_stdout(text):
            if opt in no_stdout and text == STDOUT:
                raise OutputError(
                    f"{opt} {text}: a figure is not written to standard output; give a file "
                    "name such as OUT.png"
                )
            going.append(opt)
    if len(going) > 1:
        raise OutputError(
            f"{' and '.join(going)} both go to standard output; only one output can, give the "
            "other a file name"
        )


@dataclass
class _Staged:
    user: str  # the path as the user gave it (for messages)
    target: str  # where it goes (symlinks followed)
    tmp: str
    device: bool  # write into target (a device or pipe) instead of replacing it


@dataclass
class Transaction:
    """The outputs of one run: staged to temporary files, renamed into place by
    :meth:`commit`, removed by :meth:`rollback`."""

    inputs: list[str] = field(default_factory=list)
    staged: list[_Staged] = field(default_factory=list)

    def protect(self, *paths: str | os.PathLike | None) -> None:
        self.inputs += [os.fspath(p) for p in paths if p is not None]

    def stage(self, path: str | os.PathLike, write: Callable[[str], None]) -> None:
        user = os.fspath(path)
        if not user.strip():
            raise OutputError("an output path is empty; give a file name")
        stdout = to_stdout(user)
        for inp in self.inputs:
            if user != STDOUT and os.path.exists(inp) and _same_file(user, inp):
                raise OutputError(
                    f"{user}: this output would overwrite the input {inp}; choose another path"
                )
        if stdout:
            for s in self.staged:
                if s.target == STDOUT and s.user != user:
                    raise OutputError(
                        f"{s.user} and {user} both go to standard output; only one output can, "
                        "give the other a file name"
                    )
            target, device = STDOUT, True
        else:
            target, device = self._target(user)
        folder = os.path.dirname(target) or "."
        if not os.path.isdir(folder):
            raise OutputError(
                f"{user}: folder {os.path.dirname(user) or folder} does not exist; create it or "
                "choose another path"
            )
        for s in list(self.staged):  # the same output written twice: the last one counts
            if s.target == target:
                self._remove(s)
                self.staged.remove(s)
        name = os.path.basename(target)
        tmp_dir = tempfile.gettempdir() if device else folder
        if not device:
            clean_stale(folder, name)
        try:
            fd, tmp = tempfile.mkstemp(
                prefix=f".{name}{TEMP_TAG}{os.getpid()}-", suffix=".tmp", dir=tmp_dir
            )
            os.close(fd)
        except OSError as err:
            raise _fail(user, err, "choose another path") from None
        entry = _Staged(user, target, tmp, device)
        self.staged.append(entry)  # registered first: a failure or interrupt below removes it
        try:
            write(tmp)
        except OSError as err:
            raise _fail(user, err, "free space or choose another path") from None

    @staticmethod
    def _target(user: str) -> tuple[str, bool]:
        """Where ``user`` is written and whether into an existing non-regular file. A device or a
        pipe is written into at the path given (``/dev/stdout`` resolves to a ``pipe:[N]`` name
        that does not exist), a regular file is replaced at its resolved path."""
        if not os.path.lexists(user):
            return os.path.realpath(user), False
        try:
            st = os.stat(user)  # the kernel follows every link, /proc/self/fd/N ones too
        except OSError as err:
            raise _fail(user, err, "check the path") from None
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{user}: is a folder; give a file name for this output")
        if not stat.S_ISREG(st.st_mode):
            return user, True
        return os.path.realpath(user), False

    def commit(self) -> None:
        """Move every staged file into place (devices and pipes: copy into them)."""
        umask = os.umask(0)
        os.umask(umask)
        closed = False
        try:  # devices and pipes first: a failure there leaves every file output untouched
            for s in sorted(self.staged, key=lambda s: not s.device):
                try:
                    if s.target == STDOUT:
                        _copy_to_stdout(s.tmp)
                        os.unlink(s.tmp)
                    elif s.device:
                        with open(s.tmp, "rb") as src, open(s.target, "wb") as dst:
                            shutil.copyfileobj(src, dst)
                        os.unlink(s.tmp)
                    else:
                        os.chmod(s.tmp, 0o666 & ~umask)  # mkstemp makes 0600
                        os.replace(s.tmp, s.target)
                except BrokenPipeError:
                    closed = True  # the reader went away: the other outputs are still written
                except OSError as err:
                    raise _fail(s.user, err, "free space or choose another path") from None
        finally:
            self.rollback()
        if closed:
            raise StdoutClosed()

    def rollback(self) -> None:
        """Remove every temporary file not yet moved into place."""
        for s in self.staged:
            self._remove(s)
        self.staged.clear()

    @staticmethod
    def _remove(s: _Staged) -> None:
        with contextlib.suppress(OSError):
            os.unlink(s.tmp)


def stdout_taken(options: dict[str, str | os.PathLike | None]) -> bool:
    """True when one of the run's output options goes to standard output (:func:`to_stdout`):
    the command then prints no table or report text (it would be mixed into that output)."""
    return any(to_stdout(p) for p in options.values())


@contextlib.contextmanager
def human_text_off(off: bool) -> Iterator[None]:
    """With ``off``: what the block prints on standard output (the human text) is dropped, so
    that an output going to standard output stays clean; stderr is untouched."""
    if not off:
        yield
        return

    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        yield
    sys.stdout.flush()


def _copy_to_stdout(tmp: str) -> None:
    """Copy the staged file ``tmp`` into standard output (after any text already printed)."""

    sys.stdout.flush()
    out = getattr(sys.stdout, "buffer", None)
    with open(tmp, "rb") as src:
        if out is None:  # a text-only stream (a test's capture)
            sys.stdout.write(src.read().decode("utf-8"))
        else:
            shutil.copyfileobj(src, out)
    sys.stdout.flush()


_CURRENT: contextvars.ContextVar[Transaction | None] = contextvars.ContextVar(
    "inscal_fg_outputs", default=None
)


@contextlib.contextmanager
def transaction() -> Iterator[Transaction]:
    """Collect the outputs written inside; the caller commits (``tx.commit()``). Whatever was
    not committed when the block ends (error, interrupt, or no commit) is removed."""
    tx = Transaction()
    token = _CURRENT.set(tx)
    try:
        yield tx
    finally:
        _CURRENT.reset(token)
        tx.rollback()


def protect(*paths: str | os.PathLike | None) -> None:
    """Declare the inputs of the current run: no output may overwrite them."""
    tx = _CURRENT.get()
    if tx is not None:
        tx.protect(*paths)


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> None:
    """Call ``write(tmp_path)`` for a temporary file beside ``path`` and move it into place with
    ``os.replace``: at once, or at the end of the current :func:`transaction`."""
    tx = _CURRENT.get()
    if tx is not None:
        tx.stage(path, write)
        return
    with transaction() as one:
        one.stage(path, write)
        one.commit()


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8, ``\\n`` kept as given) to ``path`` with :func:`atomic_write`."""

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            f.write(text)

    atomic_write(path, write)


def leftovers(folder: str | os.PathLike) -> list[Path]:
    """Temporary files of this package in ``folder`` (for tests and the fuzz benchmark)."""
    return sorted(p for p in Path(folder).rglob(f".*{TEMP_TAG}*.tmp"))


def _jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays converted, non-finite floats -> None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.datetime64):
        return str(obj)
    return obj


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write a JSON object atomically (NaN/inf become null; 2-space indent)."""
    atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n")
