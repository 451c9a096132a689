"""The node process's memory: its resident set size, glibc's mmap threshold, freed heap given back.

No rclpy here; the glibc calls are no-ops where glibc is not the C library.
"""
from __future__ import annotations

import ctypes
import math
import os
from pathlib import Path

__all__ = ["MMAP_THRESHOLD_BYTES", "fix_mmap_threshold", "malloc_trim", "rss_mb"]

# glibc's mmap threshold is dynamic: it rises to the size of the largest mmapped block freed
# (up to 32 MiB), and from then on the per-step buffers (render atlases, feature maps: 0.1 to
# tens of MiB) come from the heap arenas, which fragment and do not shrink. Measured on the
# street node (six configure / frame / cleanup cycles, issue 9): RSS after cleanup wandered
# 439-516 MB with the dynamic threshold and stayed at 438-443 MB with 16 MiB fixed; after a frame
# 623-716 MB against 551-595 MB; a standalone refinement took about 5 % longer (median of six
# runs, 21.4 s against 20.4 s). 1 MiB fixed held memory flatter still but cost 28 %.
MMAP_THRESHOLD_BYTES = 16 * 1024 * 1024


def rss_mb(pid: int | str = "self") -> float:
    """A process's resident set size (VmRSS from /proc, KiB / 1024, as every RSS figure of the
    project); NaN where there is none."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


def malloc_trim() -> None:
    """Give freed heap memory back to the OS (glibc): after cleanup and after each refinement."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def fix_mmap_threshold(nbytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold at ``nbytes`` (blocks at least that large are mmapped and go
    back to the OS when freed), unless the user set MALLOC_MMAP_THRESHOLD_; True if set."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(-3, int(nbytes)))  # -3: M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False
