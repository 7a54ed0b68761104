"""``segpose train RECIPE --data DIR --out DIR [--resume]``: baseline training."""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="train SegPoseNet with a recipe (the paper's losses)")
    parser.add_argument("recipe", help="recipe file or shipped recipe name (demo, lmo, ycbv)")
    parser.add_argument("--data", required=True, help="BOP dataset root (holds models/ and the recipe's split)")
    parser.add_argument("--out", required=True, help="output folder: checkpoint.pt, history.csv, loss.png")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    parser.add_argument("--epochs", type=int, default=None, help="override the recipe's number of epochs")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from e2e_segpose.train.baseline import train_baseline
    from e2e_segpose.train.recipe import load_recipe

    recipe = load_recipe(args.recipe)
    if args.epochs is not None:
        recipe = replace(recipe, optim=replace(recipe.optim, epochs=args.epochs))
    history = train_baseline(recipe, args.data, args.out, resume=args.resume, device=args.device)
    if history:
        print(f"trained {history[-1]['epoch']} epochs; final loss {history[-1]['loss']:.4f}; checkpoint in {args.out}/checkpoint.pt")
    return 0
