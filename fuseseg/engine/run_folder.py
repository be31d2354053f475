"""A training run's folder: which files make a run, who may write it (a lock), and starting over on request.

Guard: a folder that holds a run (any of :data:`RUN_FILES`) is continued only with ``--resume`` and replaced only
with ``--overwrite``; anything else is refused, so a second ``fuseseg train`` never replaces a finished run's
checkpoints or appends to its logs by accident.

Lock: ``<folder>/.lock`` holds the owner's pid, host and start time, and the owner keeps an exclusive ``flock`` on
it. The kernel drops the ``flock`` when its process ends in any way (kill -9 included), so a lock file that nobody
holds is stale: the next run takes it over and says whose it was. Where ``flock`` is unavailable (not POSIX), the
file is created exclusively instead and a lock whose pid is no longer alive on this host counts as stale.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

from fuseseg.engine.atomic import describe, pid_alive

try:
    import fcntl
except ImportError:  # pragma: no cover  (Windows)
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_NAME", "RUN_FILES", "RunFolderError", "RunLock", "check_run_folder", "clear_run", "run_files"]

#: The files ``fuseseg train`` writes into ``train.out_dir``.
RUN_FILES = (
    "last.pt",
    "best.pt",
    "config.yaml",
    "steps.jsonl",
    "metrics.jsonl",
    "metrics.csv",
    "changes.jsonl",
)
LOCK_NAME = ".lock"


class RunFolderError(ValueError):
    """The run folder holds another run, or another process is writing it."""


def run_files(folder: str | Path) -> list[Path]:
    """The files of a run present in ``folder``."""
    folder = Path(folder)
    return [folder / name for name in RUN_FILES if (folder / name).exists()]


def check_run_folder(folder: str | Path, resume: bool, overwrite: bool) -> None:
    """Refuse to start a new run in a folder that holds one, unless resuming or overwriting.

    Raises:
        RunFolderError: the folder holds a run and neither ``resume`` nor ``overwrite`` is set.
        ValueError: both are set.
    """
    if resume and overwrite:
        raise ValueError("give --resume (continue the run) or --overwrite (replace it), not both")
    found = run_files(folder)
    if found and not resume and not overwrite:
        names = ", ".join(p.name for p in found)
        raise RunFolderError(
            f"{folder} holds a run ({names}): continue it with --resume, replace it with --overwrite, "
            "or set another train.out_dir"
        )


def clear_run(folder: str | Path) -> list[Path]:
    """Delete the run files of ``folder`` (for ``--overwrite``); returns what was deleted."""
    removed = run_files(folder)
    for path in removed:
        path.unlink()
    return removed


def _describe(info: dict[str, Any]) -> str:
    started = info.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    return f"process {info.get('pid', '?')} on {info.get('host', '?')} (since {when})"


def _read(path: Path) -> dict[str, Any]:
    try:
        info = json.loads(path.read_text())
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}


class RunLock:
    """An exclusive lock on a run folder (see the module docstring).

    Args:
        folder: the run folder (created if needed).
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None
        self.took_over: dict[str, Any] | None = None  # the stale lock's owner, when one was taken over

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunLock:
        """Take the lock.

        Raises:
            RunFolderError: another live process holds it (named in the message).
        """
        if self._fd is not None:
            return self
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            if fcntl is None:  # pragma: no cover
                return self._acquire_exclusive()
            return self._acquire_flock()
        except OSError as error:  # a read-only or foreign folder: nothing was written
            raise RunFolderError(f"cannot lock {self.path}: {describe(error)}; train into a writable folder") from None

    def _acquire_flock(self) -> RunLock:
        assert fcntl is not None
        for _ in range(5):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise RunFolderError(
                    f"{self.folder} is being written by {_describe(_read(self.path))}: wait for that run to end, "
                    "stop it, or set another train.out_dir"
                ) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the previous owner removed the file between our open and flock: lock the new one
                os.close(fd)
                continue
            previous = _read(self.path)
            if previous and previous.get("pid") != os.getpid():
                self.took_over = previous
            try:
                self._write(fd)
            except OSError:  # a full disk: give the lock up again
                os.close(fd)
                raise
            self._fd = fd
            return self
        raise RunFolderError(f"could not lock {self.path}: it keeps changing (another process takes it)")

    def _write(self, fd: int) -> None:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "argv": sys.argv}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        os.fsync(fd)

    def _acquire_exclusive(self) -> RunLock:  # pragma: no cover  (platforms without flock)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                info = _read(self.path)
                if info.get("host") == socket.gethostname() and not pid_alive(int(info.get("pid", 0))):
                    self.took_over = info
                    self.path.unlink(missing_ok=True)
                    continue
                raise RunFolderError(
                    f"{self.folder} is being written by {_describe(info)}: wait for that run to end, stop it, or "
                    f"set another train.out_dir (if that process is gone, delete {self.path})"
                ) from None
            self._write(fd)
            self._fd = fd
            return self
        raise RunFolderError(f"could not lock {self.path}")

    def release(self) -> None:
        """Give the lock up (removing the file first, while it is still held)."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):  # a folder that became read-only: the flock still goes with the fd
            self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
