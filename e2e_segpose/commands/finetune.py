"""``segpose finetune CKPT RECIPE --data DIR --out DIR [--resume]``: end-to-end fine-tuning."""

from __future__ import annotations

import argparse

from e2e_segpose.commands._shared import add_run_arguments, counted, existing_file, recipe_name, with_overrides


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("finetune", help="fine-tune a baseline checkpoint through the weighted PnP")
    parser.add_argument("checkpoint", type=existing_file, help="baseline checkpoint.pt (from segpose train)")
    parser.add_argument("recipe", type=recipe_name, help="recipe with an [e2e] table (e2e_demo, e2e_lmo or a file)")
    add_run_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from e2e_segpose.train.finetune import finetune, load_e2e_recipe
    from e2e_segpose.train.loop import run_folder

    recipe, config = load_e2e_recipe(args.recipe)
    with run_folder(args.out, resume=args.resume, force=args.force):
        history = finetune(
            args.checkpoint,
            with_overrides(recipe, epochs=args.epochs, seed=args.seed),
            config,
            args.data,
            args.out,
            resume=args.resume,
            device=args.device,
        )
    print(
        f"fine-tuned {counted(history[-1]['epoch'], 'epoch')}; final loss {history[-1]['loss']:.4f}; "
        f"checkpoint in {args.out}/checkpoint.pt"
    )
    return 0
