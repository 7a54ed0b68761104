"""Choose the ``wpnp`` refinement's settings on a choice split (docs/pnp.md, "The wpnp strategy").

Runs a checkpoint once over a held-out split and scores ``B-10`` and ``wpnp`` under every
setting of a grid of the refinement's ``FusionConfig`` fields (kernel, threshold, adaptive
threshold, confidence floor, candidates per keypoint, weight power, iteration cap), all at the
authors' detection thresholds, and writes one row per
setting to ``OUT/wpnp_choice.csv`` and ``OUT/wpnp_choice.md``: REP-5px, ADD-0.1d, posed instances,
the median estimated-over-true depth, fusion ms per object (``wpnp``'s includes its ``B-10``
start), and the paired comparison with ``B-10`` (instances gained and lost by ADD-0.1d, McNemar
p). Use a split of its own, not the one the result is reported on::

    segpose synth --out runs/choice --n 100 --heldout --rotations upright --width 320 --height 240 --seed 2718
    OMP_NUM_THREADS=1 python tools/wpnp_choice.py train/pretrained/demo.pt --data runs/choice --out docs/figures

The timings share one process and one pass over the images, but ``wpnp``'s ratio to ``B-10`` is
measured by ``tests/benchmarks/test_bench_pnp.py`` (groups ``wpnp-5-objects-*``). A developer
tool: it is not installed with the package.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.checks import SizeCheckedSamples
from e2e_segpose.files import atomic_write_csv
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.metrics import markdown_table, median_depth_ratio, paired_comparison, results_table
from e2e_segpose.reports.checkpoint_eval import evaluate_trained
from e2e_segpose.trained import load_trained

GRID: list[dict] = (
    [{"wpnp_kernel": "l2"}]
    + [
        {"wpnp_kernel": kind, "wpnp_threshold": threshold}
        for kind in ("huber", "cauchy")
        for threshold in (1.0, 2.0, 3.0, 5.0)
    ]
    + [{"wpnp_threshold": relative, "wpnp_adaptive": True} for relative in (0.03, 0.06, 0.12)]
    + [{"wpnp_min_confidence": floor} for floor in (0.3, 0.5)]
    + [{"wpnp_top": top} for top in (10, 20, 40, 80)]
    + [{"wpnp_weight_power": 4.0}]
    + [{"wpnp_max_iters": iters} for iters in (10, 15, 20, 30)]
)
"""Per row, the ``FusionConfig`` fields that differ from the defaults (Cauchy at 2 px, every candidate,
weights the confidences, 50 iterations); the table shows them in :data:`COLUMNS`."""
COLUMNS = {
    "kernel": "wpnp_kernel",
    "threshold": "wpnp_threshold",
    "adaptive": "wpnp_adaptive",
    "min confidence": "wpnp_min_confidence",
    "top": "wpnp_top",
    "power": "wpnp_weight_power",
    "max iters": "wpnp_max_iters",
}
"""The table's setting columns and the ``FusionConfig`` field each shows."""


def _settings(config: FusionConfig) -> dict:
    """The row's :data:`COLUMNS` (no threshold under least squares, which has none)."""
    settings = {column: getattr(config, field) for column, field in COLUMNS.items()}
    if config.wpnp_kernel == "l2":
        settings["threshold"] = "-"
    return settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="trained checkpoint (e.g. train/pretrained/demo.pt)")
    parser.add_argument("--data", required=True, help="BOP dataset root of the choice split")
    parser.add_argument("--split", default="test", help="split to score (default test)")
    parser.add_argument("--out", required=True, help="folder for wpnp_choice.csv / .md")
    parser.add_argument("--batch-size", type=int, default=8, help="images per network pass (default 8)")
    args = parser.parse_args()

    torch.manual_seed(0)
    dataset = BopDataset(args.data, args.split)
    trained = load_trained(args.checkpoint, dataset.objects, device="cpu")
    configs = [FusionConfig(**row) for row in GRID]
    samples = SizeCheckedSamples(dataset, trained.recipe.data.image_size)
    evaluations = evaluate_trained(
        trained, samples, strategies=["B-10", "wpnp"], configs=configs, batch_size=args.batch_size
    )
    rows = []
    for config, evaluation in zip(configs, evaluations):
        start, refined = evaluation.strategies["B-10"], evaluation.strategies["wpnp"]
        paired = paired_comparison(start.results, refined.results)
        average = results_table(refined.results).average
        rows.append(
            {
                **_settings(config),
                "REP-5px": round(average.rep_5px, 2),
                "ADD-0.1d": round(average.add_01d, 2),
                "B-10 REP-5px": round(results_table(start.results).average.rep_5px, 2),
                "B-10 ADD-0.1d": round(results_table(start.results).average.add_01d, 2),
                "posed": average.detected,
                "depth est/gt": round(median_depth_ratio(refined.results) or 0.0, 4),
                "gained": paired.gained,
                "lost": paired.lost,
                "McNemar p": paired.p_shown,
                "wpnp ms/object": round(refined.fusion_ms_per_object, 3),
                "B-10 ms/object": round(start.fusion_ms_per_object, 3),
            }
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_csv(out / "wpnp_choice.csv", rows)
    table = markdown_table(list(rows[0]), [list(row.values()) for row in rows])
    (out / "wpnp_choice.md").write_text(
        f"`{args.checkpoint}` on `{args.data}` split `{args.split}` ({evaluations[0].images} images), "
        "authors' thresholds; `wpnp` settings per row (`FusionConfig.wpnp_*`), gained/lost: ADD-0.1d "
        "against B-10 on the same instances.\n\n" + table
    )
    print(table)


if __name__ == "__main__":
    main()
