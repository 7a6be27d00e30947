"""core.allocator: glibc's settings taken, once a process, within glibc's limits."""

from __future__ import annotations

import subprocess
import sys

from damage_inspection.core import allocator


def test_settings_are_taken_once_per_process_on_linux_and_nothing_is_done_elsewhere() -> None:
    code = ("from damage_inspection.core.allocator import keep_freed_memory as k; "
            "import numpy as np; a = k(); b = k(); x = np.ones(10_000_000); del x; "
            "print(a, b)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    taken = str(sys.platform.startswith("linux"))  # glibc's mallopt; elsewhere a no-op
    assert out.stdout.split() == [taken, taken]


def test_limits_are_within_glibcs_ceilings() -> None:
    # glibc refuses an mmap threshold above HEAP_MAX_SIZE / 2 (32 MiB on 64-bit).
    assert allocator.MMAP_THRESHOLD <= 32 * 1024 * 1024
    assert allocator.TRIM_THRESHOLD >= allocator.MMAP_THRESHOLD
