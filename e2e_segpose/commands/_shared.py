"""Arguments, recipe overrides and message wording shared by the subcommands (not a subcommand itself)."""

from __future__ import annotations

import argparse
from dataclasses import replace


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """``--data``, ``--out``, ``--resume``, ``--device`` and ``--epochs`` of a training command."""
    parser.add_argument("--data", required=True, help="BOP dataset root (holds models/ and the recipe's split)")
    parser.add_argument("--out", required=True, help="output folder: checkpoint.pt, history.csv, loss.png")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    parser.add_argument("--epochs", type=int, default=None, help="override the recipe's number of epochs")


def with_epochs(recipe, epochs: int | None):
    """``recipe`` with ``[optim] epochs`` replaced when ``epochs`` is given."""
    return recipe if epochs is None else replace(recipe, optim=replace(recipe.optim, epochs=epochs))


def counted(count: int, noun: str) -> str:
    """``"1 image"``, ``"3 images"``: a count with its noun in the right number (regular plurals)."""
    return f"{count} {noun}" if count == 1 else f"{count} {noun}s"
