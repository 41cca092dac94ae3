"""The command line's glibc malloc settings (inscal_fg.allocator).

Checked against glibc itself: ``mallinfo2()`` counts the blocks served by ``mmap`` (``hblks``),
so a 24 MiB array is mapped under glibc's defaults and comes from the heap once the command
line has raised the mmap threshold to 32 MiB. Each check runs in a fresh interpreter, so this
test process keeps its own allocator settings.
"""

import ast
import ctypes
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from inscal_fg import allocator, cli

ROOT = Path(__file__).resolve().parent.parent

PROBE = r"""
import ctypes, json, sys
import numpy as np

class Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in "arena ordblks smblks hblks hblkhd usmblks "
                "fsmblks uordblks fordblks keepcost".split()]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Mallinfo2
for m in sys.argv[2:]:
    __import__(m)
result = {}
if sys.argv[1] == "tune":
    from inscal_fg.allocator import tune_for_command
    result = tune_for_command()
before = libc.mallinfo2().hblks
a = np.ones(3 * 2**20)  # 24 MiB: above glibc's default threshold, below the command line's
print(json.dumps({"result": result, "mapped": libc.mallinfo2().hblks - before}))
"""


def _glibc_with_mallinfo2() -> bool:
    try:
        libc = ctypes.CDLL(None)
        return (
            sys.platform.startswith("linux")
            and hasattr(libc, "gnu_get_libc_version")
            and (hasattr(libc, "mallinfo2"))
        )
    except OSError:
        return False


def _probe(mode: str, *modules: str, env_extra: dict | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in allocator.GLIBC_OWN}
    env.pop(allocator.ENV, None)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    env.update(env_extra or {})
    p = subprocess.run(
        [sys.executable, "-c", PROBE, mode, *modules],
        capture_output=True, text=True, env=env, timeout=60, check=True,
    )  # fmt: skip
    return json.loads(p.stdout.strip().splitlines()[-1])


needs_glibc = pytest.mark.skipif(not _glibc_with_mallinfo2(), reason="needs glibc >= 2.33")


@needs_glibc
def test_tuning_keeps_24_mib_blocks_on_the_heap_where_glibc_maps_them():
    plain = _probe("none")
    tuned = _probe("tune")
    assert plain["mapped"] == 1  # glibc's default: a fresh mmap for the block
    assert tuned["result"]["tuned"] is True
    assert tuned["result"]["mmap_threshold_bytes"] == 32 * 2**20
    assert tuned["result"]["trim_threshold_bytes"] == allocator.TRIM_THRESHOLD_BYTES
    assert tuned["mapped"] == 0  # from the heap
    assert tuned["result"]["arrow_pool"] == "system"  # pyarrow's buffers from glibc too


@needs_glibc
def test_the_users_arrow_pool_is_kept():
    out = _probe("tune", env_extra={"ARROW_DEFAULT_MEMORY_POOL": "mimalloc"})
    assert out["result"]["tuned"] is True and out["result"]["arrow_pool"] is None


@needs_glibc
def test_importing_the_commands_leaves_the_allocator_alone():
    modules = [m for m, _ in cli.COMMANDS.values()] + ["inscal_fg.cli", "inscal_fg.session"]
    assert _probe("none", *modules)["mapped"] == 1


@needs_glibc
def test_opt_out_in_the_environment_is_honoured_in_the_process():
    out = _probe("tune", env_extra={allocator.ENV: "default"})
    assert out["result"] == {"tuned": False, "why": f"{allocator.ENV}=default"}
    assert out["mapped"] == 1


def test_opt_outs_and_glibc_own_settings_skip_the_tuning():
    assert allocator.tune_for_command({allocator.ENV: "Default"})["tuned"] is False
    for name in allocator.GLIBC_OWN:
        got = allocator.tune_for_command({name: "1"})
        assert got["tuned"] is False and "glibc's own" in got["why"]


def test_every_command_module_tunes_in_its_main_block_only():
    """Each ``python -m inscal_fg.X`` command calls tune_for_command under ``__main__`` and
    nowhere at module level (an import must not change a library user's allocator)."""
    for module, _ in cli.COMMANDS.values():
        path = Path(importlib.import_module(module).__file__)  # its layer folder
        tree = ast.parse(path.read_text())
        main_blocks = [
            node for node in tree.body
            if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)
        ]  # fmt: skip
        assert len(main_blocks) == 1, module
        assert "tune_for_command()" in ast.unparse(main_blocks[0]), module
        others = [n for n in tree.body if n is not main_blocks[0]]
        top_level_calls = [
            ast.unparse(n) for n in others if isinstance(n, ast.Expr | ast.Assign)
        ]  # fmt: skip
        assert not any("tune_for_command" in c for c in top_level_calls), module
