"""Arguments, recipe overrides and message wording shared by the subcommands (not a subcommand itself).

The argument types (``positive_int``, ``probability``, ``camera``, ``existing_file``, ``out_dir``,
``strategies``, ``device``...) check a value when it is parsed, so that a bad one is refused as
``segpose CMD: error: argument --x: ...`` before any dataset or model is loaded. Each raises
:class:`argparse.ArgumentTypeError` naming what is wrong; argparse prefixes the argument's name.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

from e2e_segpose.fusion.strategies import STRATEGY_FORMS


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """``--data``, ``--out``, ``--resume``, ``--force``, ``--device`` and ``--epochs`` of a training command."""
    parser.add_argument(
        "--data", required=True, type=existing_dir, help="BOP dataset root (holds models/ and the recipe's split)"
    )
    parser.add_argument(
        "--out", required=True, type=out_dir, help="output folder: checkpoint.pt, history.csv, loss.png"
    )
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument(
        "--force",
        action="store_true",
        help="start a new run in an OUT that holds a history.csv without its checkpoint.pt (overwrites that history)",
    )
    add_device_argument(parser)
    parser.add_argument("--epochs", type=positive_int, default=None, help="override the recipe's number of epochs")
    parser.add_argument(
        "--seed",
        type=non_negative_int,
        default=None,
        help="override the recipe's seed (saved with it beside the checkpoint)",
    )
    parser.set_defaults(resumable=True)


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    """``--device``: a torch device name, checked when parsed."""
    parser.add_argument(
        "--device", type=device, default=None, help="torch device (default: cuda if available, else cpu)"
    )


def add_batch_size_argument(parser: argparse.ArgumentParser) -> None:
    """``--batch-size``: test images per network pass in evaluation (:func:`e2e_segpose.evaluate.evaluate`)."""
    parser.add_argument(
        "--batch-size",
        type=positive_int,
        default=8,
        help="test images per network pass; their instances are scored together (default: 8)",
    )


def add_conf_threshold_argument(parser: argparse.ArgumentParser, advice: str = "") -> None:
    """``--conf-threshold``: the fusion's keypoint-confidence threshold; not given, ``FusionConfig``'s default.

    ``advice`` is appended to the help. :func:`fusion_config` turns the parsed value into the settings.
    """
    parser.add_argument(
        "--conf-threshold",
        type=probability,
        default=None,
        help="keypoint-confidence threshold of the fusion (default: the authors', FusionConfig.conf_threshold)"
        + advice,
    )


def fusion_config(conf_threshold: float | None):
    """The fusion's settings (``FusionConfig``) with ``--conf-threshold`` when given, else the authors'."""
    from e2e_segpose.fusion.types import FusionConfig

    return FusionConfig() if conf_threshold is None else FusionConfig(conf_threshold=conf_threshold)


def with_overrides(recipe, *, epochs: int | None = None, seed: int | None = None):
    """``recipe`` with ``[optim] epochs`` and ``seed`` replaced where given."""
    if epochs is not None:
        recipe = replace(recipe, optim=replace(recipe.optim, epochs=epochs))
    return recipe if seed is None else replace(recipe, seed=seed)


def counted(count: int, noun: str) -> str:
    """``"1 image"``, ``"3 images"``: a count with its noun in the right number (regular plurals)."""
    return f"{count} {noun}" if count == 1 else f"{count} {noun}s"


# --------------------------------------------------------------------------------------------
# argument types


def _number(text: str, kind: type) -> int | float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, got {text!r}"
        ) from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {value}")
    return value


def probability(text: str) -> float:
    """A number in ``[0, 1]`` (NaN refused)."""
    value = _number(text, float)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text!r}")
    return value


def camera(text: str) -> tuple[float, float, float, float]:
    """``fx,fy,cx,cy`` in pixels: a pinhole camera (:func:`e2e_segpose.geometry.check_camera_matrix`)."""
    from e2e_segpose.geometry import check_camera_matrix, intrinsics_matrix

    parts = text.split(",")
    try:
        fx, fy, cx, cy = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected FX,FY,CX,CY (four comma-separated numbers), got {text!r}"
        ) from None
    try:
        check_camera_matrix(intrinsics_matrix(fx, fy, cx, cy), f"FX,FY,CX,CY {text!r}")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return fx, fy, cx, cy


def _nonempty_path(text: str) -> Path:
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a path, got an empty string")
    return Path(text)


def existing_file(text: str) -> str:
    """The path of an existing file."""
    path = _nonempty_path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder, not a file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"file not found: {text}")
    return text


def existing_dir(text: str) -> str:
    """The path of an existing folder."""
    path = _nonempty_path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a file, not a folder")
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"folder not found: {text}")
    return text


def _creatable(path: Path, text: str) -> None:
    """Refuse ``path`` when one of its existing parents is not a folder (it could not be created)."""
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(f"{text}: {parent} is a file, not a folder")
            return


def out_dir(text: str) -> str:
    """An output folder: an existing folder, or a path that can be created as one."""
    path = _nonempty_path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a file, not a folder")
    _creatable(path, text)
    return text


def out_file(text: str) -> str:
    """An output file: not an existing folder, in a folder that exists or can be created."""
    path = _nonempty_path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder; give a file name")
    _creatable(path, text)
    return text


def bop_csv(text: str) -> str:
    """An output file named as a BOP'19 results file, ``METHOD_DATASET-SPLIT.csv`` (no ``_`` in METHOD)."""
    from e2e_segpose.bop_results import parse_results_filename

    out_file(text)
    try:
        parse_results_filename(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def recipe_name(text: str) -> str:
    """A shipped recipe name or an existing recipe file (``train.recipe_files.recipe_path``), read when run."""
    from e2e_segpose.train.recipe_files import recipe_path

    if not text.strip():
        raise argparse.ArgumentTypeError("expected a recipe name or file, got an empty string")
    try:
        recipe_path(text)
    except FileNotFoundError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def strategy(text: str) -> str:
    """One fusion strategy (:data:`~e2e_segpose.fusion.strategies.STRATEGY_FORMS`), by its canonical name
    (``"b-10"`` -> ``"B-10"``)."""
    from e2e_segpose.fusion.strategies import parse_strategy

    try:
        return str(parse_strategy(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"unknown fusion strategy {text!r}; valid: {STRATEGY_FORMS}") from None


def strategies(text: str) -> list[str]:
    """Comma-separated fusion strategies, at least one, no repeats."""
    names = [strategy(part) for part in text.split(",") if part.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"give at least one fusion strategy ({STRATEGY_FORMS}), got {text!r}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise argparse.ArgumentTypeError(f"{', '.join(repeated)} given twice in {text!r}")
    return names


def device(text: str) -> str:
    """A torch device name that exists on this machine (``e2e_segpose.device.select_device``)."""
    from e2e_segpose.device import select_device

    try:
        select_device(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("device: ")) from None
    return text
