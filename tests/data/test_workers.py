"""Worker processes leave Ctrl-C to their parent and do not outlive it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from processes import alive, children, ctrl_c_after

from e2e_segpose.data.workers import starting_workers

REPO_ROOT = Path(__file__).resolve().parents[2]

PARENT = """
import multiprocessing, time
from e2e_segpose.data.workers import quiet_worker

if __name__ == "__main__":
    pool = multiprocessing.get_context("spawn").Pool(1, quiet_worker)
    pool.apply(time.sleep, (0,))  # the worker has run quiet_worker
    pool.apply_async(time.sleep, (60,))
    print(pool._pool[0].pid, flush=True)
    time.sleep(60)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal and /proc are Linux's")
def test_a_worker_ignores_ctrl_c_and_dies_with_its_parent_even_when_killed_outright():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        os.kill(worker, signal.SIGINT)
        time.sleep(0.3)
        assert alive(worker)  # ignored: the parent decides
        parent.kill()  # SIGKILL: the parent cannot stop its workers itself
        parent.wait(timeout=10)
        deadline = time.monotonic() + 5
        while alive(worker) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not alive(worker)  # and not 60 s later, when its task would have ended
    finally:
        parent.kill()


def _to_this_thread():
    """Ctrl-C to this thread (it waits while this thread blocks SIGINT)."""
    return lambda: signal.pthread_kill(threading.get_ident(), signal.SIGINT)


def _to_another_thread():
    """Ctrl-C as the kernel hands it to a thread that does not block it (a progress bar's monitor, say)."""
    go = threading.Event()

    def wait_then_signal() -> None:
        go.wait()
        signal.pthread_kill(threading.get_ident(), signal.SIGINT)

    other = threading.Thread(target=wait_then_signal)
    other.start()  # before the block, so it does not inherit it
    return lambda: (go.set(), other.join())


@pytest.mark.skipif(not hasattr(signal, "pthread_kill"), reason="no POSIX signal masks")
@pytest.mark.parametrize("ctrl_c_to", [_to_this_thread, _to_another_thread], ids=["this", "another"])
def test_ctrl_c_while_starting_workers_is_raised_once_they_have_started(ctrl_c_to):
    send = ctrl_c_to()
    steps = []
    with pytest.raises(KeyboardInterrupt):
        with starting_workers():
            send()
            time.sleep(0.05)  # the Python handler would have run by now
            steps.append("started")
        steps.append("not reached")
    assert steps == ["started"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


MASK_WHILE_STARTING = """
import multiprocessing, signal
from e2e_segpose.data.workers import starting_workers

with starting_workers():
    multiprocessing.get_context("spawn").Lock()  # the first spawn lock of a process starts the resource tracker
    print(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))
"""


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="no POSIX signal masks")
def test_ctrl_c_stays_blocked_while_the_first_pool_starts_the_resource_tracker():
    """Started inside, CPython's resource tracker would unblock SIGINT for the workers started after it."""
    done = subprocess.run([sys.executable, "-c", MASK_WHILE_STARTING], cwd=REPO_ROOT, capture_output=True, text=True)
    assert (done.returncode, done.stdout) == (0, "True\n"), done.stderr


SYNTH = ["synth", "--n", "1000", "--width", "64", "--height", "48", "--workers", "2", "--quiet"]
"""Long enough (the images) that every delay below falls inside the run, even on a fast machine."""

SEGPOSE = [sys.executable, "-c", "import sys; from e2e_segpose.cli import main; sys.exit(main())"]
"""What the installed ``segpose`` script runs. (Under ``python -m e2e_segpose.cli`` an early Ctrl-C sometimes
ends the interpreter by the signal itself after the same message, which a shell reports as 130 too.)"""

CTRL_C_WINDOW = (0.0, 6.0)
"""Seconds after the pool starts (its first process, multiprocessing's resource tracker, appears): on a
loaded 2-core machine the two workers start one after the other (each imports torch) for about 8 s;
on a faster one the window reaches the rendering."""


RUN_WINDOW = (1.0, 11.0)
"""Seconds after the command starts: its imports (trimesh's among them, which would swallow a Ctrl-C
without :func:`e2e_segpose.interrupts.deferred_sigint`), the pool's start and the rendering."""


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("window", ["pool start", "whole run"])
def test_ctrl_c_at_random_moments_of_the_pool_start_always_ends_synth_with_one_line(tmp_path, window):
    """Ctrl-C to a real ``segpose synth --workers 2`` at seeded random moments from the start of its pool
    (one in each third of the window: the start of either worker, or the rendering) ends it every time:
    exit 130, one line, no process left."""
    lo, hi = CTRL_C_WINDOW if window == "pool start" else RUN_WINDOW
    edges = np.linspace(lo, hi, 4)
    delays = np.random.default_rng(25).uniform(edges[:-1], edges[1:])
    after = (lambda proc: bool(children(proc.pid))) if window == "pool start" else None
    failures = []
    for i, delay in enumerate(delays):
        command = [*SEGPOSE, *SYNTH, "--out", str(tmp_path / f"run{i}")]
        ended = ctrl_c_after(command, float(delay), cwd=REPO_ROOT, after=after)
        assert ended.signalled, f"ended before {delay:.2f} s"
        deadline = time.monotonic() + 5
        while any(alive(pid) for pid in ended.processes) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = sorted(pid for pid in ended.processes if alive(pid))
        if ended.returncode is None:
            failures.append(f"{delay:.2f} s: still running 60 s later; stderr: {ended.stderr[-400:]!r}")
        elif (ended.returncode, ended.stderr, left) != (
            130,
            "segpose synth: interrupted; re-run the same command to resume\n",
            [],
        ):
            failures.append(
                f"{delay:.2f} s: exit {ended.returncode}, processes left {left}, stderr {ended.stderr[-400:]!r}"
            )
    assert not failures, "\n".join(failures)
