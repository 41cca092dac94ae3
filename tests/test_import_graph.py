"""The package's imports go one way (docs/architecture.md): no import cycle, counting the
imports made inside functions too; and the command-line entry does not load the heavy optional
libraries (matplotlib, jinja2, GTSAM, pandas) unless their output or work is asked for.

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


LAYERS: tuple[str, ...] = (
    "model",
    "inputs",
    "estimation",
    "calfile",
    "diagnostics",
    "reporting",
    "commands",
)
"""The layer folders of docs/architecture.md, first to last: a module imports from its own
folder or earlier ones only."""
PLUMBING = "plumbing"
"""Beside the layers: any module may import it; it imports only itself and ``inputs.stdio``."""
ROOT = ("__init__", "__main__", "_paths")
"""The only files at the package's top: the package, ``python -m inscal_fg`` and the table of
the flat module paths (inscal_fg/_paths.py)."""


def layer_of(module: str) -> str | None:
    """The folder of a dotted module name (``inscal_fg.estimation.factors`` -> ``estimation``;
    None for the package and its top-level files)."""
    parts = module.split(".")
    return (
        parts[1]
        if len(parts) > 2 or (len(parts) == 2 and parts[1] in LAYERS + (PLUMBING,))
        else None
    )


def test_every_module_lives_in_a_layer_folder():
    top = sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem not in ROOT)
    assert not top, (
        f"modules at the package's top: {top}; put each in its layer's folder (LAYERS here, "
        "docs/architecture.md) and its flat name in inscal_fg/_paths.py"
    )
    folders = sorted(p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file())
    assert folders == sorted(LAYERS + (PLUMBING,))


def test_the_flat_paths_name_every_module_of_the_folders():
    """inscal_fg/_paths.py's table holds every module of the folders, each in its own folder
    (the flat paths are the package's public paths: ``inscal_fg.factors``)."""
    sys.path.insert(0, str(PACKAGE.parent))
    try:
        from inscal_fg import _paths
    finally:
        sys.path.pop(0)
    want = {
        p.stem: p.parent.name
        for folder in LAYERS + (PLUMBING,)
        for p in (PACKAGE / folder).glob("*.py")
        if p.stem != "__init__"
    }
    assert _paths.FOLDER_OF == want


def test_imports_go_one_way_through_the_layers():
    graph = import_graph()
    rank = {name: i for i, name in enumerate(LAYERS)}
    wrong = []
    for a, targets in sorted(graph.items()):
        la = layer_of(a)
        for b, line in sorted(targets.items()):
            lb = layer_of(b)
            if lb is None:  # the package (__version__) and its top files
                continue
            if la == PLUMBING:
                bad = lb != PLUMBING and b not in (f"{TOP}.inputs", f"{TOP}.inputs.stdio")
            elif la is None or lb == PLUMBING:
                bad = False
            else:
                bad = rank[lb] > rank[la]
            if bad:
                wrong.append(f"{a} -> {b} ({package_modules()[a].name}:{line})")
    assert not wrong, "imports against the layers (docs/architecture.md):\n" + "\n".join(wrong)


HEAVY = ("matplotlib", "jinja2", "gtsam", "inscal_fg.html_report", "pandas", "pyarrow")


def test_the_command_line_entry_does_not_load_matplotlib_jinja2_gtsam_or_pandas():
    """``import inscal_fg.compare`` (what every run of ``compare`` pays, ``--help`` and a bad
    option included) loads neither matplotlib nor jinja2 nor the HTML report: they load when
    ``--plot`` or ``--report`` asks for their output; nor GTSAM, which loads with the
    estimator that runs; nor pandas and pyarrow, which load with the session reader
    (``inputs.session``'s ``pd``, imported at its first use)."""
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


def test_the_session_reader_loads_pandas_at_its_first_use(tmp_path):
    """The reader's ``pd`` is a stand-in until the first read: then pandas itself (the
    stand-in steps aside, so later lookups are plain module lookups) and the session reads."""
    path = tmp_path / "s.csv"
    path.write_text(
        "t_s,theo_az_deg,theo_el_deg,ins_roll_deg,ins_pitch_deg,ins_heading_deg,ref_az_deg,"
        "ref_el_deg\n0,10,40,0,0,0,10,40\n1,100,50,0,0,0,100,50\n"
    )
    code = (
        "import sys; import inscal_fg.compare; from inscal_fg.inputs import session; "
        "before = 'pandas' in sys.modules; s = session.read_session(sys.argv[1]); "
        "import pandas; print(before, session.pd is pandas, s.n)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(path)],
        capture_output=True, text=True, timeout=120, cwd=PACKAGE.parent,
        env={**os.environ, "PYTHONPATH": str(PACKAGE.parent)},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "True", "2"]


def test_a_flat_path_is_the_folder_module_itself_and_runs_as_a_command(tmp_path):
    """``inscal_fg.factors`` is ``inscal_fg.estimation.factors`` (one module object: patching
    one patches the other), ``from inscal_fg import frames`` gives the folder's module, and
    ``python -m inscal_fg.compare`` runs the command with its relative imports intact."""
    code = (
        "import inscal_fg.factors, inscal_fg.estimation.factors as f; "
        "from inscal_fg import frames; import inscal_fg.model.frames as g; "
        "print(inscal_fg.factors is f, frames is g, f.__name__)"
    )
    env = {**os.environ, "PYTHONPATH": str(PACKAGE.parent)}
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert r.stdout.split() == ["True", "True", "inscal_fg.estimation.factors"], r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "inscal_fg.compare", "--help"],
        capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0 and "usage: python -m inscal_fg.compare" in r.stdout, r.stderr
