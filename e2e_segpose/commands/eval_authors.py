"""``segpose eval-authors --weights PTH --authors-data DIR --dataset lmo|ycbv --data ROOT``: the authors'
released weights on a BOP test split, scored as the paper's Tables 1 and 3.

It prints a self-check first (:mod:`e2e_segpose.self_check`) and stops with exit status 2 when it
fails, rather than printing a table of zeros; ``--no-self-check`` evaluates anyway. ``OUT`` gets
``paper_table.csv`` / ``.md`` (per object, beside the paper's figures), what ``segpose eval`` writes
for one strategy (``table_B10.*``, ``summary.*``, ``timings.json``, ``keypoints.*``),
``alignment.csv`` (the authors' model frames against BOP's), ``self_check.md`` and, with
``--bop-csv``, ``METHOD_DATASET-test.csv`` for the BOP toolkit.
"""

from __future__ import annotations

import argparse
import math

from e2e_segpose.commands._shared import add_device_argument, existing_dir, existing_file, out_dir, positive_int

_BOP_METHOD = "segpose-authors"
"""Method name of ``--bop-csv`` given without one."""


def _threshold(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of pixels, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _input_side(text: str) -> int:
    from e2e_segpose.model.network import INPUT_MULTIPLE

    side = positive_int(text)
    if side % INPUT_MULTIPLE:
        raise argparse.ArgumentTypeError(f"must be a multiple of {INPUT_MULTIPLE} (the encoder's stride), got {side}")
    return side


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval-authors",
        help="the authors' released weights on BOP lmo / ycbv: self-check, then the paper's tables",
        description=(
            "Evaluate the authors' released weights (occluded-linemod.pth, ycb-video.pth) on a BOP test split with "
            "their inference: images resized to 608x608, one instance per class, B-10 fusion with their thresholds, "
            "RANSAC-EPnP. Their keypoints are moved into the frame of the BOP models by aligning their model points "
            "to each BOP model. A self-check on the first images runs first and stops the command (exit 2) when the "
            "selected keypoints lie far from the ground truth."
        ),
    )
    parser.add_argument("--weights", required=True, type=existing_file, help="the authors' .pth file")
    parser.add_argument(
        "--authors-data",
        required=True,
        type=existing_dir,
        help="the data/ folder of a clone of the authors' repository (holds Occluded-LINEMOD/ and YCB-Video/)",
    )
    parser.add_argument("--dataset", required=True, choices=("lmo", "ycbv"), help="the BOP dataset")
    parser.add_argument("--data", required=True, type=existing_dir, help="BOP dataset root (holds models/ and SPLIT/)")
    parser.add_argument("--split", default="test", help="split folder (default: test, all test images)")
    parser.add_argument(
        "--targets", type=existing_file, default=None, help="BOP targets file: evaluate only its images (BOP'19)"
    )
    parser.add_argument("--max-images", type=positive_int, default=None, help="evaluate only the first N images")
    parser.add_argument("--out", type=out_dir, default=None, help="output folder (default: eval-authors-DATASET)")
    parser.add_argument(
        "--bop-csv",
        nargs="?",
        const=_BOP_METHOD,
        default=None,
        metavar="METHOD",
        help=f"also write OUT/METHOD_DATASET-test.csv for the BOP toolkit (METHOD without '_'; default {_BOP_METHOD})",
    )
    parser.add_argument(
        "--self-check-images", type=positive_int, default=5, help="images the self-check looks at (default 5)"
    )
    parser.add_argument(
        "--self-check-px",
        type=_threshold,
        default=20.0,
        help="median candidate distance (px of the network input) above which the check fails (default 20)",
    )
    parser.add_argument(
        "--no-self-check", action="store_true", help="evaluate all images even when the self-check fails"
    )
    parser.add_argument(
        "--input-size",
        type=_input_side,
        default=608,
        help="network input side in pixels (default 608, the authors'; other sizes for quick checks only)",
    )
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    add_device_argument(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from e2e_segpose.reports.authors_report import AuthorsSetup, write_authors_report

    setup = AuthorsSetup(
        dataset=args.dataset,
        weights=args.weights,
        authors_data=args.authors_data,
        data=args.data,
        split=args.split,
        targets=args.targets,
        out=args.out,
        max_images=args.max_images,
        bop_method=args.bop_csv,
        self_check_images=args.self_check_images,
        self_check_px=args.self_check_px,
        evaluate_anyway=args.no_self_check,
        input_size=args.input_size,
        seed=args.seed,
        device=args.device,
    )
    if write_authors_report(setup) is None:
        print("Stopping without evaluating the other images (exit 2); --no-self-check evaluates them anyway.")
        return 2
    return 0
