"""``segpose compare``: baseline vs end-to-end fine-tuned, each with B-10 and wpnp fusion.

From a baseline checkpoint (the demo's by default), fine-tune it with an end-to-end recipe
(skipped when ``OUT/finetune`` already holds the finished run; an interrupted one resumes), or
take a fine-tuned checkpoint as it is (``--finetuned``, e.g. the shipped
``train/pretrained/demo_e2e.pt``), evaluate both on the held-out split with ``B-10`` and
``wpnp``, and write the table (REP-5px, ADD-0.1d, fusion ms per object, and per row the
instances gained and lost by ADD-0.1d against the baseline's ``B-10`` with McNemar's p) to
``--results`` (default ``docs/results.md``) with the command and the recipe that produced it;
per-object tables go to ``OUT/eval_*``.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from e2e_segpose.commands._shared import (
    STRATEGY_HELP,
    add_batch_size_argument,
    add_device_argument,
    existing_dir,
    existing_file,
    out_dir,
    out_file,
    probability,
    recipe_name,
    strategies,
)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("compare", help="baseline vs fine-tuned x B-10 vs wpnp table (docs/results.md)")
    parser.add_argument(
        "--baseline", default="demo_out/train/checkpoint.pt", help="baseline checkpoint (default: the demo's)"
    )
    parser.add_argument("--recipe", type=recipe_name, default="e2e_demo", help="fine-tuning recipe (default e2e_demo)")
    parser.add_argument(
        "--finetuned",
        type=existing_file,
        default=None,
        help="a fine-tuned checkpoint to evaluate instead of fine-tuning (its own recipe is reported)",
    )
    parser.add_argument(
        "--data", type=existing_dir, default="demo_out/data", help="BOP dataset root (default: the demo's)"
    )
    parser.add_argument("--train-split", default=None, help="split to fine-tune on (default: the recipe's)")
    parser.add_argument("--split", default="test", help="held-out split to evaluate (default test)")
    parser.add_argument(
        "--out", type=out_dir, default="demo_out/compare", help="folder for the fine-tuned run and the tables"
    )
    parser.add_argument("--results", type=out_file, default="docs/results.md", help="Markdown file for the table")
    parser.add_argument(
        "--strategies",
        type=strategies,
        default="B-10,wpnp",
        help=f"comma-separated fusion strategies (default B-10,wpnp) from: {STRATEGY_HELP}",
    )
    parser.add_argument(
        "--conf-threshold",
        type=probability,
        default=0.5,
        help="keypoint-confidence threshold of the fusion (authors: 0.5)",
    )
    add_device_argument(parser)
    add_batch_size_argument(parser)
    parser.set_defaults(func=run, resumable=True)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from pathlib import Path

    from e2e_segpose.data.bop_dataset import BopDataset
    from e2e_segpose.data.checks import SizeCheckedSamples
    from e2e_segpose.device import select_device
    from e2e_segpose.evaluate import evaluate, write_report
    from e2e_segpose.fusion.types import FusionConfig
    from e2e_segpose.metrics import paired_comparison
    from e2e_segpose.model import load_checkpoint
    from e2e_segpose.train.finetune import finetune, load_e2e_recipe
    from e2e_segpose.train.loop import CHECKPOINT_NAME
    from e2e_segpose.train.recipe import recipe_path
    from e2e_segpose.trained import load_trained

    out = Path(args.out)
    recipe, config = load_e2e_recipe(args.recipe)
    if args.train_split is not None:
        recipe = replace(recipe, data=replace(recipe.data, split=args.train_split))
    if not Path(args.baseline).is_file():
        raise FileNotFoundError(
            f"baseline checkpoint not found: {args.baseline} (run `make demo` first, or pass --baseline)"
        )
    if args.finetuned is not None:
        finetuned = Path(args.finetuned)
        history = load_checkpoint(finetuned).history
    else:
        finetuned = out / "finetune" / CHECKPOINT_NAME
        history = finetune(
            args.baseline, recipe, config, args.data, out / "finetune", resume=finetuned.exists(), device=args.device
        )

    device = select_device(args.device)
    dataset = BopDataset(args.data, args.split)
    rows, keypoints, reference = [], [], None
    for label, checkpoint in (("baseline", Path(args.baseline)), ("fine-tuned", finetuned)):
        trained = load_trained(checkpoint, dataset.objects, device=str(device))
        [evaluation] = evaluate(
            trained.network,
            SizeCheckedSamples(dataset, trained.recipe.data.image_size),
            trained.objects,
            input_size=trained.recipe.data.input_size,
            strategies=args.strategies,
            device=device,
            configs=[FusionConfig(conf_threshold=args.conf_threshold)],
            canonical_symmetric=trained.recipe.data.canonical_symmetric,
            batch_size=args.batch_size,
        )
        summary = write_report(evaluation, out / f"eval_{label}")
        if reference is None:
            reference = evaluation.strategies[_reference_strategy(evaluation.strategies)].results
        for row in summary["strategies"]:
            paired = paired_comparison(reference, evaluation.strategies[row["strategy"]].results)
            paired_columns = {"gained": paired.gained, "lost": paired.lost, "McNemar p": round(paired.p_value, 4)}
            rows.append(dict(model=label, **row, **paired_columns))
        if summary["keypoints"]:
            keypoints.append(dict(model=label, **summary["keypoints"][-1]))
    command = "segpose compare"
    if sys.argv[1:2] == ["compare"]:
        command += " " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    recipe_file = recipe_path(args.recipe) if args.finetuned is None else None
    write_results(Path(args.results), rows, keypoints, history, command, recipe_file, args)
    print(Path(args.results).read_text())
    return 0


def write_results(
    path,
    rows: list[dict],
    keypoints: list[dict],
    history: list[dict],
    command: str,
    recipe_file,
    args: argparse.Namespace,
) -> None:
    """Write the comparison table, what explains it and the command and recipe to ``path`` (Markdown).

    ``keypoints``: per model, the ``average`` row of its keypoint diagnostics; ``history``: the
    fine-tuning log, one dict per epoch; ``recipe_file``: the fine-tuning recipe, ``None`` when
    a fine-tuned checkpoint was given (``--finetuned``).
    """
    from e2e_segpose.files import atomic_write_bytes
    from e2e_segpose.metrics import markdown_table, table_number

    columns = ["model", "strategy", "REP-5px", "ADD-0.1d", "gained", "lost", "McNemar p"]
    columns += ["fusion ms/object", "instances", "detected", "depth est/gt"]
    table = markdown_table(columns, [[row[c] for c in columns] for row in rows])
    kp_columns = [c for c in (keypoints[0] if keypoints else {}) if c not in ("object", "cells")]
    kp_table = "(no foreground cell in the test images)\n"
    if keypoints:
        kp_rows = [[table_number(row.get(c, "")) for c in kp_columns] for row in keypoints]
        kp_table = markdown_table(kp_columns, kp_rows)
    logged = {key for row in history for key in row if key != "loss_kl" or row[key]}  # L_kl only when trained on
    log_keys = ("epoch", "loss_pose", "loss_kl", "pose_seen", "pose_used", "pose_capped", "loss_pos", "loss_conf")
    log_columns = [c for c in log_keys if c in logged]
    log_table = markdown_table(log_columns, [[table_number(row.get(c, "")) for c in log_columns] for row in history])
    if recipe_file is None:
        source = f"fine-tuned checkpoint `{args.finetuned}`"
        recipe_text = f"\nThe fine-tuning recipe is the one stored in `{args.finetuned}`.\n"
    else:
        source = f"fine-tuned with `{recipe_file.name}` into `{args.out}/finetune`"
        recipe_text = f"\nwith the recipe `{recipe_file.name}`:\n\n```toml\n{recipe_file.read_text().strip()}\n```\n"
    text = (
        "# Baseline vs end-to-end fine-tuning\n\n"
        f"Held-out split `{args.split}` of `{args.data}`; baseline checkpoint `{args.baseline}`, {source}. "
        "REP-5px and ADD-0.1d in % (ADD-S for symmetric objects), averaged over objects; gained / lost: "
        "ground-truth instances this row gets right by ADD-0.1d and the baseline's B-10 wrong, and the "
        "reverse, with the exact McNemar p of the difference; fusion ms per ground-truth object on this "
        "machine's CPU (the strategy's selection and PnP; the instance detection the strategies share is in "
        "`OUT/eval_*/timings.json`); detected: instances that got a pose; depth est/gt: median estimated over "
        f"true distance of the detected instances; keypoint-confidence threshold {args.conf_threshold} (the "
        "authors': 0.5).\n\n"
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
        + f"\nProduced by:\n\n```bash\n{command}\n```\n"
        + recipe_text
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, text.encode())


def _reference_strategy(strategies: dict) -> str:
    """The strategy the paired comparison is against: ``B-10`` when evaluated, else the first."""
    return "B-10" if "B-10" in strategies else next(iter(strategies))
