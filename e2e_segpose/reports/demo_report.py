"""The demo's report folder: a trained checkpoint on the held-out split with two keypoint-confidence
thresholds, the training's loss plot and log, Fig. 3 rows of a few test images and a ``README.md``
that ties them together (``segpose demo``, step 3)."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.device import select_device
from e2e_segpose.evaluate import oracle_truth
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.predict import Predictor
from e2e_segpose.reports.checkpoint_eval import evaluate_trained
from e2e_segpose.reports.tables import strategy_slug, write_report
from e2e_segpose.trained import load_trained

__all__ = ["DemoSetup", "write_demo_report", "write_demo_readme"]

TRAINING_FILES = ("loss.png", "history.csv")
"""What the report copies from the training folder."""


@dataclass(frozen=True)
class DemoSetup:
    """How the demo's network came about, as its report states it.

    Attributes:
        recipe: the training recipe's name.
        n_train: training images synthesised (the network's own when ``pretrained``).
        n_test: held-out test images.
        relaxed_conf: the second, lower keypoint-confidence threshold (``report/relaxed``).
        pretrained: the checkpoint installed instead of training (None: trained here).
    """

    recipe: str
    n_train: int
    n_test: int
    relaxed_conf: float
    pretrained: str | Path | None = None


def write_demo_report(
    checkpoint: Path,
    data: Path,
    report: Path,
    setup: DemoSetup,
    *,
    strategies: Sequence[str],
    figures: int,
    device: str | None = None,
    batch_size: int = 1,
) -> None:
    """Evaluate ``checkpoint`` on ``data``'s ``test`` split and write the report folder ``report``.

    The network runs once; its outputs are scored with the authors' thresholds (``report``) and
    with ``setup.relaxed_conf`` (``report/relaxed``). The training's ``loss.png`` and
    ``history.csv`` are copied from the checkpoint's folder; the first ``figures`` test images are
    drawn as Fig. 3 rows, one per strategy, with the ground truth as the network learnt it
    (symmetric objects in their canonical pose); then :func:`write_demo_readme`.
    """
    chosen = select_device(device)
    test = BopDataset(data, "test")
    trained = load_trained(checkpoint, test.objects, device=str(chosen))
    authors, relaxed = evaluate_trained(
        trained,
        test,
        strategies=strategies,
        device=chosen,
        configs=[FusionConfig(), FusionConfig(conf_threshold=setup.relaxed_conf)],
        batch_size=batch_size,
    )
    summary = write_report(authors, report)
    write_report(relaxed, report / "relaxed")
    for name in TRAINING_FILES:
        shutil.copyfile(checkpoint.parent / name, report / name)
    folder = report / "figures"
    folder.mkdir(exist_ok=True)
    predictor = Predictor.from_checkpoint(checkpoint, device=str(chosen))
    for i in range(min(figures, len(test))):
        sample = test[i]
        poses = oracle_truth(sample, trained.objects, trained.recipe.data.canonical_symmetric)
        truth = [(*pose, bool(inst.mask_visib.any())) for pose, inst in zip(poses, sample.instances)]
        for strategy in strategies:
            figure = folder / f"test_{i:04d}_{strategy_slug(strategy)}.png"
            title = f"test image {i} ({strategy})"
            predictor.predict(sample.image, strategy, figure=figure, title=title, ground_truth=truth)
    write_demo_readme(report, summary, setup)


def write_demo_readme(report: Path, summary: dict, setup: DemoSetup) -> None:
    """``report/README.md``: what each file holds, the summary tables and the timings."""
    timings = summary["timings"]
    authors = FusionConfig()
    trained_on = (
        f"{setup.n_train} synthetic images"
        if setup.pretrained is None
        else f"the synthetic images of its own training run (installed from `{setup.pretrained}`)"
    )
    text = (
        "# e2e-segpose demo report\n\n"
        f"Tiny SegPoseNet trained with the `{setup.recipe}` recipe on {trained_on} of the six "
        f"embedded objects, evaluated on {setup.n_test} held-out, heavily occluded images. REP-5px and "
        "ADD-0.1d in % (ADD-S for the symmetric can and bowl), averaged over objects.\n\n"
        + f"With the authors' fusion thresholds (class probability {authors.class_threshold}, keypoint "
        f"confidence {authors.conf_threshold}):\n\n"
        + (report / "summary.md").read_text()
        + f"\nWith the keypoint-confidence threshold lowered to {setup.relaxed_conf} (`relaxed/`), scored on the "
        "same network outputs. A CPU-trained network's confidences, trained toward exp(-tau * error), pass "
        f"{authors.conf_threshold} only where its keypoints are within about 10 px of the truth, so at the "
        "authors' threshold B-n and HC pose few instances (`keypoints.md`: errors and confidences).\n\n"
        + (report / "relaxed" / "summary.md").read_text()
        + f"\nNetwork: {timings['network_ms_per_image_mean']:.1f} ms per image (mean, this machine); instance "
        f"detection, shared by the strategies: {timings['detection_ms_per_object']} ms per object (the fusion "
        "ms/object above are each strategy's selection and PnP).\n\n"
        "Files: `summary.csv|md` (one row per strategy), `table_<strategy>.csv|md` (per object, as the paper's "
        "Tables 1 and 4), `keypoints.csv|md` (per object: keypoint errors against the cell-centre level, "
        "confidences), `timings.json`, `loss.png` and `history.csv` (training), `figures/` (the paper's Fig. 3 "
        "rows, `test_<image>_<strategy>.png`: segmentation, all candidates, the strategy's selection, pose; "
        "ground truth green, dashed where the object is fully hidden, estimate red).\n"
    )
    (report / "README.md").write_text(text)
