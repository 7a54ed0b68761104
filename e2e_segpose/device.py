"""Where the network runs: the ``--device`` every ``segpose`` command takes."""

from __future__ import annotations

import torch

__all__ = ["select_device"]


def select_device(device: str | None = None) -> torch.device:
    """``device`` if given, else CUDA when available, else CPU."""
    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
