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

from e2e_segpose.commands._shared import (
    STRATEGY_FORMS,
    add_batch_size_argument,
    add_conf_threshold_argument,
    add_device_argument,
    existing_dir,
    existing_file,
    fusion_config,
    out_dir,
    out_file,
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
        help=f"comma-separated fusion strategies (default B-10,wpnp) from: {STRATEGY_FORMS}",
    )
    add_conf_threshold_argument(parser)
    add_device_argument(parser)
    add_batch_size_argument(parser)
    parser.set_defaults(func=run, resumable=True)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from pathlib import Path

    from e2e_segpose.model import load_checkpoint
    from e2e_segpose.reports.comparison import ComparisonSource, compare_checkpoints, write_comparison
    from e2e_segpose.train.finetune import finetune, load_e2e_recipe
    from e2e_segpose.train.loop import CHECKPOINT_NAME
    from e2e_segpose.train.recipe_files import recipe_path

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
    config = fusion_config(args.conf_threshold)
    comparison = compare_checkpoints(
        [("baseline", Path(args.baseline)), ("fine-tuned", finetuned)],
        args.data,
        args.split,
        out,
        strategies=args.strategies,
        device=args.device,
        config=config,
        batch_size=args.batch_size,
    )
    source = ComparisonSource(
        command=shlex.join(args.command_line),
        data=args.data,
        split=args.split,
        baseline=args.baseline,
        out=args.out,
        conf_threshold=config.conf_threshold,
        recipe_file=recipe_path(args.recipe) if args.finetuned is None else None,
        finetuned=args.finetuned,
    )
    write_comparison(args.results, comparison, history, source)
    print(Path(args.results).read_text())
    return 0
