"""The package's imports go one way (docs/architecture.md): no import cycle, counting the
imports made inside functions too; and the command-line entry does not load the heavy optional
libraries (matplotlib, jinja2) unless their output is asked for.

The graph is read from the source with ``ast`` (nothing is imported): every ``import`` and
``from ... import`` of a module of the package, at module level or inside a function or class,
relative (``from .x import y``, ``from . import x``) or absolute (``inscal_fg.x``).
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "inscal_fg"
TOP = PACKAGE.name


def package_modules(pkg: Path = PACKAGE) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``pkg`` (a package's
    ``__init__.py`` is the package's own name)."""
    out = {}
    for path in sorted(pkg.rglob("*.py")):
        parts = list(path.relative_to(pkg.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The package module a dotted name refers to: the longest prefix that is a module
    (``inscal_fg.report.write_json`` -> ``inscal_fg.report``)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in modules:
            return cand
    return None


def imported_names(module: str, path: Path) -> list[tuple[str, int]]:
    """Every dotted name an import statement of the file names, with its line: ``import a.b``
    -> ``a.b``; ``from .x import y`` -> ``PKG.x.y`` and ``PKG.x`` (``y`` may be a module)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            out += [(f"{prefix}.{a.name}", node.lineno) for a in node.names]
            out.append((prefix, node.lineno))
    return out


def import_graph(pkg: Path = PACKAGE) -> dict[str, dict[str, int]]:
    """module -> {imported package module: first line importing it}."""
    modules = package_modules(pkg)
    graph: dict[str, dict[str, int]] = {m: {} for m in modules}
    for module, path in modules.items():
        for name, line in imported_names(module, path):
            if name.split(".")[0] != pkg.name:
                continue
            target = _resolve(name, modules)
            if target and target != module:
                graph[module].setdefault(target, line)
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _cycle_text(comp: list[str], graph: dict[str, dict[str, int]]) -> str:
    """One cycle's modules and the imports that tie them (``a -> b (a.py:12)``)."""
    members = set(comp)
    edges = [
        f"{a} -> {b} ({Path(package_modules()[a]).name}:{line})"
        for a in comp
        for b, line in sorted(graph[a].items())
        if b in members
    ]
    return " <-> ".join(comp) + ": " + "; ".join(edges)


def test_the_package_has_no_import_cycle():
    graph = import_graph()
    assert len(graph) > 30  # the package's modules were found (else this tests nothing)
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join(_cycle_text(c, graph) for c in found)


def test_the_cycle_finder_finds_a_cycle_through_a_function_level_relative_import(tmp_path):
    """The reader sees what the package test relies on: a cycle closed by an import inside a
    function (relative), one by an absolute import, and a clean module stays out."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import f\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n    return a\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "c.py").write_text("import pkg.sub.d\n")
    (pkg / "sub" / "d.py").write_text("def g():\n    from ..sub import c\n")
    (pkg / "e.py").write_text("from . import a\nfrom .sub import c\n")
    found = cycles(import_graph(pkg))
    assert found == [["pkg.a", "pkg.b"], ["pkg.sub.c", "pkg.sub.d"]]


LAYERS: tuple[tuple[str, ...], ...] = (
    ("terms", "frames", "limits", "identifiability", "priors"),
    ("stdio", "session", "tpoint", "catalog", "astrometry"),
    (
        "results",
        "graph",
        "labels",
        "staging",
        "factors",
        "drift",
        "kalman_ref",
        "joint",
        "simulate",
    ),
    ("calibration", "joint_calibration"),
    ("checks", "joint_checks"),
    ("report", "html_report", "joint_outputs", "writers", "browser"),
    ("command", "compare", "joint_cli", "apply", "plan", "history", "cli", "__main__"),
)
"""The layers of docs/architecture.md, first to last: a module imports from its own layer or
earlier ones only."""
PLUMBING = ("errors", "outputs", "guard", "allocator")
"""Beside the layers: any module may import them; they import only each other and ``stdio``."""


def test_imports_go_one_way_through_the_layers():
    graph = import_graph()
    layer = {f"{TOP}.{m}": i for i, names in enumerate(LAYERS) for m in names}
    layer[TOP] = -1
    plumbing = {f"{TOP}.{m}" for m in PLUMBING}
    unplaced = sorted(set(graph) - set(layer) - plumbing)
    assert not unplaced, (
        f"modules in no layer: {unplaced}; add each to LAYERS here and to docs/architecture.md"
    )
    wrong = [
        f"{a} -> {b} ({package_modules()[a].name}:{line})"
        for a, targets in sorted(graph.items())
        for b, line in sorted(targets.items())
        if (a in plumbing and b not in plumbing and b != f"{TOP}.stdio" and b != TOP)
        or (a not in plumbing and b not in plumbing and layer[b] > layer[a])
    ]
    assert not wrong, "imports against the layers (docs/architecture.md):\n" + "\n".join(wrong)


HEAVY = ("matplotlib", "jinja2", "gtsam", "inscal_fg.html_report")


def test_the_command_line_entry_does_not_load_matplotlib_jinja2_or_gtsam():
    """``import inscal_fg.compare`` (what every run of ``compare`` pays, ``--help`` and a bad
    option included) loads neither matplotlib nor jinja2 nor the HTML report: they load when
    ``--plot`` or ``--report`` asks for their output; nor GTSAM, which loads with the
    estimator that runs."""
    code = (
        "import sys; import inscal_fg.compare; "
        f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=PACKAGE.parent,
        env={**os.environ, "PYTHONPATH": str(PACKAGE.parent)},
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"loaded on import inscal_fg.compare: {r.stdout.strip()}"
