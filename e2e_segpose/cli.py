"""The ``segpose`` command line.

Each subcommand lives in its own module under :mod:`e2e_segpose.commands` and exposes
``add_parser(subparsers)``, which registers its arguments and sets ``func`` (called with the
parsed namespace; its return value is the exit status). Modules are discovered, so adding a
subcommand means adding one module; modules whose name starts with ``_`` are shared helpers.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from e2e_segpose import __version__, commands


def build_parser() -> argparse.ArgumentParser:
    """The ``segpose`` argument parser with every subcommand of :mod:`e2e_segpose.commands`."""
    parser = argparse.ArgumentParser(prog="segpose", description="Segmentation-driven 6D object pose estimation.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue  # shared helpers, not subcommands
        importlib.import_module(f"{commands.__name__}.{info.name}").add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``segpose`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"segpose {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
