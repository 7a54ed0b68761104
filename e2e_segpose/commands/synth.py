"""``segpose synth``: generate a synthetic BOP split (see :mod:`e2e_segpose.synth.generate`)."""

from __future__ import annotations

import argparse
import math

from e2e_segpose.commands._shared import camera, counted, existing_dir, non_negative_int, out_dir, positive_int


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "synth",
        help="render synthetic training (or held-out test) images as a BOP split",
        description=(
            "Render N images of 3 to 8 occluding objects at random poses on random backgrounds and write "
            "them as the BOP split OUT/SPLIT (rgb/, mask_visib/, scene_camera.json, scene_gt.json, "
            "scene_gt_info.json with visib_fract), plus OUT/models. Deterministic for a seed; a re-run "
            "with the same arguments completes an interrupted split."
        ),
    )
    p.add_argument("--out", required=True, type=out_dir, help="dataset folder (gets models/ and the split folder)")
    p.add_argument("--n", type=positive_int, required=True, help="number of images")
    p.add_argument("--split", default=None, help="split folder name (default: train, or test with --heldout)")
    p.add_argument("--heldout", action="store_true", help="held-out test split: heavy occlusion, split 'test'")
    p.add_argument("--occlusion", choices=("normal", "heavy"), default=None, help="occlusion profile (default normal)")
    add_rotations_argument(p, default="uniform")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel processes (default 1)")
    p.add_argument(
        "--models",
        type=existing_dir,
        default=None,
        help="BOP models/ folder to render instead of the embedded objects",
    )
    p.add_argument(
        "--backgrounds", type=existing_dir, default=None, help="folder of background images (default: procedural)"
    )
    p.add_argument("--width", type=positive_int, default=640, help="image width (default 640)")
    p.add_argument("--height", type=positive_int, default=480, help="image height (default 480)")
    p.add_argument(
        "--camera",
        type=camera,
        default=None,
        metavar="FX,FY,CX,CY",
        help="intrinsics in pixels (default: Occluded-LINEMOD's, scaled to --width x --height)",
    )
    p.add_argument("--min-objects", type=positive_int, default=3, help="fewest objects per image (default 3)")
    p.add_argument("--max-objects", type=positive_int, default=8, help="most objects per image (default 8)")
    p.add_argument("--allow-repeats", action="store_true", help="allow several instances of one object per image")
    p.add_argument("--image-format", choices=("jpg", "png"), default="jpg", help="rgb image format (default jpg)")
    p.add_argument(
        "--paste-from",
        type=existing_dir,
        default=None,
        metavar="ROOT/SPLIT",
        help="instead of rendering, cut the annotated objects out of this BOP split's images and paste 3 to 8 "
        "onto each background (the paper's LM-O training data: ROOT/SPLIT = data/lm/test; see --paste-unit)",
    )
    p.add_argument(
        "--obj-ids",
        type=lambda text: [positive_int(v) for v in text.split(",")],
        default=None,
        metavar="ID,ID,...",
        help="with --paste-from: the objects to paste (default: those of OUT/models if present, else all)",
    )
    p.add_argument(
        "--paste-unit",
        choices=("object", "foreground"),
        default=None,
        help="with --paste-from: paste objects one by one (default), or the whole foreground of one source image, "
        "all its instances as they occlude each other (the paper's YCB-Video data: ROOT/SPLIT = data/ycbv/train_synt)",
    )
    p.add_argument(
        "--scale",
        type=scale_range,
        default=None,
        metavar="LO,HI",
        help="with --paste-from: range of the pasted objects' image scale (default 0.8,1.25; foregrounds: 1,1 only)",
    )
    p.add_argument(
        "--max-angle",
        type=angle_bound,
        default=None,
        metavar="DEG",
        help="with --paste-from: in-plane rotations uniform in [-DEG, DEG] (default 180; 0: none)",
    )
    p.add_argument(
        "--no-pan",
        action="store_true",
        help="with --paste-unit foreground: keep the foreground where it is (default: its centre moves to a random "
        "pixel, by turning the camera)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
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


def add_rotations_argument(parser: argparse.ArgumentParser, default: str) -> None:
    """``--rotations uniform|upright`` (``synth.scene_sampling.ROTATION_SAMPLERS``), shared with ``demo``."""
    parser.add_argument(
        "--rotations",
        choices=("uniform", "upright"),
        default=default,
        help=f"object orientations: uniform on SO(3) (the paper) or upright tabletop views (default {default})",
    )


def run(args: argparse.Namespace) -> int:
    from e2e_segpose.geometry import intrinsics_matrix
    from e2e_segpose.synth.generate import SynthSettings, generate_split

    if args.min_objects > args.max_objects:
        raise ValueError(f"--min-objects {args.min_objects} is more than --max-objects {args.max_objects}")
    if args.paste_from is not None:
        return run_paste(args)
    paste_only = {
        "--obj-ids": args.obj_ids is not None,
        "--paste-unit": args.paste_unit is not None,
        "--scale": args.scale is not None,
        "--max-angle": args.max_angle is not None,
        "--no-pan": args.no_pan,
    }
    given = [flag for flag, value in paste_only.items() if value]
    if given:
        raise ValueError(f"{', '.join(given)} need{'s' if len(given) == 1 else ''} --paste-from")
    settings = SynthSettings(
        split=args.split or ("test" if args.heldout else "train"),
        seed=args.seed,
        width=args.width,
        height=args.height,
        K=None if args.camera is None else tuple(intrinsics_matrix(*args.camera).flat),
        min_objects=args.min_objects,
        max_objects=args.max_objects,
        occlusion=args.occlusion or ("heavy" if args.heldout else "normal"),
        allow_repeats=args.allow_repeats,
        rotations=args.rotations,
        backgrounds=args.backgrounds,
        image_format=args.image_format,
    )
    result = generate_split(
        args.out, settings, args.n, models_dir=args.models, workers=args.workers, progress=not args.quiet
    )
    print(f"{result.split_dir}: {counted(result.generated, 'image')} generated, {result.skipped} already complete")
    return 0


def run_paste(args: argparse.Namespace) -> int:
    """``--paste-from``: :func:`e2e_segpose.synth.paste.paste_split`."""
    from e2e_segpose.geometry import intrinsics_matrix
    from e2e_segpose.synth.paste import PasteSettings, paste_split

    rendering_only = {"--models": args.models, "--heldout": args.heldout, "--occlusion": args.occlusion}
    given = [flag for flag, value in rendering_only.items() if value]
    if given or args.workers != 1:
        raise ValueError(f"--paste-from does not take {', '.join(given) or '--workers'} (they are for rendering)")
    settings = PasteSettings(
        source=args.paste_from,
        obj_ids=args.obj_ids,
        width=args.width,
        height=args.height,
        K=None if args.camera is None else tuple(intrinsics_matrix(*args.camera).flat),
        split=args.split or "train",
        seed=args.seed,
        min_objects=args.min_objects,
        max_objects=args.max_objects,
        allow_repeats=args.allow_repeats,
        unit=args.paste_unit or "object",
        scale=args.scale,
        pan=not args.no_pan,
        backgrounds=args.backgrounds,
        image_format=args.image_format,
        **({} if args.max_angle is None else {"max_angle": args.max_angle}),  # else the library's default
    )
    result = paste_split(args.out, settings, args.n, progress=not args.quiet)
    print(f"{result.split_dir}: {counted(result.generated, 'image')} generated, {result.skipped} already complete")
    return 0
