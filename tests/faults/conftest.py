"""Fault injection: killed writers, file-size limits, full and read-only file systems, hostile files.

Faults that end a process (kill -9, the file-size limit) run in a child Python process (``faultkit``); each test
then looks at what survived, byte for byte. A full or read-only file system is a small tmpfs mounted for the test
(skipped where mounting is not allowed). The tiny training setups are those of tests/engine/conftest.py.
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest


def _engine_fixtures() -> object:
    """The application tests' tiny setups (tests/engine/conftest.py), shared rather than copied."""
    spec = importlib.util.spec_from_file_location(
        "_engine_conftest", Path(__file__).parents[1] / "engine" / "conftest.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_engine = _engine_fixtures()
TINY = _engine.TINY  # type: ignore[attr-defined]
tiny_cache = _engine.tiny_cache  # type: ignore[attr-defined]
tiny_config = _engine.tiny_config  # type: ignore[attr-defined]
run_cli = _engine.run_cli  # type: ignore[attr-defined]


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 2 MB tmpfs mounted for the test (skipped without the right to mount)."""
    mount = tmp_path / "tmpfs"
    mount.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)
