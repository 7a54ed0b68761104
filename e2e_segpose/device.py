"""Where the network runs: the ``--device`` every ``segpose`` command takes."""

from __future__ import annotations

import torch

__all__ = ["select_device"]


def select_device(device: str | None = None) -> torch.device:
    """``device`` if given, else CUDA when available, else CPU.

    Raises:
        ValueError: ``device`` is not a torch device name (``"cpu"``, ``"cuda"``, ``"cuda:1"``...),
            or names CUDA on a machine without it.
    """
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device: {device!r} is not a torch device (e.g. 'cpu', 'cuda', 'cuda:0')") from None
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} asks for CUDA, which is not available on this machine (use 'cpu')")
    return chosen
