"""Atomic file writes that honour the user's umask, shared by the BOP writers and the checkpoints.

A file is written under a temporary name in its folder (``.<name>.tmp-<pid>-<random>``) and moved
into place with ``os.replace``, so an interrupted writer never leaves a partial file under the
final name. The temporary file is created with mode ``0o666`` masked by the process's umask (as
``open`` does), not ``0o600`` as ``tempfile.mkstemp`` would: under umask ``022`` the result is
``0o644``, readable by the other users, as any other file they write. A write that fails for
want of space (or any other ``OSError``, also one that a library such as ``torch.save`` wraps in
its own exception) raises an ``OSError`` naming the file: ``cannot write OUT/checkpoint.pt: No
space left on device``. :func:`remove_temp_files` clears what a killed writer left behind.

:func:`folder_lock` gives one process at a time a folder (``fcntl.flock`` on ``FOLDER/.lock``,
released by the system when the process dies, however it dies).
"""

from __future__ import annotations

import csv
import io
import os
import secrets
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

__all__ = [
    "LOCK_NAME",
    "TEMP_MARKER",
    "FolderInUse",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_csv",
    "atomic_write_path",
    "folder_lock",
    "remove_temp_files",
]

LOCK_NAME = ".lock"
"""The lock file :func:`folder_lock` holds in its folder (removed when released)."""

TEMP_MARKER = ".tmp-"
"""Part of every temporary file name the writers use (``.<name>.tmp-<pid>-<random>``)."""

_CREATE_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_CLOEXEC", 0)


def _create_temp(path: Path) -> tuple[int, Path]:
    """A new temporary file beside ``path``: its descriptor and name (mode ``0o666 & ~umask``)."""
    for _ in range(100):
        tmp = path.with_name(f".{path.name}{TEMP_MARKER}{os.getpid()}-{secrets.token_hex(4)}")
        try:
            return os.open(tmp, _CREATE_FLAGS, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary file name beside {path}")


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object], *, durable: bool = False) -> Path:
    """Write ``path`` atomically: ``write(handle)`` fills a temporary file, then ``os.replace``.

    Args:
        path: destination file (its folder must exist).
        write: writes the content to the binary handle it is given.
        durable: ``fsync`` the content before the rename (survives a power loss, not only the
            process dying).

    Returns:
        ``path`` as a ``Path``. On any exception (including ``KeyboardInterrupt``) the temporary
        file is removed and an existing ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp = _create_temp(path)

    def fill() -> None:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            if durable:
                handle.flush()
                os.fsync(handle.fileno())

    _replace_with(path, tmp, fill)
    return path


def atomic_write_path(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Write ``path`` atomically with a writer that takes a file name: ``write(temporary path)``, then ``os.replace``.

    For writers that open the file themselves (``write_table_csv(table, path)``); the temporary
    name does not end as ``path`` does, so a writer that picks its format from the suffix needs
    :func:`atomic_write` instead. Errors as :func:`atomic_write`.
    """
    path = Path(path)
    fd, tmp = _create_temp(path)
    os.close(fd)
    _replace_with(path, tmp, lambda: write(tmp))
    return path


def _replace_with(path: Path, tmp: Path, fill: Callable[[], object]) -> None:
    """``fill()`` the temporary file ``tmp``, then move it onto ``path``; on any exception remove ``tmp``.

    An ``OSError`` behind the exception (raised, or the context of what a library raised in its
    place) comes out as an ``OSError`` with its ``errno`` that names ``path``.
    """
    try:
        fill()
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        cause = _os_error_behind(exc)
        if cause is None:
            raise
        error = OSError(f"cannot write {path}: {cause.strerror or cause}")
        error.errno = cause.errno
        raise error from exc


def _os_error_behind(exc: BaseException) -> OSError | None:
    """``exc`` if it is an ``OSError``, else the ``OSError`` it was raised in handling (if any);
    ``None`` for an interruption (``KeyboardInterrupt``), which stays what it is."""
    seen: BaseException | None = exc
    while seen is not None and not isinstance(seen, (OSError, KeyboardInterrupt)):
        seen = seen.__cause__ or seen.__context__
    return seen if isinstance(seen, OSError) and not isinstance(exc, KeyboardInterrupt) else None


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`)."""
    return atomic_write(path, lambda handle: handle.write(data))


def atomic_write_csv(path: str | Path, rows: Sequence[Mapping[str, object]]) -> Path:
    """Write ``rows`` as a UTF-8 CSV table (columns: the first row's keys) atomically to ``path``."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_bytes(path, text.getvalue().encode("utf-8"))


def _writer_alive(name: str) -> bool:
    """Whether the process whose id a temporary file's name holds (``.<name>.tmp-<pid>-<random>``) runs,
    other than this one (a file named with this process's id, found before it writes any, is a dead
    process's whose id was reused)."""
    pid_text = name.rsplit(TEMP_MARKER, 1)[1].split("-", 1)[0]
    if not pid_text.isdigit() or int(pid_text) in (0, os.getpid()):
        return False
    try:
        os.kill(int(pid_text), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def remove_temp_files(folder: str | Path, *, dead_writers_only: bool = False) -> int:
    """Delete the writers' leftover temporary files directly in ``folder``; returns how many.

    ``dead_writers_only`` keeps the files of writers that still run (another process writing in
    the folder now); call it so before this process writes there.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    stale = [p for p in folder.iterdir() if p.name.startswith(".") and TEMP_MARKER in p.name and p.is_file()]
    if dead_writers_only:
        stale = [p for p in stale if not _writer_alive(p.name)]
    for p in stale:
        p.unlink(missing_ok=True)
    return len(stale)


class FolderInUse(OSError):
    """Another process holds the :func:`folder_lock` of a folder."""


@contextmanager
def folder_lock(folder: str | Path, purpose: str = "writer") -> Iterator[Path]:
    """Hold ``folder``'s lock while inside (the folder is created if missing); yields the lock file.

    The lock is ``fcntl.flock`` on ``folder/.lock`` (:data:`LOCK_NAME`), which holds the holder's
    process id. The system releases it when the process ends, however it ends (``kill -9``
    included), so a dead holder never blocks the folder; a live one's file is removed on release.
    Where ``fcntl`` is missing (Windows) nothing is locked.

    Args:
        folder: the folder to lock.
        purpose: what holds the lock, as :class:`FolderInUse`'s message names the other holder
            (``"training run"``: ``OUT is in use by another training run (process 1234)``).

    Raises:
        FolderInUse: another process holds the lock, naming ``folder``, ``purpose`` and its process id.
    """
    try:
        import fcntl
    except ImportError:  # no flock: run unlocked
        yield Path(folder) / LOCK_NAME
        return
    path = Path(folder) / LOCK_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.read(fd, 32).decode("ascii", "replace").strip()
            os.close(fd)
            raise FolderInUse(
                f"{folder} is in use by another {purpose} (process {pid or 'unknown'}); "
                "wait until it ends, or use another folder"
            ) from None
        if _same_file(fd, path):
            break
        os.close(fd)  # its last holder removed that file as we opened it: lock the new one
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode("ascii"))
    try:
        yield path
    finally:
        path.unlink(missing_ok=True)  # while holding it, so no one locks a file that is gone
        os.close(fd)


def _same_file(fd: int, path: Path) -> bool:
    """Whether the open descriptor ``fd`` is the file at ``path`` now."""
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False
