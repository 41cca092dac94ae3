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
- a ``kill -9`` cannot be caught: its temporary files stay behind, and the next run that
  writes the same output removes those of processes that no longer exist. (A kill in the
  microseconds between the final renames can leave one new output beside an old one; each
  file is complete.)
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError

TEMP_TAG = ".inscal-"
"""Temporary files are ``.NAME.inscal-PID-RANDOM.tmp`` beside the output ``NAME``."""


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
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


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
        if not user:
            raise OutputError("an output path is empty; give a file name")
        for inp in self.inputs:
            if os.path.exists(inp) and _same_file(user, inp):
                raise OutputError(
                    f"{user}: this output would overwrite the input {inp}; choose another path"
                )
        target = os.path.realpath(user)
        device = False
        if os.path.lexists(user):
            try:
                st = os.stat(target)
            except OSError as err:
                raise _fail(user, err, "check the path") from None
            if stat.S_ISDIR(st.st_mode):
                raise OutputError(f"{user}: is a folder; give a file name for this output")
            device = not stat.S_ISREG(st.st_mode)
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

    def commit(self) -> None:
        """Move every staged file into place (devices and pipes: copy into them)."""
        umask = os.umask(0)
        os.umask(umask)
        try:  # devices and pipes first: a failure there leaves every file output untouched
            for s in sorted(self.staged, key=lambda s: not s.device):
                try:
                    if s.device:
                        with open(s.tmp, "rb") as src, open(s.target, "wb") as dst:
                            shutil.copyfileobj(src, dst)
                        os.unlink(s.tmp)
                    else:
                        os.chmod(s.tmp, 0o666 & ~umask)  # mkstemp makes 0600
                        os.replace(s.tmp, s.target)
                except OSError as err:
                    raise _fail(s.user, err, "free space or choose another path") from None
        finally:
            self.rollback()

    def rollback(self) -> None:
        """Remove every temporary file not yet moved into place."""
        for s in self.staged:
            self._remove(s)
        self.staged.clear()

    @staticmethod
    def _remove(s: _Staged) -> None:
        with contextlib.suppress(OSError):
            os.unlink(s.tmp)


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
