"""Per-epoch training history, written (atomically) as a CSV table and a loss plot (PNG)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from e2e_segpose.files import atomic_write, atomic_write_csv  # noqa: E402

__all__ = ["write_history_csv", "plot_history"]


def write_history_csv(rows: Sequence[dict[str, float]], path: Path) -> None:
    """Write one row per epoch (columns from the first row) atomically to ``path``."""
    if rows:
        atomic_write_csv(path, rows)


def plot_history(rows: Sequence[dict[str, float]], path: Path, title: str = "training loss") -> None:
    """Plot every ``loss*`` column against the epoch (log scale) to a PNG at ``path``."""
    if not rows:
        return
    epochs = [row["epoch"] for row in rows]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for key in rows[0]:
        if key.startswith("loss"):
            ax.plot(epochs, [max(row[key], 1e-8) for row in rows], marker="o", markersize=3, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (mean over batches)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        atomic_write(path, lambda handle: fig.savefig(handle, format="png"))
    finally:
        plt.close(fig)
