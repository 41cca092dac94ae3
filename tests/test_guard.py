"""The top-level guard (inscal_fg.guard) and the output sets (inscal_fg.outputs): one line per
error, documented exit codes, no traceback unless asked, outputs all or none, never over an
input or a device node, no temporary file left behind."""

import argparse
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from inscal_fg.errors import EstimationError, InputError

from inscal_fg import guard, outputs

ROOT = Path(__file__).resolve().parents[1]


def _parser():
    p = argparse.ArgumentParser(prog="tool")
    p.add_argument("--n", type=int, default=1)
    return p


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def test_argparse_errors_are_one_line_with_a_pointer_to_help(capsys):
    assert guard.run(_parser(), lambda a: 0, ["--n", "x"]) == 2
    err = _lines(capsys.readouterr().err)
    assert err == ["error: tool: argument --n: 'x' is not a whole number; see tool --help"]
    assert guard.run(_parser(), lambda a: 0, ["--bogus"]) == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err


def test_help_still_prints_and_exits_0(capsys):
    assert guard.run(_parser(), lambda a: 0, ["--help"]) == 0
    out = capsys.readouterr().out
    assert "--debug" in out and "INSCAL_FG_DEBUG" in out


@pytest.mark.parametrize(
    "exc, code", [(InputError("f.csv:3:x: bad; fix"), 2), (EstimationError("no; why"), 3)]
)
def test_known_errors_one_line_with_their_code(capsys, exc, code):
    def body(args):
        raise exc

    assert guard.run(_parser(), body, []) == code
    assert _lines(capsys.readouterr().err) == [f"error: {exc}"]


def test_a_bug_is_one_line_and_the_traceback_only_with_debug(capsys, monkeypatch):
    def body(args):
        return 1 / 0

    monkeypatch.delenv(guard.DEBUG_ENV, raising=False)
    assert guard.run(_parser(), body, []) == 1
    err = _lines(capsys.readouterr().err)
    assert len(err) == 1 and "internal error (ZeroDivisionError" in err[0] and "bug" in err[0]
    assert "--debug" in err[0]
    assert guard.run(_parser(), body, ["--debug"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "ZeroDivisionError" in err
    monkeypatch.setenv(guard.DEBUG_ENV, "1")
    assert guard.run(_parser(), body, []) == 1
    assert "Traceback" in capsys.readouterr().err


def test_ctrl_c_is_exit_130_one_line_and_nothing_written(tmp_path, capsys):
    out = tmp_path / "o.json"

    def body(args):
        outputs.atomic_write_text(out, "{}\n")
        raise KeyboardInterrupt

    assert guard.run(_parser(), body, []) == 130
    assert _lines(capsys.readouterr().err) == ["interrupted (Ctrl-C); no output was written"]
    assert list(tmp_path.iterdir()) == []


def test_library_warnings_become_one_line_each(capsys):
    import warnings

    import numpy as np

    def body(args):
        for _ in range(3):
            np.mean(np.array([]))
        warnings.warn("two\nlines", UserWarning, stacklevel=1)
        return 0

    assert guard.run(_parser(), body, []) == 0
    err = _lines(capsys.readouterr().err)
    assert err[0].startswith("warning: numerical: RuntimeWarning: Mean of empty slice")
    assert "(3 times)" in err[0]
    assert "invalid value encountered" in err[1] and "(3 times)" in err[1]
    assert err[2] == "warning: numerical: UserWarning: two lines"
    assert len(err) == 3


def test_outputs_are_all_or_none(tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.csv"
    b.write_text("old\n")

    def body(args):
        outputs.atomic_write_text(a, "new a\n")
        outputs.atomic_write_text(b, "new b\n")
        raise EstimationError("the solve failed; say why")

    assert guard.run(_parser(), body, []) == 3
    assert not a.exists() and b.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.csv"]

    def good(args):
        outputs.atomic_write_text(a, "new a\n")
        outputs.atomic_write_text(b, "new b\n")
        assert not a.exists()  # nothing moves into place before the run ends
        return 0

    assert guard.run(_parser(), good, []) == 0
    assert a.read_text() == "new a\n" and b.read_text() == "new b\n"
    assert outputs.leftovers(tmp_path) == []
    assert stat.S_IMODE(a.stat().st_mode) == 0o666 & ~_umask()


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_an_output_never_replaces_an_input(tmp_path, capsys):
    inp = tmp_path / "in.csv"
    inp.write_text("data\n")

    def body(args):
        outputs.protect(str(inp))
        outputs.atomic_write_text(tmp_path / "." / "in.csv", "x")
        return 0

    assert guard.run(_parser(), body, []) == 2
    err = _lines(capsys.readouterr().err)
    assert len(err) == 1 and "would overwrite the input" in err[0]
    assert inp.read_text() == "data\n"


def test_a_device_output_is_written_into_not_replaced(capsys):
    def body(args):
        outputs.atomic_write_text("/dev/null", "{}\n")
        return 0

    assert guard.run(_parser(), body, []) == 0
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_disk_names_the_users_path(capsys):
    def body(args):
        outputs.atomic_write_text("/dev/full", "{}\n")
        return 0

    assert guard.run(_parser(), body, []) == 2
    err = _lines(capsys.readouterr().err)
    assert err == [
        "error: /dev/full: cannot write the output (no space left on the device); nothing was "
        "written; free space or choose another path"
    ]


def test_write_errors_name_the_users_path_not_the_temporary_file(tmp_path, capsys):
    import errno

    def body(args):
        def write(tmp):
            Path(tmp).write_text("partial")
            raise OSError(errno.ENOSPC, "No space left on device", tmp)

        outputs.atomic_write(tmp_path / "o.csv", write)
        return 0

    assert guard.run(_parser(), body, []) == 2
    err = _lines(capsys.readouterr().err)
    assert len(err) == 1 and err[0].startswith(f"error: {tmp_path / 'o.csv'}: ")
    assert "no space left" in err[0] and ".tmp" not in err[0]
    assert list(tmp_path.iterdir()) == []


def test_stale_temporary_files_of_dead_processes_are_cleaned_on_the_next_write(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], **_cap())
    pid = int(dead.stdout)
    stale = tmp_path / f".o.json{outputs.TEMP_TAG}{pid}-abc.tmp"
    stale.write_text("half")
    mine = tmp_path / f".o.json{outputs.TEMP_TAG}{os.getppid()}-abc.tmp"  # a live process
    mine.write_text("in use")
    outputs.atomic_write_text(tmp_path / "o.json", "{}\n")
    assert not stale.exists() and mine.exists()
    assert (tmp_path / "o.json").read_text() == "{}\n"


def _cap():
    return {"capture_output": True, "text": True, "check": True}


def test_cli_dispatcher_guards_unknown_commands_in_one_line():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run(
        [sys.executable, "-m", "inscal_fg", "frobnicate"], capture_output=True, text=True, env=env
    )
    assert r.returncode == 2 and len(_lines(r.stderr)) == 1 and "--help" in r.stderr
