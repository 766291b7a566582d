"""One setting of glibc's allocator for every capsprep process: big buffers go back to the system when freed.

glibc serves an allocation above its mmap threshold (128 KB at start) with its own mapping and unmaps it on
free, but each such free raises the threshold (up to 32 MB): after the first render shard, the next shard's
buffers (26 MB of layers) came from the heap and stayed there, so each worker's memory grew with the
shards it had rendered, and so did the plan's error on it. A fixed threshold turns that adjustment off.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_MMAP_THRESHOLD = -3  # glibc's malloc.h
THRESHOLD = 1 << 20  # 1 MiB: a shard's arrays, a decoded tile (0.25-1 MB) stay on the heap


def return_big_buffers() -> bool:
    """Fix the mmap threshold (glibc only; elsewhere nothing to do). True when it was set."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        return bool(libc and libc.mallopt(M_MMAP_THRESHOLD, THRESHOLD))
    except (OSError, AttributeError):  # not glibc (macOS, musl without mallopt)
        return False
