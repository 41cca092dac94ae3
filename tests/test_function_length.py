"""No function of the estimation core is longer than 120 lines (issue 22): a long solver body is
split into helpers that each do one thing, so each can be read, and tested, on its own.

The length of a function is counted with ``ast`` (nothing is imported) from its ``def`` line to
its last line, docstring and comments included, decorators not; nested functions and methods
count on their own (and inside the function that holds them).
"""

from __future__ import annotations

import ast
from pathlib import Path

ESTIMATION = Path(__file__).resolve().parents[1] / "inscal_fg" / "estimation"
MAX_LINES = 120


def long_functions(folder: Path, max_lines: int = MAX_LINES) -> list[str]:
    """``FILE:LINE NAME (N lines)`` for every function or method in the ``.py`` files under
    ``folder`` that is longer than ``max_lines``."""
    out = []
    for path in sorted(folder.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > max_lines:
                    out.append(f"{path.name}:{node.lineno} {node.name} ({lines} lines)")
    return out


def test_no_function_of_the_estimation_core_exceeds_120_lines():
    long = long_functions(ESTIMATION)
    assert not long, f"split these into helpers (limit {MAX_LINES} lines): " + "; ".join(long)


def test_the_length_check_finds_a_long_function_and_a_long_method(tmp_path):
    """The check itself: a function of 121 lines and a method of 122 are reported, one of
    exactly 120 lines is not."""
    body = "    x = 1\n"
    (tmp_path / "m.py").write_text(
        "def ok():\n" + body * 119
        + "def too_long():\n" + body * 120
        + "class C:\n    def method(self):\n" + ("    " + body) * 121
    )  # fmt: skip
    assert long_functions(tmp_path) == [
        "m.py:121 too_long (121 lines)",
        "m.py:243 method (122 lines)",
    ]
