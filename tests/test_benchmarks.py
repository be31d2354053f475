"""The benchmark suites still run: each ``benchmarks/test_bench_*.py`` once, untimed (``--benchmark-disable``).

``make bench`` times them; this keeps them from rotting between timing runs (a suite that reads its statistics
without checking that they exist fails only when the timing is off, and an API change breaks a suite that nothing
else imports). The suites set their own torch thread counts, so they run in a subprocess, not in this one.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUITES = sorted(p.name for p in (ROOT / "benchmarks").glob("test_bench_*.py"))


def test_the_suites_are_found():
    assert "test_bench_sampling.py" in SUITES and len(SUITES) >= 10


@pytest.mark.slow
def test_every_suite_runs_untimed():
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--benchmark-disable"]
    result = subprocess.run(
        [*command, *(f"benchmarks/{name}" for name in SUITES)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    assert " passed" in result.stdout.splitlines()[-1]
