"""The authors' released network on a BOP test split: self-check, per-object tables, BOP'19 rows.

:func:`evaluate_authors` runs the authors' inference on every image: the image resized to
608 x 608 (:data:`~e2e_segpose.authors_data.AUTHORS_INPUT_SIZE`, the camera scaled with it,
:func:`~e2e_segpose.data.resize.resize_sample`), the network once
(:func:`~e2e_segpose.estimate.infer`), then their fusion: one instance per class, ``B-10`` with
their thresholds (:class:`~e2e_segpose.fusion.types.FusionConfig` defaults) and RANSAC-EPnP
(:func:`~e2e_segpose.estimate.estimate_all`). It is :func:`e2e_segpose.evaluate.evaluate` with those
settings, so the estimates are scored as every evaluation scores them
(:class:`~e2e_segpose.evaluate.Evaluation`: matching, REP-5px, ADD-0.1d with the symmetric
metrics for the paper's symmetric objects, keypoint diagnostics). On the first images it also
runs the :class:`~e2e_segpose.self_check.SelfCheck` on the candidates the fusion selected, and
stops there when the check fails; every image's poses become BOP'19 rows
(:mod:`e2e_segpose.bop_results`) timed from the network's start to the end of its fusion.
:func:`e2e_segpose.reports.authors_report.write_paper_table` sets the per-object results beside
the paper's (Tables 1 and 3).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch

from e2e_segpose.authors_data import AUTHORS_INPUT_SIZE
from e2e_segpose.bop_results import BopResult
from e2e_segpose.data.sample import Sample
from e2e_segpose.evaluate import Evaluation, evaluate
from e2e_segpose.fusion.types import Correspondences
from e2e_segpose.metrics import ResultsTable, results_table
from e2e_segpose.objects import ObjectModel
from e2e_segpose.self_check import DEFAULT_SELF_CHECK_PX, SelfCheck

__all__ = ["AUTHORS_STRATEGY", "AuthorsRun", "SelfCheckFailed", "evaluate_authors"]

AUTHORS_STRATEGY = "B-10"
"""The authors' fusion (their ``test.py``: ``bestCnt=10``), with one instance per class."""


@dataclass
class AuthorsRun:
    """What :func:`evaluate_authors` measured.

    Attributes:
        evaluation: per-instance errors, timings and keypoint diagnostics (``reports.tables.write_report``
            writes them).
        self_check: the check over the first images.
        bop_rows: every estimate as a BOP'19 row (``bop_results.write_bop_results``).
    """

    evaluation: Evaluation
    self_check: SelfCheck
    bop_rows: list[BopResult]

    def table(self) -> ResultsTable:
        """The per-object REP-5px / ADD-0.1d table."""
        [scores] = self.evaluation.strategies.values()
        return results_table(scores.results, {o.obj_id: o.name for o in self.evaluation.objects})


class SelfCheckFailed(Exception):
    """The self-check failed; ``check`` holds it (``check.report()`` says why)."""

    def __init__(self, check: SelfCheck) -> None:
        super().__init__(check.report())
        self.check = check


def evaluate_authors(
    network: torch.nn.Module,
    samples: Sequence[Sample],
    objects: Sequence[ObjectModel],
    *,
    input_size: tuple[int, int] = AUTHORS_INPUT_SIZE,
    device: torch.device | str = "cpu",
    seed: int = 0,
    check_images: int = 5,
    check_threshold_px: float = DEFAULT_SELF_CHECK_PX,
    stop_on_failure: bool = True,
    on_check: Callable[[SelfCheck], None] | None = None,
) -> AuthorsRun:
    """Evaluate the authors' network on ``samples`` (see the module doc).

    Args:
        network: a :class:`~e2e_segpose.model.SegPoseNet` with the authors' weights (any module
            returning a ``SegPoseOutput`` for ``(1, 3, H, W)`` images).
        samples: test images with ground truth, e.g. a ``BopDataset``.
        objects: the network's objects in class order, keypoints in the frame of the ground truth
            (:func:`~e2e_segpose.authors_data.authors_objects`).
        input_size: network input ``(W, H)``.
        device: where the network runs.
        seed: RANSAC seed.
        check_images: the self-check runs on this many first images (at least 1).
        check_threshold_px: its threshold, pixels of the network input.
        stop_on_failure: raise :class:`SelfCheckFailed` when the check fails, before the other
            images are evaluated.
        on_check: called with the finished check (before the other images are evaluated).

    Raises:
        SelfCheckFailed: the check failed and ``stop_on_failure``.
        ValueError: no sample, no instance of ``objects`` in them, or ``check_images < 1``.
    """
    if check_images < 1:
        raise ValueError(f"check_images must be >= 1, got {check_images}")
    if len(samples) == 0:
        raise ValueError("samples: no test image to evaluate")
    check = SelfCheck(objects, check_threshold_px)
    check_images = min(check_images, len(samples))

    def on_image(index: int, resized: Sample, selections: Mapping[str, Sequence[Correspondences]]) -> None:
        if index >= check_images:
            return
        check.add(selections[AUTHORS_STRATEGY], resized)
        if index + 1 == check_images:
            if on_check is not None:
                on_check(check)
            if stop_on_failure and not check.passed:
                raise SelfCheckFailed(check)

    [evaluation] = evaluate(
        network,
        samples,
        objects,
        input_size=input_size,
        strategies=[AUTHORS_STRATEGY],
        device=device,
        seed=seed,
        single_instance=True,
        bop_rows=True,
        on_image=on_image,
    )
    rows = evaluation.bop_rows[AUTHORS_STRATEGY]
    return AuthorsRun(evaluation, check, rows)
