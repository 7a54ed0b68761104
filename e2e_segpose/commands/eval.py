"""``segpose eval CKPT --data DIR [--split test] --out DIR [--bop-csv PATH]``: per-object tables for each
strategy, and optionally BOP'19 results files (:mod:`e2e_segpose.reports.checkpoint_eval`)."""

from __future__ import annotations

import argparse

from e2e_segpose.commands._shared import (
    STRATEGY_FORMS,
    add_batch_size_argument,
    add_conf_threshold_argument,
    add_device_argument,
    bop_csv,
    existing_dir,
    existing_file,
    fusion_config,
    non_negative_int,
    out_dir,
    positive_int,
    strategies,
)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("eval", help="REP-5px / ADD-0.1d tables for each fusion strategy")
    parser.add_argument("checkpoint", type=existing_file, help="checkpoint.pt written by segpose train / finetune")
    parser.add_argument("--data", required=True, type=existing_dir, help="BOP dataset root")
    parser.add_argument("--split", default="test", help="split to evaluate (default: test)")
    parser.add_argument("--out", required=True, type=out_dir, help="folder for the tables and timings")
    parser.add_argument(
        "--strategies",
        type=strategies,
        default="NF,HC,B-10,oracle",
        help=f"comma-separated fusion strategies (default: NF,HC,B-10,oracle) from: {STRATEGY_FORMS}",
    )
    parser.add_argument(
        "--bop-csv",
        type=bop_csv,
        default=None,
        metavar="PATH",
        help="also write the estimates as a BOP'19 results file PATH = DIR/METHOD_DATASET-SPLIT.csv (METHOD without "
        "'_', e.g. runs/segpose_lmo-test.csv); with several strategies one file each, the strategy appended to "
        "METHOD (segpose-NF_lmo-test.csv, segpose-B10_lmo-test.csv, ...)",
    )
    parser.add_argument("--single-instance", action="store_true", help="one instance per class (the authors' fusion)")
    parser.add_argument("--max-images", type=positive_int, default=None, help="evaluate only the first N images")
    add_device_argument(parser)
    add_batch_size_argument(parser)
    parser.add_argument("--seed", type=non_negative_int, default=0, help="RANSAC seed")
    add_conf_threshold_argument(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from e2e_segpose.reports.checkpoint_eval import evaluate_checkpoint

    config = fusion_config(args.conf_threshold)
    report = evaluate_checkpoint(
        args.checkpoint,
        args.data,
        args.split,
        args.out,
        strategies=args.strategies,
        device=args.device,
        config=config,
        seed=args.seed,
        single_instance=args.single_instance,
        max_images=args.max_images,
        batch_size=args.batch_size,
        bop_csv=args.bop_csv,
    )
    print((Path(args.out) / "summary.md").read_text())
    timings = report.summary["timings"]
    print(
        f"network {timings['network_ms_per_image_mean']:.1f} ms/image, instance detection "
        f"{timings['detection_ms_per_object']} ms/object; tables in {args.out}"
    )
    for path in report.bop_files:
        print(f"BOP'19 results: {path}")
    return 0
