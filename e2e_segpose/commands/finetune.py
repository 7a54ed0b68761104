"""``segpose finetune CKPT RECIPE --data DIR --out DIR [--resume]``: end-to-end fine-tuning."""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("finetune", help="fine-tune a baseline checkpoint through the weighted PnP")
    parser.add_argument("checkpoint", help="baseline checkpoint.pt (from segpose train)")
    parser.add_argument("recipe", help="recipe with an [e2e] table (e2e_demo, e2e_lmo or a file)")
    parser.add_argument("--data", required=True, help="BOP dataset root (holds models/ and the recipe's split)")
    parser.add_argument("--out", required=True, help="output folder: checkpoint.pt, history.csv, loss.png")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    parser.add_argument("--epochs", type=int, default=None, help="override the recipe's number of epochs")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from e2e_segpose.train.finetune import finetune, load_e2e_recipe

    recipe, config = load_e2e_recipe(args.recipe)
    if args.epochs is not None:
        recipe = replace(recipe, optim=replace(recipe.optim, epochs=args.epochs))
    history = finetune(args.checkpoint, recipe, config, args.data, args.out, resume=args.resume, device=args.device)
    if history:
        print(f"fine-tuned {history[-1]['epoch']} epochs; final loss {history[-1]['loss']:.4f}; checkpoint in {args.out}/checkpoint.pt")
    return 0
