"""The ``inscal-fg`` console script: one entry point for the package's commands.

::

    inscal-fg compare [SESSION] [options]     # = python -m inscal_fg.compare
    inscal-fg simulate --scenario NAME ...    # = python -m inscal_fg.simulate
    inscal-fg plan ...                        # = python -m inscal_fg.plan
    inscal-fg drift SESSION --random-walk ... # = python -m inscal_fg.drift
    inscal-fg apply CAL.json TRACK.csv --out CORRECTED.csv   # = python -m inscal_fg.apply
    inscal-fg history CAL1.json CAL2.json ... # = python -m inscal_fg.history
    inscal-fg calibration CAL.json ...        # = python -m inscal_fg.calibration

``python -m inscal_fg COMMAND ...`` is the same. Each command's ``--help`` and error lines name
it the way it was called: ``inscal-fg compare``, ``python -m inscal_fg compare`` or
``python -m inscal_fg.compare`` (every command's ``main(argv, prog)`` takes the name).

Each subcommand hands the rest of the command line to that module's ``main(argv)`` and exits
with its code (0 success, 2 bad input, 3 the estimate could not be formed, 4 ``--strict`` check
failed, 1 an internal error, 130 interrupted; :mod:`inscal_fg.guard`).
"""

from __future__ import annotations

import importlib
import inspect
import sys

from .. import __version__
from ..plumbing.allocator import tune_for_command
from ..plumbing.guard import run

COMMANDS: dict[str, tuple[str, str]] = {
    "compare": ("inscal_fg.compare", "factor graph and Kalman references side by side"),
    "simulate": ("inscal_fg.simulate", "write a simulated session with its truth"),
    "plan": ("inscal_fg.plan", "predict the sigmas of a planned session"),
    "drift": ("inscal_fg.drift", "smooth drifting biases (batch, or incremental as at sea)"),
    "apply": ("inscal_fg.apply", "correct a theodolite log with a saved calibration"),
    "history": ("inscal_fg.history", "calibrations over time: table, control chart, changes"),
    "calibration": ("inscal_fg.calibration", "print a saved calibration; its TPOINT model file"),
}
SCRIPT = "inscal-fg"
"""The console script's name (``python -m inscal_fg`` passes its own)."""


def usage(prog: str = SCRIPT) -> str:
    width = max(len(c) for c in COMMANDS)
    lines = [
        f"usage: {prog} COMMAND [options]",
        "",
        "Calibrate a ship's INS and deck theodolite from star sightings.",
        "",
        "commands:",
    ]
    lines += [f"  {c.ljust(width)}  {text}" for c, (_, text) in COMMANDS.items()]
    lines += ["", f"{prog} COMMAND --help shows a command's options."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None, prog: str = SCRIPT) -> int:
    """Dispatch ``inscal-fg COMMAND ...`` to ``inscal_fg.COMMAND.main``; returns its exit code.
    The dispatch itself runs under the top-level guard (:mod:`inscal_fg.guard`), as does
    every command. Called without ``argv`` (the console script, ``python -m inscal_fg``), it
    is this process's command line and first sets the allocator (:mod:`inscal_fg.allocator`)."""

    if argv is None:
        tune_for_command()
    return run(
        None, lambda args: _dispatch(args, prog), list(sys.argv[1:] if argv is None else argv)
    )


def _dispatch(args: list[str], prog: str = SCRIPT) -> int:
    if not args or args[0] in ("-h", "--help", "help"):
        sys.stdout.write(usage(prog))
        return 0 if args else 2
    if args[0] in ("-V", "--version"):
        print(f"{prog} {__version__}")
        return 0
    command, rest = args[0], args[1:]
    if command not in COMMANDS:
        sys.stderr.write(
            f"error: {prog}: unknown command {command!r}; choose from {', '.join(COMMANDS)} "
            f"({prog} --help)\n"
        )
        return 2
    module_name = COMMANDS[command][0]
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        sys.stderr.write(f"{prog}: {command} is not available in this installation ({err})\n")
        return 2
    fn = module.main
    kwargs = {"prog": f"{prog} {command}"} if "prog" in inspect.signature(fn).parameters else {}
    try:
        code = fn(rest, **kwargs)
    except SystemExit as exc:  # argparse exits 2 on bad options, 0 on --help
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
