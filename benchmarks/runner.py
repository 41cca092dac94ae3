"""The trial runner and the result writers shared by every benchmark study.

A study is a module-level *trial function* ``fn(**kwargs) -> list[dict]`` (one dict per result
row) and a list of keyword sets, one per trial. :func:`run_trials` runs them

* in this process (``workers=1``),
* in parallel worker processes (``concurrent.futures.ProcessPoolExecutor``), or
* on a Dask distributed cluster (``scheduler="tcp://HOST:PORT"``),

and returns the results in task order. Each trial draws its randomness only from its own seed
(:func:`trial_seeds`: ``numpy.random.SeedSequence(base).spawn(n)``, so trial ``i`` gets the same
seed whatever ``n`` is), hence the rows do not depend on the worker count nor on where a trial
ran. A progress bar (tqdm, if installed) goes to stderr.

Writers put every study's output under ``benchmarks/results/``: ``NAME.csv`` (all rows),
``NAME.md`` (the summary table, the targets and the command that made it) and ``NAME.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

RESULTS_DIR = Path(__file__).resolve().parent / "results"
"""Where the studies write their CSV, Markdown and PNG files."""


# --------------------------------------------------------------------------------------------
# Seeds and trials
# --------------------------------------------------------------------------------------------
def trial_seeds(base_seed: int, n: int) -> list[int]:
    """``n`` independent integer seeds (0 <= seed < 2**63) for trials ``0 .. n-1``.

    Seed ``i`` is drawn from ``SeedSequence(base_seed).spawn(n)[i]``, whose spawn key is ``(i,)``:
    it depends only on ``base_seed`` and ``i``, never on ``n`` or on the order trials run in.
    """
    children = np.random.SeedSequence(int(base_seed)).spawn(int(n))
    return [int(c.generate_state(1, dtype=np.uint64)[0] & np.uint64(2**63 - 1)) for c in children]


def _call(fn: Callable[..., Any], kwargs: dict[str, Any]) -> Any:
    return fn(**kwargs)


class _NoBar:
    """Stand-in for tqdm when it is not installed (or the bar is switched off)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(total: int, desc: str | None, enabled: bool) -> Any:
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is in the "bench" extra; without it, no bar
        return _NoBar()
    return tqdm(total=total, desc=desc, file=sys.stderr, unit="trial", smoothing=0.1)


def run_trials(
    fn: Callable[..., Any],
    tasks: Sequence[dict[str, Any]],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    desc: str | None = None,
) -> list[Any]:
    """Run ``fn(**task)`` for every task and return the results in task order.

    ``fn`` must be a module-level function (it is pickled to the workers) whose result depends
    only on its arguments (give each task its own seed, see :func:`trial_seeds`).
    ``workers``: number of worker processes (default: the CPU count); 1 runs in this process.
    ``scheduler``: a Dask distributed scheduler address (``tcp://HOST:PORT``); the trials then
    run on that cluster's workers, which must be able to import ``fn``'s module (run them from
    the repository root, or with it on ``PYTHONPATH``). A trial that raises stops the run and
    the exception propagates.
    """
    tasks = list(tasks)
    results: list[Any] = [None] * len(tasks)
    bar = _progress_bar(len(tasks), desc, progress)
    try:
        if scheduler is not None:
            from distributed import Client
            from distributed import as_completed as dask_as_completed

            with Client(scheduler, set_as_default=False) as client:
                futures = [client.submit(_call, fn, kw, pure=False) for kw in tasks]
                index = {f.key: i for i, f in enumerate(futures)}
                for fut in dask_as_completed(futures, loop=client.loop):
                    results[index[fut.key]] = fut.result()
                    bar.update(1)
        elif workers == 1 or len(tasks) <= 1:
            for i, kw in enumerate(tasks):
                results[i] = fn(**kw)
                bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(_call, fn, kw): i for i, kw in enumerate(tasks)}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update(1)
    finally:
        bar.close()
    return results


def rows_frame(results: Iterable[Iterable[dict[str, Any]]]) -> pd.DataFrame:
    """One DataFrame from trial results that are each a list of row dicts."""
    return pd.DataFrame([row for rows in results for row in rows])


# --------------------------------------------------------------------------------------------
# Command line shared by the studies
# --------------------------------------------------------------------------------------------
def add_runner_arguments(parser: argparse.ArgumentParser, trials: int) -> None:
    """Add ``--trials --seed --workers --scheduler --out-dir --no-progress``."""
    parser.add_argument(
        "--trials", type=int, default=trials, help=f"trials per scenario (default {trials})"
    )
    parser.add_argument("--seed", type=int, default=20031104, help="base seed of all trials")
    parser.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes (default: CPU count; 1 = run in this process)",
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run the trials on this Dask distributed scheduler instead of local processes",
    )
    parser.add_argument(
        "--out-dir", type=Path, default=RESULTS_DIR, help=f"output folder (default {RESULTS_DIR})"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def command_line() -> str:
    """The command that is running, for the results files (``python -m benchmarks.x ...``)."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    head = f"python -m {spec.name}" if spec is not None else f"python {sys.argv[0]}"
    return " ".join([head, *map(shlex.quote, sys.argv[1:])])


def machine_line() -> str:
    """A one-line description of the machine (for the results files)."""
    py = platform.python_version()
    return f"{platform.node()}, {os.cpu_count()} CPUs, {platform.machine()}, Python {py}"


def code_version() -> str:
    """The git commit of the code that ran, and how many package files differed from it."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "inscal_fg", "benchmarks/*.py"],
            cwd=root,
            capture_output=True,
            text=True,
        ).stdout.splitlines()
    except OSError:
        return "unknown code version"
    if not head:
        return "unknown code version"
    return f"commit {head}" + (f" + {len(dirty)} uncommitted file(s)" if dirty else "")


# --------------------------------------------------------------------------------------------
# Targets
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    """One target of the issue, measured: ``value op limit`` (op is "<=" or ">=")."""

    name: str
    value: float
    op: str
    limit: float
    unit: str = ""

    @property
    def met(self) -> bool:
        if not np.isfinite(self.value):
            return False
        return self.value <= self.limit if self.op == "<=" else self.value >= self.limit

    def line(self) -> str:
        verdict = "MET" if self.met else "NOT MET"
        unit = f" {self.unit}" if self.unit else ""
        target = f"target {self.op} {self.limit:g}{unit}"
        return f"[{verdict}] {self.name}: {self.value:.4g}{unit} ({target})"


def print_targets(targets: Sequence[Target], file: Any = None) -> None:
    """Print one line per target: MET / NOT MET, measured value and limit."""
    out = file or sys.stdout
    for t in targets:
        print(t.line(), file=out)


# --------------------------------------------------------------------------------------------
# A measurement in a fresh interpreter
# --------------------------------------------------------------------------------------------
def measure_in_child(
    cmd: list[str], step: str, env: dict[str, str], cwd: Path, timeout_s: float
) -> dict:
    """Run ``cmd`` (a study's ``--measure`` mode) and return the last JSON object it prints,
    with ``total_s``: its wall time seen from here (interpreter start and imports included);
    ``{"step", "failure"}`` on a time-out, a non-zero exit or no JSON line."""
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env,
                           cwd=cwd)  # fmt: skip
    except subprocess.TimeoutExpired:
        return {"step": step, "failure": f"timeout after {timeout_s:g} s"}
    total = time.perf_counter() - t0
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        tail = (p.stderr.strip().splitlines() or ["no output"])[-1]
        return {"step": step, "failure": f"exit {p.returncode}: {tail}"}
    row = json.loads(lines[-1])
    row["total_s"] = total
    return row


# --------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------
def _cell(v: Any, digits: int) -> str:
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "-" if np.isnan(v) else ("inf" if v > 0 else "-inf")
        return f"{v:.{digits}g}"
    return str(v)


def markdown_table(df: pd.DataFrame, digits: int = 4) -> str:
    """A GitHub Markdown table of ``df`` (floats to ``digits`` significant digits, NaN as -)."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_cell(v, digits) for v in row) + " |")
    return "\n".join(lines)


def write_results(
    name: str,
    rows: pd.DataFrame,
    summary: pd.DataFrame,
    *,
    title: str,
    out_dir: Path = RESULTS_DIR,
    targets: Sequence[Target] = (),
    notes: Sequence[str] = (),
    elapsed_s: float | None = None,
) -> dict[str, Path]:
    """Write ``NAME.csv`` (all rows) and ``NAME.md`` (title, command, summary table, targets,
    notes) under ``out_dir``; return their paths. The Markdown names the command that made it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / f"{name}.csv"
    md_path = out_dir / f"{name}.md"
    rows.to_csv(csv_path, index=False, float_format="%.7g")
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    parts = [f"# {title}", ""]
    parts.append(f"Made by `{command_line()}` on {stamp} ({machine_line()}; {code_version()})")
    if elapsed_s is not None:
        parts[-1] += f", {elapsed_s:.0f} s"
    parts += ["", markdown_table(summary), ""]
    if targets:
        parts += ["Targets:", ""]
        parts += [f"- {t.line()}" for t in targets]
        parts.append("")
    parts += [f"{n}" for n in notes]
    md_path.write_text("\n".join(parts).rstrip() + "\n")
    return {"csv": csv_path, "md": md_path}


def save_figure(fig: Any, name: str, out_dir: Path = RESULTS_DIR) -> Path:
    """Save a matplotlib figure as ``NAME.png`` under ``out_dir`` and close it."""
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
