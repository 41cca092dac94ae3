"""Unix habits (issue 25): ``-`` for standard input and output in every command, a closed pipe
ends quietly, one console script with every command, ``--help`` named as called, files
compared by identity, and the small defects of the CLI's wording."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import inscal_fg
from inscal_fg import _paths, cli

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
ENV.pop("INSCAL_FG_DEBUG", None)


def run(*args: str, module: str = "inscal_fg.compare", stdin: bytes | None = None):
    """One command in a child process (bytes in, text out)."""
    r = subprocess.run(
        [sys.executable, "-m", module, *args], input=stdin, capture_output=True, env=ENV
    )
    return subprocess.CompletedProcess(
        r.args, r.returncode, r.stdout.decode("utf-8"), r.stderr.decode("utf-8")
    )


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("unix")
    out = d / "s.csv"
    r = run("--scenario", "paper", "--n", "300", "--seed", "3", "--out", str(out),
            module="inscal_fg.simulate")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------------------------
# '-': standard input and standard output
# --------------------------------------------------------------------------------------------
def test_session_from_stdin_and_json_to_stdout(session, tmp_path):
    """``compare - --json -``: the session read from standard input (named <stdin>), the JSON
    alone on standard output (no table), the same numbers as from the file."""
    r = run("-", "--methods", "factor_graph", "--json", "-", "--no-truth",
            stdin=session.read_bytes())  # fmt: skip
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)  # nothing but the JSON on stdout
    assert obj["session"]["file"] == "<stdin>" and obj["session"]["rows"] == 300
    ref = tmp_path / "ref.json"
    r2 = run(str(session), "--methods", "factor_graph", "--json", str(ref), "--no-truth",
             "--quiet")  # fmt: skip
    assert r2.returncode == 0, r2.stderr
    fg_ref = json.loads(ref.read_text())["estimators"]["factor_graph"]["params"]
    assert obj["estimators"]["factor_graph"]["params"] == fg_ref


def test_stdin_errors_name_stdin(session):
    lines = session.read_text().splitlines()
    cells = lines[5].split(",")
    cells[2] = "abc"
    lines[5] = ",".join(cells)
    r = run("-", "--methods", "factor_graph", stdin=("\n".join(lines) + "\n").encode())
    assert r.returncode == 2
    assert one_error_line(r.stderr).startswith("error: <stdin>:6:"), r.stderr


def test_json_to_dev_stdout_through_a_pipe(session):
    """``--json /dev/stdout``: written into the pipe (it was exit 2: the temporary file beside
    /dev/stdout, a ``pipe:[N]`` name that does not exist), and the table is not mixed in."""
    r = run(str(session), "--methods", "factor_graph", "--json", "/dev/stdout", "--no-truth")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["session"]["rows"] == 300


@pytest.mark.parametrize("output", [["--residuals", "-"], ["--json", "/dev/stdout"], []])
def test_closed_pipe_ends_quietly(session, output):
    """``... | head -0``: the reader has gone before the output (or the table) is written; the
    run ends with exit 0, no traceback, no complaint."""
    p = subprocess.Popen(
        [sys.executable, "-m", "inscal_fg.compare", str(session), "--methods", "factor_graph",
         "--no-truth", *output],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV,
    )  # fmt: skip
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # the reader goes away at once
    err = p.stderr.read().decode()
    assert p.wait(timeout=300) == 0, err
    assert "Traceback" not in err and "Exception ignored" not in err and "error" not in err


def test_simulate_to_stdout_then_apply_from_stdin_to_stdout(session, tmp_path):
    """``simulate --out -`` writes the session CSV alone; ``apply CAL - --out -`` reads the log
    from standard input and writes the corrected CSV alone (no 'wrote ...' line)."""
    r = run("--scenario", "paper", "--n", "300", "--seed", "3", "--out", "-",
            module="inscal_fg.simulate")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout == session.read_text()  # the same bytes the file run wrote
    assert list(tmp_path.iterdir()) == []
    cal = tmp_path / "cal.json"
    r = run(str(session), "--methods", "factor_graph", "--save-calibration", str(cal), "--quiet",
            "--no-truth")  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = run(str(cal), "-", "--out", "-", module="inscal_fg.apply", stdin=session.read_bytes())
    assert r.returncode == 0, r.stderr
    head = r.stdout.splitlines()
    assert len(head) == 301 and "level_az_deg" in head[0] and "wrote" not in r.stdout


@pytest.mark.parametrize(
    "argv",
    [
        ["--json", "-", "--residuals", "-"],
        ["--json", "-", "--report", "/dev/stdout"],
    ],
)
def test_two_outputs_to_stdout_refused(session, tmp_path, capsys, argv):
    from inscal_fg.compare import main

    assert main([str(session), "--methods", "factor_graph", *argv]) == 2
    err = capsys.readouterr()
    assert "standard output" in one_error_line(err.err) and err.out == ""


@pytest.mark.parametrize(
    "module, argv, option",
    [
        ("compare", ["SESSION", "--report", ""], "--report"),
        ("compare", ["SESSION", "--json", " "], "--json"),
        ("compare", ["SESSION", "--residuals", ""], "--residuals"),
        ("compare", ["SESSION", "--save-calibration", ""], "--save-calibration"),
        ("compare", ["SESSION", "--save-tpoint-model", ""], "--save-tpoint-model"),
        ("compare", ["SESSION", "--plot", ""], "--plot"),
        ("drift", ["SESSION", "--json", ""], "--json"),
        ("drift", ["SESSION", "--series", ""], "--series"),
        ("plan", ["--json", ""], "--json"),
        ("history", ["CAL", "--json", ""], "--json"),
        ("history", ["CAL", "--plot", ""], "--plot"),
        ("apply", ["CAL", "SESSION", "--out", ""], "--out"),
        ("simulate", ["--out", ""], "--out"),
        ("calibration", ["CAL", "--tpoint-model", ""], "--tpoint-model"),
    ],
)
def test_empty_output_path_is_bad_input(session, tmp_path, capsys, module, argv, option):
    """``--report ""`` exited 0 and wrote nothing: an empty output path is exit 2, one line."""
    cal = tmp_path / "cal.json"
    cal.write_text("{}")
    words = [str(session) if a == "SESSION" else str(cal) if a == "CAL" else a for a in argv]
    main = importlib.import_module(f"inscal_fg.{module}").main
    assert main(words) == 2
    line = one_error_line(capsys.readouterr().err)
    assert option in line and "empty" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]


@pytest.mark.parametrize("module, option", [("compare", "--plot"), ("history", "--plot")])
def test_figure_to_stdout_refused(session, tmp_path, capsys, module, option):
    cal = tmp_path / "cal.json"
    cal.write_text("{}")
    first = str(session) if module == "compare" else str(cal)
    main = importlib.import_module(f"inscal_fg.{module}").main
    assert main([first, option, "-"]) == 2
    assert "a figure is not written to standard output" in one_error_line(capsys.readouterr().err)


# --------------------------------------------------------------------------------------------
# Files by identity
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("link", ["hard", "symbolic"])
def test_the_same_session_through_a_link_is_refused(session, tmp_path, capsys, link):
    from inscal_fg.compare import main

    a = tmp_path / "a.csv"
    a.write_bytes(session.read_bytes())
    alias = tmp_path / "alink.csv"
    (os.link if link == "hard" else os.symlink)(a, alias)
    assert main([str(a), str(alias), "--quiet"]) == 2
    assert "same session" in one_error_line(capsys.readouterr().err)


def test_output_hard_linked_to_an_input_is_refused(session, tmp_path, capsys):
    from inscal_fg.compare import main

    a = tmp_path / "a.csv"
    a.write_bytes(session.read_bytes())
    os.link(a, tmp_path / "out.json")
    before = a.read_bytes()
    assert main([str(a), "--json", str(tmp_path / "out.json"), "--quiet"]) == 2
    assert "overwrite the input" in one_error_line(capsys.readouterr().err)
    assert a.read_bytes() == before


def test_apply_output_hard_linked_to_the_log_is_refused(session, tmp_path, capsys):
    from inscal_fg.apply import main

    log = tmp_path / "log.csv"
    log.write_bytes(session.read_bytes())
    out = tmp_path / "out.csv"
    os.link(log, out)
    cal = tmp_path / "cal.json"
    cal.write_text("{}")
    assert main([str(cal), str(log), "--out", str(out)]) == 2
    assert "overwrite" in one_error_line(capsys.readouterr().err)
    assert log.read_bytes() == session.read_bytes()


def test_same_file_helpers_by_identity(tmp_path):
    from inscal_fg.joint_calibration import same_file

    a = tmp_path / "a.json"
    a.write_text("{}")
    os.link(a, tmp_path / "b.json")
    assert same_file(str(a), str(tmp_path / "b.json"))
    assert not same_file(str(a), str(tmp_path / "c.json"))


# --------------------------------------------------------------------------------------------
# One console script; --help names itself as called
# --------------------------------------------------------------------------------------------
def test_every_command_module_is_a_subcommand():
    """Every module with a ``main`` run as ``python -m inscal_fg.NAME`` is in the dispatcher
    (``calibration`` was missing)."""
    skip = {"cli", "__main__", "terms"}  # the dispatcher itself; terms writes the docs' table
    commands = set()
    for name, folder in _paths.FOLDER_OF.items():  # every module, by its flat name
        if name in skip:
            continue
        src = Path(inscal_fg.__path__[0], folder, f"{name}.py")
        text = src.read_text() if src.is_file() else ""
        if "\ndef main(" in text and 'if __name__ == "__main__":' in text:
            commands.add(name)
    assert "calibration" in commands
    assert commands == {m.split(".")[1] for m, _ in cli.COMMANDS.values()}
    assert set(cli.COMMANDS) == commands


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_help_names_the_command_as_called(command, capsys):
    assert cli.main([command, "--help"]) == 0
    assert capsys.readouterr().out.startswith(f"usage: inscal-fg {command} ")
    main = importlib.import_module(f"inscal_fg.{command}").main
    assert main(["--help"]) == 0
    assert capsys.readouterr().out.startswith(f"usage: python -m inscal_fg.{command} ")
    assert cli.main([command, "--help"], prog="python -m inscal_fg") == 0
    assert capsys.readouterr().out.startswith(f"usage: python -m inscal_fg {command} ")


def test_python_dash_m_package_names_itself():
    r = run("calibration", "--help", module="inscal_fg")
    assert r.returncode == 0 and r.stdout.startswith("usage: python -m inscal_fg calibration ")


# --------------------------------------------------------------------------------------------
# Wording and order of messages
# --------------------------------------------------------------------------------------------
def test_read_time_warnings_do_not_precede_an_input_error(session, tmp_path, capsys):
    """A session that warns (an exact duplicate row) and a bad option: one line, the error's
    (it was three: two warnings, then the error)."""
    from inscal_fg.compare import main

    lines = session.read_text().splitlines()
    dup = tmp_path / "dup.csv"
    dup.write_text("\n".join(lines[:10] + [lines[9]] + lines[10:]) + "\n")
    assert main([str(dup), "--params", "droll,nonsense", "--quiet"]) == 2
    assert "nonsense" in one_error_line(capsys.readouterr().err)
    assert main([str(dup), "--methods", "factor_graph", "--quiet", "--no-truth"]) == 0
    assert "repeat rows" in capsys.readouterr().err  # the run goes on: the warning is printed


def test_python_wording_is_translated():
    from inscal_fg.errors import plain

    assert plain(ValueError("could not convert string to float: 'abc'")) == "'abc' is not a number"
    assert plain(ValueError("invalid literal for int() with base 10: 'x'")) == (
        "'x' is not a whole number"
    )
    assert plain(KeyError("params")) == "no 'params'"


def test_calibration_with_a_text_number_names_it(session, tmp_path, capsys):
    """A calibration whose covariance holds "abc": our words, not Python's."""
    from inscal_fg.apply import main

    cal = tmp_path / "cal.json"
    r = run(str(session), "--methods", "factor_graph", "--save-calibration", str(cal), "--quiet",
            "--no-truth")  # fmt: skip
    assert r.returncode == 0, r.stderr
    obj = json.loads(cal.read_text())
    obj["covariance_arcsec2"][0][0] = "abc"
    cal.write_text(json.dumps(obj))
    assert main([str(cal), str(session), "--out", str(tmp_path / "o.csv")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "could not convert" not in line and "abc" in line and "is not a number" in line, line


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--set", "sigma_arcsec=abc"], "give a number"),
        (["--headings", "a,b"], "give numbers separated by commas"),
        (["--set", "n=1.5"], "give a whole number"),
    ],
)
def test_plan_settings_in_our_words(capsys, argv, words):
    from inscal_fg.plan import main

    assert main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert words in line and "valid" not in line and "tuple[" not in line, line


def test_truth_file_message_does_not_send_the_user_to_the_file_itself(tmp_path):
    from inscal_fg.errors import InputError
    from inscal_fg.simulate import read_truth

    t = tmp_path / "two.truth.json"
    t.write_text(json.dumps({"params": {"eps_n": 1.0}}))
    with pytest.raises(InputError) as info:
        read_truth(str(t))
    assert "beside it" not in str(info.value) and "inscal_fg.simulate" in str(info.value)


def test_joint_reads_a_hand_made_truth_file_as_one_session_does(tmp_path, capsys):
    """Several sessions: a truth file with 'params' only (what one session accepts) was refused
    as "not a simulator truth file; give the NAME.truth.json beside it"."""
    from inscal_fg.compare import main

    r = run("--scenario", "two-nights", "--n", "150", "--out", str(tmp_path / "two.csv"),
            module="inscal_fg.simulate")  # fmt: skip
    assert r.returncode == 0, r.stderr
    for m in (1, 2):
        t = tmp_path / f"two-{m}.truth.json"
        t.write_text(json.dumps({"params": json.loads(t.read_text())["params"]}))
    out = tmp_path / "o.json"
    nights = [str(tmp_path / "two-1.csv"), str(tmp_path / "two-2.csv")]
    assert main([*nights, "--quiet", "--json", str(out)]) == 0
    assert "truth" not in capsys.readouterr().err
    params = json.loads(out.read_text())["parameters"]
    assert any("truth" in p for p in params.values())


def test_tpoint_file_from_stdin():
    """``--format auto`` tells a TPOINT INDAT file on standard input from a CSV, as for a file."""
    data = (ROOT / "tests" / "data" / "k_and_e.dat").read_bytes()
    r = run("-", "--methods", "factor_graph", "--json", "-", stdin=data)
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert obj["session"]["format"] == "tpoint" and obj["session"]["file"] == "<stdin>"


def test_unreadable_truth_file_in_our_words(session, tmp_path, capsys):
    """A truth file that is not UTF-8: was "cannot read: 'utf-8' codec can't decode byte ..."."""
    from inscal_fg.compare import main

    t = tmp_path / "t.truth.json"
    t.write_bytes(b"\xff\xfe{}")
    assert main([str(session), "--truth", str(t), "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "not UTF-8 text" in line and "codec" not in line, line


def test_check_paths_rules():
    from inscal_fg.outputs import OutputError, check_paths

    check_paths(
        {"--json": None, "--residuals": "r.csv", "--plot": "/dev/stdout"}, no_stdout=("--plot",)
    )  # a device path for a figure: written into, as asked
    for bad, words in (
        ({"--json": ""}, "empty"),
        ({"--plot": "-"}, "figure"),
        ({"--json": "-", "--residuals": "-"}, "standard output"),
    ):
        with pytest.raises(OutputError, match=words):
            check_paths(bad, no_stdout=("--plot",))


def test_drift_series_to_stdout_keeps_its_warnings_on_stderr(session, capsys):
    """``drift --series -``: the CSV alone on stdout; the report text is off, and the drift
    warnings it carried ('! ...') go to stderr instead of being lost."""
    from inscal_fg.drift import main

    argv = [str(session), "--params", "droll,dpitch,dheading,c,b", "--random-walk",
            "dheading=5", "--knot-s", "100"]  # fmt: skip
    assert main([*argv, "--series", "-"]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[0] == "t_s,dheading_arcsec,dheading_sigma_arcsec"
    assert "sightings over" not in out and "!" not in out
    assert "warning: dheading: the knots are coarse" in err


@pytest.mark.parametrize(
    "module, argv, words",
    [
        ("compare", ["--knot-s", "abc"], "argument --knot-s: 'abc' is not a number"),
        ("simulate", ["--out", "x.csv", "--seed", "1.5"], "argument --seed: '1.5' is not a whole"),
        ("plan", ["--duration-s", "x"], "argument --duration-s: 'x' is not a number"),
    ],
)
def test_bad_number_options_in_our_words(capsys, module, argv, words):
    """argparse's "invalid float value: 'abc'" said as the tool says it."""
    main = importlib.import_module(f"inscal_fg.{module}").main
    assert main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert words in line and "invalid" not in line, line
