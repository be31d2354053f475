"""Helpers of the fault-injection tests: child processes with a fault switch, file hashes, a dead pid.

``run_child(script, kill_at=...)`` runs ``script`` in a child Python that SIGKILLs itself at a chosen point of an
atomic write: ``"mid-write"`` (half of the bytes are in the temporary file), ``"before-rename"`` (all bytes
written and fsync'ed, the rename not yet done); ``fsize`` sets its file-size limit (``ulimit -f``).
"""

from __future__ import annotations

import hashlib
import os
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

#: Prepended to every child script: the fault switch, read from the environment.
_PRELUDE = """
import os, signal, sys
import fuseseg.engine.atomic as _atomic

_point = os.environ.get("FAULT_KILL_AT")
if _point == "before-rename":
    def _replace(src, dst):
        os.kill(os.getpid(), signal.SIGKILL)
    _atomic.os.replace = _replace
elif _point == "mid-write":
    _real_open = open
    class _Half:
        def __init__(self, f):
            self._f = f
        def write(self, data):
            data = bytes(data)
            self._f.write(data[: len(data) // 2])
            self._f.flush()
            os.fsync(self._f.fileno())
            os.kill(os.getpid(), signal.SIGKILL)
        def __getattr__(self, name):
            return getattr(self._f, name)
    def _open(path, mode="r", *args, **kwargs):
        f = _real_open(path, mode, *args, **kwargs)
        return _Half(f) if str(path).endswith(".tmp") else f
    _atomic.open = _open
"""


def sha(path: Path) -> str:
    """sha256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def tree(folder: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``folder``."""
    return {str(p.relative_to(folder)): sha(p) for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def run_child(
    script: str, *, kill_at: str | None = None, fsize: int | None = None, timeout: float = 120, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    """Run ``script`` in a child Python with the fault prelude; ``fsize``: RLIMIT_FSIZE in bytes."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    if kill_at:
        env["FAULT_KILL_AT"] = kill_at

    def limit() -> None:
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    code = _PRELUDE + textwrap.dedent(script)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env,
                          preexec_fn=limit, cwd=cwd)  # fmt: skip


def run_cli_limited(*args: str, fsize: int, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m fuseseg ARGS`` under a file-size limit (``ulimit -f``)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    cmd = [sys.executable, "-m", "fuseseg", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, preexec_fn=limit)


def remount_read_only(mount: Path) -> None:
    """Make a :func:`tmpfs` read-only (what it holds stays readable)."""
    subprocess.run(["mount", "-o", "remount,ro", str(mount)], check=True, capture_output=True)


def dead_pid() -> int:
    """The pid of a process that has exited."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid
