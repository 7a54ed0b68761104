"""``segpose demo --out DIR``: the whole paper-faithful pipeline on the embedded objects, on CPU.

1. ``DIR/data``: a synthetic training split and a held-out, heavily occluded test split;
2. ``DIR/train``: the ``demo`` recipe's CPU-sized ``SegPoseNet`` trained with that recipe (or, with
   ``--pretrained CKPT``, that checkpoint of the same recipe installed there instead);
3. ``DIR/report``: per-object tables for every fusion strategy (with the authors' thresholds,
   and in ``report/relaxed`` with a lower keypoint-confidence threshold), timings, the loss plot
   and Fig. 3 rows for a few test images, with a ``README.md`` that ties them together.

Every stage resumes: finished images, epochs and reports are kept, so an interrupted demo
continues where it stopped.
"""

from __future__ import annotations

import argparse

from e2e_segpose.commands._shared import (
    STRATEGY_FORMS,
    add_batch_size_argument,
    add_device_argument,
    existing_file,
    non_negative_int,
    out_dir,
    positive_int,
    probability,
    recipe_name,
    strategies,
)
from e2e_segpose.commands.synth import add_rotations_argument

DEMO_STRATEGIES = "NF,HC,B-10,oracle,wpnp"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("demo", help="synthesise, train, evaluate and report on the embedded objects")
    parser.add_argument("--out", type=out_dir, default="demo_out", help="output folder (default demo_out)")
    parser.add_argument("--recipe", type=recipe_name, default="demo", help="training recipe (default demo)")
    parser.add_argument(
        "--n-train",
        type=positive_int,
        default=3000,
        help="training images (default 3000; also the fine-tuning set of compare)",
    )
    parser.add_argument("--n-test", type=positive_int, default=300, help="held-out test images (default 300)")
    parser.add_argument("--epochs", type=positive_int, default=None, help="override the recipe's epochs")
    add_rotations_argument(parser, default="upright")
    parser.add_argument("--workers", type=positive_int, default=2, help="processes for the synthesis (default 2)")
    parser.add_argument(
        "--figures",
        type=non_negative_int,
        default=4,
        help="test images drawn as Fig. 3 rows, one per strategy (default 4)",
    )
    parser.add_argument(
        "--strategies",
        type=strategies,
        default=DEMO_STRATEGIES,
        help=f"comma-separated fusion strategies (default {DEMO_STRATEGIES}) from: {STRATEGY_FORMS}",
    )
    parser.add_argument(
        "--relaxed-conf",
        type=probability,
        default=0.0,
        help=(
            "also evaluate with this keypoint-confidence threshold instead of the authors' "
            "(FusionConfig.conf_threshold; default 0; report/relaxed)"
        ),
    )
    parser.add_argument(
        "--pretrained",
        type=existing_file,
        default=None,
        help="use this checkpoint of the same recipe instead of training (make demo passes the shipped one)",
    )
    add_device_argument(parser)
    add_batch_size_argument(parser)
    parser.set_defaults(func=run, resumable=True)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from e2e_segpose.commands._shared import with_overrides
    from e2e_segpose.reports.demo_report import DemoSetup, write_demo_report
    from e2e_segpose.synth.generate import SynthSettings, generate_split
    from e2e_segpose.train.baseline import train_baseline
    from e2e_segpose.train.loop import CHECKPOINT_NAME, install_pretrained
    from e2e_segpose.train.recipe_files import load_recipe

    out = Path(args.out)
    recipe = with_overrides(load_recipe(args.recipe), epochs=args.epochs)
    size = dict(width=recipe.data.image_width, height=recipe.data.image_height, rotations=args.rotations)
    data = out / "data"
    checkpoint = out / "train" / CHECKPOINT_NAME
    if args.pretrained is not None:  # a bad file is found before the synthesis
        if not checkpoint.exists():
            install_pretrained(args.pretrained, out / "train", recipe)
        elif not same_weights(args.pretrained, checkpoint):
            raise ValueError(
                f"--pretrained {args.pretrained}: {checkpoint} already holds other weights (an earlier run's); "
                "give another --out"
            )
    print(f"[1/3] synthetic data in {data}")
    # the training split also with --pretrained: `segpose compare` fine-tunes on it
    generate_split(data, SynthSettings(split=recipe.data.split, seed=0, **size), n=args.n_train, workers=args.workers)
    heldout = SynthSettings(split="test", seed=1, occlusion="heavy", **size)
    generate_split(data, heldout, n=args.n_test, workers=args.workers)

    if args.pretrained is not None:
        print(f"[2/3] using the pretrained {args.pretrained} (recipe {recipe.name!r}) in {out / 'train'}")
    else:
        print(f"[2/3] training {recipe.model.backbone} with recipe {recipe.name!r} in {out / 'train'}")
        train_baseline(recipe, data, out / "train", resume=checkpoint.exists(), device=args.device)

    report = out / "report"
    print(f"[3/3] evaluating on the held-out split into {report}")
    setup = DemoSetup(recipe.name, args.n_train, args.n_test, args.relaxed_conf, args.pretrained)
    write_demo_report(
        checkpoint,
        data,
        report,
        setup,
        strategies=args.strategies,
        figures=args.figures,
        device=args.device,
        batch_size=args.batch_size,
    )
    print("authors' thresholds:\n" + (report / "summary.md").read_text())
    print(f"keypoint-confidence threshold {args.relaxed_conf}:\n" + (report / "relaxed" / "summary.md").read_text())
    print(f"demo finished: report in {report}/README.md (tables, loss plot, figures)")
    return 0


def same_weights(a, b) -> bool:
    """Whether checkpoints ``a`` and ``b`` hold the same network weights."""
    import torch

    from e2e_segpose.model import load_checkpoint

    sa, sb = (load_checkpoint(path).network.state_dict() for path in (a, b))
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
