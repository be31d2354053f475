"""``retain_freed_memory``: glibc keeps freed memory, so repeated forward passes stop faulting pages in.

Page faults are counted (``getrusage``), not timed: the count is a property of the allocator, the same on any
machine, where a latency would depend on it.
"""

from __future__ import annotations

import platform
import subprocess
import sys
import textwrap

import pytest

from fuseseg.engine import allocator
from fuseseg.engine.allocator import retain_freed_memory

glibc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="mallopt is glibc's",
)

# A real batch-1 SqueezeSeg forward pass (the bundled KITTI frame), five times after two warm-up passes; prints
# the median of the minor page faults per pass (a pass in which the kept heap still grows to its peak faults once).
_FAULTS = textwrap.dedent(
    """
    import resource, sys, warnings
    import torch
    from fuseseg.engine.allocator import retain_freed_memory
    if sys.argv[1] == "retain":
        assert retain_freed_memory()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    from fuseseg.engine.bench import bench_input
    from fuseseg.models import build_model
    batch = bench_input()
    model = build_model("sqseg").eval()
    inputs = {k: batch[k] for k in ("range_image", "mask")}
    faults = []
    with torch.inference_mode():
        for _ in range(2):
            model(**inputs)
        for _ in range(5):
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            model(**inputs)
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(sorted(faults)[2])
    """
)


def _faults_per_pass(mode: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, timeout=300, check=True
    ).stdout
    return int(out.split()[-1])


@glibc
def test_forward_passes_stop_faulting():
    system, retained = _faults_per_pass("system"), _faults_per_pass("retain")
    # glibc's defaults: thousands of fresh pages per pass (8-15 thousand measured); retained: almost none.
    assert system > 1000
    assert retained < system / 20


@glibc
def test_idempotent_in_process():
    # The pytest process keeps its memory afterwards: harmless, and what the command line does.
    assert retain_freed_memory() and retain_freed_memory()


def test_nothing_to_set_off_glibc(monkeypatch):
    monkeypatch.setattr(allocator.sys, "platform", "darwin")
    assert retain_freed_memory() is False


def test_command_line_applies_it_unless_told_not_to(monkeypatch):
    from fuseseg import cli

    calls = []
    monkeypatch.setattr(allocator, "retain_freed_memory", lambda: calls.append(True) or True)
    monkeypatch.setitem(cli._COMMANDS, "bench", lambda args: 0)
    assert cli.main(["bench"]) == 0 and calls == [True]
    assert cli.main(["bench", "--no-retain-memory"]) == 0 and calls == [True]
    assert not hasattr(cli.build_parser().parse_args(["export", "--checkpoint", "x", "--out", "y"]), "retain_memory")


@glibc
@pytest.mark.parametrize("flag", [[], ["--no-retain-memory"]])
def test_bench_table_says_whether_memory_was_kept(capsys, flag):
    from fuseseg import cli

    args = ["bench", "--variants", "sqseg", "--control-points", "", "--repeats", "1", "--warmup", "0", *flag]
    assert cli.main(args) == 0
    header = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("Latency per forward pass"))
    assert ("freed memory kept in the process" in header) == (not flag)
