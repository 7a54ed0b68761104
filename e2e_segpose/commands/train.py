"""``segpose train RECIPE --data DIR --out DIR [--resume]``: baseline training.

Under ``torchrun --nproc_per_node N -m e2e_segpose.cli train ...`` it trains on N processes
(:mod:`e2e_segpose.train.distributed`); the main process alone prints the summary.
"""

from __future__ import annotations

import argparse

from e2e_segpose.commands._shared import add_run_arguments, counted, existing_file, recipe_name, with_overrides


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="train SegPoseNet with a recipe (the paper's losses)")
    parser.add_argument("recipe", type=recipe_name, help="recipe file or shipped recipe name (demo, lmo, ycbv)")
    add_run_arguments(parser)
    parser.add_argument(
        "--init",
        type=existing_file,
        default=None,
        help="start from the weights of this checkpoint (same architecture and objects)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from e2e_segpose.train.baseline import train_baseline
    from e2e_segpose.train.distributed import is_main
    from e2e_segpose.train.loop import run_folder
    from e2e_segpose.train.recipe_files import load_recipe

    recipe = with_overrides(load_recipe(args.recipe), epochs=args.epochs, seed=args.seed)
    with run_folder(args.out, resume=args.resume, force=args.force):
        history = train_baseline(recipe, args.data, args.out, resume=args.resume, device=args.device, init=args.init)
    if is_main():
        print(
            f"trained {counted(history[-1]['epoch'], 'epoch')}; final loss {history[-1]['loss']:.4f}; "
            f"checkpoint in {args.out}/checkpoint.pt"
        )
    return 0
