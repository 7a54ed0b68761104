"""The arguments, checks and report that ``segpose synth`` and ``segpose paste`` share (not a subcommand).

Both write a generated BOP split with :mod:`e2e_segpose.synth.split_writer`: the output folder,
the number of images, the seed and the images' size, camera, backgrounds and objects are given
the same way, and a run reports what it generated and what it found complete.
"""

from __future__ import annotations

import argparse

from e2e_segpose.commands._shared import camera, counted, existing_dir, non_negative_int, out_dir, positive_int


def add_split_arguments(parser: argparse.ArgumentParser, split_default: str) -> None:
    """``--out``, ``--n``, ``--split`` (``split_default`` says its default in the help) and ``--seed``."""
    parser.add_argument(
        "--out", required=True, type=out_dir, help="dataset folder (gets models/ and the split folder)"
    )
    parser.add_argument("--n", type=positive_int, required=True, help="number of images")
    parser.add_argument("--split", default=None, help=f"split folder name (default: {split_default})")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")


def add_image_arguments(parser: argparse.ArgumentParser, camera_default: str) -> None:
    """``--backgrounds``, ``--width``, ``--height``, ``--camera`` (``camera_default`` says its default),
    ``--min-objects``, ``--max-objects``, ``--allow-repeats``, ``--image-format`` and ``--quiet``."""
    parser.add_argument(
        "--backgrounds", type=existing_dir, default=None, help="folder of background images (default: procedural)"
    )
    parser.add_argument("--width", type=positive_int, default=640, help="image width (default 640)")
    parser.add_argument("--height", type=positive_int, default=480, help="image height (default 480)")
    parser.add_argument(
        "--camera",
        type=camera,
        default=None,
        metavar="FX,FY,CX,CY",
        help=f"intrinsics in pixels (default: {camera_default}, scaled to --width x --height)",
    )
    parser.add_argument("--min-objects", type=positive_int, default=3, help="fewest objects per image (default 3)")
    parser.add_argument("--max-objects", type=positive_int, default=8, help="most objects per image (default 8)")
    parser.add_argument("--allow-repeats", action="store_true", help="allow several instances of one object per image")
    parser.add_argument("--image-format", choices=("jpg", "png"), default="jpg", help="rgb image format (default jpg)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def check_object_range(args: argparse.Namespace) -> None:
    """Refuse ``--min-objects`` above ``--max-objects``, naming both."""
    if args.min_objects > args.max_objects:
        raise ValueError(f"--min-objects {args.min_objects} is more than --max-objects {args.max_objects}")


def camera_matrix(args: argparse.Namespace) -> tuple[float, ...] | None:
    """``--camera`` as the row-major camera matrix of the settings (``None`` when not given)."""
    from e2e_segpose.geometry import intrinsics_matrix

    return None if args.camera is None else tuple(float(v) for v in intrinsics_matrix(*args.camera).flat)


def report(result) -> None:
    """Print a run's outcome (a ``SynthResult``): the split, the images generated and those already complete."""
    print(f"{result.split_dir}: {counted(result.generated, 'image')} generated, {result.skipped} already complete")
