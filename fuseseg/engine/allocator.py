"""Keep freed memory in the process: a CPU forward pass without page faults (glibc's ``malloc``).

A forward pass allocates and frees tensors of megabytes each. glibc hands allocations above its mmap threshold
(128 KiB at start, raised as large blocks are freed) straight to the kernel and gives them back when they are
freed, and it trims the top of its heap once enough of it is free. Either way the next forward pass touches fresh
pages, and each first touch of a page is a page fault that zeroes it. On a 2-core AMD EPYC, one thread, batch 1
(KITTI, 64 x 512), SqueezeSeg takes 8-15 thousand page faults per forward pass under glibc's defaults, about a
quarter of its latency; with :func:`retain_freed_memory` it takes almost none (``benchmarks/README.md``). A CPU
training step (forward and backward, batch 2) takes 15 % less for FuseSeg, 6 % less for SqueezeSeg.

The cost: the process keeps the memory it freed, so its resident size stays at its peak. That is what an
inference or benchmark process wants, and what replacing ``malloc`` (jemalloc, tcmalloc through ``LD_PRELOAD``,
as PyTorch's CPU tuning guide suggests) achieves as well. ``fuseseg train``, ``evaluate``, ``infer`` and ``bench``
call it unless ``--no-retain-memory`` is given; the libraries never change their host process's allocator.
"""

from __future__ import annotations

import ctypes
import sys

__all__ = ["retain_freed_memory"]

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_INT_MAX = 2**31 - 1
# The largest mmap threshold older glibc accepts (HEAP_MAX_SIZE / 2 on 64-bit systems); newer ones accept more.
_OLD_GLIBC_MMAP_MAX = 32 * 2**20


def retain_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse instead of returning it to the kernel, for the whole process.

    Sets ``M_MMAP_THRESHOLD`` (allocations served from the heap up to 2 GiB, 32 MiB on glibc versions that
    refuse more) and ``M_TRIM_THRESHOLD`` (the heap top is never trimmed), which also turns off glibc's dynamic
    thresholds. Processes forked afterwards (data loader workers) inherit it. Idempotent.

    Returns:
        ``True`` when glibc took both settings; ``False`` where there is nothing to set (not Linux / glibc, e.g.
        macOS, Windows, musl: the allocator is left as it was) or where glibc refused a setting.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.gnu_get_libc_version  # noqa: B018 (glibc only: musl's libc has no such symbol)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    mmap_set = mallopt(_M_MMAP_THRESHOLD, _INT_MAX) == 1 or mallopt(_M_MMAP_THRESHOLD, _OLD_GLIBC_MMAP_MAX) == 1
    # Only after the mmap threshold: a trim threshold alone freezes the mmap threshold where it stands (128 KiB in
    # a fresh process), which maps every tensor afresh and multiplies the page faults.
    return mmap_set and mallopt(_M_TRIM_THRESHOLD, _INT_MAX) == 1
