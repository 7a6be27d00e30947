"""Keep freed memory in the process, so that a scan's arrays are not faulted in twice.

glibc hands every allocation over its mmap threshold to the kernel as a mapping of its own and
unmaps it when freed; the next array of that size then takes a page fault on each 4 KiB page it
touches. The pipeline allocates and frees arrays of a few to a hundred MB in each stage, so a
fresh process (``damage-inspect detect``) spends a fifth of its stage time in page faults.
:func:`keep_freed_memory` raises the threshold and keeps freed memory for reuse (``mallopt``,
the settings of the ``MALLOC_*_`` environment variables), the state a warm process reaches by
itself through glibc's sliding threshold. Peak memory is unchanged: what is kept is memory the
process used already. Elsewhere than glibc on Linux it does nothing. The nodes leave the
allocator as it is: they are long-lived, and the sliding threshold serves them.
"""

from __future__ import annotations

import ctypes
import sys

# mallopt's parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

#: Allocations larger than this still get their own mapping (glibc's ceiling on 64-bit: 32 MiB).
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Free memory at the heap's top kept before it is given back to the system.
TRIM_THRESHOLD = 1024 * 1024 * 1024
#: Extra heap asked for with each growth, so that growing is rare.
TOP_PAD = 64 * 1024 * 1024

_done = False


def keep_freed_memory(trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Tune glibc's allocator for large, short-lived numpy arrays; once a process.

    ``trim_threshold`` bytes of free memory at the heap's top are kept before any is given
    back. Returns True when the settings were taken (glibc), False elsewhere. Call it before
    the first large allocation.
    """
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok = all(mallopt(option, value) == 1 for option, value in (
        (_M_MMAP_THRESHOLD, MMAP_THRESHOLD),
        (_M_TRIM_THRESHOLD, int(trim_threshold)),
        (_M_TOP_PAD, TOP_PAD)))
    _done = ok
    return ok
