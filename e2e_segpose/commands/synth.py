"""``segpose synth``: render a synthetic BOP split (see :mod:`e2e_segpose.synth.generate`).

Cut-and-paste splits are ``segpose paste``'s (:mod:`e2e_segpose.commands.paste`).
"""

from __future__ import annotations

import argparse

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
        "synth",
        help="render synthetic training (or held-out test) images as a BOP split",
        description=(
            "Render N images of 3 to 8 occluding objects at random poses on random backgrounds and write "
            "them as the BOP split OUT/SPLIT (rgb/, mask_visib/, scene_camera.json, scene_gt.json, "
            "scene_gt_info.json with visib_fract), plus OUT/models. Deterministic for a seed; a re-run "
            "with the same arguments completes an interrupted split. To paste objects cut out of a BOP "
            "split's images instead, see `segpose paste`."
        ),
    )
    add_split_arguments(p, split_default="train, or test with --heldout")
    p.add_argument("--heldout", action="store_true", help="held-out test split: heavy occlusion, split 'test'")
    p.add_argument("--occlusion", choices=("normal", "heavy"), default=None, help="occlusion profile (default normal)")
    add_rotations_argument(p, default="uniform")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel processes (default 1)")
    p.add_argument(
        "--models",
        type=existing_dir,
        default=None,
        help="BOP models/ folder to render instead of the embedded objects",
    )
    add_image_arguments(p, camera_default="Occluded-LINEMOD's")
    p.set_defaults(func=run, resumable=True)


def add_rotations_argument(parser: argparse.ArgumentParser, default: str) -> None:
    """``--rotations uniform|upright`` (``synth.scene_sampling.ROTATION_SAMPLERS``), shared with ``demo``."""
    parser.add_argument(
        "--rotations",
        choices=("uniform", "upright"),
        default=default,
        help=f"object orientations: uniform on SO(3) (the paper) or upright tabletop views (default {default})",
    )


def run(args: argparse.Namespace) -> int:
    from e2e_segpose.synth.generate import SynthSettings, generate_split

    check_object_range(args)
    settings = SynthSettings(
        split=args.split or ("test" if args.heldout else "train"),
        seed=args.seed,
        width=args.width,
        height=args.height,
        K=camera_matrix(args),
        min_objects=args.min_objects,
        max_objects=args.max_objects,
        occlusion=args.occlusion or ("heavy" if args.heldout else "normal"),
        allow_repeats=args.allow_repeats,
        rotations=args.rotations,
        backgrounds=args.backgrounds,
        image_format=args.image_format,
    )
    report(
        generate_split(
            args.out, settings, args.n, models_dir=args.models, workers=args.workers, progress=not args.quiet
        )
    )
    return 0
