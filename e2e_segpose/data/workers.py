"""Worker processes that leave interruptions to their parent: the synthesis pool, the training loaders.

Ctrl-C sends SIGINT to every process of the terminal's group; if each worker raised its own
``KeyboardInterrupt`` it would print a traceback (and could die half-way through sending a result,
which the parent then reads as a truncated pickle). :func:`quiet_worker` makes a worker ignore
SIGINT, so only the parent sees it and stops its workers, and makes the worker die with its parent
(Linux: ``PR_SET_PDEATHSIG``), so a parent killed outright leaves no orphan that keeps computing
and printing ``BrokenPipeError`` when it tries to send its result. A worker gets SIGINT from its
start, before it runs :func:`quiet_worker`, unless its parent starts it inside
:func:`starting_workers` (as CPython starts its resource tracker).

CPython's resource tracker (``multiprocessing.resource_tracker``), which a process starts with its
first ``spawn`` pool (or lock), unblocks SIGINT and SIGTERM in the thread that starts it. Started
inside :func:`starting_workers`, it would let the workers started after it take a Ctrl-C while
they import their modules, and a worker that dies before it has read its start-up data leaves its
parent waiting forever to write it. :func:`starting_workers` therefore starts the tracker first.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing import resource_tracker

from e2e_segpose.interrupts import deferred_sigint

__all__ = ["quiet_worker", "starting_workers"]

_MASKABLE = hasattr(signal, "pthread_sigmask")

_PR_SET_PDEATHSIG = 1
"""``prctl`` option: the signal this process gets when the thread that created it ends (``<linux/prctl.h>``)."""


def quiet_worker(*_: object) -> None:
    """Set up the calling worker process: SIGINT ignored, SIGTERM's default action, dies with its parent.

    Call it first thing in a worker (a ``multiprocessing.Pool`` initializer calls it; it takes and
    ignores any arguments, so it also serves as a ``DataLoader`` ``worker_init_fn``).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # also discards a SIGINT held since the start
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a forked worker may inherit a handler of its parent's
    if _MASKABLE:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    parent = multiprocessing.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # the parent died before prctl took effect
        os._exit(1)


@contextmanager
def starting_workers() -> Iterator[None]:
    """Hold Ctrl-C back while this thread starts worker processes (and threads); deliver it after.

    SIGINT is blocked in this thread, so the workers start with it blocked: one arriving before
    they run :func:`quiet_worker` waits in them and is then discarded. In this process a SIGINT
    taken meanwhile by another thread is only recorded (in the main thread the Python handler is
    swapped for a recorder), not raised in whatever code runs then (a fork hook would swallow it);
    on leaving, it is delivered as if it came just after: ``KeyboardInterrupt`` by default.

    The resource tracker is started (if it does not run) before SIGINT is blocked: starting it
    unblocks SIGINT, which would let the workers started afterwards be killed by a Ctrl-C.
    """
    if _MASKABLE:  # POSIX, where the tracker runs
        resource_tracker.ensure_running()  # unblocks SIGINT and SIGTERM when it starts the tracker
    with deferred_sigint():
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if _MASKABLE else None
        try:
            yield
        finally:
            if mask is not None:
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a held-back SIGINT reaches the recorder
