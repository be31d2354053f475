"""Shared helpers of the benchmark suites (run with `make bench`; see benchmarks/README.md)."""

from __future__ import annotations

import gc
import os
import statistics
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import pytest
import torch

from fuseseg.engine.allocator import retain_freed_memory
from fuseseg.engine.bench import cpu_name

# FUSESEG_BENCH_RETAIN_MEMORY=1 times the suites with freed memory kept in the process, as the command line runs
# (fuseseg.engine.allocator); unset, with glibc's defaults, as a user's own script runs.
RETAIN_MEMORY = os.environ.get("FUSESEG_BENCH_RETAIN_MEMORY", "") == "1" and retain_freed_memory()


def alternated_medians(calls: Mapping[str, Callable[[], object]], rounds: int = 10) -> dict[str, float]:
    """Median seconds of each call over ``rounds`` rounds that make every call once, in turn: a shared machine's
    drift falls on all of them alike, where separately timed entries can drift apart."""
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def _status_kib(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1])
    raise KeyError(key)


def peak_memory_mib(fn: Callable[[], object]) -> float:
    """Peak resident-memory growth (MiB) while ``fn`` runs (Linux: resets VmHWM through /proc/self/clear_refs)."""
    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")  # resets the peak RSS to the current RSS
    before = _status_kib("VmRSS")
    fn()
    return (_status_kib("VmHWM") - before) / 1024


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a whole suite (``pytestmark = pytest.mark.usefixtures("one_thread")``), then restored."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def _machine_info(benchmark) -> None:
    benchmark.extra_info["cpu"] = cpu_name()
    benchmark.extra_info["threads"] = torch.get_num_threads()
    benchmark.extra_info["retain_memory"] = RETAIN_MEMORY
