"""A trained checkpoint evaluated as its recipe says, and ``segpose eval``'s report of it.

:func:`evaluate_trained` is :func:`e2e_segpose.evaluate.evaluate` with what a checkpoint's recipe
fixes (the network input size and whether its keypoint targets were the canonical poses of
symmetric objects); :func:`evaluate_checkpoint` loads a checkpoint beside a BOP split, evaluates
it and writes the report (:func:`~e2e_segpose.reports.tables.write_report`) and, when asked, the
BOP'19 results files.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.checks import SizeCheckedSamples, warn_unmodelled_ids
from e2e_segpose.data.sample import Sample
from e2e_segpose.device import select_device
from e2e_segpose.evaluate import DEFAULT_STRATEGIES, Evaluation, evaluate
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.reports.tables import write_bop_files, write_report
from e2e_segpose.trained import TrainedModel, load_trained

__all__ = ["evaluate_trained", "CheckpointReport", "evaluate_checkpoint"]


def evaluate_trained(
    trained: TrainedModel,
    samples: Sequence[Sample],
    *,
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
    device: torch.device | str = "cpu",
    configs: Sequence[FusionConfig] = (FusionConfig(),),
    seed: int = 0,
    single_instance: bool = False,
    batch_size: int = 1,
    bop_rows: bool = False,
) -> list[Evaluation]:
    """:func:`~e2e_segpose.evaluate.evaluate` of ``trained`` on ``samples`` at its recipe's input size,
    comparing with the keypoint targets it was trained on (recipe ``[data] canonical_symmetric``).

    The other arguments are :func:`~e2e_segpose.evaluate.evaluate`'s; one :class:`Evaluation` per config.
    """
    return evaluate(
        trained.network,
        samples,
        trained.objects,
        input_size=trained.recipe.data.input_size,
        strategies=strategies,
        device=device,
        seed=seed,
        single_instance=single_instance,
        configs=configs,
        canonical_symmetric=trained.recipe.data.canonical_symmetric,
        batch_size=batch_size,
        bop_rows=bop_rows,
    )


@dataclass
class CheckpointReport:
    """What :func:`evaluate_checkpoint` wrote.

    Attributes:
        evaluation: the measured errors and timings.
        summary: :func:`~e2e_segpose.reports.tables.write_report`'s summary (rows, timings, keypoints).
        bop_files: the BOP'19 results files written (none unless asked).
    """

    evaluation: Evaluation
    summary: dict[str, object]
    bop_files: list[Path] = field(default_factory=list)


def evaluate_checkpoint(
    checkpoint: str | Path,
    data: str | Path,
    split: str,
    out: str | Path,
    *,
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
    device: str | None = None,
    config: FusionConfig | None = None,
    seed: int = 0,
    single_instance: bool = False,
    max_images: int | None = None,
    batch_size: int = 1,
    bop_csv: str | Path | None = None,
) -> CheckpointReport:
    """Evaluate ``checkpoint`` on split ``split`` of the BOP dataset ``data`` and write the report to ``out``.

    Annotated objects the checkpoint does not know are warned about once and left out; every
    image must have the recipe's image size.

    Args:
        checkpoint: a ``checkpoint.pt`` of ``segpose train`` / ``finetune``.
        data: BOP dataset root; ``split`` the split folder.
        out: folder of the tables and timings.
        strategies: fusion strategies.
        device: where the network runs (None: CUDA when there is one).
        config: the fusion's settings (None: the authors').
        seed: RANSAC seed.
        single_instance: one instance per class (the authors' fusion).
        max_images: only the first images (None: all).
        batch_size: images per network pass.
        bop_csv: also write the estimates as BOP'19 results files
            (:func:`~e2e_segpose.reports.tables.write_bop_files`).
    """
    chosen = select_device(device)
    dataset = BopDataset(data, split)
    trained = load_trained(checkpoint, dataset.objects, device=str(chosen))
    warn_unmodelled_ids(dataset.annotated_ids(), [o.obj_id for o in trained.objects], str(dataset.split_dir))
    samples = SizeCheckedSamples(dataset, trained.recipe.data.image_size, max_images)
    [evaluation] = evaluate_trained(
        trained,
        samples,
        strategies=strategies,
        device=chosen,
        seed=seed,
        single_instance=single_instance,
        configs=[config or FusionConfig()],
        batch_size=batch_size,
        bop_rows=bop_csv is not None,
    )
    summary = write_report(evaluation, out)
    bop_files = [] if bop_csv is None else write_bop_files(evaluation, bop_csv)
    return CheckpointReport(evaluation, summary, bop_files)
