"""The package's flat module paths, which stay importable (they are its public paths).

The code lives in layer folders (docs/architecture.md): ``inscal_fg/estimation/factors.py``,
``inscal_fg/model/frames.py``... Scripts, tests and users import ``inscal_fg.factors``,
``inscal_fg.frames`` and run ``python -m inscal_fg.compare`` as before: this finder makes each flat
name the very module object of its folder (not a copy: ``inscal_fg.factors is
inscal_fg.estimation.factors``, so monkeypatching either patches both), and ``python -m`` runs it
in its folder's package (its relative imports hold).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys

FOLDER_OF: dict[str, str] = {
    "allocator": "plumbing",
    "apply": "commands",
    "astrometry": "inputs",
    "browser": "reporting",
    "calibration": "calfile",
    "catalog": "inputs",
    "check_registry": "diagnostics",
    "checks": "diagnostics",
    "cli": "commands",
    "command": "commands",
    "compare": "commands",
    "consider": "diagnostics",
    "drift": "estimation",
    "errors": "plumbing",
    "factors": "estimation",
    "frames": "model",
    "graph": "estimation",
    "guard": "plumbing",
    "history": "commands",
    "html_report": "reporting",
    "identifiability": "model",
    "joint": "estimation",
    "joint_calibration": "calfile",
    "joint_checks": "diagnostics",
    "joint_cli": "commands",
    "joint_outputs": "reporting",
    "kalman_ref": "estimation",
    "labels": "estimation",
    "limits": "model",
    "masks": "inputs",
    "outputs": "plumbing",
    "plan": "commands",
    "pointing": "reporting",
    "priors": "model",
    "process": "estimation",
    "report": "reporting",
    "process_auto": "diagnostics",
    "resonance": "diagnostics",
    "result_object": "reporting",
    "results": "estimation",
    "selection": "estimation",
    "session": "inputs",
    "simulate": "estimation",
    "sky_checks": "diagnostics",
    "staging": "estimation",
    "stdio": "inputs",
    "terms": "model",
    "table": "reporting",
    "tpoint": "inputs",
    "writers": "reporting",
}
"""Flat module name -> its layer folder."""


def real_name(name: str) -> str | None:
    """``inscal_fg.factors`` -> ``inscal_fg.estimation.factors`` (None for any other name)."""
    pkg, _, base = name.rpartition(".")
    if pkg != __package__ or base not in FOLDER_OF:
        return None
    return f"{pkg}.{FOLDER_OF[base]}.{base}"


class _Spec(importlib.machinery.ModuleSpec):
    """The flat name's spec; its ``parent`` is the folder's package, so that ``python -m``
    (runpy sets ``__package__`` from it) runs the module with its relative imports intact."""

    @property
    def parent(self) -> str:
        return self.loader.real.rpartition(".")[0]


class _Loader(importlib.abc.Loader):
    def __init__(self, real: str) -> None:
        self.real = real

    def create_module(self, spec):  # the folder's module itself
        return importlib.import_module(self.real)

    def exec_module(self, module) -> None:  # already executed by its import
        return None

    def get_code(self, fullname: str):  # for ``python -m inscal_fg.NAME``
        return importlib.util.find_spec(self.real).loader.get_code(self.real)


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        real = real_name(name)
        return None if real is None else _Spec(name, _Loader(real))


def install() -> None:
    """Put the finder first on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())
