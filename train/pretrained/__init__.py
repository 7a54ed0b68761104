"""The shipped pretrained checkpoints (``train/pretrained/*.pt``, package data of ``e2e_segpose.train.pretrained``).

They are found beside this module, so the same call works from a source checkout, the editable
install and an installed wheel, whatever the working directory::

    from e2e_segpose import Predictor
    from e2e_segpose.train.pretrained import pretrained_checkpoint

    predictor = Predictor.from_checkpoint(pretrained_checkpoint("demo"))
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["PRETRAINED_DIR", "pretrained_checkpoint", "pretrained_names"]

PRETRAINED_DIR = Path(__file__).resolve().parent
"""The folder of the shipped checkpoints."""


def pretrained_names() -> list[str]:
    """The names of the shipped checkpoints (``demo``: the CPU demo network of ``train/recipes/demo.toml``)."""
    return sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt"))


def pretrained_checkpoint(name: str = "demo") -> Path:
    """The path of the shipped checkpoint ``name``, for ``Predictor.from_checkpoint`` or ``segpose demo --pretrained``.

    Raises:
        FileNotFoundError: no shipped checkpoint has that name (the message lists those that do).
    """
    path = PRETRAINED_DIR / f"{name}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no shipped checkpoint {name!r} in {PRETRAINED_DIR} (shipped: {pretrained_names()})")
    return path
