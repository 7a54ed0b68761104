"""The epoch loop shared by every training mode: progress, logging, atomic checkpoints, resume.

A training mode supplies the model, its optimiser and learning-rate schedule, a loader per epoch and a
``step(batch) -> dict of scalar tensors`` (key ``"loss"`` is minimised; every key is logged
as its mean over the epoch's batches, and those starting with ``loss`` are plotted). After each epoch the loop writes, in ``out_dir``:

- ``checkpoint.pt``: weights, recipe and objects (``e2e_segpose.model.save_checkpoint``) plus
  the optimiser state, epoch and history, written atomically;
- ``history.csv``: one row per finished epoch;
- ``loss.png``: the loss curves.

``resume=True`` continues after the last checkpointed epoch; the CSV is rewritten from the
history stored in the checkpoint, so an epoch interrupted before its checkpoint is redone and
never logged twice.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from e2e_segpose.model import load_checkpoint, save_checkpoint
from e2e_segpose.train.history import plot_history, write_history_csv

__all__ = ["TrainingRun", "fit", "export_weights", "install_pretrained", "CHECKPOINT_NAME"]

CHECKPOINT_NAME = "checkpoint.pt"


@dataclass
class TrainingRun:
    """Everything :func:`fit` needs besides the data.

    Attributes:
        model: the network (already on ``device``).
        optimizer: its optimiser.
        lr_at: learning rate of epoch ``e`` (0-based), set on every parameter group.
        epochs: total number of epochs.
        out_dir: where checkpoint, CSV and plot go.
        recipe: recipe as a plain dict (saved in the checkpoint).
        objects: ``[{"obj_id": int, "name": str}, ...]`` in network class order.
        extra: additional plain data to keep in the checkpoint (e.g. class weights).
        grad_clip: max gradient norm (0 = no clipping).
        seed: base seed; epoch ``e`` runs under ``torch.manual_seed(seed + e)``.
        title: name shown on the progress bar and the plot.
    """

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    lr_at: Callable[[int], float]
    epochs: int
    out_dir: Path
    recipe: dict[str, Any]
    objects: list[dict[str, Any]]
    extra: dict[str, Any] = field(default_factory=dict)
    grad_clip: float = 0.0
    seed: int = 0
    title: str = "train"

    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT_NAME


def _restore(run: TrainingRun) -> tuple[int, list[dict[str, float]]]:
    """Load the run's checkpoint into model and optimizer; return (next epoch, history).

    Plain data the checkpoint keeps and this run does not set (e.g. the ``init`` a warm start
    came from) is carried over into ``run.extra``.
    """
    model, meta = load_checkpoint(run.checkpoint_path)
    state = meta.get("extra", {})
    if "epoch" not in state or "optimizer" not in state:
        raise ValueError(f"{run.checkpoint_path} is not a resumable training checkpoint (no optimiser state)")
    for key, value in state.items():
        if key not in ("epoch", "optimizer", "history"):
            run.extra.setdefault(key, value)
    run.model.load_state_dict(model.state_dict())
    run.optimizer.load_state_dict(state["optimizer"])
    return int(state["epoch"]) + 1, list(state["history"])


def fit(
    run: TrainingRun,
    make_loader: Callable[[int], Iterable[Any]],
    step: Callable[[Any], dict[str, torch.Tensor]],
    *,
    resume: bool = False,
) -> list[dict[str, float]]:
    """Train ``run.model`` for ``run.epochs`` epochs; returns the per-epoch history.

    Args:
        run: model, optimiser, schedule and output settings.
        make_loader: ``epoch -> iterable of batches`` (seeded per epoch by the caller).
        step: computes the losses of one batch; ``"loss"`` is back-propagated.
        resume: continue from ``out_dir/checkpoint.pt``. Without it an existing checkpoint is an
            error, so a finished run is never overwritten by accident.
    """
    run.out_dir.mkdir(parents=True, exist_ok=True)
    start, history = 0, []
    if run.checkpoint_path.exists():
        if not resume:
            raise ValueError(f"{run.out_dir} already holds a training run ({CHECKPOINT_NAME}); pass --resume or another --out")
        start, history = _restore(run)
        write_history_csv(history, run.out_dir / "history.csv")  # the log matches the checkpoint
        plot_history(history, run.out_dir / "loss.png", title=run.title)
    for epoch in range(start, run.epochs):
        torch.manual_seed(run.seed + epoch)
        lr = run.lr_at(epoch)
        for group in run.optimizer.param_groups:
            group["lr"] = lr
        run.model.train()
        sums: dict[str, float] = {}
        batches = 0
        tic = time.perf_counter()
        loader = make_loader(epoch)
        bar = tqdm(loader, desc=f"{run.title} epoch {epoch + 1}/{run.epochs}", leave=False, dynamic_ncols=True)
        for batch in bar:
            losses = step(batch)
            loss = losses["loss"]
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss at epoch {epoch + 1}: { {k: float(v) for k, v in losses.items()} }")
            run.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if run.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(run.model.parameters(), run.grad_clip)
            run.optimizer.step()
            for key, value in losses.items():
                sums[key] = sums.get(key, 0.0) + float(value.detach())
            batches += 1
            bar.set_postfix(loss=f"{sums['loss'] / batches:.4f}")
        if batches == 0:
            raise ValueError("the training set gave no batch: is it empty?")
        row = {"epoch": epoch + 1, "lr": lr, "seconds": round(time.perf_counter() - tic, 3)}
        row.update({key: value / batches for key, value in sums.items()})
        history.append(row)
        extra = dict(run.extra, epoch=epoch, optimizer=run.optimizer.state_dict(), history=history)
        save_checkpoint(run.checkpoint_path, run.model, recipe=run.recipe, objects=run.objects, extra=extra)
        write_history_csv(history, run.out_dir / "history.csv")
        plot_history(history, run.out_dir / "loss.png", title=run.title)
        tqdm.write(f"{run.title} epoch {epoch + 1}/{run.epochs}: " + ", ".join(f"{k}={v:.4g}" for k, v in row.items() if k.startswith("loss")))
    return history


def export_weights(checkpoint: str | Path, destination: str | Path) -> Path:
    """Copy a training checkpoint without its optimiser state (for sharing): a third of the size
    after Adam (two moment buffers per weight), half after SGD with momentum (one).

    The result still holds the weights, recipe, objects, class weights, camera and history, so it
    evaluates, predicts and fine-tunes like the original, but cannot ``--resume`` its training.
    """
    model, meta = load_checkpoint(checkpoint)
    extra = {k: v for k, v in (meta.get("extra") or {}).items() if k != "optimizer"}
    return save_checkpoint(destination, model, recipe=meta["recipe"], objects=meta["objects"], extra=extra)


def install_pretrained(checkpoint: str | Path, out_dir: Path, recipe: dict[str, Any]) -> Path:
    """Put a shipped checkpoint in ``out_dir`` as if training had written it there.

    Writes ``checkpoint.pt``, ``history.csv`` and ``loss.png`` (from the history it stores).

    Raises:
        ValueError: it was trained with another recipe (name, model or data settings differ).
    """
    model, meta = load_checkpoint(checkpoint)
    stored = meta.get("recipe") or {}
    for key in ("name", "model", "data"):
        if stored.get(key) != recipe.get(key):
            raise ValueError(f"{checkpoint} was trained with recipe {key} {stored.get(key)!r}, not {recipe.get(key)!r}")
    out_dir.mkdir(parents=True, exist_ok=True)
    extra = meta.get("extra") or {}
    save_checkpoint(out_dir / CHECKPOINT_NAME, model, recipe=stored, objects=meta["objects"], extra=extra)
    history = list(extra.get("history", []))
    write_history_csv(history, out_dir / "history.csv")
    plot_history(history, out_dir / "loss.png", title=f"train {stored.get('name', '')} (pretrained)")
    return out_dir / CHECKPOINT_NAME
