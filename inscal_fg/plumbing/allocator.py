"""The command line's memory allocator settings (glibc ``malloc`` on Linux).

The estimators evaluate the model in cache-sized chunks, so a run at 10^6 sightings allocates
and frees numpy temporaries of 0.1-1 MB by the thousand. glibc's defaults serve each
block above its *mmap threshold* (128 KiB at start, raised adaptively up to 32 MiB) with a
fresh ``mmap`` and give it back with ``munmap`` when freed, and return the top of the heap to
the kernel whenever more than the *trim threshold* (128 KiB, adaptively 2x the mmap threshold)
is free there. Every fresh page then costs a page fault and the kernel's zeroing of it.

:func:`tune_for_command` sets, once, at the start of a command-line process (never on
import, never when the package is used as a library)::

    mallopt(M_MMAP_THRESHOLD, 32 MiB)   # blocks up to 32 MiB come from the heap, reused
    mallopt(M_TRIM_THRESHOLD, 512 MiB)  # freed heap memory is kept for the next chunk
    pyarrow.set_memory_pool(pyarrow.system_memory_pool())  # the CSV reader's buffers too

32 MiB is the largest mmap threshold glibc documents for 64-bit systems
(``DEFAULT_MMAP_THRESHOLD_MAX`` = 4 * 1024 * 1024 * sizeof(long), mallopt(3); older glibc
refuses larger values); larger arrays (at 10^6 rows a column of floats is 8 MB, an (n, 3)
array 24 MB) are still mapped and unmapped, as before. Setting either value also switches off
glibc's adaptive thresholds. The cost is memory that stays with the process after a peak
instead of going back to the kernel.

pyarrow (the session reader's CSV parser) allocates from its own pool (mimalloc in the PyPI
wheels), which numpy cannot reuse once the table is converted; on glibc the command line
gives pyarrow glibc's malloc (its "system" pool) instead, so that the memory of the parsed
table is reused by the arrays that follow.

Measured (docs/compare.md, "The memory allocator"; five alternating rounds at 10^6 sightings):
``compare --methods factor_graph`` 8.84 s (median) with glibc's and pyarrow's defaults, 9.03 s
with the thresholds alone (a quarter fewer page faults, no time saved), 8.27 s with both; peak
memory 1.02-1.09 -> 1.11-1.19 GB. The pool is what saves the time: reading the session alone
3.4-3.8 -> 2.5-2.8 s, system time 1.0-1.9 -> 0.3 s.

The environment variable ``INSCAL_FG_MALLOC=default`` leaves both alone; so does
any of glibc's own ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_`` or
``GLIBC_TUNABLES`` (the user's choice wins); ``ARROW_DEFAULT_MEMORY_POOL`` keeps pyarrow's
pool as the user chose it. On other C libraries (musl, macOS, Windows) nothing
is done.

References: mallopt(3) (Linux man-pages, "M_MMAP_THRESHOLD", "M_TRIM_THRESHOLD"); the GNU C
Library manual, section 3.2.3.7 "Malloc Tunable Parameters".
"""

from __future__ import annotations

import os
import sys

ENV = "INSCAL_FG_MALLOC"
"""``INSCAL_FG_MALLOC=default``: keep the C library's allocator settings."""

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
"""mallopt(3) parameter numbers (glibc's <malloc.h>)."""

MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
"""glibc's documented maximum on 64-bit systems (DEFAULT_MMAP_THRESHOLD_MAX)."""
TRIM_THRESHOLD_BYTES = 512 * 1024 * 1024

GLIBC_OWN = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")

_DONE: dict[str, object] = {}


def tune_for_command(environ: dict[str, str] | None = None) -> dict[str, object]:
    """Set glibc's mmap and trim thresholds for this process (once; see the module's text).

    Returns what was done: ``{"tuned": True, "mmap_threshold_bytes": ...,
    "trim_threshold_bytes": ..., "arrow_pool": "system" or None}``, or ``{"tuned": False,
    "why": ...}``. Never raises."""
    if _DONE:
        return dict(_DONE)
    env = os.environ if environ is None else environ
    why = ""
    if env.get(ENV, "").strip().lower() == "default":
        why = f"{ENV}=default"
    elif any(k in env for k in GLIBC_OWN):
        why = "glibc's own MALLOC_*_ / GLIBC_TUNABLES settings are in the environment"
    elif not sys.platform.startswith("linux"):
        why = f"not Linux ({sys.platform})"
    result: dict[str, object] = {"tuned": False, "why": why}
    if not why:
        result = _mallopt_glibc()
        result["arrow_pool"] = None
        if result["tuned"] and "ARROW_DEFAULT_MEMORY_POOL" not in env:
            result["arrow_pool"] = _arrow_system_pool()
    if environ is None:
        _DONE.update(result)
    return result


def _mallopt_glibc() -> dict[str, object]:
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        version = libc.gnu_get_libc_version  # only glibc has it (musl does not)
        version.restype = ctypes.c_char_p
        mallopt = libc.mallopt
        mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        mallopt.restype = ctypes.c_int
        glibc = version().decode()
    except (OSError, AttributeError, ImportError, ValueError, TypeError):
        return {"tuned": False, "why": "no glibc mallopt in this process"}
    ok_mmap = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
    ok_trim = mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    return {
        "tuned": ok_mmap or ok_trim,
        "glibc": glibc,
        "mmap_threshold_bytes": MMAP_THRESHOLD_BYTES if ok_mmap else None,
        "trim_threshold_bytes": TRIM_THRESHOLD_BYTES if ok_trim else None,
        "why": "" if ok_mmap and ok_trim else "mallopt refused a value",
    }


def _arrow_system_pool() -> str | None:
    """pyarrow's default pool -> glibc malloc ("system"); None where that cannot be done."""
    try:
        import pyarrow

        pyarrow.set_memory_pool(pyarrow.system_memory_pool())
        return pyarrow.default_memory_pool().backend_name
    except Exception:  # noqa: BLE001 - an optional setting: pyarrow missing or refusing
        return None
