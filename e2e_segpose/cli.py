"""The ``segpose`` command line.

Each subcommand lives in its own module under :mod:`e2e_segpose.commands` and exposes
``add_parser(subparsers)``, which registers its arguments and sets ``func`` (called with the
parsed namespace; its return value is the exit status). Modules are discovered, so adding a
subcommand means adding one module; modules whose name starts with ``_`` are shared helpers.

Every way a command can fail ends in one line on stderr and no traceback:

- a bad argument or input (``ValueError``, ``OSError``): ``segpose CMD: error: ...``, exit status 2;
- Ctrl-C or SIGTERM: ``segpose CMD: interrupted`` (with how to resume, for the commands that
  resume: those that set ``resumable``), exit status 130 or 143. SIGTERM is raised in the main
  process as :class:`Terminated`, a ``KeyboardInterrupt``, so that it takes the path Ctrl-C takes
  (progress recorded, workers stopped); forked worker processes keep the default action.

A run that fails leaves no empty ``--out`` folder behind.

Threads: ``--threads N`` (before the subcommand) sets torch's intra-op threads; by default torch
takes one per core, the fastest on a quiet machine. When other jobs share the cores, ``--threads 1``
keeps a step near its time alone, where the default slows down several times
(``tests/benchmarks/test_bench_threads.py`` measures both).
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import shutil
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from e2e_segpose import __version__, commands
from e2e_segpose.commands._shared import positive_int

INTERRUPTED_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}
"""Exit status after an interruption: 128 + the signal number, as a shell reports a killed process."""


class UsageError(Exception):
    """A command line that does not parse: ``prog`` is ``segpose CMD``."""

    def __init__(self, prog: str, message: str) -> None:
        super().__init__(message)
        self.prog = prog


class Terminated(KeyboardInterrupt):
    """SIGTERM received by the main process (handled as Ctrl-C is)."""


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors :func:`main` reports as one line (no usage block)."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(self.prog, message)


def build_parser() -> argparse.ArgumentParser:
    """The ``segpose`` argument parser with every subcommand of :mod:`e2e_segpose.commands`."""
    parser = _Parser(prog="segpose", description="Segmentation-driven 6D object pose estimation.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="torch intra-op threads (default: one per core); 1 when other jobs share the machine",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue  # shared helpers, not subcommands
        importlib.import_module(f"{commands.__name__}.{info.name}").add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``segpose`` console script; returns the exit status."""
    prog, args = "segpose", None
    with _sigterm_as_interrupt():
        try:
            parser = build_parser()  # in the try: a Ctrl-C while the subcommands import is reported too
            argv = sys.argv[1:] if argv is None else list(argv)
            args = parser.parse_args(argv)
            args.command_line = ["segpose", *argv]  # what a report says produced it
            if not hasattr(args, "func"):
                parser.print_help()
                return 2
            prog = f"segpose {args.command}"
            if args.threads is not None:
                import torch

                torch.set_num_threads(args.threads)
            with _no_empty_folder_left(getattr(args, "out", None)):
                return int(args.func(args) or 0)
        except UsageError as exc:
            _report(f"{exc.prog}: error: {exc}")
            return 2
        except (ValueError, OSError) as exc:
            _report(f"{prog}: error: {exc}")
            return 2
        except KeyboardInterrupt as exc:
            _report(f"{prog}: interrupted{_resume_hint(args)}")
            return INTERRUPTED_STATUS[signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT]


def _report(message: str) -> None:
    """``message`` on stderr, on a line of its own even when a progress bar is on screen."""
    from tqdm import tqdm

    tqdm.write(message, file=sys.stderr)


def _resume_hint(args: argparse.Namespace | None) -> str:
    if not getattr(args, "resumable", False):
        return ""
    again = "the same command" if getattr(args, "resume", True) else "the same command with --resume"
    return f"; re-run {again} to resume"


def _raise_terminated(signum, frame) -> None:
    raise Terminated


def _fork_hook(block: bool, default: bool = False) -> Callable[[], None]:
    """A fork hook acting while :func:`_raise_terminated` handles SIGTERM: block SIGTERM around the fork (a
    SIGTERM sent meanwhile waits instead of being lost), then in the child restore the default action,
    which kills a worker at once even where it runs no Python code."""

    def hook() -> None:
        if signal.getsignal(signal.SIGTERM) is _raise_terminated:
            if default:
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.pthread_sigmask(signal.SIG_BLOCK if block else signal.SIG_UNBLOCK, {signal.SIGTERM})

    return hook


if hasattr(os, "register_at_fork"):
    os.register_at_fork(
        before=_fork_hook(block=True),
        after_in_parent=_fork_hook(block=False),
        after_in_child=_fork_hook(block=False, default=True),
    )


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """While inside, SIGTERM raises :class:`Terminated` in this process (forked workers keep the default)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextmanager
def _no_empty_folder_left(out: str | None) -> Iterator[None]:
    """Remove ``out`` when it did not exist before and the run fails having written no file in it."""
    fresh = out is not None and not Path(out).exists()
    try:
        yield
    except BaseException:
        if fresh and Path(out).is_dir() and not any(p.is_file() for p in Path(out).rglob("*")):
            shutil.rmtree(out, ignore_errors=True)
        raise


if __name__ == "__main__":
    sys.exit(main())
