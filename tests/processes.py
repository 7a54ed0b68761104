"""Processes seen through ``/proc`` (Linux) and commands sent Ctrl-C, for the tests that interrupt a command
and look for orphans.

Imported by name, as ``synthetic_outputs``: the suite puts ``tests/`` on ``sys.path``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


def _stat_fields(pid: int | str) -> list[str]:
    """The fields of ``/proc/<pid>/stat`` after the command name: state, parent pid, ..."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def children(pid: int) -> set[int]:
    """The processes whose parent is ``pid``."""
    found = set()
    for entry in Path("/proc").glob("[0-9]*"):
        try:
            if int(_stat_fields(entry.name)[1]) == pid:
                found.add(int(entry.name))
        except OSError:
            continue  # ended while listed
    return found


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, ended but not yet reaped, does not)."""
    try:
        return _stat_fields(pid)[0] != "Z"
    except OSError:
        return False


@dataclass(frozen=True)
class Interrupted:
    """How a command run by :func:`ctrl_c_after` ended.

    Attributes:
        returncode: its exit status; ``None`` when it had not ended ``timeout`` seconds after the
            signal (it was then killed).
        stderr: what it wrote on stderr.
        signalled: whether it still ran when the signal was due (``False``: it had ended before).
        processes: its child processes when the signal was sent (workers, multiprocessing's
            resource tracker).
    """

    returncode: int | None
    stderr: str
    signalled: bool
    processes: set[int]


def ctrl_c_after(
    command: list[str],
    delay: float,
    *,
    cwd: Path,
    after: Callable[[subprocess.Popen], bool] | None = None,
    timeout: float = 60,
) -> Interrupted:
    """Run ``command`` in a process group of its own and send the group SIGINT, as Ctrl-C in a terminal
    does, ``delay`` seconds after its start (or after ``after(process)`` first holds, polled every 10 ms);
    wait until every process holding its stderr has ended."""
    proc = subprocess.Popen(
        command, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        while after is not None and proc.poll() is None and not after(proc):
            time.sleep(0.01)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            pass
        processes = children(proc.pid)
        signalled = proc.poll() is None
        if signalled:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
            return Interrupted(None, err, signalled, processes)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return Interrupted(proc.returncode, err, signalled, processes)
