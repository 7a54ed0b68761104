"""Atomic writes: the content lands whole or not at all, with the mode the user's umask gives; the folder lock."""

from __future__ import annotations

import errno
import os
import signal
import stat
import subprocess
import sys

import pytest
import torch
from faults import fill_disk

from e2e_segpose.files import (
    LOCK_NAME,
    TEMP_MARKER,
    FolderInUse,
    atomic_write,
    atomic_write_bytes,
    atomic_write_path,
    folder_lock,
    remove_temp_files,
)


def _mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_files_get_the_mode_of_the_users_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"data")
        atomic_write(tmp_path / "b.bin", lambda handle: handle.write(b"synced"), durable=True)
    finally:
        os.umask(old)
    assert _mode(tmp_path / "a.bin") == _mode(tmp_path / "b.bin") == mode
    assert (tmp_path / "b.bin").read_bytes() == b"synced"


def test_an_interrupted_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "a.json"
    atomic_write_bytes(target, b"old")

    def dies(handle):
        handle.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, dies)
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["a.json"]
    (tmp_path / f".a.json{TEMP_MARKER}123-abc").write_bytes(b"a killed writer's leftover")
    (tmp_path / ".hidden").write_bytes(b"not a temporary file")
    assert remove_temp_files(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [".hidden", "a.json"]


def test_a_full_disk_is_an_os_error_naming_the_file_and_leaves_nothing(tmp_path, monkeypatch):
    fill_disk(monkeypatch, tmp_path, budget=100)
    writers = {
        "c.pt": lambda path: atomic_write(path, lambda handle: torch.save(torch.zeros(1000), handle), durable=True),
        "t.csv": lambda path: atomic_write_path(path, lambda tmp: tmp.write_text("x" * 1000)),
    }
    for name, write in writers.items():  # torch.save wraps the OSError in a RuntimeError: unwrapped
        with pytest.raises(OSError, match=f"^cannot write {tmp_path / name}: No space left on device$") as caught:
            write(tmp_path / name)
        assert caught.value.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == []


def test_only_dead_writers_temporary_files_are_removed(tmp_path):
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead, live = int(ended.stdout), os.getppid()
    for pid in (dead, live, os.getpid()):  # a file named with this process's id is a dead one's, reused
        (tmp_path / f".checkpoint.pt{TEMP_MARKER}{pid}-abcd").write_bytes(b"partial")
    assert remove_temp_files(tmp_path, dead_writers_only=True) == 2
    assert [p.name for p in tmp_path.iterdir()] == [f".checkpoint.pt{TEMP_MARKER}{live}-abcd"]


_HOLD_LOCK = """
import sys, time
from e2e_segpose.files import folder_lock
with folder_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_the_folder_lock_refuses_a_second_holder_and_dies_with_its_process(tmp_path):
    with folder_lock(tmp_path / "run") as lock:
        assert lock.read_text() == f"{os.getpid()}\n"
        with pytest.raises(FolderInUse, match=f"run is in use by another training run \\(process {os.getpid()}\\)"):
            with folder_lock(tmp_path / "run", "training run"):
                pass
    assert not lock.exists()  # released: nothing left in the folder
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "locked\n"
        with pytest.raises(FolderInUse, match=f"process {holder.pid}"):
            with folder_lock(tmp_path):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (tmp_path / LOCK_NAME).exists()  # killed outright: its file stays, but not its lock
    with folder_lock(tmp_path):
        pass
