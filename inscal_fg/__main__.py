"""``python -m inscal_fg COMMAND ...``: the same as the ``inscal-fg`` console script."""

import sys

from .commands.cli import main

sys.exit(main(prog="python -m inscal_fg"))
