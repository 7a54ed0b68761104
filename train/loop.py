"""The epoch loop shared by every training mode: progress, logging, atomic checkpoints, resume.

A training mode supplies the model, its optimiser and learning-rate schedule, a loader per epoch and a
``step(batch) -> dict of scalar tensors`` (key ``"loss"`` is minimised; every key is logged
as its mean over the epoch's batches, and those starting with ``loss`` are plotted). After each
epoch the loop writes, in ``out_dir``:

- ``checkpoint.pt``: the run's :class:`~e2e_segpose.model.checkpoint.Checkpoint` (weights, recipe,
  objects, class weights, camera) with the optimiser state, epoch and history, written atomically;
- ``history.csv``: one row per finished epoch;
- ``loss.png``: the loss curves;
- ``recipe.json`` (once, when the run starts): the recipe as run, with the ``init`` or
  ``base_checkpoint`` it started from.

In a ``torchrun`` launch (:mod:`e2e_segpose.train.distributed`) every process trains its shard of
the data and the main process (rank 0) alone writes these files and prints; the logged losses
are the means over all processes' batches, and the others wait for each epoch's checkpoint
before they start the next epoch, so a run killed at any moment resumes from the last one. A
training mode that runs in one process (no process group) is refused under ``torchrun``.

``resume=True`` continues after the last checkpointed epoch; the CSV is rewritten from the
history stored in the checkpoint, so an epoch interrupted before its checkpoint is redone and
never logged twice. The run must keep its recipe: only the keys of :data:`RESUMABLE_CHANGES`
may differ from the checkpoint's (anything else is refused, naming the keys). Without a
checkpoint to continue, ``resume=True`` says so and starts a new run.

The training commands hold their run folder with :func:`run_folder`: one run at a time (a lock
that dies with its process), the temporary files of a killed writer removed, and a folder whose
``history.csv`` has lost its ``checkpoint.pt`` refused unless forced, so that its history is not
overwritten by accident.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from e2e_segpose.files import atomic_write_bytes, folder_lock, remove_temp_files
from e2e_segpose.model import load_checkpoint, save_checkpoint
from e2e_segpose.model.checkpoint import Checkpoint
from e2e_segpose.recipe import Recipe
from e2e_segpose.train import distributed
from e2e_segpose.train.history import plot_history, write_history_csv

__all__ = [
    "TrainingRun",
    "fit",
    "run_folder",
    "refuse_overwrite",
    "export_weights",
    "install_pretrained",
    "recipe_differences",
    "CHECKPOINT_NAME",
    "RESUMABLE_CHANGES",
]

CHECKPOINT_NAME = "checkpoint.pt"
HISTORY_NAME = "history.csv"

RESUMABLE_CHANGES = ("optim.epochs", "optim.num_workers")
"""The recipe keys a resumed run may change: the number of epochs (to train longer or stop sooner;
the learning-rate milestones are fractions of it and move with it) and the number of data-loading
processes (the batches do not depend on it)."""


@dataclass
class TrainingRun:
    """Everything :func:`fit` needs besides the data.

    Attributes:
        checkpoint: what every epoch's checkpoint holds besides the training state: the network
            being trained (``checkpoint.network``, already on the device), its recipe, objects,
            class weights, camera and where its first weights came from.
        optimizer: the network's optimiser.
        lr_at: learning rate of epoch ``e`` (0-based), set on every parameter group.
        epochs: total number of epochs.
        out_dir: where checkpoint, CSV and plot go.
        grad_clip: max gradient norm (0 = no clipping).
        seed: base seed; epoch ``e`` runs under ``torch.manual_seed(seed + e)``.
        title: name shown on the progress bar and the plot.
    """

    checkpoint: Checkpoint
    optimizer: torch.optim.Optimizer
    lr_at: Callable[[int], float]
    epochs: int
    out_dir: Path
    grad_clip: float = 0.0
    seed: int = 0
    title: str = "train"

    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT_NAME


_CARRIED = ("class_weights", "camera", "init", "base_checkpoint")
"""The :class:`Checkpoint` fields a resumed run takes from its checkpoint when it does not set them."""


def _flat(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"optim": {"lr": 1e-3}}`` -> ``{"optim.lr": 1e-3}`` (nested tables joined with dots)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def recipe_differences(stored: Recipe, recipe: Recipe) -> dict[str, tuple[Any, Any]]:
    """``{key: (stored value, new value)}`` for every recipe key (``table.key``) that differs,
    except :data:`RESUMABLE_CHANGES`; a key one of them lacks has the value ``None`` there."""
    old, new = _flat(stored.to_dict()), _flat(recipe.to_dict())
    keys = sorted(set(old) | set(new))
    return {k: (old.get(k), new.get(k)) for k in keys if old.get(k) != new.get(k) and k not in RESUMABLE_CHANGES}


def _restore(run: TrainingRun) -> tuple[int, list[dict[str, float]]]:
    """Load the run's checkpoint into network and optimizer; return (next epoch, history).

    What the checkpoint keeps and this run does not set (e.g. the ``init`` a warm start came
    from) is carried over into ``run.checkpoint``.

    Raises:
        ValueError: the checkpoint has no optimiser state, or was trained with another recipe
            (other than in :data:`RESUMABLE_CHANGES`).
    """
    stored = load_checkpoint(run.checkpoint_path)
    if stored.epoch is None or stored.optimizer is None:
        raise ValueError(f"{run.checkpoint_path} is not a resumable training checkpoint (no optimiser state)")
    differences = recipe_differences(stored.recipe, run.checkpoint.recipe)
    if differences:
        listed = "; ".join(f"{key} {old!r} -> {new!r}" for key, (old, new) in differences.items())
        raise ValueError(
            f"{run.checkpoint_path} was trained with another recipe ({listed}): resume with the recipe it was "
            f"trained with (only {' and '.join(RESUMABLE_CHANGES)} may change), or use another --out"
        )
    carried = {name: getattr(stored, name) for name in _CARRIED if getattr(run.checkpoint, name) is None}
    run.checkpoint = replace(run.checkpoint, **carried)
    run.checkpoint.network.load_state_dict(stored.network.state_dict())
    run.optimizer.load_state_dict(stored.optimizer)
    return stored.epoch + 1, list(stored.history)


def fit(
    run: TrainingRun,
    make_loader: Callable[[int], Iterable[Any]],
    step: Callable[[Any], dict[str, torch.Tensor]],
    *,
    resume: bool = False,
) -> list[dict[str, float]]:
    """Train ``run.checkpoint.network`` for ``run.epochs`` epochs; returns the per-epoch history.

    Args:
        run: model, optimiser, schedule and output settings.
        make_loader: ``epoch -> iterable of batches`` (seeded per epoch by the caller).
        step: computes the losses of one batch; ``"loss"`` is back-propagated.
        resume: continue from ``out_dir/checkpoint.pt``. Without it an existing checkpoint is an
            error, so a finished run is never overwritten by accident. Every process of a
            ``torchrun`` launch loads the checkpoint.

    Raises:
        ValueError: ``torchrun`` started several processes and no process group runs
            (:func:`~e2e_segpose.train.distributed.refuse_launch`).
    """
    distributed.refuse_launch(run.title)
    main = distributed.is_main()
    run.out_dir.mkdir(parents=True, exist_ok=True)
    start, history = 0, []
    refuse_overwrite(run.out_dir, resume)
    if run.checkpoint_path.exists():
        start, history = _restore(run)
        if main:
            write_history_csv(history, run.out_dir / HISTORY_NAME)  # the log matches the checkpoint
            plot_history(history, run.out_dir / "loss.png", title=run.title)
    elif resume and main:
        print(f"{run.title}: no {CHECKPOINT_NAME} in {run.out_dir} to resume; starting a new run", file=sys.stderr)
    if main:
        _write_recipe(run.checkpoint, run.out_dir / "recipe.json")
    model = run.checkpoint.network
    for epoch in range(start, run.epochs):
        torch.manual_seed(run.seed + epoch)
        lr = run.lr_at(epoch)
        for group in run.optimizer.param_groups:
            group["lr"] = lr
        model.train()
        sums: dict[str, float] = {}
        batches = 0
        tic = time.perf_counter()
        loader = make_loader(epoch)
        # the bar is cleared however the epoch ends, so an error is not printed onto its line
        desc = f"{run.title} epoch {epoch + 1}/{run.epochs}"
        with tqdm(loader, desc=desc, leave=False, dynamic_ncols=True, disable=not main) as bar:
            for batch in bar:
                losses = step(batch)
                loss = losses["loss"]
                if not torch.isfinite(loss):
                    raise FloatingPointError(
                        f"non-finite loss at epoch {epoch + 1}: { {k: float(v) for k, v in losses.items()} }"
                    )
                run.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if run.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), run.grad_clip)
                run.optimizer.step()
                for key, value in losses.items():
                    sums[key] = sums.get(key, 0.0) + float(value.detach())
                batches += 1
                bar.set_postfix(loss=f"{sums['loss'] / batches:.4f}")
        if batches == 0:
            raise ValueError("the training set gave no batch: is it empty?")
        row = {"epoch": epoch + 1, "lr": lr, "seconds": round(time.perf_counter() - tic, 3)}
        row.update(distributed.mean_over_processes({key: value / batches for key, value in sums.items()}))
        history.append(row)
        if main:
            state = replace(run.checkpoint, epoch=epoch, optimizer=run.optimizer.state_dict(), history=history)
            save_checkpoint(run.checkpoint_path, state)
            write_history_csv(history, run.out_dir / HISTORY_NAME)
            plot_history(history, run.out_dir / "loss.png", title=run.title)
            tqdm.write(f"{desc}: " + ", ".join(f"{k}={v:.4g}" for k, v in row.items() if k.startswith("loss")))
        distributed.barrier()  # no process starts the next epoch before this one's checkpoint is written
    return history


def refuse_overwrite(out_dir: Path, resume: bool) -> None:
    """Refuse to start a new run where one has a checkpoint: a finished run is never overwritten by accident.

    Raises:
        ValueError: ``out_dir`` holds a ``checkpoint.pt`` and not ``resume``.
    """
    if (out_dir / CHECKPOINT_NAME).exists() and not resume:
        raise ValueError(f"{out_dir} already holds a training run ({CHECKPOINT_NAME}); pass --resume or another --out")


@contextmanager
def run_folder(out_dir: str | Path, *, resume: bool, force: bool = False) -> Iterator[Path]:
    """Hold the run folder ``out_dir`` for one training run while inside; yields it as a ``Path``.

    In this order: the folder's lock (:func:`~e2e_segpose.files.folder_lock`, released when this
    process ends however it ends), then the temporary files that dead writers left (a checkpoint
    being written when its process was killed) are removed, then a folder that holds a
    ``history.csv`` but no ``checkpoint.pt`` is refused unless ``force``: there is nothing to
    resume, and a new run would overwrite that history. Under ``torchrun`` the main process
    alone holds the folder (the others write nothing).

    Raises:
        FolderInUse: another training run holds the folder (an ``OSError``).
        ValueError: history without a checkpoint, and not ``force``.
    """
    out = Path(out_dir)
    if not distributed.is_main():
        yield out
        return
    with folder_lock(out, "training run"):
        remove_temp_files(out, dead_writers_only=True)
        if (out / HISTORY_NAME).is_file() and not (out / CHECKPOINT_NAME).exists() and not force:
            wanted = "--resume has nothing to resume" if resume else "a new run would overwrite it"
            raise ValueError(
                f"{out} holds a training history ({HISTORY_NAME}) but no {CHECKPOINT_NAME}: {wanted}; "
                "pass --force to start a new run over it, or use another --out"
            )
        yield out


def _write_recipe(checkpoint: Checkpoint, path: Path) -> None:
    """``recipe.json``: the recipe with the checkpoint the run started from, if any."""
    started = {key: getattr(checkpoint, key) for key in ("init", "base_checkpoint")}
    record = {**checkpoint.recipe.to_dict(), **{k: v for k, v in started.items() if v is not None}}
    atomic_write_bytes(path, json.dumps(record, indent=2).encode("utf-8"))


def export_weights(checkpoint: str | Path, destination: str | Path) -> Path:
    """Copy a training checkpoint without its optimiser state (for sharing): a third of the size
    after Adam (two moment buffers per weight), half after SGD with momentum (one).

    The result still holds the weights, recipe, objects, class weights, camera and history, so it
    evaluates, predicts and fine-tunes like the original, but cannot ``--resume`` its training.
    """
    return save_checkpoint(destination, replace(load_checkpoint(checkpoint), optimizer=None))


def install_pretrained(checkpoint: str | Path, out_dir: Path, recipe: Recipe) -> Path:
    """Put a shipped checkpoint in ``out_dir`` as if training had written it there.

    Writes ``checkpoint.pt``, ``history.csv`` and ``loss.png`` (from the history it stores).

    Raises:
        ValueError: it was trained with another recipe (name, model or data settings differ).
    """
    stored = load_checkpoint(checkpoint)
    for key in ("name", "model", "data"):
        theirs, ours = getattr(stored.recipe, key), getattr(recipe, key)
        if theirs != ours:
            raise ValueError(f"{checkpoint} was trained with recipe {key} {theirs!r}, not {ours!r}")
    out_dir.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out_dir / CHECKPOINT_NAME, stored)
    write_history_csv(stored.history, out_dir / HISTORY_NAME)
    plot_history(stored.history, out_dir / "loss.png", title=f"train {stored.recipe.name} (pretrained)")
    return out_dir / CHECKPOINT_NAME
