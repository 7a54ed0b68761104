"""Ctrl-C held back while code that would swallow it runs, and delivered after.

A ``KeyboardInterrupt`` raised inside code that catches every exception is lost: trimesh wraps
each optional import it tries in ``except BaseException``, so a Ctrl-C during ``import trimesh``
would let the run go on to its end; a fork hook or a worker pool's start can swallow it likewise.
:func:`deferred_sigint` records a SIGINT taken meanwhile (in the main thread, whose handler it
swaps for a recorder) and acts on it on leaving, as the previous handler would have.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["deferred_sigint"]


@contextmanager
def deferred_sigint() -> Iterator[None]:
    """Record a SIGINT taken in the block and deliver it on leaving (``KeyboardInterrupt`` by default).

    Outside the main thread, where handlers cannot be set, the block runs unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    handler = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if handler is None else handler)
    if received:
        _deliver_sigint(handler)


def _deliver_sigint(handler: Any) -> None:
    """Act on a recorded SIGINT as ``handler`` (what ``signal.signal`` returned) would have."""
    if callable(handler):
        handler(signal.SIGINT, None)  # Python's default_int_handler raises KeyboardInterrupt
    elif handler != signal.SIG_IGN:
        signal.raise_signal(signal.SIGINT)  # the default action (None: a handler set outside Python)
