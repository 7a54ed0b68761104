"""``segpose predict CKPT IMAGE... --out DIR``: poses as JSON and the paper's Fig. 3 rows as PNG.

``poses.json`` maps each image to its poses, keyed by the image's path relative to the folder
that holds all the images (its file name when they share one folder), so that ``a/x.png`` and
``b/x.png`` get two keys; the figures mirror those paths: ``OUT/a/x_fig3.png``, ``OUT/b/x_fig3.png``.
With ``--bop-csv PATH`` the poses also go to a BOP'19 results file, each image's scene and image id
read from its BOP path ``.../<scene_id>/rgb/<im_id>.png`` (:func:`e2e_segpose.bop_results.bop_image_id`).
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from pathlib import Path

from e2e_segpose.commands._shared import (
    STRATEGY_FORMS,
    add_conf_threshold_argument,
    add_device_argument,
    bop_csv,
    camera,
    counted,
    existing_file,
    fusion_config,
    out_dir,
    strategy,
)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "predict",
        help="estimate poses in images; JSON + figures",
        description=(
            "Estimate the poses in IMAGE files. OUT/poses.json maps each image, by its path relative to the folder "
            "holding all the images (its file name when they share one), to its poses; OUT/<that path>_fig3.png "
            "draws the paper's Fig. 3 row of each. --bop-csv also writes the poses as a BOP'19 results file. "
            "An OUT that holds an earlier predict's poses.json is cleared of that run's output first: its "
            "poses.json and the figures of the images it lists (no other file), once the new images are checked."
        ),
    )
    parser.add_argument("checkpoint", type=existing_file, help="checkpoint.pt written by segpose train / finetune")
    parser.add_argument("images", nargs="+", type=existing_file, help="RGB image files")
    parser.add_argument("--out", required=True, type=out_dir, help="folder for poses.json and the figures")
    parser.add_argument(
        "--strategy", type=strategy, default="B-10", help=f"fusion strategy (default B-10): {STRATEGY_FORMS}"
    )
    parser.add_argument(
        "--camera",
        type=camera,
        default=None,
        metavar="FX,FY,CX,CY",
        help="intrinsics of the images in pixels (default: the training camera)",
    )
    add_conf_threshold_argument(
        parser, "; lower it for a network whose confidences stay low, such as a CPU-trained demo network"
    )
    parser.add_argument(
        "--bop-csv",
        type=bop_csv,
        default=None,
        metavar="PATH",
        help="also write the poses as a BOP'19 results file PATH = DIR/METHOD_DATASET-SPLIT.csv (METHOD without "
        "'_', e.g. preds/segpose_lmo-test.csv); the images must be BOP images (.../SCENE_ID/rgb/IM_ID.png)",
    )
    add_device_argument(parser)
    parser.set_defaults(func=run)


def image_keys(paths: Sequence[str]) -> list[str]:
    """Each path relative to the folder holding all of them (POSIX form): distinct keys for distinct files.

    Raises:
        ValueError: one file is given twice.
    """
    absolute = [Path(os.path.abspath(p)) for p in paths]
    root = Path(os.path.commonpath([p.parent for p in absolute]))
    keys = [p.relative_to(root).as_posix() for p in absolute]
    for key, path in zip(keys, paths):
        if keys.count(key) > 1:
            raise ValueError(f"images: {path} is given twice")
    return keys


def bop_ids(paths: Sequence[str]) -> list[tuple[int, int]]:
    """``(scene_id, im_id)`` of each BOP image path, for ``--bop-csv``.

    Raises:
        ValueError: a path is not ``.../<scene_id>/rgb/<im_id>.png``, or two paths are the same image.
    """
    from e2e_segpose.bop_results import bop_image_id

    ids: dict[tuple[int, int], str] = {}
    for path in paths:
        try:
            image = bop_image_id(path)
        except ValueError:
            raise ValueError(
                f"--bop-csv needs BOP-layout image paths (.../<scene_id>/rgb/<im_id>.png), to read the scene and "
                f"image ids from: {path} is not one"
            ) from None
        if image in ids:
            raise ValueError(f"--bop-csv: {ids[image]} and {path} are both scene {image[0]} image {image[1]}")
        ids[image] = path
    return list(ids)


def figure_names(keys: Sequence[str]) -> list[str]:
    """``a/x.png`` -> ``a/x_fig3.png``; images that differ only in their extension keep it (``x.png_fig3.png``)."""
    stems = [str(Path(key).with_suffix("")) for key in keys]
    return [f"{stem if stems.count(stem) == 1 else key}_fig3.png" for key, stem in zip(keys, stems)]


def remove_previous_run(out: Path) -> int:
    """Delete what an earlier ``predict`` wrote in ``out``: its ``poses.json`` and the figure of each image it
    lists (:func:`figure_names`); other files stay. Returns how many figures were removed.

    Raises:
        ValueError: ``out/poses.json`` is not a JSON object (not a predict output), naming it.
    """
    poses = out / "poses.json"
    if not poses.is_file():
        return 0
    try:
        keys = json.loads(poses.read_text())
    except (ValueError, UnicodeDecodeError):
        keys = None
    if not isinstance(keys, dict):
        raise ValueError(f"{poses} is not a poses.json written by predict; remove it or use another --out")
    root = out.resolve()
    figures = [out / name for name in figure_names(list(keys))]
    figures = [f for f in figures if f.is_file() and root in f.resolve().parents]  # never outside OUT
    for figure in figures:
        figure.unlink()
    poses.unlink()
    return len(figures)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from e2e_segpose.bop_results import image_results, write_bop_results
    from e2e_segpose.data.image_io import read_image
    from e2e_segpose.device import select_device
    from e2e_segpose.fusion.strategies import parse_strategy
    from e2e_segpose.geometry import intrinsics_matrix
    from e2e_segpose.predict import Predictor, write_predictions

    if parse_strategy(args.strategy).spec.needs_ground_truth:
        raise ValueError(f"--strategy {args.strategy} needs the ground truth, which predict does not have")
    keys = image_keys(args.images)
    ids = None if args.bop_csv is None else bop_ids(args.images)
    images = [read_image(p) for p in args.images]  # fail early, naming the unreadable file
    K = size = None
    if args.camera is not None:
        K = intrinsics_matrix(*args.camera)
        sizes = {im.shape[1::-1] for im in images}
        if len(sizes) != 1:
            raise ValueError(f"--camera is one camera, but the images have several sizes: {sorted(sizes)}")
        size = sizes.pop()
    predictor = Predictor.from_checkpoint(args.checkpoint, K, size, device=str(select_device(args.device)))
    for image, path in zip(images, args.images):  # before any output is written
        predictor.check_image(image, path)
    config = fusion_config(args.conf_threshold)
    out = Path(args.out)
    removed = remove_previous_run(out)
    if removed:
        print(f"removed the {counted(removed, 'figure')} of the previous predict in {out}")
    predictions, rows = {}, []
    for i, (key, figure, image) in enumerate(tqdm(list(zip(keys, figure_names(keys), images)), desc="predict")):
        (out / figure).parent.mkdir(parents=True, exist_ok=True)
        title = f"{key} ({args.strategy})"
        poses, seconds = predictor.predict_timed(image, args.strategy, out / figure, title, config=config)
        predictions[key] = poses
        if ids is not None:
            rows += image_results(*ids[i], poses, seconds)
    write_predictions(predictions, out / "poses.json")
    print(
        f"{counted(sum(len(v) for v in predictions.values()), 'pose')} in {counted(len(images), 'image')}; "
        f"written to {out}/poses.json and the *_fig3.png beside it"
    )
    if ids is not None:
        print(f"BOP'19 results: {write_bop_results(args.bop_csv, rows)}")
    return 0
