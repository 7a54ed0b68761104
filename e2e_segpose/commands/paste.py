"""``segpose paste``: objects cut out of a BOP split pasted onto backgrounds (see :mod:`e2e_segpose.synth.paste`).

The paper's training data: the LM-O recipe pastes 3 to 8 objects cut out of BOP ``lm``'s real
images (``--source data/lm/test``), the YCB-Video recipe the whole foreground of one synthetic
image (``--source data/ycbv/train_synt --unit foreground``).
"""

from __future__ import annotations

import argparse
import math

from e2e_segpose.commands._shared import existing_dir, positive_int
from e2e_segpose.commands._splits import (
    add_image_arguments,
    add_split_arguments,
    camera_matrix,
    check_object_range,
    report,
)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "paste",
        help="paste objects cut out of a BOP split's images onto backgrounds, as a BOP split",
        description=(
            "Cut the annotated objects out of the images of the BOP split ROOT/SPLIT and paste 3 to 8 onto "
            "each of N backgrounds at random positions, in-plane angles and scales (or, with --unit "
            "foreground, the whole foreground of one source image), and write them as the BOP split OUT/SPLIT "
            "with their poses, masks and visib_fract, plus OUT/models (the pasted objects' source models). "
            "Deterministic for a seed; a re-run with the same arguments completes an interrupted split."
        ),
    )
    p.add_argument(
        "--source",
        required=True,
        type=existing_dir,
        metavar="ROOT/SPLIT",
        help="the BOP split to cut the objects out of, its models in ROOT/models (the paper's LM-O training "
        "data: data/lm/test; see --unit)",
    )
    add_split_arguments(p, split_default="train")
    p.add_argument(
        "--obj-ids",
        type=lambda text: [positive_int(v) for v in text.split(",")],
        default=None,
        metavar="ID,ID,...",
        help="the objects to paste (default: those of OUT/models if present, else all)",
    )
    p.add_argument(
        "--unit",
        choices=("object", "foreground"),
        default=None,
        help="paste objects one by one (default), or the whole foreground of one source image, all its "
        "instances as they occlude each other (the paper's YCB-Video data: --source data/ycbv/train_synt)",
    )
    p.add_argument(
        "--scale",
        type=scale_range,
        default=None,
        metavar="LO,HI",
        help="range of the pasted objects' image scale (default 0.8,1.25; foregrounds: 1,1 only)",
    )
    p.add_argument(
        "--max-angle",
        type=angle_bound,
        default=None,
        metavar="DEG",
        help="in-plane rotations uniform in [-DEG, DEG] (default 180; 0: none)",
    )
    p.add_argument(
        "--no-pan",
        action="store_true",
        help="with --unit foreground: keep the foreground where it is (default: its centre moves to a random "
        "pixel, by turning the camera)",
    )
    add_image_arguments(p, camera_default="the first source image's")
    p.set_defaults(func=run, resumable=True)


def scale_range(text: str) -> tuple[float, float]:
    """``LO,HI`` with ``0 < LO <= HI``, both finite."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI (two comma-separated numbers), got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise argparse.ArgumentTypeError(f"need finite 0 < LO <= HI, got {text!r}")
    return lo, hi


def angle_bound(text: str) -> float:
    """A number of degrees in ``[0, 180]``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of degrees, got {text!r}") from None
    if not 0 <= value <= 180:  # NaN fails too
        raise argparse.ArgumentTypeError(f"must lie in [0, 180] degrees, got {text!r}")
    return value


def run(args: argparse.Namespace) -> int:
    from e2e_segpose.synth.paste import PasteSettings, paste_split

    check_object_range(args)
    settings = PasteSettings(
        source=args.source,
        obj_ids=args.obj_ids,
        width=args.width,
        height=args.height,
        K=camera_matrix(args),
        split=args.split or "train",
        seed=args.seed,
        min_objects=args.min_objects,
        max_objects=args.max_objects,
        allow_repeats=args.allow_repeats,
        unit=args.unit or "object",
        scale=args.scale,
        pan=not args.no_pan,
        backgrounds=args.backgrounds,
        image_format=args.image_format,
        **({} if args.max_angle is None else {"max_angle": args.max_angle}),  # else the library's default
    )
    report(paste_split(args.out, settings, args.n, progress=not args.quiet))
    return 0
