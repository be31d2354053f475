"""Atomic file writes for every file the application writes, and clear messages when the disk refuses one.

A write goes to a temporary file in the target's folder (``.<name>.<pid>.<random>.tmp``), is flushed and
fsync'ed, then renamed over the target with ``os.replace`` (atomic on POSIX and Windows) and the folder is
fsync'ed. Whatever stops it (an exception, Ctrl-C, kill -9, a full disk, a file-size limit), the target holds
either its previous content or the new one, never a mix.

Leftovers: a process killed between creating the temporary file and the rename leaves it behind. The name
carries the writer's pid, so :func:`clean_stale_temporaries` (run by the application before it writes into a
folder) removes exactly the temporary files of processes that are no longer alive, never a live writer's.

Errors: a write refused by the operating system (no space left, read-only folder, permission denied, the file
size limit of ``ulimit -f``, a disk quota) raises :class:`OutputError` naming the path, what happened and that
nothing was lost. ``ulimit -f`` normally kills a process with SIGXFSZ; :func:`atomic_write` ignores that signal
(from the main thread) so that the write fails with ``EFBIG`` instead and gets the same clear message.
"""

from __future__ import annotations

import errno
import io
import os
import re
import secrets
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any

__all__ = [
    "OutputError",
    "append_line",
    "atomic_path",
    "atomic_write",
    "clean_stale_temporaries",
    "describe",
    "pid_alive",
    "write_bytes",
    "write_text",
    "write_with",
]

_TEMP = re.compile(r"^\..+\.(\d+)\.[0-9a-f]{8}\.tmp$")

_REASONS = {
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "the disk quota is exhausted",
    errno.EFBIG: "the file size limit is reached (ulimit -f / RLIMIT_FSIZE)",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOENT: "the folder does not exist",
    errno.ENOTDIR: "a parent is not a folder",
    errno.EEXIST: "a file stands where its folder should be",
    errno.EISDIR: "it is a folder",
}


class OutputError(OSError):
    """The operating system refused to write an output file; the message names it and what happened."""

    def __str__(self) -> str:  # one line, without OSError's "[Errno 28]" prefix
        return str(self.strerror)


_ADVICE = {
    errno.ENOSPC: "free space",
    errno.EDQUOT: "free space",
    errno.EFBIG: "raise the limit (ulimit -f)",
    errno.EROFS: "write to another folder",
    errno.EACCES: "fix the folder's permissions",
    errno.EPERM: "fix the folder's permissions",
}


def describe(error: OSError) -> str:
    """What a refused file operation means, in words, with the errno name (e.g. "... read-only (EROFS)")."""
    reason = _REASONS.get(error.errno or -1, error.strerror or str(error))
    code = errno.errorcode.get(error.errno or -1, "")
    return f"{reason} ({code})" if code else reason


def _explain(path: Path, error: OSError, existed: bool) -> OutputError:
    reason = _REASONS.get(error.errno or -1, error.strerror or str(error))
    kept = f"{path} is unchanged" if existed else f"{path} was not created"
    code = errno.errorcode.get(error.errno or -1, "")
    advice = _ADVICE.get(error.errno or -1, "check the folder")
    out = OutputError(
        error.errno,
        f"cannot write {path}: {reason}{f' ({code})' if code else ''}. Nothing was lost: {kept} and no partial "
        f"file is left behind. {advice[0].upper()}{advice[1:]}, then run again",
    )
    out.filename = str(path)
    return out


_sigxfsz_done = False


def _ignore_file_size_signal() -> None:
    """SIGXFSZ kills the process at the size limit; ignored, the write fails with EFBIG and is reported."""
    global _sigxfsz_done
    if _sigxfsz_done or not hasattr(signal, "SIGXFSZ") or threading.current_thread() is not threading.main_thread():
        return
    try:
        if signal.getsignal(signal.SIGXFSZ) == signal.SIG_DFL:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        _sigxfsz_done = True
    except (ValueError, OSError):  # an embedding interpreter that forbids it: keep the default
        pass


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this machine (a process of another user counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def _fsync_folder(folder: Path) -> None:
    # The rename is durable only once the folder's entry is on disk; not every platform can open a folder.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb", **open_kwargs: Any) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on a clean exit it replaces ``path`` in one rename.

    Args:
        path: the file to write (its folder is created if needed).
        mode: ``"wb"`` or ``"w"`` (text; ``open_kwargs`` such as ``newline`` or ``encoding`` are passed on).

    Raises:
        OutputError: the operating system refused the write (nothing was changed, no temporary file is left).

    Example:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> with atomic_write(folder / "a.txt", "w") as f:
        ...     _ = f.write("done")
        >>> (folder / "a.txt").read_text(), sorted(p.name for p in folder.iterdir())
        ('done', ['a.txt'])
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    if mode == "w":
        open_kwargs.setdefault("encoding", "utf-8")
    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            f = open(tmp, mode, **open_kwargs)  # noqa: SIM115  # closed below, before the rename
        except OSError as error:
            raise _explain(path, error, path.exists()) from error  # nothing was renamed yet
        try:
            yield f
            f.flush()
            os.fsync(f.fileno())
        finally:
            f.close()


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary file name beside ``path`` for writers that take a name (exporters); on a clean exit the file
    written there replaces ``path`` in one rename, as :func:`atomic_write` does (same errors, same clean-up: the
    name is one :func:`clean_stale_temporaries` recognises).

    Raises:
        OutputError: the operating system refused the write (nothing was changed, no temporary file is left).
    """
    path = Path(path)
    _ignore_file_size_signal()
    existed = path.exists()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise _explain(path, error, existed) from error
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as error:
        # Whatever stopped the write (KeyboardInterrupt included), the target is untouched; drop the partial file.
        # (A file that could not be created cannot be removed either: on a read-only folder unlink fails too.)
        with suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(error, OSError) and not isinstance(error, OutputError) and error.errno in _REASONS:
            raise _explain(path, error, existed) from error
        raise
    _fsync_folder(path.parent)


def write_bytes(path: str | Path, data: bytes | bytearray | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`); returns ``path``."""
    path = Path(path)
    with atomic_write(path, "wb") as f:
        f.write(data)
    return path


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    return write_bytes(path, text.encode("utf-8"))


def write_with(path: str | Path, writer: Callable[[IO[bytes]], Any]) -> Path:
    """Serialise into memory with ``writer(buffer)`` first, then write the bytes atomically.

    Serialisers such as ``torch.save`` and ``np.save`` report a failed write in their own terms (``torch.save``:
    "enforce fail at inline_container.cc"); writing their finished bytes here turns a refused write into an
    :class:`OutputError` naming the path.
    """
    buffer = io.BytesIO()
    writer(buffer)
    return write_bytes(path, buffer.getbuffer())


def append_line(path: str | Path, line: str) -> None:
    """Append one line to a log file (logs grow by appending; a line cut short by a kill is dropped on resume).

    Raises:
        OutputError: the operating system refused the write (the earlier lines are intact).
    """
    path = Path(path)
    _ignore_file_size_signal()
    try:
        with open(path, "a", encoding="utf-8") as f:
            f.write(line.rstrip("\n") + "\n")
    except OSError as error:
        reason = _REASONS.get(error.errno or -1, error.strerror or str(error))
        out = OutputError(
            error.errno,
            f"cannot append to {path}: {reason}. Its earlier lines are intact (a line cut short is dropped when "
            "the run resumes); free space or fix the folder, then resume",
        )
        out.filename = str(path)
        raise out from error


def clean_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporary files of :func:`atomic_write` left in ``folder`` by processes that are no longer alive.

    Returns:
        The files removed.
    """
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        match = _TEMP.match(entry.name)
        if match is None or not entry.is_file():
            continue
        pid = int(match.group(1))
        if pid == os.getpid() or pid_alive(pid):
            continue
        try:
            entry.unlink()
            removed.append(entry)
        except OSError:  # a read-only folder: nothing to clean, and nothing will be written there either
            pass
    return removed
