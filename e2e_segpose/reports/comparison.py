"""Baseline against fine-tuned checkpoints, each with its fusion strategies, and the Markdown page of it.

:func:`compare_checkpoints` evaluates every checkpoint on one held-out split (each report in
``OUT/eval_<label>``) and pairs every row with the reference row (the first checkpoint's ``B-10``,
else its first strategy) by :func:`~e2e_segpose.metrics.paired_comparison`;
:func:`write_comparison` writes the table, the keypoint diagnostics, the fine-tuning log and the
command and recipe that produced them (``segpose compare``, ``docs/results.md``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.checks import SizeCheckedSamples
from e2e_segpose.device import select_device
from e2e_segpose.files import atomic_write_bytes
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.metrics import markdown_table, paired_comparison, table_number
from e2e_segpose.reports.checkpoint_eval import evaluate_trained
from e2e_segpose.reports.tables import write_report
from e2e_segpose.trained import load_trained

__all__ = ["Comparison", "compare_checkpoints", "ComparisonSource", "write_comparison", "reference_strategy"]

RESULT_COLUMNS = ["model", "strategy", "REP-5px", "ADD-0.1d", "gained", "lost", "McNemar p"]
RESULT_COLUMNS += ["fusion ms/object", "instances", "detected", "depth est/gt"]
"""The columns of the comparison table."""

LOG_COLUMNS = ("epoch", "loss_pose", "loss_kl", "pose_seen", "pose_used", "pose_capped", "loss_pos", "loss_conf")
"""The fine-tuning log's columns shown, those the log has."""


@dataclass
class Comparison:
    """What :func:`compare_checkpoints` measured.

    Attributes:
        rows: per checkpoint and strategy, its summary row with ``model`` (the label) and the
            paired comparison against the reference row (``gained``, ``lost``, ``McNemar p``).
        keypoints: per checkpoint, the ``average`` row of its keypoint diagnostics with ``model``.
    """

    rows: list[dict] = field(default_factory=list)
    keypoints: list[dict] = field(default_factory=list)


def reference_strategy(strategies: Mapping[str, object]) -> str:
    """The strategy the paired comparison is against: ``B-10`` when evaluated, else the first."""
    return "B-10" if "B-10" in strategies else next(iter(strategies))


def compare_checkpoints(
    checkpoints: Sequence[tuple[str, Path]],
    data: str | Path,
    split: str,
    out: str | Path,
    *,
    strategies: Sequence[str],
    device: str | None = None,
    config: FusionConfig | None = None,
    batch_size: int = 1,
) -> Comparison:
    """Evaluate each ``(label, checkpoint)`` on split ``split`` of ``data``; reports in ``out/eval_<label>``.

    The first checkpoint's reference strategy (:func:`reference_strategy`) is the reference of
    every row's paired comparison.
    """
    chosen = select_device(device)
    dataset = BopDataset(data, split)
    comparison, reference = Comparison(), None
    for label, checkpoint in checkpoints:
        trained = load_trained(checkpoint, dataset.objects, device=str(chosen))
        [evaluation] = evaluate_trained(
            trained,
            SizeCheckedSamples(dataset, trained.recipe.data.image_size),
            strategies=strategies,
            device=chosen,
            configs=[config or FusionConfig()],
            batch_size=batch_size,
        )
        summary = write_report(evaluation, Path(out) / f"eval_{label}")
        if reference is None:
            reference = evaluation.strategies[reference_strategy(evaluation.strategies)].results
        for row in summary["strategies"]:
            paired = paired_comparison(reference, evaluation.strategies[row["strategy"]].results)
            paired_columns = {"gained": paired.gained, "lost": paired.lost, "McNemar p": paired.p_shown}
            comparison.rows.append(dict(model=label, **row, **paired_columns))
        if summary["keypoints"]:
            comparison.keypoints.append(dict(model=label, **summary["keypoints"][-1]))
    return comparison


@dataclass(frozen=True)
class ComparisonSource:
    """Where a comparison came from, as its page states it.

    Attributes:
        command: the command line that produced it.
        data: the BOP dataset root; ``split`` its held-out split.
        baseline: the baseline checkpoint.
        out: the folder of the fine-tuned run and the per-checkpoint reports.
        conf_threshold: the fusion's keypoint-confidence threshold.
        recipe_file: the fine-tuning recipe; None when a fine-tuned checkpoint was given.
        finetuned: that given checkpoint (None when fine-tuned with ``recipe_file``).
    """

    command: str
    data: str | Path
    split: str
    baseline: str | Path
    out: str | Path
    conf_threshold: float
    recipe_file: Path | None = None
    finetuned: str | Path | None = None


def _table(columns: Sequence[str], rows: Sequence[Mapping[str, object]]) -> str:
    return markdown_table(list(columns), [[table_number(row.get(c, "")) for c in columns] for row in rows])


def write_comparison(path: str | Path, comparison: Comparison, history: list[dict], source: ComparisonSource) -> None:
    """Write the comparison table, what explains it and the command and recipe to ``path`` (Markdown).

    ``history``: the fine-tuning log, one dict per epoch.
    """
    table = markdown_table(RESULT_COLUMNS, [[row[c] for c in RESULT_COLUMNS] for row in comparison.rows])
    keypoints = comparison.keypoints
    kp_columns = [c for c in (keypoints[0] if keypoints else {}) if c not in ("object", "cells")]
    kp_table = _table(kp_columns, keypoints) if keypoints else "(no foreground cell in the test images)\n"
    logged = {key for row in history for key in row if key != "loss_kl" or row[key]}  # L_kl only when trained on
    log_table = _table([c for c in LOG_COLUMNS if c in logged], history)
    if source.recipe_file is None:
        origin = f"fine-tuned checkpoint `{source.finetuned}`"
        recipe_text = f"\nThe fine-tuning recipe is the one stored in `{source.finetuned}`.\n"
    else:
        name = source.recipe_file.name
        origin = f"fine-tuned with `{name}` into `{source.out}/finetune`"
        recipe_text = f"\nwith the recipe `{name}`:\n\n```toml\n{source.recipe_file.read_text().strip()}\n```\n"
    text = (
        "# Baseline vs end-to-end fine-tuning\n\n"
        f"Held-out split `{source.split}` of `{source.data}`; baseline checkpoint `{source.baseline}`, {origin}. "
        "REP-5px and ADD-0.1d in % (ADD-S for symmetric objects), averaged over objects; gained / lost: "
        "ground-truth instances this row gets right by ADD-0.1d and the baseline's B-10 wrong, and the "
        "reverse, with the exact McNemar p of the difference; fusion ms per ground-truth object on this "
        "machine's CPU (the strategy's selection and PnP; the instance detection the strategies share is in "
        "`OUT/eval_*/timings.json`); detected: instances that got a pose; depth est/gt: median estimated over "
        f"true distance of the detected instances; keypoint-confidence threshold {source.conf_threshold} (the "
        f"authors': {FusionConfig.conf_threshold}).\n\n"
        + table
        + "\nKeypoints of the held-out foreground cells, averaged over objects (`OUT/eval_*/keypoints.md` has "
        "them per object): segmentation accuracy, error of the predicted 2D keypoints in input pixels (mean, "
        "median), the same error for keypoints left at their cell centres, the fractions within 5 and 10 px, the "
        "mean confidence and the fraction above the fusion's threshold.\n\n"
        + kp_table
        + "\nFine-tuning log (`history.csv` of the run), per-batch means: pose loss, the pose-distribution "
        "loss when the recipe has one, ground-truth instances seen, used (a RANSAC start and a converged "
        "weighted PnP) and capped (pose loss at `loss_cap`, hence no gradient).\n\n"
        + log_table
        + f"\nProduced by:\n\n```bash\n{source.command}\n```\n"
        + recipe_text
    )
    path = Path(path)
    kept = ablation_block(path.read_text()) if path.is_file() else None
    if kept is not None:
        text = with_ablation_block(text, kept)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, text.encode())


ABLATION_MARKERS = ("<!-- ablation:begin -->", "<!-- ablation:end -->")
"""The comments around the ablation table of a results page (``tools/e2e_ablation.py`` writes it;
:func:`write_comparison` keeps it when it rewrites the page)."""
_ABLATION = re.compile(re.escape(ABLATION_MARKERS[0]) + r"\n(.*?)" + re.escape(ABLATION_MARKERS[1]) + r"\n?", re.S)


def ablation_block(text: str) -> str | None:
    """The ablation table between the :data:`ABLATION_MARKERS` of ``text``, ``None`` without one."""
    found = _ABLATION.search(text)
    return None if found is None else found.group(1)


def with_ablation_block(text: str, block: str) -> str:
    """``text`` with its ablation block replaced by ``block``, or ``block`` appended (marked) when it has none."""
    wrapped = f"{ABLATION_MARKERS[0]}\n{block.strip()}\n{ABLATION_MARKERS[1]}\n"
    if _ABLATION.search(text):
        return _ABLATION.sub(lambda _: wrapped, text)
    return text.rstrip() + "\n\n" + wrapped
