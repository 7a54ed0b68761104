"""A full disk, for the tests of what commands do when a write fails (imported by name, as ``processes``).

:func:`fill_disk` makes every write to a file under a folder raise ``OSError(ENOSPC)`` once the
files written there since hold ``budget`` bytes, as a full filesystem does: ``open``, ``Path.open``
and ``os.fdopen`` (the atomic writers) all return a handle that counts what it writes. Writers
in C that open files themselves (``cv2.imwrite``) are not covered.
"""

from __future__ import annotations

import builtins
import errno
import io
import os
from pathlib import Path

import pytest


class _Counted:
    """A writable file handle that fails with ``ENOSPC`` once the budget it shares is spent."""

    def __init__(self, handle, budget: list[int]) -> None:
        self._handle = handle
        self._budget = budget

    def write(self, data) -> int:
        size = len(data)
        if size > self._budget[0]:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._budget[0] -= size
        return self._handle.write(data)

    def __getattr__(self, name: str):
        return getattr(self._handle, name)

    def __enter__(self) -> "_Counted":
        return self

    def __exit__(self, *exc) -> None:
        self._handle.close()

    def __iter__(self):
        return iter(self._handle)


def _path_of(file) -> Path | None:
    if isinstance(file, int):
        try:
            return Path(os.readlink(f"/proc/self/fd/{file}"))
        except OSError:
            return None
    return Path(os.fspath(file)).absolute() if isinstance(file, (str, os.PathLike)) else None


def fill_disk(monkeypatch: pytest.MonkeyPatch, folder: Path, budget: int = 0) -> None:
    """Let files under ``folder`` take ``budget`` more bytes, then fail every write with ENOSPC."""
    real_open = io.open
    left = [budget]
    root = Path(folder).absolute()

    def counted_open(file, mode="r", *args, **kwargs):
        handle = real_open(file, mode, *args, **kwargs)
        path = _path_of(file)
        writing = any(flag in mode for flag in "wax+")
        if writing and path is not None and (path == root or root in path.parents):
            return _Counted(handle, left)
        return handle

    monkeypatch.setattr(io, "open", counted_open)
    monkeypatch.setattr(builtins, "open", counted_open)
