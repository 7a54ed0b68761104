"""The end-to-end ablation table: a baseline and fine-tuned checkpoints, B-10 and wpnp, paired against B-10.

Scores the baseline checkpoint with ``B-10``, ``wpnp`` under least squares (``wpnp_kernel="l2"``),
``wpnp`` with its default robust kernel and ``wpnp-oracle`` (the same refinement weighted by the
true keypoint errors: the headroom of better weights), and every fine-tuned checkpoint given with
``--run LABEL=CHECKPOINT`` (repeat a label for the seeds of one recipe) with ``B-10`` and
``wpnp``, all on one held-out split at the authors' thresholds. Each row: REP-5px, ADD-0.1d,
posed instances, the median estimated-over-true depth, the instances gained and lost by
ADD-0.1d against the baseline's ``B-10`` on the same ground-truth instances, with McNemar's
exact p, and the share of the headroom (baseline ``B-10`` to ``wpnp-oracle``) the row closes; a
second table averages each fine-tuning's ``wpnp`` rows over its seeds
(``OUT/e2e_ablation_seeds.csv``, written when a ``--run`` is given). Writes
``OUT/e2e_ablation.csv`` and ``.md``; with ``--results FILE`` the tables also replace the
ablation block of that file (``e2e_segpose.reports.comparison.ABLATION_MARKERS``; appended when
it has none), which ``segpose compare`` keeps when it rewrites the page, so both share
``docs/results.md``::

    OMP_NUM_THREADS=1 python tools/e2e_ablation.py --baseline demo_out/train/checkpoint.pt \\
        --data demo_out/data --run "today's recipe=runs/ft_short_l2/checkpoint.pt" \\
        --run "+ robust solver=runs/ft_short_cauchy/checkpoint.pt" --out runs/ablation --results docs/results.md

A developer tool: it is not installed with the package.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.checks import SizeCheckedSamples
from e2e_segpose.evaluate import StrategyResults
from e2e_segpose.files import atomic_write_csv
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.metrics import markdown_table, median_depth_ratio, paired_comparison, results_table
from e2e_segpose.model import load_checkpoint
from e2e_segpose.reports.checkpoint_eval import evaluate_trained
from e2e_segpose.reports.comparison import with_ablation_block
from e2e_segpose.trained import load_trained


def _scored(
    checkpoint: str, dataset: BopDataset, configs: list[FusionConfig], batch_size: int, strategies: list[str]
) -> list[dict]:
    """``{strategy: StrategyResults}`` per config for ``checkpoint`` on ``dataset``."""
    trained = load_trained(checkpoint, dataset.objects, device="cpu")
    samples = SizeCheckedSamples(dataset, trained.recipe.data.image_size)
    evaluations = evaluate_trained(trained, samples, strategies=strategies, configs=configs, batch_size=batch_size)
    return [evaluation.strategies for evaluation in evaluations]


def _row(label: str, strategy: str, scores: StrategyResults, reference: StrategyResults, training: str) -> dict:
    average = results_table(scores.results).average
    paired = paired_comparison(reference.results, scores.results)
    return {
        "model": label,
        "strategy": strategy,
        "fine-tuning": training,
        "REP-5px": round(average.rep_5px, 2),
        "ADD-0.1d": round(average.add_01d, 2),
        "posed": average.detected,
        "depth est/gt": round(median_depth_ratio(scores.results) or 0.0, 3),
        "gained": paired.gained,
        "lost": paired.lost,
        "McNemar p": paired.p_shown,
    }


def headroom_closed(add: float, start: float, bound: float) -> float | None:
    """The share, %, of the gap from ``start`` (the baseline's B-10 ADD-0.1d) to ``bound`` (its
    ``wpnp-oracle`` ADD-0.1d) that a row's ADD-0.1d ``add`` closes; ``None`` without a gap."""
    if not bound > start:
        return None
    return round(100.0 * (add - start) / (bound - start), 1)


def seed_summary(rows: list[dict], start: float, bound: float) -> list[dict]:
    """One row per fine-tuning label: its ``wpnp`` rows (one per seed) averaged.

    Args:
        rows: the table's rows (``model``, ``strategy``, ``REP-5px``, ``ADD-0.1d``); those of
            strategy ``wpnp`` whose model is not ``baseline`` are summarised, in order of first appearance.
        start, bound: as :func:`headroom_closed` takes them.
    """
    by_label: dict[str, list[dict]] = {}
    for row in rows:
        if row["model"] != "baseline" and row["strategy"] == "wpnp":
            by_label.setdefault(row["model"], []).append(row)
    summary = []
    for label, seeds in by_label.items():
        add = sum(r["ADD-0.1d"] for r in seeds) / len(seeds)
        summary.append(
            {
                "model": label,
                "seeds": len(seeds),
                "wpnp ADD-0.1d per seed": " / ".join(f"{r['ADD-0.1d']:g}" for r in seeds),
                "wpnp ADD-0.1d mean": round(add, 2),
                "wpnp REP-5px mean": round(sum(r["REP-5px"] for r in seeds) / len(seeds), 2),
                "gain over baseline B-10": round(add - start, 2),
                "headroom closed %": headroom_closed(add, start, bound),
            }
        )
    return summary


def _shown(row: dict) -> list:
    """A row's values for the Markdown table (``-`` for a missing one)."""
    return ["-" if value is None else value for value in row.values()]


def _training(checkpoint: str) -> str:
    """The fine-tuning recipe's name, its seed and the epochs its history holds."""
    ckpt = load_checkpoint(checkpoint)
    return f"{ckpt.recipe.name}, seed {ckpt.recipe.seed}, {len(ckpt.history)} epochs"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", required=True, help="baseline checkpoint")
    parser.add_argument("--data", required=True, help="BOP dataset root")
    parser.add_argument("--split", default="test", help="held-out split (default test)")
    parser.add_argument(
        "--run", action="append", default=[], metavar="LABEL=CHECKPOINT", help="a fine-tuned checkpoint"
    )
    parser.add_argument("--out", required=True, help="folder for e2e_ablation.csv / .md")
    parser.add_argument("--results", default=None, help="Markdown file whose ablation block to replace")
    parser.add_argument("--batch-size", type=int, default=8, help="images per network pass (default 8)")
    args = parser.parse_args()
    runs = []
    for item in args.run:
        label, sep, path = item.partition("=")
        if not sep or not Path(path).is_file():
            parser.error(f"--run {item!r}: expected LABEL=CHECKPOINT with an existing checkpoint")
        runs.append((label, path))

    dataset = BopDataset(args.data, args.split)
    least_squares, robust = FusionConfig(wpnp_kernel="l2"), FusionConfig()
    strategies = ["B-10", "wpnp", "wpnp-oracle"]  # wpnp-oracle: least squares under either config
    plain, refined = _scored(args.baseline, dataset, [least_squares, robust], args.batch_size, strategies)
    reference = plain["B-10"]
    kernel = f"{robust.wpnp_kernel}, {robust.wpnp_threshold:g} px"
    start = _row("baseline", "B-10", reference, reference, "-")
    oracle = _row(
        "baseline", "wpnp-oracle (true-error weights, least squares)", refined["wpnp-oracle"], reference, "-"
    )
    rows = [
        start,
        _row("baseline", "wpnp (least squares)", plain["wpnp"], reference, "-"),
        _row("baseline", f"wpnp ({kernel})", refined["wpnp"], reference, "-"),
        oracle,
    ]
    for label, path in runs:
        [scores] = _scored(path, dataset, [robust], args.batch_size, ["B-10", "wpnp"])
        training = _training(path)
        rows += [_row(label, name, scores[name], reference, training) for name in ("B-10", "wpnp")]

    gap = (start["ADD-0.1d"], oracle["ADD-0.1d"])
    for row in rows:
        row["headroom closed %"] = headroom_closed(row["ADD-0.1d"], *gap)
    summary = seed_summary(rows, *gap)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_csv(out / "e2e_ablation.csv", rows)
    if summary:
        atomic_write_csv(out / "e2e_ablation_seeds.csv", summary)
    command = "python tools/e2e_ablation.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    block = (
        "## Ablation\n\n"
        f"Held-out split `{args.split}` of `{args.data}` ({len(dataset)} images), authors' thresholds; baseline "
        f"`{args.baseline}`. REP-5px and ADD-0.1d in %, averaged over objects; gained / lost: instances right by "
        "ADD-0.1d in this row and wrong with the baseline's B-10, and the reverse, with McNemar's exact p; "
        "wpnp of the fine-tuned rows with the default robust kernel; headroom closed: the share of the gap "
        "from the baseline's B-10 to its wpnp-oracle (the same refinement with true-error weights) that the "
        "row's ADD-0.1d closes.\n\n" + markdown_table(list(rows[0]), [_shown(row) for row in rows])
    )
    if summary:
        block += "\nPer fine-tuning, its wpnp rows averaged over the seeds:\n\n" + markdown_table(
            list(summary[0]), [_shown(row) for row in summary]
        )
    block += f"\nProduced by:\n\n```bash\n{command}\n```\n"
    (out / "e2e_ablation.md").write_text(block)
    if args.results is not None:
        results = Path(args.results)
        results.write_text(with_ablation_block(results.read_text() if results.exists() else "", block))
    print(block)


if __name__ == "__main__":
    main()
