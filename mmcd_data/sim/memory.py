"""Keep freed memory in the process for reuse, for the generator's frame loop.

Each frame allocates and frees the same few megabytes of arrays (ray buffers, hits, colours, the
shadow rays' bins). glibc's malloc hands blocks of 128 KiB and more back to the kernel when they
are freed, so every frame takes page faults to map them in again and the kernel zeroes them each
time; measured on the generator's frame loop, that is about a tenth of its time (BENCHMARKS.md,
"Generator"). With blocks taken from the heap and the heap not trimmed, a worker keeps its peak
footprint (a few hundred MB) and reuses it. Other C libraries are left as they are.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# mallopt(3) parameters (glibc's malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's ceiling for it on 64-bit systems
TRIM_THRESHOLD_BYTES = 1 << 30

_done = False


def keep_freed_memory() -> bool:
    """Once per process: serve blocks up to 32 MiB from the heap and do not give the heap back.
    Returns whether the C library took the settings (glibc on Linux does)."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False  # not glibc: nothing to tune
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    ok = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
    ok = mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1 and ok
    _done = ok
    return ok
