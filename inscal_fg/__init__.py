"""inscal_fg: calibrate a ship's INS and deck theodolite from star sightings.

Conventions (frames, signs, parameter names, units) are in ``docs/conventions.md``.
Radians inside, degrees and arcseconds at the edges.
"""

__version__ = "0.1.0"

import sys as _sys

if _sys.argv[:1] == ["-m"]:  # ``python -m inscal_fg...``: Ctrl-C while the modules load
    import signal as _signal

    def _interrupted_while_loading(signum, frame):  # (the guard takes over once running)
        import os as _os

        _sys.stderr.write("interrupted (Ctrl-C); no output was written\n")
        _sys.stderr.flush()
        _os._exit(130)  # nothing is written while loading; no unwinding through C imports

    _signal.signal(_signal.SIGINT, _interrupted_while_loading)

from . import _paths

_paths.install()  # the flat module paths (inscal_fg.factors, ...) stay importable
